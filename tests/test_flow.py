"""Tests of deepim_warp.flow.flow_target: analytic cases first, then rendered pairs."""

from __future__ import annotations

import math

import pytest
import torch

from deepim_warp.checks import ShapeError
from deepim_warp.flow import flow_target

h, w = 30, 40
F_PX, CX, CY = 50.0, 19.5, 14.5


def _K(B, device, dtype=torch.float64):
    K = torch.tensor([[F_PX, 0.0, CX], [0.0, F_PX, CY], [0.0, 0.0, 1.0]], dtype=dtype, device=device)
    return K.expand(B, 3, 3).clone()


def _T(R=None, t=(0.0, 0.0, 1.0), device="cpu", dtype=torch.float64):
    T = torch.eye(4, dtype=dtype, device=device)
    if R is not None:
        T[:3, :3] = torch.as_tensor(R, dtype=dtype, device=device)
    T[:3, 3] = torch.as_tensor(t, dtype=dtype, device=device)
    return T.unsqueeze(0)


def _rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]


def _rot_y(a):
    c, s = math.cos(a), math.sin(a)
    return [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]


def _pixels(device):
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float64, device=device),
        torch.arange(w, dtype=torch.float64, device=device),
        indexing="ij",
    )
    return u, v


def test_translation_of_a_fronto_parallel_plane_gives_constant_flow(device):
    Z, dx, dy = 2.0, 0.1, -0.04
    depth = torch.full((1, 1, h, w), Z, dtype=torch.float64, device=device)
    flow, valid = flow_target(depth, _K(1, device), _T(t=(0, 0, Z), device=device), _T(t=(dx, dy, Z), device=device))
    assert flow.shape == (1, 2, h, w) and valid.shape == (1, 1, h, w) and valid.dtype == torch.bool
    du, dv = F_PX * dx / Z, F_PX * dy / Z  # 2.5 px right, 1 px up
    u, v = _pixels(device)
    inside = (u + du <= w - 0.5) & (v + dv >= -0.5)
    assert torch.equal(valid[0, 0], inside)
    torch.testing.assert_close(flow[0, 0][inside], torch.full_like(u[inside], du))
    torch.testing.assert_close(flow[0, 1][inside], torch.full_like(u[inside], dv))
    assert (flow[0][:, ~inside] == 0).all()


def test_translation_along_z_scales_about_the_principal_point(device):
    Z, dz = 1.0, 0.25
    depth = torch.full((1, 1, h, w), Z, dtype=torch.float64, device=device)
    flow, valid = flow_target(depth, _K(1, device), _T(t=(0, 0, Z), device=device), _T(t=(0, 0, Z + dz), device=device))
    u, v = _pixels(device)
    s = Z / (Z + dz)
    assert valid.all()  # moving away shrinks the image: everything stays inside
    torch.testing.assert_close(flow[0, 0], (u - CX) * (s - 1))
    torch.testing.assert_close(flow[0, 1], (v - CY) * (s - 1))


def test_rotation_about_the_camera_centre_is_a_homography(device, gen):
    """Rotating the scene about the camera centre moves pixels by K R K^-1 whatever their depth."""
    depth = (1.0 + torch.rand(1, 1, h, w, generator=gen, dtype=torch.float64)).to(device)
    R = torch.tensor(_rot_y(0.05), dtype=torch.float64) @ torch.tensor(_rot_z(0.2), dtype=torch.float64)
    T_rend = _T(R=_rot_z(0.3), t=(0.1, -0.05, 1.5), device=device)
    D = torch.eye(4, dtype=torch.float64, device=device)
    D[:3, :3] = R.to(device)
    T_obs = D @ T_rend
    flow, valid = flow_target(depth, _K(1, device), T_rend, T_obs)
    u, v = _pixels(device)
    K = _K(1, device)[0]
    p = torch.stack([u, v, torch.ones_like(u)], -1) @ (K @ R.to(device) @ torch.linalg.inv(K)).T
    u2, v2 = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
    want_valid = (u2 >= -0.5) & (u2 <= w - 0.5) & (v2 >= -0.5) & (v2 <= h - 0.5)
    assert torch.equal(valid[0, 0], want_valid) and want_valid.sum() > 0.5 * h * w
    torch.testing.assert_close(flow[0, 0][want_valid], (u2 - u)[want_valid])
    torch.testing.assert_close(flow[0, 1][want_valid], (v2 - v)[want_valid])


