"""Tests of deepim_warp.losses against hand-worked values and torch references."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from deepim_warp.checks import ShapeError
from deepim_warp.losses import (
    LossConfig,
    closest_target,
    deepim_loss,
    dist_loss,
    flow_loss,
    mask_loss,
    point_matching_loss,
)

F64 = torch.float64


def _rot(axis_angle) -> torch.Tensor:
    return axis_angle_to_rotation_matrix(torch.as_tensor(axis_angle, dtype=F64).reshape(-1, 3))


def _T(R: torch.Tensor, t) -> torch.Tensor:
    t = torch.as_tensor(t, dtype=R.dtype).reshape(-1, 3)
    T = torch.eye(4, dtype=R.dtype).repeat(R.shape[0], 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    return T


def _random_pose(gen: torch.Generator, B: int = 1) -> torch.Tensor:
    R = _rot(torch.randn(B, 3, generator=gen, dtype=F64))
    t = torch.randn(B, 3, generator=gen, dtype=F64) * 0.05 + torch.tensor([0.0, 0.0, 0.8], dtype=F64)
    return _T(R, t)


def _points(gen, n=300, dtype=F64):
    return (torch.rand(n, 3, generator=gen, dtype=dtype) - 0.5) * 0.1


def _shift(T: torch.Tensor, d) -> torch.Tensor:
    T = T.clone()
    T[:, :3, 3] += torch.as_tensor(d, dtype=T.dtype)
    return T


def test_point_matching_one_centimetre_along_x(gen):
    T_tgt = _random_pose(gen, 3)
    loss = point_matching_loss(_shift(T_tgt, [0.01, 0.0, 0.0]), T_tgt, _points(gen))
    assert loss.item() == pytest.approx(0.01, rel=1e-12)


def test_point_matching_one_centimetre_along_diagonal_is_l1(gen):
    T_tgt = _random_pose(gen, 2)
    d = torch.tensor([1.0, 1.0, 1.0], dtype=F64) / math.sqrt(3) * 0.01
    loss = point_matching_loss(_shift(T_tgt, d), T_tgt, _points(gen))
    assert loss.item() == pytest.approx(0.01 * math.sqrt(3), rel=1e-12)


def test_point_matching_hand_worked_rotation():
    # Rz(90 deg) moves (0.1, 0, 0) to (0, 0.1, 0): L1 0.2; (0, 0, 0.1) stays: 0. Mean over points: 0.1.
    pts = torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.0, 0.1]], dtype=F64)
    T_pred = _T(_rot([0.0, 0.0, math.pi / 2]), [0.0, 0.0, 1.0])
    T_tgt = _T(torch.eye(3, dtype=F64)[None], [0.0, 0.0, 1.0])
    assert point_matching_loss(T_pred, T_tgt, pts).item() == pytest.approx(0.1, rel=1e-12)


def test_point_matching_per_sample_then_batch_mean(gen):
    T_tgt = _random_pose(gen, 2)
    T_pred = T_tgt.clone()
    T_pred[0, 0, 3] += 0.01
    T_pred[1, 1, 3] -= 0.03
    pts = _points(gen)
    per = point_matching_loss(T_pred, T_tgt, pts, reduction="none")
    assert per.shape == (2,)
    assert torch.allclose(per, torch.tensor([0.01, 0.03], dtype=F64), rtol=1e-12)
    assert point_matching_loss(T_pred, T_tgt, pts).item() == pytest.approx(0.02, rel=1e-12)
    # Per-sample point sets (B, N, 3) give the same answer as the shared set repeated.
    batched = point_matching_loss(T_pred, T_tgt, pts[None].expand(2, -1, -1), reduction="none")
    assert torch.allclose(batched, per, rtol=1e-12)


def test_point_matching_per_sample_points_are_used(gen):
    T_tgt = _random_pose(gen, 2)
    T_pred = _T(_rot([[0.0, 0.0, math.pi / 2]] * 2), T_tgt[:, :3, 3])
    T_tgt = _T(torch.eye(3, dtype=F64).repeat(2, 1, 1), T_tgt[:, :3, 3])
    pts = torch.zeros(2, 1, 3, dtype=F64)
    pts[0, 0] = torch.tensor([0.1, 0.0, 0.0])  # moved by the rotation: 0.2
    pts[1, 0] = torch.tensor([0.0, 0.0, 0.1])  # on the axis: 0
    per = point_matching_loss(T_pred, T_tgt, pts, reduction="none")
    assert torch.allclose(per, torch.tensor([0.2, 0.0], dtype=F64), atol=1e-12)


def test_point_matching_symmetric_closest_target(gen):
    T_tgt = _random_pose(gen, 2)
    pts = _points(gen)
    flip = _T(_rot([0.0, 0.0, math.pi]), [0.0, 0.0, 0.0])  # 180 deg about the model z axis
    S = torch.cat([torch.eye(4, dtype=F64)[None], flip])
    turned = T_tgt @ flip
    assert point_matching_loss(turned, T_tgt, pts).item() > 0.01
    assert point_matching_loss(turned, T_tgt, pts, symmetries=S).item() == pytest.approx(0.0, abs=1e-12)
    # Near the turned pose the loss is the one against the turned target, not against T_tgt.
    near = _shift(turned, [0.01, 0.0, 0.0])
    assert point_matching_loss(near, T_tgt, pts, symmetries=S).item() == pytest.approx(0.01, rel=1e-10)
    # Unturned poses still match the identity element.
    assert point_matching_loss(_shift(T_tgt, [0.0, 0.02, 0.0]), T_tgt, pts, symmetries=S).item() == (
        pytest.approx(0.02, rel=1e-10)
    )


def test_point_matching_per_sample_symmetries(gen):
    T_tgt = _random_pose(gen, 2)
    pts = _points(gen)
    flip = _T(_rot([0.0, 0.0, math.pi]), [0.0, 0.0, 0.0])[0]
    eye = torch.eye(4, dtype=F64)
    S = torch.stack([torch.stack([eye, flip]), torch.stack([eye, eye])])  # sample 1: not symmetric (padded)
    turned = T_tgt @ flip
    per = point_matching_loss(turned, T_tgt, pts, symmetries=S, reduction="none")
    assert per[0].item() == pytest.approx(0.0, abs=1e-12)
    assert per[1].item() > 0.01
    with pytest.raises(ValueError, match="symmetries.*identity"):
        point_matching_loss(turned, T_tgt, pts, symmetries=flip[None])
    with pytest.raises(ShapeError, match="symmetries"):
        point_matching_loss(turned, T_tgt, pts, symmetries=S[:, :, :3])


def test_point_matching_over_many_symmetries_takes_the_closest_target(gen):
    """360 turns about z (a continuous symmetry, 1 degree steps) with half turns about x: the loss is taken
    against the target closest to the prediction in mean squared point distance (found from the points'
    moments, checked here point by point), with that target's gradient, and it is nearly the smallest loss."""
    B = 5
    T_tgt = _random_pose(gen, B)
    turns = _T(_rot(torch.stack([torch.zeros(360), torch.zeros(360), torch.arange(360) * math.pi / 180], 1)),
               torch.zeros(360, 3))
    flip = _T(_rot([math.pi, 0.0, 0.0]), [0.0, 0.0, 0.0])
    S = torch.cat([turns, turns @ flip])
    near = torch.tensor([37, 500, 0, 200, 719])  # each sample near one chosen target
    T_pred = T_tgt.clone()
    T_pred[:, :3, :3] = T_tgt[:, :3, :3] @ S[near, :3, :3] @ _rot(torch.randn(B, 3, generator=gen, dtype=F64) * 0.05)
    T_pred[:, :3, 3] = T_tgt[:, :3, 3] + torch.randn(B, 3, generator=gen, dtype=F64) * 0.01
    pts = _points(gen)
    X_pred = lambda T: pts @ T[:, :3, :3].transpose(-1, -2) + T[:, None, :3, 3]  # (B, N, 3)
    T_all = T_tgt[:, None] @ S[None]  # (B, 720, 4, 4)
    X_all = torch.einsum("bkij,nj->bkni", T_all[..., :3, :3], pts) + T_all[..., None, :3, 3]
    diff = X_pred(T_pred)[:, None] - X_all
    best = (diff**2).sum(-1).mean(-1).argmin(1)  # closest in mean squared distance, point by point
    l1 = diff.abs().sum(-1).mean(-1)  # (B, 720): the loss against every target
    assert (best >= 360).tolist() == (near >= 360).tolist()  # a flipped target where the pose is flipped
    torch.testing.assert_close(closest_target(T_pred, T_tgt, pts, S), T_all[torch.arange(B), best], rtol=0, atol=0)
    assert torch.equal(closest_target(T_pred, T_tgt, pts, None), T_tgt)
    T_req = T_pred.clone().requires_grad_(True)
    per = point_matching_loss(T_req, T_tgt, pts, symmetries=S, reduction="none")
    torch.testing.assert_close(per.detach(), l1[torch.arange(B), best], rtol=0, atol=1e-14)
    assert (per.detach() <= 1.02 * l1.amin(1)).all()  # within 2% of the smallest loss (here 0.3 mm at most)
    per.sum().backward()
    T_ref = T_pred.clone().requires_grad_(True)
    (X_pred(T_ref) - X_all[torch.arange(B), best]).abs().sum(-1).mean(-1).sum().backward()
    torch.testing.assert_close(T_req.grad, T_ref.grad, rtol=0, atol=1e-14)


