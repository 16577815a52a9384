"""Evaluation: contours, the fixed-seed synthetic benchmark, BOP sources, and the ``eval`` command end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from deepim_warp.training.assets import load_assets
from deepim_warp.training.synth import SynthConfig
from PIL import Image

from deepim_warp.bop import BopResult, export_synthetic_bop, write_bop_results
from deepim_warp.cli import main
from deepim_warp.evaluate import (
    SPLITS,
    benchmark_config,
    bop_source,
    contours,
    evaluate_source,
    overlay_grid,
    synthetic_source,
)
from deepim_warp.scenes import builtin_meshes

SMALL = SynthConfig(image_size=(96, 128))


def test_contours_of_a_square():
    m = torch.zeros(1, 1, 20, 20)
    m[..., 5:15, 5:15] = 1
    edge = contours(m, width=1)
    assert edge.dtype == torch.bool and int(edge.sum()) == 36  # the 10 x 10 square's outer ring
    assert not bool(edge[..., 6:14, 6:14].any()) and not bool(edge[..., :5, :].any())
    assert int(contours(m, width=3).sum()) > 36


def test_overlay_grid_layout():
    tiles = torch.rand(5, 3, 8, 10)
    img = overlay_grid(tiles, ncols=2, pad=1)
    assert img.dtype == np.uint8 and img.shape == (3 * 9 + 1, 2 * 11 + 1, 3)


def test_benchmark_splits_differ_only_where_they_should():
    seen, occluded, unseen = (benchmark_config(SMALL, s) for s in SPLITS)
    assert (seen.style, seen.split) == ("single", "train")
    assert (occluded.style, occluded.split) == ("ycb", "train")
    assert (unseen.style, unseen.split) == ("single", "unseen")
    assert seen.image_size == unseen.image_size == (96, 128)
    with pytest.raises(ValueError, match="split"):
        benchmark_config(SMALL, "test")


def test_synthetic_benchmark_is_fixed_by_its_seed(bundle):
    assets = load_assets(bundle)
    a = list(synthetic_source(assets, "seen_occluded", n=3, synth_config=SMALL, chunk=2).chunks())
    b = list(synthetic_source(assets, "seen_occluded", n=3, synth_config=SMALL, chunk=2).chunks())
    assert [len(c.obj) for c in a] == [2, 1]
    for ca, cb in zip(a, b, strict=True):
        assert torch.equal(ca.images, cb.images) and torch.equal(ca.T_init, cb.T_init)
    other = next(iter(synthetic_source(assets, "seen_occluded", n=3, seed=1, synth_config=SMALL, chunk=2).chunks()))
    assert not torch.equal(other.T_gt, a[0].T_gt)
    unseen = set(assets.indices("unseen").tolist())
    for c in synthetic_source(assets, "unseen", n=3, synth_config=SMALL).chunks():
        assert set(c.obj.tolist()) <= unseen


def test_eval_command_writes_json_and_overlays(tmp_path, bundle, weights, capsys):
    out = tmp_path / "eval"
    assert main(["eval", "--weights", weights, "--assets", bundle, "--n", "2", "--synth.image-size", "96,128",
                 "--out-dir", str(out), "--device", "cpu", "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "Accuracy (%) per iteration" in text and "iter 4" in text and "Per-object accuracy" in text
    doc = json.loads((out / "eval.json").read_text())
    assert set(doc["sets"]) == set(SPLITS) and doc["iters"] == 4 and doc["weights"] == weights
    for name, entry in doc["sets"].items():
        assert entry["n"] == 2
        assert sorted(entry["summary"]["mean"]) == ["0", "1", "2", "3", "4"]
        img = np.asarray(Image.open(out / entry["overlays"]))
        assert img.ndim == 3 and img.shape[2] == 3, name
        assert (img[..., 0] > 200).any() and (img[..., 1] > 200).any()  # red and green contours drawn


@pytest.mark.filterwarnings("ignore::deepim_warp.training.assets.AssetSourceWarning")  # no photos, no colours
def test_eval_of_a_bundle_without_unseen_objects_skips_or_refuses_that_split(tmp_path, cpu_warp, weights,
                                                                             user_mesh_files, capsys):
    from deepim_warp.training.assets import pack_assets
    from deepim_warp.training.synth import MissingObjectsError

    mine = tmp_path / "mine.npz"  # your own meshes only, all for training: no unseen benchmark
    pack_assets(mine, objects=(), meshes=user_mesh_files, mesh_units="mm", faces=500, backgrounds=(), progress=False)
    with pytest.raises(MissingObjectsError, match="no 'unseen' objects"):
        synthetic_source(load_assets(mine), "unseen", n=1)  # when the source is made, not when it is drawn
    args = ["eval", "--weights", weights, "--assets", str(mine), "--n", "1", "--synth.image-size", "96,128",
            "--iters", "1", "--device", "cpu", "--no-progress"]
    with pytest.raises(SystemExit, match=r"^--splits: unseen: the bundle .*no 'unseen' objects \(it has 2 train"):
        main([*args, "--out-dir", str(tmp_path / "refused"), "--splits", "seen", "unseen"])
    assert not (tmp_path / "refused").exists()
    assert main([*args, "--out-dir", str(tmp_path / "eval")]) == 0  # the default splits: what the bundle has
    assert "note: skipped the 'unseen' benchmark: the bundle" in capsys.readouterr().out
    doc = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert set(doc["sets"]) == {"seen", "seen_occluded"}


def test_eval_without_weights_says_so(tmp_path):
    with pytest.raises(SystemExit, match="--weights: no weights file"):
        main(["eval", "--weights", str(tmp_path / "none.safetensors"), "--device", "cpu"])


def test_bop_dataset_with_noise_and_with_a_results_csv(tmp_path, weights, cpu_warp):
    meshes = builtin_meshes()[:2]
    root = export_synthetic_bop(tmp_path / "bop", [(1, meshes[0]), (2, meshes[1])], n_scenes=1,
                                n_images_per_scene=2, size=(96, 128), seed=3, progress=False)
    from deepim_warp.network import load_model

    model = load_model(weights)
    noisy = evaluate_source(model, bop_source(root, seed=1), iters=2, progress=False)
    assert noisy.n >= 2 and noisy.info["init"] == "paper_noise" and noisy.overlays.shape[0] == noisy.n
    assert noisy.summary["mean"][0]["mean_rot_deg"] > 1.0  # the initial poses carry the paper's noise

    # A results CSV holding the ground truth: iteration 0 is then exact, and every instance finds its estimate.
    from deepim_warp.bop import BopDataset

    ds = BopDataset(root, load_depth=False, load_mask=False)
    rows = [BopResult(scene_id=it["scene_id"], im_id=it["im_id"], obj_id=it["obj_id"], score=1.0, T_co=it["T_co"])
            for it in (ds[i] for i in range(len(ds)))]
    csv_path = write_bop_results(tmp_path / "init.csv", rows)
    exact = evaluate_source(model, bop_source(root, results_csv=csv_path), iters=2, progress=False)
    assert exact.n == len(ds) and exact.info["skipped_without_estimate"] == 0
    assert exact.summary["mean"][0]["mean_rot_deg"] < 0.05 and exact.summary["mean"][0]["mean_trans_cm"] < 0.01

    # A continuous symmetry in models_info.json comes as turns of 1 degree (the BOP toolkit's resolution).
    info_path = next(root.glob("models*/models_info.json"))
    info = json.loads(info_path.read_text())
    info["1"]["symmetries_continuous"] = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    info_path.write_text(json.dumps(info))
    syms = bop_source(root, seed=1).symmetries
    assert syms[0].shape == (360, 4, 4) and syms[1].shape == (1, 4, 4)


def test_a_depth_variant_is_evaluated_on_a_bop_dataset_with_its_depth_maps(tmp_path, cpu_warp):
    """`deepim-warp eval --bop` with depth weights reads the dataset's depth/ (in metres) into the chunks."""
    from deepim_warp.bop import BopDataset
    from deepim_warp.network import DeepIMNet, NetworkConfig, save_model

    meshes = builtin_meshes()[:1]
    root = export_synthetic_bop(tmp_path / "bop", [(1, meshes[0])], n_scenes=1, n_images_per_scene=2,
                                size=(48, 64), seed=3, progress=False)
    chunk = next(iter(bop_source(root, load_depth=True).chunks()))
    ds = BopDataset(root, load_mask=False)
    want = torch.stack([ds[i]["depth"] for i in range(chunk.images.shape[0])])
    assert chunk.depth is not None and torch.equal(chunk.depth, want) and float(want.max()) > 0.1
    assert next(iter(bop_source(root).chunks())).depth is None

    torch.manual_seed(0)
    net = DeepIMNet(NetworkConfig(use_depth=True, width_mult=0.125, input_size=(64, 64), aux_heads=False))
    path = save_model(net, tmp_path / "depth.safetensors")
    out = tmp_path / "eval"
    assert main(["eval", "--weights", str(path), "--bop", str(root), "--device", "cpu", "--iters", "1",
                 "--out-dir", str(out), "--no-progress"]) == 0
    doc = json.loads((out / "eval.json").read_text())
    assert doc["network"]["use_depth"] and next(iter(doc["sets"].values()))["n"] == len(BopDataset(root))


