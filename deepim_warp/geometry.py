"""SE(3) geometry on batched tensors: poses, points, cameras, rotations and the DeepIM pose update.

Conventions (see DESIGN.md): metres and radians; ``T_co`` maps object coordinates to camera coordinates,
``(..., 4, 4)`` with rotation ``R = T[..., :3, :3]`` and translation ``t = T[..., :3, 3]``; OpenCV camera
(x right, y down, z forward); pixel centres at integer coordinates; quaternions ``(w, x, y, z)`` as kornia.
Every function accepts any leading batch shape (broadcast where two arguments carry one) and works in float32
and float64; the output dtype and device follow the inputs.

The relative transformation the network predicts (paper section 3.3) is encoded by :func:`pose_to_delta`
and applied by :func:`delta_to_pose`, each with three variants selected by name (:data:`DeltaMode`):

``"disentangled"`` (the paper's choice)
    Rotation about the object centre with axes parallel to the camera's: ``R_tgt = R_d R_src``, and the
    object centre does not move under a rotation. Translation in image space with focal lengths fixed to 1:
    ``v_x = x_tgt/z_tgt - x_src/z_src``, ``v_y = y_tgt/z_tgt - y_src/z_src``, ``v_z = log(z_src/z_tgt)``.
    Decoding: ``z_tgt = z_src / exp(v_z)``, ``x_tgt = (v_x + x_src/z_src) z_tgt``,
    ``y_tgt = (v_y + y_src/z_src) z_tgt``. Needs ``z > 0`` (object in front of the camera).
``"camera"`` (paper eq. 2, the naive baseline)
    A rigid motion applied in the camera frame, about the camera centre: ``R_tgt = R_d R_src``,
    ``t_tgt = R_d t_src + t_d``; ``t_d`` in metres, camera axes. A rotation alone also moves the object.
``"model"`` (the ablation with rotation axes of the object model)
    ``R_tgt = R_src R_d``: ``R_d`` is expressed in the object's own frame (its axes are the model's axes,
    so the same ``R_d`` turns differently shaped objects about different image axes, paper Fig. 3c).
    The rotation is about the object origin, and the translation is the plain metric difference in the
    camera frame, ``t_tgt = t_src + t_d`` (metres). This choice changes only the rotation frame with
    respect to the disentangled mode (a rotation leaves the object centre in place in both), so the
    ablation isolates what the paper's Fig. 3 discusses: which axes the rotation is expressed in.
"""

from __future__ import annotations

import itertools
from typing import Literal, get_args

import torch
from kornia.geometry import conversions as _kconv

from deepim_warp.checks import (
    ShapeError,
    check_finite,
    check_float,
    check_intrinsics,
    check_rotation,
    check_same_device,
    check_shape,
    checking_values,
    finite,
)

__all__ = [
    "DeltaMode",
    "angular_distance",
    "check_pose",
    "delta_to_pose",
    "euler_to_rotation_matrix",
    "invert_pose",
    "make_pose",
    "pose_to_delta",
    "project_points",
    "quaternion_to_rotation_matrix",
    "rotation_matrix_to_euler",
    "rotation_matrix_to_quaternion",
    "sanitize_delta",
    "transform_points",
]

DeltaMode = Literal["disentangled", "camera", "model"]
"""Name of a relative-pose parameterisation: ``"disentangled"`` (paper section 3.3), ``"camera"`` or
``"model"``; see the module docstring for the exact formulas."""

_DELTA_MODES: tuple[str, ...] = get_args(DeltaMode)


# --------------------------------------------------------------------------------------------------------------
# checks


def _check_real(x: torch.Tensor, name: str) -> None:
    """float32 or float64 only: the rotation checks need a determinant, which half precision lacks."""
    check_float(x, name)
    if x.dtype not in (torch.float32, torch.float64):
        raise TypeError(f"{name}: expected a float32 or float64 tensor, got {x.dtype}")


def _check_same_dtype(tensors: dict[str, torch.Tensor]) -> None:
    items = list(tensors.items())
    first_name, first = items[0]
    for n, t in items[1:]:
        if t.dtype != first.dtype:
            raise TypeError(f"{n}: expected dtype {first.dtype} (the dtype of {first_name}), got {t.dtype}")


