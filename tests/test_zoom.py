"""Tests of deepim_warp.zoom: the zoom box (paper eq. 1), crop intrinsics and the resampling."""

from __future__ import annotations

import math

import pytest
import torch

from deepim_warp.checks import ShapeError
from deepim_warp.zoom import ZoomResult, crop_intrinsics, zoom, zoom_box

H, W = 48, 64


def _K(B: int, device, dtype=torch.float64, f=60.0, cx=31.5, cy=23.5) -> torch.Tensor:
    K = torch.tensor([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]], dtype=dtype, device=device)
    return K.expand(B, 3, 3).clone()


def _T(t, device, dtype=torch.float64) -> torch.Tensor:
    t = torch.as_tensor(t, dtype=dtype, device=device).reshape(-1, 3)
    T = torch.eye(4, dtype=dtype, device=device).repeat(t.shape[0], 1, 1)
    T[:, :3, 3] = t
    return T


def _rect_mask(B, device, rects, size=(H, W)) -> torch.Tensor:
    """Masks with the pixel rectangles ``(u0, v0, u1, v1)`` (inclusive) set; None leaves one empty."""
    m = torch.zeros(B, 1, *size, device=device)
    for b, r in enumerate(rects):
        if r is not None:
            u0, v0, u1, v1 = r
            m[b, 0, v0 : v1 + 1, u0 : u1 + 1] = 1.0
    return m


def _project(T, K):
    p = K @ T[:, :3, 3:]
    return p[:, 0, 0] / p[:, 2, 0], p[:, 1, 0] / p[:, 2, 0]


def test_zoom_box_known_answer(device):
    """Eq. 1 by hand: centre (31.5, 23.5); mask columns 20..39 -> edges 19.5, 39.5; rows 20..25 -> 19.5, 25.5."""
    K = _K(1, device)
    T = _T([0.0, 0.0, 1.0], device)
    mask = _rect_mask(1, device, [(20, 20, 39, 25)])
    box = zoom_box(mask, T, K, lam=1.4, aspect=4 / 3)
    x_dist = max(abs(19.5 - 31.5), abs(39.5 - 31.5))  # 12
    y_dist = max(abs(19.5 - 23.5), abs(25.5 - 23.5))  # 4
    width = max(x_dist, y_dist * 4 / 3) * 2 * 1.4
    height = max(x_dist / (4 / 3), y_dist) * 2 * 1.4
    want = torch.tensor(
        [[31.5 - width / 2, 23.5 - height / 2, 31.5 + width / 2, 23.5 + height / 2]], dtype=torch.float64
    )
    torch.testing.assert_close(box.cpu(), want, rtol=0, atol=1e-9)


def test_zoom_box_from_bounds_is_the_known_answer(device):
    """The same eq. 1 by hand with the rendered object's bounds given directly (rend_bounds), alone and with an
    observed mask that widens the box."""
    K = _K(1, device)
    T = _T([0.0, 0.0, 1.0], device)
    bounds = torch.tensor([[19.5, 19.5, 39.5, 25.5]], dtype=torch.float64, device=device)
    box = zoom_box(None, T, K, lam=1.4, aspect=4 / 3, rend_bounds=bounds)
    torch.testing.assert_close(box, zoom_box(_rect_mask(1, device, [(20, 20, 39, 25)]), T, K, aspect=4 / 3),
                               rtol=0, atol=1e-12)
    x_dist, y_dist = 12.0, 4.0
    width = max(x_dist, y_dist * 4 / 3) * 2 * 1.4
    torch.testing.assert_close(box[0, 2] - box[0, 0], torch.tensor(width, dtype=torch.float64, device=device))
    wide = zoom_box(None, T, K, mask_obs=_rect_mask(1, device, [(5, 20, 39, 25)]), aspect=4 / 3,
                    rend_bounds=bounds)
    assert float(wide[0, 2] - wide[0, 0]) == pytest.approx(abs(4.5 - 31.5) * 2 * 1.4)  # x_dist 27 > 4 * 4 / 3


