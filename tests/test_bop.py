"""Tests of deepim_warp.bop: the dataset reader, the results CSV and the synthetic exporter."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from deepim_warp.bop import (
    RESULTS_HEADER,
    BopDataset,
    BopResult,
    export_synthetic_bop,
    read_bop_results,
    read_models_info,
    write_bop_results,
)
from deepim_warp.checks import ShapeError

H, W = 24, 32


def _rot(a: float, b: float) -> np.ndarray:
    ca, sa, cb, sb = math.cos(a), math.sin(a), math.cos(b), math.sin(b)
    Rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1.0]])
    Rx = np.array([[1.0, 0, 0], [0, cb, -sb], [0, sb, cb]])
    return Rz @ Rx


def _write_handmade(root: Path) -> dict:
    """A two-image BOP scene written by hand (no renderer), with known values to read back."""
    (root / "models").mkdir(parents=True)
    sym = np.eye(4)
    sym[:3, :3] = _rot(math.pi, 0.0)
    sym[:3, 3] = [0.0, 0.0, 20.0]  # mm
    info = {
        "1": {"diameter": 102.5, "min_x": -30.0, "min_y": -20.0, "min_z": -10.0,
              "size_x": 60.0, "size_y": 40.0, "size_z": 20.0,
              "symmetries_discrete": [sym.reshape(-1).tolist()]},
        "5": {"diameter": 80.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 5.0]}]},
    }
    (root / "models" / "models_info.json").write_text(json.dumps(info))
    (root / "camera.json").write_text(json.dumps({"fx": 50.0, "fy": 51.0, "cx": 15.5, "cy": 11.5,
                                                  "width": W, "height": H, "depth_scale": 0.1}))
    scene = root / "test" / "000002"
    for sub in ("rgb", "depth", "mask_visib"):
        (scene / sub).mkdir(parents=True)
    K = [50.0, 0.0, 15.5, 0.0, 51.0, 11.5, 0.0, 0.0, 1.0]
    cams = {"0": {"cam_K": K, "depth_scale": 0.1}, "3": {"cam_K": K, "depth_scale": 1.0}}
    R0, R1 = _rot(0.3, 0.2), _rot(-1.0, 0.5)
    gts = {
        "0": [{"cam_R_m2c": R0.reshape(-1).tolist(), "cam_t_m2c": [10.0, -20.0, 500.0], "obj_id": 1},
              {"cam_R_m2c": R1.reshape(-1).tolist(), "cam_t_m2c": [-30.0, 5.0, 700.0], "obj_id": 5}],
        "3": [{"cam_R_m2c": R1.reshape(-1).tolist(), "cam_t_m2c": [0.0, 0.0, 650.0], "obj_id": 5}],
    }
    infos = {
        "0": [{"bbox_visib": [3, 4, 10, 8], "visib_fract": 0.9}, {"bbox_visib": [1, 1, 5, 5], "visib_fract": 0.05}],
        "3": [{"bbox_visib": [2, 2, 6, 6], "visib_fract": 1.0}],
    }
    for name, data in (("scene_camera", cams), ("scene_gt", gts), ("scene_gt_info", infos)):
        (scene / f"{name}.json").write_text(json.dumps(data))
    rng = np.random.default_rng(0)
    rgb0 = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    Image.fromarray(rgb0).save(scene / "rgb" / "000000.png")
    rgb3 = np.full((H, W, 3), 200, dtype=np.uint8)
    Image.fromarray(rgb3).save(scene / "rgb" / "000003.jpg", quality=100)
    depth0 = rng.integers(0, 20000, (H, W)).astype(np.uint16)
    Image.fromarray(depth0).save(scene / "depth" / "000000.png")
    depth3 = np.full((H, W), 650, dtype=np.uint16)
    Image.fromarray(depth3).save(scene / "depth" / "000003.png")
    masks = {}
    for im_id, n in ((0, 2), (3, 1)):
        for g in range(n):
            m = np.zeros((H, W), dtype=np.uint8)
            m[g + 2 : g + 9, im_id + 3 : im_id + 12] = 255
            Image.fromarray(m).save(scene / "mask_visib" / f"{im_id:06d}_{g:06d}.png")
            masks[(im_id, g)] = m > 0
    return {"R0": R0, "R1": R1, "rgb0": rgb0, "depth0": depth0, "masks": masks}


def test_read_handmade_dataset(tmp_path):
    want = _write_handmade(tmp_path)
    ds = BopDataset(tmp_path, split="test")
    assert len(ds) == 3
    a = ds[0]
    assert (a["scene_id"], a["im_id"], a["gt_index"], a["obj_id"]) == (2, 0, 0, 1)
    assert a["image"].shape == (3, H, W) and a["image"].dtype == torch.float32
    torch.testing.assert_close(a["image"], torch.from_numpy(want["rgb0"]).permute(2, 0, 1).float() / 255)
    torch.testing.assert_close(a["K"], torch.tensor([[50.0, 0, 15.5], [0, 51.0, 11.5], [0, 0, 1]]))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = want["R0"], [0.010, -0.020, 0.500]
    torch.testing.assert_close(a["T_co"], torch.from_numpy(T).float())
    # depth: value * depth_scale (0.1) mm -> metres.
    torch.testing.assert_close(a["depth"][0], torch.from_numpy(want["depth0"].astype(np.float32) * 1e-4))
    assert a["depth"].shape == (1, H, W) and a["mask_visib"].shape == (1, H, W)
    assert torch.equal(a["mask_visib"][0] > 0, torch.from_numpy(want["masks"][(0, 0)]))
    torch.testing.assert_close(a["bbox_visib"], torch.tensor([3.0, 4.0, 10.0, 8.0]))
    assert a["visib_fract"] == 0.9 and a["diameter"] == pytest.approx(0.1025)
    c = ds[2]
    assert (c["im_id"], c["obj_id"]) == (3, 5)
    assert torch.allclose(c["depth"], torch.full((1, H, W), 0.65))  # depth_scale 1.0 for image 3
    assert (c["image"] - 200 / 255).abs().max() < 3 / 255  # the JPEG one
    assert ds.camera["fx"] == 50.0
    # Filters.
    assert [d["obj_id"] for d in BopDataset(tmp_path, obj_ids=[5])] == [5, 5]
    assert len(BopDataset(tmp_path, min_visib_fract=0.1)) == 2
    targets = tmp_path / "targets.json"
    targets.write_text(json.dumps([{"scene_id": 2, "im_id": 3, "obj_id": 5, "inst_count": 1}]))
    only = BopDataset(tmp_path, targets=targets, load_depth=False, load_mask=False)
    assert len(only) == 1 and "depth" not in only[0] and "mask_visib" not in only[0]
    # A DataLoader batches the items.
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=2)))
    assert batch["image"].shape == (2, 3, H, W) and batch["T_co"].shape == (2, 4, 4)


def test_read_models_info_units(tmp_path):
    _write_handmade(tmp_path)
    info = read_models_info(tmp_path / "models" / "models_info.json")
    assert sorted(info) == [1, 5]
    one = info[1]
    assert one["diameter"] == 102.5 and one["diameter_m"] == pytest.approx(0.1025)
    torch.testing.assert_close(one["extents_m"], torch.tensor([0.06, 0.04, 0.02]))
    torch.testing.assert_close(one["min_m"], torch.tensor([-0.03, -0.02, -0.01]))
    S = one["symmetries_discrete_m"]
    assert S.shape == (1, 4, 4)
    torch.testing.assert_close(S[0, :3, 3], torch.tensor([0.0, 0.0, 0.02]))
    torch.testing.assert_close(S[0, :3, :3], torch.from_numpy(_rot(math.pi, 0.0)).float())
    assert one["symmetries_continuous_m"] == []
    five = info[5]
    assert five["extents_m"] is None and five["symmetries_discrete_m"].shape == (0, 4, 4)
    cont = five["symmetries_continuous_m"][0]
    torch.testing.assert_close(cont["offset_m"], torch.tensor([0.0, 0.0, 0.005]))


@pytest.mark.parametrize(
    "victim",
    ["models/models_info.json", "test/000002/scene_gt.json", "test/000002/scene_camera.json",
     "test/000002/scene_gt_info.json"],
)
def test_missing_json_files_are_named(tmp_path, victim):
    _write_handmade(tmp_path)
    (tmp_path / victim).unlink()
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / victim))):
        BopDataset(tmp_path)


@pytest.mark.parametrize(
    ("victim", "index"),
    [("test/000002/depth/000000.png", 0), ("test/000002/mask_visib/000000_000001.png", 1),
     ("test/000002/rgb/000003.jpg", 2)],
)
def test_missing_images_are_named(tmp_path, victim, index):
    _write_handmade(tmp_path)
    (tmp_path / victim).unlink()
    ds = BopDataset(tmp_path)
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / victim).replace(".jpg", ".png"))):
        ds[index]


def test_missing_split_is_named(tmp_path):
    _write_handmade(tmp_path)
    with pytest.raises(FileNotFoundError, match=re.escape(str(tmp_path / "train_pbr"))):
        BopDataset(tmp_path, split="train_pbr")


def test_unknown_obj_ids_are_named(tmp_path):
    _write_handmade(tmp_path)
    with pytest.raises(ValueError, match=r"obj_ids.*\[99\]"):
        BopDataset(tmp_path, obj_ids=[1, 99])
    gt_path = tmp_path / "test" / "000002" / "scene_gt.json"
    gt = json.loads(gt_path.read_text())
    gt["3"][0]["obj_id"] = 42
    gt_path.write_text(json.dumps(gt))
    with pytest.raises(ValueError, match="obj_id 42"):
        BopDataset(tmp_path)


def test_unknown_obj_id_in_scene_raises_even_with_filter(tmp_path):
    _write_handmade(tmp_path)
    gt_path = tmp_path / "test" / "000002" / "scene_gt.json"
    gt = json.loads(gt_path.read_text())
    gt["3"][0]["obj_id"] = 42
    gt_path.write_text(json.dumps(gt))
    with pytest.raises(ValueError, match="obj_id 42"):
        BopDataset(tmp_path, obj_ids=[1])


def test_paths_that_are_not_what_is_expected_are_named(tmp_path):
    # None came to pathlib's bare TypeError; a file as root (or a folder as targets) read as a missing
    # models_info.json under it (or a missing targets file); a folder as the results file to read as "no such
    # file", and to write in os.replace's IsADirectoryError naming the temporary
    _write_handmade(tmp_path / "ds")
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(TypeError, match=r"^root: expected a BOP dataset folder path \(str or os.PathLike\), got None$"):
        BopDataset(None)
    with pytest.raises(NotADirectoryError, match="^root: expected a BOP dataset folder, got the file .*file.txt$"):
        BopDataset(tmp_path / "file.txt")
    with pytest.raises(IsADirectoryError, match="^targets: expected a BOP targets file, got the folder"):
        BopDataset(tmp_path / "ds", targets=tmp_path)
    with pytest.raises(ValueError, match="^split: expected a folder name"):
        BopDataset(tmp_path / "ds", split=None)
    rows = [BopResult(1, 2, 3, 0.5, torch.eye(4))]
    for path, error, message in [
            (None, ValueError, r"^path: expected a file path \(str or os.PathLike\), got None$"),
            (tmp_path, IsADirectoryError, f"^path: expected a file to write, got the folder {tmp_path}$"),
            (tmp_path / "file.txt" / "r.csv", NotADirectoryError, "^path: cannot write .*is a file, not a folder$")]:
        with pytest.raises(error, match=message):
            write_bop_results(path, rows)
    with pytest.raises(IsADirectoryError, match=f"^path: expected a BOP results file, got the folder {tmp_path}$"):
        read_bop_results(tmp_path)
    with pytest.raises(TypeError, match="^path: expected a file path"):
        read_bop_results(None)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "file.txt"]


def _random_pose(gen: torch.Generator) -> torch.Tensor:
    q = torch.randn(4, generator=gen, dtype=torch.float64)
    w, x, y, z = (q / q.norm()).tolist()
    R = torch.tensor([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = R
    T[:3, 3] = torch.randn(3, generator=gen, dtype=torch.float64) * 0.1 + torch.tensor([0, 0, 0.8])
    return T.float()


def test_results_csv_round_trips(tmp_path, gen):
    rows = [
        BopResult(scene_id=s, im_id=i, obj_id=o, score=float(torch.rand(1, generator=gen)),
                  T_co=_random_pose(gen), time=t)
        for s, i, o, t in [(1, 0, 5, 0.125), (1, 0, 6, 0.125), (48, 1234, 21, -1.0)]
    ]
    path = write_bop_results(tmp_path / "res" / "deepim_lm-test.csv", rows)
    text = path.read_text().splitlines()
    assert text[0] == RESULTS_HEADER and len(text) == 4
    # The file itself holds R row-major and t in millimetres.
    fields = text[1].split(",")
    R = np.array([float(x) for x in fields[4].split()]).reshape(3, 3)
    t = np.array([float(x) for x in fields[5].split()])
    np.testing.assert_allclose(R, rows[0].T_co[:3, :3].double().numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(t, rows[0].T_co[:3, 3].double().numpy() * 1000, rtol=1e-12)
    back = read_bop_results(path)
    assert len(back) == 3
    for a, b in zip(rows, back):
        assert (a.scene_id, a.im_id, a.obj_id, a.score, a.time) == (b.scene_id, b.im_id, b.obj_id, b.score, b.time)
        assert b.T_co.dtype == torch.float32 and torch.equal(a.T_co, b.T_co)
    back64 = read_bop_results(path, dtype=torch.float64)
    torch.testing.assert_close(back64[2].T_co, rows[2].T_co.double(), rtol=1e-12, atol=1e-12)


def test_results_csv_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        read_bop_results(tmp_path / "nope.csv")
    with pytest.raises(ShapeError, match=r"rows\[0\].T_co"):
        write_bop_results(tmp_path / "a.csv", [BopResult(1, 2, 3, 0.5, torch.eye(3))])
    bad = tmp_path / "bad.csv"
    bad.write_text(RESULTS_HEADER + "\n1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 500,-1\n1,2,3,0.5,1 0 0,0 0 500,-1\n")
    with pytest.raises(ValueError, match="bad.csv:3"):
        read_bop_results(bad)
    bad.write_text("scene,im\n")
    with pytest.raises(ValueError, match="header"):
        read_bop_results(bad)


def test_results_rows_that_are_not_rows_are_named(tmp_path):
    # a dict row or one without a field ended in an AttributeError; an id of 1.5 or True was written as 1, -1 as
    # -1; a score of None or "x" came to float()'s bare error; a complex T_co lost its imaginary part (a warning);
    # a scaled or reflected R and a transposed pose (t in the last row) were written as they were
    eye, scaled, mirrored, transposed = torch.eye(4), torch.eye(4), torch.eye(4), torch.eye(4)
    scaled[0, 0], mirrored[0, 0], transposed[3, :3] = 2.0, -1.0, torch.tensor([0.0, 0.0, 0.5])
    good = BopResult(1, 2, 3, 0.5, eye)
    cases = [({"scene_id": 1}, ValueError, r"rows\[1\]: expected a BopResult .* got dict without scene_id"),
             (BopResult(1.5, 2, 3, 0.5, eye), TypeError, r"rows\[1\].scene_id: expected an int >= 0, got 1.5"),
             (BopResult(1, True, 3, 0.5, eye), TypeError, r"rows\[1\].im_id: expected an int >= 0, got True"),
             (BopResult(1, 2, -1, 0.5, eye), ValueError, r"rows\[1\].obj_id: expected an int >= 0, got -1"),
             (BopResult(1, 2, 3, None, eye), ValueError, r"rows\[1\].score: expected a finite number, got None"),
             (BopResult(1, 2, 3, 0.5, eye, "x"), ValueError, r"rows\[1\].time: expected a finite number, got 'x'"),
             (BopResult(1, 2, 3, 0.5, None), TypeError, r"rows\[1\].T_co: expected a \(4, 4\) tensor or array"),
             (BopResult(1, 2, 3, 0.5, eye.to(torch.complex64)), TypeError, r"rows\[1\].T_co: expected a real"),
             (BopResult(1, 2, 3, 0.5, scaled), ValueError, r"rows\[1\].T_co\[:3, :3\]: expected rotation"),
             (BopResult(1, 2, 3, 0.5, mirrored), ValueError, r"rows\[1\].T_co\[:3, :3\]: expected rotation"),
             (BopResult(1, 2, 3, 0.5, transposed), ValueError, r"rows\[1\].T_co: expected the last row")]
    for row, error, message in cases:
        with pytest.raises(error, match=f"^{message}"):
            write_bop_results(tmp_path / "r.csv", [good, row])
    with pytest.raises(TypeError, match="^rows: expected an iterable of BopResult, got BopResult$"):
        write_bop_results(tmp_path / "r.csv", good)
    assert not list(tmp_path.iterdir())
    # numpy ids and one-element tensors still write as they did
    T64 = np.eye(4)
    write_bop_results(tmp_path / "r.csv", [BopResult(np.int64(1), 2, 3, torch.tensor(0.5), T64, np.float32(0.25))])
    assert read_bop_results(tmp_path / "r.csv")[0].score == 0.5


def test_results_files_with_bad_lines_name_the_file_and_line(tmp_path):
    # NaN anywhere and a non-rotation R were read as they were; a binary file ended in a bare UnicodeDecodeError
    good = "1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 500,-1"
    path = tmp_path / "r.csv"
    cases = [("1,2,3,nan,1 0 0 0 1 0 0 0 1,0 0 500,-1", "score: expected a finite number, got 'nan'"),
             ("1,2,3,0.5,1 0 0 0 1 0 0 0 nan,0 0 500,-1", "R: expected 9 finite numbers"),
             ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 inf 500,-1", "t: expected 3 finite numbers"),
             ("1,2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 500,nan", "time: expected a finite number"),
             ("1,2,3,0.5,2 0 0 0 1 0 0 0 1,0 0 500,-1", r"R: expected rotation matrices"),
             ("1,2,3,0.5,1 0 0 0 1 0 0 0 -1,0 0 500,-1", r"R: expected rotation matrices"),
             ("1,-2,3,0.5,1 0 0 0 1 0 0 0 1,0 0 500,-1", "im_id: expected an int >= 0, got -2"),
             ("1,2,3.5,0.5,1 0 0 0 1 0 0 0 1,0 0 500,-1", "obj_id: expected an int >= 0, got '3.5'")]
    for line, message in cases:
        path.write_text(f"{RESULTS_HEADER}\n{good}\n\n{line}\n")
        with pytest.raises(ValueError, match=f"^{re.escape(str(path))}:4: {message}"):
            read_bop_results(path)
    path.write_bytes(f"{RESULTS_HEADER}\n{good}\n".encode() + b"\xff\xfe\n")
    with pytest.raises(ValueError, match=f"^{re.escape(str(path))}:3: expected UTF-8 text"):
        read_bop_results(path)
    path.write_text(f"{RESULTS_HEADER}\r\n{good}\r\n")  # as before: \r\n line ends read
    assert len(read_bop_results(path)) == 1
    with pytest.raises(ValueError, match="^dtype: expected a floating-point torch.dtype"):
        read_bop_results(path, dtype=torch.int64)


def test_results_with_r_rounded_to_three_decimals_or_from_16_bit_poses_read_and_write(tmp_path):
    # the rotation check (1e-3) refused a file whose R another tool rounded to three decimals (up to about 1.7e-3
    # off; the file had read), and a bfloat16 T_co (about 6e-3 off; it had been written)
    from deepim_warp.geometry import euler_to_rotation_matrix

    g = torch.Generator().manual_seed(0)
    R = euler_to_rotation_matrix((torch.rand(500, 3, generator=g, dtype=torch.float64) - 0.5) * 6.3)
    path = tmp_path / "r.csv"
    lines = [f"1,{i},3,0.5,{' '.join(f'{v:.3f}' for v in r.reshape(-1).tolist())},0 0 500,-1" for i, r in enumerate(R)]
    path.write_text("\n".join([RESULTS_HEADER, *lines]) + "\n")
    rows = read_bop_results(path, dtype=torch.float64)
    assert len(rows) == 500 and (rows[7].T_co[:3, :3] - R[7]).abs().max() <= 5e-4
    for dtype in (torch.float16, torch.bfloat16):
        T = torch.eye(4, dtype=torch.float64).repeat(500, 1, 1)
        T[:, :3, :3] = R
        write_bop_results(path, [BopResult(1, i, 3, 0.5, t.to(dtype)) for i, t in enumerate(T)])
        assert len(read_bop_results(path)) == 500
    scaled = torch.eye(4)
    scaled[:3, :3] *= 1.02  # still no rotation, from a file or a 16-bit pose
    R_text = " ".join(map(str, scaled[:3, :3].reshape(-1).tolist()))
    path.write_text(f"{RESULTS_HEADER}\n1,2,3,0.5,{R_text},0 0 500,-1\n")
    with pytest.raises(ValueError, match="R: expected rotation matrices"):
        read_bop_results(path)
    with pytest.raises(ValueError, match=r"rows\[0\].T_co\[:3, :3\]: expected rotation matrices"):
        write_bop_results(path, [BopResult(1, 2, 3, 0.5, scaled.to(torch.bfloat16))])


# ------------------------------------------------------------------------------------- export (renders)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from deepim_warp.mesh import make_box, make_sphere

    meshes = [(3, make_box((0.12, 0.08, 0.05), color=(0.8, 0.3, 0.2))), (7, make_sphere(0.04, subdivisions=2))]
    root = tmp_path_factory.mktemp("bop") / "synth"
    export_synthetic_bop(root, meshes, n_scenes=2, n_images_per_scene=3, size=(60, 80), seed=3,
                         objects_per_image=(2, 3), depth_range=(0.5, 0.7), progress=False)
    return root, dict(meshes)


def test_export_writes_the_bop_layout(exported):
    root, meshes = exported
    for rel in ("camera.json", "test_targets_bop19.json", "models/models_info.json", "models/obj_000003.ply",
                "models/obj_000007.ply", "test/000001/scene_gt.json", "test/000002/scene_gt_info.json",
                "test/000002/rgb/000002.png", "test/000001/depth/000000.png", "test/000001/mask/000000_000001.png"):
        assert (root / rel).is_file(), rel
    depth = np.array(Image.open(root / "test/000001/depth/000000.png"))
    assert depth.dtype == np.uint16 and depth.shape == (60, 80)
    info = read_models_info(root / "models/models_info.json")
    assert info[3]["diameter"] == pytest.approx(meshes[3].diameter * 1000, rel=1e-6)
    torch.testing.assert_close(info[3]["extents_m"], torch.tensor([0.12, 0.08, 0.05]))


def test_export_is_deterministic(exported, tmp_path):
    root, meshes = exported
    again = export_synthetic_bop(tmp_path / "again", list(meshes.items()), n_scenes=1, n_images_per_scene=3,
                                 size=(60, 80), seed=3, objects_per_image=(2, 3), depth_range=(0.5, 0.7),
                                 progress=False)
    a = (root / "test/000001/scene_gt.json").read_text()
    b = (again / "test/000001/scene_gt.json").read_text()
    assert a == b
    assert np.array_equal(np.array(Image.open(root / "test/000001/rgb/000001.png")),
                          np.array(Image.open(again / "test/000001/rgb/000001.png")))


def test_export_reads_back_consistently(exported):
    """Poses, intrinsics, depth units and masks read back agree with re-rendering the object."""
    from deepim_warp.render import render

    root, meshes = exported
    ds = BopDataset(root)
    gts = [json.loads((root / f"test/{s:06d}/scene_gt.json").read_text()) for s in (1, 2)]
    gt_count = sum(len(v) for g in gts for v in g.values())
    assert len(ds) == gt_count >= 12
    cam = json.loads((root / "camera.json").read_text())
    seen_occlusion = False
    for item in ds:
        K = item["K"]
        torch.testing.assert_close(K, torch.tensor([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1.0]]))
        T = item["T_co"]
        assert T[2, 3] > 0.49 and T[2, 3] < 0.71
        alone = render(meshes[item["obj_id"]], T[None], K, (60, 80))
        full = alone.mask[0, 0] > 0.5
        visib = item["mask_visib"][0] > 0.5
        scene_dir = root / "test" / f"{item['scene_id']:06d}"
        mask_file = np.array(Image.open(scene_dir / "mask" / f"{item['im_id']:06d}_{item['gt_index']:06d}.png")) > 0
        assert torch.equal(full, torch.from_numpy(mask_file))
        assert not (visib & ~full).any()  # visible part inside the full silhouette
        assert item["visib_fract"] == pytest.approx(visib.sum().item() / max(full.sum().item(), 1))
        seen_occlusion |= bool(item["visib_fract"] < 0.999 and visib.any())
        if visib.any():
            # Where the object is visible, the stored depth is its depth, to the 0.1 mm quantisation.
            err = (item["depth"][0][visib] - alone.depth[0, 0][visib]).abs().max()
            assert err < 0.06e-3, err
            assert (item["image"][:, visib].sum(0) > 0).all()  # lit object pixels
            x, y, w, h = item["bbox_visib"].tolist()
            ys, xs = torch.nonzero(visib, as_tuple=True)
            assert (x, y, w, h) == (xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1)
    assert seen_occlusion
    # The models read back (mm PLY -> metres) match the meshes.
    for obj_id, mesh in meshes.items():
        back = ds.mesh(obj_id)
        torch.testing.assert_close(back.vertices, mesh.vertices, atol=1e-6, rtol=0)
        assert torch.equal(back.faces, mesh.faces)


def test_export_bad_arguments(tmp_path):
    from deepim_warp.mesh import make_box

    box = make_box()
    with pytest.raises(ValueError, match="meshes"):
        export_synthetic_bop(tmp_path, [(1, box), (1, box)], progress=False)
    with pytest.raises(ValueError, match="objects_per_image"):
        export_synthetic_bop(tmp_path, [(1, box)], objects_per_image=(3, 1), progress=False)
    with pytest.raises(ValueError, match="depth_scale"):
        export_synthetic_bop(tmp_path, [(1, box)], n_images_per_scene=1, size=(40, 40), depth_scale=0.01,
                             depth_range=(0.8, 0.9), progress=False)