def test_point_matching_bad_inputs(gen):
    T = _random_pose(gen, 2)
    with pytest.raises(ShapeError, match="T_pred"):
        point_matching_loss(T[:, :3], T, _points(gen))
    with pytest.raises(ShapeError, match="T_tgt"):
        point_matching_loss(T, T[:1], _points(gen))
    with pytest.raises(ShapeError, match="points"):
        point_matching_loss(T, T, _points(gen)[:, :2])
    with pytest.raises(ShapeError, match="points"):
        point_matching_loss(T, T, _points(gen)[None].expand(3, -1, -1))
    with pytest.raises(ValueError, match="reduction"):
        point_matching_loss(T, T, _points(gen), reduction="sum")


def test_point_matching_gradcheck(gen):
    T_tgt = _random_pose(gen, 2)
    T_pred = (T_tgt + 0.01 * torch.randn(2, 4, 4, generator=gen, dtype=F64)).requires_grad_(True)
    pts = _points(gen, n=20)
    assert torch.autograd.gradcheck(lambda T: point_matching_loss(T, T_tgt, pts), (T_pred,))


def test_dist_loss_hand_worked(gen):
    T_tgt = _random_pose(gen, 1)
    delta = _rot([0.0, math.radians(30), 0.0])
    T_pred = _T(delta @ T_tgt[:, :3, :3], T_tgt[:, :3, 3] + torch.tensor([0.03, 0.0, 0.04], dtype=F64))
    assert dist_loss(T_pred, T_tgt).item() == pytest.approx(math.pi / 6 + 0.05, rel=1e-10)
    near_pi = _T(_rot([math.radians(179), 0.0, 0.0]) @ T_tgt[:, :3, :3], T_tgt[:, :3, 3])
    assert dist_loss(near_pi, T_tgt).item() == pytest.approx(math.radians(179), rel=1e-9)


