"""Tests of deepim_warp.refine: the iterative render -> zoom -> network -> update loop.

A tiny network (width 0.125, 64 x 64 or 64 x 96 input) and 120 x 160 images keep every test fast on CPU.
Three kinds of network are used: untrained (heads at identity / zero: refine must return the input pose),
hand-set heads (a known constant update: refine must apply exactly delta_to_pose, iteratively), and a
"sensitive" one (small random head weights: the output depends on the input, so layouts, batching and
devices can be compared).
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from deepim_warp.checks import ShapeError
from deepim_warp.geometry import delta_to_pose, euler_to_rotation_matrix
from deepim_warp.mesh import as_mesh_set, make_box, make_sphere
from deepim_warp.network import DeepIMNet, NetworkConfig, save_model
from deepim_warp.refine import PHASES, RefineResult, projected_bounds, refine, rendered_masks
from deepim_warp.render import Light, project_vertices, render
from deepim_warp.zoom import crop_intrinsics, zoom, zoom_box

H, W = 120, 160
ITERS = 3


def _net(input_size=(64, 64), use_depth=False, device="cpu") -> DeepIMNet:
    torch.manual_seed(0)
    cfg = NetworkConfig(width_mult=0.125, input_size=input_size, aux_heads=False, use_depth=use_depth)
    return DeepIMNet(cfg).to(device).eval()


def _handset(net: DeepIMNet, quat=(0.995, 0.05, -0.03, 0.02), trans=(0.01, -0.005, 0.03)) -> DeepIMNet:
    """Heads with zero weights and the given biases: a constant, known update whatever the input."""
    with torch.no_grad():
        net.quat_head.weight.zero_()
        net.trans_head.weight.zero_()
        net.quat_head.bias[:] = torch.tensor(quat)
        net.trans_head.bias[:] = torch.tensor(trans)
    return net


def _sensitive(net: DeepIMNet, scale: float = 2e-3) -> DeepIMNet:
    """Small random head weights: the update depends on the input crops."""
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        net.quat_head.weight.copy_(torch.randn(net.quat_head.weight.shape, generator=g) * scale)
        net.trans_head.weight.copy_(torch.randn(net.trans_head.weight.shape, generator=g) * scale)
    return net


def _K(device="cpu", dtype=torch.float32) -> torch.Tensor:
    return torch.tensor([[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]], dtype=dtype, device=device)


def _pose(t=(0.0, 0.0, 0.5), angles=(0.3, -0.2, 0.1), device="cpu", dtype=torch.float32) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = euler_to_rotation_matrix(torch.tensor(angles, dtype=torch.float64))
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T.to(device=device, dtype=dtype)


def _poses(ts, device="cpu", dtype=torch.float32) -> torch.Tensor:
    return torch.stack([_pose(t, (0.2 * i, -0.1, 0.3), device, dtype) for i, t in enumerate(ts)])


def _image(gen, n=None, device="cpu") -> torch.Tensor:
    shape = (3, H, W) if n is None else (n, 3, H, W)
    return torch.rand(shape, generator=gen).to(device)


@pytest.fixture(autouse=True)
def _cpu_warp_or_skip(request):
    """Tests that take neither ``device`` nor ``cuda_device`` run refine on the CPU: skip them where warp was
    built without CPU kernels (a CUDA-only install on a GPU host)."""
    if not {"device", "cuda_device"} & set(request.fixturenames):
        import warp as wp

        from deepim_warp import warp_runtime  # noqa: F401  (quiet warp before it initialises)

        wp.init()
        if not wp.is_cpu_available():
            pytest.skip("warp has no CPU kernels here (CUDA-only build)")


@pytest.fixture(scope="module")
def box():
    return make_box((0.08, 0.06, 0.04), color=(0.8, 0.3, 0.2), n_points=100)


@pytest.fixture(scope="module")
def sphere():
    return make_sphere(0.04, subdivisions=2, color=(0.2, 0.6, 0.9), n_points=100)


# --------------------------------------------------------------------------------------------------------------
# the untrained network returns the input pose


def test_untrained_network_returns_the_input_pose(device, gen, box):
    net = _net(device=device)
    T0 = _pose(device=device)
    T, res = refine(_image(gen, device=device), _K(device), box, T0, iters=ITERS, model=net, return_history=True)
    assert T.shape == (4, 4) and T.dtype == T0.dtype and T.device == T0.device
    torch.testing.assert_close(T, T0, rtol=0, atol=1e-6)
    torch.testing.assert_close(res.poses, T0.expand(ITERS + 1, 4, 4), rtol=0, atol=1e-6)
    assert bool((res.rot_update_deg < 1e-3).all()) and bool((res.trans_update_cm < 1e-4).all())
    assert not bool(res.outside) and int(res.iterations) == ITERS


def test_batch_of_mixed_meshes_shapes(device, gen, box, sphere):
    net = _net(device=device)
    T0 = _poses([(0.0, 0.0, 0.5), (0.05, 0.02, 0.6), (-0.05, -0.02, 0.45)], device)
    T, res = refine(_image(gen, device=device), _K(device), [box, sphere, box], T0, iters=2, model=net,
                    return_history=True)
    assert isinstance(res, RefineResult) and res.image_layout == "CHW"
    assert T.shape == (3, 4, 4)
    assert res.poses.shape == (3, 3, 4, 4) and res.T_co.shape == (3, 4, 4)
    assert res.rot_update_deg.shape == (2, 3) and res.trans_update_cm.shape == (2, 3)
    assert res.outside.shape == (3,) and res.outside.dtype == torch.bool and not bool(res.outside.any())
    assert res.iterations.tolist() == [2, 2, 2]
    assert res.boxes.shape == (2, 3, 4) and bool(torch.isfinite(res.boxes).all())
    torch.testing.assert_close(T, T0, rtol=0, atol=1e-6)


def test_single_pose_history_shapes(gen, box):
    T, res = refine(_image(gen), _K(), box, _pose(), iters=2, model=_net(), return_history=True)
    assert T.shape == (4, 4)
    assert res.poses.shape == (3, 4, 4) and res.rot_update_deg.shape == (2,) and res.boxes.shape == (2, 4)
    assert res.outside.shape == () and res.iterations.shape == ()


# --------------------------------------------------------------------------------------------------------------
# the update is exactly delta_to_pose, iterated


def test_handset_heads_apply_delta_to_pose_iteratively(device, gen, box, sphere):
    net = _handset(_net(device=device))
    T0 = _poses([(0.0, 0.0, 0.5), (0.04, -0.02, 0.55)], device, dtype=torch.float64)
    # The heads ignore the input, so any input gives the update the refine loop sees.
    out = net(torch.zeros(1, 8, 64, 64, device=device))
    q, t = out["quat"].double(), out["trans"].double()
    want = [T0]
    for _ in range(ITERS):
        want.append(delta_to_pose(want[-1], q, t))
    T, res = refine(_image(gen, device=device), _K(device), [box, sphere], T0, iters=ITERS, model=net,
                    return_history=True, amp=False)  # bf16 autocast (the CUDA default) would round the biases
    assert T.dtype == torch.float64
    torch.testing.assert_close(res.poses, torch.stack(want), rtol=0, atol=1e-12)
    torch.testing.assert_close(T, want[-1], rtol=0, atol=1e-12)
    # The update sizes: the rotation angle of q every time, the distance moved by the translation.
    angle = math.degrees(2 * math.atan2(q[0, 1:].norm().item(), q[0, 0].item()))
    torch.testing.assert_close(res.rot_update_deg, torch.full((ITERS, 2), angle, device=device), rtol=0, atol=1e-3)
    moved = torch.stack([(want[i + 1][:, :3, 3] - want[i][:, :3, 3]).norm(dim=-1) * 100 for i in range(ITERS)])
    torch.testing.assert_close(res.trans_update_cm, moved.float(), rtol=1e-5, atol=1e-5)
    assert float(res.trans_update_cm.min()) > 0.5  # a real update, not a no-op


@pytest.mark.parametrize("delta_mode", ["camera", "model"])
def test_the_networks_own_delta_mode_and_zoom_lambda_are_applied(gen, box, delta_mode, monkeypatch):
    import importlib

    refine_mod = importlib.import_module("deepim_warp.refine")  # (the package's "refine" is the function)
    net = _handset(_net())
    net.delta_mode, net.zoom_lambda = delta_mode, 1.7
    lams = []
    zoom_box = refine_mod.zoom_box
    monkeypatch.setattr(refine_mod, "zoom_box", lambda *a, **kw: lams.append(kw["lam"]) or zoom_box(*a, **kw))
    T0 = _poses([(0.0, 0.0, 0.5)], dtype=torch.float64)
    out = net(torch.zeros(1, 8, 64, 64))
    q, t = out["quat"].double(), out["trans"].double()
    want = T0
    for _ in range(2):
        want = delta_to_pose(want, q, t, mode=delta_mode)
    T = refine(_image(gen), _K(), box, T0, iters=2, model=net, amp=False)
    torch.testing.assert_close(T, want, rtol=0, atol=1e-12)
    assert lams == [1.7, 1.7]
    # mode= still overrides the network's own
    T_dis = refine(_image(gen), _K(), box, T0, iters=2, model=net, amp=False, mode="disentangled")
    torch.testing.assert_close(T_dis, delta_to_pose(delta_to_pose(T0, q, t), q, t), rtol=0, atol=1e-12)


# --------------------------------------------------------------------------------------------------------------
# objects that cannot be refined


@pytest.mark.parametrize("cuda_graph", [False, True])
def test_outside_and_behind_objects_are_returned_unchanged_and_flagged(device, gen, box, cuda_graph):
    net = _handset(_net(device=device))
    T0 = _poses([(0.0, 0.0, 0.5), (3.0, 0.0, 0.5), (0.0, 0.0, -0.5)], device)
    T, res = refine(_image(gen, device=device), _K(device), box, T0, iters=ITERS, model=net, return_history=True,
                    cuda_graph=cuda_graph)
    assert res.outside.tolist() == [False, True, True]
    assert res.iterations.tolist() == [ITERS, 0, 0]
    assert torch.equal(T[1:], T0[1:])
    assert bool(torch.isnan(res.boxes[:, 1:]).all()) and bool(torch.isfinite(res.boxes[:, 0]).all())
    assert float((T[0, :3, 3] - T0[0, :3, 3]).norm()) > 1e-3  # the visible object was refined
    assert bool((res.rot_update_deg[:, 1:] == 0).all()) and bool((res.trans_update_cm[:, 1:] == 0).all())


@pytest.mark.parametrize("cuda_graph", [False, True])
def test_an_object_pushed_out_of_the_image_stops_there(device, gen, box, cuda_graph):
    # v_x = 0.3 per iteration: centre at u = 79.5 + 200 * 0.3 k. After two updates (u = 199.5) the box
    # (about 16 px half-width) lies right of the 160-px image: the third iteration finds an empty mask.
    net = _handset(_net(device=device), quat=(1.0, 0.0, 0.0, 0.0), trans=(0.3, 0.0, 0.0))
    T0 = _pose(angles=(0.0, 0.0, 0.0), device=device)
    T, res = refine(_image(gen, device=device), _K(device), box, T0, iters=4, model=net, return_history=True,
                    amp=False, cuda_graph=cuda_graph)
    assert bool(res.outside) and int(res.iterations) == 2
    # x / z = 2 * 0.3 at z = 0.5 m.
    torch.testing.assert_close(T[:3, 3].cpu(), torch.tensor([0.3, 0.0, 0.5]), rtol=0, atol=1e-6)
    assert torch.equal(res.poses[2], res.poses[3]) and torch.equal(res.poses[3], res.poses[4])
    assert bool(torch.isnan(res.boxes[2:]).all())


@pytest.mark.parametrize("cuda_graph", [False, True])
def test_a_non_finite_update_keeps_the_last_pose_and_flags_it(gen, box, cuda_graph):
    # v_z = -100: z_tgt = z_src * e^100 overflows float32.
    net = _handset(_net(), quat=(1.0, 0.0, 0.0, 0.0), trans=(0.0, 0.0, -100.0))
    T0 = _pose()
    T, res = refine(_image(gen), _K(), box, T0, iters=2, model=net, return_history=True, cuda_graph=cuda_graph)
    assert bool(res.outside) and int(res.iterations) == 0
    assert torch.equal(T, T0) and bool(torch.isfinite(res.poses).all())
    # the iteration whose update was refused keeps the box it zoomed on; the next one zoomed on nothing
    assert bool(torch.isfinite(res.boxes[0]).all()) and bool(torch.isnan(res.boxes[1]).all())


def test_a_nan_network_output_flags_instead_of_raising(gen, box):
    net = _handset(_net(), quat=(1.0, 0.0, 0.0, 0.0), trans=(float("nan"), 0.0, 0.0))
    T0 = _poses([(0.0, 0.0, 0.5), (0.02, 0.0, 0.5)])
    T, res = refine(_image(gen), _K(), box, T0, iters=2, model=net, return_history=True)
    assert res.outside.tolist() == [True, True] and res.iterations.tolist() == [0, 0]
    assert torch.equal(T, T0)


def test_millimetre_translations_warn_and_are_flagged(gen, box):
    T0 = _pose(t=(0.0, 0.0, 500.0))
    with pytest.warns(UserWarning, match="millimetres"):
        T, res = refine(_image(gen), _K(), box, T0, iters=1, model=_net(), return_history=True)
    assert bool(res.outside) and torch.equal(T, T0)


# --------------------------------------------------------------------------------------------------------------
# what the network sees


def test_network_input_is_the_documented_stack(device, gen, box):
    net = _net(input_size=(64, 96), device=device)
    seen = []
    hook = net.register_forward_pre_hook(lambda module, args, kwargs: seen.append((args[0].clone(), kwargs)),
                                         with_kwargs=True)
    img, K, T0 = _image(gen, device=device), _K(device), _pose(t=(0.02, -0.01, 0.5), device=device)
    try:
        _, res = refine(img, K, box, T0, iters=1, model=net, return_history=True, amp=False)
    finally:
        hook.remove()
    ((x, kwargs),) = seen
    assert x.shape == (1, 8, 64, 96) and x.dtype == torch.float32
    # made by make_input: centred already (center_input), so forward is told not to centre it again
    assert net.config.center_input and kwargs["centered"] is True
    x = x + 0.5
    # Box from the rendered object's bounds only (its projected vertices at the pose with K, clipped to the
    # image), aspect of the network input: within half a pixel of the full-size rendered mask's box.
    bounds, seen = projected_bounds(as_mesh_set(box), T0[None], K[None], torch.zeros(1, 1, dtype=torch.long), (H, W))
    want_box = zoom_box(None, T0[None], K, aspect=96 / 64, rend_bounds=bounds)
    torch.testing.assert_close(res.boxes[0][None], want_box, rtol=0, atol=1e-5)
    full = render(box, T0[None], K, (H, W))
    torch.testing.assert_close(want_box, zoom_box(full.mask, T0[None], K, aspect=96 / 64), rtol=0, atol=2 * 1.4)
    # Observed crop: the image resampled in that box. Rendered crop: the mesh rendered at K_crop.
    obs = zoom(img[None], want_box, out_size=(64, 96))["image"]
    torch.testing.assert_close(x[:, :3], obs, rtol=0, atol=1e-6)
    rend = render(box, T0[None], crop_intrinsics(K, want_box, (64, 96)), (64, 96))
    torch.testing.assert_close(x[:, 3:6], rend.rgb, rtol=0, atol=1e-5)
    # Both mask channels hold the rendered mask (no observed mask at test time).
    assert torch.equal(x[:, 6], x[:, 7]) and torch.equal(x[:, 7:8], rend.mask)
    assert 0.02 < float(rend.mask.mean()) < 0.6  # the object fills a good part of the crop, not all of it


def test_projected_bounds_are_the_rendered_masks_bounds(device, box, sphere):
    """The bounds of the projected vertices, clipped to the image, against the pixel extents of the full-size
    rendered masks (the rasterizer, independently): for an object inside the image within half a pixel on each
    side (a mask's outermost pixel centres lie inside the projected silhouette, whose extremes are vertices);
    for one cut by the image's border they contain the mask's (up to that half pixel), reach the border, and
    may be wider where the object leaves the image past a corner; out of view and behind the camera: not
    seen."""
    ts = [(0.0, 0.0, 0.5), (0.19, 0.0, 0.5), (-0.19, 0.0, 0.5), (0.0, 0.14, 0.45), (0.0, -0.15, 0.5),
          (0.01, -0.01, 2.0), (0.03, 0.02, 0.12), (0.0, 0.0, -0.5), (1.5, 0.0, 0.5)]
    meshes = [box, sphere]
    ids = torch.tensor([i % 2 for i in range(len(ts))], device=device)[:, None]
    T = torch.stack([_pose(t, (0.7 * i, -0.4 * i, 0.25 * i), device) for i, t in enumerate(ts)])
    K = _K(device).expand(len(ts), 3, 3)
    bounds, seen = projected_bounds(as_mesh_set(meshes), T, K, ids, (H, W))
    mask = render(meshes, T, K, (H, W), mesh_ids=ids).mask[:, 0] > 0.5
    assert seen.tolist() == [True] * 7 + [False] * 2
    for i in range(7):
        rows, cols = mask[i].any(dim=1).nonzero()[:, 0], mask[i].any(dim=0).nonzero()[:, 0]
        want = torch.stack([cols.min() - 0.5, rows.min() - 0.5, cols.max() + 0.5, rows.max() + 0.5]).float()
        if i in (0, 5):  # inside the image
            torch.testing.assert_close(bounds[i], want, rtol=0, atol=0.5, msg=f"object {i}")
        else:
            assert bool((bounds[i, :2] <= want[:2] + 0.5).all() and (bounds[i, 2:] >= want[2:] - 0.5).all()), i
    # cut by the right, left, bottom and top borders: clipped to the image's edge, as the mask is
    assert float(bounds[1, 2]) == W - 0.5 and float(bounds[2, 0]) == -0.5
    assert float(bounds[3, 3]) == H - 0.5 and float(bounds[4, 1]) == -0.5
    assert bool(mask[1, :, -1].any() and mask[2, :, 0].any() and mask[3, -1].any() and mask[4, 0].any())


def test_zoom_boxes_come_from_the_projected_bounds(device, gen, box, sphere):
    """refine's boxes are zoom_box of projected_bounds, for objects near the camera, cut by the image border,
    small and far, and rotated; and close to the boxes of the full-size rendered masks."""
    ts = [(0.0, 0.0, 0.5), (0.19, 0.0, 0.5), (-0.05, 0.14, 0.45), (0.01, -0.01, 2.0), (0.0, 0.0, 0.12),
          (0.03, 0.02, 0.35)]
    meshes = [box, sphere, box, sphere, box, sphere]
    T0 = torch.stack([_pose(t, (0.7 * i, -0.4 * i, 0.25 * i), device) for i, t in enumerate(ts)])
    K = _K(device)
    for cuda_graph in (False, True):  # the default path and the fixed-shape one (on the CPU: no capture)
        _, res = refine(_image(gen, device=device), K, meshes, T0, iters=1, model=_net(device=device),
                        return_history=True, cuda_graph=cuda_graph)
        assert not bool(res.outside.any())
        ids = torch.arange(len(meshes), device=device)[:, None]
        bounds, _ = projected_bounds(as_mesh_set(meshes), T0, K.expand(len(ts), 3, 3), ids, (H, W))
        want = zoom_box(None, T0, K, aspect=1.0, rend_bounds=bounds)
        torch.testing.assert_close(res.boxes[0], want, rtol=0, atol=1e-5)
    full = render(meshes, T0, K, (H, W), mesh_ids=ids)
    torch.testing.assert_close(want, zoom_box(full.mask, T0, K, aspect=1.0), rtol=0, atol=2 * 1.4)
    # Object 1 is cut by the right border: its box is that of the visible part, reaching past the image.
    assert float(full.mask[1, 0, :, -1].sum()) > 0 and float(want[1, 2]) > W


def test_windowed_visibility_masks_are_the_full_renders_masks(device, box, sphere):
    """rendered_masks in a window (default) and over the full image (no host sync) give exactly the
    mask render() returns: objects inside, cut by each border, far and small, behind the camera, out of view."""
    ts = [(0.0, 0.0, 0.5), (0.19, 0.0, 0.5), (-0.19, 0.0, 0.5), (0.0, 0.14, 0.45), (0.0, -0.15, 0.5),
          (0.01, -0.01, 2.0), (0.0, 0.0, -0.5), (1.5, 0.0, 0.5), (0.03, 0.02, 0.12)]
    meshes = [box, sphere] * 5
    mesh_set = as_mesh_set(meshes)
    ids = torch.tensor([i % 2 for i in range(len(ts))] + [0], device=device)[:, None]
    T = torch.stack([_pose(t, (0.5 * i, -0.3 * i, 0.2 * i), device) for i, t in enumerate(ts)]
                    + [_pose((0.0, 0.0, 0.03), (0.3, -0.2, 0.1), device)])  # the box through the near plane
    ts.append((0.0, 0.0, 0.03))
    K = _K(device).expand(len(ts), 3, 3)
    # (the last box has its vertex 0 behind the near plane and others in front: the window once took
    # vertex 0's usability for the whole object's, and drew nothing)
    assert float(project_vertices(mesh_set, T[-1:], K[:1], ids[-1:])[0][0, 0, 0, 2]) < 0.01
    want = render(mesh_set, T, K, (H, W), mesh_ids=ids).mask.bool()
    for windowed in (True, False):
        got = rendered_masks(mesh_set, T, K, ids, (H, W), windowed=windowed)
        assert got.dtype == torch.bool and torch.equal(got, want), windowed
    # all in view (no index read) and none in view: the same masks
    for sl in (slice(0, 6), slice(6, 8)):
        assert torch.equal(rendered_masks(mesh_set, T[sl], K[sl], ids[sl], (H, W)), want[sl]), sl
    counts = want.flatten(1).sum(1).tolist()
    assert counts[6] == 0 and counts[7] == 0 and all(c > 0 for c in counts[:6] + counts[8:])  # as they say
    assert bool(want[1, 0, :, -1].any() and want[2, 0, :, 0].any() and want[3, 0, -1].any() and want[4, 0, 0].any())


# --------------------------------------------------------------------------------------------------------------
# input forms, batching, models


def test_numpy_hwc_uint8_matches_torch_chw_float(gen, box):
    net = _sensitive(_net())
    img_u8 = (torch.rand(H, W, 3, generator=gen) * 255).round().to(torch.uint8).numpy()
    T0 = _pose().double().numpy()
    K = _K().numpy()
    T_np, res = refine(img_u8, K, box, T0, iters=2, model=net, return_history=True)
    assert isinstance(T_np, np.ndarray) and T_np.shape == (4, 4) and T_np.dtype == np.float64
    assert res.image_layout == "HWC"
    img_t = torch.from_numpy(img_u8).permute(2, 0, 1).float() / 255
    T_t = refine(img_t, torch.from_numpy(K), box, torch.from_numpy(T0), iters=2, model=net)
    np.testing.assert_allclose(T_np, T_t.numpy(), rtol=0, atol=1e-6)
    assert np.abs(T_np - T0).max() > 1e-4  # the sensitive network did move the pose
    # A read-only array (np.asarray of a PIL image) is copied, not shared (torch warns about and cannot
    # protect a non-writable buffer); a writable one is shared. The result is the same.
    from deepim_warp.refine import _to_tensor

    assert _to_tensor(img_u8, "image").data_ptr() == img_u8.ctypes.data
    img_u8.flags.writeable = False
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert _to_tensor(img_u8, "image").data_ptr() != img_u8.ctypes.data
        np.testing.assert_array_equal(refine(img_u8, K, box, T0, iters=2, model=net), T_np)


def test_ambiguous_layout_needs_layout(box):
    img = torch.rand(3, 40, 3)
    with pytest.raises(ShapeError, match="layout"):
        refine(img, _K(), box, _pose(), iters=1, model=_net())
    _, res = refine(img, _K(), box, _pose(), iters=1, model=_net(), layout="CHW", return_history=True)
    assert res.image_layout == "CHW"


def test_batch_size_chunks_give_the_same_result(gen, box, sphere):
    net = _sensitive(_net())
    T0 = _poses([(0.0, 0.0, 0.5), (0.03, 0.01, 0.5), (-0.03, 0.0, 0.6), (0.0, 0.03, 0.55), (0.02, -0.02, 0.5)])
    img, meshes = _image(gen), [box, sphere, box, sphere, box]
    whole = refine(img, _K(), meshes, T0, iters=2, model=net)
    chunked = refine(img, _K(), meshes, T0, iters=2, model=net, batch_size=2)
    torch.testing.assert_close(chunked, whole, rtol=0, atol=1e-5)


def test_a_light_per_object_matches_refining_each_under_its_own(gen, box, sphere):
    # Rows of a per-view light are objects; with batch_size splitting them, each chunk takes its own rows (it
    # was given all of them: a ShapeError naming the chunk's size).
    net = _sensitive(_net())
    T0 = _poses([(0.0, 0.0, 0.5), (0.03, 0.01, 0.5), (-0.03, 0.0, 0.6)])
    img, meshes = _image(gen), [box, sphere, box]
    dirs = torch.tensor([[0.0, 0.0, -1.0], [0.5, -0.3, -1.0], [-0.4, 0.2, -1.0]])
    amb = torch.tensor([0.5, 0.3, 0.7])
    light = Light(direction=dirs, ambient=amb, color=[(1.0, 1.0, 1.0), (1.0, 0.8, 0.6), (0.7, 0.9, 1.0)])
    alone = torch.stack([
        refine(img, _K(), meshes[i], T0[i], iters=2, model=net,
               light=Light(direction=dirs[i], ambient=amb[i], color=light.color[i]))
        for i in range(3)
    ])
    for batch_size in (None, 2, 1):
        got = refine(img, _K(), meshes, T0, iters=2, model=net, light=light, batch_size=batch_size)
        torch.testing.assert_close(got, alone, rtol=0, atol=1e-5)
    with pytest.raises(ShapeError, match=r"^light.direction: expected shape \(3,\) \(shared\) or \(3, 3\) \(one row "
                                         r"per object of pose0\), got \(2, 3\)"):
        refine(img, _K(), meshes, T0, iters=1, model=net, light=Light(direction=dirs[:2]), batch_size=2)


def test_the_loop_checks_no_light_values(gen, box, monkeypatch):
    # A light's values are checked when it is made (Python entries) or once at refine's boundary (tensors):
    # rendering with the default light made and checked a new Light() in every iteration (20 checks, 224 aten
    # calls in a 4-iteration call).
    import importlib

    render_mod = importlib.import_module("deepim_warp.render")  # (the package's `render` is the function)
    checked = []
    real = render_mod._check_light_values
    monkeypatch.setattr(render_mod, "_check_light_values", lambda e: (checked.append(sorted(e)), real(e)))
    net, img = _net(), _image(gen)
    refine(img, _K(), box, _pose(), iters=4, model=net)
    assert checked == []
    light = Light(direction=torch.tensor([0.3, -0.2, -1.0]), ambient=0.4)  # Python entries: checked here
    checked.clear()
    refine(img, _K(), box, _pose(), iters=4, model=net, light=light)
    assert checked == [["direction"]]  # its tensor, once, before the loop


def test_objects_in_several_images_match_refining_each_alone(gen, box, sphere):
    net = _sensitive(_net())
    imgs = _image(gen, n=2)
    K2 = torch.stack([_K(), _K() * torch.tensor([[1.1], [1.1], [1.0]])])  # two cameras, fx = fy = 220
    T0 = _poses([(0.0, 0.0, 0.5), (0.02, 0.0, 0.5), (-0.03, 0.01, 0.5)])
    meshes, ids = [box, sphere, sphere], [0, 1, 0]
    T = refine(imgs, K2, meshes, T0, iters=2, model=net, image_ids=torch.tensor(ids))
    for i in range(3):
        alone = refine(imgs[ids[i]], K2[ids[i]], meshes[i], T0[i], iters=2, model=net)
        torch.testing.assert_close(T[i], alone, rtol=0, atol=1e-5)


def test_K_per_image_or_per_object_when_both_fit(gen, box, sphere):
    net = _sensitive(_net())
    imgs = _image(gen, n=2)
    K2 = torch.stack([_K(), _K() * torch.tensor([[1.1], [1.1], [1.0]])])
    T0 = _poses([(0.0, 0.0, 0.5), (0.02, 0.0, 0.5)])
    meshes, ids = [box, sphere], torch.tensor([1, 0])  # object 0 in image 1, object 1 in image 0
    with pytest.raises(ShapeError, match="K_per"):
        refine(imgs, K2, meshes, T0, iters=1, model=net, image_ids=ids)
    by_object = refine(imgs, K2, meshes, T0, iters=1, model=net, image_ids=ids, K_per="object")
    by_image = refine(imgs, K2, meshes, T0, iters=1, model=net, image_ids=ids, K_per="image")
    for i in range(2):
        img = imgs[int(ids[i])]
        torch.testing.assert_close(by_object[i], refine(img, K2[i], meshes[i], T0[i], iters=1, model=net),
                                   rtol=0, atol=1e-5)
        torch.testing.assert_close(by_image[i], refine(img, K2[int(ids[i])], meshes[i], T0[i], iters=1, model=net),
                                   rtol=0, atol=1e-5)
    assert not torch.allclose(by_object, by_image)  # the two readings really differ here
    same = refine(imgs, _K().expand(2, 3, 3), meshes, T0, iters=1, model=net, image_ids=ids)  # equal K's: no doubt
    torch.testing.assert_close(same, refine(imgs, _K(), meshes, T0, iters=1, model=net, image_ids=ids))


def test_one_image_per_object_and_per_object_K(gen, box):
    net = _sensitive(_net())
    imgs = _image(gen, n=2)
    T0 = _poses([(0.0, 0.0, 0.5), (0.02, 0.0, 0.5)])
    T = refine(imgs, _K().expand(2, 3, 3), box, T0, iters=1, model=net)
    for i in range(2):
        torch.testing.assert_close(T[i], refine(imgs[i], _K(), box, T0[i], iters=1, model=net), rtol=0, atol=1e-5)


def test_model_from_a_safetensors_path(tmp_path, gen, box):
    net = _sensitive(_net())
    path = save_model(net, tmp_path / "net.safetensors")
    img, T0 = _image(gen), _pose()
    torch.testing.assert_close(refine(img, _K(), box, T0, iters=1, model=str(path)),
                               refine(img, _K(), box, T0, iters=1, model=net), rtol=0, atol=1e-6)


def test_model_defaults_to_the_bundled_weights_and_is_checked(gen, box, monkeypatch, tmp_path):
    from deepim_warp.network import DEFAULT_WEIGHTS, WEIGHTS_ENV

    img, T0 = _image(gen), _pose()
    T = refine(img, _K(), box, T0, iters=2)
    assert float((T - T0).abs().max()) > 1e-4  # a trained network moves the pose
    torch.testing.assert_close(T, refine(img, _K(), box, T0, iters=2, model=str(DEFAULT_WEIGHTS)), rtol=0, atol=0)
    monkeypatch.setenv(WEIGHTS_ENV, str(tmp_path / "none.safetensors"))
    with pytest.raises(FileNotFoundError, match="model: none given"):
        refine(img, _K(), box, T0)
    with pytest.raises(TypeError, match="model"):
        refine(_image(gen), _K(), box, _pose(), model=object())
    with pytest.raises(FileNotFoundError, match="model"):
        refine(_image(gen), _K(), box, _pose(), model="/nonexistent/weights.safetensors")


def test_training_mode_is_restored(gen, box):
    net = _net().train()
    refine(_image(gen), _K(), box, _pose(), iters=1, model=net)
    assert net.training


def test_depth_variant_needs_depth(gen, box):
    net = _net(use_depth=True)
    img, T0 = _image(gen), _pose()
    with pytest.raises(ValueError, match="depth"):
        refine(img, _K(), box, T0, iters=1, model=net)
    depth = render(box, T0[None], _K(), (H, W)).depth[0, 0]
    T = refine(img, _K(), box, T0, iters=2, model=net, depth=depth)
    torch.testing.assert_close(T, T0, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="depth"):
        refine(img, _K(), box, T0, iters=1, model=_net(), depth=depth)
    with pytest.raises(TypeError, match="depth"):
        refine(img, _K(), box, T0, iters=1, model=net, depth=(depth * 1000).to(torch.int32))


def test_profile_collects_every_phase(gen, box):
    prof: dict[str, float] = {}
    refine(_image(gen), _K(), box, _pose(), iters=2, model=_net(), profile=prof)
    assert set(prof) == set(PHASES) and all(v > 0 for v in prof.values())


# --------------------------------------------------------------------------------------------------------------
# the fixed-shape loop (cuda_graph=True): the same results, no host round trip


def _mixed_scene(gen, device, box, sphere):
    """Five objects of two meshes: three refinable, one outside the image, one behind the camera."""
    T0 = _poses([(0.0, 0.0, 0.5), (0.03, 0.01, 0.55), (3.0, 0.0, 0.5), (0.0, 0.0, -0.5), (-0.03, 0.0, 0.6)], device)
    return _image(gen, device=device), _K(device), [box, sphere, box, sphere, sphere], T0


def _assert_same_refinement(got, want, scale: float = 1.0):
    """Same poses, flags, boxes and update sizes; ``scale`` widens every tolerance (CUDA: TF32 convolutions
    over batches of different composition differ in the last bits)."""
    (T_got, r_got), (T_want, r_want) = got, want
    torch.testing.assert_close(T_got, T_want, rtol=0, atol=1e-5 * scale)
    torch.testing.assert_close(r_got.poses, r_want.poses, rtol=0, atol=1e-5 * scale)
    assert torch.equal(r_got.outside, r_want.outside) and torch.equal(r_got.iterations, r_want.iterations)
    torch.testing.assert_close(r_got.boxes, r_want.boxes, rtol=0, atol=1e-3 * scale, equal_nan=True)
    torch.testing.assert_close(r_got.rot_update_deg, r_want.rot_update_deg, rtol=0, atol=1e-3 * scale)
    torch.testing.assert_close(r_got.trans_update_cm, r_want.trans_update_cm, rtol=0, atol=1e-4 * scale)


@pytest.mark.parametrize("use_depth", [False, True])
def test_fixed_shape_loop_matches_the_default_path(device, gen, box, sphere, use_depth):
    net = _sensitive(_net(device=device, use_depth=use_depth))
    img, K, meshes, T0 = _mixed_scene(gen, device, box, sphere)
    kw = dict(iters=ITERS, model=net, return_history=True, amp=False)
    if use_depth:  # the observed depth of the three refinable objects, a little off their poses
        T_obs = T0[[0, 1, 4]].clone()
        T_obs[:, 2, 3] += 0.01
        ids = torch.tensor([[0, 1, 1]], device=device)
        kw["depth"] = render([box, sphere], T_obs[None], K, (H, W), mesh_ids=ids).depth[0]
        with torch.no_grad():  # the depth channels' conv1 weights start at zero: make them count
            w = net.encoder["conv1"].weight
            w[:, 8:] = torch.randn(w[:, 8:].shape, generator=torch.Generator().manual_seed(3)).to(w.device) * 0.1
        plain = refine(img, K, meshes, T0, **{**kw, "depth": torch.zeros_like(kw["depth"])})[0]
        assert float((plain - refine(img, K, meshes, T0, **kw)[0]).abs().max()) > 1e-6  # depth is used
    want = refine(img, K, meshes, T0, **kw)
    assert want[1].outside.tolist() == [False, False, True, True, False]
    assert float((want[0] - T0).abs().max()) > 1e-4  # the refinable objects moved
    for _ in range(2):  # on CUDA: the capture, then a replay of it
        _assert_same_refinement(refine(img, K, meshes, T0, cuda_graph=True, **kw), want)


def test_fixed_shape_loop_reads_nothing_back_and_copies_nothing_in(gen, box, sphere, monkeypatch):
    """What a CUDA graph capture forbids, checked on the CPU: no tensor read back to the host (item, bool,
    nonzero) and no host data copied in (torch.tensor / Python numbers assigned into tensors)."""
    import importlib

    from torch.utils._python_dispatch import TorchDispatchMode

    mod = importlib.import_module("deepim_warp.refine")
    forbidden = {"_local_scalar_dense", "nonzero", "lift_fresh", "item", "is_nonzero"}
    seen: dict[str, int] = {}

    class Watch(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            name = func.__name__.split(".")[0]
            if name in forbidden:
                seen[name] = seen.get(name, 0) + 1
            return func(*args, **(kwargs or {}))

    def watched(fn):
        def run(*a, **k):
            with Watch():
                return fn(*a, **k)
        return run

    img, K, meshes, T0 = _mixed_scene(gen, "cpu", box, sphere)
    net = _sensitive(_net())
    monkeypatch.setattr(mod, "_refine_chunk", watched(mod._refine_chunk))
    refine(img, K, meshes, T0, iters=2, model=net)
    assert seen.get("nonzero", 0) > 0  # the default loop does sync: the watch sees it
    seen.clear()
    monkeypatch.setattr(mod, "_refine_static", watched(mod._refine_static))
    refine(img, K, meshes, T0, iters=2, model=net, cuda_graph=True)
    assert seen == {}


def test_cuda_graph_replays_new_inputs_and_sees_weight_changes(cuda_device, gen, box, sphere):
    import importlib

    mod = importlib.import_module("deepim_warp.refine")
    net = _sensitive(_net(device=cuda_device))
    img, K, meshes, T0 = _mixed_scene(gen, cuda_device, box, sphere)
    # float32 (bf16 is checked at the end): the replay must give the eager default path's result on the same
    # inputs; a replay that read stale inputs or weights would be off by the 1 cm / 0.01 changes below.
    kw = dict(iters=2, model=net, return_history=True, amp=False)
    refine(img, K, meshes, T0, cuda_graph=True, **kw)  # capture
    # New poses, a new image and a new light in the same shapes: one graph, replayed on the new inputs.
    T1 = T0.clone()
    T1[:, 0, 3] += 0.01
    img1 = _image(gen, device=cuda_device)

    light = Light(direction=(0.3, -0.2, -1.0), ambient=0.4)
    _assert_same_refinement(refine(img1, K, meshes, T1, cuda_graph=True, light=light, **kw),
                            refine(img1, K, meshes, T1, light=light, **kw), scale=20)
    assert len(mod._graphs[net]) == 1
    with torch.no_grad():  # weights changed in place (load_state_dict does this): the replay reads them
        net.trans_head.bias.add_(0.01)
    _assert_same_refinement(refine(img, K, meshes, T0, cuda_graph=True, **kw), refine(img, K, meshes, T0, **kw),
                            scale=20)
    assert len(mod._graphs[net]) == 1
    refine(img[None].expand(2, -1, -1, -1), K, meshes[:2], T0[:2], cuda_graph=True, **kw)  # another shape
    assert len(mod._graphs[net]) == 2
    prof: dict[str, float] = {}
    refine(img, K, meshes, T0, cuda_graph=True, profile=prof, **kw)
    assert prof["graph"] > 0 and prof["prepare"] > 0
    kw["amp"] = True  # bf16 autocast, captured as a graph of its own, stays close to the eager bf16 path
    T_bf16 = refine(img, K, meshes, T0, cuda_graph=True, **kw)[0]
    torch.testing.assert_close(T_bf16, refine(img, K, meshes, T0, **kw)[0], rtol=0, atol=5e-3)


def test_cuda_graph_of_the_space_to_depth_conv1_is_its_own_and_agrees(cuda_device, gen, box, sphere):
    import importlib

    mod = importlib.import_module("deepim_warp.refine")
    net = _sensitive(_net(device=cuda_device))
    img, K, meshes, T0 = _mixed_scene(gen, cuda_device, box, sphere)
    kw = dict(iters=2, model=net, return_history=True, amp=False)
    want = refine(img, K, meshes, T0, cuda_graph=True, **kw)
    net.conv1_space_to_depth = True  # another computation: captured anew, not replayed from the first graph
    try:
        _assert_same_refinement(refine(img, K, meshes, T0, cuda_graph=True, **kw), want, scale=20)
        assert len(mod._graphs[net]) == 2
    finally:
        net.conv1_space_to_depth = False


# --------------------------------------------------------------------------------------------------------------
# bad input


def _nan_light():
    from deepim_warp.render import Light

    return Light(ambient=torch.tensor([0.5, float("nan"), 0.5]))


def _bad_cases():
    ok = {"image": torch.rand(3, H, W), "K": _K(), "mesh": None, "pose0": _poses([(0, 0, 0.5)] * 3), "iters": 1}
    K0 = _K().clone()
    K0[0, 0] = 0.0
    T_nan = ok["pose0"].clone()
    T_nan[1, 0, 3] = float("nan")
    T_skew = ok["pose0"].clone()
    T_skew[0, :3, :3] *= 1.5
    return [
        ("image", {"image": torch.rand(H, W)}, ShapeError),
        ("image", {"image": torch.rand(2, 3, H, W)}, ShapeError),  # 2 images for 3 objects
        ("image", {"image": torch.rand(4, H, W)}, ShapeError),
        ("image", {"image": torch.rand(3, H, W) * 2}, ValueError),
        ("image", {"image": torch.full((3, H, W), float("nan"))}, ValueError),
        ("image", {"image": torch.zeros(3, H, W, dtype=torch.int16)}, TypeError),
        ("image", {"image": "image.png"}, TypeError),
        ("image", {"image": torch.rand(3, 0, 0)}, ShapeError),
        ("image", {"image": [[[0.5] * W] * H] * 4}, ShapeError),  # a nested list of the wrong shape
        ("image", {"image": np.zeros((0, 3, H, W), np.float32)}, ShapeError),
        ("K", {"K": K0}, ValueError),
        ("K", {"K": _K()[:2]}, ShapeError),
        ("K", {"K": _K().expand(2, 3, 3)}, ShapeError),
        ("pose0", {"pose0": T_nan}, ValueError),
        ("pose0", {"pose0": T_skew}, ValueError),
        ("pose0", {"pose0": torch.eye(4)[:3]}, ShapeError),
        ("pose0", {"pose0": torch.eye(4, dtype=torch.int64)}, TypeError),
        ("pose0", {"pose0": [[1.0, 0, 0, 0]] * 4}, TypeError),
        ("mesh", {"mesh": "two"}, TypeError),
        ("mesh", {"mesh": "two boxes"}, ShapeError),  # a list of 2 meshes for 3 poses
        ("iters", {"iters": 0}, ValueError),
        ("iters", {"iters": 2.0}, TypeError),
        ("batch_size", {"batch_size": 0}, ValueError),
        ("image_ids", {"image_ids": torch.tensor([0, 1, 0])}, ValueError),
        ("image_ids", {"image_ids": torch.tensor([0, 0])}, ShapeError),
        ("layout", {"layout": "NCHW"}, ValueError),
        ("obj_idx", {"obj_idx": torch.zeros(2, dtype=torch.int64)}, ShapeError),
        ("obj_idx", {"obj_idx": torch.tensor([0, 0, 1])}, ValueError),  # the model has 1 object
        ("obj_idx", {"obj_idx": torch.tensor([-1, 0, 0])}, ValueError),
        ("K_per", {"K_per": "camera"}, ValueError),
        ("K", {"K": _K().expand(3, 3, 3), "K_per": "image"}, ShapeError),  # 1 image
        ("image_ids", {"image_ids": torch.zeros(3)}, TypeError),
        ("mode", {"mode": "euler"}, ValueError),
        ("light", {"light": "sun"}, TypeError),
        ("^light.ambient: expected finite values", {"light": _nan_light()}, ValueError),  # rendered NaN
        ("profile", {"profile": []}, TypeError),
        ("cuda_graph", {"cuda_graph": "yes"}, TypeError),
        ("cuda_graph", {"cuda_graph": 0}, TypeError),
        ("^amp: expected a bool, got 'no'$", {"amp": "no"}, TypeError),  # was taken as True (autocast)
        ("^amp: expected a bool, got 0$", {"amp": 0}, TypeError),
        ("^return_history: expected a bool, got 'no'$", {"return_history": "no"}, TypeError),
        ("device", {"device": "tpu"}, ValueError),
        # the meta device: torch's "Tensor.item() cannot be called on meta tensors", or for an input on it a
        # model "on cpu but refine computes on meta; move it with model.to('meta')"
        ("^device: expected the CPU or a CUDA device", {"device": "meta"}, ValueError),
        # another device torch knows of: torch's or warp's own error (load_model's "PyTorch is not linked with
        # support for mps devices" here; warp's "Unsupported Torch device type mps" on a Mac)
        ("^device: expected the CPU or a CUDA device, got mps$", {"device": "mps"}, ValueError),
        ("^device: expected the CPU or a CUDA device, got xpu$", {"device": torch.device("xpu")}, ValueError),
        ("^image: expected a tensor on the CPU or a CUDA device, got one on the meta device",
         {"image": torch.rand(3, H, W, device="meta")}, ValueError),
        ("^pose0: expected a tensor on the CPU or a CUDA device, got one on the meta device",
         {"pose0": ok["pose0"].to("meta")}, ValueError),
        ("^K: expected a tensor on the CPU or a CUDA device, got one on the meta device",
         {"K": _K().to("meta")}, ValueError),
        ("^obj_idx: expected a tensor on the CPU or a CUDA device, got one on the meta device",
         {"obj_idx": torch.zeros(3, dtype=torch.long, device="meta")}, ValueError),
        ("^model: its weights are on the meta device", {"model": "meta"}, ValueError),
    ], ok


def test_device_cpu_0_is_the_cpu(box):
    # was "model: its weights are on cpu but refine computes on cpu:0; move it with model.to('cpu:0')"
    ok = {"image": torch.rand(3, H, W), "K": _K(), "mesh": box, "pose0": _pose(), "iters": 1, "model": _net()}
    want = refine(**ok)
    for dev in ("cpu:0", torch.device("cpu", 0)):
        torch.testing.assert_close(refine(**ok, device=dev), want, rtol=0, atol=0)


@pytest.mark.parametrize("index", range(len(_bad_cases()[0])))
def test_bad_inputs_raise_naming_the_argument(index, box):
    cases, ok = _bad_cases()
    name, change, exc = cases[index]
    kwargs = {**ok, "mesh": box, **change}
    if isinstance(kwargs["mesh"], str) and kwargs["mesh"] == "two boxes":
        kwargs["mesh"] = [box, box]
    kwargs["model"] = _net().to("meta") if kwargs.get("model") == "meta" else _net()
    with pytest.raises(exc, match=name):
        refine(**kwargs)


# --------------------------------------------------------------------------------------------------------------
# CUDA


def test_cuda_paths_agree(cuda_device, gen, box, sphere, tmp_path):
    import warp as wp

    img = _image(gen)
    T0 = _poses([(0.0, 0.0, 0.5), (0.03, 0.0, 0.55)])
    net_gpu = _sensitive(_net(device=cuda_device))
    # CPU inputs, model on the GPU: refine computes there and returns on pose0's device.
    got = refine(img, _K(), [box, sphere], T0, iters=2, model=net_gpu, amp=False)
    assert got.device == T0.device
    # CUDA inputs: the result stays on CUDA.
    got_cuda = refine(img.to(cuda_device), _K(cuda_device), [box, sphere], T0.to(cuda_device), iters=2,
                      model=net_gpu, amp=False)
    assert got_cuda.device.type == "cuda"
    torch.testing.assert_close(got_cuda.cpu(), got, rtol=0, atol=1e-6)
    assert (got - T0).abs().max() > 1e-4
    # bf16 autocast (the CUDA default) stays close to float32.
    got_bf16 = refine(img.to(cuda_device), _K(cuda_device), [box, sphere], T0.to(cuda_device), iters=2,
                      model=net_gpu)
    torch.testing.assert_close(got_bf16.cpu(), got, rtol=0, atol=5e-3)
    # A weights file loaded onto CUDA runs channels_last (as the benchmark's figures assume), same result.
    path = save_model(net_gpu, tmp_path / "net.safetensors")
    got_path = refine(img.to(cuda_device), _K(cuda_device), [box, sphere], T0.to(cuda_device), iters=2,
                      model=path, amp=False)
    torch.testing.assert_close(got_path.cpu(), got, rtol=0, atol=1e-4)
    from deepim_warp.refine import _load_cached

    loaded = _load_cached(path, got_path.device)
    assert loaded.encoder["conv1"].weight.is_contiguous(memory_format=torch.channels_last)
    if wp.is_cpu_available():  # a CUDA-only warp build cannot run the CPU side
        want = refine(img, _K(), [box, sphere], T0, iters=2, model=_sensitive(_net()))
        torch.testing.assert_close(got, want, rtol=0, atol=1e-4)
    with pytest.raises(ValueError, match="model"):
        refine(img, _K(), box, T0[0], iters=1, model=_net(), device=cuda_device)


def test_the_origin_offset_benchmark_moves_only_the_frame(tmp_path, monkeypatch, bundle):
    """benchmarks/origin_offset.py re-expresses each scene in a mesh frame whose origin is moved: the initial
    poses' errors on the same physical points stay what they were (the scenes are the same), and the JSON is
    complete."""
    import importlib.util
    import json
    import sys
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("origin_offset",
                                                  Path(__file__).parents[1] / "benchmarks" / "origin_offset.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "o.json"
    monkeypatch.setattr(sys, "argv", ["origin_offset.py", "--assets", str(bundle), "--n", "3", "--offsets-cm",
                                      "0,30", "--iters", "1", "--json", str(out)])
    module.main()
    assert torch.is_grad_enabled()  # (it turned gradients off for the whole process: later tests failed)
    got = json.loads(out.read_text())
    assert got["complete"] and [r["offset_cm"] for r in got["rows"]] == [0.0, 30.0]
    a, b = got["rows"]
    assert a["scenes"] == b["scenes"] == 3
    assert abs(a["initial_mean_add_cm"] - b["initial_mean_add_cm"]) < 1e-4
    assert a["mean_add_cm"] != b["mean_add_cm"]  # the refiner did see another frame
    monkeypatch.setattr(sys, "argv", ["origin_offset.py", "--direction", "0,0,0"])
    with pytest.raises(SystemExit):
        module.main()
