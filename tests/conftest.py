"""Shared fixtures: the device under test (CPU always, CUDA where present) and seeded generators."""

from __future__ import annotations

import contextlib
import os
import traceback
import warnings
from collections.abc import Iterator

import pytest
import torch


def _warp_cpu() -> bool:
    """warp can compile CPU kernels (a CUDA-only warp install, as on some GPU hosts, cannot)."""
    import warp as wp

    from deepim_warp import warp_runtime  # noqa: F401  (quiet warp before it initialises)

    wp.init()
    return wp.is_cpu_available()


_DEVICES = (["cpu"] if _warp_cpu() else []) + (["cuda"] if torch.cuda.is_available() else [])


def pytest_collection_modifyitems(config, items):
    """Deselect tests marked ``slow`` unless DEEPIM_SLOW=1 (the default run stays lean but real)."""
    if os.environ.get("DEEPIM_SLOW") == "1":
        return
    skip = pytest.mark.skip(reason="slow test: set DEEPIM_SLOW=1 to run it")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def cpu_warp() -> None:
    """Skips the test where warp has no CPU kernels (a CUDA-only build, as on some GPU hosts)."""
    if "cpu" not in _DEVICES:
        pytest.skip("warp has no CPU kernels here (CUDA-only build)")


@pytest.fixture(scope="session")
def bundle(cpu_warp) -> str:
    """Path of the small asset bundle that ships inside the package (its tests render on the CPU)."""
    from deepim_warp.training.assets import demo_assets_path

    return str(demo_assets_path())


@pytest.fixture(scope="session")
def sym_bundle(bundle, tmp_path_factory) -> tuple[str, int, torch.Tensor]:
    """The demo bundle with 36 turns about z (through its vertex centroid) given to object 1, a training object
    (005_tomato_soup_can, near enough to round): ``(path, object index, (36, 4, 4) float32 turns)``."""
    import math

    import numpy as np
    from deepim_warp.training.assets import load_assets

    from deepim_warp.geometry import euler_to_rotation_matrix

    with np.load(bundle) as z:
        arrays = {k: z[k] for k in z.files}
    meshes = load_assets(bundle).meshes
    c = meshes[1].vertices.double().mean(0)
    turns = np.tile(np.eye(4), (36, 1, 1))
    for k in range(36):
        R = euler_to_rotation_matrix(torch.tensor([0.0, 0.0, 2 * math.pi * k / 36], dtype=torch.float64))
        turns[k, :3, :3], turns[k, :3, 3] = R.numpy(), (c - R @ c).numpy()
    sets = [np.eye(4)[None] if i != 1 else turns for i in range(len(meshes))]
    arrays["mesh_symmetries"] = np.concatenate(sets).astype(np.float32)
    arrays["mesh_symmetry_offsets"] = np.concatenate([[0], np.cumsum([len(x) for x in sets])]).astype(np.int64)
    path = tmp_path_factory.mktemp("sym_bundle") / "sym.npz"
    np.savez_compressed(path, **arrays)
    return str(path), 1, torch.from_numpy(turns).float()


@pytest.fixture
def user_mesh_files(tmp_path) -> list[str]:
    """Two mesh files of "your own" objects, in millimetres and away from their files' origins: ``bracket.ply``, a
    40 x 20 x 10 mm box centred at (100, 0, 30) mm with red vertex colours (12 faces), and ``knob.obj``, an
    ellipsoid of 60 x 45 x 30 mm centred at (0, 0, -20) mm with no colours at all (5120 faces; not a sphere,
    whose every axis the packer's symmetry finder would try)."""
    import numpy as np
    import trimesh

    box = trimesh.creation.box(extents=(40.0, 20.0, 10.0))
    box.apply_translation((100.0, 0.0, 30.0))
    box.visual.vertex_colors = np.tile([255, 0, 0, 255], (len(box.vertices), 1)).astype(np.uint8)
    knob = trimesh.creation.icosphere(subdivisions=4, radius=30.0)
    knob.apply_scale((1.0, 0.75, 0.5))
    knob.apply_translation((0.0, 0.0, -20.0))
    paths = [str(tmp_path / "bracket.ply"), str(tmp_path / "knob.obj")]
    box.export(paths[0])
    knob.export(paths[1])
    return paths


