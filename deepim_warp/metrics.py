"""Pose-error metrics of the DeepIM paper (appendix "Evaluation Metrics", YCB-Video section) and an evaluator.

Per-sample errors take batched poses ``(B, 4, 4)`` (``T_co``, metres) and model points ``(N, 3)`` (metres)
and return ``(B,)``:

- :func:`rotation_error` in degrees, :func:`translation_error` in centimetres;
- :func:`add` and :func:`adds` (average distance, and closest-point average distance for symmetric objects)
  in metres;
- :func:`proj2d` (average 2D projection distance) in pixels.

Threshold helpers turn them into pass rates in percent: :func:`deg_cm_accuracy` (n deg, n cm),
:func:`add_accuracy` (fractions of the diameter), :func:`proj2d_accuracy` (pixels); :func:`auc` is the area
under the accuracy-threshold curve of the YCB-Video protocol (PoseCNN's ``VOCap``, thresholds 0 to 10 cm).
:func:`pose_errors` computes every per-sample error at once, against the closest symmetric ground truth for
symmetric objects, and :class:`Evaluator` accumulates them per object and per refinement iteration.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from os import PathLike

import torch

from deepim_warp.checks import (
    ShapeError,
    check_finite,
    check_int,
    check_intrinsics,
    check_number,
    check_same_device,
    check_shape,
)
from deepim_warp.files import atomic_write
from deepim_warp.geometry import (
    _angular_distance,
    _invert_pose,
    _project_points,
    _transform_points,
    check_pose,
)

__all__ = [
    "ADD_FRACTIONS",
    "DEG_CM_THRESHOLDS",
    "PROJ2D_THRESHOLDS",
    "Evaluator",
    "add",
    "add_accuracy",
    "adds",
    "auc",
    "deg_cm_accuracy",
    "model_diameter",
    "pose_errors",
    "proj2d",
    "proj2d_accuracy",
    "rotation_error",
    "translation_error",
]

DEG_CM_THRESHOLDS: tuple[float, ...] = (2.0, 5.0, 10.0)
"""The paper's (n deg, n cm) thresholds, n = 2, 5, 10."""

ADD_FRACTIONS: tuple[float, ...] = (0.02, 0.05, 0.1)
"""The paper's ADD thresholds as fractions of the model diameter: 0.02d, 0.05d, 0.1d."""

PROJ2D_THRESHOLDS: tuple[float, ...] = (2.0, 5.0, 10.0)
"""The paper's 2D projection thresholds in pixels."""

_DEFAULT_MAX_ELEMENTS = 1 << 24  # floats in the largest temporary of the chunked computations (64 MiB fp32)


# --------------------------------------------------------------------------------------------------------------
# checks


def _check_pose_pair(T_est: torch.Tensor, T_gt: torch.Tensor) -> int:
    B = check_shape(T_est, ("B", 4, 4), "T_est")["B"]
    check_shape(T_gt, (B, 4, 4), "T_gt")
    check_pose(T_est, "T_est")
    check_pose(T_gt, "T_gt")
    if T_est.dtype != T_gt.dtype:
        raise TypeError(f"T_gt: expected dtype {T_est.dtype} (the dtype of T_est), got {T_gt.dtype}")
    check_same_device({"T_est": T_est, "T_gt": T_gt})
    return B


def _check_model_points(points: torch.Tensor, like: torch.Tensor, name: str = "points") -> torch.Tensor:
    check_shape(points, ("N", 3), name)
    if not points.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got {points.dtype}")
    if points.shape[0] == 0:
        raise ShapeError(f"{name}: expected at least one point, got shape {tuple(points.shape)}")
    check_finite(points, name)
    check_same_device({"T_est": like, name: points})
    return points.to(like.dtype)


def _check_K(K: torch.Tensor, B: int, like: torch.Tensor) -> torch.Tensor:
    check_intrinsics(K, "K")
    if K.dim() == 3:
        check_shape(K, (B, 3, 3), "K")
    elif K.dim() != 2:
        raise ShapeError(f"K: expected shape (B, 3, 3) or (3, 3), got {tuple(K.shape)}")
    check_same_device({"T_est": like, "K": K})
    return K.to(like.dtype).expand(B, 3, 3)


def _check_errors(x: torch.Tensor, name: str) -> torch.Tensor:
    check_shape(x, ("B",), name)
    if not x.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got {x.dtype}")
    if bool(torch.isnan(x).any()):
        raise ValueError(f"{name}: expected no NaN, got {int(torch.isnan(x).sum())} NaN entries")
    if bool((x < 0).any()):
        raise ValueError(f"{name}: expected non-negative errors, got min {x.min().item():.6g}")
    return x


def _check_thresholds(values: Sequence[float], name: str) -> list[float]:
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise ValueError(f"{name}: expected non-negative finite numbers, got {list(values)!r}")
        out.append(float(v))
    return out


# --------------------------------------------------------------------------------------------------------------
# per-sample errors


