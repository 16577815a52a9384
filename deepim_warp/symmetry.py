"""Object symmetries: the set of model-frame transforms under which an object looks the same.

A symmetry ``S (4, 4)`` maps the model onto itself, so a pose ``T_co`` and ``T_co @ S`` render identically.
Symmetry sets are ``(S, 4, 4)`` tensors whose first entry is the identity, in metres. They come from BOP
``models_info.json`` entries (:func:`symmetries_from_bop`) or from the mesh itself (:func:`find_symmetries`:
the turns under which its shape *and* its colours map onto themselves, which is what makes two renders
equal) and serve the metrics (errors against every symmetric ground truth, an estimate matching one of them:
:func:`deepim_warp.metrics.pose_errors`) and the training loss (the closest of the equivalent targets, paper
section 4.5, through :func:`deepim_warp.losses.closest_target`). :func:`closest_symmetric_pose` picks the
equivalent ground truth closest by mean model-point distance.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence

import numpy as np
import torch

from deepim_warp.checks import ShapeError, check_bool, check_int, check_rotation, check_same_device, check_shape
from deepim_warp.geometry import check_pose
from deepim_warp.mesh import Mesh, surface_barycentrics

__all__ = ["closest_symmetric_pose", "find_symmetries", "symmetric_pose_distances", "symmetries_from_bop"]

_MM = 1e-3  # metres per millimetre


def _numbers(value: object, count: int, name: str) -> list[float]:
    if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != count:
        raise ValueError(f"{name}: expected a list of {count} numbers, got {value!r}")
    out = []
    for v in value:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"{name}: expected {count} finite numbers, got {value!r}")
        out.append(float(v))
    return out


def _axis_angle_matrix(axis: torch.Tensor, angle: float) -> torch.Tensor:
    """Rodrigues' formula in float64 (axis a unit 3-vector)."""
    K = torch.tensor(
        [[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]], dtype=torch.float64
    )
    eye = torch.eye(3, dtype=torch.float64)
    return eye + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def symmetries_from_bop(
    info: Mapping,
    n_continuous: int = 36,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Symmetry transforms of an object from its BOP ``models_info.json`` entry, identity first.

    - ``info["symmetries_discrete"]``: a list of 16 numbers each, a row-major 4x4 transform with the
      translation in millimetres (converted to metres here).
    - ``info["symmetries_continuous"]``: a list of ``{"axis": [x, y, z], "offset": [x, y, z]}`` (offset in
      millimetres, a point on the axis; 0 if missing). Each is discretised into ``n_continuous`` rotations
      by ``2 pi i / n_continuous``, ``i = 0 .. n_continuous - 1`` about the axis through the offset
      (``x -> R (x - o) + o``), so the default 36 steps are every 10 degrees.

    They are combined as the BOP toolkit does (``misc.get_symmetry_transformations``): every discretised
    continuous symmetry ``C`` composed after every discrete one ``D`` (including the identity), ``C @ D``;
    several continuous entries are listed one after the other, not composed with each other. Two deliberate
    differences from the toolkit: the step count is given directly (the toolkit derives it from a maximum
    step as a fraction of the diameter), and ``i = 0`` is kept, so the plain discrete symmetries and the
    identity are always in the set (the toolkit starts at ``i = 1``, which drops them when a continuous
    symmetry is present). The order is discrete-major: entry ``j * n_continuous + i`` is ``C_i @ D_j``
    (``D_0`` the identity, ``C_0`` the identity), and duplicates (within 1e-9) are then removed, keeping the
    first.

    Args:
        info: one object's entry of ``models_info.json`` (a dict); other keys are ignored.
        n_continuous: number of steps per continuous symmetry, at least 1.
        dtype: output dtype (the set is built in float64).
        device: output device.

    Returns:
        ``(S, 4, 4)`` transforms in the model frame, metres, ``S >= 1``, ``[0]`` the identity.

    Raises:
        TypeError: ``info`` is not a mapping, its symmetry entries are not lists, or ``n_continuous`` is
            not an int.
        ValueError: a malformed entry (named as ``info['symmetries_discrete'][i]`` and the like, with its
            value), a discrete transform whose rotation block is not a rotation or whose last row is not
            ``0 0 0 1``, a zero axis, or ``n_continuous < 1``.
    """
    if not isinstance(info, Mapping):
        raise TypeError(f"info: expected a dict (one models_info.json entry), got {type(info).__name__}")
    n_continuous = check_int(n_continuous, "n_continuous", 1)

    discrete = [torch.eye(4, dtype=torch.float64)]
    entries = info.get("symmetries_discrete", []) or []
    if not isinstance(entries, Sequence) or isinstance(entries, (str, bytes)):
        raise TypeError(f"info['symmetries_discrete']: expected a list, got {entries!r}")
    for i, sym in enumerate(entries):
        name = f"info['symmetries_discrete'][{i}]"
        S = torch.tensor(_numbers(sym, 16, name), dtype=torch.float64).reshape(4, 4)
        # models_info.json stores about 6 significant digits: check loosely, then snap to the nearest
        # rotation so that composed symmetries stay rigid.
        check_rotation(S[:3, :3], name, atol=1e-4)
        if not torch.allclose(S[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-6):
            raise ValueError(f"{name}: expected the last row to be (0, 0, 0, 1), got {S[3].tolist()}")
        U, _, Vh = torch.linalg.svd(S[:3, :3])
        S[:3, :3] = U @ Vh
        S[:3, 3] *= _MM
        discrete.append(S)

    continuous: list[torch.Tensor] = []
    entries = info.get("symmetries_continuous", []) or []
    if not isinstance(entries, Sequence) or isinstance(entries, (str, bytes)):
        raise TypeError(f"info['symmetries_continuous']: expected a list, got {entries!r}")
    for i, sym in enumerate(entries):
        name = f"info['symmetries_continuous'][{i}]"
        if not isinstance(sym, Mapping) or "axis" not in sym:
            raise ValueError(f"{name}: expected a dict with 'axis' and 'offset', got {sym!r}")
        axis = torch.tensor(_numbers(sym["axis"], 3, f"{name}['axis']"), dtype=torch.float64)
        offset = torch.tensor(_numbers(sym.get("offset", [0, 0, 0]), 3, f"{name}['offset']"), dtype=torch.float64)
        norm = float(axis.norm())
        if norm < 1e-12:
            raise ValueError(f"{name}['axis']: expected a non-zero axis, got {sym['axis']!r}")
        axis = axis / norm
        offset = offset * _MM
        for k in range(n_continuous):
            R = _axis_angle_matrix(axis, 2.0 * math.pi * k / n_continuous)
            C = torch.eye(4, dtype=torch.float64)
            C[:3, :3] = R
            C[:3, 3] = offset - R @ offset
            continuous.append(C)

    if continuous:
        syms = torch.stack([C @ D for D in discrete for C in continuous])
    else:
        syms = torch.stack(discrete)
    # Drop duplicates (for instance the identity repeated by several continuous entries), keeping order.
    flat = syms.reshape(len(syms), 16)
    keep: list[int] = []
    for i in range(len(flat)):
        if not any(bool((flat[i] - flat[j]).abs().max() < 1e-9) for j in keep):
            keep.append(i)
    return syms[keep].to(dtype=dtype, device=device)


# --------------------------------------------------------------------------------------------------------------
# symmetries found on the mesh

_FOLDS = (2, 3, 4, 5, 6, 8)  # the n-fold turns tried about each candidate axis
_CONTINUOUS_PROBES = (23.0, 47.0, 91.0, 137.0, 173.0)  # degrees: an axis passing all of them is continuous


def find_symmetries(
    mesh: Mesh,
    *,
    shape_tol: float = 0.003,
    outlier_tol: float = 0.015,
    color_tol: float = 0.01,
    color_outlier_tol: float = 0.1,
    normal_tol: float = 0.05,
    continuous_steps: int = 360,
    samples: int = 4000,
    reference: int = 40000,
    seed: int = 0,
    max_transforms: int = 1440,
) -> torch.Tensor:
    """The turns under which a mesh looks the same, shape and colours: its symmetry set, identity first.

    Two poses ``T`` and ``T @ S`` render the same image exactly when ``S`` maps the surface onto itself with
    its colours (the light is the camera's, so shading follows). That is tested on surface samples: ``samples``
    points with their colours (vertex colours, the texture, or the uniform colour) are turned by a candidate
    ``S`` and matched to their nearest neighbours among ``reference`` independent samples of the same surface.
    ``S`` is a symmetry when, in excess of what the identity scores (the sampling's own spacing),

    - the mean distance is under ``shape_tol`` times the diameter,
    - the 99.5th percentile of the distance is under ``outlier_tol`` times the diameter (a small part that
      moves, such as a mug's handle or a plug's earth pin, is caught here even when the mean hardly moves), and
    - the mean absolute colour difference (RGB in [0, 1], averaged over the channels) is under ``color_tol``,
      and its 99.5th percentile under ``color_outlier_tol`` (a small mark that moves, such as an LED), and
    - the mean of ``1 - cos`` of the angle between the turned and the matched surface normals, which set the
      shading, is under ``normal_tol`` (a thin object whose two sides differ: a ruler's bevelled edge is a
      small distance but a large change of normals).

    Candidate axes go through the surface's area centroid along its principal axes, and also, where two or
    three principal moments are equal within 5% (a square section, a cylinder, a cube), along directions
    every 3 degrees in that plane or, all three equal, through the mesh's vertices, edge midpoints and face
    centroids (up to 5000 of them: a cube's axes, whatever its orientation) and about 8 degrees apart over the
    sphere. About each axis: turns by 1/2,
    1/3, 1/4, 1/5, 1/6 and 1/8 (over the sphere 1/2 to 1/5); an axis that passes five unrelated angles is
    continuous and is discretised into ``continuous_steps`` turns (1 degree by default: the closest target
    the loss picks is then within half a degree). The set returned is a group, every element of which
    passes the test: the accepted turns join it one by one, the best first, each with every product it
    makes, and a turn that would bring in a product that fails (turns that only nearly pass, on a thin or
    nearly round object, do) or more than ``max_transforms`` elements is left out. An object that looks the
    same about two axes (a plain sphere) keeps the turns about one of them, with a warning.

    The defaults were set on the packed bundle, each object's turns rendered against the identity (see
    ``benchmarks/RESULTS.md`` and ``docs/symmetries.png``): on a surface of 10 to 30 cm a mean shift of 0.3% of
    the diameter is about half a millimetre, under a pixel at a metre. Features under about 0.5% of the surface
    (a dimmer's screw holes) can go unnoticed.

    Args:
        mesh: a :class:`~deepim_warp.mesh.Mesh`.
        shape_tol, outlier_tol, color_tol, color_outlier_tol, normal_tol: the thresholds above.
        continuous_steps: turns per continuous axis.
        samples, reference: surface samples turned and matched against.
        seed: the samples' seed (the result is deterministic).
        max_transforms: the most transforms returned.

    Returns:
        ``(S, 4, 4)`` float32 CPU transforms in the model frame (metres), ``S >= 1``, ``[0]`` the identity; a
        turn about an axis through the centroid ``c`` is ``x -> R (x - c) + c``.

    Raises:
        TypeError: ``mesh`` is not a Mesh.
        ValueError: a non-positive tolerance or count, a seed that is not an int >= 0, or a mesh without area.
    """
    from scipy.spatial import cKDTree

    if not isinstance(mesh, Mesh):
        raise TypeError(f"mesh: expected a deepim_warp.Mesh, got {type(mesh).__name__}")
    for name, v in (("shape_tol", shape_tol), ("outlier_tol", outlier_tol), ("color_tol", color_tol),
                    ("color_outlier_tol", color_outlier_tol), ("normal_tol", normal_tol)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 < v < math.inf:
            raise ValueError(f"{name}: expected a number > 0, got {v!r}")
    continuous_steps = check_int(continuous_steps, "continuous_steps", 1)
    samples = check_int(samples, "samples", 1)
    reference = check_int(reference, "reference", 1)
    max_transforms = check_int(max_transforms, "max_transforms", 1)
    seed = check_int(seed, "seed")

    V = mesh.vertices.detach().double().cpu().numpy()
    F = mesh.faces.detach().long().cpu().numpy()
    tri = V[F]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = float(area.sum())
    if not total > 0:
        raise ValueError(f"mesh: {mesh.name!r} has no surface area (all {len(F)} faces are degenerate)")
    # Area centroid and second moments of the surface, exact per triangle (uniform density).
    c = (area[:, None] * tri.mean(1)).sum(0) / total
    t0 = tri - c
    s = t0.sum(1)
    M = (area[:, None, None] * (np.einsum("fki,fkj->fij", t0, t0) + np.einsum("fi,fj->fij", s, s)) / 12.0).sum(0)
    moments, axes = np.linalg.eigh(M / total)

    rng = np.random.default_rng(seed)
    P_ref, C_ref, N_ref = _surface_samples(mesh, V, F, area, reference, rng)
    P, C, N = _surface_samples(mesh, V, F, area, samples, rng)
    tree = cKDTree(P_ref)
    d = float(mesh.diameter)

    def score(R: np.ndarray, n: int) -> tuple[float, float, float, float, float]:
        dist, j = tree.query((P[:n] - c) @ R.T + c)
        dc = np.abs(C_ref[j] - C[:n]).mean(1)
        dn = 1.0 - ((N[:n] @ R.T) * N_ref[j]).sum(1)  # 1 - cos of the normals' angle: the shading
        return (float(dist.mean()), float(np.quantile(dist, 0.995)), float(dc.mean()),
                float(np.quantile(dc, 0.995)), float(dn.mean()))

    floor = score(np.eye(3), samples)
    limits = (shape_tol * d, outlier_tol * d, color_tol, color_outlier_tol, normal_tol)
    quick = min(samples, 100)  # most candidates fail by far: a first look at a few samples, all at once
    bound = 0.05 * d  # a farther neighbour counts as this far (a quicker search, and a failing look anyway)
    d_q, j_q = tree.query(P[:quick])
    floor_quick = (d_q.mean(), np.abs(C_ref[j_q] - C[:quick]).mean())

    def plausible(Rs: list[np.ndarray]) -> np.ndarray:
        """(K,) bool: the turns that the first ``quick`` samples do not already rule out."""
        if not Rs:
            return np.zeros(0, bool)
        Y = np.einsum("kij,nj->kni", np.stack(Rs), P[:quick] - c) + c
        dist, j = tree.query(Y.reshape(-1, 3), distance_upper_bound=bound, workers=-1)
        j = np.minimum(j, len(P_ref) - 1)  # (missing neighbours: their colour term no longer matters)
        mean = np.minimum(dist, bound).reshape(len(Rs), quick).mean(1)
        col = np.abs(C_ref[j].reshape(len(Rs), quick, 3) - C[None, :quick]).mean((1, 2))
        return (mean - floor_quick[0] <= 3 * limits[0]) & (col - floor_quick[1] <= 3 * limits[2])

    verdicts: dict[bytes, bool] = {}

    def passes(R: np.ndarray) -> bool:
        key = np.round(R, 6).tobytes()
        if key not in verdicts:
            verdicts[key] = bool(plausible([R])[0]) and all(
                v - f < lim for v, f, lim in zip(score(R, samples), floor, limits))
        return verdicts[key]

    # Which turns an axis can have follows from the second moments, which every symmetry preserves: a turn
    # other than a half turn (and a continuous one) needs equal moments across the axis, unless all three are.
    candidates, round_ = _candidate_axes(moments, axes, _feature_directions(V, F, c))
    round_axes = [a for a, r in zip(candidates, round_) if r]
    probes = [_turn(a, math.radians(g)) for a in round_axes for g in _CONTINUOUS_PROBES]
    ok = plausible(probes).reshape(len(round_axes), len(_CONTINUOUS_PROBES)).all(1) if round_axes else []
    continuous: list[np.ndarray] = []
    for a, o in zip(round_axes, ok):
        if (o and len(_distinct_axes([*continuous, a])) > len(continuous)
                and all(passes(_turn(a, math.radians(g))) for g in _CONTINUOUS_PROBES)):
            continuous.append(a)
            if len(continuous) > 1:
                break  # a second axis: a sphere (the other axes need not be tried)
    if len(continuous) > 1:
        warnings.warn(
            f"mesh {mesh.name!r} looks the same under turns about several axes (a sphere): only the "
            "turns about the first are kept", stacklevel=2,
        )
        continuous = continuous[:1]
    generators: list[np.ndarray] = []
    if continuous:
        a = continuous[0]
        generators_step = _turn(a, 2.0 * math.pi / continuous_steps)
        generators.append(generators_step)
        # What a single continuous axis allows besides: half turns about axes perpendicular to it.
        u = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        u /= np.linalg.norm(u)
        w = np.cross(a, u)
        for k in range(60):
            t = math.pi * k / 60
            b = math.cos(t) * u + math.sin(t) * w
            if passes(_turn(b, math.pi)):
                generators.append(_turn(b, math.pi))
                break  # one such flip generates the rest with the continuous turns
    else:
        folds = _FOLDS if len(candidates) < 100 else (2, 3, 4, 5)  # over the sphere: the polyhedral turns
        turns = [_turn(a, 2.0 * math.pi / n) for a, r in zip(candidates, round_) for n in (folds if r else (2,))]
        generators = [R for R, o in zip(turns, plausible(turns)) if o and passes(R)]
    # A symmetry set is a group: each product of two symmetries is one too. Turns that only nearly pass (a
    # thin or nearly round object) break that, and their products drift away from the object. So the
    # generators join one by one, best first, and one whose closure holds a product that fails is left out.
    generators.sort(key=lambda R: score(R, samples)[0])
    group, kept = np.eye(3)[None], []
    for R in generators:
        if np.abs(group.reshape(-1, 9) - R.reshape(1, 9)).max(axis=1).min() < 1e-6:
            continue  # already a product of the kept ones
        trial = _closure([*kept, R], passes, max_transforms)
        if trial is not None:
            group, kept = trial, [*kept, R]
    if continuous and not any(R is generators_step for R in kept):
        warnings.warn(f"mesh {mesh.name!r}: its turns about the axis {continuous[0].round(3).tolist()} pass the "
                      f"probes but not all {continuous_steps} steps; that axis is left out", stacklevel=2)
    out = np.tile(np.eye(4), (len(group), 1, 1))
    out[:, :3, :3] = group
    out[:, :3, 3] = c - group @ c
    return torch.from_numpy(out).float()


def _surface_samples(mesh: Mesh, V, F, area, n: int, rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``n`` points uniform over the surface (area-weighted faces, uniform barycentrics), their colours and
    their shading normals (the mesh's corner normals interpolated, as the renderer shades)."""
    f, w = surface_barycentrics(area, n, rng)
    points = np.einsum("nk,nkj->nj", w, V[F[f]])
    normals = np.einsum("nk,nkj->nj", w, mesh.normals.detach().double().cpu().numpy()[f])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    # The renderer's albedo: the vertex colours (white for a textured mesh without them, else the uniform colour),
    # times the texture where there is one.
    if mesh.vertex_colors is not None:
        vc = mesh.vertex_colors.detach().double().cpu().numpy()
        colors = np.einsum("nk,nkj->nj", w, vc[F[f]])
    elif mesh.texture is not None:
        colors = np.ones((n, 3))
    else:
        colors = np.broadcast_to(mesh.color.detach().double().cpu().numpy(), (n, 3))
    if mesh.texture is not None and mesh.uvs is not None:
        uv = np.einsum("nk,nkj->nj", w, mesh.uvs.detach().double().cpu().numpy()[F[f]])
        tex = mesh.texture.detach().double().cpu().numpy()  # (3, Ht, Wt), row 0 the top (v = 1)
        ht, wt = tex.shape[1:]
        col = np.clip(np.round((uv[:, 0] % 1.0) * wt - 0.5), 0, wt - 1).astype(np.int64)
        row = np.clip(np.round((1.0 - uv[:, 1] % 1.0) * ht - 0.5), 0, ht - 1).astype(np.int64)
        colors = colors * tex[:, row, col].T
    return points, colors, normals


def _turn(axis: np.ndarray, angle: float) -> np.ndarray:
    return _axis_angle_matrix(torch.from_numpy(np.asarray(axis, np.float64)), angle).numpy()


_MAX_FEATURES = 5000  # the most vertices, edge midpoints and face centroids turned into candidate axes


def _feature_directions(V: np.ndarray, F: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Unit directions from ``c`` to the mesh's vertices, edge midpoints and face centroids, ``(n, 3)``.

    Where a turn maps a mesh onto itself, its axis meets the surface at a fixed point: a vertex, the midpoint of
    an edge whose ends it swaps, or the centroid of a triangle it turns by a third (or, for a square face split
    along a diagonal, that diagonal's midpoint). These give such axes exactly, where the moments cannot (all
    three equal: a cube's principal axes are any three). None for a mesh with more than ``_MAX_FEATURES``."""
    edges = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)
    if len(V) + len(edges) + len(F) > _MAX_FEATURES:
        return np.zeros((0, 3))
    pts = np.concatenate([V, V[edges].mean(1), V[F].mean(1)]) - c
    norm = np.linalg.norm(pts, axis=1)
    keep = norm > 1e-6 * max(float(norm.max()), 1e-30)
    return pts[keep] / norm[keep, None]


def _candidate_axes(moments: np.ndarray, axes: np.ndarray,
                    features: np.ndarray | None = None) -> tuple[list[np.ndarray], list[bool]]:
    """Candidate symmetry axes and, for each, whether it may carry more than a half turn.

    The principal axes; where two principal moments are equal (within 5% of the larger), directions every 3
    degrees in their plane (half turns only), and the third axis may carry any turn; where all three are,
    the ``features`` directions (:func:`_feature_directions`), then directions about 8 degrees apart over the
    sphere, any turn.
    """
    equal = lambda i, j: abs(moments[i] - moments[j]) <= 0.05 * max(moments[i], moments[j], 1e-30)
    if equal(0, 1) and equal(1, 2):
        n = 300  # a Fibonacci hemisphere, about 8 degrees apart
        k = np.arange(n) + 0.5
        z = k / n
        phi = math.pi * (1.0 + math.sqrt(5.0)) * k
        r = np.sqrt(1.0 - z * z)
        exact = [] if features is None else list(features)  # first: the near-duplicates after them are dropped
        out = exact + [axes[:, i] for i in range(3)] + list(np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)
                                                             @ axes.T)
        out = _distinct_axes(out)
        return out, [True] * len(out)
    out, round_ = [], []
    for k, (i, j) in enumerate(((1, 2), (0, 2), (0, 1))):  # axis k and the plane across it
        out.append(axes[:, k])
        round_.append(bool(equal(i, j)))
    for k, (i, j) in enumerate(((1, 2), (0, 2), (0, 1))):
        if round_[k]:  # the plane across axis k, every 3 degrees from axis i (axes i and j are in already)
            turns = [t for t in range(3, 180, 3) if t != 90]
            out += [math.cos(math.radians(t)) * axes[:, i] + math.sin(math.radians(t)) * axes[:, j] for t in turns]
            round_ += [False] * len(turns)
    return out, round_


def _distinct_axes(axes: list[np.ndarray]) -> list[np.ndarray]:
    """The axes without repeats (within 1 degree, either sign), in order; the given unit vectors themselves."""
    keep: list[np.ndarray] = []
    for a in axes:
        if all(abs(float(a @ b)) < math.cos(math.radians(1.0)) for b in keep):
            keep.append(a)
    return keep


def _closure(generators: list[np.ndarray], passes, max_transforms: int) -> np.ndarray | None:
    """The group the generators make (breadth first, identity first), or None if one of its elements fails
    ``passes`` or it has more than ``max_transforms`` elements."""
    group = [np.eye(3)]
    flat = np.eye(3).reshape(1, 9)
    frontier = [np.eye(3)]
    while frontier:
        nxt = []
        for g in frontier:
            for h in generators:
                p = h @ g
                if np.abs(flat - p.reshape(1, 9)).max(axis=1).min() < 1e-6:
                    continue
                if len(group) >= max_transforms or not passes(p):
                    return None
                group.append(p)
                flat = np.concatenate([flat, p.reshape(1, 9)])
                nxt.append(p)
        frontier = nxt
    return np.stack(group)


def _check_points(points: torch.Tensor, name: str) -> int:
    n = check_shape(points, ("N", 3), name)["N"]
    if not points.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got {points.dtype}")
    if n == 0:
        raise ShapeError(f"{name}: expected at least one point, got shape {tuple(points.shape)}")
    if not bool(torch.isfinite(points).all()):
        raise ValueError(f"{name}: expected finite values, got non-finite entries")
    return n


def _check_inputs(T_est: torch.Tensor, T_gt: torch.Tensor, syms: torch.Tensor, points: torch.Tensor) -> None:
    check_shape(T_est, ("B", 4, 4), "T_est")
    B = T_est.shape[0]
    check_shape(T_gt, (B, 4, 4), "T_gt")
    check_pose(T_est, "T_est")
    check_pose(T_gt, "T_gt")
    check_shape(syms, ("S", 4, 4), "syms")
    if syms.shape[0] == 0:
        raise ShapeError(f"syms: expected at least one transform (the identity), got shape {tuple(syms.shape)}")
    check_pose(syms, "syms", atol=1e-4)
    _check_points(points, "points")
    check_same_device({"T_est": T_est, "T_gt": T_gt, "syms": syms, "points": points})


def symmetric_pose_distances(
    T_est: torch.Tensor,
    T_gt: torch.Tensor,
    syms: torch.Tensor,
    points: torch.Tensor,
    max_elements: int = 1 << 24,
) -> torch.Tensor:
    """Mean model-point distance between each estimate and every symmetric equivalent of its ground truth.

    ``D[b, s] = mean_n || T_est[b] x_n - T_gt[b] syms[s] x_n ||``. Computed in chunks of (sample, symmetry)
    pairs so that no more than about ``max_elements`` point coordinates are held at once. No gradient.

    Args:
        T_est: ``(B, 4, 4)`` float32/float64 estimated poses ``T_co``, metres.
        T_gt: ``(B, 4, 4)`` ground-truth poses ``T_co``, metres.
        syms: ``(S, 4, 4)`` symmetry transforms in the model frame (metres), e.g. from
            :func:`symmetries_from_bop`.
        points: ``(N, 3)`` model points, metres (a few thousand are plenty).
        max_elements: memory bound, in number of floats of the largest temporary.

    Returns:
        ``(B, S)`` mean distances in metres, in the dtype of ``T_gt``.

    Raises:
        ShapeError / TypeError / ValueError naming ``T_est``, ``T_gt``, ``syms``, ``points`` or ``max_elements``.
    """
    _check_inputs(T_est, T_gt, syms, points)
    return _symmetric_pose_distances(T_est, T_gt, syms, points, check_int(max_elements, "max_elements", 1))


@torch.no_grad()
def _symmetric_pose_distances(T_est, T_gt, syms, points, max_elements: int) -> torch.Tensor:
    dtype = T_gt.dtype
    T_est, syms, X = T_est.to(dtype), syms.to(dtype), points.to(dtype)
    B, S, N = T_est.shape[0], syms.shape[0], X.shape[0]
    T_sym = T_gt[:, None] @ syms[None]  # (B, S, 4, 4)
    # T_est x - T_sym x = A x + c, with A = R_est - R_sym and c = t_est - t_sym.
    A = (T_est[:, None, :3, :3] - T_sym[..., :3, :3]).reshape(B * S, 3, 3)
    c = (T_est[:, None, :3, 3] - T_sym[..., :3, 3]).reshape(B * S, 3)
    out = torch.empty(B * S, dtype=dtype, device=T_gt.device)
    step = max(1, max_elements // (3 * N))
    for i in range(0, B * S, step):
        diff = X @ A[i:i + step].transpose(-1, -2) + c[i:i + step, None, :]  # (chunk, N, 3)
        out[i:i + step] = diff.norm(dim=-1).mean(dim=-1)
    return out.reshape(B, S)


def closest_symmetric_pose(
    T_est: torch.Tensor,
    T_gt: torch.Tensor,
    syms: torch.Tensor,
    points: torch.Tensor,
    *,
    return_index: bool = False,
    max_elements: int = 1 << 24,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """The ground-truth pose among the symmetric equivalents ``T_gt @ S`` that is closest to the estimate.

    Closest by the mean distance over model points, ``mean_n || T_est x_n - T_gt S x_n ||``, the quantity
    the point-matching loss and ADD measure; ties go to the lowest symmetry index (so the identity, index 0,
    wins when nothing is closer). The selection carries no gradient; the returned pose ``T_gt @ S*`` is
    differentiable with respect to ``T_gt``.

    Args:
        T_est: ``(B, 4, 4)`` float32/float64 estimated (or current, rendered) poses ``T_co``, metres.
        T_gt: ``(B, 4, 4)`` ground-truth poses ``T_co``, metres.
        syms: ``(S, 4, 4)`` symmetry transforms in the model frame, metres; include the identity.
        points: ``(N, 3)`` model points, metres.
        return_index: also return the index of the chosen symmetry per sample.
        max_elements: memory bound for the distance computation (floats in the largest temporary).

    Returns:
        ``(B, 4, 4)`` the closest symmetric ground-truth poses (dtype of ``T_gt``), and with
        ``return_index`` also ``(B,)`` int64 indices into ``syms``.

    Raises:
        ShapeError / TypeError / ValueError naming ``T_est``, ``T_gt``, ``syms``, ``points`` or ``max_elements``.
    """
    return_index = check_bool(return_index, "return_index")
    _check_inputs(T_est, T_gt, syms, points)
    D = _symmetric_pose_distances(T_est, T_gt, syms, points, check_int(max_elements, "max_elements", 1))
    idx = D.argmin(dim=1)
    T_closest = T_gt @ syms.to(T_gt.dtype)[idx]
    if return_index:
        return T_closest, idx
    return T_closest