def _broadcast_leading(shapes: dict[str, tuple[int, ...]]) -> torch.Size:
    """Broadcast the leading (batch) shapes of several arguments, naming them when they do not match.

    The rule by hand: ``torch.broadcast_shapes`` imports ``torch._refs`` and with it sympy on its first call,
    1.2 s of every command's start on the 2-core CPU."""
    out: list[int] = []
    for dims in itertools.zip_longest(*(tuple(s)[::-1] for s in shapes.values()), fillvalue=1):
        sizes = {int(d) for d in dims if d != 1}
        if len(sizes) > 1:
            listing = ", ".join(f"{n} {tuple(s)}" for n, s in shapes.items())
            raise ShapeError(f"{', '.join(shapes)}: leading (batch) dimensions do not broadcast: {listing}")
        out.append(sizes.pop() if sizes else 1)
    return torch.Size(out[::-1])


def check_pose(T: torch.Tensor, name: str, atol: float | None = None) -> None:
    """Check a rigid transform ``T (..., 4, 4)``: float32/float64, finite, a rotation block, last row 0 0 0 1.

    Args:
        T: ``(..., 4, 4)`` float32 or float64 homogeneous rigid transform (for example ``T_co``).
        name: the argument name used in the error messages.
        atol: tolerance for the rotation and last-row checks; defaults to 1e-4 (float32) / 1e-8 (float64).

    Raises:
        TypeError: not a tensor, or not float32/float64.
        ShapeError: not ``(..., 4, 4)``.
        ValueError: non-finite entries, a block ``T[..., :3, :3]`` that is not a rotation, or a last row
            other than ``(0, 0, 0, 1)``; the message names ``name`` and the offending values.
    """
    check_shape(T, ("...", 4, 4), name)
    _check_real(T, name)
    check_finite(T, name)
    if atol is None:
        atol = 1e-8 if T.dtype == torch.float64 else 1e-4
    check_rotation(T[..., :3, :3], name, atol=atol)
    if not checking_values():
        return
    last = T[..., 3, :]
    want = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=T.dtype, device=T.device)
    err = (last - want).abs()
    if err.numel() and bool((err > atol).any()):
        first = tuple(int(i) for i in (err > atol).any(dim=-1).nonzero()[0])
        raise ValueError(f"{name}: expected the last row to be (0, 0, 0, 1), got {last[first].tolist()} "
                         f"at batch index {first}")


def _check_points(X: torch.Tensor, name: str) -> None:
    check_shape(X, ("...", "N", 3), name)
    _check_real(X, name)
    check_finite(X, name)


# --------------------------------------------------------------------------------------------------------------
# poses and points