def rotation_error(T_est: torch.Tensor, T_gt: torch.Tensor) -> torch.Tensor:
    """Angle of the relative rotation between estimate and ground truth, in degrees.

    Args:
        T_est: ``(B, 4, 4)`` float32/float64 estimated poses ``T_co`` (metres).
        T_gt: ``(B, 4, 4)`` ground-truth poses ``T_co``, same dtype.

    Returns:
        ``(B,)`` geodesic rotation errors in degrees, in ``[0, 180]``.

    Raises:
        ShapeError / TypeError / ValueError naming ``T_est`` or ``T_gt``.
    """
    _check_pose_pair(T_est, T_gt)
    return torch.rad2deg(_angular_distance(T_est[:, :3, :3], T_gt[:, :3, :3]))


def translation_error(T_est: torch.Tensor, T_gt: torch.Tensor) -> torch.Tensor:
    """Euclidean distance between estimated and ground-truth translations, in centimetres.

    Args:
        T_est: ``(B, 4, 4)`` float32/float64 estimated poses ``T_co``, metres.
        T_gt: ``(B, 4, 4)`` ground-truth poses ``T_co``, metres.

    Returns:
        ``(B,)`` translation errors in centimetres.

    Raises:
        ShapeError / TypeError / ValueError naming ``T_est`` or ``T_gt``.
    """
    _check_pose_pair(T_est, T_gt)
    return (T_est[:, :3, 3] - T_gt[:, :3, 3]).norm(dim=-1) * 100.0


