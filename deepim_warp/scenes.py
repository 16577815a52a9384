"""The built-in scene: procedural, vertex-coloured objects that ship with the code (no files, no downloads).

Used by ``deepim-warp render`` and ``deepim-warp bop-export`` when no meshes are given, and as a quick
test scene. Objects are hand-held sized (4 to 12 cm) and placed 0.5 to 0.8 m in front of the camera.
"""

from __future__ import annotations

import numpy as np
import torch
import trimesh
from scipy.spatial.transform import Rotation

from deepim_warp.checks import check_int, check_int_pair
from deepim_warp.mesh import Mesh, mesh_from_trimesh

__all__ = ["builtin_meshes", "builtin_scene", "colorize_instances", "default_intrinsics", "depth_to_image"]


def _coloured(tm: trimesh.Trimesh, name: str, base: tuple[float, float, float]) -> Mesh:
    """Vertex colours: the base colour shaded along the object's height, so rotations are visible."""
    v = np.asarray(tm.vertices)
    h = (v[:, 2] - v[:, 2].min()) / max(np.ptp(v[:, 2]), 1e-9)
    s = (v[:, 0] - v[:, 0].min()) / max(np.ptp(v[:, 0]), 1e-9)
    colours = np.clip(np.asarray(base)[None] * (0.55 + 0.45 * h[:, None]) + 0.25 * s[:, None] * [0, 0.4, 0.8], 0, 1)
    mesh = mesh_from_trimesh(tm, "m", 3000, torch.tensor(base, dtype=torch.float32), name, 0, 1.0)
    mesh.vertex_colors = torch.tensor(colours, dtype=torch.float32)
    return mesh


def builtin_meshes() -> list[Mesh]:
    """Five objects: a box, a cylinder (can), a torus, a cone and a capsule, each vertex-coloured."""
    return [
        _coloured(trimesh.creation.box(extents=[0.09, 0.06, 0.12]), "box", (0.85, 0.35, 0.2)),
        _coloured(trimesh.creation.cylinder(radius=0.035, height=0.1, sections=48), "can", (0.2, 0.5, 0.85)),
        _coloured(trimesh.creation.torus(0.04, 0.015, 48, 24), "torus", (0.3, 0.75, 0.3)),
        _coloured(trimesh.creation.cone(radius=0.04, height=0.1, sections=48), "cone", (0.9, 0.8, 0.2)),
        _coloured(trimesh.creation.capsule(height=0.06, radius=0.025, count=[24, 24]), "capsule", (0.7, 0.3, 0.7)),
    ]


def default_intrinsics(size: tuple[int, int] = (480, 640), dtype=torch.float32) -> torch.Tensor:
    """(3, 3) pinhole intrinsics for ``size`` (H, W): focal 1.1 W px, principal point at the image centre."""
    H, W = size
    f = 1.1 * W  # about a 49 degree horizontal field of view
    return torch.tensor([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)


def builtin_scene(
    n_views: int = 1, size: tuple[int, int] = (480, 640), seed: int = 0
) -> tuple[list[Mesh], torch.Tensor, torch.Tensor]:
    """The built-in objects at seeded random poses, in front of the camera, close enough to occlude.

    Returns:
        meshes (5 Mesh), T_co (n_views, 5, 4, 4) float32 metres, K (3, 3) float32.
    """
    n_views = check_int(n_views, "n_views", 1)
    check_int_pair(size, "size", 1)
    seed = check_int(seed, "seed", 0, 2**32 - 1)  # (scipy's Rotation.random takes a numpy RandomState seed)
    meshes = builtin_meshes()
    rng = np.random.default_rng(seed)
    N = len(meshes)

    T = np.tile(np.eye(4), (n_views, N, 1, 1))
    T[..., :3, :3] = Rotation.random(n_views * N, random_state=seed).as_matrix().reshape(n_views, N, 3, 3)
    spread = np.linspace(-0.16, 0.16, N)
    T[..., 0, 3] = spread[None] + rng.normal(0, 0.01, (n_views, N))
    T[..., 1, 3] = rng.normal(0, 0.03, (n_views, N))
    T[..., 2, 3] = rng.uniform(0.5, 0.8, (n_views, N))
    return meshes, torch.tensor(T, dtype=torch.float32), default_intrinsics(size)


def colorize_instances(instance: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) int instance ids -> (B, 3, H, W) float colours (0 stays black)."""
    g = torch.Generator().manual_seed(7)
    palette = torch.rand(256, 3, generator=g) * 0.7 + 0.3
    palette[0] = 0
    ids = instance[:, 0].long().cpu()
    ids = torch.where(ids > 0, (ids - 1) % 255 + 1, 0)  # ids past 255 cycle through the colours, never to black
    return palette[ids].permute(0, 3, 1, 2)


def depth_to_image(depth: torch.Tensor) -> torch.Tensor:
    """(B, 1, H, W) metres -> (B, 3, H, W) grey levels, near bright, background black."""
    d = depth.detach().cpu()
    out = torch.zeros_like(d)
    for i in range(d.shape[0]):
        fg = d[i] > 0
        if fg.any():
            lo, hi = d[i][fg].min(), d[i][fg].max()
            out[i][fg] = 1.0 - 0.8 * (d[i][fg] - lo) / (hi - lo).clamp(min=1e-6)
    return out.expand(-1, 3, -1, -1)
