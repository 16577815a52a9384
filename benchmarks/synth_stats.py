"""What the synthetic training scenes look like: statistics of the targets, at their true and initial poses.

Draws ``--batches`` batches with :func:`deepim_warp.training.synth.synthesize` (the preset's or a run's synthesis
config) and reports, over all targets:

- how many lie wholly outside the image and how many the image border cuts (their projected vertices' box reaches
  the border), at ``T_gt`` and at the initial pose ``T_init`` the first iteration renders, from
  :func:`deepim_warp.refine.projected_bounds`, the bounds training's zoom box takes;
- the target's size on screen (the diagonal of those bounds, clipped to the image, in pixels) and its visible
  fraction (occlusion; border-cut pixels are not counted as hidden, see :class:`SynthBatch`);
- the initial poses' rotation and translation errors (paper 4.1's noise, after the redraws past the limit).

Prints a table and writes JSON. Example (about 6 s per batch of 32 at 480x640 on a 2-core CPU)::

    python benchmarks/synth_stats.py --assets out/assets.npz --batches 8 --json out/synth_stats.json
"""

from __future__ import annotations

import argparse
import json

import torch
from deepim_warp.training.assets import load_assets
from deepim_warp.training.config import PRESETS, TrainConfig, config_from_dict
from deepim_warp.training.synth import synthesize
from tqdm import tqdm

from deepim_warp.bench import machine
from deepim_warp.files import atomic_write
from deepim_warp.metrics import rotation_error, translation_error
from deepim_warp.refine import projected_bounds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="h100_20min", choices=sorted(PRESETS))
    ap.add_argument("--config", default=None, help="a run's config.json (its synth section), in place of --preset")
    ap.add_argument("--assets", default=None, help="asset bundle (deepim-warp assets pack); default: bundled")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--batches", type=int, default=8)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None, help="write the figures here")
    args = ap.parse_args()
    for name in ("batches", "batch_size"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')}: expected an integer >= 1, got {getattr(args, name)}")
    if args.config is not None:
        with open(args.config) as f:
            cfg = config_from_dict(TrainConfig, json.load(f))
    else:
        cfg = PRESETS[args.preset]()

    device = torch.device(args.device)
    assets = load_assets(args.assets, device)
    generator = torch.Generator().manual_seed(args.seed)
    rows: dict[str, list[torch.Tensor]] = {k: [] for k in (
        "outside_gt", "cut_gt", "outside_init", "cut_init", "size_gt", "visible", "rot_deg", "trans_cm")}
    for _ in tqdm(range(args.batches), desc="batches", unit="batch"):
        b = synthesize(assets, cfg.synth, args.batch_size, generator, device)
        H, W = b.image.shape[-2:]
        for key, T in (("gt", b.T_gt), ("init", b.T_init)):
            bounds, seen = projected_bounds(assets.mesh_set, T.float(), b.K.float(), b.target.long()[:, None], (H, W))
            # A clipped bound on the border: some vertex projects onto or past it (the vertices' own extremes lie
            # there with probability zero).
            edge = torch.tensor([-0.5, -0.5, W - 0.5, H - 0.5], device=bounds.device)
            rows[f"outside_{key}"].append(~seen)
            rows[f"cut_{key}"].append(seen & (bounds == edge).any(dim=-1))
            if key == "gt":
                rows["size_gt"].append(torch.where(seen, (bounds[:, 2:] - bounds[:, :2]).norm(dim=-1), 0.0))
        rows["visible"].append(b.visible_fraction.float())
        rows["rot_deg"].append(rotation_error(b.T_init.float(), b.T_gt.float()))
        rows["trans_cm"].append(translation_error(b.T_init.float(), b.T_gt.float()))
    data = {k: torch.cat(v).float().cpu() for k, v in rows.items()}

    n = int(data["visible"].numel())
    result = {
        "machine": machine(device),
        "config": args.config or f"preset {args.preset}",
        "image_size": [int(H), int(W)],
        "targets": n,
        "seed": args.seed,
        "outside_percent": {"gt": _pct(data["outside_gt"]), "init": _pct(data["outside_init"])},
        "border_cut_percent": {"gt": _pct(data["cut_gt"]), "init": _pct(data["cut_init"])},
        "box_diagonal_px_gt": _quantiles(data["size_gt"]),
        "visible_fraction": _quantiles(data["visible"]),
        "occluded_percent": _pct(data["visible"] < 0.99),
        "init_rotation_error_deg": _quantiles(data["rot_deg"]),
        "init_translation_error_cm": _quantiles(data["trans_cm"]),
    }
    print(f"{n} targets, {H}x{W}, {result['config']}, seed {args.seed}; {result['machine']}")
    print(f"{'':34s} {'gt':>8s} {'init':>8s}")
    print(f"{'wholly outside the image, %':34s} {result['outside_percent']['gt']:8.1f} "
          f"{result['outside_percent']['init']:8.1f}")
    print(f"{'cut by the image border, %':34s} {result['border_cut_percent']['gt']:8.1f} "
          f"{result['border_cut_percent']['init']:8.1f}")
    print(f"occluded (visible fraction < 0.99): {result['occluded_percent']:.1f} %")
    print(f"{'quantile':34s} " + " ".join(f"{q:>8s}" for q in _QNAMES))
    for key, label in (("box_diagonal_px_gt", "box diagonal at gt, px"), ("visible_fraction", "visible fraction"),
                       ("init_rotation_error_deg", "initial rotation error, deg"),
                       ("init_translation_error_cm", "initial translation error, cm")):
        print(f"{label:34s} " + " ".join(f"{result[key][q]:8.3g}" for q in _QNAMES))
    if args.json:
        atomic_write(args.json, lambda tmp: tmp.write_text(json.dumps(result, indent=1)))


_QNAMES = ("min", "p10", "median", "p90", "max")


def _pct(x: torch.Tensor) -> float:
    return float(x.float().mean() * 100)


def _quantiles(x: torch.Tensor) -> dict[str, float]:
    q = torch.quantile(x.double(), torch.tensor([0.0, 0.1, 0.5, 0.9, 1.0], dtype=torch.float64))
    return dict(zip(_QNAMES, (float(v) for v in q)))


if __name__ == "__main__":
    main()
