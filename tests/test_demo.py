"""``deepim-warp demo``: a smoke run with a tiny weights file written here, and the missing-weights error."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from deepim_warp.training.assets import load_assets
from PIL import Image

from deepim_warp.cli import main
from deepim_warp.demo import WEIGHTS_ENV, MissingWeightsError, demo_scene, run_demo


def test_demo_scene_is_fixed_by_its_seed(bundle):
    assets = load_assets(bundle)
    a, b = demo_scene(assets, seed=3), demo_scene(assets, seed=3)
    assert torch.equal(a.image, b.image) and torch.equal(a.T_init, b.T_init)
    assert a.image.shape == (1, 3, 480, 640) and len(a.meshes) == len(a.names) == a.T_gt.shape[0] >= 1
    assert all(s == "train" for s in (assets.splits[assets.names.index("ycb/" + n)] for n in a.names))
    assert (a.T_init - a.T_gt).abs().max() > 1e-3  # the paper's noise was applied


def test_demo_row_is_centred_on_the_optical_axis(bundle):
    """The row of objects spans an interval centred on the image: the first object's left end and the last's
    right end (each centre plus or minus half its share of the row) sit symmetrically about x = 0."""
    scene = demo_scene(load_assets(bundle), seed=3)
    d = torch.tensor([float(m.diameter) for m in scene.meshes], dtype=torch.float64)
    x = scene.T_gt[:, 0, 3].double()
    assert len(d) >= 2
    share = (x[1] - x[0]) / ((d[0] + d[1]) / 2)  # the row's spacing per metre of diameter, as laid out
    left, right = x[0] - share * d[0] / 2, x[-1] + share * d[-1] / 2
    torch.testing.assert_close(right - left, share * d.sum(), rtol=1e-5, atol=1e-6)  # spaced by the diameters
    assert abs(float(left + right)) < 1e-5, (float(left), float(right))


def test_demo_runs_with_a_weights_file_from_the_environment(tmp_path, bundle, weights, monkeypatch, capsys):
    monkeypatch.setenv(WEIGHTS_ENV, weights)
    png, js = tmp_path / "demo.png", tmp_path / "demo.json"
    assert main(["demo", "--assets", bundle, "--out", str(png), "--json", str(js), "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    assert "rot err deg" in text and "Accuracy (%) per iteration" in text and str(png) in text
    assert f"wrote {js} " in text  # as it says of the PNG (it said nothing of the JSON)
    img = np.asarray(Image.open(png))
    assert img.shape == (480, 3 * 640, 3)
    assert (img[:, 640:1280, 0] > 200).any() and (img[:, 1280:, 1] > 200).any()  # red, then green contours
    doc = json.loads(js.read_text())
    assert doc["weights"] == weights
    assert len(doc["rot_err_deg"]["init"]) == len(doc["objects"]) == len(doc["rot_err_deg"]["refined"])


def test_demo_with_the_bundled_weights_improves_the_initial_poses(tmp_path, bundle, monkeypatch, capsys):
    """The README's main job, as shipped: the bundled weights, as many iterations as they were trained with."""
    monkeypatch.delenv(WEIGHTS_ENV, raising=False)
    js = tmp_path / "demo.json"
    assert main(["demo", "--assets", bundle, "--out", str(tmp_path / "demo.png"), "--json", str(js),
                 "--device", "cpu"]) == 0
    doc = json.loads(js.read_text())
    assert doc["iters"] == 4
    mean = lambda v: sum(v) / len(v)
    for err in ("rot_err_deg", "trans_err_cm"):
        assert mean(doc[err]["refined"]) < mean(doc[err]["init"]), err


