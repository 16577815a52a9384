"""Optical-flow targets between the rendered and the observed crop (the DeepIM flow loss, paper section 3.4).

The flow of a rendered foreground pixel is where the surface point it shows moves under the relative pose
from the rendered pose to the observed (target) pose: back-project the pixel with its rendered depth and
``K_crop``, apply ``T_obs @ inv(T_rend)``, project again with ``K_crop``. Both crops are cut with the same box
(:func:`deepim_warp.zoom.zoom_box` uses the rendered and observed masks), so one ``K_crop`` serves both.

On CUDA, in float32 (training's case) and without a gradient to carry, the target is one warp kernel pass
over the pixels (``deepim_warp.kernels.flow``) instead of some thirty full-size torch operations. Otherwise
(the CPU, where warp's kernels run on one thread and the torch operations on all cores; float64; inputs that
require grad) the same arithmetic runs as torch operations, the reference the kernel is tested against.
"""

from __future__ import annotations

import torch
import warp as wp

from deepim_warp.checks import check_finite, check_float, check_intrinsics, check_shape
from deepim_warp.geometry import check_pose
from deepim_warp.kernels.flow import flow_target_kernel
from deepim_warp.render import rotation_tolerance
from deepim_warp.warp_runtime import launch_array, warp_device, warp_stream

__all__ = ["flow_target"]


