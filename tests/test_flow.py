"""Tests of deepim_warp.flow.flow_target: analytic cases first, then rendered pairs."""

from __future__ import annotations

import math

import numpy as np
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


def test_non_rigid_poses_are_rejected(device):
    """T_rend is inverted as a rigid transform; a scaled rotation gave a silently wrong flow (a general inverse
    of the same matrices gives another)."""
    Z = 1.0
    depth = torch.full((1, 1, h, w), Z, dtype=torch.float64, device=device)
    T_obs = _T(t=(0.02, 0.0, Z), device=device)
    T_rend = _T(R=torch.eye(3, dtype=torch.float64) * 1.2, t=(0.0, 0.0, Z), device=device)
    # float64 reference with a general inverse at the pixel on the principal ray's row and column (19, 14)
    T_rel = (T_obs @ torch.linalg.inv(T_rend))[0].cpu().numpy()
    K = _K(1, "cpu")[0].numpy()
    X = Z * np.linalg.solve(K, [19.0, 14.0, 1.0])
    p = K @ (T_rel[:3, :3] @ X + T_rel[:3, 3])
    assert abs(p[0] / p[2] - 19.0 - 1.0) > 0.05  # not the rigid result (1 px), so a flow would be meaningless
    with pytest.raises(ValueError, match="T_rend"):
        flow_target(depth, _K(1, device), T_rend, T_obs)
    bad_row = T_obs.clone()
    bad_row[:, 3, 2] = 0.5
    with pytest.raises(ValueError, match="T_obs"):
        flow_target(depth, _K(1, device), _T(t=(0.0, 0.0, Z), device=device), bad_row)


def _coloured_box():
    """A subdivided box whose vertex colours vary smoothly with position (an appearance that pins points)."""
    import trimesh

    from deepim_warp.mesh import load_mesh

    tm = trimesh.creation.box(extents=(0.1, 0.07, 0.05))
    for _ in range(3):
        tm = tm.subdivide()
    p = tm.vertices
    col = np.stack([0.5 + 0.4 * np.sin(40 * p[:, 0] + 1), 0.5 + 0.4 * np.sin(50 * p[:, 1] - 0.5),
                    0.5 + 0.4 * np.cos(60 * p[:, 2] + 30 * p[:, 0])], 1)
    tm.visual.vertex_colors = np.concatenate([(col * 255).round(), np.full((len(p), 1), 255)], 1).astype(np.uint8)
    return load_mesh(tm, units="m", n_points=100)


def test_flow_warps_the_rendered_crop_onto_the_observed_crop(device):
    """Full pipeline: render at T_rend and T_obs, zoom both with one box, take the target flow; sampling the
    observed crop at p + flow(p) gives back the rendered crop (unlit vertex colours) on visible points."""
    from deepim_warp.render import render
    from deepim_warp.zoom import zoom, zoom_box

    mesh = _coloured_box()
    K = torch.tensor([[250.0, 0.0, 79.5], [0.0, 250.0, 59.5], [0.0, 0.0, 1.0]], dtype=torch.float64, device=device)
    a = 0.5
    T_rend = _T(R=torch.tensor(_rot_y(a)) @ torch.tensor(_rot_z(0.4)), t=(0.01, -0.01, 0.6), device=device)
    d = torch.eye(4, dtype=torch.float64, device=device)
    d[:3, :3] = torch.tensor(_rot_y(0.06), dtype=torch.float64) @ torch.tensor(_rot_z(-0.05), dtype=torch.float64)
    T_obs = T_rend.clone()
    T_obs[:, :3, :3] = d[:3, :3] @ T_rend[:, :3, :3]  # rotation about the object centre
    T_obs[:, :3, 3] += torch.tensor([0.008, 0.004, 0.02], dtype=torch.float64, device=device)
    T_both = torch.cat([T_rend, T_obs])
    full = render(mesh, T_both, K, (120, 160), shading=False)
    box = zoom_box(full.mask[:1], T_rend, K, mask_obs=full.mask[1:], aspect=4 / 3)
    box2 = box.expand(2, 4)
    h2, w2 = 96, 128
    crops = zoom({"rgb": full.rgb, "depth": full.depth, "mask": full.mask}, box2, K, out_size=(h2, w2))
    K_crop = crops.K_crop[:1]
    flow, valid = flow_target(crops["depth"][:1], K_crop, T_rend, T_obs, depth_obs_crop=crops["depth"][1:])
    assert valid.sum() > 1500 and flow.abs().max() > 3  # a real displacement, several pixels

    u, v = _pixels_of(h2, w2, device)
    x2, y2 = u + flow[0, 0], v + flow[0, 1]
    grid = torch.stack([(2 * x2 + 1) / w2 - 1, (2 * y2 + 1) / h2 - 1], -1)[None]
    warped = torch.nn.functional.grid_sample(crops["rgb"][1:], grid, align_corners=False)
    obs_inside = torch.nn.functional.grid_sample(crops["mask"][1:], grid, align_corners=False)[0, 0] > 0.999
    keep = valid[0, 0] & obs_inside & (crops["mask"][0, 0] > 0.999)
    assert keep.sum() > 1000
    err = (warped[0] - crops["rgb"][0]).abs().amax(0)[keep]
    unwarped = (crops["rgb"][1] - crops["rgb"][0]).abs().amax(0)[keep]
    # Within interpolation error (the colour changes by ~0.05 per crop pixel): a pixel of flow error would show.
    assert err.mean() < 0.004 and torch.quantile(err, 0.95) < 0.015, (err.mean(), torch.quantile(err, 0.95))
    assert unwarped.mean() > 5 * err.mean()
    # The observed depth at p + flow is the moved point's depth, and the rendered-side tri ids match.
    z_obs = torch.nn.functional.grid_sample(crops["depth"][1:], grid, mode="nearest", align_corners=False)[0, 0]
    rays = torch.stack([u, v, torch.ones_like(u)], -1) @ torch.linalg.inv(K_crop[0]).T
    X = rays * crops["depth"][0, 0][..., None]
    R_rel = T_obs[0, :3, :3] @ T_rend[0, :3, :3].T
    z_moved = (X @ R_rel.T + (T_obs[0, :3, 3] - R_rel @ T_rend[0, :3, 3]))[..., 2]
    assert (z_obs - z_moved)[keep].abs().median() < 1e-3