def test_draw_contours_paints_each_objects_contour_in_its_colour():
    from deepim_warp.evaluate import draw_contours, pose_contours

    meshes = builtin_meshes()[:2]
    K = torch.tensor([[120.0, 0, 47.5], [0, 120.0, 35.5], [0, 0, 1]])
    T = torch.eye(4).repeat(2, 1, 1)
    T[:, :3, 3] = torch.tensor([[-0.06, 0.0, 0.5], [0.05, 0.0, 0.5]])
    image = torch.rand(3, 72, 96, generator=torch.Generator().manual_seed(0))
    got = draw_contours(image, meshes, T, K, [(1.0, 0.0, 0.0), (0.0, 0.0, 1.0)])
    edges = pose_contours(meshes, T, K.expand(2, 3, 3), torch.arange(2), (72, 96))[:, 0]
    assert edges[0].sum() > 20 and edges[1].sum() > 20 and not (edges[0] & edges[1]).any()
    assert (got[:, edges[0]] == torch.tensor([1.0, 0, 0])[:, None]).all()
    assert (got[:, edges[1]] == torch.tensor([0, 0, 1.0])[:, None]).all()
    off = ~(edges[0] | edges[1])
    assert torch.equal(got[:, off], image[:, off]) and not torch.equal(got, image)


