"""Reference rendering by BVH ray casting (warp's ``mesh_query_ray``): depth, slot and face per pixel.

Slow but obviously correct: one ray through each pixel centre, nearest hit over all objects. Used by the
tests as the independent reference for :func:`deepim_warp.render.rasterize` and by the render benchmark.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import warp as wp

from deepim_warp.checks import check_shape
from deepim_warp.kernels import raycast as _raycast
from deepim_warp.mesh import Mesh, MeshSet, as_mesh_set
from deepim_warp.warp_runtime import launch_array, warp_device, warp_stream

__all__ = ["MeshBVH", "raycast"]


class MeshBVH:
    """warp BVHs of a mesh set on one device (build once, cast many times)."""

    def __init__(self, meshes: Mesh | Sequence[Mesh] | MeshSet, device: torch.device | str):
        self.mesh_set = as_mesh_set(meshes)
        self.device = torch.device(device)
        wd = warp_device(self.device)
        self._meshes = []
        for m in self.mesh_set.meshes:
            pts = wp.array(m.vertices.numpy(), dtype=wp.vec3, device=wd)
            idx = wp.array(m.faces.to(torch.int32).reshape(-1).numpy(), dtype=wp.int32, device=wd)
            self._meshes.append(wp.Mesh(points=pts, indices=idx))
        self.handles = wp.array([wm.id for wm in self._meshes], dtype=wp.uint64, device=wd)


def raycast(
    bvh: MeshBVH, T_co: torch.Tensor, K: torch.Tensor, size: tuple[int, int], mesh_ids: torch.Tensor | None = None,
    far: float = 100.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cast one ray per pixel centre.

    Args:
        bvh: :class:`MeshBVH` of the meshes, on the device of ``T_co``.
        T_co: (B, N, 4, 4) or (B, 4, 4) object-to-camera poses, metres. K: (B, 3, 3) or (3, 3).
        size: (H, W). mesh_ids: (B, N) mesh per slot (-1 empty); default slot i draws mesh i.

    Returns:
        depth (B, H, W) float32 metres (0 where no hit), slot (B, H, W) int64 and face (B, H, W) int64
        (-1 where no hit).
    """
    if T_co.dim() == 3:
        T_co = T_co[:, None]
    B, N = check_shape(T_co, ("B", "N", 4, 4), "T_co").values()
    K = K.expand(B, 3, 3) if K.dim() == 2 else K
    if mesh_ids is None:
        mesh_ids = torch.arange(N, device=T_co.device).expand(B, N)
    H, W = size
    dev = T_co.device
    T_oc = torch.linalg.inv(T_co.double()).float().contiguous()
    K_inv = torch.linalg.inv(K.double()).float().contiguous()
    depth = torch.empty(B, H, W, device=dev)
    slot = torch.empty(B, H, W, dtype=torch.int32, device=dev)
    face = torch.empty(B, H, W, dtype=torch.int32, device=dev)
    keep: list = []  # the tensors behind the descriptors, alive until the launch is issued
    wp.launch(
        _raycast.raycast_kernel,
        dim=(B, H, W),
        inputs=[
            bvh.handles,
            launch_array(mesh_ids.to(torch.int32).contiguous(), keep),
            launch_array(T_oc, keep, wp.mat44),
            launch_array(K_inv, keep, wp.mat33),
            float(far),
            launch_array(depth, keep),
            launch_array(slot, keep),
            launch_array(face, keep),
        ],
        device=warp_device(dev),
        stream=warp_stream(dev),
    )
    return depth, slot.long(), face.long()
