"""Object meshes: loading (through trimesh), appearance, model points, and packed device copies.

A :class:`Mesh` holds everything the renderer, the losses and the metrics need of one object, in metres:
vertices, faces, per-vertex normals, appearance (vertex colours, a UV texture, or a uniform colour), the
diameter (largest distance between two model points), ``n_points`` surface points sampled with a fixed
seed (the point matching loss uses 3000) and the extents. Device copies are made once per device and
cached; :class:`MeshSet` packs several meshes into padded buffers for one rendering launch.
"""

from __future__ import annotations

import itertools
import operator
import os
import weakref
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import torch
import trimesh

from deepim_warp.checks import ShapeError, check_int

__all__ = [
    "MILLIMETRE_DIAMETER_M", "Mesh", "MeshSet", "check_mesh", "check_metric_size", "corner_normals", "load_mesh",
    "make_box", "make_sphere", "surface_barycentrics", "unit_scale",
]

MILLIMETRE_DIAMETER_M = 5.0
"""A hand-held object's diameter is under this many metres; a larger one suggests millimetres."""

_UNIT_SCALES = {"m": 1.0, "mm": 1e-3, "cm": 1e-2, "auto": 1.0}
"""Metres per file unit of each ``units`` that :func:`load_mesh` takes (``"auto"``: metres, size-checked)."""

_uid = itertools.count()
_edits = [0]  # bumped by every assignment to a Mesh attribute (MeshSet's caches recheck their sources then)
_requires_grad = operator.attrgetter("requires_grad")


@dataclass(eq=False)
class Mesh:
    """One object model, in metres (object frame), ready to render.

    Attributes:
        vertices: (V, 3) float32, metres, object frame.
        faces: (F, 3) int64 vertex indices, counter-clockwise seen from outside.
        normals: (F, 3, 3) float32 unit normal at each corner of each face (object frame): smooth across
            edges whose faces meet at less than 40 degrees, sharp at creases (a box's edges).
        vertex_colors: (V, 3) float32 in [0, 1], or None.
        uvs: (V, 2) float32 texture coordinates (u right, v up, as OBJ/GLB store them), or None.
        texture: (3, Ht, Wt) float32 in [0, 1] (row 0 is the top of the image), or None.
        color: (3,) float32 uniform albedo used when there are neither vertex colours nor a texture.
        points: (n, 3) float32 surface points sampled with a fixed seed (model points for losses/metrics).
        diameter: largest distance between two vertices, metres.
        extents: (3,) float32 size of the axis-aligned bounding box, metres.
        name: a label (file stem by default).
    """

    vertices: torch.Tensor
    faces: torch.Tensor
    normals: torch.Tensor
    vertex_colors: torch.Tensor | None
    uvs: torch.Tensor | None
    texture: torch.Tensor | None
    color: torch.Tensor
    points: torch.Tensor
    diameter: float
    extents: torch.Tensor
    name: str = "mesh"
    uid: int = field(default_factory=lambda: next(_uid), repr=False)
    _device_cache: dict = field(default_factory=dict, repr=False)

    CREASE_DEG = 40.0
    """Faces meeting at a larger angle than this are shaded with a sharp edge between them."""

    def __setattr__(self, name, value):
        object.__setattr__(self, name, value)
        _edits[0] += 1

    @property
    def num_vertices(self) -> int:
        """Number of vertices V."""
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        """Number of triangles F."""
        return int(self.faces.shape[0])

    @property
    def appearance(self) -> Literal["texture", "vertex", "uniform"]:
        """Where the albedo comes from: a UV texture, vertex colours, or the uniform colour."""
        if self.texture is not None:
            return "texture"
        if self.vertex_colors is not None:
            return "vertex"
        return "uniform"

    def to(self, device: torch.device | str) -> dict[str, torch.Tensor | None]:
        """This mesh's tensors on ``device``: uploaded once per device, uploaded again when a tensor is replaced
        or changed in place (its version counter moved, as ``optimizer.step()`` moves it), and when a copy made
        without gradient tracking is asked for where the source requires grad and grad mode is on."""
        key = str(torch.device(device))
        cache = self._device_cache.setdefault(key, {})
        out = {}
        for n in ("vertices", "faces", "normals", "vertex_colors", "uvs", "texture", "color", "points"):
            src = getattr(self, n)
            version = _version(src)
            hit = cache.get(n)
            if (hit is None or hit[0] is not src or hit[1] != version
                    or (src is not None and src.requires_grad and not hit[2].requires_grad
                        and torch.is_grad_enabled())):
                hit = cache[n] = (src, version, src.to(device) if src is not None else None)
            out[n] = hit[2]
        return out


