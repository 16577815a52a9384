"""Tests of deepim_warp.geometry: SE(3) helpers, rotation conversions and the DeepIM pose update."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from deepim_warp.checks import ShapeError
from deepim_warp.geometry import (
    angular_distance,
    delta_to_pose,
    euler_to_rotation_matrix,
    invert_pose,
    make_pose,
    pose_to_delta,
    project_points,
    quaternion_to_rotation_matrix,
    rotation_matrix_to_euler,
    rotation_matrix_to_quaternion,
    transform_points,
)

MODES = ["disentangled", "camera", "model"]


def random_rotations(n: int, gen: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    q = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    return torch.from_numpy(Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy()).as_matrix()).to(dtype)


def random_poses(n: int, gen: torch.Generator, dtype=torch.float64, device="cpu") -> torch.Tensor:
    R = random_rotations(n, gen)
    t = torch.empty(n, 3, dtype=torch.float64)
    t[:, :2] = torch.rand(n, 2, generator=gen, dtype=torch.float64) * 0.4 - 0.2
    t[:, 2] = torch.rand(n, generator=gen, dtype=torch.float64) + 0.5
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T[:, :3, :3], T[:, :3, 3] = R, t
    return T.to(dtype=dtype, device=device)


def rot_z(angle: float, dtype=torch.float64) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)


K_TEST = torch.tensor([[500.0, 0.0, 320.0], [0.0, 400.0, 240.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


# --------------------------------------------------------------------------------------------------------------
# poses and points


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_make_invert_transform_roundtrip(device, gen, dtype):
    T = random_poses(6, gen, dtype, device)
    rebuilt = make_pose(T[:, :3, :3], T[:, :3, 3])
    assert rebuilt.shape == (6, 4, 4) and rebuilt.dtype == dtype and rebuilt.device.type == device.type
    assert torch.equal(rebuilt, T)
    eye = torch.eye(4, dtype=dtype, device=device).expand(6, 4, 4)
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(invert_pose(T) @ T, eye, atol=tol, rtol=0)
    torch.testing.assert_close(invert_pose(T), torch.linalg.inv(T), atol=tol, rtol=0)
    X = torch.rand(6, 20, 3, generator=gen, dtype=torch.float64).to(dtype=dtype, device=device)
    Y = transform_points(T, X)
    torch.testing.assert_close(transform_points(invert_pose(T), Y), X, atol=tol * 10, rtol=0)
    # against homogeneous coordinates
    Xh = torch.cat([X, torch.ones_like(X[..., :1])], -1)
    torch.testing.assert_close(Y, (Xh @ T.transpose(-1, -2))[..., :3], atol=tol, rtol=0)


def test_transform_points_broadcasts(gen):
    T = random_poses(3, gen)
    X = torch.rand(3, 5, 3, generator=gen, dtype=torch.float64)
    assert transform_points(T[0], X).shape == (3, 5, 3)
    assert transform_points(T, X[0]).shape == (3, 5, 3)
    torch.testing.assert_close(transform_points(T, X[0])[1], transform_points(T[1], X[0]))
    T4 = T.reshape(3, 1, 4, 4).expand(3, 2, 4, 4)
    assert transform_points(T4, X[:, None].expand(3, 2, 5, 3)).shape == (3, 2, 5, 3)
    with pytest.raises(ShapeError, match="^T, X:"):
        transform_points(T, torch.zeros(2, 5, 3, dtype=torch.float64))


def test_make_pose_broadcasts_translation():
    T = make_pose(torch.eye(3, dtype=torch.float64), torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
                                                                  dtype=torch.float64))
    assert T.shape == (2, 4, 4)
    assert T[1, :3, 3].tolist() == [4.0, 5.0, 6.0]
    assert T[0, 3].tolist() == [0.0, 0.0, 0.0, 1.0]


def test_project_points_by_hand(device):
    X = torch.tensor([[[0.1, -0.2, 2.0], [0.0, 0.0, 1.0]]], dtype=torch.float64, device=device)
    uv = project_points(X, K_TEST.to(device))
    # u = 500 * 0.1/2 + 320 = 345, v = 400 * (-0.2/2) + 240 = 200; the optical axis hits (cx, cy).
    expected = torch.tensor([[[345.0, 200.0], [320.0, 240.0]]], dtype=torch.float64, device=device)
    torch.testing.assert_close(uv, expected)


# --------------------------------------------------------------------------------------------------------------
# rotations vs scipy (independent implementation; scipy quaternions are (x, y, z, w))


def test_quaternion_conversions_match_scipy(gen):
    rots = Rotation.from_matrix(random_rotations(200, gen).numpy())
    # add half turns and near-half turns, where the trace <= 0 branches of the conversion are taken
    extra = Rotation.from_rotvec(np.array([[math.pi, 0, 0], [0, math.pi, 0], [0, 0, math.pi],
                                           [0, 0, math.pi - 1e-3], [2.0, -1.0, 0.5], [0.0, 1e-9, 0.0]]))
    rots = Rotation.concatenate([rots, extra])
    R = torch.from_numpy(rots.as_matrix())
    q = rotation_matrix_to_quaternion(R)
    q_scipy = torch.from_numpy(rots.as_quat()[:, [3, 0, 1, 2]])
    q_scipy = torch.where(q_scipy[:, :1] < 0, -q_scipy, q_scipy)
    assert bool((q[:, 0] >= 0).all())
    # q and -q are one rotation; at w = 0 either sign is canonical, so compare up to sign
    err = torch.minimum((q - q_scipy).abs().amax(-1), (q + q_scipy).abs().amax(-1))
    assert err.max() < 1e-10
    torch.testing.assert_close(quaternion_to_rotation_matrix(q_scipy), R, atol=1e-12, rtol=0)
    # an unnormalised quaternion gives the same rotation
    torch.testing.assert_close(quaternion_to_rotation_matrix(3.0 * q_scipy), R, atol=1e-12, rtol=0)


def test_quaternion_to_matrix_matches_kornia_in_float32_with_gradients(gen):
    from kornia.geometry.conversions import quaternion_to_rotation_matrix as kornia_q2r

    q = torch.randn(3, 50, 4, generator=gen)  # leading batch dims, unnormalised
    ref = kornia_q2r(q / q.norm(dim=-1, keepdim=True))
    torch.testing.assert_close(quaternion_to_rotation_matrix(q), ref, atol=2e-6, rtol=0)
    q64 = torch.randn(6, 4, generator=gen, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(quaternion_to_rotation_matrix, (q64,))


def test_euler_matches_scipy_and_round_trips(gen):
    angles = (torch.rand(100, 3, generator=gen, dtype=torch.float64) * 2 - 1) * torch.tensor(
        [math.pi, math.pi / 2, math.pi], dtype=torch.float64)
    R = euler_to_rotation_matrix(angles)
    R_scipy = torch.from_numpy(Rotation.from_euler("xyz", angles.numpy()).as_matrix())
    torch.testing.assert_close(R, R_scipy, atol=1e-12, rtol=0)
    torch.testing.assert_close(rotation_matrix_to_euler(R), angles, atol=1e-9, rtol=0)
    # gimbal lock: a_y = pi/2, only a_x - a_z is defined; the returned angles must rebuild the matrix
    locked = euler_to_rotation_matrix(torch.tensor([0.3, math.pi / 2, -0.4], dtype=torch.float64))
    back = rotation_matrix_to_euler(locked)
    assert back[2] == 0.0
    torch.testing.assert_close(euler_to_rotation_matrix(back), locked, atol=1e-12, rtol=0)


def test_angular_distance_matches_scipy_and_is_precise_at_ends(gen):
    R1, R2 = random_rotations(50, gen), random_rotations(50, gen)
    expected = (Rotation.from_matrix(R1.numpy()).inv() * Rotation.from_matrix(R2.numpy())).magnitude()
    torch.testing.assert_close(angular_distance(R1, R2), torch.from_numpy(expected), atol=1e-10, rtol=0)
    eye = torch.eye(3, dtype=torch.float64)
    # acos((tr - 1) / 2) would be off by several percent at 1e-7 rad and by ~1e-8 rad near pi
    small = angular_distance(eye, rot_z(1e-7))
    assert abs(small.item() - 1e-7) < 1e-15
    near_pi = angular_distance(eye, rot_z(math.pi - 1e-6))
    assert abs(near_pi.item() - (math.pi - 1e-6)) < 1e-12
    assert angular_distance(eye, rot_z(math.pi)).item() == pytest.approx(math.pi, abs=1e-12)
    # the gradient is finite at R1 = R2
    R = random_rotations(1, gen)[0].requires_grad_(True)
    angular_distance(R, R.detach()).backward()
    assert bool(torch.isfinite(R.grad).all())


# --------------------------------------------------------------------------------------------------------------
# the pose update


@pytest.mark.parametrize("mode", MODES)
def test_delta_round_trip_float64(gen, mode):
    T_src, T_tgt = random_poses(64, gen), random_poses(64, gen)
    quat, trans = pose_to_delta(T_src, T_tgt, mode)
    assert quat.shape == (64, 4) and trans.shape == (64, 3)
    torch.testing.assert_close(quat.norm(dim=-1), torch.ones(64, dtype=torch.float64))
    torch.testing.assert_close(delta_to_pose(T_src, quat, trans, mode), T_tgt, atol=1e-6, rtol=0)
    # the network's quaternion need not be unit: it is normalised
    torch.testing.assert_close(delta_to_pose(T_src, 2.5 * quat, trans, mode), T_tgt, atol=1e-6, rtol=0)


@pytest.mark.parametrize("mode", MODES)
def test_delta_round_trip_float32(device, gen, mode):
    T_src = random_poses(16, gen, torch.float32, device)
    T_tgt = random_poses(16, gen, torch.float32, device)
    quat, trans = pose_to_delta(T_src, T_tgt, mode)
    assert quat.dtype == torch.float32 and quat.device.type == device.type
    torch.testing.assert_close(delta_to_pose(T_src, quat, trans, mode), T_tgt, atol=1e-4, rtol=0)


@pytest.mark.parametrize("mode", MODES)
def test_identity_gives_zero_targets(gen, mode):
    T = random_poses(8, gen)
    quat, trans = pose_to_delta(T, T, mode)
    torch.testing.assert_close(quat, torch.tensor([1.0, 0, 0, 0], dtype=torch.float64).expand(8, 4),
                               atol=1e-7, rtol=0)
    torch.testing.assert_close(trans, torch.zeros(8, 3, dtype=torch.float64), atol=1e-12, rtol=0)


def test_disentangled_targets_by_hand():
    T_src = make_pose(torch.eye(3, dtype=torch.float64), torch.tensor([0.1, -0.05, 1.0], dtype=torch.float64))
    T_tgt = make_pose(rot_z(0.2), torch.tensor([0.3, 0.2, 2.0], dtype=torch.float64))
    quat, trans = pose_to_delta(T_src, T_tgt, "disentangled")
    # v_x = 0.3/2 - 0.1/1, v_y = 0.2/2 + 0.05/1, v_z = log(1/2)
    torch.testing.assert_close(trans, torch.tensor([0.05, 0.15, math.log(0.5)], dtype=torch.float64))
    torch.testing.assert_close(quat, torch.tensor([math.cos(0.1), 0, 0, math.sin(0.1)], dtype=torch.float64))


def test_camera_and_model_formulas():
    R_src = euler_to_rotation_matrix(torch.tensor([0.3, -0.2, 0.7], dtype=torch.float64))
    t_src = torch.tensor([0.1, -0.05, 0.8], dtype=torch.float64)
    T_src = make_pose(R_src, t_src)
    R_d = euler_to_rotation_matrix(torch.tensor([0.0, 0.4, -0.1], dtype=torch.float64))
    quat = rotation_matrix_to_quaternion(R_d)
    t_d = torch.tensor([0.01, 0.02, -0.03], dtype=torch.float64)
    cam = delta_to_pose(T_src, quat, t_d, "camera")  # paper eq. 2
    torch.testing.assert_close(cam[:3, :3], R_d @ R_src)
    torch.testing.assert_close(cam[:3, 3], R_d @ t_src + t_d)
    model = delta_to_pose(T_src, quat, t_d, "model")
    torch.testing.assert_close(model[:3, :3], R_src @ R_d)
    torch.testing.assert_close(model[:3, 3], t_src + t_d)
    dis = delta_to_pose(T_src, quat, torch.zeros(3, dtype=torch.float64), "disentangled")
    torch.testing.assert_close(dis[:3, :3], R_d @ R_src)
    torch.testing.assert_close(dis[:3, 3], t_src)


def test_in_plane_rotation_keeps_centre_only_in_disentangled_mode():
    """Paper Fig. 3: a rotation about the camera z axis turns the object in place in the disentangled
    representation, but about the image centre (moving the object) in camera coordinates."""
    T_src = make_pose(euler_to_rotation_matrix(torch.tensor([0.5, 0.1, -0.3], dtype=torch.float64)),
                      torch.tensor([0.12, -0.08, 0.9], dtype=torch.float64))
    quat = rotation_matrix_to_quaternion(rot_z(math.pi / 2))
    zero = torch.zeros(3, dtype=torch.float64)
    centre = project_points(T_src[None, :3, 3], K_TEST)
    dis = delta_to_pose(T_src, quat, zero, "disentangled")
    cam = delta_to_pose(T_src, quat, zero, "camera")
    torch.testing.assert_close(project_points(dis[None, :3, 3], K_TEST), centre, atol=1e-9, rtol=0)
    moved = (project_points(cam[None, :3, 3], K_TEST) - centre).norm()
    assert moved > 50.0  # pixels: the centre swings a quarter turn about the principal point
    # same object rotation in both, and the model points turn about the object centre
    torch.testing.assert_close(dis[:3, :3], cam[:3, :3])
    X = torch.tensor([[0.05, 0.0, 0.0], [0.0, 0.03, 0.01]], dtype=torch.float64)
    rel_before = transform_points(T_src, X) - T_src[:3, 3]
    rel_after = transform_points(dis, X) - dis[:3, 3]
    torch.testing.assert_close(rel_after, rel_before @ rot_z(math.pi / 2).T)


def test_same_delta_same_image_shift_at_any_depth():
    """Paper Fig. 4: (v_x, v_y) is an image-space shift, the same for near and far objects; v_z a scale."""
    K = K_TEST
    quat = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    trans = torch.tensor([0.02, -0.03, 0.2], dtype=torch.float64)
    shifts, scales = [], []
    for t in ([0.05, 0.02, 0.5], [-0.2, 0.1, 1.5]):
        T_src = make_pose(torch.eye(3, dtype=torch.float64), torch.tensor(t, dtype=torch.float64))
        T_tgt = delta_to_pose(T_src, quat, trans, "disentangled")
        before = project_points(T_src[None, :3, 3], K)[0]
        after = project_points(T_tgt[None, :3, 3], K)[0]
        shifts.append(after - before)
        scales.append(T_src[2, 3] / T_tgt[2, 3])
    torch.testing.assert_close(shifts[0], shifts[1])
    torch.testing.assert_close(shifts[0], torch.tensor([500 * 0.02, 400 * -0.03], dtype=torch.float64))
    torch.testing.assert_close(scales[0], torch.tensor(math.exp(0.2), dtype=torch.float64))
    torch.testing.assert_close(scales[1], torch.tensor(math.exp(0.2), dtype=torch.float64))
    # a metric shift in camera coordinates moves the far object less in the image
    cam = [delta_to_pose(make_pose(torch.eye(3, dtype=torch.float64), torch.tensor(t, dtype=torch.float64)),
                         quat, torch.tensor([0.02, 0.0, 0.0], dtype=torch.float64), "camera")
           for t in ([0.0, 0.0, 0.5], [0.0, 0.0, 1.5])]
    du = [project_points(c[None, :3, 3], K)[0, 0] - 320.0 for c in cam]
    assert du[0] > 2.9 * du[1]


def test_delta_to_pose_broadcasts_one_pose_over_a_batch(gen):
    T_src = random_poses(1, gen)[0]
    quat = torch.randn(5, 4, generator=gen, dtype=torch.float64)
    trans = torch.randn(5, 3, generator=gen, dtype=torch.float64) * 0.01
    out = delta_to_pose(T_src, quat, trans)
    assert out.shape == (5, 4, 4)
    torch.testing.assert_close(out[3], delta_to_pose(T_src, quat[3], trans[3]))


@pytest.mark.parametrize("mode", MODES)
def test_delta_to_pose_gradcheck(gen, mode):
    T_src = random_poses(3, gen)
    quat = torch.randn(3, 4, generator=gen, dtype=torch.float64).requires_grad_(True)
    trans = (torch.randn(3, 3, generator=gen, dtype=torch.float64) * 0.05).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda q, t: delta_to_pose(T_src, q, t, mode), (quat, trans))


# --------------------------------------------------------------------------------------------------------------
# bad input


def test_bad_inputs_name_the_argument(gen):
    T = random_poses(2, gen)
    q = torch.tensor([[1.0, 0, 0, 0]] * 2, dtype=torch.float64)
    t = torch.zeros(2, 3, dtype=torch.float64)
    with pytest.raises(ShapeError, match="^T_src:"):
        pose_to_delta(T[:, :3], T)
    with pytest.raises(ShapeError, match="^T_tgt:"):
        pose_to_delta(T, T[:, :, :3])
    bad = T.clone()
    bad[1, 0, 3] = float("nan")
    with pytest.raises(ValueError, match="^T_tgt: expected finite"):
        pose_to_delta(T, bad)
    scaled = T.clone()
    scaled[:, :3, :3] *= 1.1
    with pytest.raises(ValueError, match=r"^T_src: expected rotation matrices .*R R\^T - I\| = 0\.21"):
        delta_to_pose(scaled, q, t)
    mirrored = T.clone()
    mirrored[:, :3, 0] *= -1
    with pytest.raises(ValueError, match="^T_src: expected rotation"):
        pose_to_delta(mirrored, T)
    last = T.clone()
    last[0, 3, 0] = 0.5
    with pytest.raises(ValueError, match="^T: expected the last row"):
        invert_pose(last)
    behind = T.clone()
    behind[:, 2, 3] = -1.0
    with pytest.raises(ValueError, match="^T_src: the disentangled mode needs"):
        delta_to_pose(behind, q, t, "disentangled")
    delta_to_pose(behind, q, t, "camera")  # fine in camera coordinates
    with pytest.raises(ValueError, match="^mode:"):
        pose_to_delta(T, T, "naive")
    with pytest.raises(ShapeError, match="^quat:"):
        delta_to_pose(T, q[:, :3], t)
    with pytest.raises(ShapeError, match="^trans:"):
        delta_to_pose(T, q, t[:, :2])
    with pytest.raises(ValueError, match="^quat: expected a non-zero"):
        delta_to_pose(T, torch.zeros_like(q), t)
    with pytest.raises(TypeError, match="^trans: expected dtype torch.float64"):
        delta_to_pose(T, q, t.float())
    with pytest.raises(TypeError, match="^R:"):
        make_pose(torch.eye(3, dtype=torch.int64), torch.zeros(3))
    with pytest.raises(ShapeError, match="^R:"):
        rotation_matrix_to_quaternion(torch.eye(4))
    with pytest.raises(ValueError, match="^R2: expected rotation"):
        angular_distance(torch.eye(3), 2 * torch.eye(3))
    with pytest.raises(ShapeError, match="^X:"):
        transform_points(T, torch.zeros(2, 5, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="^K:"):
        project_points(torch.ones(1, 3, dtype=torch.float64), -K_TEST)
    with pytest.raises(ShapeError, match="^angles:"):
        euler_to_rotation_matrix(torch.zeros(2))


def test_sanitize_delta_replaces_unusable_updates_by_no_change():
    from deepim_warp.geometry import sanitize_delta

    quat = torch.tensor([[0.9, 0.1, 0.0, 0.0], [float("nan"), 0, 0, 1], [0.0, 0.0, 0.0, 0.0], [1.0, 0, 0, 0]])
    trans = torch.tensor([[0.1, 0.0, 0.0], [0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, float("inf"), 0.0]])
    q, t, ok = sanitize_delta(quat, trans)
    assert ok.tolist() == [True, False, False, False]
    assert torch.equal(q[0], quat[0]) and torch.equal(t[0], trans[0])
    assert torch.equal(q[1:], torch.tensor([[1.0, 0, 0, 0]]).expand(3, 4)) and torch.equal(t[1:], torch.zeros(3, 3))


def test_sanitize_delta_bad_shapes_name_the_argument():
    from deepim_warp.geometry import sanitize_delta

    with pytest.raises(ShapeError, match="^quat:"):
        sanitize_delta(torch.tensor([1.0, 0.0, 0.0, 0.0]), torch.zeros(1, 3))
    with pytest.raises(ShapeError, match="^trans:"):
        sanitize_delta(torch.tensor([[1.0, 0.0, 0.0, 0.0]]), torch.zeros(3))
    with pytest.raises(ShapeError, match="^trans:"):
        sanitize_delta(torch.tensor([[1.0, 0.0, 0.0, 0.0]] * 2), torch.zeros(3, 3))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("scale", [1e-6, 1.0, 1e20, 1e30])
def test_quaternion_of_any_finite_norm_matches_scipy(gen, dtype, scale):
    # The float32 squared norm of a quaternion above ~1.8e19 overflows: its matrix came out as the identity
    # (2 / inf = 0) whatever the rotation. scipy (float64, unit quaternion) is the reference.
    q = torch.randn(64, 4, generator=gen, dtype=torch.float64)
    want = torch.from_numpy(Rotation.from_quat(q[:, [1, 2, 3, 0]].numpy()).as_matrix())
    qs = (q * scale).to(dtype)
    atol = 1e-12 if dtype == torch.float64 else 1e-5
    torch.testing.assert_close(quaternion_to_rotation_matrix(qs).double(), want, rtol=0, atol=atol)
    T = torch.eye(4, dtype=dtype)
    T[2, 3] = 1.0
    got = delta_to_pose(T, qs, torch.zeros(64, 3, dtype=dtype))
    torch.testing.assert_close(got[:, :3, :3].double(), want, rtol=0, atol=atol)


def test_broadcast_leading_agrees_with_torch(gen):
    # The hand-written broadcasting rule (no torch._refs import) against torch.broadcast_shapes, on random
    # shapes of 0 to 3 dimensions with sizes 0, 1, 2 and 3, matching and not.
    from deepim_warp.geometry import _broadcast_leading

    sizes = torch.tensor([0, 1, 2, 3])
    for _ in range(300):
        shapes = {}
        for name in ("a", "b", "c")[: int(torch.randint(1, 4, (1,), generator=gen))]:
            nd = int(torch.randint(0, 4, (1,), generator=gen))
            shapes[name] = tuple(int(v) for v in sizes[torch.randint(0, 4, (nd,), generator=gen)])
        try:
            want = torch.broadcast_shapes(*shapes.values())
        except RuntimeError:
            with pytest.raises(ShapeError, match="leading \\(batch\\) dimensions do not broadcast"):
                _broadcast_leading(shapes)
        else:
            got = _broadcast_leading(shapes)
            assert isinstance(got, torch.Size) and got == want, shapes
