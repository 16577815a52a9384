"""The README's Python examples run as written, on stand-in files of the names they use."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import torch
import trimesh
from PIL import Image

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks() -> list[str]:
    return re.findall(r"^```python\n(.*?)^```", README.read_text(), flags=re.S | re.M)


def _write_stand_ins(K: np.ndarray, T_true: np.ndarray, T_init: np.ndarray, T_frames: list[np.ndarray]) -> None:
    """``obj_000005.ply`` (a 60 x 40 x 90 mm box, millimetres, a colour per corner), ``rgb.png`` (that box
    at ``T_true`` on grey), ``pose0.txt`` (``T_init``, row-major) and ``frames/frame_0001.png``, ... (the box
    at each of ``T_frames``)."""
    from deepim_warp.mesh import load_mesh
    from deepim_warp.render import render

    box = trimesh.creation.box(extents=(60.0, 40.0, 90.0))
    corners = (box.vertices > 0).astype(int) @ np.array([1, 2, 4])  # 0..7, one colour per corner
    palette = np.array([[230, 40, 40], [40, 200, 60], [40, 70, 230], [230, 200, 40],
                        [200, 60, 200], [40, 200, 210], [250, 250, 250], [60, 60, 60]])
    box.visual.vertex_colors = np.c_[palette[corners], np.full(8, 255)].astype(np.uint8)
    box.export("obj_000005.ply")
    mesh = load_mesh("obj_000005.ply", units="mm")
    Path("frames").mkdir()
    for path, T in [("rgb.png", T_true)] + [(f"frames/frame_{i + 1:04d}.png", T) for i, T in enumerate(T_frames)]:
        out = render(mesh, torch.as_tensor(T, dtype=torch.float32)[None], torch.as_tensor(K, dtype=torch.float32),
                     size=(480, 640))
        rgb = torch.where(out.mask > 0, out.rgb, torch.full_like(out.rgb, 0.45))[0]
        Image.fromarray((rgb.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(path)
    np.savetxt("pose0.txt", T_init.reshape(1, 16))


def test_the_readme_has_the_examples_this_test_runs():
    blocks = _python_blocks()
    assert len(blocks) == 3, "a new Python example in the README: give it its stand-ins here"
    assert 'load_mesh("obj_000005.ply"' in blocks[0] and "refine(image, K, mesh, pose0" in blocks[1]
    assert 'Path("frames").glob("*.png")' in blocks[2] and "tracker.step(" in blocks[2]


def test_readme_python_examples_run_as_written(tmp_path, monkeypatch):
    from deepim_warp.geometry import euler_to_rotation_matrix

    monkeypatch.chdir(tmp_path)
    torch.manual_seed(0)
    K = np.array([[572.4, 0, 325.3], [0, 573.6, 242.0], [0, 0, 1]])
    T_true = np.eye(4)
    T_true[:3, :3] = euler_to_rotation_matrix(torch.tensor([0.5, -0.4, 0.3], dtype=torch.float64)).numpy()
    T_true[:3, 3] = (0.02, -0.01, 0.6)
    T_init = T_true.copy()
    T_init[:3, :3] = euler_to_rotation_matrix(torch.tensor([0.1, -0.08, 0.06], dtype=torch.float64)).numpy() \
        @ T_true[:3, :3]
    T_init[:3, 3] += (0.01, -0.008, 0.03)
    # three frames: the box moves 1 cm a frame and turns 3 degrees about z
    T_frames = []
    for i in range(1, 4):
        T = T_true.copy()
        T[:3, :3] = euler_to_rotation_matrix(torch.tensor([0.0, 0.0, 0.05 * i], dtype=torch.float64)).numpy() \
            @ T_true[:3, :3]
        T[:3, 3] += (0.01 * i, 0.0, 0.0)
        T_frames.append(T)
    _write_stand_ins(K, T_true, T_init, T_frames)

    ns: dict = {}
    for i, code in enumerate(_python_blocks()):
        exec(compile(code, f"README.md, Python example {i + 1}", "exec"), ns)
    # the render example: the shapes its comment states
    out = ns["out"]
    assert out.rgb.shape == (1, 3, 480, 640) and out.depth.shape == out.mask.shape == (1, 1, 480, 640)
    # the refine example: a (4, 4) numpy pose, closer to the truth than pose0 (ADD over the box's points)
    T_co, res = ns["T_co"], ns["res"]
    assert isinstance(T_co, np.ndarray) and T_co.shape == (4, 4) and not bool(res.outside)
    pts = ns["mesh"].points.double().numpy()
    add = lambda T, T_ref=T_true: np.linalg.norm(pts @ (T[:3, :3] - T_ref[:3, :3]).T + T[:3, 3] - T_ref[:3, 3],
                                                 axis=1).mean()
    assert add(T_co) < 0.5 * add(T_init), (add(T_init), add(T_co))
    picture = np.asarray(Image.open("refined.png"))
    assert picture.shape == (480, 640, 3) and (picture == [255, 0, 0]).all(-1).sum() > 100
    # the tracking example: it followed the box to the last frame
    step = ns["step"]
    assert ns["path"].name == "frame_0003.png" and step.index == 2 and not bool(step.lost)
    # closer to the last frame's pose than the first refined pose, left where it was, is (3 cm and 9 degrees away)
    tracked, stale = add(step.T_co.numpy(), T_frames[-1]), add(T_co, T_frames[-1])
    assert tracked < 0.5 * stale, (tracked, stale)