def make_pose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Assemble homogeneous rigid transforms from rotations and translations.

    Args:
        R: ``(..., 3, 3)`` float32/float64 rotation matrices (checked: R R^T = I, det R = 1).
        t: ``(..., 3)`` translations, same dtype, metres. Leading shapes broadcast with those of ``R``.

    Returns:
        ``(..., 4, 4)`` transforms ``[[R, t], [0, 0, 0, 1]]`` of the broadcast leading shape.

    Raises:
        ShapeError / TypeError / ValueError naming ``R`` or ``t`` for bad shapes, dtypes, non-finite values
        or a non-rotation ``R``.
    """
    check_shape(R, ("...", 3, 3), "R")
    check_shape(t, ("...", 3), "t")
    _check_real(R, "R")
    _check_real(t, "t")
    _check_same_dtype({"R": R, "t": t})
    check_same_device({"R": R, "t": t})
    check_finite(R, "R")
    check_finite(t, "t")
    check_rotation(R, "R")
    lead = _broadcast_leading({"R": R.shape[:-2], "t": t.shape[:-1]})
    return _make_pose(R.expand(*lead, 3, 3), t.expand(*lead, 3))


def _make_pose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    top = torch.cat([R, t.unsqueeze(-1)], dim=-1)
    bottom = torch.zeros(*R.shape[:-2], 1, 4, dtype=R.dtype, device=R.device)
    bottom[..., 0, 3].fill_(1.0)  # (no host-to-device copy: CUDA-graph safe)
    return torch.cat([top, bottom], dim=-2)


def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """Invert rigid transforms: ``T^-1 = [[R^T, -R^T t], [0, 0, 0, 1]]`` (exact for rotations, no solve).

    Args:
        T: ``(..., 4, 4)`` float32/float64 rigid transforms, e.g. ``T_co`` (translation in metres).

    Returns:
        ``(..., 4, 4)`` the inverse transforms, e.g. ``T_oc``.

    Raises:
        ShapeError / TypeError / ValueError naming ``T`` (see :func:`check_pose`).
    """
    check_pose(T, "T")
    return _invert_pose(T)


def _invert_pose(T: torch.Tensor) -> torch.Tensor:
    R_inv = T[..., :3, :3].transpose(-1, -2)
    t_inv = -(R_inv @ T[..., :3, 3:4]).squeeze(-1)
    return _make_pose(R_inv, t_inv)


def transform_points(T: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    """Apply transforms to point sets: ``T[..., :3, :3] @ x + T[..., :3, 3]`` for every point ``x``.

    Args:
        T: ``(..., 4, 4)`` float32/float64 homogeneous transforms, e.g. ``T_co`` (metres). Only the upper
            3x4 block is used, so any affine transform works; the last row is not checked.
        X: ``(..., N, 3)`` points in the source frame, same dtype (metres). The leading shape of ``X``
            (without ``N``) broadcasts with that of ``T``: ``(4, 4)`` with ``(B, N, 3)``, or ``(B, 4, 4)``
            with ``(N, 3)``, both work.

    Returns:
        ``(..., N, 3)`` the points in the destination frame.

    Raises:
        ShapeError / TypeError / ValueError naming ``T`` or ``X``.
    """
    check_shape(T, ("...", 4, 4), "T")
    _check_real(T, "T")
    _check_points(X, "X")
    _check_same_dtype({"T": T, "X": X})
    check_same_device({"T": T, "X": X})
    check_finite(T, "T")
    _broadcast_leading({"T": T.shape[:-2], "X": X.shape[:-2]})
    return _transform_points(T, X)


def _transform_points(T: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
    return X @ T[..., :3, :3].transpose(-1, -2) + T[..., None, :3, 3]


def project_points(X_cam: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Project camera-frame points to pixels with a pinhole camera (OpenCV convention).

    ``u = fx x/z + s y/z + cx``, ``v = fy y/z + cy``: pixel centres at integer coordinates, u to the right,
    v down. Points with ``z <= 0`` (behind or on the camera plane) give meaningless or infinite pixels; the
    function does not mask them, so that it stays differentiable and free of data-dependent branches.

    Args:
        X_cam: ``(..., N, 3)`` float32/float64 points in the camera frame (metres).
        K: ``(..., 3, 3)`` intrinsics in pixels, same dtype; last row ``(0, 0, 1)``. Its leading shape
            broadcasts with that of ``X_cam`` (without ``N``).

    Returns:
        ``(..., N, 2)`` pixel coordinates ``(u, v)``.

    Raises:
        ShapeError / TypeError / ValueError naming ``X_cam`` or ``K``.
    """
    _check_points(X_cam, "X_cam")
    check_intrinsics(K, "K")
    _check_same_dtype({"X_cam": X_cam, "K": K})
    check_same_device({"X_cam": X_cam, "K": K})
    _broadcast_leading({"X_cam": X_cam.shape[:-2], "K": K.shape[:-2]})
    return _project_points(X_cam, K)