def _version(t: torch.Tensor | None) -> int:
    """``t``'s in-place version counter (-1 for None and for inference tensors, which keep none)."""
    if t is None or t.is_inference():
        return -1
    return t._version


_GEOMETRY = ("vertices", "faces", "normals", "vertex_colors", "uvs", "texture", "color")
_CHECKED: weakref.WeakKeyDictionary[Mesh, tuple] = weakref.WeakKeyDictionary()  # mesh -> the tensors checked


def check_mesh(mesh: Mesh, name: str = "mesh") -> None:
    """Check what the rasterization and shading kernels read of ``mesh`` (they index without bounds checks):
    ``vertices`` float ``(V, 3)``, V >= 1, finite; ``faces`` integer ``(F, 3)`` in ``[0, V)``; ``normals`` float
    ``(F, 3, 3)``; ``vertex_colors`` None or float ``(V, 3)``; ``uvs`` None or float ``(V, 2)``, given with a
    ``texture``; ``texture`` None or float ``(3, Ht, Wt)``; ``color`` float ``(3,)``.

    A mesh built by :func:`load_mesh` passes. Checked again only after one of these tensors was replaced
    (not after an edit in place). Raises ``TypeError`` or :class:`~deepim_warp.checks.ShapeError` /
    ``ValueError`` naming ``name.<field>``.
    """
    if not isinstance(mesh, Mesh):
        raise TypeError(f"{name}: expected a deepim_warp.Mesh (see load_mesh), got {type(mesh).__name__}")
    sources = tuple(getattr(mesh, f) for f in _GEOMETRY)
    done = _CHECKED.get(mesh)
    if done is not None and all(map(operator.is_, done, sources)):
        return

    def tensor(field: str, shape: tuple, optional: bool = False, floating: bool = True):
        x = getattr(mesh, field)
        if x is None and optional:
            return None
        want = f"{'a float' if floating else 'an integer'} tensor of shape ({', '.join(map(str, shape))})"
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"{name}.{field}: expected {want}, got {type(x).__name__}")
        if (x.is_floating_point() != floating or x.is_complex() or x.dtype == torch.bool
                or x.device.type == "meta"):
            raise TypeError(f"{name}.{field}: expected {want}, got {x.dtype} on {x.device}")
        if x.dim() != len(shape) or any(isinstance(n, int) and n != g for n, g in zip(shape, x.shape)):
            raise ShapeError(f"{name}.{field}: expected {want}, got shape {tuple(x.shape)}")
        return x

    v = tensor("vertices", ("V", 3))
    V = int(v.shape[0])
    if V == 0:
        raise ShapeError(f"{name}.vertices: expected at least one vertex, got shape {tuple(v.shape)}")
    if not bool(torch.isfinite(v.detach()).all()):
        raise ValueError(f"{name}.vertices: expected finite values, got {int((~torch.isfinite(v.detach())).sum())} "
                         "non-finite entries")
    f = tensor("faces", ("F", 3), floating=False)
    F = int(f.shape[0])
    if F and (int(f.min()) < 0 or int(f.max()) >= V):
        raise ValueError(f"{name}.faces: expected vertex indices in [0, {V}) ({V} vertices), got min {int(f.min())}, "
                         f"max {int(f.max())}")
    tensor("normals", (F, 3, 3))
    tensor("vertex_colors", (V, 3), optional=True)
    tensor("texture", (3, "Ht", "Wt"), optional=True)
    if mesh.texture is not None and (mesh.texture.shape[1] == 0 or mesh.texture.shape[2] == 0):
        raise ShapeError(f"{name}.texture: expected at least one texel, got shape {tuple(mesh.texture.shape)}")
    if mesh.texture is not None and mesh.uvs is None:
        raise ValueError(f"{name}.uvs: expected (V, 2) texture coordinates with the texture, got None")
    tensor("uvs", (V, 2), optional=True)
    tensor("color", (3,))
    _CHECKED[mesh] = sources


