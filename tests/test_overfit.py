"""Overfit: the whole refinement step (render, zoom, network, disentangled update, point matching loss) learns.

A small network trained for a few dozen Adam steps on one fixed batch of rendered pairs must drive the point
matching loss down by at least 5x: a real optimisation through the real pipeline, nothing mocked.
"""

from __future__ import annotations

import torch
from deepim_warp.training.assets import load_assets
from deepim_warp.training.synth import SynthConfig, synthesize

from deepim_warp.geometry import delta_to_pose
from deepim_warp.losses import point_matching_loss
from deepim_warp.network import DeepIMNet, NetworkConfig
from deepim_warp.refine import projected_bounds
from deepim_warp.render import render
from deepim_warp.zoom import crop_intrinsics, zoom, zoom_box


def test_pipeline_overfits_one_batch_of_rendered_pairs(bundle):
    torch.manual_seed(0)
    assets = load_assets(bundle)
    size, (h, w) = (120, 160), (64, 96)
    batch = synthesize(assets, SynthConfig(image_size=size, style="single"), 8, torch.Generator().manual_seed(0),
                       "cpu")
    ids = batch.target.long()[:, None]
    points = torch.stack([assets.meshes[i].points[:500] for i in batch.target.tolist()])
    T0, T_gt = batch.T_init.float(), batch.T_gt.float()
    with torch.no_grad():
        bounds, _ = projected_bounds(assets.mesh_set, T0, batch.K, ids, size)  # as refine() and training do
        box = zoom_box(None, T0, batch.K, mask_obs=batch.mask_visible, aspect=w / h, rend_bounds=bounds)
        K_crop = crop_intrinsics(batch.K, box, (h, w))
        obs = zoom({"rgb": batch.image, "mask": batch.mask_visible}, box, out_size=(h, w)).crops
        rend = render(assets.mesh_set, T0, K_crop, (h, w), mesh_ids=ids)
        x = torch.cat([obs["rgb"], rend.rgb, rend.mask, rend.mask], 1)
    net = DeepIMNet(NetworkConfig(width_mult=0.25, input_size=(h, w), aux_heads=False))
    opt = torch.optim.Adam(net.parameters(), 3e-4)
    losses = []
    for _ in range(60):
        out = net(x)
        loss = point_matching_loss(delta_to_pose(T0, out["quat"], out["trans"]), T_gt, points)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[0] > 0.02  # the paper's pose noise: several centimetres of point error to start with
    assert min(losses[-5:]) < losses[0] / 5, f"point matching loss {losses[0]:.4f} -> {min(losses[-5:]):.4f}"