def test_dist_loss_symmetric_and_finite_gradient_at_zero(gen):
    T_tgt = _random_pose(gen, 2)
    flip = _T(_rot([0.0, 0.0, math.pi]), [0.0, 0.0, 0.0])
    S = torch.cat([torch.eye(4, dtype=F64)[None], flip])
    assert dist_loss(T_tgt @ flip, T_tgt).item() == pytest.approx(math.pi, rel=1e-9)
    assert dist_loss(T_tgt @ flip, T_tgt, symmetries=S).item() == pytest.approx(0.0, abs=1e-7)
    T_pred = T_tgt.clone().requires_grad_(True)
    dist_loss(T_pred, T_tgt).backward()
    assert torch.isfinite(T_pred.grad).all()


def test_dist_loss_gradcheck(gen):
    T_tgt = _random_pose(gen, 2)
    T_pred = _T(_rot([[0.1, -0.2, 0.3], [0.0, 0.4, 0.1]]) @ T_tgt[:, :3, :3], T_tgt[:, :3, 3] + 0.02)
    T_pred.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda T: dist_loss(T, T_tgt), (T_pred,))


def test_flow_loss_end_point_error_over_valid_pixels(gen):
    pred = torch.zeros(2, 2, 4, 5)
    tgt = torch.zeros(2, 2, 4, 5)
    tgt[:, 0] = 3.0
    tgt[:, 1] = 4.0  # EPE 5 everywhere
    valid = torch.zeros(2, 1, 4, 5, dtype=torch.bool)
    valid[0, 0, :2] = True
    valid[1, 0, 3, 1] = True
    # Invalid pixels carry garbage (NaN, huge values): ignored.
    tgt[0, :, 3] = float("nan")
    tgt[1, :, 0] = 1e6
    assert flow_loss(pred, tgt, valid).item() == pytest.approx(5.0)
    tgt[0, 0, 0, 0] = 3.0 + 12.0  # this valid pixel now has error (15, 4): sqrt(241)
    want = (5.0 * 10 + math.sqrt(241.0)) / 11
    assert flow_loss(pred, tgt, valid).item() == pytest.approx(want, rel=1e-6)
    assert flow_loss(pred, tgt, valid.float()).item() == pytest.approx(want, rel=1e-6)