def flow_target(
    depth_rend_crop: torch.Tensor,
    K_crop: torch.Tensor,
    T_rend: torch.Tensor,
    T_obs: torch.Tensor,
    depth_obs_crop: torch.Tensor | None = None,
    occlusion_tol: float = 0.01,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Target flow from the rendered crop to the observed crop, in crop pixels.

    For each rendered foreground pixel ``p = (u, v)`` (integer pixel centre, depth ``z > 0``) with camera
    point ``X = z K_crop^-1 (u, v, 1)``, the moved point is ``X' = T_obs inv(T_rend) X`` and its projection is
    ``p' = pi(K_crop X')``; ``flow = p' - p``. So the rendered crop at ``p`` shows what the observed crop shows
    at ``p + flow(p)``: sampling the observed crop at ``p + flow`` (backward warping) aligns it with the
    rendered crop.

    A pixel is valid where it is rendered foreground, ``X'`` lies in front of the camera and ``p'`` falls
    inside the crop (``[-0.5, w - 0.5] x [-0.5, h - 0.5]``). When ``depth_obs_crop`` is given, a valid pixel
    must also be visible in the observation: the observed depth at the pixel nearest to ``p'`` is > 0 and
    ``z' <= depth_obs + occlusion_tol`` (the point is not behind the observed surface, which catches
    occluders and the object's own self-occlusion at the new pose). Without it, points that become
    self-occluded at ``T_obs`` stay valid.

    Args:
        depth_rend_crop: ``(B, 1, h, w)`` float, rendered depth of the crop, metres, 0 where empty (resample
            it with :func:`deepim_warp.zoom.zoom` mode ``"depth"``, so silhouette pixels hold real depths).
        K_crop: ``(B, 3, 3)`` or ``(3, 3)`` float, the crop intrinsics (:func:`deepim_warp.zoom.crop_intrinsics`).
        T_rend: ``(B, 4, 4)`` float, object-to-camera pose of the rendering, metres (a rigid transform).
        T_obs: ``(B, 4, 4)`` float, object-to-camera target (observed) pose, metres (a rigid transform).
        depth_obs_crop: ``(B, 1, h, w)`` float, optional observed depth crop, metres, 0 where unknown.
        occlusion_tol: metres, the depth slack of the visibility test (>= 0).

    Returns:
        ``flow``: ``(B, 2, h, w)``, dtype of ``depth_rend_crop``, in crop pixels: ``flow[:, 0]`` is ``du``
        (along x, to the right), ``flow[:, 1]`` is ``dv`` (along y, down); 0 where not valid.
        ``valid``: ``(B, 1, h, w)`` bool.
    """
    dims = check_shape(depth_rend_crop, ("B", 1, "h", "w"), "depth_rend_crop")
    B, h, w = dims["B"], dims["h"], dims["w"]
    check_float(depth_rend_crop, "depth_rend_crop")
    check_finite(depth_rend_crop, "depth_rend_crop")
    check_intrinsics(K_crop, "K_crop")
    if K_crop.ndim == 2:
        K_crop = K_crop.unsqueeze(0).expand(B, 3, 3)
    check_shape(K_crop, (B, 3, 3), "K_crop")
    for name, T in (("T_rend", T_rend), ("T_obs", T_obs)):
        check_shape(T, (B, 4, 4), name)
        check_float(T, name)
        # Rigid transforms (T_rend is inverted as [R^T, -R^T t]), to the tolerance render() checks T_co to.
        dtype, atol = rotation_tolerance(T.dtype)
        check_pose(T.to(dtype), name, atol=atol)
    if depth_obs_crop is not None:
        check_shape(depth_obs_crop, (B, 1, h, w), "depth_obs_crop")
        check_float(depth_obs_crop, "depth_obs_crop")
    if not occlusion_tol >= 0:
        raise ValueError(f"occlusion_tol: expected a number >= 0 (metres), got {occlusion_tol!r}")

    dtype, device = depth_rend_crop.dtype, depth_rend_crop.device
    # Geometry in at least float32 even for half-precision depth; results are cast back at the end.
    work = torch.promote_types(dtype, torch.float32)
    z = depth_rend_crop[:, 0].to(work)  # (B, h, w)
    K = K_crop.to(dtype=work, device=device)
    T_rel = T_obs.to(dtype=work, device=device) @ _rigid_inverse(T_rend.to(dtype=work, device=device))
    inputs = (depth_rend_crop, K_crop, T_rend, T_obs, depth_obs_crop)
    if device.type == "cuda" and work == torch.float32 and not (torch.is_grad_enabled() and any(
            x is not None and x.requires_grad for x in inputs)):
        flow, valid = _flow_kernel(z, K, T_rel, depth_obs_crop, occlusion_tol)
        return flow.to(dtype), valid

    v, u = torch.meshgrid(
        torch.arange(h, dtype=work, device=device), torch.arange(w, dtype=work, device=device), indexing="ij"
    )
    pix = torch.stack([u, v, torch.ones_like(u)], dim=-1).reshape(1, h * w, 3)  # (1, hw, 3)
    rays = pix @ torch.linalg.inv(K).transpose(-1, -2)  # (B, hw, 3), z component 1
    X = rays * z.reshape(B, h * w, 1)
    X2 = X @ T_rel[:, :3, :3].transpose(-1, -2) + T_rel[:, None, :3, 3]
    P = X2 @ K.transpose(-1, -2)
    z2 = X2[..., 2]
    front = z2 > 1e-9
    z_safe = torch.where(front, P[..., 2], torch.ones_like(z2))
    u2, v2 = P[..., 0] / z_safe, P[..., 1] / z_safe

    fg = z.reshape(B, h * w) > 0
    inside = (u2 >= -0.5) & (u2 <= w - 0.5) & (v2 >= -0.5) & (v2 <= h - 0.5)
    valid = fg & front & inside
    if depth_obs_crop is not None:
        ui = torch.floor(u2 + 0.5).clamp(0, w - 1).long()
        vi = torch.floor(v2 + 0.5).clamp(0, h - 1).long()
        d_obs = depth_obs_crop[:, 0].to(work).reshape(B, h * w).gather(1, vi * w + ui)
        valid = valid & (d_obs > 0) & (z2 <= d_obs + occlusion_tol)

    du = torch.where(valid, u2 - pix[..., 0], torch.zeros_like(u2))
    dv = torch.where(valid, v2 - pix[..., 1], torch.zeros_like(v2))
    flow = torch.stack([du, dv], dim=1).reshape(B, 2, h, w).to(dtype)
    return flow, valid.reshape(B, 1, h, w)


def _flow_kernel(z: torch.Tensor, K: torch.Tensor, T_rel: torch.Tensor, depth_obs: torch.Tensor | None,
                 tol: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``flow_target`` in one kernel launch: ``z`` (B, h, w) float32, ``K`` and ``T_rel`` float32."""
    B, h, w = z.shape
    device = z.device
    wdev = warp_device(device)  # initialises warp
    f32 = torch.float32
    z = z.contiguous()
    obs = depth_obs[:, 0].to(device=device, dtype=f32).contiguous() if depth_obs is not None else z
    flow = torch.empty(B, 2, h, w, dtype=f32, device=device)
    valid = torch.empty(B, 1, h, w, dtype=torch.uint8, device=device)
    if B * h * w:
        keep: list = []  # the tensors behind the descriptors, alive until the launch is issued
        wp.launch(
            flow_target_kernel,
            dim=(B, h, w),
            inputs=[
                launch_array(z, keep),
                launch_array(K.contiguous(), keep, wp.mat33),
                # inv_ex: linalg.inv reads its error flag back to the host (a wait); K is checked upstream
                launch_array(torch.linalg.inv_ex(K)[0].contiguous(), keep, wp.mat33),
                launch_array(T_rel[:, :3, :3].contiguous(), keep, wp.mat33),
                launch_array(T_rel[:, :3, 3].contiguous(), keep, wp.vec3),
                launch_array(obs, keep),
                int(depth_obs is not None),
                float(tol),
                launch_array(flow, keep),
                launch_array(valid[:, 0], keep),
            ],
            device=wdev,
            stream=warp_stream(device),
        )
    return flow, valid.view(torch.bool)


def _rigid_inverse(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms ``(B, 4, 4)``: ``[R^T, -R^T t]`` (exact for rotations, unlike a general inverse)."""
    R, t = T[:, :3, :3], T[:, :3, 3:]
    inv = torch.zeros_like(T)
    inv[:, :3, :3] = R.transpose(-1, -2)
    inv[:, :3, 3:] = -R.transpose(-1, -2) @ t
    inv[:, 3, 3] = 1.0
    return inv