def _project_points(X_cam: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    p = X_cam @ K.transpose(-1, -2)
    return p[..., :2] / p[..., 2:3]


# --------------------------------------------------------------------------------------------------------------
# rotations


def quaternion_to_rotation_matrix(quaternion: torch.Tensor) -> torch.Tensor:
    """Convert quaternions ``(w, x, y, z)`` to rotation matrices.

    The quaternion is normalised first (a scaled quaternion gives the same rotation); ``q`` and ``-q`` give
    the same matrix. Differentiable.

    Args:
        quaternion: ``(..., 4)`` float32/float64, ``(w, x, y, z)``, real part first; must not be zero.

    Returns:
        ``(..., 3, 3)`` rotation matrices, acting on column vectors.

    Raises:
        ShapeError / TypeError naming ``quaternion``; ValueError for non-finite values or a zero norm.
    """
    check_shape(quaternion, ("...", 4), "quaternion")
    _check_real(quaternion, "quaternion")
    check_finite(quaternion, "quaternion")
    norm = quaternion.norm(dim=-1)
    if checking_values() and norm.numel() and bool((norm < 1e-12).any()):
        raise ValueError(f"quaternion: expected a non-zero quaternion, got norm {norm.min().item():.3g}")
    return _quaternion_to_rotation_matrix(quaternion)


def _quaternion_to_rotation_matrix(q: torch.Tensor) -> torch.Tensor:
    """``(..., 4)`` ``(w, x, y, z)`` of any non-zero norm to ``(..., 3, 3)``, in a dozen tensor operations.

    ``R = (1 - 2|v|^2) I + 2 v v^T + [2 w v]_x`` for the unit quaternion ``(w, v)``, every term read off one
    outer product ``2 q q^T / |q|^2``. kornia's conversion (the tests' reference, with scipy) gives the same
    matrices in 36 operations; inside refine's loop each operation is a kernel launch.
    """
    # Scaled by the largest |component| first: in float32, |q|^2 of a quaternion above ~1.8e19 overflows, and
    # 2 / inf = 0 would turn every such rotation into the identity.
    q = q / q.abs().amax(dim=-1, keepdim=True)
    outer = q[..., :, None] * (q * (2.0 / (q * q).sum(dim=-1, keepdim=True)))[..., None, :]  # 2 q q^T / |q|^2
    eye = torch.eye(3, dtype=q.dtype, device=q.device)
    # Row i of the cross-product matrix [a]_x is e_i x a, here with a = 2 w v.
    skew = torch.linalg.cross(eye.expand(*q.shape[:-1], 3, 3), outer[..., :1, 1:], dim=-1)
    diag = 1.0 - outer.diagonal(dim1=-2, dim2=-1)[..., 1:].sum(dim=-1)  # 1 - 2 |v|^2
    return outer[..., 1:, 1:] + skew + diag[..., None, None] * eye


def rotation_matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """Convert rotation matrices to unit quaternions ``(w, x, y, z)`` with ``w >= 0``.

    kornia's conversion underneath, then the sign is fixed so that ``w >= 0`` (``q`` and ``-q`` are the
    same rotation; a canonical sign keeps network targets continuous around the identity).

    Args:
        R: ``(..., 3, 3)`` float32/float64 rotation matrices (checked).

    Returns:
        ``(..., 4)`` unit quaternions ``(w, x, y, z)``, real part first, ``w >= 0``.

    Raises:
        ShapeError / TypeError / ValueError naming ``R``, including for a non-rotation.
    """
    check_shape(R, ("...", 3, 3), "R")
    _check_real(R, "R")
    check_finite(R, "R")
    check_rotation(R, "R")
    return _rotation_matrix_to_quaternion(R)


def _rotation_matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    q = _kconv.rotation_matrix_to_quaternion(R)
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def angular_distance(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations, in radians in ``[0, pi]``.

    Computed as ``atan2(sin, cos)`` of the relative rotation ``M = R1^T R2``: ``sin = |vee(M - M^T)| / 2``,
    ``cos = (trace M - 1) / 2``. Unlike ``acos((trace - 1) / 2)`` this keeps full precision near 0 and near
    pi (no loss of digits where acos is flat), and its gradient is finite everywhere (zero at ``R1 = R2``).

    Args:
        R1: ``(..., 3, 3)`` float32/float64 rotation matrices (checked).
        R2: ``(..., 3, 3)`` rotation matrices, same dtype; leading shapes broadcast.

    Returns:
        ``(...,)`` angles in radians.

    Raises:
        ShapeError / TypeError / ValueError naming ``R1`` or ``R2``.
    """
    for name, R in (("R1", R1), ("R2", R2)):
        check_shape(R, ("...", 3, 3), name)
        _check_real(R, name)
        check_finite(R, name)
        check_rotation(R, name)
    _check_same_dtype({"R1": R1, "R2": R2})
    check_same_device({"R1": R1, "R2": R2})
    _broadcast_leading({"R1": R1.shape[:-2], "R2": R2.shape[:-2]})
    return _angular_distance(R1, R2)


def _angular_distance(R1: torch.Tensor, R2: torch.Tensor) -> torch.Tensor:
    M = R1.transpose(-1, -2) @ R2
    v = torch.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0], M[..., 1, 0] - M[..., 0, 1]], -1)
    sq = (v * v).sum(-1)
    pos = sq > 0
    # sqrt has an infinite derivative at 0: take it only where the argument is positive.
    s = torch.where(pos, torch.sqrt(torch.where(pos, sq, torch.ones_like(sq))), torch.zeros_like(sq)) * 0.5
    c = (M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2] - 1.0) * 0.5
    return torch.atan2(s, c)


def _axis_rotation(angle: torch.Tensor, axis: int) -> torch.Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == 0:
        rows = [one, zero, zero, zero, c, -s, zero, s, c]
    elif axis == 1:
        rows = [c, zero, s, zero, one, zero, -s, zero, c]
    else:
        rows = [c, -s, zero, s, c, zero, zero, zero, one]
    return torch.stack(rows, dim=-1).reshape(*angle.shape, 3, 3)


def euler_to_rotation_matrix(angles: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from Euler angles about static (extrinsic) axes x, then y, then z.

    Convention: ``angles = (a_x, a_y, a_z)`` in radians and ``R = R_z(a_z) @ R_y(a_y) @ R_x(a_x)``: the
    point is first turned about the fixed x axis, then the fixed y axis, then the fixed z axis. This is
    ``transforms3d.euler.euler2mat(a_x, a_y, a_z, "sxyz")`` (the original DeepIM code's pose noise) and
    ``scipy.spatial.transform.Rotation.from_euler("xyz", angles)`` (lower case: extrinsic), and the same as
    intrinsic z-y'-x'' (yaw ``a_z``, pitch ``a_y``, roll ``a_x``). Differentiable.

    Args:
        angles: ``(..., 3)`` float32/float64, ``(a_x, a_y, a_z)`` radians.

    Returns:
        ``(..., 3, 3)`` rotation matrices.

    Raises:
        ShapeError / TypeError / ValueError naming ``angles``.
    """
    check_shape(angles, ("...", 3), "angles")
    _check_real(angles, "angles")
    check_finite(angles, "angles")
    Rx = _axis_rotation(angles[..., 0], 0)
    Ry = _axis_rotation(angles[..., 1], 1)
    Rz = _axis_rotation(angles[..., 2], 2)
    return Rz @ Ry @ Rx


def rotation_matrix_to_euler(R: torch.Tensor) -> torch.Tensor:
    """Euler angles (static x, then y, then z) of rotation matrices: the inverse of
    :func:`euler_to_rotation_matrix`.

    Returns ``a_x, a_z`` in ``(-pi, pi]`` and ``a_y`` in ``[-pi/2, pi/2]``. At gimbal lock
    (``|a_y| = pi/2``, where only ``a_x -/+ a_z`` is defined) it returns ``a_z = 0``.

    Args:
        R: ``(..., 3, 3)`` float32/float64 rotation matrices (checked).

    Returns:
        ``(..., 3)`` angles ``(a_x, a_y, a_z)`` in radians.

    Raises:
        ShapeError / TypeError / ValueError naming ``R``.
    """
    check_shape(R, ("...", 3, 3), "R")
    _check_real(R, "R")
    check_finite(R, "R")
    check_rotation(R, "R")
    cos_y = torch.sqrt(R[..., 0, 0] ** 2 + R[..., 1, 0] ** 2)
    a_y = torch.atan2(-R[..., 2, 0], cos_y)
    eps = 1e-12 if R.dtype == torch.float64 else 1e-6
    regular = cos_y > eps
    a_x = torch.where(regular, torch.atan2(R[..., 2, 1], R[..., 2, 2]), torch.atan2(-R[..., 1, 2], R[..., 1, 1]))
    a_z = torch.where(regular, torch.atan2(R[..., 1, 0], R[..., 0, 0]), torch.zeros_like(a_y))
    return torch.stack([a_x, a_y, a_z], dim=-1)


# --------------------------------------------------------------------------------------------------------------
# the relative pose update (paper section 3.3)


def _check_mode(mode: str) -> None:
    if mode not in _DELTA_MODES:
        raise ValueError(f"mode: expected one of {_DELTA_MODES}, got {mode!r}")


def _check_positive_depth(T: torch.Tensor, name: str) -> None:
    z = T[..., 2, 3]
    if checking_values() and z.numel() and bool((z <= 0).any()):
        raise ValueError(
            f"{name}: the disentangled mode needs the object in front of the camera (t_z > 0), "
            f"got t_z min {z.min().item():.6g} m"
        )


def pose_to_delta(
    T_src: torch.Tensor, T_tgt: torch.Tensor, mode: DeltaMode = "disentangled"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Encode the relative transformation from a source pose to a target pose (the network's targets).

    The formulas per ``mode`` are in the module docstring; :func:`delta_to_pose` inverts this exactly:
    ``delta_to_pose(T_src, *pose_to_delta(T_src, T_tgt, mode), mode) == T_tgt``.

    - ``"disentangled"``: ``R_d = R_tgt R_src^T``; ``trans = (x_tgt/z_tgt - x_src/z_src,
      y_tgt/z_tgt - y_src/z_src, log(z_src/z_tgt))`` (unitless: normalised image coordinates with focal
      length 1, and a log scale ratio).
    - ``"camera"``: ``R_d = R_tgt R_src^T``, ``trans = t_tgt - R_d t_src`` (metres, camera axes).
    - ``"model"``: ``R_d = R_src^T R_tgt`` (object axes), ``trans = t_tgt - t_src`` (metres, camera axes).

    Args:
        T_src: ``(..., 4, 4)`` float32/float64 source poses ``T_co`` (the rendered pose), metres.
        T_tgt: ``(..., 4, 4)`` target poses ``T_co`` (the observed pose), same dtype; leading shapes broadcast.
        mode: ``"disentangled"``, ``"camera"`` or ``"model"``.

    Returns:
        ``(quat, trans)``: ``quat (..., 4)`` the unit quaternion ``(w, x, y, z)`` of ``R_d`` with ``w >= 0``,
        and ``trans (..., 3)`` as above.

    Raises:
        ShapeError / TypeError / ValueError naming ``T_src``, ``T_tgt`` or ``mode``; in the disentangled mode
        also for a pose with ``t_z <= 0``.
    """
    _check_mode(mode)
    check_pose(T_src, "T_src")
    check_pose(T_tgt, "T_tgt")
    _check_same_dtype({"T_src": T_src, "T_tgt": T_tgt})
    check_same_device({"T_src": T_src, "T_tgt": T_tgt})
    lead = _broadcast_leading({"T_src": T_src.shape[:-2], "T_tgt": T_tgt.shape[:-2]})
    if mode == "disentangled":
        _check_positive_depth(T_src, "T_src")
        _check_positive_depth(T_tgt, "T_tgt")
    T_src = T_src.expand(*lead, 4, 4)
    T_tgt = T_tgt.expand(*lead, 4, 4)
    R_s, t_s = T_src[..., :3, :3], T_src[..., :3, 3]
    R_t, t_t = T_tgt[..., :3, :3], T_tgt[..., :3, 3]
    if mode == "model":
        R_d = R_s.transpose(-1, -2) @ R_t
    else:
        R_d = R_t @ R_s.transpose(-1, -2)
    if mode == "disentangled":
        trans = torch.stack(
            [
                t_t[..., 0] / t_t[..., 2] - t_s[..., 0] / t_s[..., 2],
                t_t[..., 1] / t_t[..., 2] - t_s[..., 1] / t_s[..., 2],
                torch.log(t_s[..., 2] / t_t[..., 2]),
            ],
            dim=-1,
        )
    elif mode == "camera":
        trans = t_t - (R_d @ t_s.unsqueeze(-1)).squeeze(-1)
    else:
        trans = t_t - t_s
    return _rotation_matrix_to_quaternion(R_d), trans


def sanitize_delta(quat: torch.Tensor, trans: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Replace network updates that :func:`delta_to_pose` cannot apply by "no change", without a host sync.

    Args:
        quat: ``(B, 4)`` rotation updates; trans: ``(B, 3)`` translation updates.

    Returns:
        ``(quat, trans, ok)``: the updates with every sample whose quaternion or translation is not finite, or
        whose quaternion has norm <= 1e-12, set to the identity quaternion and zero translation, and the
        ``(B,)`` bool mask of the samples that were fine.

    Raises:
        ShapeError naming ``quat`` or ``trans`` for other shapes.
    """
    B = check_shape(quat, ("B", 4), "quat")["B"]
    check_shape(trans, (B, 3), "trans")
    ok = finite(torch.cat([quat, trans], dim=-1)).all(-1) & (quat.norm(dim=-1) > 1e-12)
    identity = torch.zeros_like(quat)
    identity[:, 0].fill_(1.0)  # (no host-to-device copy: CUDA-graph safe)
    quat = torch.where(ok[:, None], quat, identity)
    trans = torch.where(ok[:, None], trans, 0.0)
    return quat, trans, ok


def delta_to_pose(
    T_src: torch.Tensor, quat: torch.Tensor, trans: torch.Tensor, mode: DeltaMode = "disentangled"
) -> torch.Tensor:
    """Apply a relative transformation (the network's outputs) to source poses: the inverse of
    :func:`pose_to_delta`.

    The quaternion is normalised (the network's raw output need not be unit). Differentiable with respect to
    ``quat`` and ``trans`` (and ``T_src``).

    - ``"disentangled"``: ``R_tgt = R_d R_src``; ``z_tgt = z_src / exp(v_z)``,
      ``x_tgt = (v_x + x_src/z_src) z_tgt``, ``y_tgt = (v_y + y_src/z_src) z_tgt``.
    - ``"camera"``: ``R_tgt = R_d R_src``, ``t_tgt = R_d t_src + t_d``.
    - ``"model"``: ``R_tgt = R_src R_d``, ``t_tgt = t_src + t_d``.

    Args:
        T_src: ``(..., 4, 4)`` float32/float64 source poses ``T_co``, metres.
        quat: ``(..., 4)`` rotation ``R_d`` as a quaternion ``(w, x, y, z)``, any non-zero norm, same dtype.
        trans: ``(..., 3)`` translation part: ``(v_x, v_y, v_z)`` (unitless) in the disentangled mode,
            metres otherwise. Leading shapes of the three arguments broadcast.
        mode: ``"disentangled"``, ``"camera"`` or ``"model"``.

    Returns:
        ``(..., 4, 4)`` target poses ``T_co``.

    Raises:
        ShapeError / TypeError / ValueError naming ``T_src``, ``quat``, ``trans`` or ``mode``.
    """
    _check_mode(mode)
    check_pose(T_src, "T_src")
    check_shape(quat, ("...", 4), "quat")
    check_shape(trans, ("...", 3), "trans")
    _check_real(quat, "quat")
    _check_real(trans, "trans")
    _check_same_dtype({"T_src": T_src, "quat": quat, "trans": trans})
    check_same_device({"T_src": T_src, "quat": quat, "trans": trans})
    check_finite(quat, "quat")
    check_finite(trans, "trans")
    if checking_values() and quat.numel():
        norm = quat.norm(dim=-1)
        if bool((norm < 1e-12).any()):
            raise ValueError(f"quat: expected a non-zero quaternion, got norm {norm.min().item():.3g}")
    lead = _broadcast_leading({"T_src": T_src.shape[:-2], "quat": quat.shape[:-1], "trans": trans.shape[:-1]})
    if mode == "disentangled":
        _check_positive_depth(T_src, "T_src")
    T_src = T_src.expand(*lead, 4, 4)
    quat = quat.expand(*lead, 4)
    trans = trans.expand(*lead, 3)
    R_d = _quaternion_to_rotation_matrix(quat)  # normalises
    R_s, t_s = T_src[..., :3, :3], T_src[..., :3, 3]
    if mode == "model":
        R_t = R_s @ R_d
    else:
        R_t = R_d @ R_s
    if mode == "disentangled":
        z_t = t_s[..., 2] / torch.exp(trans[..., 2])
        x_t = (trans[..., 0] + t_s[..., 0] / t_s[..., 2]) * z_t
        y_t = (trans[..., 1] + t_s[..., 1] / t_s[..., 2]) * z_t
        t_t = torch.stack([x_t, y_t, z_t], dim=-1)
    elif mode == "camera":
        t_t = (R_d @ t_s.unsqueeze(-1)).squeeze(-1) + trans
    else:
        t_t = t_s + trans
    return _make_pose(R_t, t_t)