def test_missing_weights_fail_clearly(tmp_path, bundle, monkeypatch, capsys):
    missing = tmp_path / "nothing.safetensors"
    monkeypatch.setenv(WEIGHTS_ENV, str(missing))
    png = tmp_path / "demo.png"
    assert main(["demo", "--assets", bundle, "--out", str(png), "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert "no weights file" in err and str(missing) in err
    # it says where that path came from, and that model.json goes beside the weights, not onto their path
    assert f"{missing} (${WEIGHTS_ENV}'s)" in err and "model.json to" not in err, err
    assert "(its model.json beside it as deepim_warp.json)" in err
    assert not png.exists()
    with pytest.raises(MissingWeightsError, match="weights"):
        run_demo(missing, tmp_path / "x.png", assets_path=bundle)


def test_demo_out_must_be_a_png(tmp_path, bundle, weights):
    with pytest.raises(ValueError, match="out: expected a path ending in .png"):
        run_demo(weights, tmp_path / "demo_dir", assets_path=bundle)
    assert not (tmp_path / "demo_dir").exists()


def test_demo_outputs_that_cannot_be_written_are_named_before_any_work(tmp_path, bundle, weights, monkeypatch):
    # a folder as out (named x.png) or json_path ran the whole demo, then atomic_write refused it as 'path: ...'
    import deepim_warp.demo as demo

    monkeypatch.setattr(demo, "load_model", lambda *a, **k: pytest.fail("the demo ran"))
    (tmp_path / "x.png").mkdir()
    (tmp_path / "file").write_text("")
    with pytest.raises(IsADirectoryError, match="^out: expected a file to write, got the folder"):
        run_demo(weights, tmp_path / "x.png", assets_path=bundle)
    with pytest.raises(IsADirectoryError, match="^json_path: expected a file to write, got the folder"):
        run_demo(weights, tmp_path / "d.png", assets_path=bundle, json_path=tmp_path)
    with pytest.raises(NotADirectoryError, match="^json_path: cannot write .*: .*file is a file, not a folder"):
        run_demo(weights, tmp_path / "d.png", assets_path=bundle, json_path=tmp_path / "file" / "m.json")


def test_demo_scores_a_symmetric_object_against_its_closest_equivalent_pose(tmp_path, sym_bundle, weights):
    """A bundle whose second object has 36 turns: the demo's evaluator scores it with ADD-S, and its printed
    and written errors are those against the closest turn of the ground truth."""
    from deepim_warp.evaluate import rigid_float64
    from deepim_warp.metrics import pose_errors

    path, obj, turns = sym_bundle
    js = tmp_path / "demo.json"
    res = run_demo(weights, tmp_path / "demo.png", assets_path=path, json_path=js, device="cpu", print_fn=None)
    assert res.scene.symmetries[obj] is not None and torch.equal(res.scene.symmetries[obj], turns)
    assert all(s is None for i, s in enumerate(res.scene.symmetries) if i != obj)
    objects = res.summary["objects"]
    assert [objects[i]["symmetric"] for i in sorted(objects)] == [i == obj for i in range(len(objects))]
    doc = json.loads(js.read_text())
    mesh = res.scene.meshes[obj]
    T_gt = rigid_float64(res.scene.T_gt[obj:obj + 1])
    for key, T in (("init", res.scene.T_init), ("refined", res.T_refined)):
        T = rigid_float64(T[obj:obj + 1])
        e = pose_errors(T, T_gt, mesh.points.double(), res.scene.K.double(), turns.double())
        assert doc["rot_err_deg"][key][obj] == pytest.approx(float(e["rot_deg"]), abs=1e-3)
        assert doc["trans_err_cm"][key][obj] == pytest.approx(float(e["trans_cm"]), abs=1e-4)


def test_colorize_instances_keeps_only_the_background_black():
    from deepim_warp.scenes import colorize_instances

    ids = torch.tensor([0, 1, 7, 255, 256, 257, 510, 511, 1000]).view(1, 1, 1, -1)
    rgb = colorize_instances(ids)[0, :, 0].T  # (n, 3)
    black = (rgb == 0).all(dim=1)
    assert black.tolist() == [i == 0 for i in ids.flatten().tolist()]
    assert torch.equal(rgb[1], colorize_instances(torch.ones(1, 1, 1, 1, dtype=torch.long))[0, :, 0, 0])


def test_a_device_warp_cannot_render_on_is_named(tmp_path):
    # torch.device('mps') passed torch.device() and failed later in torch ('PyTorch is not linked with support
    # for mps devices', after the weights were read) or in warp; refine named it, the demo, evaluation and
    # bench entry points did not.
    from deepim_warp.bench import bench_render
    from deepim_warp.demo import demo_scene, run_demo
    from deepim_warp.evaluate import run_evaluation

    calls = [
        lambda: run_demo(device="mps", out=str(tmp_path / "d.png")),
        lambda: demo_scene(device="mps"),
        lambda: run_evaluation("no.safetensors", [], tmp_path / "eval", device="mps"),
        lambda: bench_render("mps", [1]),
    ]
    for call in calls:
        with pytest.raises(ValueError, match=r"^device: expected the CPU or a CUDA device, got mps$"):
            call()
    assert not (tmp_path / "eval").exists()
