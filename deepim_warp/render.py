"""Rendering: the torch side of the warp rasterizer.

Three composable steps, each usable alone:

- :func:`rasterize` runs the warp kernels (``deepim_warp.kernels.raster``) and returns, per pixel, which
  object slot and which face is visible. It carries no gradient: visibility is discrete.
- :func:`barycentrics` computes perspective-correct barycentric coordinates of the visible face at every
  foreground pixel centre, in torch, so they are differentiable with respect to vertex positions, ``T_co``
  and ``K`` (any float dtype, float64 included).
- :func:`render` strings them together with attribute interpolation, texturing and shading and returns a
  :class:`RenderOutput`: RGB, depth, mask, instance ids, face ids and barycentrics.

Gradients flow to vertex attributes (colours, normals), textures and, through the barycentrics, to vertex
positions, ``T_co`` and ``K``. Visibility changes (which face wins a pixel, silhouettes) carry no gradient.
The autograd boundary to warp is the rasterization alone, whose outputs are integer indices.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
import warp as wp

from deepim_warp.checks import (
    ShapeError,
    check_bool,
    check_finite,
    check_float,
    check_has_data,
    check_image_size,
    check_int,
    check_intrinsics,
    check_rotation,
    check_same_device,
    check_shape,
    checking_values,
    finite,
)
from deepim_warp.kernels import raster as _raster
from deepim_warp.kernels import shade as _shade
from deepim_warp.mesh import Mesh, MeshSet, as_mesh_set
from deepim_warp.transfer import to_device
from deepim_warp.warp_runtime import launch_array, warp_device, warp_stream

__all__ = [
    "OUTPUTS",
    "Light",
    "Rasterization",
    "RenderOutput",
    "barycentrics",
    "coverage",
    "project_vertices",
    "random_lights",
    "rasterize",
    "render",
    "zbuffer",
]


@dataclass(frozen=True)
class Light:
    """A directional light in the camera frame, per view or shared by all views.

    Attributes:
        direction: (3,) or (B, 3): direction from the surface towards the light, camera frame (OpenCV:
            x right, y down, z forward), normalised internally. The default (0, 0, -1) is a headlight.
        ambient: float or (B,): ambient term.
        diffuse: float or (B,): Lambertian term.
        specular: float or (B,): Blinn-Phong specular term (0 turns it off).
        shininess: Blinn-Phong exponent, a number >= 0.
        color: (3,) or (B, 3): light colour in [0, 1].

    Each entry is checked when the light is made: its type and shape, and, for Python numbers and sequences,
    its values (finite; ``ambient``, ``diffuse``, ``specular`` and ``color`` >= 0; ``direction`` not zero). The
    values of tensor entries are checked by :meth:`per_view` (so by :func:`render`), outside
    :func:`~deepim_warp.checks.trusted`, with one read back to the host for all of them.
    """

    direction: torch.Tensor | Sequence[float] = (0.0, 0.0, -1.0)
    ambient: float | torch.Tensor = 0.5
    diffuse: float | torch.Tensor = 0.6
    specular: float | torch.Tensor = 0.0
    shininess: float = 20.0
    color: torch.Tensor | Sequence[float] = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        for name, shape in _LIGHT_SHAPES.items():
            value = getattr(self, name)
            if value is _LIGHT_DEFAULTS[name]:  # (valid: a Light() or Light(ambient=0.3) checks none of them again)
                continue
            t = _light_tensor(value, name)
            if t.dim() not in (len(shape), len(shape) + 1) or tuple(t.shape[t.dim() - len(shape):]) != shape:
                per = "(B, 3)" if shape else "(B,)"
                raise ShapeError(f"light.{name}: expected shape {shape} or {per}, got {tuple(t.shape)}")
            if not isinstance(value, torch.Tensor) and not _host_values_ok(t, name):  # Python numbers: now
                _check_light_values({name: t})  # (names the entry; passes where _host_values_ok could not tell)
        v = self.shininess
        check_has_data(v, "light.shininess")
        if isinstance(v, torch.Tensor) and v.numel() == 1 and not (v.is_complex() or v.dtype == torch.bool):
            v = float(v)  # (render reads it as a Python float too)
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
                or not math.isfinite(v) or v < 0:
            raise ValueError(f"light.shininess: expected a finite number >= 0, got {self.shininess!r}")

    def _check_tensor_values(self) -> None:
        """The values of the tensor entries (those of the others were checked when the light was made)."""
        _check_light_values({n: getattr(self, n) for n in _LIGHT_SHAPES if isinstance(getattr(self, n), torch.Tensor)})

    def per_view(self, batch: int, device: torch.device | str, dtype: torch.dtype = torch.float32
                 ) -> dict[str, torch.Tensor]:
        """The light as tensors with one entry per view, as :func:`render` uses it.

        Returns ``direction`` (batch, 3) normalised, ``ambient``, ``diffuse``, ``specular`` (batch,) and
        ``color`` (batch, 3) on ``device`` in ``dtype`` (``shininess`` stays a Python number). A shared entry
        is expanded (a view, not a copy); a per-view entry must have ``batch`` rows, else a ShapeError names it.
        Outside :func:`~deepim_warp.checks.trusted`, the values of the tensor entries are checked first (a
        ValueError names a non-finite or negative entry, or a zero direction).
        """
        if checking_values():
            self._check_tensor_values()
        return self._per_view(batch, device, dtype)

    def _per_view(self, batch: int, device: torch.device | str, dtype: torch.dtype) -> dict[str, torch.Tensor]:
        """:meth:`per_view` without the value checks (for a light :func:`check_light` has checked)."""
        def entry(x, shape, name):
            t = to_device(torch.as_tensor(x, dtype=dtype), device)  # Python numbers: no wait for the device
            if t.dim() == len(shape):
                t = t.expand(batch, *shape)
            if t.shape != (batch, *shape):
                raise ShapeError(f"light.{name}: expected shape {shape} or {(batch, *shape)}, got {tuple(t.shape)}")
            return t

        d = entry(self.direction, (3,), "direction")
        return {
            "direction": d / d.norm(dim=-1, keepdim=True).clamp(min=1e-12),
            "ambient": entry(self.ambient, (), "ambient"),
            "diffuse": entry(self.diffuse, (), "diffuse"),
            "specular": entry(self.specular, (), "specular"),
            "color": entry(self.color, (3,), "color"),
        }


_LIGHT_SHAPES = {"direction": (3,), "ambient": (), "diffuse": (), "specular": (), "color": (3,)}
"""A :class:`Light`'s tensor entries and the shape of one view's entry."""

_LIGHT_DEFAULTS = {f.name: f.default for f in dataclasses.fields(Light)}
"""A :class:`Light`'s defaults, valid: an entry that is one (the same object) is not checked again."""