@pytest.fixture
def textured_glb_with_factor(tmp_path):
    """A sphere whose PBR base colour texture is (200, 100, 255) on the image's left half, mapped to x < 0, and
    (50, 250, 10) on the right, with baseColorFactor (128, 255, 51) / 255; returns the two halves' albedo that
    glTF defines, texel times factor, (2, 3) in [0, 1], with the file's path."""
    import numpy as np
    import trimesh
    from PIL import Image

    s = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    uv = np.stack([np.where(s.vertices[:, 0] < 0, 0.25, 0.75), np.full(len(s.vertices), 0.5)], 1)
    img = np.zeros((8, 16, 3), np.uint8)
    img[:, :8], img[:, 8:] = [200, 100, 255], [50, 250, 10]
    factor = np.array([128, 255, 51, 255], np.uint8)
    mat = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(img), baseColorFactor=factor)
    visual = trimesh.visual.TextureVisuals(uv=uv, material=mat)
    path = str(tmp_path / "factor.glb")
    trimesh.Trimesh(s.vertices, s.faces, visual=visual, process=False).export(path)
    return path, np.array([[200, 100, 255], [50, 250, 10]]) / 255 * factor[:3] / 255


@pytest.fixture(scope="session")
def weights(tmp_path_factory) -> str:
    """A tiny randomly initialised network file whose pose heads are perturbed, so refinement moves the
    poses (untrained: the tests that use it check plumbing, never accuracy)."""
    from deepim_warp.network import DeepIMNet, NetworkConfig, save_model

    torch.manual_seed(0)
    net = DeepIMNet(NetworkConfig(width_mult=0.125, input_size=(64, 64), aux_heads=False))
    with torch.no_grad():
        net.quat_head.weight.normal_(0, 1e-3)
        net.trans_head.weight.normal_(0, 1e-3)
    return str(save_model(net, tmp_path_factory.mktemp("weights") / "tiny.safetensors"))


@pytest.fixture(params=_DEVICES)
def device(request) -> torch.device:
    """Each test that takes ``device`` runs on CPU and, when a GPU is present, on CUDA."""
    return torch.device(request.param)


@pytest.fixture
def cuda_device() -> torch.device:
    """A CUDA device, or the test is skipped."""
    if not torch.cuda.is_available():
        pytest.skip("needs a CUDA device")
    return torch.device("cuda")


@contextlib.contextmanager
def _sync_sites() -> Iterator[list[str]]:
    """Where the host waits for the GPU inside the block: torch's sync debug mode warns at each synchronising
    call (a read back, a nonzero(), a blocking host-to-device copy); each warning's project frames, innermost
    first, become one entry of the yielded list, so a failure names every site, not only the first."""
    sites: list[str] = []

    def show(message, category, filename, lineno, file=None, line=None):
        if "called a synchronizing" not in str(message):  # not set_sync_debug_mode's own "prototype" notice
            return
        frames = [f for f in traceback.extract_stack()[:-1]
                  if any(f"/{d}/" in f.filename for d in ("deepim_warp", "training", "kernels"))]
        sites.append(" <- ".join(f"{'/'.join(f.filename.split('/')[-2:])}:{f.lineno} {f.name}"
                                 for f in reversed(frames[-4:])) or f"{filename}:{lineno}")

    torch.cuda.synchronize()
    with warnings.catch_warnings():  # restores showwarning and the filters on exit
        warnings.simplefilter("always")
        warnings.showwarning = show
        torch.cuda.set_sync_debug_mode("warn")
        try:
            yield sites
        finally:
            torch.cuda.set_sync_debug_mode("default")


@pytest.fixture
def cuda_sync_sites(cuda_device):
    """A context manager that yields the list of the places where the code inside it made the host wait for the
    GPU (see :func:`_sync_sites`)."""
    return _sync_sites


@pytest.fixture
def gen() -> torch.Generator:
    """A seeded CPU generator: tests draw their random inputs from it so failures reproduce."""
    return torch.Generator().manual_seed(1234)
