"""DeepIM's training losses (paper sections 3.4 and 4.1): point matching, flow, mask, and their sum.

``L = alpha * L_pose / pose_scale + beta * L_flow / flow_scale + gamma * L_mask`` with alpha = 0.1,
beta = 0.25, gamma = 0.03, pose_scale = 0.1 m and flow_scale = 20 px.

The paper gives the weights but not the units they were tuned in. Taken literally in metres and pixels
(a pose error of a few centimetres is ~0.05, a flow error of a few pixels is ~5) the flow term outweighs the
pose term about 300 to 1, and two CPU runs trained that way (benchmarks/RESULTS.md) learned flow but not pose.
So each term is made dimensionless first: the pose loss in units of ``pose_scale`` (the normaliser
theta = 0.1 m = 10 cm that the paper's source keeps beside its point matching loss) and the flow in units of
``flow_scale`` (FlowNet, which DeepIM's flow branch follows, trains on flow divided by 20). With both
scales 1 the sum is the literal formula. The returned terms stay in metres and pixels.

- ``L_pose``, the point matching loss (paper eq. 4): for each sample the mean over the model points of the
  L1 norm of the 3-vector between the point under the target pose and under the predicted pose
  (``|dx| + |dy| + |dz|``, metres), then the mean over the batch. The paper's ablation alternative "Dist"
  (Table 2) is the angular distance of the rotations (radians) plus the Euclidean distance of the
  translations (metres), unweighted, as the paper describes it.
- ``L_flow``: the FlowNet end-point error, the mean over valid pixels of the Euclidean norm of the flow error.
- ``L_mask``: sigmoid cross-entropy of the observed-mask logits.

Rotationally symmetric objects: given the object-frame symmetry transforms ``S_k``, the pose losses take, per
sample, the equivalent target ``T_tgt @ S_k`` closest to the prediction (in mean squared point distance; for
far-off predictions not always the target of the smallest L1 loss). Training instead fixes, per iteration,
the equivalent target closest to the rendered pose (:func:`closest_target`), as the paper does (4.5), and
passes that target without symmetries.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

from deepim_warp.checks import ShapeError, check_float, check_number, check_shape, checking_values

__all__ = [
    "LossConfig",
    "closest_target",
    "deepim_loss",
    "dist_loss",
    "flow_loss",
    "mask_loss",
    "point_matching_loss",
]


@dataclass(frozen=True)
class LossConfig:
    """Weights and choices of :func:`deepim_loss` (paper section 4.1)."""

    alpha: float = 0.1
    """Weight of the pose loss."""

    beta: float = 0.25
    """Weight of the flow loss (end-point error in input-crop pixels); 0 trains without the flow head."""

    gamma: float = 0.03
    """Weight of the observed-mask loss (sigmoid cross-entropy); 0 trains without the mask head."""

    pose_scale: float = 0.1
    """The pose loss enters the sum divided by this (metres for point matching; the paper's theta)."""

    flow_scale: float = 20.0
    """The flow end-point error enters the sum divided by this (pixels; FlowNet's flow divisor)."""

    pose_loss: Literal["point_matching", "dist"] = "point_matching"
    """``"point_matching"``: the paper's point matching loss (PM); ``"dist"``: angular distance of rotation
    plus L2 distance of translation (the "Dist" row of the paper's Table 2 ablation)."""

    def __post_init__(self) -> None:
        for name in ("alpha", "beta", "gamma"):
            check_number(getattr(self, name), name, strict=False)
        for name in ("pose_scale", "flow_scale"):
            check_number(getattr(self, name), name)
        if self.pose_loss not in ("point_matching", "dist"):
            raise ValueError(f"pose_loss: expected 'point_matching' or 'dist', got {self.pose_loss!r}")


def point_matching_loss(
    T_pred: torch.Tensor,
    T_tgt: torch.Tensor,
    points: torch.Tensor,
    symmetries: torch.Tensor | None = None,
    reduction: Literal["mean", "none"] = "mean",
) -> torch.Tensor:
    """Point matching loss: mean over points of ``||(R x + t) - (R_hat x + t_hat)||_1`` (paper eq. 4).

    The L1 norm of the 3-vector per point (``|dx| + |dy| + |dz|``), averaged over the points of each sample,
    then over the batch. A pure 1 cm shift along x gives 0.01; along (1, 1, 1) / sqrt(3), 0.01 * sqrt(3).

    Args:
        T_pred: (B, 4, 4) float, predicted object-to-camera pose, metres.
        T_tgt: (B, 4, 4) float, target object-to-camera pose, metres. No gradient is needed through it.
        points: (N, 3) model points shared by the batch, or (B, N, 3) per sample; object frame, metres
            (the paper samples 3000). Converted to ``T_pred``'s dtype.
        symmetries: None, or (S, 4, 4) / (B, S, 4, 4) object-frame symmetry transforms; the set must hold
            the identity (pad per-sample sets with identities). Each sample's loss is the minimum over the
            equivalent targets ``T_tgt @ S_k``, the one whose points are closest to the prediction's in mean
            squared distance (picked without gradient, from the points' first and second moments: B * S * 9
            numbers, however many points and targets). For nearby predictions that is the target of the
            smallest loss; for far-off ones not always. (The paper's training target is the equivalent pose
            closest to the rendered one: :func:`closest_target` of the rendered pose, symmetries None here.)
        reduction: ``"mean"`` (scalar) or ``"none"`` (B,).

    Returns:
        Scalar loss, or (B,) with ``reduction="none"``; metres.
    """
    B, R_c, t_c = _candidates(T_pred, T_tgt, symmetries)
    P = _check_points(points, B, T_pred)
    X_pred = P @ T_pred[:, :3, :3].transpose(-1, -2) + T_pred[:, None, :3, 3]  # (B, N, 3)
    if R_c.shape[1] > 1:
        R_c, t_c = _closest_target(T_pred.detach(), P, R_c, t_c)
    X_tgt = P[:, None] @ R_c.transpose(-1, -2) + t_c[..., None, :]  # (B, 1, N, 3)
    per = (X_pred[:, None] - X_tgt).abs().sum(-1).mean(-1)  # (B, 1)
    return _reduce(per[:, 0], reduction)


@torch.no_grad()
def closest_target(
    T: torch.Tensor, T_tgt: torch.Tensor, points: torch.Tensor, symmetries: torch.Tensor | None
) -> torch.Tensor:
    """Per sample, the equivalent target ``T_tgt @ S_k`` closest to ``T`` in mean squared point distance.

    The target :func:`point_matching_loss` takes for a prediction ``T``; the training step takes the one closest
    to the rendered pose as its flow and pose target (paper 4.5: p* = argmin over Q of Theta(p, p_src)). No
    gradient.

    Args:
        T: (B, 4, 4) poses (predicted, or rendered).
        T_tgt: (B, 4, 4) target poses.
        points: (N, 3) or (B, N, 3) model points.
        symmetries: None, or (S, 4, 4) / (B, S, 4, 4) symmetry transforms holding the identity.

    Returns:
        (B, 4, 4) in ``T``'s dtype; ``T_tgt`` itself where there are no symmetries.
    """
    B, R_c, t_c = _candidates(T, T_tgt, symmetries)
    out = T_tgt.to(T.dtype).clone()
    if R_c.shape[1] > 1:
        R, t = _closest_target(T, _check_points(points, B, T), R_c, t_c)
        out[:, :3, :3], out[:, :3, 3] = R[:, 0], t[:, 0]
    return out


def dist_loss(
    T_pred: torch.Tensor,
    T_tgt: torch.Tensor,
    symmetries: torch.Tensor | None = None,
    reduction: Literal["mean", "none"] = "mean",
) -> torch.Tensor:
    """The "Dist" pose loss of the paper's ablation: rotation angle between R_pred and R_tgt plus ||t_pred - t_tgt||_2.

    The angle (radians) is computed as ``atan2(sin, cos)`` from the relative rotation, which keeps the
    gradient finite at zero and at pi. The two terms are added unweighted (radians + metres).

    Args:
        T_pred: (B, 4, 4) float, predicted pose, metres.
        T_tgt: (B, 4, 4) float, target pose, metres.
        symmetries: None, or (S, 4, 4) / (B, S, 4, 4) object-frame symmetry transforms holding the
            identity; per sample the minimum over ``T_tgt @ S_k``.
        reduction: ``"mean"`` (scalar) or ``"none"`` (B,).

    Returns:
        Scalar loss, or (B,) with ``reduction="none"``.
    """
    _, R_c, t_c = _candidates(T_pred, T_tgt, symmetries)
    R_rel = T_pred[:, None, :3, :3].transpose(-1, -2) @ R_c  # (B, S, 3, 3)
    cos = (R_rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1.0) / 2.0
    skew = torch.stack(
        [R_rel[..., 2, 1] - R_rel[..., 1, 2], R_rel[..., 0, 2] - R_rel[..., 2, 0], R_rel[..., 1, 0] - R_rel[..., 0, 1]],
        dim=-1,
    )
    sin = torch.linalg.vector_norm(skew, dim=-1) / 2.0
    angle = torch.atan2(sin, cos)
    trans = torch.linalg.vector_norm(T_pred[:, None, :3, 3] - t_c, dim=-1)
    return _reduce((angle + trans).amin(dim=1), reduction)


def flow_loss(flow_pred: torch.Tensor, flow_tgt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """End-point error: mean over the valid pixels of the batch of ``||flow_pred - flow_tgt||_2``.

    Pixels where ``valid`` is false are ignored entirely (``flow_tgt`` may hold NaN or anything there, and
    they get zero gradient). With no valid pixel at all the loss is 0 (with a zero gradient), never NaN.

    Args:
        flow_pred: (B, 2, H, W) float, predicted flow from the rendered to the observed crop, pixels.
        flow_tgt: (B, 2, H, W) float, target flow, pixels.
        valid: (B, 1, H, W) bool, or float where > 0.5 means valid.

    Returns:
        Scalar, pixels.
    """
    sizes = check_shape(flow_pred, ("B", 2, "H", "W"), "flow_pred")
    check_float(flow_pred, "flow_pred")
    B, H, W = sizes["B"], sizes["H"], sizes["W"]
    check_shape(flow_tgt, (B, 2, H, W), "flow_tgt")
    check_float(flow_tgt, "flow_tgt")
    check_shape(valid, (B, 1, H, W), "valid")
    mask = valid if valid.dtype == torch.bool else valid > 0.5
    # masked_fill (not a product with the mask) so that NaN targets at invalid pixels cannot leak through.
    diff = (flow_pred - flow_tgt.to(flow_pred.dtype)).masked_fill(~mask, 0.0)
    epe = torch.linalg.vector_norm(diff, dim=1)  # (B, H, W), 0 where invalid
    count = mask.sum().clamp_min(1).to(epe.dtype)
    return epe.sum() / count


def mask_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Sigmoid cross-entropy of observed-mask logits, mean over all pixels of the batch.

    Args:
        logits: (B, 1, H, W) float, mask logits (the network's ``"mask_logits"``).
        target: (B, 1, H, W) observed mask, bool or float in [0, 1] (checked outside ``trusted()``).

    Returns:
        Scalar.
    """
    sizes = check_shape(logits, ("B", 1, "H", "W"), "logits")
    check_float(logits, "logits")
    check_shape(target, (sizes["B"], 1, sizes["H"], sizes["W"]), "target")
    # A 0/255 mask would give a finite, meaningless loss; the host read is skipped inside trusted().
    if checking_values() and target.dtype != torch.bool and target.numel():
        lo, hi = float(target.min()), float(target.max())
        if not (0.0 <= lo and hi <= 1.0):
            raise ValueError(f"target: expected values in [0, 1] (a bool or 0/1 mask), got min {lo:g}, max {hi:g}")
    return F.binary_cross_entropy_with_logits(logits, target.to(logits.dtype))


def deepim_loss(
    T_pred: torch.Tensor,
    T_tgt: torch.Tensor,
    points: torch.Tensor,
    *,
    flow_pred: torch.Tensor | None = None,
    flow_tgt: torch.Tensor | None = None,
    flow_valid: torch.Tensor | None = None,
    mask_logits: torch.Tensor | None = None,
    mask_tgt: torch.Tensor | None = None,
    symmetries: torch.Tensor | None = None,
    config: LossConfig | None = None,
) -> dict[str, torch.Tensor]:
    """DeepIM's training loss ``alpha * L_pose / pose_scale + beta * L_flow / flow_scale + gamma * L_mask``.

    ``T_pred`` is the pose after applying the network's (decoded) update, with gradient to the network.
    An auxiliary term is computed when its prediction is given (its targets are then required). A term
    whose weight is > 0 must be given, so that no term is dropped by accident: train without a head by
    setting its weight to 0. A term with weight 0 that is given is still computed (for logging).

    Args:
        T_pred: (B, 4, 4) predicted pose; T_tgt: (B, 4, 4) target pose; points: (N, 3) or (B, N, 3) model
            points (see :func:`point_matching_loss`; ``points`` is unused by the "dist" pose loss).
        flow_pred, flow_tgt, flow_valid: see :func:`flow_loss`.
        mask_logits, mask_tgt: see :func:`mask_loss`.
        symmetries: None or (S, 4, 4) / (B, S, 4, 4) symmetry transforms for the pose loss.
        config: weights and pose-loss choice; None: ``LossConfig()``.

    Returns:
        dict with the unweighted terms ``"pose"`` (metres, or radians + metres for "dist"), ``"flow"``
        (pixels), ``"mask"`` (0 when not computed) and the scaled, weighted sum ``"total"``, all scalars.
    """
    if config is None:
        config = LossConfig()
    if not isinstance(config, LossConfig):
        raise TypeError(f"config: expected a LossConfig, got {type(config).__name__}")
    if config.pose_loss == "point_matching":
        pose = point_matching_loss(T_pred, T_tgt, points, symmetries)
    else:
        pose = dist_loss(T_pred, T_tgt, symmetries)
    zero = torch.zeros((), dtype=pose.dtype, device=pose.device)

    flow = zero
    if flow_pred is not None:
        for name, v in (("flow_tgt", flow_tgt), ("flow_valid", flow_valid)):
            if v is None:
                raise ValueError(f"{name}: required when flow_pred is given, got None")
        flow = flow_loss(flow_pred, flow_tgt, flow_valid)
    elif config.beta > 0:
        raise ValueError(
            f"flow_pred: required with LossConfig.beta={config.beta} > 0 (set beta=0 to train without the "
            "flow head), got None"
        )

    mask = zero
    if mask_logits is not None:
        if mask_tgt is None:
            raise ValueError("mask_tgt: required when mask_logits is given, got None")
        mask = mask_loss(mask_logits, mask_tgt)
    elif config.gamma > 0:
        raise ValueError(
            f"mask_logits: required with LossConfig.gamma={config.gamma} > 0 (set gamma=0 to train without "
            "the mask head), got None"
        )

    total = config.alpha * pose / config.pose_scale + config.beta * flow / config.flow_scale + config.gamma * mask
    return {"pose": pose, "flow": flow, "mask": mask, "total": total}


def _candidates(
    T_pred: torch.Tensor, T_tgt: torch.Tensor, symmetries: torch.Tensor | None
) -> tuple[int, torch.Tensor, torch.Tensor]:
    """Check the poses and return B and the rotations (B, S, 3, 3), translations (B, S, 3) of T_tgt @ S_k."""
    (B,) = check_shape(T_pred, ("B", 4, 4), "T_pred").values()
    check_float(T_pred, "T_pred")
    check_shape(T_tgt, (B, 4, 4), "T_tgt")
    check_float(T_tgt, "T_tgt")
    T_tgt = T_tgt.to(T_pred.dtype)
    if symmetries is None:
        cand = T_tgt[:, None]
    else:
        check_float(symmetries, "symmetries")
        if symmetries.dim() == 3:
            check_shape(symmetries, ("S", 4, 4), "symmetries")
            sym = symmetries[None]
        else:
            try:
                check_shape(symmetries, (B, "S", 4, 4), "symmetries")
            except ShapeError:
                raise ShapeError(
                    f"symmetries: expected shape (S, 4, 4) or ({B}, S, 4, 4), got {tuple(symmetries.shape)}"
                ) from None
            sym = symmetries
        sym = sym.to(T_pred.dtype)
        if checking_values():  # a host read: skipped inside trusted() (the training step)
            eye = torch.eye(4, dtype=sym.dtype, device=sym.device)
            has_identity = ((sym - eye).abs().amax(dim=(-1, -2)) < 1e-4).any(dim=-1)
            if not bool(has_identity.all()):
                raise ValueError(
                    "symmetries: each set must contain the identity (the loss only considers the listed "
                    f"equivalent poses); sets without it: {(~has_identity).nonzero().flatten().tolist()}"
                )
        cand = T_tgt[:, None] @ sym  # (B, S, 4, 4)
    return B, cand[..., :3, :3], cand[..., :3, 3]


@torch.no_grad()
def _closest_target(
    T_pred: torch.Tensor, P: torch.Tensor, R_c: torch.Tensor, t_c: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The candidate (of ``R_c (B, S, 3, 3)``, ``t_c (B, S, 3)``) nearest each prediction, as (B, 1, ...).

    ``mean_n |A x_n + d|^2 = tr(A M A^T) + 2 d . (A m) + |d|^2`` with ``A = R_pred - R_k``, ``d = t_pred - t_k``
    and the points' mean ``m`` and second moment ``M``: no (B, S, N, 3) tensor.
    """
    m = P.mean(1)  # (B, 3)
    M = P.transpose(1, 2) @ P / P.shape[1]  # (B, 3, 3)
    A = T_pred[:, None, :3, :3] - R_c  # (B, S, 3, 3)
    d = T_pred[:, None, :3, 3] - t_c  # (B, S, 3)
    D = ((A @ M[:, None]) * A).sum((-1, -2)) + 2.0 * (d * (A @ m[:, None, :, None])[..., 0]).sum(-1) + (d * d).sum(-1)
    best = D.argmin(dim=1)
    rows = torch.arange(len(best), device=best.device)
    return R_c[rows, best][:, None], t_c[rows, best][:, None]


def _check_points(points: torch.Tensor, B: int, like: torch.Tensor) -> torch.Tensor:
    if not isinstance(points, torch.Tensor) or points.dim() not in (2, 3):
        got = tuple(points.shape) if isinstance(points, torch.Tensor) else type(points).__name__
        raise ShapeError(f"points: expected shape (N, 3) or ({B}, N, 3), got {got}")
    if points.dim() == 2:
        check_shape(points, ("N", 3), "points")
        points = points[None].expand(B, -1, -1)
    else:
        try:
            check_shape(points, (B, "N", 3), "points")
        except ShapeError:
            raise ShapeError(f"points: expected shape (N, 3) or ({B}, N, 3), got {tuple(points.shape)}") from None
    check_float(points, "points")
    if points.shape[1] == 0:
        raise ShapeError("points: expected at least one point, got N = 0")
    return points.to(like.dtype)


def _reduce(per_sample: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "mean":
        return per_sample.mean()
    if reduction == "none":
        return per_sample
    raise ValueError(f"reduction: expected 'mean' or 'none', got {reduction!r}")