def _light_tensor(value: object, name: str) -> torch.Tensor:
    """A light entry as a tensor (a tensor as it is), refusing what is no real number: a bool, a string, None."""
    try:
        t = value if isinstance(value, torch.Tensor) else torch.as_tensor(value)
    except (TypeError, ValueError, RuntimeError):
        t = None
    if t is None or t.dtype == torch.bool or t.is_complex() or isinstance(value, (bool, np.bool_)):
        got = f"a {t.dtype} tensor" if isinstance(value, torch.Tensor) else repr(value)
        raise TypeError(f"light.{name}: expected a number, a sequence of numbers or a real tensor, got {got}")
    check_has_data(t, f"light.{name}")
    return t


def _host_values_ok(t: torch.Tensor, name: str) -> bool:
    """Whether a light entry made from Python numbers (a CPU tensor) holds the values :func:`_check_light_values`
    takes, read with numpy: a few microseconds, where the torch ops cost about 25 each. False where numpy cannot
    read it (the torch check decides)."""
    if t.device.type != "cpu" or t.dtype == torch.bfloat16:
        return False
    a = t.numpy()
    return bool(np.isfinite(a).all() and ((a != 0).any(-1).all() if name == "direction" else (a >= 0).all()))


def _check_light_values(entries: dict[str, torch.Tensor]) -> None:
    """``entries`` (light entry name -> tensor of any shape and device) are finite, ``direction``'s rows non-zero and
    the others >= 0. One read back to the host per device (CPU entries need no wait); details only on a failure."""
    flags: dict[torch.device, list[torch.Tensor]] = {}
    for name, t in entries.items():
        t = t.detach()
        good = finite(t).all() & ((t != 0).any(-1).all() if name == "direction" else (t >= 0).all())
        flags.setdefault(t.device, []).append(good)
    if all(bool(torch.stack(f).all()) for f in flags.values()):
        return
    for name, t in entries.items():
        t = t.detach()
        bad = ~finite(t)
        want = "finite values"
        if not bool(bad.any()):
            if name == "direction":
                bad, want = ~(t != 0).any(-1, keepdim=True).expand_as(t), "non-zero directions"
            else:
                bad, want = t < 0, "values >= 0"
        if bool(bad.any()):
            first = tuple(int(i) for i in bad.nonzero()[0])
            at = f" at index {first[:-1] if name == 'direction' else first}" if t.dim() > (name == "direction") else ""
            got = t[first[:-1]].tolist() if name == "direction" else f"{t[first].item():.6g}"
            raise ValueError(f"light.{name}: expected {want}, got {got}{at}")


HEADLIGHT = Light()
"""The default light (``Light()``), made once: a light's Python entries are checked when it is made, which
every render without a light would otherwise repeat (20 small checks in a 4-iteration refine)."""


def check_light(light: object) -> Light:
    """``light`` as :func:`render` and :func:`~deepim_warp.refine.refine` take it: None (the default
    :class:`Light`) or a :class:`Light`, whose tensor entries' values are checked here outside
    :func:`~deepim_warp.checks.trusted` (refine's loop renders inside it)."""
    if light is None:
        return HEADLIGHT
    if not isinstance(light, Light):
        raise TypeError(f"light: expected None or a deepim_warp.render.Light, got {type(light).__name__}")
    if checking_values():
        light._check_tensor_values()
    return light


def random_lights(batch: int, generator: torch.Generator | None = None, device: torch.device | str = "cpu") -> Light:
    """One random light per view, as DeepIM's synthetic data uses (paper 4.1).

    Directions lie in the hemisphere facing the camera, within 80 degrees of the optical axis; ambient in
    [0.2, 0.6], diffuse in [0.3, 0.9], specular in [0, 0.3], colour near white (each channel in [0.8, 1]).
    Draws from ``generator`` (CPU), so a seed reproduces the lights.
    """
    batch = check_int(batch, "batch", 1)
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"generator: expected None or a torch.Generator, got {type(generator).__name__}")
    if generator is not None and generator.device.type != "cpu":
        raise ValueError(f"generator: expected a CPU torch.Generator, got one on {generator.device}")
    try:
        device = torch.device(device)
    except (TypeError, RuntimeError) as e:
        raise ValueError(f"device: expected a torch device such as 'cpu' or 'cuda', got {device!r}") from e
    g = generator
    theta = torch.rand(batch, generator=g) * torch.deg2rad(torch.tensor(80.0))
    phi = torch.rand(batch, generator=g) * 2 * torch.pi
    d = torch.stack([theta.sin() * phi.cos(), theta.sin() * phi.sin(), -theta.cos()], dim=-1)
    u = lambda lo, hi, *shape: lo + (hi - lo) * torch.rand(*shape, generator=g)
    return Light(
        direction=to_device(d, device),
        ambient=to_device(u(0.2, 0.6, batch), device),
        diffuse=to_device(u(0.3, 0.9, batch), device),
        specular=to_device(u(0.0, 0.3, batch), device),
        shininess=20.0,
        color=to_device(u(0.8, 1.0, batch, 3), device),
    )


@dataclass
class Rasterization:
    """Per-pixel visibility from :func:`rasterize` (no gradient).

    Attributes:
        slot: (B, H, W) int64 object slot drawn at each pixel, -1 where empty.
        face: (B, H, W) int64 face index within that slot's mesh, -1 where empty.
        mesh: (B, H, W) int64 mesh index (into the mesh set) at each pixel, -1 where empty.
    """

    slot: torch.Tensor
    face: torch.Tensor
    mesh: torch.Tensor


@dataclass
class RenderOutput:
    """What :func:`render` returns. B views of size H x W.

    Attributes:
        rgb: (B, 3, H, W) float in [0, 1], shaded albedo; the background is 0 (or ``background``).
        depth: (B, 1, H, W) float, camera z in metres, 0 on the background.
        mask: (B, 1, H, W) float, 1 where any object is drawn, else 0.
        instance: (B, 1, H, W) int64, 0 on the background, i + 1 where object slot i is visible.
        tri_id: (B, 1, H, W) int64 index of the visible face within its mesh, -1 on the background.
        bary: (B, 3, H, W) float perspective-correct barycentric coordinates of the visible face (0 on
            the background). With ``tri_id`` this is what attribute interpolation needs.
        mesh_id: (B, 1, H, W) int64 index of the visible mesh in the mesh list, -1 on the background.

    A field left out of :func:`render`'s ``outputs`` is None.
    """

    rgb: torch.Tensor | None
    depth: torch.Tensor | None
    mask: torch.Tensor | None
    instance: torch.Tensor | None
    tri_id: torch.Tensor | None
    bary: torch.Tensor | None
    mesh_id: torch.Tensor | None


