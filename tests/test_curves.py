"""The learning-curve picture: series land where their values say, bad logs are named, the CLI draws it."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from deepim_warp.training.curves import INIT_COLOR, iteration_color, plot_curves, read_log
from PIL import Image

from deepim_warp.cli import main

COLUMNS = ["step", "lr", "loss", "pose", "flow", "mask", "pose_init", "pose_it0", "pose_it1", "samples_per_s"]


def _write_log(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)


def _rows(n=20):
    return [{"step": 10 * (k + 1), "lr": 1e-4 if k < 10 else 1e-5, "loss": 1.0, "pose": 0.05, "flow": 5 - 0.1 * k,
             "mask": 0.3, "pose_init": 0.1, "pose_it0": 0.09 - 0.001 * k, "pose_it1": 0.08 - 0.0015 * k,
             "samples_per_s": 12.0} for k in range(n)]


def _rows_of_color(img, box, color, x_range):
    _, y0, _, y1 = box
    a = np.asarray(img)[y0 + 1:y1, :, :]
    hit = np.all(a == np.array(color, np.uint8), axis=-1)
    ys, xs = np.nonzero(hit[:, x_range[0]:x_range[1]])
    return ys + y0 + 1, xs + x_range[0]


def test_series_are_drawn_where_their_values_say(tmp_path):
    rows = _rows()
    _write_log(tmp_path / "log.csv", rows)
    boxes = plot_curves(tmp_path / "log.csv", tmp_path / "curves.png")
    img = Image.open(tmp_path / "curves.png").convert("RGB")
    x0, y0, x1, y1 = boxes["pose"]
    left = (x0 + 2, (x0 + x1) // 2)  # the legend sits top right

    # The constant initial loss is one horizontal line, at the height the value range gives it.
    values = [r[k] for r in rows for k in ("pose_init", "pose_it0", "pose_it1")]
    lo, hi = min(values), max(values)
    pad = 0.06 * (hi - lo)
    want = y1 - (0.1 - (lo - pad)) / ((hi + pad) - (lo - pad)) * (y1 - y0)
    ys, xs = _rows_of_color(img, boxes["pose"], INIT_COLOR, left)
    assert xs.size and xs.min() <= left[0] + 2 and xs.max() >= left[1] - 2  # spans the whole left half
    assert ys.max() - ys.min() <= 2 and abs(ys.mean() - want) <= 1.5

    # The last iteration's falling loss (red) starts higher in the picture than it ends.
    red = iteration_color(1, 2)
    ys, xs = _rows_of_color(img, boxes["pose"], red, (x0 + 2, x1 - 120))
    assert ys[xs < x0 + 10].mean() < ys[xs > x1 - 130].mean()

    # Learning rate on a log scale: the /10 drop spans the panel's whole height (two levels, padded).
    ys, _ = _rows_of_color(img, boxes["lr"], (31, 119, 180), (boxes["lr"][0] + 2, boxes["lr"][2] - 2))
    assert ys.max() - ys.min() >= 0.8 * (boxes["lr"][3] - boxes["lr"][1])


def test_tick_labels_differ_on_a_short_or_flat_run():
    # A 3-step run's curves.png labelled its step axis 1, 2, 2, 2, 3 and a ratio near 1 as 1.01, 1, 1, 1, 0.999
    from deepim_warp.training.curves import _ticks, _x_ticks, _y_labels

    assert _x_ticks(1.0, 3.0) == [1.0, 2.0, 3.0]
    assert _x_ticks(0.0, 8000.0) == _ticks(0.0, 8000.0)  # a real run's ticks as before
    assert _x_ticks(4.0, 6.0) == [4.0, 5.0, 6.0] and _x_ticks(0.0, 1.0) == [0.0, 1.0]
    labels = _y_labels(_ticks(0.9993, 1.0064))
    assert len(set(labels)) == 5, labels
    assert _y_labels(_ticks(0.0, 0.2)) == ["0", "0.05", "0.1", "0.15", "0.2"]  # (unchanged where they differ)


def test_missing_cells_and_a_single_row_draw(tmp_path):
    rows = _rows(1)
    rows[0]["flow"] = ""
    _write_log(tmp_path / "log.csv", rows)
    assert set(plot_curves(tmp_path / "log.csv", tmp_path / "c.png")) == {
        "pose", "ratio", "flow", "mask", "lr", "throughput"}
    assert np.isnan(read_log(tmp_path / "log.csv")["flow"][0])


def test_bad_logs_are_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="no training log"):
        plot_curves(tmp_path / "none.csv", tmp_path / "c.png")
    _write_log(tmp_path / "empty.csv", [])
    with pytest.raises(ValueError, match="no rows yet"):
        plot_curves(tmp_path / "empty.csv", tmp_path / "c.png")
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="no 'step' column"):
        plot_curves(tmp_path / "other.csv", tmp_path / "c.png")
    assert not (tmp_path / "c.png").exists()


def test_an_out_path_that_cannot_be_written_is_named(tmp_path):
    # a folder as out_path was atomic_write's 'path: expected a file to write', after the drawing
    _write_log(tmp_path / "log.csv", _rows())
    with pytest.raises(IsADirectoryError, match="^out_path: expected a file to write, got the folder"):
        plot_curves(tmp_path / "log.csv", tmp_path)


def test_cli_plot_only(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    _write_log(run / "log.csv", _rows())
    assert main(["train", "--out-dir", str(run), "--plot-only"]) == 0
    with Image.open(run / "curves.png") as img:
        assert img.size == (1200, 608) and "curves.png" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="--plot-only: log: no training log"):
        main(["train", "--out-dir", str(tmp_path / "none"), "--plot-only"])