DEFAULT_COLOR = (0.7, 0.7, 0.7)
"""The uniform albedo of a mesh file with no colours, texture or material colour (``load_mesh``'s ``color``)."""


def load_mesh(
    source: str | os.PathLike | trimesh.Trimesh | trimesh.Scene,
    units: Literal["auto", "m", "mm", "cm"] = "auto",
    n_points: int = 3000,
    color: Sequence[float] = DEFAULT_COLOR,
    name: str | None = None,
    seed: int = 0,
) -> Mesh:
    """Load a mesh file (anything trimesh reads: PLY, OBJ+MTL, GLB/GLTF, STL, ...) or a trimesh object.

    Args:
        source: a path, or a ``trimesh.Trimesh`` / ``trimesh.Scene`` (a scene's geometries are merged).
        units: the unit the file's coordinates are in. ``"auto"`` keeps them as metres and raises if the
            mesh looks like millimetres (diameter over 5 m): nothing is ever rescaled silently; pass
            ``units="mm"`` to convert (BOP models are in mm) or ``units="m"`` to keep a large object.
        n_points: how many surface points to sample (uniform by area, fixed ``seed``) for losses/metrics.
        color: uniform albedo in [0, 1] for meshes without vertex colours or texture.
        name: a label; defaults to the file stem.
        seed: seed of the surface sampling.

    Returns:
        A :class:`Mesh` in metres. Its appearance is the file's: vertex or face colours, a texture (an MTL's
        ``map_Kd``, resolved by trimesh relative to the MTL file; a glTF's base colour texture times its
        ``baseColorFactor``, as glTF defines it), or a material colour (``Kd``, ``baseColorFactor``); else
        ``color``.

    Raises:
        FileNotFoundError: the path does not exist. ValueError: a file trimesh cannot read, empty mesh,
        non-finite vertices, faces out of range, a millimetre-looking mesh with ``units="auto"``, or a bad
        ``units``/``n_points``/``color``.
    """
    scale = unit_scale(units)
    n_points = check_int(n_points, "n_points", 1)
    seed = check_int(seed, "seed")
    try:
        color_t = torch.as_tensor(color, dtype=torch.float32)
    except (TypeError, ValueError, RuntimeError):
        color_t = None
    if color_t is None or color_t.shape != (3,) or not bool(((color_t >= 0) & (color_t <= 1)).all()):  # NaN fails
        raise ValueError(f"color: expected 3 values in [0, 1], got {color!r}")

    if isinstance(source, (trimesh.Trimesh, trimesh.Scene)):
        tm = source
        label = name or getattr(source, "metadata", {}).get("name") or "mesh"
    else:
        if not isinstance(source, (str, os.PathLike)) or not os.fspath(source):
            raise TypeError(f"source: expected a mesh file path (str or os.PathLike) or a trimesh.Trimesh / "
                            f"trimesh.Scene, got {source!r:.80}")
        path = os.fspath(source)
        if os.path.isdir(path):
            raise IsADirectoryError(f"source: expected a mesh file, got the folder {path}")
        if not os.path.exists(path):
            raise FileNotFoundError(f"source: no such mesh file: {path}")
        try:
            tm = trimesh.load(path, process=False, resolver=_resolver(path))
        except Exception as exc:  # trimesh raises whatever its loader for the format raises (NotImplementedError
            # for an unknown suffix, a parser's own errors for a broken file)
            raise ValueError(f"source: trimesh cannot read {path}: {type(exc).__name__}: {exc}") from None
        label = name or os.path.splitext(os.path.basename(path))[0]
    if isinstance(tm, trimesh.Scene):
        geoms = [g for g in tm.dump() if isinstance(g, trimesh.Trimesh)] if tm.geometry else []
        if not geoms:
            raise ValueError(f"source: the scene {label!r} holds no triangle mesh")
        tm = geoms[0] if len(geoms) == 1 else trimesh.util.concatenate(geoms)
    if not isinstance(tm, trimesh.Trimesh):
        raise ValueError(f"source: expected a triangle mesh, trimesh loaded a {type(tm).__name__}")
    return mesh_from_trimesh(tm, units=units, n_points=n_points, color=color_t, name=label, seed=seed,
                             _scale=scale)