def add(T_est: torch.Tensor, T_gt: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """ADD: mean distance between the model points under the estimated and the ground-truth pose (metres).

    ``ADD = 1/m sum_x || (R x + t) - (R_gt x + t_gt) ||`` (paper eq. 6).

    Args:
        T_est: ``(B, 4, 4)`` float32/float64 estimated poses ``T_co``, metres.
        T_gt: ``(B, 4, 4)`` ground-truth poses ``T_co``, metres.
        points: ``(N, 3)`` model points in the object frame, metres.

    Returns:
        ``(B,)`` ADD in metres.

    Raises:
        ShapeError / TypeError / ValueError naming ``T_est``, ``T_gt`` or ``points``.
    """
    _check_pose_pair(T_est, T_gt)
    X = _check_model_points(points, T_est)
    return _add(T_est, T_gt, X)


def _add(T_est: torch.Tensor, T_gt: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    A = T_est[:, :3, :3] - T_gt[:, :3, :3]
    c = T_est[:, :3, 3] - T_gt[:, :3, 3]
    return (X @ A.transpose(-1, -2) + c[:, None, :]).norm(dim=-1).mean(dim=-1)


def adds(
    T_est: torch.Tensor,
    T_gt: torch.Tensor,
    points: torch.Tensor,
    max_elements: int = _DEFAULT_MAX_ELEMENTS,
) -> torch.Tensor:
    """ADD-S: mean over the ground-truth model points of the distance to the closest estimated model point.

    ``ADD-S = 1/m sum_x1 min_x2 || (R_gt x1 + t_gt) - (R x2 + t) ||`` (paper eq. 7), exact (brute force, no
    approximate nearest neighbours). Because the motion is rigid, each ground-truth point is brought into
    the estimate's model frame once (``T_est^-1 T_gt x1``) and compared there with the model points, so all
    samples share one reference cloud. The ``(B N) x N`` distance matrix is never formed: queries are taken
    in chunks so that a chunk's distances hold at most about ``max_elements`` floats (a 100k-point model
    needs 1e10 distance evaluations per sample, but only ``max_elements`` of memory). Distances are computed
    from coordinate differences (not the ``|a|^2 + |b|^2 - 2ab`` expansion), so a result does not depend on
    the chunking and keeps full precision near zero.

    Args:
        T_est: ``(B, 4, 4)`` float32/float64 estimated poses ``T_co``, metres.
        T_gt: ``(B, 4, 4)`` ground-truth poses ``T_co``, metres.
        points: ``(N, 3)`` model points in the object frame, metres.
        max_elements: memory bound: number of distances computed per chunk (at least one query row).

    Returns:
        ``(B,)`` ADD-S in metres.

    Raises:
        ShapeError / TypeError / ValueError naming ``T_est``, ``T_gt``, ``points`` or ``max_elements``.
    """
    _check_pose_pair(T_est, T_gt)
    X = _check_model_points(points, T_est)
    return _adds(T_est, T_gt, X, check_int(max_elements, "max_elements", 1))


def _adds(T_est: torch.Tensor, T_gt: torch.Tensor, X: torch.Tensor, max_elements: int) -> torch.Tensor:
    B, N = T_est.shape[0], X.shape[0]
    T_rel = _invert_pose(T_est) @ T_gt  # ground-truth model frame -> estimated model frame
    queries = _transform_points(T_rel, X).reshape(B * N, 3)
    step = max(1, max_elements // N)
    nearest = torch.empty(B * N, dtype=X.dtype, device=X.device)
    for i in range(0, B * N, step):
        d = torch.cdist(queries[i:i + step], X, compute_mode="donot_use_mm_for_euclid_dist")
        nearest[i:i + step] = d.min(dim=-1).values
    return nearest.reshape(B, N).mean(dim=-1)


def proj2d(T_est: torch.Tensor, T_gt: torch.Tensor, points: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """2D projection error: mean pixel distance between the model points projected with both poses.

    ``Proj.2D = 1/m sum_x || K(R x + t) - K(R_gt x + t_gt) ||`` (paper eq. 8), pixels (OpenCV projection).

    Args:
        T_est: ``(B, 4, 4)`` float32/float64 estimated poses ``T_co``, metres (points in front: z > 0).
        T_gt: ``(B, 4, 4)`` ground-truth poses ``T_co``, metres.
        points: ``(N, 3)`` model points in the object frame, metres.
        K: ``(B, 3, 3)`` or ``(3, 3)`` intrinsics in pixels.

    Returns:
        ``(B,)`` mean projection distances in pixels; inf for an estimate that puts a model point at or
        behind the camera (depth <= 0), which has no projection.

    Raises:
        ShapeError / TypeError / ValueError naming ``T_est``, ``T_gt``, ``points`` or ``K``.
    """
    B = _check_pose_pair(T_est, T_gt)
    X = _check_model_points(points, T_est)
    K = _check_K(K, B, T_est)
    return _proj2d(T_est, T_gt, X, K)


def _proj2d(T_est: torch.Tensor, T_gt: torch.Tensor, X: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    uv_est = _projected(T_est, X, K)
    uv_gt = _project_points(_transform_points(T_gt, X), K)
    return (uv_est - uv_gt).norm(dim=-1).mean(dim=-1)


def _projected(T_est: torch.Tensor, X: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """The model points projected with the estimates; an estimate that puts a point at or behind the camera
    (depth <= 0) has no projection: its pixels are inf, so its Proj.2D error is inf (it fails every
    threshold) rather than NaN or a meaningless mirrored figure."""
    X_cam = _transform_points(T_est, X)
    uv = _project_points(X_cam, K)
    behind = (X_cam[..., 2] <= 0).any(dim=-1)
    return torch.where(behind[:, None, None], torch.full_like(uv, math.inf), uv)


def model_diameter(points: torch.Tensor, max_elements: int = _DEFAULT_MAX_ELEMENTS) -> float:
    """Model diameter: the largest distance between two model points (exact, chunked; metres in, metres out).

    O(N^2) distance evaluations; for large meshes prefer the ``diameter`` of BOP's ``models_info.json``
    (given there in millimetres).

    Args:
        points: ``(N, 3)`` float model points, metres.
        max_elements: memory bound: number of distances computed per chunk.

    Returns:
        The diameter in metres (a Python float).

    Raises:
        ShapeError / TypeError / ValueError naming ``points`` or ``max_elements``.
    """
    check_shape(points, ("N", 3), "points")
    if not points.is_floating_point():
        raise TypeError(f"points: expected a floating-point tensor, got {points.dtype}")
    max_elements = check_int(max_elements, "max_elements", 1)
    if points.shape[0] == 0:
        raise ShapeError(f"points: expected at least one point, got shape {tuple(points.shape)}")
    check_finite(points, "points")
    N = points.shape[0]
    step = max(1, max_elements // N)
    best = 0.0
    for i in range(0, N, step):
        d = torch.cdist(points[i:i + step], points, compute_mode="donot_use_mm_for_euclid_dist")
        best = max(best, float(d.max()))
    return best


# --------------------------------------------------------------------------------------------------------------
# accuracies


def deg_cm_accuracy(
    rot_err_deg: torch.Tensor, trans_err_cm: torch.Tensor, thresholds: Sequence[float] = DEG_CM_THRESHOLDS
) -> dict[float, float]:
    """(n deg, n cm) pass rates: the percentage of samples with rotation error < n deg and translation < n cm.

    Args:
        rot_err_deg: ``(B,)`` rotation errors in degrees (from :func:`rotation_error`).
        trans_err_cm: ``(B,)`` translation errors in centimetres (from :func:`translation_error`).
        thresholds: the values of n (default 2, 5, 10).

    Returns:
        ``{n: percent}``, percent in ``[0, 100]`` (``nan`` for an empty batch).

    Raises:
        ShapeError / TypeError / ValueError naming ``rot_err_deg``, ``trans_err_cm`` or ``thresholds``.
    """
    _check_errors(rot_err_deg, "rot_err_deg")
    check_shape(trans_err_cm, (rot_err_deg.shape[0],), "trans_err_cm")
    _check_errors(trans_err_cm, "trans_err_cm")
    return {n: _percent((rot_err_deg < n) & (trans_err_cm < n)) for n in _check_thresholds(thresholds, "thresholds")}


def add_accuracy(
    distances: torch.Tensor, diameter: float, fractions: Sequence[float] = ADD_FRACTIONS
) -> dict[float, float]:
    """ADD (or ADD-S) pass rates: the percentage of samples with distance < fraction * diameter.

    Args:
        distances: ``(B,)`` ADD or ADD-S distances in metres.
        diameter: model diameter in metres (the largest distance between two model points).
        fractions: fractions of the diameter (default 0.02, 0.05, 0.1).

    Returns:
        ``{fraction: percent}``, percent in ``[0, 100]`` (``nan`` for an empty batch).

    Raises:
        ShapeError / TypeError / ValueError naming ``distances``, ``diameter`` or ``fractions``.
    """
    _check_errors(distances, "distances")
    _check_diameter(diameter)
    return {f: _percent(distances < f * diameter) for f in _check_thresholds(fractions, "fractions")}


def proj2d_accuracy(errors_px: torch.Tensor, thresholds: Sequence[float] = PROJ2D_THRESHOLDS) -> dict[float, float]:
    """2D projection pass rates: the percentage of samples with mean projection error < threshold pixels.

    Args:
        errors_px: ``(B,)`` 2D projection errors in pixels (from :func:`proj2d`).
        thresholds: pixel thresholds (default 2, 5, 10).

    Returns:
        ``{threshold: percent}``, percent in ``[0, 100]`` (``nan`` for an empty batch).

    Raises:
        ShapeError / TypeError / ValueError naming ``errors_px`` or ``thresholds``.
    """
    _check_errors(errors_px, "errors_px")
    return {p: _percent(errors_px < p) for p in _check_thresholds(thresholds, "thresholds")}


def _percent(mask: torch.Tensor) -> float:
    if mask.numel() == 0:
        return math.nan
    return 100.0 * float(mask.double().mean())


def _check_diameter(diameter: float) -> float:
    if isinstance(diameter, bool) or not isinstance(diameter, (int, float)) or not math.isfinite(diameter) \
            or diameter <= 0:
        raise ValueError(f"diameter: expected a positive finite number of metres, got {diameter!r}")
    return float(diameter)


_AUC_METHODS = ("vocap", "exact")


def _check_auc_method(method: str, name: str) -> None:
    if method not in _AUC_METHODS:
        raise ValueError(f"{name}: expected 'vocap' or 'exact', got {method!r}")


def auc(distances: torch.Tensor, max_threshold: float = 0.1, method: str = "vocap") -> torch.Tensor:
    """Area under the accuracy-threshold curve (YCB-Video protocol of PoseCNN), in percent.

    The accuracy at threshold ``s`` is the fraction of samples with distance ``<= s``; the curve is
    integrated over ``s`` from 0 to ``max_threshold`` (0.1 m) and divided by ``max_threshold``, so a result
    of 100 means every distance is 0 and 0 that none is within the range.

    ``method="exact"`` integrates that step function exactly. ``method="vocap"`` (the default) is PoseCNN's
    ``VOCap`` exactly (YCB_Video_toolbox ``evaluate_poses_keyframe.m``): distances above ``max_threshold``
    are dropped, the remaining ``d_1 <= ... <= d_m`` are sorted, the accuracy ``k / n`` is attached to
    ``d_k`` (``n`` counts all samples) and the step function is summed as
    ``sum_k (d_k - d_(k-1)) k/n + (max_threshold - d_m) m/n`` with ``d_0 = 0``. Note that ``VOCap`` credits
    the interval ``(d_(k-1), d_k]`` with the accuracy reached at its right end, so it exceeds the exact area
    under the step curve by ``sum_k (d_k - d_(k-1)) / n <= max_threshold / n``, at most ``100 / n`` percent
    (two samples at 3 cm give 85, not 70; one sample at 6 cm gives 100, not 40). It is the default so that
    numbers compare with the published ones, where ``n`` is in the thousands and the two agree; on small
    sets use ``"exact"`` (as :class:`Evaluator` does by default).

    Args:
        distances: ``(B,)`` float ADD / ADD-S distances in metres (``+inf`` allowed: a failure).
        max_threshold: upper end of the threshold range, metres (0.1 m in the protocol).
        method: ``"vocap"`` or ``"exact"``.

    Returns:
        A 0-dim tensor (dtype and device of ``distances``) with the AUC in percent, ``[0, 100]``; ``nan``
        for an empty input.

    Raises:
        ShapeError / TypeError / ValueError naming ``distances`` or ``max_threshold``.
    """
    _check_errors(distances, "distances")
    if isinstance(max_threshold, bool) or not isinstance(max_threshold, (int, float)) \
            or not math.isfinite(max_threshold) or max_threshold <= 0:
        raise ValueError(f"max_threshold: expected a positive finite number of metres, got {max_threshold!r}")
    _check_auc_method(method, "method")
    n = distances.shape[0]
    if n == 0:
        return torch.tensor(math.nan, dtype=distances.dtype, device=distances.device)
    d = torch.sort(distances).values
    d = d[d <= max_threshold]
    m = d.shape[0]
    if m == 0:
        return torch.zeros((), dtype=distances.dtype, device=distances.device)
    acc = torch.arange(1, m + 1, dtype=distances.dtype, device=distances.device) / n
    prev = torch.cat([d.new_zeros(1), d[:-1]])
    area = ((d - prev) * acc).sum() + (max_threshold - d[-1]) * acc[-1]
    if method == "exact":  # the interval (d_(k-1), d_k] has accuracy (k - 1) / n, not k / n
        area = area - d[-1] / n
    return 100.0 * area / max_threshold


# --------------------------------------------------------------------------------------------------------------
# all errors at once


def pose_errors(
    T_est: torch.Tensor,
    T_gt: torch.Tensor,
    points: torch.Tensor,
    K: torch.Tensor,
    syms: torch.Tensor | None = None,
    max_elements: int = _DEFAULT_MAX_ELEMENTS,
) -> dict[str, torch.Tensor]:
    """Every per-sample error of the paper's protocol, symmetric objects handled as the paper does.

    For a symmetric object (``syms`` with more than one transform) the rotation, translation and 2D
    projection errors are measured against all symmetric ground truths ``T_gt @ S``, and an estimate counts
    when it matches one of them (the paper's appendix): the 2D projection error is the smallest over ``S``,
    the rotation and translation errors are those of the ``S`` with the smallest ``max(rot_deg, trans_cm)``
    (so that the (n deg, n cm) criterion passes exactly when one ``S`` is within both), and ``"add(-s)"`` is
    ADD-S; otherwise they use ``T_gt`` and ``"add(-s)"`` is ADD. ``"add"`` and ``"add-s"``
    are always both given (YCB-Video reports the AUC of each), measured against ``T_gt``.

    Args:
        T_est: ``(B, 4, 4)`` float32/float64 estimated poses ``T_co``, metres.
        T_gt: ``(B, 4, 4)`` ground-truth poses ``T_co``, metres.
        points: ``(N, 3)`` model points, metres.
        K: ``(B, 3, 3)`` or ``(3, 3)`` intrinsics, pixels.
        syms: ``(S, 4, 4)`` symmetry transforms in the model frame (metres, identity included), or None.
        max_elements: memory bound of the chunked ADD-S and symmetry computations.

    Returns:
        ``{"rot_deg", "trans_cm", "proj2d_px", "add", "add-s", "add(-s)"}``, each ``(B,)``: degrees,
        centimetres, pixels, and metres for the three distances.

    Raises:
        ShapeError / TypeError / ValueError naming the offending argument.
    """
    B = _check_pose_pair(T_est, T_gt)
    X = _check_model_points(points, T_est)
    K = _check_K(K, B, T_est)
    max_elements = check_int(max_elements, "max_elements", 1)
    symmetric = False
    if syms is not None:
        check_shape(syms, ("S", 4, 4), "syms")
        if syms.shape[0] == 0:
            raise ShapeError(f"syms: expected at least one transform (the identity), got {tuple(syms.shape)}")
        check_pose(syms, "syms", atol=1e-4)
        check_same_device({"T_est": T_est, "syms": syms})
        symmetric = syms.shape[0] > 1
    with torch.no_grad():
        err_add = _add(T_est, T_gt, X)
        err_adds = _adds(T_est, T_gt, X, max_elements)
        if symmetric:
            rot, trans, proj = _symmetric_errors(T_est, T_gt, syms.to(T_gt.dtype), X, K, max_elements)
        else:
            rot = torch.rad2deg(_angular_distance(T_est[:, :3, :3], T_gt[:, :3, :3]))
            trans = (T_est[:, :3, 3] - T_gt[:, :3, 3]).norm(dim=-1) * 100.0
            proj = _proj2d(T_est, T_gt, X, K)
        return {
            "rot_deg": rot,
            "trans_cm": trans,
            "proj2d_px": proj,
            "add": err_add,
            "add-s": err_adds,
            "add(-s)": err_adds if symmetric else err_add,
        }


def _symmetric_errors(
    T_est: torch.Tensor, T_gt: torch.Tensor, syms: torch.Tensor, X: torch.Tensor, K: torch.Tensor, max_elements: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rotation, translation and 2D projection errors against every symmetric ground truth ``T_gt @ S``.

    The (n deg, n cm) criterion accepts an estimate when one equivalent pose is within both thresholds, i.e.
    when ``min_S max(rot_S, trans_S) < n``; the returned rotation and translation errors are those of that
    minimising ``S`` (ties, as under a turn about an axis through the origin where the translation error is
    the same for all ``S``, go to the smallest ``rot_S + trans_S``), so every threshold reads them right. The
    2D projection error is the smallest over ``S``. Chunked over (sample, symmetry) pairs for the projection."""
    B, S, N = T_est.shape[0], syms.shape[0], X.shape[0]
    T_est, X, K = T_est.to(T_gt.dtype), X.to(T_gt.dtype), K.to(T_gt.dtype)
    T_sym = T_gt[:, None] @ syms[None]  # (B, S, 4, 4)
    R_est = T_est[:, None, :3, :3].expand(B, S, 3, 3)
    rot = torch.rad2deg(_angular_distance(R_est.reshape(-1, 3, 3), T_sym[..., :3, :3].reshape(-1, 3, 3))).view(B, S)
    trans = (T_est[:, None, :3, 3] - T_sym[..., :3, 3]).norm(dim=-1) * 100.0
    worst = torch.maximum(rot, trans)
    tied = worst <= worst.min(dim=1, keepdim=True).values * (1 + 1e-9)
    pick = torch.where(tied, rot + trans, torch.full_like(rot, math.inf)).argmin(dim=1, keepdim=True)
    uv_est = _projected(T_est, X, K)  # (B, N, 2)
    proj = torch.empty(B, S, dtype=T_gt.dtype, device=T_gt.device)
    rows = max(1, max_elements // (3 * N * S))  # samples per chunk, all S at once
    for i in range(0, B, rows):
        Ts = T_sym[i:i + rows]
        uv = _project_points(_transform_points(Ts.reshape(-1, 4, 4), X), _expand_K(K[i:i + rows], S))
        proj[i:i + rows] = (uv.view(Ts.shape[0], S, N, 2) - uv_est[i:i + rows, None]).norm(dim=-1).mean(dim=-1)
    return rot.gather(1, pick)[:, 0], trans.gather(1, pick)[:, 0], proj.min(dim=1).values


def _expand_K(K: torch.Tensor, S: int) -> torch.Tensor:
    """``(b, 3, 3)`` intrinsics repeated for each of ``S`` symmetries: ``(b * S, 3, 3)``."""
    return K[:, None].expand(K.shape[0], S, 3, 3).reshape(-1, 3, 3)


# --------------------------------------------------------------------------------------------------------------
# evaluator


class _Object:
    def __init__(self, points: torch.Tensor, diameter: float, syms: torch.Tensor | None, name: str):
        self.points = points
        self.diameter = diameter
        self.syms = syms
        self.name = name
        self.errors: dict[int, dict[str, list[torch.Tensor]]] = {}

    @property
    def symmetric(self) -> bool:
        return self.syms is not None and self.syms.shape[0] > 1


class Evaluator:
    """Accumulate pose errors per object and per refinement iteration, then summarise them as the paper does.

    Iteration 0 is the initial pose, 1..k the poses after each refinement iteration. Register every object
    first, feed batches with :meth:`add`, then read :meth:`summary` (nested dict), write :meth:`to_json`, or
    print :meth:`format_tables` (the paper's Table 1 layout: metrics x iterations, and Table 5 layout:
    objects x headline metrics). Per-sample errors are kept (on CPU, float64), not the poses.

    Metric keys of the summary (all percentages in ``[0, 100]`` except ``n`` and the ``mean_*`` errors):
    ``"deg_cm_2"``, ``"deg_cm_5"``, ``"deg_cm_10"`` ((n deg, n cm)); ``"add(-s)_0.02d"``, ``"add(-s)_0.05d"``,
    ``"add(-s)_0.1d"`` (ADD for non-symmetric, ADD-S for symmetric objects); ``"proj2d_2px"``, ``"proj2d_5px"``,
    ``"proj2d_10px"``; ``"add(-s)_2cm"`` (YCB-Video's ADD(-S) < 2 cm); ``"auc_add"``, ``"auc_add-s"``,
    ``"auc_add(-s)"`` (YCB-Video AUC, 0 to 10 cm); ``"mean_rot_deg"``, ``"mean_trans_cm"``, ``"mean_proj2d_px"``,
    ``"mean_add(-s)_cm"``.

    Args:
        auc_max_threshold: upper end of the AUC thresholds in metres (0.1 in the YCB-Video protocol).
        max_elements: memory bound of the chunked ADD-S and symmetry computations.
        auc_method: ``"exact"`` (default) or ``"vocap"`` (PoseCNN's integration, which reads up to 100 / n
            percent high: on an object with one sample any error under 10 cm scores 100); see :func:`auc`.
    """

    def __init__(self, auc_max_threshold: float = 0.1, max_elements: int = _DEFAULT_MAX_ELEMENTS,
                 auc_method: str = "exact"):
        check_number(auc_max_threshold, "auc_max_threshold")  # metres
        _check_auc_method(auc_method, "auc_method")
        self.auc_method = auc_method
        self.auc_max_threshold = float(auc_max_threshold)
        self.max_elements = check_int(max_elements, "max_elements", 1)
        self._objects: dict[object, _Object] = {}

    def register_object(
        self,
        obj_id: int | str,
        points: torch.Tensor,
        diameter: float,
        symmetries: torch.Tensor | None = None,
        name: str | None = None,
    ) -> None:
        """Register an object before adding its results.

        Args:
            obj_id: the object's id (for example the BOP ``obj_id``); ints and strings both work.
            points: ``(N, 3)`` float model points in the object frame, metres (a few thousand suffice; ADD-S
                costs ``N^2`` per sample).
            diameter: model diameter in metres (the largest distance between two model points; see
                :func:`model_diameter`).
            symmetries: ``(S, 4, 4)`` symmetry transforms in the model frame (metres, identity included),
                e.g. from :func:`deepim_warp.symmetry.symmetries_from_bop`; None or a single transform means
                not symmetric.
            name: display name for the tables (default ``str(obj_id)``).

        Raises:
            ValueError: ``obj_id`` already registered, or a bad ``diameter``; ShapeError / TypeError /
                ValueError naming ``points`` or ``symmetries``.
        """
        if obj_id in self._objects:
            raise ValueError(f"obj_id: object {obj_id!r} is already registered")
        check_shape(points, ("N", 3), "points")
        if not points.is_floating_point():
            raise TypeError(f"points: expected a floating-point tensor, got {points.dtype}")
        if points.shape[0] == 0:
            raise ShapeError(f"points: expected at least one point, got shape {tuple(points.shape)}")
        check_finite(points, "points")
        _check_diameter(diameter)
        syms = None
        if symmetries is not None:
            check_shape(symmetries, ("S", 4, 4), "symmetries")
            if symmetries.shape[0] == 0:
                raise ShapeError(f"symmetries: expected at least the identity, got {tuple(symmetries.shape)}")
            check_pose(symmetries, "symmetries", atol=1e-4)
            syms = symmetries.detach()
        self._objects[obj_id] = _Object(points.detach(), float(diameter), syms, str(obj_id) if name is None else name)

    def add(self, obj_id: int | str, iteration: int, T_est: torch.Tensor, T_gt: torch.Tensor, K: torch.Tensor) -> None:
        """Add a batch of results of one object at one iteration.

        Args:
            obj_id: a registered object id.
            iteration: 0 for the initial poses, k >= 1 after the k-th refinement iteration.
            T_est: ``(B, 4, 4)`` float32/float64 estimated poses ``T_co``, metres.
            T_gt: ``(B, 4, 4)`` ground-truth poses ``T_co``, metres.
            K: ``(B, 3, 3)`` or ``(3, 3)`` intrinsics, pixels.

        Raises:
            KeyError: ``obj_id`` not registered. ValueError: a negative or non-int ``iteration``.
            ShapeError / TypeError / ValueError naming ``T_est``, ``T_gt`` or ``K``.
        """
        if obj_id not in self._objects:
            raise KeyError(f"obj_id: object {obj_id!r} is not registered (call register_object first)")
        iteration = check_int(iteration, "iteration")  # 0: the initial pose
        obj = self._objects[obj_id]
        _check_pose_pair(T_est, T_gt)
        T_est, T_gt = T_est.detach(), T_gt.detach()
        points = obj.points.to(device=T_est.device, dtype=T_est.dtype)
        syms = None if obj.syms is None else obj.syms.to(device=T_est.device, dtype=T_est.dtype)
        errors = pose_errors(T_est, T_gt, points, K, syms, self.max_elements)
        store = obj.errors.setdefault(iteration, {})
        for key, value in errors.items():
            store.setdefault(key, []).append(value.detach().to("cpu", torch.float64))

    def _metrics(self, e: dict[str, torch.Tensor], diameter: torch.Tensor) -> dict[str, float]:
        """The metrics of samples with errors ``e`` whose objects have diameters ``diameter`` ((B,) metres)."""
        out: dict[str, float] = {"n": int(e["add"].shape[0])}
        for n, v in deg_cm_accuracy(e["rot_deg"], e["trans_cm"]).items():
            out[f"deg_cm_{n:g}"] = v
        for f in ADD_FRACTIONS:
            out[f"add(-s)_{f:g}d"] = _percent(e["add(-s)"] < f * diameter)
        for p, v in proj2d_accuracy(e["proj2d_px"]).items():
            out[f"proj2d_{p:g}px"] = v
        out["add(-s)_2cm"] = _percent(e["add(-s)"] < 0.02)
        for key in ("add", "add-s", "add(-s)"):
            out[f"auc_{key}"] = float(auc(e[key], self.auc_max_threshold, self.auc_method))
        out["mean_rot_deg"] = float(e["rot_deg"].mean())
        out["mean_trans_cm"] = float(e["trans_cm"].mean())
        out["mean_proj2d_px"] = float(e["proj2d_px"].mean())
        out["mean_add(-s)_cm"] = float(e["add(-s)"].mean()) * 100.0
        return out

    def summary(self) -> dict:
        """Summarise everything added so far.

        Returns:
            ``{"objects": {obj_id: {"name", "symmetric", "diameter", "iterations": {it: metrics}}},
            "mean": {it: metrics}, "all": {it: metrics}}``. ``metrics`` maps the keys listed in the class
            docstring to floats (percentages in ``[0, 100]``); ``"mean"`` averages each metric over the objects
            that have that iteration (the paper's MEAN rows, every object weighted alike), with ``n`` their
            total count; ``"all"`` pools the samples of every object into one set (YCB-Video's "ALL" row, as
            its toolbox computes it: every sample weighted alike, each against its own object's diameter).
        """
        objects: dict = {}
        per_iter: dict[int, list[dict[str, float]]] = {}
        pooled: dict[int, list[tuple[dict[str, torch.Tensor], torch.Tensor]]] = {}
        for obj_id, obj in self._objects.items():
            iters = {}
            for it in sorted(obj.errors):
                e = {k: torch.cat(v) for k, v in obj.errors[it].items()}
                diameter = torch.full_like(e["add"], obj.diameter)
                iters[it] = self._metrics(e, diameter)
                per_iter.setdefault(it, []).append(iters[it])
                pooled.setdefault(it, []).append((e, diameter))
            objects[obj_id] = {
                "name": obj.name, "symmetric": obj.symmetric, "diameter": obj.diameter, "iterations": iters,
            }
        mean, pooled_all = {}, {}
        for it in sorted(per_iter):
            rows = per_iter[it]
            mean[it] = {k: (sum(r[k] for r in rows) if k == "n" else sum(r[k] for r in rows) / len(rows))
                        for k in rows[0]}
            parts = pooled[it]
            pooled_all[it] = self._metrics({k: torch.cat([e[k] for e, _ in parts]) for k in parts[0][0]},
                                           torch.cat([d for _, d in parts]))
        return {"objects": objects, "mean": mean, "all": pooled_all}

    def to_json(self, path: str | PathLike) -> None:
        """Write :meth:`summary` as JSON (object ids and iterations become string keys; NaN as ``NaN``).

        Args:
            path: output file path.
        """
        text = json.dumps(_stringify_keys(self.summary()), indent=2)  # before the file is touched
        atomic_write(path, lambda tmp: tmp.write_text(text + "\n"))

    def format_tables(self, iteration: int | None = None) -> str:
        """Plain-text tables of the results, aligned columns, values in percent with one decimal.

        The first table follows the paper's Table 1: one row per metric ((n deg, n cm), ADD(-S) at 0.02d,
        0.05d, 0.1d, Proj.2D at 2, 5, 10 px, ADD(-S) < 2 cm, AUC of ADD, ADD-S, ADD(-S)), one column per
        iteration ("init" for 0), values averaged over objects. The second follows Table 5: one row per
        object plus MEAN (over objects) and ALL (over samples, YCB-Video's row), columns ADD(-S) 0.1d,
        (5 deg, 5 cm), Proj.2D 5 px and AUC ADD(-S), at ``iteration``.

        Args:
            iteration: the iteration shown in the per-object table; default the last one added.

        Returns:
            The two tables as one string (empty tables if nothing was added).
        """
        summ = self.summary()
        iters = sorted(summ["mean"])
        rows1 = [
            ("(2deg, 2cm)", "deg_cm_2"), ("(5deg, 5cm)", "deg_cm_5"), ("(10deg, 10cm)", "deg_cm_10"),
            ("ADD(-S) 0.02d", "add(-s)_0.02d"), ("ADD(-S) 0.05d", "add(-s)_0.05d"),
            ("ADD(-S) 0.1d", "add(-s)_0.1d"), ("Proj.2D 2px", "proj2d_2px"), ("Proj.2D 5px", "proj2d_5px"),
            ("Proj.2D 10px", "proj2d_10px"), ("ADD(-S) <2cm", "add(-s)_2cm"), ("AUC ADD", "auc_add"),
            ("AUC ADD-S", "auc_add-s"), ("AUC ADD(-S)", "auc_add(-s)"),
        ]
        header = ["metric"] + [("init" if it == 0 else f"iter {it}") for it in iters]
        body = [[label] + [_fmt(summ["mean"][it][key]) for it in iters] for label, key in rows1]
        body.append(["n"] + [str(int(summ["mean"][it]["n"])) for it in iters])
        title1 = "Accuracy (%) per iteration, mean over objects"
        table1 = title1 + "\n" + _table(header, body)

        if iteration is None:
            iteration = iters[-1] if iters else 0
        cols = [("ADD(-S) 0.1d", "add(-s)_0.1d"), ("(5deg, 5cm)", "deg_cm_5"), ("Proj.2D 5px", "proj2d_5px"),
                ("AUC ADD(-S)", "auc_add(-s)"), ("n", "n")]
        header2 = ["object"] + [c for c, _ in cols]
        body2 = []
        for obj in summ["objects"].values():
            m = obj["iterations"].get(iteration)
            label = obj["name"] + (" *" if obj["symmetric"] else "")
            if m is None:
                body2.append([label] + ["-"] * len(cols))
            else:
                body2.append([label] + [(str(m[k]) if k == "n" else _fmt(m[k])) for _, k in cols])
        if iteration in summ["mean"]:
            for label, part in (("MEAN", "mean"), ("ALL", "all")):
                m = summ[part][iteration]
                body2.append([label] + [(str(int(m[k])) if k == "n" else _fmt(m[k])) for _, k in cols])
        name = "init" if iteration == 0 else f"iteration {iteration}"
        title2 = (f"Per-object accuracy (%) at {name} (* symmetric: ADD-S; MEAN: over objects, ALL: over samples, "
                  "as YCB-Video's ALL)")
        table2 = title2 + "\n" + _table(header2, body2)
        return table1 + "\n\n" + table2


def _fmt(v: float) -> str:
    return "nan" if math.isnan(v) else f"{v:.1f}"


def _table(header: list[str], body: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [header, *body]) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        first = cells[0].ljust(widths[0])
        rest = [c.rjust(w) for c, w in zip(cells[1:], widths[1:])]
        return " | ".join([first, *rest])

    sep = "-+-".join("-" * w for w in widths)
    return "\n".join([line(header), sep, *(line(r) for r in body)])


def _stringify_keys(x):
    if isinstance(x, dict):
        return {str(k): _stringify_keys(v) for k, v in x.items()}
    return x
