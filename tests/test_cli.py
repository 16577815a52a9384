"""The command line: each subcommand runs end to end on tiny settings and writes what it says."""

from __future__ import annotations

import json

import numpy as np
from PIL import Image

from deepim_warp.cli import main


def test_render_writes_png(tmp_path, capsys):
    out = tmp_path / "scene.png"
    args = ["render", "--device", "cpu", "--height", "60", "--width", "80", "--views", "2", "--out", str(out)]
    assert main(args) == 0
    img = np.asarray(Image.open(out))
    assert img.shape == (120, 240, 3)  # 2 views stacked; RGB | depth | instances side by side
    assert img[:, :80].max() > 0 and img[:, 160:].max() > 0
    assert "visible instance ids" in capsys.readouterr().out


def test_bench_writes_json(tmp_path):
    path = tmp_path / "bench.json"
    assert main(["bench", "--device", "cpu", "--meshes", "1k", "--objects", "1", "--repeat", "1",
                 "--json", str(path)]) == 0
    rows = json.loads(path.read_text())["rows"]
    assert {r["op"] for r in rows} == {"raster", "render", "raycast"}
    assert all(r["ms"] > 0 and r["fg_pixels_per_view"] > 0 for r in rows)


def test_bench_render_hands_over_each_row_as_it_is_measured():
    from deepim_warp.bench import bench_render

    seen = []
    rows = bench_render("cpu", [1], meshes=["box12"], objects=[1], ops=["raster", "render"], repeat=1,
                        progress=False, on_row=lambda r: seen.append((len(seen), r["op"], r["ms"])))
    assert [(i, r["op"], r["ms"]) for i, r in enumerate(rows)] == seen and [s[1] for s in seen] == ["raster", "render"]


def test_bop_export(tmp_path):
    assert main(["bop-export", str(tmp_path / "bop"), "--device", "cpu", "--height", "48", "--width", "64",
                 "--images", "2"]) == 0
    assert (tmp_path / "bop" / "models" / "models_info.json").exists()