def _pixels_of(h_, w_, device):
    v, u = torch.meshgrid(
        torch.arange(h_, dtype=torch.float64, device=device),
        torch.arange(w_, dtype=torch.float64, device=device),
        indexing="ij",
    )
    return u, v


def test_the_kernel_matches_the_torch_path_in_float64(device, gen):
    """The float32 kernel (CUDA's path; run here on the device under test) against the torch operations in
    float64 on a tilted, rotated surface with an occluder in the observed depth."""
    from deepim_warp.flow import _flow_kernel, _rigid_inverse

    B = 3
    u, v = _pixels("cpu")
    depth = (1.0 + 0.004 * u + 0.002 * v).expand(B, 1, h, w).clone()
    depth[:, :, :4] = 0.0  # background rows
    depth[1, :, :, 30:] = 0.0
    obs = depth.clone() + 0.005 * torch.rand(B, 1, h, w, generator=gen, dtype=torch.float64)
    obs[2, :, 10:20, 10:20] = 0.6  # an occluder in front
    obs[0, :, 20:, :] = 0.0  # no observed depth there
    K = _K(B, "cpu")
    T_rend = _T(t=(0.0, 0.0, 1.0)).repeat(B, 1, 1)
    T_obs = torch.cat([_T(_rot_z(0.05), (0.01, -0.02, 1.03)), _T(_rot_y(-0.08), (0.0, 0.01, 0.97)),
                       _T(_rot_z(-0.1), (-0.02, 0.0, 1.0))])
    ref_flow, ref_valid = flow_target(depth, K, T_rend, T_obs, depth_obs_crop=obs)
    T_rel = (T_obs @ _rigid_inverse(T_rend)).float()
    flow, valid = _flow_kernel(depth[:, 0].float().to(device), K.float().to(device), T_rel.to(device),
                               obs.float().to(device), 0.01)
    assert flow.dtype == torch.float32 and valid.dtype == torch.bool and valid.shape == (B, 1, h, w)
    flow, valid = flow.cpu(), valid.cpu()
    mismatch = (valid != ref_valid).float().mean().item()
    assert mismatch < 2e-3  # float32 rounding may move a pixel across a border or the occlusion test
    assert ref_valid.float().mean() > 0.3 and (~ref_valid & (depth > 0)).any()  # both outcomes occur
    both = valid & ref_valid
    torch.testing.assert_close(flow[both.expand(-1, 2, -1, -1)], ref_flow.float()[both.expand(-1, 2, -1, -1)],
                               rtol=0, atol=1e-3)
    assert torch.equal(flow[~valid.expand(-1, 2, -1, -1)], torch.zeros_like(flow[~valid.expand(-1, 2, -1, -1)]))


def test_float32_on_cuda_takes_the_kernel_and_agrees_with_the_cpu(cuda_device):
    u, _ = _pixels("cpu")
    depth = (1.0 + 0.003 * u).expand(2, 1, h, w).float().contiguous()
    T_obs = torch.cat([_T(_rot_z(0.04), (0.01, 0.0, 1.02)), _T(_rot_y(0.05), (0.0, -0.01, 1.0))]).float()
    args = (depth, _K(2, "cpu", torch.float32), _T(t=(0.0, 0.0, 1.0), dtype=torch.float32).repeat(2, 1, 1), T_obs)
    cpu_flow, cpu_valid = flow_target(*args, depth_obs_crop=depth)
    gpu_flow, gpu_valid = flow_target(*(a.to(cuda_device) for a in args), depth_obs_crop=depth.to(cuda_device))
    assert (gpu_valid.cpu() != cpu_valid).float().mean() < 2e-3
    both = (gpu_valid.cpu() & cpu_valid).expand(-1, 2, -1, -1)
    torch.testing.assert_close(gpu_flow.cpu()[both], cpu_flow[both], rtol=0, atol=1e-3)