def test_flow_loss_no_valid_pixel_is_zero_without_nan(gen):
    pred = torch.randn(1, 2, 3, 3, generator=gen, requires_grad=True)
    tgt = torch.full((1, 2, 3, 3), float("nan"))
    loss = flow_loss(pred, tgt, torch.zeros(1, 1, 3, 3, dtype=torch.bool))
    assert loss.item() == 0.0
    loss.backward()
    assert torch.equal(pred.grad, torch.zeros_like(pred))
    # Exactly matching flow: zero loss and a finite gradient.
    pred2 = torch.ones(1, 2, 3, 3, requires_grad=True)
    flow_loss(pred2, torch.ones(1, 2, 3, 3), torch.ones(1, 1, 3, 3, dtype=torch.bool)).backward()
    assert torch.isfinite(pred2.grad).all()


def test_flow_loss_gradcheck_and_shapes(gen):
    pred = torch.randn(2, 2, 3, 4, generator=gen, dtype=F64, requires_grad=True)
    tgt = torch.randn(2, 2, 3, 4, generator=gen, dtype=F64)
    valid = torch.rand(2, 1, 3, 4, generator=gen) > 0.3
    assert torch.autograd.gradcheck(lambda p: flow_loss(p, tgt, valid), (pred,))
    with pytest.raises(ShapeError, match="flow_tgt"):
        flow_loss(pred, tgt[:, :, :2], valid)
    with pytest.raises(ShapeError, match="valid"):
        flow_loss(pred, tgt, valid[:, 0])


def test_mask_loss_matches_bce_with_logits(gen):
    logits = torch.randn(2, 1, 8, 8, generator=gen) * 3
    target = (torch.rand(2, 1, 8, 8, generator=gen) > 0.5).float()
    ref = F.binary_cross_entropy_with_logits(logits, target)
    manual = -(target * torch.log(torch.sigmoid(logits)) + (1 - target) * torch.log(1 - torch.sigmoid(logits)))
    got = mask_loss(logits, target)
    assert torch.allclose(got, ref)
    assert got.item() == pytest.approx(manual.mean().item(), rel=1e-5)
    assert torch.allclose(mask_loss(logits, target > 0.5), ref)
    with pytest.raises(ShapeError, match="target"):
        mask_loss(logits, target[:1])


def test_mask_loss_rejects_targets_outside_zero_one(gen):
    """A 0/255 uint8 mask gave a finite loss, not the cross-entropy of the mask it stands for."""
    logits = torch.randn(2, 1, 8, 8, generator=gen) * 3
    m = torch.rand(2, 1, 8, 8, generator=gen) > 0.5
    ref = F.binary_cross_entropy_with_logits(logits, m.float())
    torch.testing.assert_close(mask_loss(logits, m.to(torch.uint8)), ref)  # 0/1 integers are fine
    for bad in (m.to(torch.uint8) * 255, m.float() * 2 - 1, torch.full_like(logits, float("nan"))):
        with pytest.raises(ValueError, match="target"):
            mask_loss(logits, bad)


