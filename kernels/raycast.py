"""Reference renderer: one BVH ray per pixel through ``wp.mesh_query_ray`` (no torch).

Independent of the rasterizer (different algorithm, no fixed point, no fill rule), it is the reference the
tests compare against and the baseline row of ``benchmarks/render.py``.
"""

import warp as wp


@wp.kernel
def raycast_kernel(
    mesh_handles: wp.array(dtype=wp.uint64),
    slot_mesh: wp.array2d(dtype=wp.int32),
    T_oc: wp.array2d(dtype=wp.mat44),
    K_inv: wp.array(dtype=wp.mat33),
    far: float,
    depth: wp.array3d(dtype=float),
    slot_out: wp.array3d(dtype=wp.int32),
    face_out: wp.array3d(dtype=wp.int32),
):
    """Pixel (b, v, u): nearest hit over all slots of view b of the ray through the pixel centre.

    T_oc: (B, N) camera-to-object transforms; K_inv: (B,) inverse intrinsics. The ray direction has unit
    camera z, so the hit parameter t is the camera depth in metres. Outputs: depth (0 where no hit), slot
    and face (-1 where no hit).
    """
    b, v, u = wp.tid()
    d_cam = K_inv[b] * wp.vec3(float(u), float(v), 1.0)
    best = far
    best_slot = int(-1)
    best_face = int(-1)
    for s in range(slot_mesh.shape[1]):
        m = slot_mesh[b, s]
        if m < 0:
            continue
        T = T_oc[b, s]
        o = wp.vec3(T[0, 3], T[1, 3], T[2, 3])
        d = wp.vec3(
            T[0, 0] * d_cam[0] + T[0, 1] * d_cam[1] + T[0, 2] * d_cam[2],
            T[1, 0] * d_cam[0] + T[1, 1] * d_cam[1] + T[1, 2] * d_cam[2],
            T[2, 0] * d_cam[0] + T[2, 1] * d_cam[1] + T[2, 2] * d_cam[2],
        )
        q = wp.mesh_query_ray(mesh_handles[m], o, d, best)
        if q.result and q.t > 0.0:
            best = q.t
            best_slot = s
            best_face = q.face
    if best_slot >= 0:
        depth[b, v, u] = best
    else:
        depth[b, v, u] = 0.0
    slot_out[b, v, u] = best_slot
    face_out[b, v, u] = best_face
