"""Object symmetries: the set of model-frame transforms under which an object looks the same.

A symmetry ``S (4, 4)`` maps the model onto itself, so a pose ``T_co`` and ``T_co @ S`` render identically.
Symmetry sets are ``(S, 4, 4)`` tensors whose first entry is the identity, in metres. They come from BOP
``models_info.json`` entries (:func:`symmetries_from_bop`) and serve the metrics (errors against the closest
symmetric ground truth) and the training loss (the closest of the equivalent targets, paper section 4.4),
both through :func:`closest_symmetric_pose`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch

from deepim_warp.checks import ShapeError, check_rotation, check_same_device, check_shape
from deepim_warp.geometry import check_pose

__all__ = ["closest_symmetric_pose", "symmetric_pose_distances", "symmetries_from_bop"]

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
    if isinstance(n_continuous, bool) or not isinstance(n_continuous, int):
        raise TypeError(f"n_continuous: expected an int, got {type(n_continuous).__name__}")
    if n_continuous < 1:
        raise ValueError(f"n_continuous: expected at least 1, got {n_continuous}")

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
        ShapeError / TypeError / ValueError naming ``T_est``, ``T_gt``, ``syms`` or ``points``.
    """
    _check_inputs(T_est, T_gt, syms, points)
    return _symmetric_pose_distances(T_est, T_gt, syms, points, max_elements)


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
        ShapeError / TypeError / ValueError naming ``T_est``, ``T_gt``, ``syms`` or ``points``.
    """
    _check_inputs(T_est, T_gt, syms, points)
    D = _symmetric_pose_distances(T_est, T_gt, syms, points, max_elements)
    idx = D.argmin(dim=1)
    T_closest = T_gt @ syms.to(T_gt.dtype)[idx]
    if return_index:
        return T_closest, idx
    return T_closest
