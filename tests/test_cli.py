"""The command line: each subcommand runs end to end on tiny settings and writes what it says."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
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


def test_a_millimetre_mesh_is_told_the_units_flag(tmp_path):
    # render / bop-export / refine / track load --mesh with --units; the advice named load_mesh's argument instead
    # ("--mesh: obj.ply: source: mesh 'obj' ... Pass units='mm' to convert it"), which no command takes.
    import trimesh

    path = tmp_path / "obj.ply"
    trimesh.creation.box(extents=(80.0, 60.0, 50.0)).export(path)
    with pytest.raises(SystemExit) as e:
        main(["render", "--device", "cpu", "--mesh", str(path), "--out", str(tmp_path / "r.png")])
    message = str(e.value)
    assert message.startswith(f"--mesh: {path}: mesh 'obj' has a diameter of"), message
    assert "Pass --units mm to convert it, or --units m if" in message and "units='" not in message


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


def test_bench_names_a_count_below_one():
    # repeat=0 failed after the warm-up runs with statistics' "no median for empty data", batches=[0] with a
    # ZeroDivisionError: neither named the argument
    import torch

    from deepim_warp.bench import bench_render, timeit

    small = dict(meshes=["box12"], objects=[1], ops=["raster"], progress=False)
    for kw, message in ((dict(repeat=0), r"repeat: expected an int >= 1, got 0"),
                        (dict(repeat=-1), r"repeat: expected an int >= 1, got -1"),
                        (dict(batches=[1, 0]), r"batches: expected an int >= 1, got 0"),
                        (dict(batches=[]), r"batches: expected at least one batch size, got none")):
        with pytest.raises(ValueError, match=message):
            bench_render("cpu", **({"batches": [1], "repeat": 1, **small} | kw))
    calls = []
    with pytest.raises(ValueError, match=r"repeat: expected an int >= 1, got 0"):
        timeit(lambda: calls.append(1), torch.device("cpu"), 0)
    with pytest.raises(ValueError, match=r"warmup: expected an int >= 0, got -1"):
        timeit(lambda: calls.append(1), torch.device("cpu"), 1, warmup=-1)
    assert calls == []  # refused before running anything


def test_bop_export(tmp_path):
    assert main(["bop-export", str(tmp_path / "bop"), "--device", "cpu", "--height", "48", "--width", "64",
                 "--images", "2"]) == 0
    assert (tmp_path / "bop" / "models" / "models_info.json").exists()


def test_bop_export_root_after_mesh_files(tmp_path):
    import trimesh

    trimesh.creation.box(extents=(0.08, 0.06, 0.05)).export(tmp_path / "box.ply")
    small = ["--device", "cpu", "--height", "48", "--width", "64", "--images", "1"]
    with pytest.raises(SystemExit, match=r"out: .*--mesh took '.*bop1' as a mesh file"):
        main(["bop-export", *small, "--mesh", str(tmp_path / "box.ply"), str(tmp_path / "bop1")])
    assert not (tmp_path / "bop1").exists()
    with pytest.raises(SystemExit, match="out: expected the dataset root to write, once"):
        main(["bop-export", str(tmp_path / "a"), "--out", str(tmp_path / "b"), *small])
    assert main(["bop-export", *small, "--mesh", str(tmp_path / "box.ply"), "--out", str(tmp_path / "bop2")]) == 0
    info = json.loads((tmp_path / "bop2" / "models" / "models_info.json").read_text())
    assert list(info) == ["1"]  # the one mesh given


def _refine_inputs(tmp_path):
    """A box and a cylinder rendered into a 120x160 image, their files, K and initial poses in two formats."""
    import torch
    import trimesh

    from deepim_warp.evaluate import GREEN
    from deepim_warp.mesh import load_mesh
    from deepim_warp.render import render

    trimesh.creation.box(extents=(0.08, 0.06, 0.05)).export(tmp_path / "box.ply")
    trimesh.creation.cylinder(radius=0.03, height=0.08).export(tmp_path / "can.ply")
    meshes = [load_mesh(tmp_path / "box.ply"), load_mesh(tmp_path / "can.ply")]
    K = torch.tensor([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    T_gt = torch.eye(4).repeat(2, 1, 1)
    T_gt[0, :3, 3] = torch.tensor([-0.05, 0.0, 0.5])
    T_gt[1, :3, 3] = torch.tensor([0.06, 0.02, 0.55])
    out = render(meshes, T_gt[None], K, (120, 160), mesh_ids=torch.tensor([[0, 1]]))
    Image.fromarray((out.rgb[0].permute(1, 2, 0).numpy() * 255).astype(np.uint8)).save(tmp_path / "image.png")
    depth_mm = (out.depth[0, 0] * 1000).round().numpy().astype(np.uint16)  # 0 off the objects
    Image.fromarray(depth_mm).save(tmp_path / "depth.png")
    T0 = T_gt.clone()
    T0[:, 0, 3] += 0.01
    (tmp_path / "box_pose.txt").write_text("\n".join(" ".join(f"{v:.9g}" for v in row) for row in T0[0].tolist()))
    bop = {"cam_R_m2c": T0[1, :3, :3].flatten().tolist(), "cam_t_m2c": (T0[1, :3, 3] * 1000).tolist()}
    (tmp_path / "can_pose.json").write_text(json.dumps(bop))
    (tmp_path / "K.json").write_text(json.dumps({"cam_K": K.flatten().tolist()}))
    return meshes, K, T0, GREEN


def test_refine_reads_K_from_a_bop_camera_json(tmp_path, weights):
    # A BOP dataset keeps its camera in camera.json as fx, fy, cx, cy (bop-export writes one): --K refused it
    # ("has no 'cam_K' or 'K' entry"), though its help says a file of BOP's is read.
    K = _refine_inputs(tmp_path)[1]
    camera = {"cx": K[0, 2].item(), "cy": K[1, 2].item(), "depth_scale": 1.0, "fx": K[0, 0].item(),
              "fy": K[1, 1].item(), "height": 120, "width": 160}
    (tmp_path / "camera.json").write_text(json.dumps(camera))
    args = ["refine", "--image", str(tmp_path / "image.png"), "--K", str(tmp_path / "camera.json"),
            "--mesh", str(tmp_path / "box.ply"), "--pose", str(tmp_path / "box_pose.txt"), "--iters", "1",
            "--weights", weights, "--out", str(tmp_path / "r.json"), "--overlay", "", "--device", "cpu"]
    assert main(args) == 0
    assert json.loads((tmp_path / "r.json").read_text())["K"] == K.tolist()
    (tmp_path / "camera.json").write_text(json.dumps({"fx": 1.0}))
    with pytest.raises(SystemExit, match="nor fx, fy, cx and cy as in a BOP camera.json"):
        main(args)


def test_refine_overlay_goes_beside_the_json(tmp_path, weights, monkeypatch, capsys):
    # With --out elsewhere, the picture still went to ./out/refine.png: refining several images, each overwrote
    # the last one's, in a folder the user had not named.
    _refine_inputs(tmp_path)
    monkeypatch.chdir(tmp_path)
    args = ["refine", "--image", "image.png", "--K", "K.json", "--mesh", "box.ply", "--pose", "box_pose.txt",
            "--iters", "1", "--weights", weights, "--device", "cpu"]
    assert main([*args, "--out", "res/a.json"]) == 0
    assert (tmp_path / "res" / "a.png").is_file() and not (tmp_path / "out").exists()
    assert "wrote res/a.png (initial contours red" in capsys.readouterr().out
    assert main(args) == 0  # the defaults as the README says: out/refine.json and out/refine.png
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["refine.json", "refine.png"]
    # --overlay x.jpg was PNG data under a .jpg name; it is a JPEG now, and a name no image format has is refused
    assert main([*args, "--overlay", "pic.jpg"]) == 0 and Image.open(tmp_path / "pic.jpg").format == "JPEG"
    with pytest.raises(SystemExit, match=r"^--overlay: expected an image file name PIL writes .*'pic\.txt'"):
        main([*args, "--overlay", "pic.txt"])


def test_a_missing_default_weights_file_says_where_it_came_from(tmp_path, monkeypatch):
    # Without --weights, a $DEEPIM_WARP_WEIGHTS naming no file was "--weights: no weights file at ...": a flag
    # the user never gave.
    _refine_inputs(tmp_path)
    missing = tmp_path / "gone.safetensors"
    monkeypatch.setenv("DEEPIM_WARP_WEIGHTS", str(missing))
    args = ["refine", "--image", str(tmp_path / "image.png"), "--K", str(tmp_path / "K.json"),
            "--mesh", str(tmp_path / "box.ply"), "--pose", str(tmp_path / "box_pose.txt"), "--device", "cpu"]
    with pytest.raises(SystemExit, match=r"^--weights: no weights file at .*gone\.safetensors \(none given, so "
                                         r"\$DEEPIM_WARP_WEIGHTS's\)$"):
        main(args)


def test_refine_command_matches_the_library_call(tmp_path, weights, capsys):
    import torch

    from deepim_warp.network import load_model
    from deepim_warp.refine import refine

    meshes, K, T0, green = _refine_inputs(tmp_path)
    args = ["refine", "--image", str(tmp_path / "image.png"), "--K", str(tmp_path / "K.json"),
            "--mesh", str(tmp_path / "box.ply"), str(tmp_path / "can.ply"),
            "--pose", str(tmp_path / "box_pose.txt"), str(tmp_path / "can_pose.json"), "--iters", "2",
            "--weights", weights, "--out", str(tmp_path / "r.json"), "--overlay", str(tmp_path / "r.png"),
            "--device", "cpu"]
    assert main(args) == 0
    got = json.loads((tmp_path / "r.json").read_text())
    assert [len(o["poses"]) for o in got["objects"]] == [3, 3]
    init = torch.tensor([o["pose_init"] for o in got["objects"]], dtype=torch.float64)
    torch.testing.assert_close(init, T0.double(), atol=1e-6, rtol=0)  # the text file and BOP's mm both read
    image = np.asarray(Image.open(tmp_path / "image.png").convert("RGB"))
    want = refine(image, K, meshes, T0, iters=2, model=load_model(weights))
    torch.testing.assert_close(torch.tensor([o["pose_refined"] for o in got["objects"]], dtype=torch.float64),
                               want.double(),
                               atol=1e-5, rtol=0)
    pic = np.asarray(Image.open(tmp_path / "r.png"))
    assert pic.shape == image.shape
    assert (np.abs(pic.astype(float) - np.array(green) * 255).max(axis=-1) < 1).sum() > 50  # refined contours
    assert "can" in capsys.readouterr().out

    for K_args in (["150,150,79.5,59.5"], ["150", "150", "79.5", "59.5"]):  # fx fy cx cy inline: the same
        assert main([*args[:3], "--K", *K_args, *args[5:]]) == 0
        again = json.loads((tmp_path / "r.json").read_text())
        assert again["objects"][0]["pose_refined"] == got["objects"][0]["pose_refined"]


def test_refine_command_takes_a_rotation_written_to_six_decimals(tmp_path, weights, capsys):
    # A turned pose as people write it (and BOP stores it): orthonormal to ~1e-6, not to float64's 1e-8. The
    # summary's update sizes checked it at 1e-8 and crashed after refining, writing nothing.
    _refine_inputs(tmp_path)
    c, s = 0.877583, 0.479426  # a turn of 0.5 rad about x, rounded
    rows = [[1, 0, 0, -0.05], [0, c, -s, 0.0], [0, s, c, 0.5]]
    (tmp_path / "turned.txt").write_text("\n".join(" ".join(str(v) for v in r) for r in rows))
    out = tmp_path / "r.json"
    assert main(["refine", "--image", str(tmp_path / "image.png"), "--K", str(tmp_path / "K.json"), "--mesh",
                 str(tmp_path / "box.ply"), "--pose", str(tmp_path / "turned.txt"), "--iters", "1", "--weights",
                 weights, "--out", str(out), "--device", "cpu"]) == 0
    obj = json.loads(out.read_text())["objects"][0]
    A, B = np.array(obj["pose_init"]), np.array(obj["pose_refined"])
    u, _, vt = np.linalg.svd(A[:3, :3])  # the nearest rotation to the rounded one, float64
    R = (u @ vt).T @ B[:3, :3]
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2  # sin(angle) * axis
    turned = np.degrees(np.arctan2(np.linalg.norm(axis), (np.trace(R) - 1) / 2))  # (arccos loses small angles)
    moved = 100 * np.linalg.norm(B[:3, 3] - A[:3, 3])
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("box"))
    assert [float(x) for x in line.split()[2:4]] == pytest.approx([moved, turned], abs=0.011)


def _depth_weights(tmp_path) -> str:
    """A small untrained depth variant whose output moves with the pose and with the depth images."""
    import torch

    from deepim_warp.network import DeepIMNet, NetworkConfig, save_model

    torch.manual_seed(0)
    net = DeepIMNet(NetworkConfig(use_depth=True, width_mult=0.125, input_size=(64, 64), aux_heads=False))
    with torch.no_grad():
        net.trans_head.weight.normal_(0, 1e-3)  # so the pose moves
        w = net.encoder["conv1"].weight  # the depth channels' conv1 weights start at zero: make them count
        w[:, 8:] = torch.randn(w[:, 8:].shape) * 0.1
    return str(save_model(net, tmp_path / "depth.safetensors"))


def test_refine_command_with_a_depth_variant_reads_the_depth_image(tmp_path, capsys):
    import torch

    from deepim_warp.network import load_model
    from deepim_warp.refine import refine

    meshes, K, T0, _ = _refine_inputs(tmp_path)
    weights = _depth_weights(tmp_path)
    args = ["refine", "--image", str(tmp_path / "image.png"), "--K", str(tmp_path / "K.json"),
            "--mesh", str(tmp_path / "box.ply"), "--pose", str(tmp_path / "box_pose.txt"), "--iters", "1",
            "--weights", weights, "--out", str(tmp_path / "r.json"), "--overlay", "", "--device", "cpu"]
    with pytest.raises(SystemExit, match="--depth: depth.safetensors is a depth variant"):
        main(args)
    assert main([*args, "--depth", str(tmp_path / "depth.png")]) == 0
    assert "note: --depth" not in capsys.readouterr().out  # millimetres at the default 0.001: right
    # A BOP scene's depth_scale 0.1 (bop-export's) read as millimetres puts the scene 10x too far: said, not silent
    assert main([*args, "--depth", str(tmp_path / "depth.png"), "--depth-scale", "0.01",
                 "--out", str(tmp_path / "r10.json")]) == 0
    note = "note: --depth " + str(tmp_path / "depth.png") + " reads 9.5x the initial poses' distance"
    assert note in capsys.readouterr().out  # (the surface, a little nearer than the centre)
    got = json.loads((tmp_path / "r.json").read_text())["objects"][0]["pose_refined"]
    depth = torch.from_numpy(np.asarray(Image.open(tmp_path / "depth.png")).astype(np.float32) / 1000)
    image = np.asarray(Image.open(tmp_path / "image.png").convert("RGB"))
    want = refine(image, K, meshes[:1], T0[:1], iters=1, model=load_model(weights), depth=depth)
    torch.testing.assert_close(torch.tensor(got, dtype=torch.float64)[None], want.double(), atol=1e-5, rtol=0)
    np.save(tmp_path / "depth.npy", depth.numpy())  # metres already: the same
    assert main([*args, "--depth", str(tmp_path / "depth.npy")]) == 0
    again = json.loads((tmp_path / "r.json").read_text())["objects"][0]["pose_refined"]
    torch.testing.assert_close(torch.tensor(again), torch.tensor(got), atol=1e-6, rtol=0)

    Image.fromarray(np.zeros((60, 80), np.uint16)).save(tmp_path / "small.png")
    for extra, message in ((["--depth", str(tmp_path / "small.png")], "--depth: expected the size of --image"),
                           (["--depth", str(tmp_path / "image.png")], "--depth: expected a one-channel"),
                           (["--depth", str(tmp_path / "none.png")], "--depth: no depth file"),
                           (["--depth", str(tmp_path / "depth.png"), "--depth-scale", "0"], "--depth-scale")):
        with pytest.raises(SystemExit, match=message):
            main([*args, *extra])


def test_refine_command_names_bad_inputs(tmp_path, weights):
    import pytest

    _refine_inputs(tmp_path)
    base = {"--image": str(tmp_path / "image.png"), "--K": "150,150,79.5,59.5", "--mesh": [str(tmp_path / "box.ply")],
            "--pose": [str(tmp_path / "box_pose.txt")], "--weights": weights, "--overlay": ""}

    def run(change=None):
        opts = {**base, **(change or {})}
        argv = ["refine", "--out", str(tmp_path / "x.json"), "--device", "cpu"]
        for k, v in opts.items():
            argv += [k, *v] if isinstance(v, list) else [k, v]
        return main(argv)

    (tmp_path / "bad.json").write_text(json.dumps({"rotation": [1, 0, 0]}))
    (tmp_path / "not.npy").write_text("not numpy")
    T = [float(x) for x in (tmp_path / "box_pose.txt").read_text().split()]
    (tmp_path / "colmajor.txt").write_text(" ".join(map(str, [T[4 * c + r] for r in range(4) for c in range(4)])))
    cases = [({"--K": "150,150,79.5,59.5,3"}, "--K: expected 4 numbers"),
             ({"--pose": [str(tmp_path / "box_pose.txt")] * 2}, "--pose: expected one pose per --mesh"),
             ({"--image": str(tmp_path / "none.png")}, "--image: no image file"),
             ({"--image": str(tmp_path / "box_pose.txt")}, "--image: .*box_pose.txt: expected an image file PIL"),
             ({"--depth": str(tmp_path / "box_pose.txt")}, "--depth: .*box_pose.txt: expected a depth image"),
             ({"--depth": str(tmp_path / "not.npy")}, "--depth: .*not.npy: expected a depth image"),
             ({"--pose": [str(tmp_path / "bad.json")]}, "--pose: the JSON"),
             ({"--pose": [str(tmp_path / "missing.txt")]}, "--pose: no file"),
             ({"--pose": [str(tmp_path / "colmajor.txt")]}, "--pose: the last row of a 4x4 T_co must be 0 0 0 1"),
             ({"--weights": str(tmp_path / "none.safetensors")}, "--weights: no weights file"),
             ({"--K": "150,-150,79.5,59.5"}, "deepim-warp refine: K"),
             ({"--iters": "0"}, "^--iters: expected an int >= 1, got 0"),  # (was 'deepim-warp refine: iters:')
             ({"--depth": str(tmp_path / "depth.png")}, "--depth: given, but .* uses no depth")]
    for change, message in cases:
        with pytest.raises(SystemExit, match=message):
            run(change)
    assert run() == 0 and not (tmp_path / "refine.png").exists()


def test_benchmark_size_argument_parses_hxw_and_names_bad_text():
    import argparse

    from deepim_warp.bench import size_arg

    assert size_arg("480x640") == (480, 640) and size_arg("96,128") == (96, 128) and size_arg("32X48") == (32, 48)
    for bad in ("480", "480x640x3", "-1x5", "axb", ""):
        with pytest.raises(argparse.ArgumentTypeError, match="expected HxW such as 480x640"):
            size_arg(bad)


def test_train_flags_apply_together_whatever_their_order(capsys):
    """Turning the auxiliary heads off is valid only with the flow and mask losses off too: the flags are
    applied at once, so no order of them is refused."""
    flags = [["--loss.beta", "0"], ["--loss.gamma", "0"], ["--network.aux-heads", "false"]]
    for order in (flags, flags[::-1], [flags[2], flags[0], flags[1]]):
        assert main(["train", "--preset", "tiny", *[a for f in order for a in f], "--print-config"]) == 0
        cfg = json.loads(capsys.readouterr().out)
        assert cfg["network"]["aux_heads"] is False and cfg["loss"]["beta"] == 0 and cfg["loss"]["gamma"] == 0
    with pytest.raises(SystemExit, match="deepim-warp train: network.aux_heads: the flow loss"):  # at the end
        main(["train", "--preset", "tiny", "--network.aux-heads", "false", "--print-config"])


def test_a_missing_or_foreign_assets_file_ends_each_command_naming_the_flag(tmp_path):
    # train, eval and demo raised FileNotFoundError / numpy's "pickled (object) data" ValueError with a traceback
    np.save(tmp_path / "one.npy", np.zeros(3))
    (tmp_path / "junk.npz").write_text("not a zip")
    np.savez(tmp_path / "other.npz", x=np.zeros(2))
    cases = [(tmp_path / "none.npz", "no asset bundle at"), (tmp_path / "junk.npz", "not an .npz archive"),
             (tmp_path / "one.npy", "a single .npy array"), (tmp_path / "other.npz", "no manifest")]
    for path, message in cases:
        for argv in (["train", "--preset", "tiny", "--out-dir", str(tmp_path / "run"), "--max-steps", "1"],
                     ["eval", "--n", "1", "--out-dir", str(tmp_path / "eval")],
                     ["demo", "--out", str(tmp_path / "d.png")]):
            with pytest.raises(SystemExit, match=f"^--assets: .*{message}"):
                main([*argv, "--assets", str(path), "--device", "cpu"])
        with pytest.raises(SystemExit, match=f"^--out: .*{message}"):
            main(["assets", "symmetries", "--out", str(path)])
    assert not (tmp_path / "run").exists() and not (tmp_path / "d.png").exists()


def test_assets_pack_demo_keeps_an_explicit_zero_backgrounds(tmp_path, monkeypatch, capsys):
    import deepim_warp.training.assets as assets_mod

    seen = []

    def fake_pack(out, **kw):
        seen.append(kw["max_backgrounds"])
        raise SystemExit(0)  # stop before anything is written or printed

    monkeypatch.setattr(assets_mod, "pack_assets", fake_pack)
    for extra in ([], ["--max-backgrounds", "0"], ["--max-backgrounds", "3"]):
        with pytest.raises(SystemExit):
            main(["assets", "pack", "--demo", "--out", str(tmp_path / "b.npz"), *extra])
    assert seen == [8, 0, 3]


@pytest.mark.filterwarnings("ignore::deepim_warp.training.assets.AssetSourceWarning")  # no photos, no colours
def test_assets_pack_meshes_packs_your_own_meshes_as_pack_assets_does(tmp_path, user_mesh_files, capsys):
    import torch
    from deepim_warp.training.assets import load_assets, pack_assets

    out = tmp_path / "cli.npz"
    assert main(["assets", "pack", "--out", str(out), "--meshes", *user_mesh_files, "--units", "mm", "--faces", "500",
                 "--max-backgrounds", "0", "--quiet"]) == 0
    assert "2 train and 0 unseen objects {'user': 2}" in capsys.readouterr().out
    pack_assets(tmp_path / "api.npz", objects=(), meshes=user_mesh_files, mesh_units="mm", faces=500,
                backgrounds=(), progress=False)
    cli, api = load_assets(out), load_assets(tmp_path / "api.npz")
    assert cli.names == api.names == ["user/bracket", "user/knob"] and cli.sources == ["user", "user"]
    for a, b in zip(cli.meshes, api.meshes, strict=True):
        assert torch.equal(a.vertices, b.vertices) and torch.equal(a.faces, b.faces)
        assert torch.equal(a.vertex_colors, b.vertex_colors)
    assert main(["assets", "pack", "--out", str(out), "--meshes", user_mesh_files[0], "--units", "mm",
                 "--mesh-split", "unseen", "--max-backgrounds", "0", "--quiet"]) == 0
    assert load_assets(out).splits == ["unseen"]


def test_assets_pack_says_each_note_once_and_draws_png(tmp_path, user_mesh_files, capsys):
    # Each degraded source came out twice: a raw warning with assets.py's source line, then the same "note:";
    # and --png (its help: "symmetries: ...") was ignored by pack without a word, as it was by symmetries where
    # the bundle has no symmetric object.
    import warnings

    out, png = tmp_path / "b.npz", tmp_path / "sym.png"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert main(["assets", "pack", "--out", str(out), "--meshes", *user_mesh_files, "--units", "mm", "--faces",
                     "500", "--max-backgrounds", "0", "--quiet", "--png", str(png)]) == 0
    assert [str(w.message) for w in caught] == []
    printed = capsys.readouterr().out
    assert printed.count("knob.obj has no colours") == 1 and "note: no background photos" in printed
    assert f"wrote {png}" in printed and Image.open(png).size[0] > 0
    import trimesh

    lump = tmp_path / "lump.ply"  # a convex hull of random points: no turn maps it onto itself
    trimesh.convex.convex_hull(np.random.default_rng(0).normal(size=(12, 3)) * [30.0, 20.0, 10.0]).export(lump)
    png.unlink()
    for action in ("pack", "symmetries"):
        extra = ["--meshes", str(lump), "--units", "mm", "--max-backgrounds", "0"] if action == "pack" else []
        assert main(["assets", action, "--out", str(out), *extra, "--quiet", "--png", str(png)]) == 0
        assert f"--png: no object of {out} has a symmetry: nothing to draw" in capsys.readouterr().out
        assert not png.exists()


def test_assets_pack_meshes_takes_other_sources_only_when_asked(tmp_path, user_mesh_files, monkeypatch):
    import deepim_warp.training.assets as assets_mod

    seen = []

    def fake_pack(out, **kw):
        seen.append((list(kw["objects"]), kw.get("meshes"), kw.get("mesh_units"), kw.get("mesh_split")))
        raise SystemExit(0)  # stop before anything is written or printed

    monkeypatch.setattr(assets_mod, "pack_assets", fake_pack)
    bracket = user_mesh_files[0]
    for extra in (["--meshes", bracket], ["--meshes", bracket, "--objects", "ycb", "--units", "cm"], [],
                  ["--objects", "sh3d"]):
        with pytest.raises(SystemExit):
            main(["assets", "pack", "--out", str(tmp_path / "b.npz"), *extra])
    assert seen == [([], [bracket], "auto", "train"), (["ycb"], [bracket], "cm", "train"),
                    (["ycb", "sh3d"], None, None, None), (["sh3d"], None, None, None)]
    with pytest.raises(SystemExit, match="--demo"):
        main(["assets", "pack", "--demo", "--meshes", bracket, "--out", str(tmp_path / "b.npz")])


def test_assets_pack_meshes_that_cannot_be_packed_end_the_command_naming_them(tmp_path, user_mesh_files):
    (tmp_path / "garbage.ply").write_bytes(b"not a mesh at all")
    out = tmp_path / "b.npz"
    with pytest.raises(SystemExit, match=r"^--meshes: trimesh cannot read .*garbage\.ply"):
        main(["assets", "pack", "--out", str(out), "--meshes", user_mesh_files[0], str(tmp_path / "garbage.ply"),
              "--units", "mm", "--quiet"])
    with pytest.raises(SystemExit, match=r"^--meshes: mesh .*bracket\.ply .*millimetres\. Pass --units mm"):
        main(["assets", "pack", "--out", str(out), "--meshes", user_mesh_files[0], "--quiet"])  # --units auto
    assert not out.exists()


def _track_inputs(tmp_path):
    """A box moving 1 cm a frame through 4 frames (PNG files), its mesh file, K and the first initial pose."""
    import torch
    import trimesh

    from deepim_warp.mesh import load_mesh
    from deepim_warp.render import render

    trimesh.creation.box(extents=(0.08, 0.06, 0.05)).export(tmp_path / "box.ply")
    mesh = load_mesh(tmp_path / "box.ply")
    K = torch.tensor([[150.0, 0, 79.5], [0, 150.0, 59.5], [0, 0, 1]])
    T = torch.eye(4).repeat(4, 1, 1)
    T[:, 0, 3] = torch.arange(4) * 0.01 - 0.02
    T[:, 2, 3] = 0.5
    rgb = render([mesh], T[:, None], K, (120, 160), mesh_ids=torch.zeros(4, 1, dtype=torch.long)).rgb
    frames = tmp_path / "frames"
    frames.mkdir()
    for f in range(4):
        Image.fromarray((rgb[f].permute(1, 2, 0).numpy() * 255).astype(np.uint8)).save(frames / f"{f:04d}.png")
    (tmp_path / "pose.txt").write_text("\n".join(" ".join(f"{v:.9g}" for v in r) for r in T[0].tolist()))
    return mesh, K, T, frames


def test_track_command_matches_the_library_tracker(tmp_path, weights, capsys):
    import torch

    from deepim_warp.network import load_model
    from deepim_warp.tracking import Tracker

    mesh, K, T, frames = _track_inputs(tmp_path)
    T_re = T.clone()
    T_re[3, 1, 3] = 0.003
    (tmp_path / "reinit.json").write_text(json.dumps({"0003.png": [T_re[3].flatten().tolist()]}))
    args = ["track", "--frames", str(frames), "--K", "150,150,79.5,59.5", "--mesh", str(tmp_path / "box.ply"),
            "--pose", str(tmp_path / "pose.txt"), "--iters", "1", "--weights", weights, "--out",
            str(tmp_path / "t.jsonl"), "--overlay-dir", str(tmp_path / "ov"), "--device", "cpu", "--no-progress",
            "--reinit", str(tmp_path / "reinit.json"), "--window", "1", "--max-trans-cm", "0"]
    assert main(args) == 0
    lines = [json.loads(x) for x in (tmp_path / "t.jsonl").read_text().splitlines()]
    assert [x["image"] for x in lines] == ["0000.png", "0001.png", "0002.png", "0003.png"]
    images = [np.asarray(Image.open(frames / f"{f:04d}.png").convert("RGB")) for f in range(4)]
    source = lambda f, im, lost: T_re[3][None].double() if f == 3 else None
    want = Tracker([mesh], K, T[:1].double(), model=load_model(weights), iters=1, reinit=source, window=1,
                   max_trans_cm=0.0).track(images, progress=False)
    for got, step in zip(lines, want, strict=True):
        obj = got["objects"][0]
        torch.testing.assert_close(torch.tensor(obj["pose"], dtype=torch.float64), step.T_co[0], atol=1e-6, rtol=0)
        assert (obj["lost"], obj["reinitialised"]) == (bool(step.lost[0]), bool(step.reinitialised[0]))
    assert [x["objects"][0]["reinitialised"] for x in lines] == [False, False, False, True]
    assert sorted(p.name for p in (tmp_path / "ov").iterdir()) == [f"{f:04d}.png" for f in range(4)]
    assert "re-inits" in capsys.readouterr().out


def test_track_command_names_bad_inputs(tmp_path, weights):
    _, _, _, frames = _track_inputs(tmp_path)
    base = ["track", "--K", "150,150,79.5,59.5", "--mesh", str(tmp_path / "box.ply"), "--pose",
            str(tmp_path / "pose.txt"), "--weights", weights, "--out", str(tmp_path / "t.jsonl"), "--device", "cpu",
            "--no-progress"]
    (tmp_path / "empty").mkdir()
    (tmp_path / "bad.json").write_text(json.dumps({"9999.png": [None]}))
    (tmp_path / "short.json").write_text(json.dumps({"0001.png": []}))
    (tmp_path / "one.json").write_text(json.dumps({"0001.png": {"R": [1, 0, 0, 0, 1, 0, 0, 0, 1], "t": [0, 0, 0.5]}}))
    (tmp_path / "list.json").write_text(json.dumps([[None]]))
    for extra, message in ((["--frames", str(tmp_path / "empty")], "--frames: no images"),
                           (["--frames", str(tmp_path / "missing.png")], "--frames: no image file"),
                           (["--frames", str(frames), "--reinit", str(tmp_path / "bad.json")], "--reinit: 1 entries"),
                           (["--frames", str(frames), "--reinit", str(tmp_path / "short.json")],
                            "--reinit: '0001.png': expected a list of 1 .*, got a list of 0$"),
                           (["--frames", str(frames), "--reinit", str(tmp_path / "one.json")],
                            "--reinit: '0001.png': expected a list of 1 .*, got an object$"),
                           (["--frames", str(frames), "--reinit", str(tmp_path / "list.json")],
                            r"--reinit: expected a JSON object .*list\.json, got a list of 1$"),
                           (["--frames", str(frames), "--window", "0"], "^--window: expected an int >= 1"),
                           (["--frames", str(frames), "--max-trans-cm", "-1"], "^--max-trans-cm: expected a number"),
                           (["--frames", str(frames), "--iters", "0"], "^--iters: expected an int >= 1")):
        with pytest.raises(SystemExit, match=message):
            main(base + extra)
    # a --weights file that is not a weights file: named, not a traceback (with --iters too: load_model read it)
    (tmp_path / "junk.safetensors").write_text("not a weights file")
    for extra in ([], ["--iters", "1"]):
        with pytest.raises(SystemExit, match="^--weights: .*junk.safetensors is not a safetensors file"):
            main([*base, "--frames", str(frames), "--weights", str(tmp_path / "junk.safetensors"), *extra])


def test_track_command_orders_numbered_frames_by_value_and_refuses_clashing_names(tmp_path, weights):
    # a folder of frame_1 ... frame_10 ran frame_1, frame_10, frame_2, ... (plain name order)
    _, _, _, frames = _track_inputs(tmp_path)
    numbered = tmp_path / "numbered"
    numbered.mkdir()
    for f, n in enumerate((1, 2, 10, 11)):
        (numbered / f"frame_{n}.png").write_bytes((frames / f"{f:04d}.png").read_bytes())
    base = ["track", "--K", "150,150,79.5,59.5", "--mesh", str(tmp_path / "box.ply"), "--pose",
            str(tmp_path / "pose.txt"), "--iters", "1", "--weights", weights, "--device", "cpu", "--no-progress"]
    assert main([*base, "--frames", str(numbered), "--out", str(tmp_path / "n.jsonl")]) == 0
    assert main([*base, "--frames", str(frames), "--out", str(tmp_path / "f.jsonl")]) == 0
    got = [json.loads(x) for x in (tmp_path / "n.jsonl").read_text().splitlines()]
    want = [json.loads(x) for x in (tmp_path / "f.jsonl").read_text().splitlines()]
    assert [x["image"] for x in got] == ["frame_1.png", "frame_2.png", "frame_10.png", "frame_11.png"]
    assert [x["objects"] for x in got] == [x["objects"] for x in want]
    # two frames of one stem would write one overlay over the other
    (numbered / "frame_2.jpg").write_bytes((frames / "0001.png").read_bytes())
    with pytest.raises(SystemExit, match="^--overlay-dir: frames are named by their file, and two share 'frame_2'"):
        main([*base, "--frames", str(numbered), "--out", str(tmp_path / "n.jsonl"), "--overlay-dir",
              str(tmp_path / "ov")])
    assert not (tmp_path / "ov").exists()


def test_track_command_with_a_depth_variant_reads_each_frames_depth(tmp_path, weights, capsys):
    import torch

    from deepim_warp.network import load_model
    from deepim_warp.render import render
    from deepim_warp.tracking import Tracker

    mesh, K, T, frames = _track_inputs(tmp_path)
    rgb = weights
    weights = _depth_weights(tmp_path)
    depth = render([mesh], T[:, None], K, (120, 160), mesh_ids=torch.zeros(4, 1, dtype=torch.long)).depth[:, 0]
    (tmp_path / "depth").mkdir()
    mm = (depth * 1000).round().to(torch.int32).numpy().astype(np.uint16)
    for f in range(3):
        Image.fromarray(mm[f]).save(tmp_path / "depth" / f"{f:04d}.png")
    np.save(tmp_path / "depth" / "0003.npy", mm[3].astype(np.float32) / 1000)  # metres already
    args = ["track", "--frames", str(frames), "--K", "150,150,79.5,59.5", "--mesh", str(tmp_path / "box.ply"),
            "--pose", str(tmp_path / "pose.txt"), "--iters", "1", "--weights", weights, "--out",
            str(tmp_path / "t.jsonl"), "--device", "cpu", "--no-progress"]
    with pytest.raises(SystemExit, match="^--depth: depth.safetensors is a depth variant"):
        main(args)
    assert main([*args, "--depth", str(tmp_path / "depth")]) == 0
    lines = [json.loads(x) for x in (tmp_path / "t.jsonl").read_text().splitlines()]
    images = [np.asarray(Image.open(frames / f"{f:04d}.png").convert("RGB")) for f in range(4)]
    tracker = Tracker([mesh], K, T[:1].double(), model=load_model(weights), iters=1)
    for f, line in enumerate(lines):
        step = tracker.step(images[f], depth=torch.from_numpy(mm[f].astype(np.float32) / 1000))
        torch.testing.assert_close(torch.tensor(line["objects"][0]["pose"], dtype=torch.float64), step.T_co[0],
                                   atol=1e-6, rtol=0)
    # and the depth matters: read at the wrong scale, the poses move
    assert "note: --depth" not in capsys.readouterr().out
    assert main([*args, "--depth", str(tmp_path / "depth"), "--depth-scale", "0.002",
                 "--out", str(tmp_path / "scaled.jsonl")]) == 0
    assert "note: --depth" not in capsys.readouterr().out  # (2x: within what a note is for)
    assert main([*args, "--depth", str(tmp_path / "depth"), "--depth-scale", "1",
                 "--out", str(tmp_path / "metres.jsonl")]) == 0
    assert capsys.readouterr().out.count("is --depth-scale right?") == 1  # once, at the first frame
    scaled = [json.loads(x) for x in (tmp_path / "scaled.jsonl").read_text().splitlines()]
    moved = [np.abs(np.subtract(a["objects"][0]["pose"], b["objects"][0]["pose"])).max() for a, b in zip(scaled, lines)]
    assert min(moved) > 1e-5
    np.save(tmp_path / "depth" / "0002.npy", mm[2].astype(np.float32) / 1000)
    (tmp_path / "gap").mkdir()
    for extra, message in ((["--depth", str(tmp_path / "depth")], "--depth: frame 0002.png has 2 depth files"),
                           (["--depth", str(tmp_path / "gap")], r"--depth: no depth image .* for 4 frame\(s\)"),
                           (["--depth", str(tmp_path / "none")], "--depth: expected a folder"),
                           (["--depth", str(tmp_path / "gap"), "--depth-scale", "0"], "--depth-scale: expected")):
        with pytest.raises(SystemExit, match=message):
            main([*args, *extra])
    rgb_weights = [*args[:args.index("--weights") + 1], rgb, *args[args.index("--weights") + 2:]]
    (tmp_path / "depth" / "0002.npy").unlink()
    with pytest.raises(SystemExit, match="^--depth: given, but .* uses no depth"):
        main([*rgb_weights, "--depth", str(tmp_path / "depth")])


def test_track_command_names_an_unreadable_frame_and_keeps_the_frames_before(tmp_path, weights):
    _, _, _, frames = _track_inputs(tmp_path)
    (frames / "0002.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    with pytest.raises(SystemExit, match=r"^--frames: .*0002\.png: expected an image"):
        main(["track", "--frames", str(frames), "--K", "150,150,79.5,59.5", "--mesh", str(tmp_path / "box.ply"),
              "--pose", str(tmp_path / "pose.txt"), "--iters", "1", "--weights", weights, "--out",
              str(tmp_path / "t.jsonl"), "--device", "cpu", "--no-progress"])
    lines = [json.loads(x) for x in (tmp_path / "t.jsonl").read_text().splitlines()]
    assert [x["image"] for x in lines] == ["0000.png", "0001.png"]


def test_help_lists_every_subcommand(capsys):
    # track was missing from the command list at the top of --help
    from deepim_warp.cli import build_parser

    parser = build_parser()
    with pytest.raises(SystemExit):
        main(["--help"])
    listed = {line.split()[1] for line in capsys.readouterr().out.splitlines() if line.startswith("    deepim-warp ")}
    commands = next(a for a in parser._actions if a.dest == "command").choices
    assert listed == set(commands)


def test_every_weights_flag_names_the_environment_default():
    # eval's --weights help said "default: the bundled weights", but eval, like demo, refine and track, takes
    # $DEEPIM_WARP_WEIGHTS first (_weights_file)
    from deepim_warp.cli import build_parser

    commands = next(a for a in build_parser()._actions if a.dest == "command").choices
    helps = {name: a.help for name, sp in commands.items() for a in sp._actions if a.dest == "weights"}
    assert set(helps) == {"eval", "refine", "track", "demo"}
    for name, text in helps.items():
        assert "$DEEPIM_WARP_WEIGHTS" in text, name


def test_a_bad_device_or_a_mesh_file_trimesh_cannot_read_ends_the_command_naming_the_flag(tmp_path):
    # --device foo / cuda:x / meta ended in torch's RuntimeError traceback; a --mesh text file in trimesh's
    # NotImplementedError (file_type 'txt' not supported)
    (tmp_path / "notes.txt").write_text("not a mesh")
    small = ["render", "--height", "24", "--width", "32", "--views", "1", "--out", str(tmp_path / "r.png")]
    for device in ("foo", "", "cuda:x", "meta"):
        with pytest.raises(SystemExit, match=f"^--device: expected cpu, cuda, cuda:N or auto, got '{device}'$"):
            main([*small, "--device", device])
    for argv in (small, ["bop-export", str(tmp_path / "bop"), "--images", "1"]):
        with pytest.raises(SystemExit, match=r"^--mesh: .*notes\.txt: trimesh cannot read .*NotImplemented"):
            main([*argv, "--device", "cpu", "--mesh", str(tmp_path / "notes.txt")])
    assert not (tmp_path / "r.png").exists() and not (tmp_path / "bop").exists()


def test_an_output_that_cannot_be_written_is_refused_before_any_work(tmp_path, weights):
    # a folder as --out, an --out under a file, an empty --out, a render --out PIL cannot write: each ended in a
    # traceback (IsADirectoryError, FileExistsError, PIL's "unknown file extension", ...), some after the work and
    # after writing the command's other outputs (refine's JSON before its --overlay, render's folders)
    (tmp_path / "file.txt").write_text("in the way")
    (tmp_path / "folder").mkdir()
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "folder" / "0000.png")
    file, folder, under = str(tmp_path / "file.txt"), str(tmp_path / "folder"), str(tmp_path / "file.txt" / "x")
    new = str(tmp_path / "new")
    objects = ["--K", "150,150,79.5,59.5", "--mesh", str(tmp_path / "box.ply"), "--pose", str(tmp_path / "p.txt"),
               "--weights", weights, "--device", "cpu"]
    refine = ["refine", "--image", str(tmp_path / "folder" / "0000.png"), *objects]
    track = ["track", "--frames", folder, *objects]
    cases = [(["render", "--out", folder], f"--out: expected a file to write, got the folder {folder}$"),
             (["render", "--out", f"{new}/r.txt"], "--out: expected an image file name PIL writes"),
             (["render", "--out", ""], "--out: expected a file to write, got ''$"),
             (["render", "--out", f"{under}/r.png"], f"--out: cannot write .* {file} is a file, not a folder$"),
             (["bench", "--json", folder], "--json: expected a file to write, got the folder"),
             (["bop-export", file], f"out: expected a folder to write, got the file {file}$"),
             (["bop-export", "--out", ""], "--out: expected a folder to write, got ''$"),
             (["demo", "--out", f"{new}/demo"], "--out: expected a path ending in .png"),
             (["demo", "--out", f"{new}/d.png", "--json", folder], "--json: expected a file to write"),
             (["eval", "--weights", weights, "--out-dir", file], "--out-dir: expected a folder to write"),
             (["train", "--preset", "tiny", "--out-dir", f"{under}/run"], "--out-dir: cannot write"),
             (["train", "--preset", "tiny", "--out-dir", f"{new}/run", "--export-to", folder],
              "--export-to: expected a file"),
             (["assets", "pack", "--out", folder], "--out: expected a file to write, got the folder"),
             ([*refine, "--out", folder], "--out: expected a file to write"),
             ([*refine, "--out", f"{new}/r.json", "--overlay", f"{under}/r.png"], "--overlay: cannot write"),
             ([*track, "--out", folder], "--out: expected a file to write"),
             ([*track, "--out", f"{new}/t.jsonl", "--overlay-dir", file], "--overlay-dir: expected a folder")]
    for argv, message in cases:
        with pytest.raises(SystemExit, match=f"^{message}"):
            main(argv if argv[0] in ("refine", "track", "assets") else [*argv, "--device", "cpu"])
    assert not (tmp_path / "new").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["file.txt", "folder"]


def test_an_output_the_machine_refuses_at_write_time_ends_without_a_traceback(tmp_path, monkeypatch):
    # What a check up front cannot see (a full disk; /proc, which root may "write" by os.access) ended in an
    # OSError traceback from the write; now the command ends with the system's message, naming the path.
    def full_disk(args):
        raise OSError(28, "No space left on device", str(tmp_path / "r.png"))

    monkeypatch.setattr("deepim_warp.cli.cmd_render", full_disk)
    with pytest.raises(SystemExit, match=r"^deepim-warp: \[Errno 28\] No space left on device: '.*r\.png'$"):
        main(["render", "--out", str(tmp_path / "r.png")])
    if Path("/proc/self").is_dir():
        monkeypatch.undo()
        with pytest.raises(SystemExit, match=r"^(--out|deepim-warp): .*/proc/deepim"):
            main(["render", "--out", "/proc/deepim/r.png", "--height", "24", "--width", "32", "--device", "cpu"])


def test_counts_sizes_seeds_and_files_the_library_refuses_end_the_command_naming_the_flag(tmp_path, weights):
    # each ended in a traceback of the library's ValueError ("repeat: expected an int >= 1, got 0", numpy's
    # "expected non-negative integer" for a seed, ...) or of a torch error (render --views 0: torch.cat); eval
    # --iters 0 left its --out-dir behind, bop-export --seed -1 its models folder, and demo --objects -2 ran
    # with all but the last two objects
    (tmp_path / "notes.txt").write_text("not JSON, not weights")
    run, notes = str(tmp_path / "run"), str(tmp_path / "notes.txt")
    render = ["render", "--device", "cpu", "--height", "24", "--width", "32", "--views", "1", "--out", f"{run}/r.png"]
    bench = ["bench", "--device", "cpu", "--meshes", "box12", "--ops", "raster", "--repeat", "1"]
    bop = ["bop-export", f"{run}/bop", "--device", "cpu", "--height", "24", "--width", "32", "--images", "1"]
    demo = ["demo", "--device", "cpu", "--weights", weights, "--out", f"{run}/d.png"]
    ev = ["eval", "--device", "cpu", "--weights", weights, "--n", "1", "--splits", "seen", "--out-dir", run]
    train = ["train", "--preset", "tiny", "--device", "cpu", "--out-dir", run]
    pack = ["assets", "pack", "--out", f"{run}/a.npz", "--quiet"]
    cases = [([*render, "--views", "0"], "--views: expected an int >= 1, got 0"),
             ([*render, "--height", "0"], "--height / --width: expected an int >= 1, got 0"),
             ([*render, "--seed", "-1"], r"--seed: expected an int in \[0, 4294967295\], got -1"),
             ([*bench, "--repeat", "0"], "--repeat: expected an int >= 1, got 0"),
             ([*bench, "--batches", "0"], "--batches: expected an int >= 1, got 0"),
             ([*bench, "--objects", "-1"], "--objects: expected an int >= 1, got -1"),
             ([*bop, "--scenes", "0"], "--scenes: expected an int >= 1, got 0"),
             ([*bop, "--images", "-1"], "--images: expected an int >= 1, got -1"),
             ([*bop, "--seed", "-1"], "--seed: expected an int in"),
             ([*demo, "--iters", "0"], "--iters: expected an int >= 1, got 0"),
             ([*demo, "--objects", "-2"], "--objects: expected an int >= 1, got -2"),
             ([*demo, "--weights", notes], "--weights: .*notes.txt is not a safetensors file"),
             ([*ev, "--n", "0"], "--n: expected an int >= 1, got 0"),
             ([*ev, "--iters", "0"], "--iters: expected an int >= 1, got 0"),
             ([*ev, "--train-config", notes], "--train-config: not valid JSON"),
             ([*ev, "--train-config", str(tmp_path / "none.json")], "--train-config: no config file at"),
             ([*ev, "--bop", str(tmp_path / "nobop")], "--bop: no such BOP file: .*nobop"),
             ([*train, "--max-steps", "-1"], "--max-steps: expected an int >= 0, got -1"),
             ([*train, "--max-minutes", "nan"], "--max-minutes: expected None or a number > 0, got nan"),
             ([*pack, "--faces", "0"], "--faces: expected an int >= 4, got 0"),
             ([*pack, "--jpeg-quality", "1000"], r"--jpeg-quality: expected an int in \[1, 95\], got 1000"),
             ([*pack, "--bg-width", "0"], "--bg-height / --bg-width: expected an int >= 16, got 0")]
    for argv, message in cases:
        with pytest.raises(SystemExit, match=f"^{message}"):
            main(argv)
        assert not (tmp_path / "run").exists(), argv


def test_track_command_whose_first_frame_fails_leaves_no_output_behind(tmp_path, weights):
    # an unreadable first frame ended the command naming --frames, but left an empty --out file and an empty
    # --overlay-dir folder
    _, _, _, frames = _track_inputs(tmp_path)
    (frames / "0000.png").write_text("not an image")
    with pytest.raises(SystemExit, match=r"^--frames: .*0000\.png: expected an image"):
        main(["track", "--frames", str(frames), "--K", "150,150,79.5,59.5", "--mesh", str(tmp_path / "box.ply"),
              "--pose", str(tmp_path / "pose.txt"), "--iters", "1", "--weights", weights, "--out",
              str(tmp_path / "out" / "t.jsonl"), "--overlay-dir", str(tmp_path / "ov"), "--device", "cpu",
              "--no-progress"])
    assert not (tmp_path / "out").exists() and not (tmp_path / "ov").exists()


def test_a_folder_or_file_in_the_wrong_place_ends_the_command_naming_its_flag(tmp_path, weights):
    # the library's path checks raise IsADirectoryError / NotADirectoryError there (OSErrors the commands did
    # not catch): each ended in main's bare 'deepim-warp: path: ...' without the flag, where it had named it
    folder, file = tmp_path / "folder", tmp_path / "file.txt"
    folder.mkdir()
    file.write_text("not a dataset")
    root = tmp_path / "bop"
    assert main(["bop-export", str(root), "--device", "cpu", "--height", "48", "--width", "64", "--images", "1"]) == 0
    ev = ["eval", "--device", "cpu", "--weights", weights, "--out-dir", str(tmp_path / "ev"), "--no-progress"]
    cases = [([*ev, "--bop", str(file)], "--bop: root: expected a BOP dataset folder, got the file"),
             ([*ev, "--bop", str(root), "--bop-results", str(folder)], "--bop-results: expected a BOP results file, "
              "got the folder"),
             ([*ev, "--bop", str(root), "--bop-targets", str(folder)], "--bop-targets: targets: expected a BOP "
              "targets file, got the folder"),
             ([*ev, "--n", "1", "--assets", str(folder)], "--assets: expected an asset bundle file, got the folder"),
             (["demo", "--device", "cpu", "--out", str(tmp_path / "d.png"), "--assets", str(folder)],
              "--assets: expected an asset bundle file, got the folder"),
             (["assets", "symmetries", "--out", str(folder)], "--out: expected an asset bundle file, got the folder"),
             # bop_source's own arguments by their flags (were '--bop: obj_ids: ...'; --bop-max 0 evaluated nothing)
             ([*ev, "--bop", str(root), "--obj-ids", "9"], r"--obj-ids: expected ids listed in .*models_info\.json"),
             ([*ev, "--bop", str(root), "--bop-max", "0"], "--bop-max: expected an int >= 1, got 0"),
             (["render", "--device", "cpu", "--mesh", str(folder), "--out", str(tmp_path / "r.png")],
              "--mesh: .*folder: expected a mesh file, got the folder")]
    for argv, message in cases:
        with pytest.raises(SystemExit, match=f"^{message}"):
            main(argv)


def test_a_degraded_asset_source_is_a_note_not_a_python_warning(tmp_path, bundle, capsys):
    # eval (train, demo) on a bundle packed before symmetries were stored showed Python's warning line,
    # 'assets.py:1298: AssetSourceWarning: ...' and the source line under it; the commands print notes.
    with np.load(bundle) as z:
        arrays = {k: z[k] for k in z.files if not k.startswith("mesh_symmetr")}
    old = tmp_path / "old.npz"
    np.savez_compressed(old, **arrays)
    assert main(["eval", "--assets", str(old), "--splits", "seen", "--n", "1", "--out-dir", str(tmp_path / "e"),
                 "--no-progress"]) == 0
    out, err = capsys.readouterr()
    assert "note: " in out and "a bundle packed before symmetries were stored" in out
    assert "AssetSourceWarning" not in out + err and "warnings.warn" not in err


def test_pose_takes_a_bop_scene_gt_entry_of_one_object(tmp_path):
    # A scene_gt.json entry is a list of {cam_R_m2c, cam_t_m2c, obj_id}: one object's was refused with
    # "float() argument must be a string or a real number, not 'dict'"; several name the count.
    import torch

    from deepim_warp.cli import _pose

    R = [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
    gt = {"cam_R_m2c": R, "cam_t_m2c": [10.0, -20.0, 600.0], "obj_id": 5}
    (tmp_path / "one.json").write_text(json.dumps(gt))
    (tmp_path / "entry.json").write_text(json.dumps([gt]))
    (tmp_path / "two.json").write_text(json.dumps([gt, gt]))
    T = _pose(str(tmp_path / "one.json"))
    torch.testing.assert_close(T[:3, 3], torch.tensor([0.01, -0.02, 0.6], dtype=torch.float64))
    assert torch.equal(_pose(str(tmp_path / "entry.json")), T)
    with pytest.raises(SystemExit, match=r"^--pose: the JSON in .*two.json' holds 2 poses \(a BOP scene_gt entry\?\)"):
        _pose(str(tmp_path / "two.json"))