def unit_scale(units: str, name: str = "units") -> float:
    """Metres per file unit for ``units``, one of ``"auto"``, ``"m"``, ``"cm"``, ``"mm"`` (as :func:`load_mesh`
    takes them; ``"auto"`` is metres, then checked by :func:`check_metric_size`).

    Raises:
        ValueError: another value, naming ``name`` (the caller's argument).
    """
    if not isinstance(units, str) or units not in _UNIT_SCALES:
        raise ValueError(f"{name}: expected one of {sorted(_UNIT_SCALES)}, got {units!r}")
    return _UNIT_SCALES[units]


def check_metric_size(diameter: float, units: str, label: str, name: str = "source") -> None:
    """With ``units="auto"``, refuse a mesh whose diameter (in file units, read as metres) is larger than a
    hand-held object (:data:`MILLIMETRE_DIAMETER_M`): it looks like millimetres and is never rescaled
    silently. Other units are the caller's word and pass.

    Raises:
        ValueError: naming ``name`` and the mesh ``label``.
    """
    if units == "auto" and diameter > MILLIMETRE_DIAMETER_M:
        raise ValueError(
            f"{name}: mesh {label} has a diameter of {diameter:.4g} (in file units), which as metres is "
            f"larger than a hand-held object ({MILLIMETRE_DIAMETER_M} m): it looks like millimetres. "
            f"Pass units='mm' to convert it, or units='m' if it really is that large."
        )


def _resolver(path: str) -> trimesh.resolvers.FilePathResolver:
    """Resolve assets (MTL files, textures) relative to ``path``, including ``../textures/x.png``."""
    try:
        # trimesh >= 5 confines assets to the mesh's folder unless told otherwise; OBJ/MTL files
        # commonly keep textures in a sibling folder.
        return trimesh.resolvers.FilePathResolver(path, allow_anywhere=True)
    except TypeError:  # older trimesh: no sandbox, relative paths resolve as they are
        return trimesh.resolvers.FilePathResolver(path)