def _two_objects():
    meshes = builtin_meshes()[:2]
    K = np.array([[120.0, 0, 47.5], [0, 120.0, 35.5], [0, 0, 1]])
    T = np.tile(np.eye(4), (2, 1, 1))
    T[:, :3, 3] = [[-0.06, 0.0, 0.5], [0.05, 0.0, 0.5]]
    return meshes, K, T


def test_draw_poses_draws_the_rendered_silhouettes_outline():
    # Independent of the contour code: render()'s own mask, its outline found by a numpy 3x3 erosion.
    from deepim_warp import draw_poses, render

    meshes, K, T = _two_objects()
    image = np.full((72, 96, 3), 128, np.uint8)
    got = draw_poses(image, K, meshes, T, colour=(1.0, 0.0, 1.0), line_width=1)
    assert got.dtype == np.uint8 and got.shape == (72, 96, 3)
    mask = render(meshes, torch.as_tensor(T, dtype=torch.float32)[None], torch.as_tensor(K, dtype=torch.float32),
                  size=(72, 96)).mask[0, 0].numpy() > 0.5
    pad = np.pad(mask, 1)
    interior = np.ones_like(mask)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            interior &= pad[dy:dy + 72, dx:dx + 96]
    outline = mask & ~interior
    drawn = (got == [255, 0, 255]).all(-1)
    assert outline.sum() > 60 and np.array_equal(drawn, outline)
    assert (got[~drawn] == 128).all()


def test_draw_poses_takes_what_refine_takes_and_its_own_output():
    from deepim_warp import draw_poses

    meshes, K, T = _two_objects()
    rgb = torch.rand(3, 72, 96, generator=torch.Generator().manual_seed(0))
    hwc = (rgb.permute(1, 2, 0).numpy() * 255 + 0.5).astype(np.uint8)
    # float CHW torch and uint8 HWC numpy draw the same picture; one Mesh serves every pose
    assert np.array_equal(draw_poses(rgb, torch.as_tensor(K), meshes, torch.as_tensor(T)),
                          draw_poses(hwc, K, meshes, T))
    one = draw_poses(hwc, K, meshes[0], T[0])
    both = draw_poses(one, K, meshes[0], T[1], colour=(1.0, 0.0, 0.0))
    red = (both == [255, 0, 0]).all(-1)
    assert red.sum() > 20 and np.array_equal((both != one).any(-1), red)  # drawn over, nothing else changed


@pytest.mark.parametrize(("kw", "exc", "match"), [
    (dict(image=np.zeros((2, 72, 96, 3), np.uint8)), ValueError, r"^image: draw_poses draws on one image, got 2"),
    (dict(colour=(255, 0, 0)), ValueError, r"^colour: .*divide 0-255 values by 255"),
    (dict(colour="red"), TypeError, r"^colour:"),
    (dict(poses=np.ones((2, 4, 4))), ValueError, r"^poses:"),
    (dict(mesh=[None, None]), TypeError, r"^mesh\[0\]"),
    (dict(K=np.eye(2)), ValueError, r"^K:"),
    (dict(line_width=0), ValueError, r"^line_width:"),
    (dict(layout="hwc"), ValueError, r"^layout:"),
])
def test_draw_poses_names_a_bad_argument(kw, exc, match):
    from deepim_warp import draw_poses

    meshes, K, T = _two_objects()
    args = dict(image=np.zeros((72, 96, 3), np.uint8), K=K, mesh=meshes, poses=T) | kw
    with pytest.raises(exc, match=match):
        draw_poses(**args)


def test_draw_poses_huge_line_width_and_image(cpu_warp):
    # line_width=10**9 hung in a 2e9-pixel pooling window; a (3, 100000, 100000) image went on to allocate
    # 120 GB (torch's allocator error). Now the same picture as any width past the image, and a refusal.
    from deepim_warp import draw_poses
    from deepim_warp.mesh import make_box

    T = torch.eye(4)
    T[2, 3] = 0.5
    K = torch.tensor([[100.0, 0, 12], [0, 100.0, 8], [0, 0, 1]])
    image = torch.zeros(3, 16, 24)
    wide = draw_poses(image, K, make_box(), T, line_width=10**9)
    assert np.array_equal(wide, draw_poses(image, K, make_box(), T, line_width=50))
    huge = torch.zeros(1, 1, 1, dtype=torch.uint8).expand(3, 100000, 100000)
    with pytest.raises(ValueError, match=r"^image: expected \(H, W\) with each side at most 65536"):
        draw_poses(huge, K, make_box(), T)
