"""Learning curves of a training run as one PNG, drawn from its ``log.csv`` with Pillow (no plotting library).

:func:`plot_curves` draws six panels over the step: the point matching loss of the initial poses and after
each unrolled iteration, the ratio of the last iteration's loss to the initial one (below 1: the network
beats its input poses), the flow end-point error, the mask loss, the learning rate (log scale) and the
throughput. Training rewrites ``curves.png`` in the run folder at every checkpoint;
``deepim-warp train --out-dir RUN --plot-only`` draws it for any run folder.

Pillow's own bitmap font keeps this free of font files; matplotlib would be nicer to read, but a GPU host
without a package index has Pillow (the package needs it) and not matplotlib.
"""

from __future__ import annotations

import csv
import math
import os
from collections.abc import Sequence
from pathlib import Path

from PIL import Image, ImageDraw, ImageFont

from deepim_warp.files import atomic_write, check_write_path

__all__ = ["CURVES_NAME", "INIT_COLOR", "PANELS", "iteration_color", "plot_curves", "read_log"]

CURVES_NAME = "curves.png"
"""File name of the learning-curve picture in a run folder."""

PANELS: tuple[str, ...] = ("pose", "ratio", "flow", "mask", "lr", "throughput")
"""The panels, left to right and top to bottom (two rows of three)."""

INIT_COLOR = (120, 120, 120)
"""Colour of the initial poses' loss (and of the reference line at 1 in the ratio panel)."""

_PANEL = (400, 290)  # width, height of one panel
_MARGIN = (62, 30, 14, 34)  # left, top, right, bottom: room for tick labels and the panel title
_TITLE_H = 28
_BG, _FG, _GRID = (255, 255, 255), (30, 30, 30), (225, 225, 225)
_SINGLE = (31, 119, 180)  # one-series panels


def iteration_color(i: int, n: int) -> tuple[int, int, int]:
    """Colour of the loss after iteration ``i`` of ``n``: blue for the first, red for the last."""
    t = i / max(n - 1, 1)
    return (int(40 + 200 * t), int(90 - 50 * t), int(200 - 170 * t))