def mesh_from_trimesh(
    tm: trimesh.Trimesh,
    units: str,
    n_points: int,
    color: torch.Tensor,
    name: str,
    seed: int,
    _scale: float,
) -> Mesh:
    """Build a :class:`Mesh` from a loaded ``trimesh.Trimesh`` (see :func:`load_mesh`)."""
    vertices = np.asarray(tm.vertices, dtype=np.float64) * _scale
    faces = np.asarray(tm.faces, dtype=np.int64)
    if len(vertices) == 0 or len(faces) == 0:
        raise ValueError(f"source: mesh {name!r} is empty ({len(vertices)} vertices, {len(faces)} faces)")
    if not np.isfinite(vertices).all():
        raise ValueError(f"source: mesh {name!r} has {int((~np.isfinite(vertices)).sum())} non-finite coordinates")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"source: mesh {name!r} has face indices outside [0, {len(vertices)})")

    diameter = _diameter(vertices)
    check_metric_size(diameter, units, repr(name))

    vertex_colors = uvs = texture = None
    visual = tm.visual
    if isinstance(visual, trimesh.visual.TextureVisuals):
        # A texture needs a UV per vertex; without them (an MTL's Kd with no ``vt``, a GLB's baseColorFactor
        # with no TEXCOORD) the material's colour still applies, as a uniform albedo.
        has_uv = visual.uv is not None and len(visual.uv) == len(vertices)
        image = _material_image(visual.material) if has_uv else None
        if image is not None:
            uvs = torch.as_tensor(np.asarray(visual.uv, dtype=np.float32))
            texture = torch.as_tensor(image).permute(2, 0, 1).contiguous()
        else:
            base = _material_color(visual.material)
            if base is not None:
                color = torch.as_tensor(base)
    elif isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind in ("vertex", "face"):
        vc = np.asarray(visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0
        vertex_colors = torch.as_tensor(vc)

    normals = corner_normals(vertices, faces, Mesh.CREASE_DEG)
    rng = np.random.default_rng(seed)
    points = _sample_surface(vertices, faces, n_points, rng)
    return Mesh(
        vertices=torch.as_tensor(vertices, dtype=torch.float32),
        faces=torch.as_tensor(faces),
        normals=torch.as_tensor(normals, dtype=torch.float32),
        vertex_colors=vertex_colors,
        uvs=uvs,
        texture=texture,
        color=color,
        points=torch.as_tensor(points, dtype=torch.float32),
        diameter=float(diameter),
        extents=torch.as_tensor(vertices.max(0) - vertices.min(0), dtype=torch.float32),
        name=name,
    )


def make_box(extents: Sequence[float] = (0.1, 0.1, 0.1), color=(0.7, 0.7, 0.7), n_points: int = 3000) -> Mesh:
    """A closed box of 12 triangles centred at the origin, ``extents`` (x, y, z) in metres."""
    tm = trimesh.creation.box(extents=list(extents))
    return mesh_from_trimesh(tm, "m", n_points, torch.as_tensor(color, dtype=torch.float32), "box", 0, 1.0)


def make_sphere(radius: float = 0.05, subdivisions: int = 3, color=(0.7, 0.7, 0.7), n_points: int = 3000) -> Mesh:
    """An icosphere centred at the origin (20 * 4**subdivisions triangles), ``radius`` in metres."""
    tm = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return mesh_from_trimesh(tm, "m", n_points, torch.as_tensor(color, dtype=torch.float32), "sphere", 0, 1.0)


def _diameter(vertices: np.ndarray) -> float:
    """Largest distance between two vertices: exact, over the convex hull's vertices."""
    pts = vertices
    if len(pts) > 64:
        from scipy.spatial import ConvexHull, QhullError

        try:
            pts = pts[ConvexHull(pts).vertices]
        except (QhullError, ValueError):  # flat or degenerate point sets have no 3-D hull: use all points
            pass
    best = 0.0
    t = torch.as_tensor(pts)
    for i in range(0, len(t), 2048):
        best = max(best, float(torch.cdist(t[i:i + 2048], t).max()))
    return best


def corner_normals(vertices: np.ndarray, faces: np.ndarray, crease_deg: float) -> np.ndarray:
    """(F, 3, 3) corner normals: at each corner, the area-weighted mean normal of the faces around that
    vertex that meet this face at less than ``crease_deg`` (so creases stay sharp, curved parts smooth).

    Pathological fans (more than 2e7 corner pairs) fall back to plain face normals.
    """
    v = vertices[faces]
    fn = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])  # area-weighted
    unit = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-30)
    F = len(faces)
    inc_v = faces.reshape(-1)  # incidence i = 3 f + k
    order = np.argsort(inc_v, kind="stable")
    counts = np.bincount(inc_v, minlength=len(vertices))
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    size = counts[inc_v[order]]  # group size of each sorted incidence
    total = int((size.astype(np.int64)).sum())
    if total > 20_000_000:
        return np.repeat(unit[:, None], 3, axis=1)
    i_sorted = np.repeat(np.arange(len(order)), size)
    group_start = np.repeat(starts[inc_v[order]], size)
    offset = np.arange(total) - np.repeat(np.cumsum(size) - size, size)
    j_sorted = group_start + offset
    fi, fj = order[i_sorted] // 3, order[j_sorted] // 3
    keep = (unit[fi] * unit[fj]).sum(1) > np.cos(np.deg2rad(crease_deg))
    tgt, src = order[i_sorted[keep]], fn[fj[keep]]  # each kept pair adds its face normal into its corner
    acc = np.stack([np.bincount(tgt, weights=src[:, c], minlength=3 * F) for c in range(3)], 1)  # np.add.at's sums
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    acc = np.where(norm > 0, acc / np.maximum(norm, 1e-30), np.repeat(unit, 3, axis=0))
    return acc.reshape(F, 3, 3)