def test_zoom_box_contains_masks_centred_and_keeps_aspect(device, gen):
    B = 6
    K = _K(B, device)
    t = torch.cat([torch.rand(B, 2, generator=gen) * 0.2 - 0.1, 0.8 + torch.rand(B, 1, generator=gen)], dim=1)
    T = _T(t, device)
    rects_r, rects_o = [], []
    for _ in range(B):
        u0, v0 = torch.randint(0, W // 2, (2,), generator=gen).tolist()
        rects_r.append((u0, v0 % H, min(u0 + 10, W - 1), min(v0 % H + 7, H - 1)))
        u0, v0 = torch.randint(0, W // 2, (2,), generator=gen).tolist()
        rects_o.append((u0, v0 % H, min(u0 + 20, W - 1), min(v0 % H + 3, H - 1)))
    m_r = _rect_mask(B, device, rects_r)
    m_o = _rect_mask(B, device, rects_o)
    for aspect in (4 / 3, 1.0, 0.5):
        boxes = zoom_box(m_r, T, K, mask_obs=m_o, aspect=aspect)
        xc, yc = _project(T, K)
        torch.testing.assert_close((boxes[:, 0] + boxes[:, 2]) / 2, xc)
        torch.testing.assert_close((boxes[:, 1] + boxes[:, 3]) / 2, yc)
        bw, bh = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
        torch.testing.assert_close(bw / bh, torch.full_like(bw, aspect))
        for b in range(B):
            for u0, v0, u1, v1 in (rects_r[b], rects_o[b]):
                # The enlarged box holds the pixel extents of both masks with room to spare (lam > 1).
                assert boxes[b, 0] < u0 - 0.5 and boxes[b, 2] > u1 + 0.5
                assert boxes[b, 1] < v0 - 0.5 and boxes[b, 3] > v1 + 0.5


def test_zoom_box_is_vectorised_like_a_loop(device, gen):
    B = 5
    K = _K(B, device)
    T = _T(torch.cat([torch.rand(B, 2, generator=gen) * 0.1, torch.ones(B, 1)], 1), device)
    m = (torch.rand(B, 1, H, W, generator=gen) > 0.97).float().to(device)
    m_o = (torch.rand(B, 1, H, W, generator=gen) > 0.99).float().to(device)
    m_o[2] = 0  # one empty observed mask: ignored for that sample only
    boxes = zoom_box(m, T, K, mask_obs=m_o)
    for b in range(B):
        mo = m_o[b : b + 1] if m_o[b].any() else None
        one = zoom_box(m[b : b + 1], T[b : b + 1], K[b : b + 1], mask_obs=mo)
        torch.testing.assert_close(boxes[b : b + 1], one)


def test_zoom_box_observed_mask_enlarges(device):
    K, T = _K(1, device), _T([0.0, 0.0, 1.0], device)
    m_r = _rect_mask(1, device, [(28, 20, 35, 27)])
    m_o = _rect_mask(1, device, [(2, 20, 35, 27)])
    small = zoom_box(m_r, T, K)
    big = zoom_box(m_r, T, K, mask_obs=m_o)
    assert (big[0, 2] - big[0, 0]) > 2 * (small[0, 2] - small[0, 0])
    # x_dist = 31.5 - 1.5 = 30 from the observed mask's left edge.
    torch.testing.assert_close(big[0, 2] - big[0, 0], torch.tensor(30.0 * 2 * 1.4, dtype=big.dtype, device=device))


def test_zoom_box_empty_mask_fallback(device):
    K = _K(2, device)
    T = _T([[0.0, 0.0, 1.0], [0.05, 0.0, 1.0]], device)
    m = _rect_mask(2, device, [(28, 20, 35, 27), None])
    pts = torch.tensor([[-0.1, -0.05, 0.0], [0.1, 0.05, 0.0]], dtype=torch.float64, device=device)
    with pytest.raises(ValueError, match=r"mask_rend.*\[1\]"):
        zoom_box(m, T, K)
    boxes = zoom_box(m, T, K, fallback_points=pts)
    # Sample 1: points project to u in [31.5 - 3, 31.5 + 9], v in [23.5 - 3, 23.5 + 3], centre u = 34.5.
    x_dist, y_dist = 6.0, 3.0
    width = max(x_dist, y_dist * 4 / 3) * 2 * 1.4
    want = torch.tensor(
        [34.5 - width / 2, 23.5 - width * 3 / 8, 34.5 + width / 2, 23.5 + width * 3 / 8], dtype=torch.float64
    )
    torch.testing.assert_close(boxes[1].cpu(), want, rtol=0, atol=1e-9)
    # Sample 0 is unaffected by the fallback.
    torch.testing.assert_close(boxes[0:1], zoom_box(m[0:1], T[0:1], K[0:1]))
    # Per-sample fallback points work the same.
    boxes_b = zoom_box(m, T, K, fallback_points=pts.expand(2, -1, -1))
    torch.testing.assert_close(boxes, boxes_b)


def test_zoom_box_fallback_trusted_same_boxes(device):
    # Inside trusted() the fallback is taken without reading back which masks are empty: the same boxes.
    from deepim_warp.checks import trusted

    K = _K(3, device)
    T = _T([[0.0, 0.0, 1.0], [0.05, 0.0, 1.0], [-0.02, 0.01, 0.8]], device)
    m = _rect_mask(3, device, [(28, 20, 35, 27), None, None])
    pts = torch.tensor([[-0.1, -0.05, 0.0], [0.1, 0.05, 0.0], [0.0, 0.02, 0.03]], dtype=torch.float64,
                       device=device)
    want = zoom_box(m, T, K, fallback_points=pts, mask_obs=m)
    with trusted():
        got = zoom_box(m, T, K, fallback_points=pts, mask_obs=m)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    # Sample 1 and 2 did take the fallback: an empty mask without one makes a min_size box.
    assert (want[1:, 2] - want[1:, 0] > 8.0 * 4 / 3 + 1).all()


def test_zoom_box_fallback_points_behind_camera_raise(device):
    K, T = _K(1, device), _T([0.0, 0.0, 1.0], device)
    pts = torch.tensor([[0.0, 0.0, -2.0]], dtype=torch.float64, device=device)
    with pytest.raises(ValueError, match="fallback_points"):
        zoom_box(torch.zeros(1, 1, H, W, device=device), T, K, fallback_points=pts)


def test_zoom_box_tiny_object(device):
    K, T = _K(1, device), _T([0.0, 0.0, 1.0], device)
    m = _rect_mask(1, device, [(31, 23, 31, 23)])  # one pixel, right at the projected origin
    box = zoom_box(m, T, K, min_size=8.0)
    assert torch.isfinite(box).all()
    bw, bh = float(box[0, 2] - box[0, 0]), float(box[0, 3] - box[0, 1])
    assert min(bw, bh) >= 8.0 - 1e-9 and math.isclose(bw / bh, 4 / 3)
    out = zoom(torch.rand(1, 3, H, W, device=device, dtype=torch.float64), box, _K(1, device), out_size=(12, 16))
    assert torch.isfinite(out["image"]).all() and torch.isfinite(out.K_crop).all()


def test_zoom_box_bad_inputs(device):
    K, T = _K(1, device), _T([0.0, 0.0, 1.0], device)
    m = _rect_mask(1, device, [(20, 20, 30, 30)])
    with pytest.raises(ShapeError, match="T_co"):
        zoom_box(m, T[:, :3], K)
    with pytest.raises(ValueError, match="exactly one of the two, got both"):
        zoom_box(m, T, K, rend_bounds=torch.zeros(1, 4, device=device))
    with pytest.raises(ValueError, match="exactly one of the two, got neither"):
        zoom_box(None, T, K)
    with pytest.raises(ShapeError, match="rend_bounds"):
        zoom_box(None, T, K, rend_bounds=torch.zeros(1, 3, device=device))
    with pytest.raises(ShapeError, match="mask_rend"):
        zoom_box(m[:, 0], T, K)
    with pytest.raises(ShapeError, match="mask_obs"):
        zoom_box(m, T, K, mask_obs=m[..., :10])
    with pytest.raises(ValueError, match="T_co"):
        zoom_box(m, _T([0.0, 0.0, -1.0], device), K)
    with pytest.raises(ValueError, match="lam"):
        zoom_box(m, T, K, lam=0.0)


@pytest.mark.parametrize("name", ["lam", "aspect", "min_size"])
@pytest.mark.parametrize("value", [math.inf, math.nan, -1.0])
def test_zoom_box_rejects_non_finite_scalars(device, name, value):
    # lam = inf used to pass the "> 0" check and return infinite boxes (aspect = inf likewise): a box with
    # a finite size needs finite scalars.
    K, T = _K(1, device), _T([0.0, 0.0, 1.0], device)
    m = _rect_mask(1, device, [(20, 20, 30, 30)])
    with pytest.raises(ValueError, match=f"^{name}: expected a finite number > 0"):
        zoom_box(m, T, K, **{name: value})


def test_crop_intrinsics_identity_box(device):
    K = _K(2, device)
    boxes = torch.tensor([[-0.5, -0.5, W - 0.5, H - 0.5]] * 2, dtype=torch.float64, device=device)
    torch.testing.assert_close(crop_intrinsics(K, boxes, (H, W)), K)
    # Twice the resolution: fx doubles, the principal point moves as u' = 2 (u + 0.5) - 0.5.
    K2 = crop_intrinsics(K, boxes, (2 * H, 2 * W))
    torch.testing.assert_close(K2[:, 0, 0], 2 * K[:, 0, 0])
    torch.testing.assert_close(K2[:, 0, 2], 2 * (K[:, 0, 2] + 0.5) - 0.5)


def test_zoom_identity_box_reproduces_image(device, gen):
    img = torch.rand(2, 3, H, W, generator=gen, dtype=torch.float64).to(device)
    boxes = torch.tensor([[-0.5, -0.5, W - 0.5, H - 0.5]] * 2, dtype=torch.float64, device=device)
    out = zoom({"rgb": img, "depth": img[:, :1]}, boxes, out_size=(H, W))
    torch.testing.assert_close(out["rgb"], img)
    torch.testing.assert_close(out["depth"], img[:, :1])
    assert out.K_crop is None and isinstance(out, ZoomResult)


@pytest.mark.parametrize("image_kind", ["linear", "smooth"])
def test_point_projected_with_K_crop_lands_where_zoom_puts_it(device, gen, image_kind):
    """crop(p') == image(p): p = projection with K, p' = projection with K_crop of the same 3D points."""
    B, h, w = 3, 30, 40
    K = _K(B, device)
    boxes = torch.tensor(
        [[10.3, 8.1, 40.3, 30.6], [-3.0, -2.0, 21.0, 16.0], [5.0, 5.0, 5.0 + 4 * 7.7, 5.0 + 3 * 7.7]],
        dtype=torch.float64,
        device=device,
    )
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")

    def f(x, y):  # analytic image; bilinear interpolation is exact on the linear one
        if image_kind == "linear":
            return 0.1 + 0.011 * x + 0.007 * y
        return 0.5 + 0.4 * torch.sin(0.09 * x + 0.05 * y)

    img = f(u, v).expand(B, 3, H, W).to(device).contiguous()
    out = zoom(img, boxes, K, out_size=(h, w))
    crop = out["image"]
    # 3D points: random in front of the camera, projected with K_crop, kept where they hit the crop.
    pts = torch.cat([torch.rand(B, 200, 2, generator=gen, dtype=torch.float64) - 0.5,
                     1.0 + torch.rand(B, 200, 1, generator=gen, dtype=torch.float64)], -1).to(device)
    pc = pts @ out.K_crop.transpose(-1, -2)
    pf = pts @ K.transpose(-1, -2)
    uc, vc = pc[..., 0] / pc[..., 2], pc[..., 1] / pc[..., 2]
    uf, vf = pf[..., 0] / pf[..., 2], pf[..., 1] / pf[..., 2]
    # Sample the crop at (uc, vc) with align_corners=False pixel-centre coordinates.
    grid = torch.stack([(2 * uc + 1) / w - 1, (2 * vc + 1) / h - 1], -1).unsqueeze(1)
    got = torch.nn.functional.grid_sample(crop, grid, align_corners=False)[:, 0, 0]
    # Keep points whose bilinear taps stay inside both the crop and the original image.
    keep = (uc > 0) & (uc < w - 1) & (vc > 0) & (vc < h - 1) & (uf > 1) & (uf < W - 2) & (vf > 1) & (vf < H - 2)
    assert keep.sum() > 50
    want = f(uf, vf)
    tol = 1e-9 if image_kind == "linear" else 2e-2
    err = (got - want)[keep].abs().max()
    assert err < tol, err
    if image_kind == "linear":
        # A half-pixel slip in either mapping would show: the image changes by 0.011 per pixel.
        slip = (f(uf + 0.5, vf) - got)[keep].abs().min()
        assert slip > 1e-3


def test_zoom_pads_zeros_past_border(device):
    img = torch.ones(1, 3, H, W, dtype=torch.float64, device=device)
    # A box sticking out 16 px to the left and 12 px above, same scale as the image (1 px -> 1 px).
    box = torch.tensor([[-16.5, -12.5, 15.5, 11.5]], dtype=torch.float64, device=device)
    out = zoom({"rgb": img, "mask": img[:, :1], "depth": 2 * img[:, :1]}, box, out_size=(24, 32))
    for key, val in (("rgb", 1.0), ("mask", 1.0), ("depth", 2.0)):
        c = out[key]
        # Exact zeros up to the rounding of the sampling grid (a 1e-15 share of a neighbour pixel).
        assert (c[..., :12, :].abs() < 1e-9).all() and (c[..., :, :16].abs() < 1e-9).all(), key
        assert ((c[..., 12:, 16:] - val).abs() < 1e-9).all(), key


def test_zoom_depth_has_no_fake_edge_depths(device):
    depth = torch.zeros(1, 1, H, W, dtype=torch.float64, device=device)
    u = torch.arange(W, dtype=torch.float64, device=device)
    depth[0, 0, 15:35, 20:45] = 1.0 + 0.01 * u[20:45]  # a slanted plane, 1.2 .. 1.44 m
    box = torch.tensor([[13.3, 10.2, 53.3, 40.2]], dtype=torch.float64, device=device)
    out = zoom({"depth": depth, "bil": depth}, box, out_size=(75, 100), modes={"bil": "bilinear"})
    d = out["depth"]
    fg = d > 0
    assert fg.any()
    assert (d[fg] >= 1.2 - 1e-12).all() and (d[fg] <= 1.44 + 1e-12).all()
    # The silhouette is the nearest-sampled one.
    near = zoom(depth, box, out_size=(75, 100), modes={"image": "nearest"})["image"]
    assert torch.equal(fg, near > 0)
    # Inside, depth is smooth (bilinear), not stair-stepped like the nearest crop.
    assert torch.unique(d[fg]).numel() > 2 * torch.unique(near[near > 0]).numel()
    # Plain bilinear does create depths between background and surface (what the depth mode avoids).
    b = out["bil"]
    assert ((b > 0) & (b < 1.2 - 1e-3)).any()


def test_zoom_integer_and_bool_inputs_keep_dtype(device):
    inst = torch.zeros(1, 1, H, W, dtype=torch.int64, device=device)
    inst[0, 0, 10:20, 10:30] = 3
    inst[0, 0, 25:40, 30:60] = 7
    box = torch.tensor([[4.0, 4.0, 60.0, 46.0]], dtype=torch.float64, device=device)
    out = zoom({"instance": inst, "valid": inst > 0}, box, out_size=(42, 56))
    assert out["instance"].dtype == torch.int64 and out["valid"].dtype == torch.bool
    assert set(torch.unique(out["instance"]).tolist()) == {0, 3, 7}
    assert torch.equal(out["valid"], out["instance"] > 0)


def test_zoom_bad_inputs(device):
    img = torch.rand(1, 3, H, W, device=device)
    box = torch.tensor([[0.0, 0.0, 32.0, 24.0]], device=device)
    with pytest.raises(ValueError, match="boxes"):
        zoom(img, torch.tensor([[10.0, 0.0, 5.0, 24.0]], device=device))
    with pytest.raises(ShapeError, match="boxes"):
        zoom(img, box[0])
    with pytest.raises(ShapeError, match="mask"):
        zoom({"rgb": img, "mask": img[:, :1, :10]}, box)
    with pytest.raises(KeyError, match="modes"):
        zoom(img, box, modes={"depth": "nearest"})
    with pytest.raises(ValueError, match="modes"):
        zoom(img, box, modes={"image": "cubic"})
    with pytest.raises(ValueError, match="out_size"):
        zoom(img, box, out_size=(0, 10))
    with pytest.raises(ValueError, match="out_size"):
        zoom(img, box, out_size=(True, 10))  # a bool passed for 1


def test_zoom_gradcheck():
    img = torch.rand(1, 2, 6, 8, dtype=torch.float64, requires_grad=True)
    box = torch.tensor([[0.7, -1.2, 6.3, 3.0]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda x: zoom(x, box, out_size=(5, 7))["image"], (img,))
    dep = (torch.rand(1, 1, 6, 8, dtype=torch.float64) + 1).requires_grad_(True)
    assert torch.autograd.gradcheck(lambda x: zoom({"depth": x}, box, out_size=(5, 7))["depth"], (dep,))


def test_crop_of_a_render_is_the_render_at_K_crop(device):
    """Downsampling by 3 with box edges on pixel edges samples input pixel centres exactly, so the nearest
    crop of a full render must equal rendering straight into the crop with ``K_crop`` (same rays)."""
    from deepim_warp.mesh import make_box
    from deepim_warp.render import render

    mesh = make_box((0.1, 0.07, 0.05))
    Hf, Wf = 150, 210
    K = torch.tensor([[300.0, 0.0, 104.5], [0.0, 300.0, 74.5], [0.0, 0.0, 1.0]], device=device)
    c, s = math.cos(0.6), math.sin(0.6)
    T = torch.tensor([[c, 0, s, 0.01], [0, 1, 0, -0.02], [-s, 0, c, 0.5], [0, 0, 0, 1]], device=device)[None]
    T[0, :3, :3] = T[0, :3, :3] @ torch.tensor([[1, 0, 0], [0, 0.8, -0.6], [0, 0.6, 0.8]], device=device)
    full = render(mesh, T, K, (Hf, Wf))
    h, w = 30, 40
    box = torch.tensor([[40 - 0.5, 20 - 0.5, 40 - 0.5 + 3 * w, 20 - 0.5 + 3 * h]], device=device)
    out = zoom({"instance": full.instance, "depth": full.depth, "rgb": full.rgb}, box, K, out_size=(h, w),
               modes={"depth": "nearest"})
    direct = render(mesh, T, out.K_crop, (h, w))
    same = out["instance"] == direct.instance
    assert direct.mask.sum() > 200 and same.float().mean() > 0.995
    fg = same & (direct.instance > 0)
    torch.testing.assert_close(out["depth"][fg], direct.depth[fg], atol=1e-5, rtol=0)
    torch.testing.assert_close(out["rgb"][fg.expand_as(out["rgb"])], direct.rgb[fg.expand_as(direct.rgb)],
                               atol=1e-4, rtol=0)


def test_zoom_box_on_a_render_contains_the_object(device):
    """zoom_box on a rendered mask: the crop at K_crop shows the whole object, away from the border."""
    from deepim_warp.mesh import make_box
    from deepim_warp.render import render

    mesh = make_box((0.1, 0.07, 0.05))
    K = torch.tensor([[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]], device=device)
    T = torch.eye(4, device=device).repeat(2, 1, 1)
    T[:, :3, 3] = torch.tensor([[0.05, 0.03, 0.6], [-0.1, 0.0, 0.9]], device=device)
    full = render(mesh, T, K, (120, 160))
    boxes = zoom_box(full.mask, T, K, aspect=4 / 3)
    K_crop = crop_intrinsics(K, boxes, (48, 64))
    direct = render(mesh, T, K_crop, (48, 64))
    m = direct.mask[:, 0] > 0
    assert m.sum(dim=(1, 2)).min() > 100
    # lam = 1.4: nothing within 2 px of the crop border.
    assert not m[:, :2].any() and not m[:, -2:].any() and not m[:, :, :2].any() and not m[:, :, -2:].any()


def test_zoom_refuses_an_out_size_too_large_to_allocate():
    # out_size=(100000, 100000) went on to allocate an 80 GB sampling grid (torch's allocator error).
    img = torch.rand(1, 3, 16, 24)
    box = torch.tensor([[2.0, 2.0, 12.0, 10.0]])
    for call in (lambda: zoom(img, box, None, out_size=(100000, 100000)),
                 lambda: crop_intrinsics(torch.eye(3)[None], box, (100000, 100000))):
        with pytest.raises(ValueError, match=r"^out_size: expected \(h, w\) with each side at most 65536"):
            call()


def test_complex_inputs_nan_bounds_and_modes_that_are_not_a_mapping_are_named():
    # a complex image was cropped with its imaginary part dropped (a warning), a complex mask ended in "gt_cpu not
    # implemented for 'ComplexFloat'"; NaN / inf rend_bounds gave NaN / infinite boxes; modes="nearest" came to
    # dict()'s "dictionary update sequence element #0", an int key of images to "argument of type 'int' is not
    # iterable"
    from deepim_warp.checks import trusted

    img = torch.rand(2, 3, 24, 32)
    box = torch.tensor([[2.0, 2.0, 30.0, 23.0]] * 2)
    K = torch.tensor([[40.0, 0.0, 15.5], [0.0, 40.0, 11.5], [0.0, 0.0, 1.0]])
    T = torch.eye(4).repeat(2, 1, 1)
    T[:, 2, 3] = 1.0
    mask = torch.zeros(2, 1, 24, 32)
    mask[:, :, 5:15, 5:20] = 1.0
    bounds = torch.tensor([[4.5, 4.5, 19.5, 14.5]] * 2)
    with pytest.raises(TypeError, match=r"^images\['image'\]: expected a real tensor .*, got torch.complex64$"):
        zoom(img.to(torch.complex64), box)
    with pytest.raises(TypeError, match="^mask_rend: expected a real tensor"):
        zoom_box(mask.to(torch.complex64), T, K)
    with pytest.raises(TypeError, match="^mask_obs: expected a real tensor"):
        zoom_box(mask, T, K, mask_obs=mask.to(torch.complex64))
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="^rend_bounds: expected finite values"):
            zoom_box(None, T, K, rend_bounds=bounds * bad)
    with trusted():  # refine's and training's own bounds (finite, clipped) are not read back
        zoom_box(None, T, K, rend_bounds=bounds)
    with pytest.raises(TypeError, match=r"^modes: expected None or a mapping of image key to one of \('bilinear'"):
        zoom(img, box, modes="nearest")
    with pytest.raises(TypeError, match=r"^images: expected str keys, got \[3\]$"):
        zoom({3: img}, box)