def test_in_plane_rotation_about_the_object_centre(device):
    """A plane facing the camera, centre on the optical axis, turned about it by a: pixels turn about (cx, cy)."""
    a, Z = 0.1, 1.2
    depth = torch.full((1, 1, h, w), Z, dtype=torch.float64, device=device)
    flow, valid = flow_target(
        depth, _K(1, device), _T(t=(0, 0, Z), device=device), _T(R=_rot_z(a), t=(0, 0, Z), device=device)
    )
    u, v = _pixels(device)
    x, y = u - CX, v - CY
    u2 = CX + math.cos(a) * x - math.sin(a) * y
    v2 = CY + math.sin(a) * x + math.cos(a) * y
    m = valid[0, 0]
    assert m.sum() > 0.7 * h * w
    torch.testing.assert_close(flow[0, 0][m], (u2 - u)[m])
    torch.testing.assert_close(flow[0, 1][m], (v2 - v)[m])


def test_identity_pose_and_background(device, gen):
    depth = (1.0 + torch.rand(2, 1, h, w, generator=gen)).to(device)
    depth[:, :, :, :10] = 0  # background
    T = torch.cat([_T(R=_rot_z(0.4), t=(0.0, 0.1, 1.3), device=device)] * 2).float()
    flow, valid = flow_target(depth, _K(2, device, torch.float32), T, T)
    assert flow.dtype == torch.float32
    assert torch.equal(valid, depth > 0)
    assert flow.abs().max() < 1e-3


def test_batch_matches_single_samples(device, gen):
    B = 3
    depth = (1.0 + torch.rand(B, 1, h, w, generator=gen, dtype=torch.float64)).to(device)
    T_rend = torch.cat([_T(R=_rot_z(0.1 * i), t=(0.02 * i, 0, 1.0 + 0.1 * i), device=device) for i in range(B)])
    T_obs = torch.cat([_T(R=_rot_y(0.05 * i), t=(0.0, 0.03 * i, 1.1), device=device) for i in range(B)])
    K = _K(B, device)
    K[1, 0, 0] = 70.0
    flow, valid = flow_target(depth, K, T_rend, T_obs)
    for b in range(B):
        f1, v1 = flow_target(depth[b : b + 1], K[b], T_rend[b : b + 1], T_obs[b : b + 1])
        torch.testing.assert_close(flow[b : b + 1], f1)
        assert torch.equal(valid[b : b + 1], v1)


def test_observed_depth_marks_occluded_points_invalid(device):
    Z, dx = 2.0, 0.08  # 2 px to the right
    depth = torch.full((1, 1, h, w), Z, dtype=torch.float64, device=device)
    T_rend, T_obs = _T(t=(0, 0, Z), device=device), _T(t=(dx, 0, Z), device=device)
    depth_obs = torch.full_like(depth, Z)
    depth_obs[..., 10:20, 20:30] = 1.0  # an occluder in front of the object
    depth_obs[..., 0:3, :] = 0.0  # no observed depth there
    flow, valid = flow_target(depth, _K(1, device), T_rend, T_obs, depth_obs_crop=depth_obs)
    plain, valid_plain = flow_target(depth, _K(1, device), T_rend, T_obs)
    u, v = _pixels(device)
    u2 = u + F_PX * dx / Z
    hidden = ((v >= 10) & (v < 20) & (u2 >= 19.5) & (u2 < 29.5)) | (v < 3)
    assert torch.equal(valid[0, 0], valid_plain[0, 0] & ~hidden)
    torch.testing.assert_close(flow[valid.expand_as(flow)], plain[valid.expand_as(plain)])
    # A farther observed surface (the object seen as it is, plus noise within the tolerance) keeps all valid.
    _, v_far = flow_target(depth, _K(1, device), T_rend, T_obs, depth_obs_crop=depth_obs.clamp(min=Z) + 0.005)
    assert torch.equal(v_far, valid_plain)


def test_points_moving_behind_the_camera_are_invalid(device):
    depth = torch.full((1, 1, h, w), 1.0, dtype=torch.float64, device=device)
    flow, valid = flow_target(depth, _K(1, device), _T(t=(0, 0, 1.0), device=device), _T(t=(0, 0, -0.5), device=device))
    assert not valid.any() and (flow == 0).all() and torch.isfinite(flow).all()


def test_bad_inputs(device):
    depth = torch.ones(1, 1, h, w, device=device)
    T = _T(device=device).float()
    K = _K(1, device, torch.float32)
    with pytest.raises(ShapeError, match="depth_rend_crop"):
        flow_target(depth[:, 0], K, T, T)
    with pytest.raises(ShapeError, match="T_obs"):
        flow_target(depth, K, T, T[:, :3])
    with pytest.raises(ShapeError, match="K_crop"):
        flow_target(depth, K.expand(2, 3, 3), T, T)
    with pytest.raises(ShapeError, match="depth_obs_crop"):
        flow_target(depth, K, T, T, depth_obs_crop=depth[..., :5])
    with pytest.raises(ValueError, match="occlusion_tol"):
        flow_target(depth, K, T, T, occlusion_tol=-1.0)
    with pytest.raises(ValueError, match="depth_rend_crop"):
        flow_target(depth * float("nan"), K, T, T)