def _sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` points uniform by area on the surface (vertices when the surface has no area)."""
    v = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)
    if area.sum() <= 0:
        return vertices[rng.integers(0, len(vertices), n)]
    idx, w = surface_barycentrics(area, n, rng)
    return (v[idx] * w[:, :, None]).sum(1)


def surface_barycentrics(area: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` places uniform over a surface of faces with these areas (sum > 0): ``(n,)`` face indices drawn by
    area and ``(n, 3)`` barycentric weights uniform in each face."""
    idx = rng.choice(len(area), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    return idx, np.stack([1 - s, s * (1 - r2), s * r2], axis=1)


def _material_image(material, dtype=np.float32) -> np.ndarray | None:
    """(H, W, 3) albedo texture in [0, 1] of a trimesh material, or None: a simple material's image, or a PBR
    material's base colour texture times its ``baseColorFactor`` (glTF 2.0: the factor's RGB multiplies the
    sampled texels; its alpha is not a colour and is dropped)."""
    image = getattr(material, "image", None)
    factor = None
    if image is None:
        image = getattr(material, "baseColorTexture", None)
        factor = getattr(material, "baseColorFactor", None)
    if image is None:
        return None
    arr = np.asarray(image.convert("RGB"), dtype=dtype) / dtype(255.0)
    if factor is not None:
        arr = arr * _rgb01(factor, dtype)
    return arr


def _material_color(material, dtype=np.float32) -> np.ndarray | None:
    """(3,) uniform diffuse/base colour in [0, 1] of a material without a texture image, or None."""
    c = getattr(material, "diffuse", None)
    if c is None:
        c = getattr(material, "baseColorFactor", None)
    if c is None:
        return None
    return _rgb01(c, dtype)


def _rgb01(c, dtype=np.float32) -> np.ndarray:
    """(3,) RGB in [0, 1] of a material colour (RGB or RGBA)."""
    raw = np.asarray(c)
    rgb = raw[:3].astype(dtype)
    # The scale follows the type, never the values: trimesh keeps material colours as integers in 0-255 (an
    # MTL's Kd of 0.004 becomes 1, a near-black that must stay near-black), floats are in [0, 1] already.
    if np.issubdtype(raw.dtype, np.integer):
        rgb = rgb / dtype(255.0)
    return np.clip(rgb, 0.0, 1.0)


class MeshSet:
    """Several meshes packed for one rendering launch.

    Faces are packed once per device into ``faces (M, Fmax, 3) int32`` (padding: face 0) with
    ``face_count (M,) int32`` (:meth:`face_buffers`). Per-vertex tensors are padded to ``(M, Vmax, C)`` by
    :meth:`padded` from the meshes' cached device copies. A padded buffer is kept and reused while the
    meshes' tensors it came from stay the same objects and none of them requires grad; when one does, it is
    re-padded on every call so that gradients reach the mesh's own ``vertices``, ``vertex_colors``,
    ``color`` or ``texture`` tensor.

    A mesh's geometry may be replaced after the set was made (``mesh.faces = ...``, ``mesh.vertices = ...``):
    ``max_vertices``, ``max_faces`` and every buffer follow it (each buffer is rebuilt when the vertex or face
    count of any mesh changes, as well as when one of its own source tensors is replaced).
    """

    def __init__(self, meshes: Sequence[Mesh]):
        if len(meshes) == 0:
            raise ValueError("meshes: expected at least one Mesh, got an empty sequence")
        for i, m in enumerate(meshes):
            if not isinstance(m, Mesh):
                raise TypeError(f"meshes[{i}]: expected a deepim_warp.Mesh (see load_mesh), got {type(m).__name__}")
        self.meshes = list(meshes)
        self._counts: tuple[int, tuple] = (-1, ())
        self._buffers: dict[tuple, tuple[tuple, tuple, object]] = {}
        self._source_lists: dict[tuple, tuple[int, tuple, tuple]] = {}

    def _layout(self) -> tuple[tuple[int, ...], tuple[int, ...], int, int]:
        """``(vertex counts, face counts, max_vertices, max_faces)`` of the meshes, counted again only after a
        Mesh attribute was assigned somewhere; the same tuple object while the counts stay the same (the
        buffer caches compare it by identity)."""
        edits, layout = self._counts
        if edits != _edits[0]:
            for i, m in enumerate(self.meshes):  # (each mesh once, and again only when a tensor was replaced)
                check_mesh(m, f"meshes[{i}]")
            nv = tuple(m.num_vertices for m in self.meshes)
            nf = tuple(m.num_faces for m in self.meshes)
            if layout[:2] != (nv, nf):
                layout = (nv, nf, max(nv), max(nf))
            self._counts = (_edits[0], layout)
        return layout

    @property
    def max_vertices(self) -> int:
        """Vmax: the largest vertex count of the meshes (the padded size of per-vertex buffers)."""
        return self._layout()[2]

    @property
    def max_faces(self) -> int:
        """Fmax: the largest face count of the meshes (the padded size of per-face buffers)."""
        return self._layout()[3]

    def _sources(self, fields: tuple[str, ...]) -> tuple[tuple, tuple]:
        """Every mesh's ``fields`` (None included) and the tensors among them, collected again only after a
        Mesh attribute was assigned somewhere (a set of hundreds of meshes is looked up several times a render)."""
        hit = self._source_lists.get(fields)
        if hit is None or hit[0] != _edits[0]:
            sources = tuple(getattr(m, f) for m in self.meshes for f in fields)
            hit = (_edits[0], sources, tuple(t for t in sources if t is not None))
            self._source_lists[fields] = hit
        return hit[1], hit[2]

    def _cached(self, key: tuple, fields: Sequence[str], build, detached: bool = False):
        """``build()``, reused while every mesh's ``fields`` are the same tensors, no mesh's vertex or face
        count changed (padding and uniform colours follow them) and none of the fields requires grad
        (``detached``: the result carries no gradient anyway, so reuse it regardless)."""
        sources, tensors = self._sources(tuple(fields))
        if not detached and any(map(_requires_grad, tensors)):
            return build()  # gradients must reach the meshes' own tensors: no stale, detached copy
        layout = self._layout()
        hit = self._buffers.get(key)
        if (hit is None or hit[1] is not layout
                or (hit[0] is not sources and not all(map(operator.is_, hit[0], sources)))):
            hit = (sources, layout, build())  # keeping the sources also keeps their ids from being reused
            self._buffers[key] = hit
        return hit[2]

    def __len__(self) -> int:
        return len(self.meshes)

    def face_buffers(self, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        """``faces (M, Fmax, 3) int32`` and ``face_count (M,) int32`` on ``device`` (built once per device, and
        again when a mesh's ``faces`` are replaced or a vertex or face count changes)."""

        def build():
            faces = torch.zeros(len(self.meshes), self.max_faces, 3, dtype=torch.int32)
            for i, m in enumerate(self.meshes):
                faces[i, : m.num_faces] = m.faces.to(torch.int32)
            count = torch.tensor([m.num_faces for m in self.meshes], dtype=torch.int32)
            return faces.to(device), count.to(device)

        return self._cached(("faces", str(torch.device(device))), ("faces",), build, detached=True)

    def vertex_counts(self, device) -> torch.Tensor:
        """``(M,)`` int64 number of vertices of each mesh on ``device`` (the rest of :meth:`padded` is padding;
        cached, so a render loop copies it to the device once)."""
        return self._cached(("vertex_counts", str(torch.device(device))), ("vertices",),
                            lambda: torch.tensor([m.num_vertices for m in self.meshes], device=device), detached=True)

    def padded_normals(self, device, dtype) -> torch.Tensor:
        """(M, Fmax, 3, 3) corner normals of every mesh, zero-padded, on ``device`` in ``dtype``."""

        def build():
            rows = [m.to(device)["normals"].to(dtype) for m in self.meshes]
            return torch.stack([torch.nn.functional.pad(r, (0, 0, 0, 0, 0, self.max_faces - len(r))) for r in rows])

        return self._cached(("normals", str(torch.device(device)), dtype), ("normals",), build)

    def padded(self, name: Literal["vertices", "albedo", "uvs"], device, dtype) -> torch.Tensor:
        """(M, Vmax, C) per-vertex tensor ``name`` of every mesh, zero-padded, on ``device`` in ``dtype``.

        ``albedo`` is the vertex colours, the uniform colour repeated, or white for textured meshes.
        ``uvs`` is zero for meshes without a texture.
        """
        fields = {"albedo": ("vertex_colors", "texture", "color"), "uvs": ("uvs",)}.get(name, (name,))
        return self._cached((name, str(torch.device(device)), dtype), fields,
                            lambda: self._pad_vertices(name, device, dtype))

    def _pad_vertices(self, name: str, device, dtype) -> torch.Tensor:
        rows = []
        for m in self.meshes:
            d = m.to(device)
            if name == "albedo":
                if d["vertex_colors"] is not None:
                    t = d["vertex_colors"]
                elif d["texture"] is not None:
                    t = torch.ones(m.num_vertices, 3, device=device)
                else:
                    t = d["color"].expand(m.num_vertices, 3)
            elif name == "uvs":
                t = d["uvs"] if d["uvs"] is not None else torch.zeros(m.num_vertices, 2, device=device)
            else:
                t = d[name]
            rows.append(torch.nn.functional.pad(t.to(dtype), (0, 0, 0, self.max_vertices - m.num_vertices)))
        return torch.stack(rows)

    def texture_atlas(self, device) -> tuple[torch.Tensor, torch.Tensor]:
        """All textures packed for the fused shading kernel: ``atlas (T, 3) float32`` texels (row-major,
        row 0 = top of each image) and ``tex_info (M, 3) int32`` = (offset, width, height), width 0 for
        meshes without a texture. Rebuilt only when a mesh's texture tensor is replaced (the atlas is a
        detached copy: the fused kernel that reads it carries no gradient)."""

        def build():
            chunks, info, offset = [], [], 0
            for m in self.meshes:
                t = m.to(device)["texture"]
                if t is None:
                    info.append((0, 0, 0))
                    continue
                _, h, w = t.shape
                chunks.append(t.detach().to(torch.float32).permute(1, 2, 0).reshape(-1, 3))
                info.append((offset, w, h))
                offset += h * w
            atlas = torch.cat(chunks) if chunks else torch.zeros(1, 3, device=device)
            return atlas.contiguous(), torch.tensor(info, dtype=torch.int32, device=device)

        return self._cached(("atlas", str(torch.device(device))), ("texture",), build, detached=True)

    def textures(self, device) -> list[torch.Tensor | None]:
        """Each mesh's (3, Ht, Wt) texture on ``device``, or None."""
        return [m.to(device)["texture"] for m in self.meshes]


_SET_CACHE: OrderedDict[tuple[int, ...], MeshSet] = OrderedDict()


def as_mesh_set(meshes: Mesh | Sequence[Mesh] | MeshSet) -> MeshSet:
    """A :class:`MeshSet` for ``meshes``; sets for the same meshes are reused (small LRU cache)."""
    if isinstance(meshes, MeshSet):
        return meshes
    if isinstance(meshes, Mesh):
        meshes = [meshes]
    if not isinstance(meshes, Sequence):
        raise TypeError(f"meshes: expected a Mesh, a sequence of Mesh or a MeshSet, got {type(meshes).__name__}")
    key = tuple(m.uid if isinstance(m, Mesh) else -1 for m in meshes)
    if -1 in key or key not in _SET_CACHE:
        ms = MeshSet(meshes)
        _SET_CACHE[key] = ms
        while len(_SET_CACHE) > 32:
            _SET_CACHE.popitem(last=False)
    _SET_CACHE.move_to_end(key)
    return _SET_CACHE[key]