def test_loss_config_validation():
    assert LossConfig() == LossConfig(alpha=0.1, beta=0.25, gamma=0.03, pose_scale=0.1, flow_scale=20.0,
                                      pose_loss="point_matching")
    with pytest.raises(ValueError, match="alpha"):
        LossConfig(alpha=-1.0)
    with pytest.raises(ValueError, match="gamma"):
        LossConfig(gamma=float("nan"))
    with pytest.raises(ValueError, match="pose_loss"):
        LossConfig(pose_loss="pm")
    for bad in (0.0, -0.1, float("inf")):
        with pytest.raises(ValueError, match="pose_scale"):
            LossConfig(pose_scale=bad)
        with pytest.raises(ValueError, match="flow_scale"):
            LossConfig(flow_scale=bad)


def test_deepim_loss_combines_terms(gen):
    T_tgt = _random_pose(gen, 2).float()
    T_pred = _shift(T_tgt, [0.01, 0.0, 0.0])
    pts = _points(gen, dtype=torch.float32)
    flow_pred = torch.zeros(2, 2, 4, 4)
    flow_tgt = torch.zeros(2, 2, 4, 4)
    flow_tgt[:, 0] = 3.0
    flow_tgt[:, 1] = 4.0
    valid = torch.ones(2, 1, 4, 4, dtype=torch.bool)
    logits = torch.zeros(2, 1, 4, 4)
    mask_tgt = torch.ones(2, 1, 4, 4)
    out = deepim_loss(T_pred, T_tgt, pts, flow_pred=flow_pred, flow_tgt=flow_tgt, flow_valid=valid,
                      mask_logits=logits, mask_tgt=mask_tgt)
    assert out["pose"].item() == pytest.approx(0.01, rel=1e-4)
    assert out["flow"].item() == pytest.approx(5.0)
    assert out["mask"].item() == pytest.approx(math.log(2.0), rel=1e-6)
    # Defaults: pose in units of 0.1 m, flow in units of 20 px.
    assert out["total"].item() == pytest.approx(0.1 * 0.1 + 0.25 * 0.25 + 0.03 * math.log(2.0), rel=1e-5)
    literal = deepim_loss(T_pred, T_tgt, pts, flow_pred=flow_pred, flow_tgt=flow_tgt, flow_valid=valid,
                          mask_logits=logits, mask_tgt=mask_tgt, config=LossConfig(pose_scale=1.0, flow_scale=1.0))
    assert literal["total"].item() == pytest.approx(0.1 * 0.01 + 0.25 * 5.0 + 0.03 * math.log(2.0), rel=1e-5)

    dist = deepim_loss(T_pred, T_tgt, pts, config=LossConfig(pose_loss="dist", beta=0.0, gamma=0.0))
    assert dist["pose"].item() == pytest.approx(0.01, rel=1e-3)
    assert dist["flow"].item() == 0.0 and dist["mask"].item() == 0.0
    assert dist["total"].item() == pytest.approx(0.1 * dist["pose"].item() / 0.1)


def test_deepim_loss_missing_terms_raise(gen):
    T = _random_pose(gen, 1)
    pts = _points(gen)
    with pytest.raises(ValueError, match="flow_pred"):
        deepim_loss(T, T, pts)
    with pytest.raises(ValueError, match="mask_logits"):
        deepim_loss(T, T, pts, config=LossConfig(beta=0.0))
    with pytest.raises(ValueError, match="flow_valid"):
        deepim_loss(T, T, pts, flow_pred=torch.zeros(1, 2, 2, 2, dtype=F64), flow_tgt=torch.zeros(1, 2, 2, 2),
                    config=LossConfig(gamma=0.0))
    out = deepim_loss(T, T, pts, config=LossConfig(beta=0.0, gamma=0.0))
    assert out["total"].item() == 0.0