def read_log(path: str | os.PathLike) -> dict[str, list[float]]:
    """The columns of a training ``log.csv`` as float lists (an empty or unparsable cell becomes NaN).

    Raises:
        FileNotFoundError: no file at ``path``. ValueError: it has no ``step`` column or no rows.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"log: no training log at {path}")
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if not reader.fieldnames or "step" not in reader.fieldnames:
            raise ValueError(f"log: {path} has no 'step' column (not a deepim-warp training log)")
        cols: dict[str, list[float]] = {k: [] for k in reader.fieldnames}
        for row in reader:
            for k in cols:
                try:
                    cols[k].append(float(row[k]))
                except (TypeError, ValueError):
                    cols[k].append(math.nan)
    if not cols["step"]:
        raise ValueError(f"log: {path} has no rows yet (the first is written after log_interval steps)")
    return cols


def _font():
    return ImageFont.load_default()


def _fmt(v: float) -> str:
    if v == 0:
        return "0"
    if abs(v) >= 1e4 or abs(v) < 1e-3:
        return f"{v:.1e}"
    return f"{v:.3g}"


def _ticks(lo: float, hi: float, n: int = 4) -> list[float]:
    return [lo + (hi - lo) * k / n for k in range(n + 1)]


def _y_labels(values: Sequence[float]) -> list[str]:
    """:func:`_fmt` of each tick, with more digits where that leaves two ticks the same label (a range within
    0.1 % of its values: 1.01, 1, 1, 1, 0.999)."""
    labels = [_fmt(v) for v in values]
    for digits in range(4, 10):
        if len(set(labels)) == len(labels):
            break
        labels = [_fmt(v) if v == 0 or abs(v) >= 1e4 or abs(v) < 1e-3 else f"{v:.{digits}g}" for v in values]
    return labels


def _x_ticks(lo: float, hi: float) -> list[float]:
    """The step axis' ticks: :func:`_ticks`, at whole steps without repeats (a run of 3 steps: 1, 2, 3, not
    1, 2, 2, 2, 3)."""
    whole = sorted({float(round(t)) for t in _ticks(lo, hi)})
    return [t for t in whole if lo <= t <= hi] or [lo]


def _panel(draw: ImageDraw.ImageDraw, origin: tuple[int, int], title: str, steps: Sequence[float],
           series: list[tuple[str, Sequence[float], tuple[int, int, int]]], log_y: bool = False,
           reference: float | None = None) -> tuple[int, int, int, int]:
    """Draw one panel at ``origin``; returns its plot area ``(x0, y0, x1, y1)`` in image pixels."""
    font = _font()
    ox, oy = origin
    x0, y0 = ox + _MARGIN[0], oy + _MARGIN[1]
    x1, y1 = ox + _PANEL[0] - _MARGIN[2], oy + _PANEL[1] - _MARGIN[3]
    draw.text((x0, oy + 8), title, fill=_FG, font=font)
    tf = (lambda v: math.log10(v)) if log_y else (lambda v: v)
    ok = lambda v: math.isfinite(v) and (v > 0 if log_y else True)
    ys = [tf(v) for _, vals, _ in series for v in vals if ok(v)]
    if reference is not None:
        ys.append(tf(reference))
    xs = [s for s in steps if math.isfinite(s)]
    draw.rectangle((x0, y0, x1, y1), outline=_FG)
    if not ys or not xs:
        draw.text((x0 + 10, (y0 + y1) // 2), "no values yet", fill=_FG, font=font)
        return x0, y0, x1, y1
    xlo, xhi = min(xs), max(xs)
    if xhi == xlo:
        xlo, xhi = xlo - 1, xhi + 1
    ylo, yhi = min(ys), max(ys)
    pad = (yhi - ylo) * 0.06 or max(abs(yhi) * 0.05, 1e-6)
    ylo, yhi = ylo - pad, yhi + pad
    px = lambda s: x0 + (s - xlo) / (xhi - xlo) * (x1 - x0)
    py = lambda v: y1 - (tf(v) - ylo) / (yhi - ylo) * (y1 - y0)
    yticks = _ticks(ylo, yhi)
    for t, label in zip(yticks, _y_labels([10**t if log_y else t for t in yticks])):
        yy = y1 - (t - ylo) / (yhi - ylo) * (y1 - y0)
        draw.line((x0 + 1, yy, x1 - 1, yy), fill=_GRID)
        draw.text((x0 - 6 - draw.textlength(label, font=font), yy - 5), label, fill=_FG, font=font)
    for t in _x_ticks(xlo, xhi):
        xx = px(t)
        label = f"{t:,.0f}"
        draw.line((xx, y1, xx, y1 + 3), fill=_FG)
        draw.text((xx - draw.textlength(label, font=font) / 2, y1 + 6), label, fill=_FG, font=font)
    if reference is not None:
        yy = py(reference)
        for xx in range(int(x0) + 1, int(x1) - 1, 8):
            draw.line((xx, yy, min(xx + 4, x1 - 1), yy), fill=INIT_COLOR)
    for _, vals, color in series:
        run: list[tuple[float, float]] = []
        for s, v in zip(steps, vals):
            if math.isfinite(s) and ok(v):
                run.append((px(s), py(v)))
                continue
            _polyline(draw, run, color)
            run = []
        _polyline(draw, run, color)
    if len(series) > 1:  # the legend, top right, on white over the lines
        w = max(draw.textlength(name, font=font) for name, _, _ in series)
        lx = x1 - w - 32
        draw.rectangle((lx - 4, y0 + 2, x1 - 2, y0 + 6 + 12 * len(series)), fill=_BG, outline=_GRID)
        for k, (name, _, color) in enumerate(series):
            ly = y0 + 4 + 12 * k
            draw.line((lx, ly + 6, lx + 16, ly + 6), fill=color, width=2)
            draw.text((lx + 22, ly), name, fill=color, font=font)
    return x0, y0, x1, y1


def _polyline(draw: ImageDraw.ImageDraw, pts: list[tuple[float, float]], color) -> None:
    if len(pts) == 1:
        x, y = pts[0]
        draw.ellipse((x - 2, y - 2, x + 2, y + 2), fill=color)
    elif len(pts) > 1:
        draw.line(pts, fill=color, width=2)


def plot_curves(log_path: str | os.PathLike, out_path: str | os.PathLike,
                title: str | None = None) -> dict[str, tuple[int, int, int, int]]:
    """Draw the learning curves of a training log into a PNG (written atomically).

    Args:
        log_path: a run's ``log.csv``.
        out_path: the PNG to write (folders are created).
        title: the line above the panels; default: the run folder and its last step.

    Returns:
        The plot area ``(x0, y0, x1, y1)`` of each panel of :data:`PANELS`, in image pixels.

    Raises:
        FileNotFoundError / ValueError: see :func:`read_log`.
    """
    check_write_path(out_path, "out_path")  # (named: atomic_write's own check says 'path:')
    cols = read_log(log_path)
    steps = cols["step"]
    iters = sorted((k for k in cols if k.startswith("pose_it") and k[7:].isdigit()), key=lambda k: int(k[7:]))
    width, height = 3 * _PANEL[0], _TITLE_H + 2 * _PANEL[1]
    img = Image.new("RGB", (width, height), _BG)
    draw = ImageDraw.Draw(img)
    if title is None:
        title = f"{Path(log_path).resolve().parent.name}: {len(steps)} log rows, last step {steps[-1]:,.0f}"
    draw.text((10, 8), title, fill=_FG, font=_font())

    nan = [math.nan] * len(steps)
    get = lambda k: cols.get(k, nan)
    pose = [("initial", get("pose_init"), INIT_COLOR)]
    pose += [(f"after it. {int(k[7:]) + 1}", cols[k], iteration_color(i, len(iters))) for i, k in enumerate(iters)]
    if iters:
        last = cols[iters[-1]]
        ratio = [a / b if b and math.isfinite(a) and math.isfinite(b) else math.nan
                 for a, b in zip(last, get("pose_init"))]
        ratio_title = f"after it. {int(iters[-1][7:]) + 1} / initial (< 1: better than the input poses)"
    else:
        ratio, ratio_title = nan, "after the last iteration / initial"
    specs = {
        "pose": ("point matching loss (m)", pose, False, None),
        "ratio": (ratio_title, [("ratio", ratio, iteration_color(1, 1))], False, 1.0),
        "flow": ("flow end-point error (px)", [("flow", get("flow"), _SINGLE)], False, None),
        "mask": ("mask loss (sigmoid cross-entropy)", [("mask", get("mask"), _SINGLE)], False, None),
        "lr": ("learning rate (log scale)", [("lr", get("lr"), _SINGLE)], True, None),
        "throughput": ("samples/s", [("samples/s", get("samples_per_s"), _SINGLE)], False, None),
    }
    boxes = {}
    for k, name in enumerate(PANELS):
        t, series, log_y, ref = specs[name]
        origin = ((k % 3) * _PANEL[0], _TITLE_H + (k // 3) * _PANEL[1])
        boxes[name] = tuple(round(v) for v in _panel(draw, origin, t, steps, series, log_y, ref))
    atomic_write(out_path, lambda tmp: img.save(tmp, format="PNG"))
    return boxes
