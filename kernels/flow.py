"""The flow target of one rendered crop pixel per thread (``deepim_warp.flow.flow_target``'s float32 path).

Pixel ``(i, j)`` with rendered depth ``z > 0`` back-projects to ``X = z K^-1 (j, i, 1)``, moves to
``X' = R X + t`` (``R, t`` of ``T_obs inv(T_rend)``) and projects to ``p' = pi(K X')``; the flow is
``p' - (j, i)``. It is valid when ``X'`` is in front of the camera (z > 1e-9), ``p'`` lies in
``[-0.5, w - 0.5] x [-0.5, h - 0.5]`` and, with an observed depth, that depth at the pixel nearest ``p'`` is
> 0 and not nearer than ``z' - tol``. Invalid pixels get flow 0.
"""

import warp as wp


@wp.kernel
def flow_target_kernel(
    depth: wp.array3d(dtype=wp.float32),
    K: wp.array(dtype=wp.mat33),
    K_inv: wp.array(dtype=wp.mat33),
    R: wp.array(dtype=wp.mat33),
    t: wp.array(dtype=wp.vec3),
    depth_obs: wp.array3d(dtype=wp.float32),
    has_obs: int,
    tol: float,
    flow: wp.array4d(dtype=wp.float32),
    valid: wp.array3d(dtype=wp.uint8),
):
    b, i, j = wp.tid()
    h = depth.shape[1]
    w = depth.shape[2]
    u = float(j)
    v = float(i)
    z = depth[b, i, j]
    du = float(0.0)
    dv = float(0.0)
    ok = int(0)
    if z > 0.0:
        X2 = R[b] @ ((K_inv[b] @ wp.vec3(u, v, 1.0)) * z) + t[b]
        if X2[2] > 1.0e-9:
            P = K[b] @ X2
            u2 = P[0] / P[2]
            v2 = P[1] / P[2]
            if u2 >= -0.5 and u2 <= float(w) - 0.5 and v2 >= -0.5 and v2 <= float(h) - 0.5:
                ok = 1
                if has_obs != 0:
                    ui = wp.clamp(int(wp.floor(u2 + 0.5)), 0, w - 1)
                    vi = wp.clamp(int(wp.floor(v2 + 0.5)), 0, h - 1)
                    d = depth_obs[b, vi, ui]
                    if not (d > 0.0 and X2[2] <= d + tol):
                        ok = 0
                if ok != 0:
                    du = u2 - u
                    dv = v2 - v
    flow[b, 0, i, j] = du
    flow[b, 1, i, j] = dv
    valid[b, i, j] = wp.uint8(ok)