OUTPUTS = ("rgb", "depth", "mask", "instance", "tri_id", "bary", "mesh_id")
"""The fields of :class:`RenderOutput`, what :func:`render`'s ``outputs`` chooses from."""


ROTATION_ATOL = 1e-4
"""Accepted deviation of ``T_co``'s rotation blocks from orthonormal (``max |R R^T - I|``; ten times that for
``det R - 1``), float32 and float64 alike: poses from float32 sources and rounded text files pass, a scaled or
sheared block does not (it would be shaded differently by the two paths, its normals no longer unit). refine()
accepts ``pose0`` to the same bound."""
_ROTATION_ATOL_16BIT = 1e-2  # float16 / bfloat16 poses: their rounding alone moves R R^T by about 1e-3


def _broadcast_inputs(
    mesh_set: MeshSet, T_co: torch.Tensor, K: torch.Tensor, mesh_ids: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Check and broadcast to T (B, N, 4, 4), K (B, 3, 3), mesh_ids (B, N) int64.

    Outside :func:`~deepim_warp.checks.trusted`, the rotation blocks of the slots that draw a mesh must be
    rotations (to :data:`ROTATION_ATOL`) and ``mesh_ids`` must lie in [-1, M)."""
    check_float(T_co, "T_co")
    check_has_data(T_co, "T_co")
    check_has_data(K, "K")
    check_has_data(mesh_ids, "mesh_ids")
    if T_co.dim() == 3:
        T_co = T_co[:, None]
    if T_co.dim() != 4:
        raise ShapeError(f"T_co: expected shape (B, 4, 4) or (B, N, 4, 4), got {tuple(T_co.shape)}")
    dims = check_shape(T_co, ("B", "N", 4, 4), "T_co")
    B, N = dims["B"], dims["N"]
    check_finite(T_co, "T_co")
    check_intrinsics(K, "K")
    if K.dim() == 2:
        K = K.expand(B, 3, 3)
    check_shape(K, (B, 3, 3), "K")
    check_same_device({"T_co": T_co, "K": K})
    given = mesh_ids is not None
    if not given:
        if N != len(mesh_set):
            raise ShapeError(
                f"T_co: expected one pose per mesh (N = {len(mesh_set)}) when mesh_ids is not given, "
                f"got shape {tuple(T_co.shape)}"
            )
        mesh_ids = torch.arange(N, device=T_co.device).expand(B, N)
    else:
        if not isinstance(mesh_ids, torch.Tensor) or mesh_ids.dtype not in (torch.int32, torch.int64):
            got = getattr(mesh_ids, "dtype", type(mesh_ids).__name__)
            raise TypeError(f"mesh_ids: expected an integer tensor (B, N), got {got}")
        mesh_ids = mesh_ids.to(T_co.device).long()
        if mesh_ids.dim() == 1:
            mesh_ids = mesh_ids[:, None]
        check_shape(mesh_ids, (B, N), "mesh_ids")
        _check_mesh_id_range(mesh_set, mesh_ids)
    if checking_values():
        _check_rigid(T_co, mesh_ids if given else None)
    return T_co, K, mesh_ids


def _check_mesh_id_range(mesh_set: MeshSet, mesh_ids: torch.Tensor) -> None:
    """Outside :func:`~deepim_warp.checks.trusted`: every id in [-1, M) (the kernels index with them)."""
    if (checking_values() and mesh_ids.numel()
            and bool(((mesh_ids < -1) | (mesh_ids >= len(mesh_set))).any())):
        raise ValueError(
            f"mesh_ids: expected values in [-1, {len(mesh_set) - 1}] (-1 = empty slot), "
            f"got min {int(mesh_ids.min())}, max {int(mesh_ids.max())}"
        )


def _check_rigid(T_co: torch.Tensor, mesh_ids: torch.Tensor | None) -> None:
    """The rotation blocks of ``T_co (B, N, 4, 4)`` at the slots that draw a mesh are rotations (the poses of
    empty slots, -1 in ``mesh_ids``, are never read; None: every slot draws one)."""
    R = T_co[..., :3, :3]
    if mesh_ids is not None and not bool((mesh_ids >= 0).all()):
        R = R[mesh_ids >= 0]
    dtype, atol = rotation_tolerance(R.dtype)
    check_rotation(R.to(dtype), "T_co", atol=atol)


def rotation_tolerance(dtype: torch.dtype) -> tuple[torch.dtype, float]:
    """How poses of ``dtype`` are checked for rigidity: ``(dtype to check in, atol)``. float32 and float64 as they
    are, to :data:`ROTATION_ATOL`; the 16-bit types in float32 (det and matmul), to 1e-2, their rounding."""
    if dtype in (torch.float32, torch.float64):
        return dtype, ROTATION_ATOL
    return torch.float32, _ROTATION_ATOL_16BIT


def _check_size(size) -> tuple[int, int]:
    return check_image_size(size, "size", 1)


_MAX_FAR = 2.0 ** (63 - 32 - _raster.DEPTH_BITS)  # metres: the depth field of the z-buffer keys (DEPTH_BITS fractional)


def _check_depth_range(near: object, far: object) -> tuple[float, float]:
    """``near`` and ``far`` as Python floats: real numbers (a bool is not; a one-element tensor is read) with
    ``0 < near < far < _MAX_FAR``."""
    out = []
    for name, v in (("near", near), ("far", far)):
        check_has_data(v, name)
        if isinstance(v, torch.Tensor) and v.numel() == 1 and v.dtype != torch.bool and not v.is_complex():
            v = v.item()
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise TypeError(f"{name}: expected a number of metres, got {v!r}")
        out.append(float(v))
    near, far = out
    if not (0 < near < far):  # (false for NaN; an infinite far is past _MAX_FAR)
        raise ValueError(f"near, far: expected 0 < near < far, got near={near}, far={far}")
    if far >= _MAX_FAR:
        raise ValueError(f"far: expected less than {_MAX_FAR:g} m, got {far}")
    return near, far


def _camera_vertices(mesh_set: MeshSet, T_co: torch.Tensor, mesh_ids: torch.Tensor) -> torch.Tensor:
    """(B, N, Vmax, 3) vertices of each slot's mesh in the camera frame (differentiable in T_co)."""
    verts = mesh_set.padded("vertices", T_co.device, T_co.dtype)[mesh_ids.clamp(min=0)]  # (B, N, V, 3)
    R, t = T_co[..., :3, :3], T_co[..., :3, 3]
    return verts @ R.transpose(-1, -2) + t[..., None, :]


def _project(X: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """(B, N, V, 3) camera points -> (x px, y px, z m); points at z <= 0 keep z (the kernel culls them)."""
    z = X[..., 2]
    xy = X[..., :2] / torch.where(z > 1e-12, z, 1.0)[..., None]  # (B, N, V, 2) normalised image coordinates
    # (f_x x + s y + c_x, f_y y + c_y) as one small matmul (K[1, 0] is 0): six tensor ops, not thirteen.
    uv = xy @ K[:, None, :2, :2].transpose(-1, -2) + K[:, None, None, :2, 2]
    return torch.cat([uv, z[..., None]], dim=-1)


def project_vertices(
    meshes: Mesh | Sequence[Mesh] | MeshSet,
    T_co: torch.Tensor,
    K: torch.Tensor,
    mesh_ids: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Every slot's vertices in the camera frame and projected, the input of :func:`rasterize`.

    Args: as :func:`render` (``T_co`` (B, 4, 4) or (B, N, 4, 4); ``K`` (3, 3) or (B, 3, 3)).

    Returns:
        X_cam (B, N, Vmax, 3) camera-frame vertices (metres), verts_pix (B, N, Vmax, 3) as (x px, y px,
        z m), and mesh_ids (B, N) int64; differentiable in ``T_co``, ``K`` and the mesh vertices.
    """
    mesh_set = as_mesh_set(meshes)
    T, Kb, ids = _broadcast_inputs(mesh_set, T_co, K, mesh_ids)
    X_cam = _camera_vertices(mesh_set, T, ids)
    return X_cam, _project(X_cam, Kb.to(T.dtype)), ids


QUEUE_MAX = 1 << 22
"""Most entries of the large-triangle queue (12 bytes each: a 48 MiB buffer at most)."""
LARGE_GROUPS, LARGE_SPREAD = 32768, 32
"""CUDA launch of the large-triangle kernel: ``LARGE_GROUPS`` queue items in flight, ``LARGE_SPREAD`` threads
(one warp) sharing each item's tiles (``benchmarks/raster_queue.py``: on an H100, 32,768 groups took 0.69x the
time of 4,096 on the training crop render and 0.73x on the synthesis' visibility pass, whose queues hold about
30,000 and 60,000 items; a group past the queue's end returns at once)."""
FINE_TILES = True
"""Whether a queued triangle whose box has fewer 8x8 tiles than its item has threads is tiled 4x4
(``benchmarks/raster_queue.py``); the z-buffer is the same either way."""


def _zbuffer(
    mesh_set: MeshSet,
    verts_pix: torch.Tensor,
    mesh_ids: torch.Tensor,
    H: int,
    W: int,
    near: float,
    far: float,
    cull_backfaces: bool,
    queue_cap: int | None = None,
    groups: int | None = None,
    spread: int | None = None,
    large_pixels: int | None = None,
    fine_tiles: bool | None = None,
) -> torch.Tensor:
    """Run the rasterization kernels; returns the (B, H, W) int64 z-buffer of ``depth << 32 | id`` keys.

    ``queue_cap``, ``groups``, ``spread``, ``large_pixels`` and ``fine_tiles`` override the large-triangle
    queue's capacity, the launch of its kernel, the box size past which a triangle is queued and the finer
    tiling of small queued boxes (``benchmarks/raster_queue.py`` compares settings; every setting gives the
    same z-buffer); None: the defaults below."""
    near, far = _check_depth_range(near, far)
    B, N = mesh_ids.shape  # checked by the public entry points (_check_raster_inputs) or built by render()
    device = verts_pix.device
    zbuf = torch.full((B, H, W), _raster.EMPTY_KEY, dtype=torch.int64, device=device)
    if B == 0 or N == 0:  # nothing to draw (and nothing warp can wrap: an empty array has no inner strides)
        return zbuf
    common = dict(device=warp_device(device), stream=warp_stream(device))  # initialises warp
    faces, face_count = mesh_set.face_buffers(device)
    verts32 = verts_pix.detach().to(torch.float32).contiguous()
    slot_mesh = mesh_ids.to(torch.int32).contiguous()
    fmax = mesh_set.max_faces
    # Large-triangle queue: room for every triangle of every slot up to QUEUE_MAX entries; only past that is
    # a large triangle rasterized by its own thread (slower, still correct). Its kernel's grid is fixed.
    if queue_cap is None:
        queue_cap = min(B * N * fmax, QUEUE_MAX)
    queue_cap = max(1, queue_cap)
    cuda = device.type == "cuda"
    groups = min(queue_cap, groups or (LARGE_GROUPS if cuda else 1))
    spread = spread or (LARGE_SPREAD if cuda else 1)
    large_pixels = _raster.LARGE_TRI_PIXELS if large_pixels is None else large_pixels
    fine_tiles = FINE_TILES if fine_tiles is None else fine_tiles
    queue = torch.empty(queue_cap, 3, dtype=torch.int32, device=device)
    queue_count = torch.zeros(1, dtype=torch.int32, device=device)

    keep: list = []
    w_verts = launch_array(verts32, keep, wp.vec3)
    w_faces = launch_array(faces, keep, wp.vec3i)
    w_slot = launch_array(slot_mesh, keep)
    w_zbuf = launch_array(zbuf, keep)
    w_queue = launch_array(queue, keep, wp.vec3i)
    w_qcount = launch_array(queue_count, keep)
    rp = _raster.RasterParams()
    rp.faces_per_slot, rp.width, rp.height = fmax, W, H
    rp.near, rp.far, rp.cull_back = float(near), float(far), int(bool(cull_backfaces))
    rp.large_pixels = int(large_pixels)
    wp.launch(
        _raster.raster_triangles_kernel,
        dim=(B, N, fmax),
        inputs=[w_verts, w_faces, launch_array(face_count, keep), w_slot, rp, w_zbuf, w_queue, w_qcount],
        **common,
    )
    wp.launch(
        _raster.raster_large_kernel,
        dim=(groups, spread),
        inputs=[w_verts, w_faces, w_slot, rp, w_queue, w_qcount, groups, spread, int(bool(fine_tiles)), w_zbuf],
        **common,
    )
    return zbuf


def _check_raster_inputs(mesh_set: MeshSet, verts_pix: torch.Tensor, mesh_ids: torch.Tensor) -> None:
    """Check what the rasterization kernels read, which index without bounds checks: ``verts_pix`` float
    ``(B, N, max_vertices, 3)``, ``mesh_ids`` integer ``(B, N)`` on the same device and (outside
    :func:`~deepim_warp.checks.trusted`) in [-1, M)."""
    vmax = mesh_set.max_vertices
    if not isinstance(verts_pix, torch.Tensor) or verts_pix.dim() != 4 or verts_pix.shape[2:] != (vmax, 3):
        got = tuple(verts_pix.shape) if isinstance(verts_pix, torch.Tensor) else type(verts_pix).__name__
        raise ShapeError(f"verts_pix: expected shape (B, N, {vmax}, 3) (max_vertices = {vmax} for these meshes; "
                         f"see project_vertices), got {got}")
    check_float(verts_pix, "verts_pix")
    check_has_data(verts_pix, "verts_pix")
    check_has_data(mesh_ids, "mesh_ids")
    if not isinstance(mesh_ids, torch.Tensor) or mesh_ids.dtype not in (torch.int32, torch.int64):
        got = getattr(mesh_ids, "dtype", type(mesh_ids).__name__)
        raise TypeError(f"mesh_ids: expected an int32 or int64 tensor (B, N), got {got}")
    B, N = verts_pix.shape[:2]
    check_shape(mesh_ids, (B, N), "mesh_ids")
    check_same_device({"verts_pix": verts_pix, "mesh_ids": mesh_ids})
    _check_mesh_id_range(mesh_set, mesh_ids)


def rasterize(
    meshes: Mesh | Sequence[Mesh] | MeshSet,
    verts_pix: torch.Tensor,
    mesh_ids: torch.Tensor,
    size: tuple[int, int],
    near: float = 0.01,
    far: float = 100.0,
    cull_backfaces: bool = False,
) -> Rasterization:
    """Rasterize projected vertices with the warp kernels; one z-buffer per view across all slots.

    Args:
        meshes: the meshes (faces are read from them).
        verts_pix: (B, N, Vmax, 3) projected vertices of each slot (Vmax: the mesh set's ``max_vertices``):
            x, y in pixels (OpenCV, pixel centres at integers) and camera z in metres. Any float dtype; the
            kernels use float32.
        mesh_ids: (B, N) int64 (or int32) mesh drawn in each slot, -1 for an empty slot, on ``verts_pix``'s
            device.
        size: (H, W) of the output.
        near, far: depth range in metres; triangles with a vertex outside it are culled (never clipped).
        cull_backfaces: drop triangles whose outward normal points away from the camera.

    Returns:
        A :class:`Rasterization`. Launches on the current torch stream of the tensors' device.

    Raises:
        ShapeError / TypeError / ValueError naming ``verts_pix`` or ``mesh_ids`` (shape, dtype, device, and
        outside :func:`~deepim_warp.checks.trusted` ids outside [-1, M)), ``size``, ``near`` or ``far``.
    """
    mesh_set = as_mesh_set(meshes)
    H, W = _check_size(size)
    near, far = _check_depth_range(near, far)
    cull_backfaces = check_bool(cull_backfaces, "cull_backfaces")
    _check_raster_inputs(mesh_set, verts_pix, mesh_ids)
    return _rasterize(mesh_set, verts_pix, mesh_ids, H, W, near, far, cull_backfaces)


def _rasterize(mesh_set: MeshSet, verts_pix: torch.Tensor, mesh_ids: torch.Tensor, H: int, W: int, near: float,
               far: float, cull_backfaces: bool) -> Rasterization:
    """:func:`rasterize` of inputs already checked (render()'s own projection and ids)."""
    zbuf = _zbuffer(mesh_set, verts_pix, mesh_ids, H, W, near, far, cull_backfaces)
    B = mesh_ids.shape[0]
    device = verts_pix.device
    slot = torch.empty(B, H, W, dtype=torch.int32, device=device)
    face = torch.empty(B, H, W, dtype=torch.int32, device=device)
    if B:  # (an empty batch: nothing to resolve, and warp cannot wrap the empty images)
        wdev = warp_device(device)  # initialises warp, before any from_torch (no object drawn: the first call)
        keep: list = []  # the tensors behind the descriptors, alive until the launch is issued
        wp.launch(
            _raster.resolve_kernel,
            dim=(B, H, W),
            inputs=[launch_array(zbuf, keep), mesh_set.max_faces, launch_array(slot, keep), launch_array(face, keep)],
            device=wdev,
            stream=warp_stream(device),
        )
    slot, face = slot.long(), face.long()
    if mesh_ids.shape[1] == 0:  # no slots: nothing drawn (and nothing to gather from)
        mesh = torch.full_like(slot, -1)
    else:
        mesh = torch.where(slot >= 0, mesh_ids.long().gather(1, slot.clamp(min=0).view(B, H * W)).view(B, H, W), -1)
    return Rasterization(slot=slot, face=face, mesh=mesh)


def coverage(
    meshes: Mesh | Sequence[Mesh] | MeshSet,
    verts_pix: torch.Tensor,
    mesh_ids: torch.Tensor,
    size: tuple[int, int],
    near: float = 0.01,
    far: float = 100.0,
    cull_backfaces: bool = False,
) -> torch.Tensor:
    """``(B, H, W)`` bool: where any slot is drawn; ``rasterize(...).slot >= 0`` without resolving ids.

    The same z-buffer as :func:`rasterize` (arguments as there), read as "not empty": no slot, face or mesh
    images are made, which is most of the memory traffic of a visibility-only pass.
    """
    return zbuffer(meshes, verts_pix, mesh_ids, size, near, far, cull_backfaces) != _raster.EMPTY_KEY


def zbuffer(
    meshes: Mesh | Sequence[Mesh] | MeshSet,
    verts_pix: torch.Tensor,
    mesh_ids: torch.Tensor,
    size: tuple[int, int],
    near: float = 0.01,
    far: float = 100.0,
    cull_backfaces: bool = False,
) -> torch.Tensor:
    """The rasterizer's ``(B, H, W)`` int64 z-buffer (arguments as :func:`rasterize`), unresolved.

    Each pixel holds ``depth_q << 32 | slot * max_faces + face`` of its nearest triangle (``depth_q`` the
    camera depth in steps of ``2**-DEPTH_BITS`` m, ``max_faces`` the mesh set's), or
    ``deepim_warp.kernels.raster.EMPTY_KEY`` where nothing is drawn. :func:`render` takes it back
    (``zbuffer=``) to shade these views without rasterizing them again.
    """
    mesh_set = as_mesh_set(meshes)
    H, W = _check_size(size)
    near, far = _check_depth_range(near, far)
    cull_backfaces = check_bool(cull_backfaces, "cull_backfaces")
    _check_raster_inputs(mesh_set, verts_pix, mesh_ids)
    return _zbuffer(mesh_set, verts_pix, mesh_ids, H, W, near, far, cull_backfaces)


def barycentrics(
    verts_pix: torch.Tensor,
    faces: torch.Tensor,
    pix: torch.Tensor,
    slot: torch.Tensor,
    face: torch.Tensor,
    mesh: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Perspective-correct barycentrics at foreground pixel centres (differentiable in ``verts_pix``).

    Args:
        verts_pix: (B, N, Vmax, 3) projected vertices (x px, y px, z m), any float dtype.
        faces: (M, Fmax, 3) integer vertex indices per mesh.
        pix: (P, 3) int64 (b, v, u) of the foreground pixels.
        slot, face, mesh: (P,) int64 slot, face and mesh index at each of those pixels.

    Returns:
        bary (P, 3) in ``verts_pix``'s dtype (they sum to 1), and vid (P, 3) int64 vertex indices.
    """
    b, v, u = pix.unbind(-1)
    vid = faces[mesh, face].long()  # (P, 3)
    p = verts_pix[b[:, None], slot[:, None], vid]  # (P, 3, 3)
    px, py = u.to(verts_pix.dtype), v.to(verts_pix.dtype)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    # Screen-space barycentrics from 2-D edge functions, then the perspective correction w_i / z_i.
    e0 = (x[:, 1] - px) * (y[:, 2] - py) - (x[:, 2] - px) * (y[:, 1] - py)
    e1 = (x[:, 2] - px) * (y[:, 0] - py) - (x[:, 0] - px) * (y[:, 2] - py)
    e2 = (x[:, 0] - px) * (y[:, 1] - py) - (x[:, 1] - px) * (y[:, 0] - py)
    w = torch.stack([e0, e1, e2], dim=-1) / z
    bary = w / w.sum(-1, keepdim=True)
    return bary, vid


def render(
    meshes: Mesh | Sequence[Mesh] | MeshSet,
    T_co: torch.Tensor,
    K: torch.Tensor,
    size: tuple[int, int],
    *,
    mesh_ids: torch.Tensor | None = None,
    light: Light | None = None,
    shading: bool = True,
    background: torch.Tensor | None = None,
    near: float = 0.01,
    far: float = 100.0,
    cull_backfaces: bool = False,
    differentiable: bool | None = None,
    outputs: Sequence[str] | None = None,
    zbuffer: torch.Tensor | None = None,
) -> RenderOutput:
    """Render B views of a scene of N object slots with one z-buffer per view (objects occlude each other).

    Args:
        meshes: a :class:`~deepim_warp.mesh.Mesh`, a list of M meshes, or a :class:`MeshSet`.
        T_co: (B, 4, 4) or (B, N, 4, 4) float, object-to-camera poses in metres, per view and slot: rigid
            (``T_co[..., :3, :3]`` a rotation to :data:`ROTATION_ATOL`, checked outside
            :func:`~deepim_warp.checks.trusted` for the slots that draw a mesh). B = 0 gives empty images.
        K: (3, 3) or (B, 3, 3) float intrinsics in pixels (OpenCV; pixel centres at integer coordinates).
            Rendering straight into a crop only needs the crop's intrinsics and size.
        size: (H, W) of the output images.
        mesh_ids: (B, N) int indices into ``meshes`` for each slot (-1 = empty slot). Default: slot i draws
            mesh i in every view (then N must equal the number of meshes).
        light: a :class:`Light` (default: headlight, ambient 0.5, diffuse 0.6); see :func:`random_lights`.
        shading: False returns the unlit albedo as ``rgb``.
        background: (B, 3, H, W), (1, 3, H, W) or (3, H, W) image put behind the objects (default black).
        near, far: depth range in metres; triangles crossing it are culled whole, never clipped.
        cull_backfaces: drop faces whose outward normal points away from the camera (speed; closed
            meshes only).
        differentiable: True runs interpolation and shading in torch (autograd, any float dtype); False
            runs them fused in one warp kernel (float32, no gradient, much faster). Default: torch only
            where a gradient is wanted (grad mode on and an input requires grad) or the dtype is not
            float32. Both give the same images.
        outputs: the :class:`RenderOutput` fields wanted (names from :data:`OUTPUTS`; default all); the
            others are None. The fused path then skips their work: e.g. ``("rgb", "mask", "depth")`` writes
            no barycentrics and makes no int64 id images (what refinement and training read).
        zbuffer: the ``(B, H, W)`` z-buffer of these views from :func:`zbuffer` (same meshes, poses, intrinsics,
            slots, size and depth range; a slot may since have been emptied, -1 in ``mesh_ids``, where no pixel
            shows it): these views are shaded from it, not rasterized again. The fused path only.

    Returns:
        A :class:`RenderOutput` in ``T_co``'s dtype and device. Gradients flow to ``T_co``, ``K``, vertex
        colours, uniform colours, textures and vertex positions of the meshes (their tensors, when they
        require grad); visibility changes carry no gradient. An object fully outside the view or behind the
        camera renders empty.
    """
    mesh_set = as_mesh_set(meshes)
    H, W = _check_size(size)
    near, far = _check_depth_range(near, far)
    shading = check_bool(shading, "shading")
    cull_backfaces = check_bool(cull_backfaces, "cull_backfaces")
    if differentiable is not None:
        differentiable = check_bool(differentiable, "differentiable")
    wanted = _check_outputs(outputs)
    X_cam, verts_pix, ids = project_vertices(mesh_set, T_co, K, mesh_ids)
    if ids.shape[1] == 0 and ids.shape[0]:  # no object in any view: one empty slot each, which draws nothing
        # (warp cannot wrap a (B, 0) array; an empty slot's pose is never read)
        T_co = torch.eye(4, dtype=T_co.dtype, device=T_co.device).expand(ids.shape[0], 1, 4, 4)
        X_cam, verts_pix, ids = project_vertices(mesh_set, T_co, K, ids.new_full((ids.shape[0], 1), -1))
    T = T_co if T_co.dim() == 4 else T_co[:, None]
    B = ids.shape[0]
    device, dtype = T.device, T.dtype
    _check_background(background, B, H, W)
    light = check_light(light)
    lt = light._per_view(B, device, dtype)  # (its values were checked by check_light)
    if differentiable is None:
        differentiable = dtype != torch.float32 or (torch.is_grad_enabled() and _wants_grad(mesh_set, T_co, K, lt))
    if zbuffer is not None:
        if differentiable:
            raise ValueError("zbuffer: only the fused path (differentiable=False, float32, no gradient) takes one")
        check_shape(zbuffer, (B, H, W), "zbuffer")
        if zbuffer.dtype != torch.int64 or zbuffer.device != device:
            raise TypeError(f"zbuffer: expected int64 on {device}, got {zbuffer.dtype} on {zbuffer.device}")
        if checking_values():
            _check_zbuffer_keys(zbuffer, ids, mesh_set.max_faces)
    if not differentiable and dtype != torch.float32:
        raise TypeError(f"T_co: the fused (differentiable=False) path renders float32, got {dtype}")
    if B == 0:  # an empty batch: empty images, the same shapes and dtypes on both paths
        return _select(_with_background(_empty_output(H, W, device, dtype), background, H, W), wanted)
    if not differentiable:
        out = _render_fused(mesh_set, X_cam, verts_pix, T, ids, (H, W), lt,
                            float(light.shininess), shading, near, far, cull_backfaces, wanted,
                            zbuffer)
        return _select(_with_background(out, background, H, W), wanted)
    ras = _rasterize(mesh_set, verts_pix, ids, H, W, near, far, cull_backfaces)  # ids checked above

    fg = ras.slot >= 0
    pix = fg.nonzero()  # (P, 3): b, v, u
    b = pix[:, 0]
    slot, face, mesh = ras.slot[fg], ras.face[fg], ras.mesh[fg]
    bary, vid = barycentrics(verts_pix, mesh_set.face_buffers(device)[0], pix, slot, face, mesh)

    def interp_slot(attr: torch.Tensor) -> torch.Tensor:  # attr (B, N, V, C) -> (P, C)
        return (attr[b[:, None], slot[:, None], vid] * bary[..., None]).sum(1)

    def interp_mesh(attr: torch.Tensor) -> torch.Tensor:  # attr (M, V, C) -> (P, C)
        return (attr[mesh[:, None], vid] * bary[..., None]).sum(1)

    pos = interp_slot(X_cam)
    albedo = interp_mesh(mesh_set.padded("albedo", device, dtype))
    textures = mesh_set.textures(device)
    # Per-pixel UVs, interpolated once for all textured meshes.
    uv_px = interp_mesh(mesh_set.padded("uvs", device, dtype)) if any(t is not None for t in textures) else None
    for m, tex in enumerate(textures):
        if tex is None:
            continue
        sel = mesh == m
        if bool(sel.any()):
            uv = torch.remainder(uv_px[sel], 1.0)  # textures repeat outside [0, 1]; inside, edges clamp
            grid = torch.stack([uv[:, 0] * 2 - 1, 1 - uv[:, 1] * 2], dim=-1)[None, None]  # v up -> row down
            sampled = F.grid_sample(
                tex.to(dtype)[None], grid, mode="bilinear", padding_mode="border", align_corners=False
            )
            albedo = albedo.index_put((sel.nonzero()[:, 0],), sampled[0, :, 0].T * albedo[sel])

    if shading:
        R = T[..., :3, :3]
        corner = mesh_set.padded_normals(device, dtype)[mesh, face]  # (P, 3, 3)
        n_obj = F.normalize((corner * bary[..., None]).sum(1), dim=-1)  # object frame, per pixel
        n = (R[b, slot] @ n_obj[..., None])[..., 0]
        view = F.normalize(-pos, dim=-1)
        n = torch.where((n * view).sum(-1, keepdim=True) < 0, -n, n)  # two-sided lighting
        L = lt["direction"][b]
        diffuse = (n * L).sum(-1).clamp(min=0)
        h = F.normalize(L + view, dim=-1)
        spec = (n * h).sum(-1).clamp(min=0) ** float(light.shininess)
        shade = lt["ambient"][b] + lt["diffuse"][b] * diffuse
        color = (albedo * shade[:, None] + lt["specular"][b][:, None] * spec[:, None]) * lt["color"][b]
        color = color.clamp(0.0, 1.0)
    else:
        color = albedo

    lin = (pix[:, 0] * H + pix[:, 1]) * W + pix[:, 2]
    rgb = torch.zeros(B * H * W, 3, dtype=dtype, device=device).index_copy(0, lin, color)
    rgb = rgb.view(B, H, W, 3).permute(0, 3, 1, 2)
    depth = torch.zeros(B * H * W, dtype=dtype, device=device).index_copy(0, lin, pos[:, 2]).view(B, 1, H, W)
    bary_img = torch.zeros(B * H * W, 3, dtype=dtype, device=device).index_copy(0, lin, bary)
    bary_img = bary_img.view(B, H, W, 3).permute(0, 3, 1, 2)
    out = RenderOutput(
        rgb=rgb,
        depth=depth,
        mask=fg[:, None].to(dtype),
        instance=(ras.slot + 1)[:, None],
        tri_id=ras.face[:, None],
        bary=bary_img,
        mesh_id=ras.mesh[:, None],
    )
    return _select(_with_background(out, background, H, W), wanted)


def _check_zbuffer_keys(zbuf: torch.Tensor, ids: torch.Tensor, fmax: int) -> None:
    """Every key of ``zbuf (B, H, W)`` is empty or names a face of a slot that draws a mesh (``ids (B, N)``), so
    the shading kernel, which indexes with the keys' ids unchecked, reads inside its buffers."""
    empty = zbuf == _raster.EMPTY_KEY
    tri = zbuf & 0xFFFFFFFF
    slot = (tri // max(fmax, 1)).clamp(max=ids.shape[1] - 1)
    drawn = ids.gather(1, slot.view(ids.shape[0], -1)).view_as(slot) >= 0
    bad = ~empty & ((zbuf < 0) | (tri >= ids.shape[1] * fmax) | ~drawn)
    if bool(bad.any()):
        first = tuple(int(i) for i in bad.nonzero()[0])
        raise ValueError(f"zbuffer: expected keys from zbuffer() of these meshes, slots and size (or EMPTY_KEY), "
                         f"got {int(bad.sum())} that name no drawn face (first at {first}: {int(zbuf[first])})")


def _empty_output(H: int, W: int, device: torch.device, dtype: torch.dtype) -> RenderOutput:
    """The :class:`RenderOutput` of zero views."""

    def image(c: int, dt: torch.dtype) -> torch.Tensor:
        return torch.zeros(0, c, H, W, dtype=dt, device=device)

    return RenderOutput(rgb=image(3, dtype), depth=image(1, dtype), mask=image(1, dtype),
                        instance=image(1, torch.int64), tri_id=image(1, torch.int64), bary=image(3, dtype),
                        mesh_id=image(1, torch.int64))


def _check_outputs(outputs) -> frozenset[str]:
    if outputs is None:
        return frozenset(OUTPUTS)
    if not isinstance(outputs, str):
        try:
            outputs = tuple(outputs)  # (an iterator is read once: the checks below must see the same names)
        except TypeError:
            pass
    if not isinstance(outputs, tuple) or not all(isinstance(o, str) for o in outputs):
        raise TypeError(f"outputs: expected a sequence of field names from {OUTPUTS}, got {outputs!r}")
    unknown = sorted(set(outputs) - set(OUTPUTS))
    if unknown or not outputs:
        raise ValueError(f"outputs: expected one or more of {OUTPUTS}, got {tuple(outputs)!r}")
    return frozenset(outputs)


def _select(out: RenderOutput, wanted: frozenset[str]) -> RenderOutput:
    """``out`` with the fields not in ``wanted`` set to None."""
    for name in OUTPUTS:
        if name not in wanted:
            setattr(out, name, None)
    return out


def _check_background(background: torch.Tensor | None, B: int, H: int, W: int) -> None:
    """``background`` is None or a float (B, 3, H, W), (1, 3, H, W) or (3, H, W) image; outside
    :func:`~deepim_warp.checks.trusted`, finite (a NaN would show through every empty pixel)."""
    if background is None:
        return
    check_float(background, "background")
    check_has_data(background, "background")
    bg = background if background.dim() == 4 else background[None]
    try:
        check_shape(bg, ("*", 3, H, W), "background")
    except ShapeError:
        raise ShapeError(f"background: expected shape (3, {H}, {W}), (1, 3, {H}, {W}) or (B, 3, {H}, {W}), got "
                         f"{tuple(background.shape)}") from None
    if bg.shape[0] not in (1, B):
        raise ShapeError(f"background: expected shape (3, {H}, {W}), (1, 3, {H}, {W}) or (B, 3, {H}, {W}) with "
                         f"B = {B} views, got {tuple(background.shape)}")
    check_finite(background, "background")  # (skipped inside trusted())


def _with_background(out: RenderOutput, background: torch.Tensor | None, H: int, W: int) -> RenderOutput:
    """Put ``background`` (checked by :func:`_check_background`) behind the objects."""
    if background is None:
        return out
    bg = background if background.dim() == 4 else background[None]
    # One pass (the mask is 0 or 1, and the objects' RGB is 0 where it is 0); gradients reach both images.
    out.rgb = torch.where(out.mask > 0, out.rgb, bg.to(device=out.rgb.device, dtype=out.rgb.dtype))
    return out


_GRAD_FIELDS = ("vertices", "vertex_colors", "color", "texture", "uvs")


def _wants_grad(mesh_set: MeshSet, T_co: torch.Tensor, K: torch.Tensor, lt: dict) -> bool:
    """Whether any input of a render needs a gradient (the meshes' tensors from the set's cached list)."""
    _, mesh_tensors = mesh_set._sources(_GRAD_FIELDS)
    return any(t is not None and t.requires_grad for t in (T_co, K, *lt.values(), *mesh_tensors))


def _render_fused(
    mesh_set: MeshSet,
    X_cam: torch.Tensor,
    verts_pix: torch.Tensor,
    T: torch.Tensor,
    ids: torch.Tensor,
    size: tuple[int, int],
    lt: dict,
    shininess: float,
    shading: bool,
    near: float,
    far: float,
    cull_backfaces: bool,
    wanted: frozenset[str] = frozenset(OUTPUTS),
    zbuf: torch.Tensor | None = None,
) -> RenderOutput:
    """Rasterize (unless given ``zbuf``), then resolve + interpolate + shade in one warp kernel (float32, no
    gradient). Barycentrics and the int64 id images are made only where ``wanted``; the background pass needs
    ``mask``.
    """
    H, W = size
    B = ids.shape[0]
    device = T.device
    f32 = torch.float32
    with torch.no_grad():
        if zbuf is None:
            zbuf = _zbuffer(mesh_set, verts_pix, ids, H, W, near, far, cull_backfaces)
        faces, _ = mesh_set.face_buffers(device)
        atlas, tex_info = mesh_set.texture_atlas(device)
        normals = mesh_set.padded_normals(device, f32)
        M, Fmax = normals.shape[:2]
        rgb = torch.empty(B, 3, H, W, device=device)
        depth = torch.empty(B, H, W, device=device)
        want_bary = "bary" in wanted
        bary = torch.empty((B, 3, H, W) if want_bary else (1, 3, 1, 1), device=device)
        slot = torch.empty(B, H, W, dtype=torch.int32, device=device)
        face = torch.empty(B, H, W, dtype=torch.int32, device=device)
        coef = torch.stack([lt["ambient"], lt["diffuse"], lt["specular"]], -1).to(f32).contiguous()
        wdev = warp_device(device)  # initialises warp, before any from_torch (no object drawn: the first call)
        keep: list = []  # the tensors behind the descriptors, alive until the launch is issued
        wp.launch(
            _shade.shade_kernel,
            dim=(B, H, W),
            inputs=[
                launch_array(zbuf, keep),
                mesh_set.max_faces,
                launch_array(ids.to(torch.int32).contiguous(), keep),
                launch_array(faces, keep, wp.vec3i),
                launch_array(verts_pix.detach().to(f32).contiguous(), keep, wp.vec3),
                launch_array(X_cam.detach().to(f32).contiguous(), keep, wp.vec3),
                launch_array(T[..., :3, :3].detach().to(f32).contiguous(), keep, wp.mat33),
                launch_array(mesh_set.padded("albedo", device, f32).detach().contiguous(), keep, wp.vec3),
                launch_array(mesh_set.padded("uvs", device, f32).detach().contiguous(), keep, wp.vec2),
                launch_array(normals.reshape(M, Fmax * 3, 3).contiguous(), keep, wp.vec3),
                launch_array(tex_info, keep, wp.vec3i),
                launch_array(atlas, keep, wp.vec3),
                launch_array(lt["direction"].detach().to(f32).contiguous(), keep, wp.vec3),
                launch_array(coef, keep, wp.vec3),
                launch_array(lt["color"].detach().to(f32).contiguous(), keep, wp.vec3),
                shininess,
                int(bool(shading)),
                int(want_bary),
            ],
            outputs=[launch_array(t, keep) for t in (rgb, depth, bary, slot, face)],
            device=wdev,
            stream=warp_stream(device),
        )
        mask = (slot >= 0)[:, None].to(f32)
        instance = (slot.long() + 1)[:, None] if "instance" in wanted else None
        tri_id = face.long()[:, None] if "tri_id" in wanted else None
        mesh = None
        if "mesh_id" in wanted:
            s = slot.long()
            mesh = torch.where(s >= 0, ids.gather(1, s.clamp(min=0).view(B, -1)).view(B, H, W), -1)[:, None]
    return RenderOutput(rgb=rgb, depth=depth[:, None], mask=mask, instance=instance, tri_id=tri_id,
                        bary=bary if want_bary else None, mesh_id=mesh)
