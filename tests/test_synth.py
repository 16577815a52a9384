"""Scene synthesis: masks, instances and depth agree; occlusion is real; pose noise follows the paper."""

from __future__ import annotations

import dataclasses
import math

import kornia
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from deepim_warp.training import synth
from deepim_warp.training.assets import load_assets
from deepim_warp.training.synth import SynthBatch, SynthConfig, draw_euler_noise, sample_pose_noise, synthesize
from scipy.spatial.transform import Rotation

from deepim_warp.geometry import angular_distance, rotation_matrix_to_euler
from deepim_warp.render import render

SIZE = (96, 128)


@pytest.fixture(scope="module")
def assets():
    return load_assets()  # the bundled demo assets: 5 train, 2 unseen YCB objects, 8 photos


def _batch(assets, seed=0, B=6, device="cpu", **kw) -> SynthBatch:
    cfg = SynthConfig(image_size=SIZE, **kw)
    return synthesize(assets, cfg, B, torch.Generator().manual_seed(seed), device)


# --------------------------------------------------------------------------------------------------------------
# the config


@pytest.mark.parametrize(
    ("field", "value"),
    [("style", "linemod"), ("split", "test"), ("image_size", (8, 8)), ("mask_dilation_max_px", 11),
     ("elevation_deg", (40.0, 10.0)), ("elevation_deg", (-100.0, 10.0)), ("translation_std", (0.1, -0.1, 0.1)),
     ("num_objects", (0, 3)), ("min_visible_fraction", 1.5), ("max_rotation_deg", 0.0),
     ("translation_noise", (0.01, 0.01)), ("blur_sigma", (2.0, 1.0)), ("target_names", ["ycb/025_mug"]),
     # a bool is no number (True passed for 1, False for 0)
     ("blur_prob", True), ("hue", False), ("elevation_deg", (False, 10.0)), ("translation_noise", (0.01, True, 0.05)),
     ("rotation_noise_deg", True), ("max_rotation_deg", True)],
)
def test_config_rejects_bad_fields_by_name(field, value):
    with pytest.raises(ValueError, match=field):
        SynthConfig(**{field: value})


@pytest.mark.parametrize(
    ("field", "value"),
    [("elevation_deg", (math.nan, 90.0)), ("translation_mean", (0.0, math.nan, 0.8)),
     ("translation_std", (0.1, math.inf, 0.1)), ("cluster_std", (math.nan, 0.1, 0.1)),
     ("rotation_noise_deg", math.nan), ("rotation_noise_deg", math.inf), ("translation_noise", (0.01, math.nan, 0.05)),
     ("focal_px", (math.nan, 1000.0)), ("principal_px", (math.inf, 1.0)), ("occluder_gap", (0.7, math.inf)),
     ("blur_sigma", (math.nan, 1.0)), ("depth_range", (0.4, math.nan))],
)
def test_config_rejects_non_finite_numbers_by_name(field, value):
    # NaN passes every comparison-based range check (nan < lo is False): a NaN noise std made non-finite T_init
    with pytest.raises(ValueError, match=field):
        SynthConfig(**{field: value})


def test_config_defaults_are_the_papers():
    c = SynthConfig()
    assert c.rotation_noise_deg == 15.0 and c.max_rotation_deg == 45.0
    assert c.translation_noise == (0.01, 0.01, 0.05) and c.mask_dilation_max_px == 10
    assert c.num_objects == (3, 8) and c.style == "ycb" and c.slots == 2
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.style = "occlusion"
    docs = c.field_docs()
    assert set(docs) == {f.name for f in dataclasses.fields(c)} and "occluder" in docs["style"]
    K = SynthConfig(image_size=(240, 320)).intrinsics()
    assert K[0, 0] == pytest.approx(1066.778 / 2) and K[0, 2] == pytest.approx((312.9869 + 0.5) / 2 - 0.5)


# --------------------------------------------------------------------------------------------------------------
# the batch


@pytest.mark.parametrize("style", ["ycb", "occlusion"])
def test_masks_instances_and_depth_agree(assets, style):
    b = _batch(assets, style=style, B=6)
    B, (H, W) = 6, SIZE
    N = SynthConfig(style=style).slots
    assert b.image.shape == (B, 3, H, W) and b.mask.shape == b.depth.shape == b.instance.shape == (B, 1, H, W)
    assert b.mesh_ids.shape == (B, N) and b.poses.shape == (B, N, 4, 4) and b.K.shape == (B, 3, 3)
    assert b.image.min() >= 0 and b.image.max() <= 1
    fg = b.instance > 0
    assert torch.equal(fg, b.depth > 0)  # an object wherever there is depth, and only there
    assert torch.equal(b.mask_visible.bool(), b.instance == 1)  # the target's visible part is instance 1
    assert torch.equal(b.target, b.mesh_ids[:, 0])
    # every drawn instance is a filled slot, and depth at each instance lies within that object's extent
    for i in range(B):
        for s in b.instance[i].unique().tolist():
            if s == 0:
                continue
            assert b.mesh_ids[i, s - 1] >= 0
            z = b.depth[i][b.instance[i] == s]
            zc, r = b.poses[i, s - 1, 2, 3], assets.meshes[b.mesh_ids[i, s - 1]].vertices.norm(dim=1).max()
            assert z.min() >= zc - r - 1e-4 and z.max() <= zc + r + 1e-4
    # the observed mask: the visible mask dilated by the drawn radius, never more
    assert (b.mask >= b.mask_visible).all()
    for i in range(B):
        r = int(b.dilation_px[i])
        assert 0 <= r <= 10
        bound = F.max_pool2d(b.mask_visible[i : i + 1], 2 * r + 1, 1, r)  # square of half-side r
        assert (b.mask[i : i + 1] <= bound).all()
        if r == 0:
            assert torch.equal(b.mask[i], b.mask_visible[i])
        elif b.mask_visible[i].sum() > 0:
            assert b.mask[i].sum() > b.mask_visible[i].sum()


def test_visible_fraction_matches_rendering_the_target_alone(assets):
    b = _batch(assets, style="ycb", B=6, seed=3)
    alone = render(assets.mesh_set, b.T_gt[:, None], b.K, SIZE, mesh_ids=b.target[:, None])
    full = alone.mask.sum((1, 2, 3))
    torch.testing.assert_close(b.visible_fraction, b.mask_visible.sum((1, 2, 3)) / full)
    assert (b.visible_fraction >= SynthConfig().min_visible_fraction).all()


def test_ycb_scenes_really_occlude_the_target(assets):
    b = _batch(assets, style="ycb", B=16, seed=1)
    assert (b.mesh_ids[:, 0] >= 0).all() and (b.mesh_ids[:, 0] != b.mesh_ids[:, 1]).all()
    assert (b.mesh_ids[:, 1] >= 0).float().mean() > 0.7  # occluders are dropped only when they hide too much
    occluded = b.visible_fraction < 0.999
    assert occluded.float().mean() > 0.5, b.visible_fraction
    assert (b.visible_fraction > 0).all()
    # the occluder sits in front of the target (closer to the camera)
    assert (b.poses[:, 1, 2, 3] < b.poses[:, 0, 2, 3]).float().mean() > 0.8
    single = _batch(assets, style="single", B=4, seed=1)
    torch.testing.assert_close(single.visible_fraction, torch.ones(4))


def test_an_occluder_hidden_behind_a_removed_one_is_removed_too(monkeypatch):
    """Hand-made scene: a large box far away (the target), a box in front covering it, and a nearer box that
    covers that one wherever the target is. The scene hides the whole target, so every object in front of it
    must go: the middle box too, though the scene's z-buffer never shows it over the target."""
    from deepim_warp.training.assets import Assets

    from deepim_warp.mesh import make_box

    meshes = [make_box((0.4, 0.4, 0.4), n_points=10), make_box((0.3, 0.3, 0.3), n_points=10),
              make_box((0.22, 0.22, 0.22), n_points=10)]
    assets = Assets(meshes=meshes, names=["t", "b", "a"], splits=["train"] * 3, sources=["box"] * 3,
                    diameters=torch.tensor([m.diameter for m in meshes]), backgrounds=torch.zeros(0, 3, 64, 64,
                    dtype=torch.uint8), background_names=[], background_sources=[], manifest={})
    K = torch.tensor([[100.0, 0, 31.5], [0, 100.0, 31.5], [0, 0, 1]], dtype=torch.float64)[None]
    T = torch.eye(4, dtype=torch.float64).repeat(1, 3, 1, 1)
    T[0, :, 2, 3] = torch.tensor([2.0, 1.5, 1.0], dtype=torch.float64)  # target, middle box, near box
    ids = torch.tensor([[0, 1, 2]])
    monkeypatch.setattr(synth, "_scene_layout", lambda *a: (ids, T, K))
    cfg = SynthConfig(style="occlusion", num_objects=(3, 3), image_size=(64, 64))
    # the premise, checked by rendering: the middle box covers the target, and shows nowhere over it in the scene
    alone = render(assets.mesh_set, T[:, :1].float(), K.float(), (64, 64), mesh_ids=ids[:, :1]).instance == 1
    two = render(assets.mesh_set, T[:, :2].float(), K.float(), (64, 64), mesh_ids=ids[:, :2]).instance
    three = render(assets.mesh_set, T.float(), K.float(), (64, 64), mesh_ids=ids).instance
    assert alone.sum() > 100 and (two[alone] == 2).all() and not (three[alone] == 2).any()
    b = synthesize(assets, cfg, 1, torch.Generator().manual_seed(0))
    assert b.mesh_ids.tolist() == [[0, -1, -1]]
    assert torch.equal(b.mask_visible.bool(), alone) and b.visible_fraction.item() == 1.0


def test_occlusion_scenes_hold_three_to_eight_objects(assets):
    b = _batch(assets, style="occlusion", B=12, seed=2, num_objects=(3, 5))
    n = (b.mesh_ids >= 0).sum(1)
    # scenes that hid too much of the target dropped its occluders; all others keep 3..5 objects
    assert ((n >= 1) & (n <= 5)).all() and (n >= 3).float().mean() > 0.5
    assert b.mesh_ids.shape[1] == 5 and (b.mesh_ids == -1).any()  # empty slots are -1
    for row in b.mesh_ids.tolist():
        ids = [i for i in row if i >= 0]
        assert len(ids) == len(set(ids))  # no object twice in one scene (the split has enough)


@pytest.mark.parametrize("style", ["ycb", "single", "occlusion"])
def test_the_scene_render_is_a_fresh_render_of_the_final_scene(assets, style):
    # Two-slot scenes are shaded from the visibility pass's z-buffers (the scene's, or its target's alone
    # where the occluder was removed); they must be what rendering the final scene afresh gives.
    b = _batch(assets, style=style, B=8, seed=5, min_visible_fraction=0.7)
    if style == "ycb":
        assert (b.mesh_ids[:, 1] < 0).any() and (b.mesh_ids[:, 1] >= 0).any()  # both cases are in the batch
    fresh = render(assets.mesh_set, b.poses, b.K, SIZE, mesh_ids=b.mesh_ids)
    assert torch.equal(b.instance, fresh.instance)
    assert torch.equal(b.depth, fresh.depth)


def test_one_render_call_per_batch(assets, monkeypatch):
    calls = []
    real = synth.render

    def counting(*args, **kw):
        calls.append(kw["mesh_ids"].shape)
        return real(*args, **kw)

    monkeypatch.setattr(synth, "render", counting)
    _batch(assets, style="occlusion", B=4)
    assert calls == [torch.Size([4, 8])]


def test_seed_reproduces_a_batch_exactly(assets):
    a = _batch(assets, seed=7, style="occlusion", B=4)
    b = _batch(assets, seed=7, style="occlusion", B=4)
    c = _batch(assets, seed=8, style="occlusion", B=4)
    for f in dataclasses.fields(SynthBatch):
        assert torch.equal(getattr(a, f.name), getattr(b, f.name)), f.name
    assert not torch.equal(a.image, c.image) and not torch.equal(a.T_gt, c.T_gt)


def test_training_split_never_draws_an_unseen_object(assets):
    unseen = set(assets.indices("unseen").tolist())
    assert unseen
    g = torch.Generator().manual_seed(0)
    cfg = SynthConfig(style="occlusion", image_size=(32, 32))
    seen_ids = set()
    for _ in range(6):
        ids = synthesize(assets, cfg, 8, g).mesh_ids
        seen_ids |= set(ids[ids >= 0].tolist())
    assert seen_ids and not seen_ids & unseen
    assert seen_ids == set(assets.indices("train").tolist())  # and every training object does appear
    ids = synthesize(assets, dataclasses.replace(cfg, split="unseen", style="ycb"), 8, g).mesh_ids
    assert set(ids[ids >= 0].tolist()) <= unseen


def test_target_names_restrict_the_targets(assets):
    b = _batch(assets, B=5, target_names=("ycb/025_mug",))
    assert (b.target == assets.index("025_mug")).all()
    with pytest.raises(ValueError, match="target_names"):
        _batch(assets, B=2, target_names=("ycb/013_apple",))  # unseen, not in the train split


def test_rotations_respect_the_elevation_range(assets):
    cfg = SynthConfig(style="single", image_size=(32, 32), elevation_deg=(30.0, 60.0))
    b = synthesize(assets, cfg, 32, torch.Generator().manual_seed(4))
    R, t = b.T_gt[:, :3, :3].double(), b.T_gt[:, :3, 3].double()
    d_obj = (R.transpose(1, 2) @ (-t / t.norm(dim=1, keepdim=True))[..., None])[..., 0]
    elevation = torch.rad2deg(torch.asin(d_obj[:, 2]))
    assert elevation.min() >= 30 - 1e-3 and elevation.max() <= 60 + 1e-3
    assert elevation.max() - elevation.min() > 15  # spread over the band, not one value
    # translations: centres project inside the image margin
    uv = (b.K @ b.T_gt[:, :3, 3:])[..., 0]
    u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    assert (u >= 0.1 * 32 - 0.5 - 1e-3).all() and (u <= 0.9 * 32 - 0.5 + 1e-3).all()
    assert (v >= 0.1 * 32 - 0.5 - 1e-3).all() and (v <= 0.9 * 32 - 0.5 + 1e-3).all()


def test_backgrounds_photo_and_procedural(assets):
    photo = _batch(assets, B=4, photo_background_prob=1.0, style="single")
    proc = _batch(assets, B=8, photo_background_prob=0.0, style="single", seed=5)
    assert (photo.background_kind == -1).all() and (proc.background_kind >= 0).all()
    assert len(proc.background_kind.unique()) > 1
    for b in (photo, proc):
        bg = (b.instance == 0).expand(-1, 3, -1, -1)
        for i in range(b.image.shape[0]):
            assert b.image[i][bg[i]].std() > 0.02  # textured, not a flat fill


def test_bad_arguments_name_themselves(assets):
    cfg = SynthConfig(image_size=SIZE)
    with pytest.raises(TypeError, match="generator"):
        synthesize(assets, cfg, 2, None)
    with pytest.raises(ValueError, match="batch_size"):
        synthesize(assets, cfg, 0, torch.Generator())
    with pytest.raises(TypeError, match="config"):
        synthesize(assets, {"style": "ycb"}, 2, torch.Generator())
    with pytest.raises(TypeError, match="assets"):
        synthesize([], cfg, 2, torch.Generator())


def test_integer_settings_refuse_bools_and_take_numpy_ints():
    # a bool passed these checks (True is an int): draw_euler_noise then failed inside torch.randn with a
    # TypeError that named no argument, and the config kept (True, 3) as its object count
    with pytest.raises(ValueError, match="^n:"):
        draw_euler_noise(True, 15.0, torch.Generator())
    with pytest.raises(ValueError, match="^num_objects"):
        SynthConfig(num_objects=(True, 3))
    # numpy integers are taken, stored as Python ints
    cfg = SynthConfig(num_objects=(np.int64(1), np.int64(3)), image_size=(np.int64(64), 96))
    assert cfg.num_objects == (1, 3) and all(type(v) is int for v in cfg.num_objects + cfg.image_size)
    assert draw_euler_noise(np.int64(2), 15.0, torch.Generator()).shape == (2, 3)


# --------------------------------------------------------------------------------------------------------------
# pose noise (paper 4.1)


def test_euler_noise_before_rejection_has_std_15_degrees():
    n = 5000
    noise = torch.rad2deg(draw_euler_noise(n, 15.0, torch.Generator().manual_seed(0)))
    # the standard error of a standard deviation is sigma / sqrt(2 n): 1 % here; allow 4 of them
    torch.testing.assert_close(noise.std(0), torch.full((3,), 15.0, dtype=torch.float64), rtol=0.04, atol=0)
    assert noise.mean(0).abs().max() < 4 * 15 / math.sqrt(n)


def _random_poses(n, seed):
    T = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    T[:, :3, :3] = torch.from_numpy(Rotation.random(n, random_state=seed).as_matrix())
    T[:, :3, 3] = torch.tensor([0.05, -0.02, 0.8], dtype=torch.float64)
    return T.float()


def test_pose_noise_statistics():
    n, cfg = 5000, SynthConfig()
    T_gt = _random_poses(n, 0)
    T = sample_pose_noise(T_gt, cfg, torch.Generator().manual_seed(1))
    assert T.shape == (n, 4, 4) and T.dtype == torch.float32
    ang = torch.rad2deg(angular_distance(T[:, :3, :3], T_gt[:, :3, :3]).double())
    assert ang.max() <= 45.0 + 1e-3
    assert ang.mean() > 15  # noise, not a copy of the ground truth
    dt = (T[:, :3, 3] - T_gt[:, :3, 3]).double()
    torch.testing.assert_close(dt.std(0), torch.tensor([0.01, 0.01, 0.05], dtype=torch.float64), rtol=0.05, atol=0)
    assert (dt.mean(0).abs() < 4 * torch.tensor([0.01, 0.01, 0.05]) / math.sqrt(n)).all()


def test_pose_noise_matches_an_independent_rejection_sampler():
    """Around the identity the accepted Euler noise is the Euler angles of the initial rotation; compare its
    per-angle spread with scipy's rotations under the same rejection rule."""
    n = 6000
    T = sample_pose_noise(torch.eye(4).repeat(n, 1, 1), SynthConfig(), torch.Generator().manual_seed(2))
    ours = torch.rad2deg(rotation_matrix_to_euler(T[:, :3, :3]).double()).numpy()
    rng = np.random.default_rng(0)
    draws = rng.normal(0, 15, (4 * n, 3))
    keep = Rotation.from_euler("xyz", draws, degrees=True).magnitude() <= math.radians(45)
    ref = draws[keep][:n]
    assert 0.9 < keep.mean() < 0.99  # the rejection is real (about 3 % are redrawn)
    np.testing.assert_allclose(ours.std(0), ref.std(0), rtol=0.06)
    assert np.abs(ours).max() <= 45.0 + 1e-3


def test_pose_noise_redraw_bound_and_errors():
    cfg = SynthConfig(rotation_noise_deg=30.0, max_rotation_deg=20.0)
    T_gt = _random_poses(500, 3)
    T = sample_pose_noise(T_gt, cfg, torch.Generator().manual_seed(0))
    ang = torch.rad2deg(angular_distance(T[:, :3, :3], T_gt[:, :3, :3]).double())
    assert ang.max() <= 20.0 + 1e-3
    with pytest.raises(RuntimeError, match="max_rotation_deg"):
        sample_pose_noise(T_gt, SynthConfig(rotation_noise_deg=90.0, max_rotation_deg=0.01),
                          torch.Generator().manual_seed(0), max_rounds=3)
    with pytest.raises(ValueError, match="T_gt"):
        sample_pose_noise(torch.ones(2, 4, 4), cfg, torch.Generator())
    with pytest.raises(ValueError, match="T_gt"):
        sample_pose_noise(torch.eye(3)[None], cfg, torch.Generator())
    with pytest.raises(TypeError, match="config"):
        sample_pose_noise(T_gt, None, torch.Generator())


def test_pose_noise_is_device_independent_for_a_seed(device):
    T_gt = _random_poses(64, 5)
    a = sample_pose_noise(T_gt, SynthConfig(), torch.Generator().manual_seed(3))
    b = sample_pose_noise(T_gt.to(device), SynthConfig(), torch.Generator().manual_seed(3))
    assert b.device.type == device.type
    torch.testing.assert_close(a, b.cpu(), rtol=0, atol=0)

def test_colour_jitter_is_kornias_chain_where_nothing_saturates():
    # The one affine map per image against kornia's steps (brightness, contrast, the chroma scaled and
    # rotated in YUV), on colours that no step pushes out of [0, 1]; blur and noise off.
    cfg = SynthConfig(blur_prob=0.0, noise_std=0.0)
    img = 0.3 + 0.4 * torch.rand(5, 3, 16, 20, generator=torch.Generator().manual_seed(0))
    out = synth._augment(img, cfg, torch.Generator().manual_seed(1), torch.Generator().manual_seed(2))
    g = torch.Generator().manual_seed(1)
    u = lambda lo, hi: lo + (hi - lo) * torch.rand(5, generator=g)
    ref = kornia.enhance.adjust_brightness(img, u(-cfg.brightness, cfg.brightness))
    ref = kornia.enhance.adjust_contrast(ref, u(1 - cfg.contrast, 1 + cfg.contrast))
    sat = u(1 - cfg.saturation, 1 + cfg.saturation)[:, None, None]
    hue = u(-cfg.hue, cfg.hue)[:, None, None] * 2 * math.pi
    y, cu, cv = kornia.color.rgb_to_yuv(ref).unbind(1)
    cu, cv = sat * (cu * hue.cos() - cv * hue.sin()), sat * (cu * hue.sin() + cv * hue.cos())
    ref = kornia.color.yuv_to_rgb(torch.stack([y, cu, cv], 1))
    assert 0 < ref.min() and ref.max() < 1  # no clamp bound anywhere
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=0)
    # saturating inputs are clamped to [0, 1]; noise moves pixels and stays inside
    loud = synth._augment(torch.rand(5, 3, 16, 20) * 3 - 1, SynthConfig(noise_std=0.2), torch.Generator(),
                          torch.Generator())
    assert loud.min() >= 0 and loud.max() <= 1 and ((loud > 0) & (loud < 1)).any()


def test_mask_dilation_is_kornias_square_and_cross_steps():
    """_dilate against kornia.morphology.dilation applied per sample, r steps alternating square and cross."""
    g = torch.Generator().manual_seed(0)
    mask = (torch.rand(6, 1, 20, 24, generator=g) > 0.97).float()
    mask[0, 0, 0, 0] = mask[1, 0, -1, 5] = 1.0  # on the border: nothing leaks in from outside the image
    mask[5] = 0.0  # an empty mask stays empty
    radius = torch.tensor([0, 1, 2, 5, 10, 3])
    square, cross = torch.ones(3, 3), torch.tensor([[0.0, 1, 0], [1, 1, 1], [0, 1, 0]])
    out = synth._dilate(mask, radius)
    for i, r in enumerate(radius.tolist()):
        want = mask[i : i + 1]
        for k in range(1, r + 1):
            want = kornia.morphology.dilation(want, square if k % 2 else cross)
        assert torch.equal(out[i : i + 1], want), (i, r)
    assert out.data_ptr() != mask.data_ptr()  # a new tensor, also where nothing grows
    assert torch.equal(synth._dilate(mask, torch.zeros(6, dtype=torch.long)), mask)


@pytest.mark.parametrize("style", ["ycb", "occlusion"])
def test_synthesis_on_cuda_never_waits_for_the_gpu(cuda_device, cuda_sync_sites, style):
    # torch's sync debug mode flags any operation that makes the host wait for the device: a blocking
    # host-to-device copy, a read back, a nonzero() on the device.
    assets = load_assets(device=cuda_device)
    _batch(assets, style=style, device=cuda_device, B=4)  # warm: kernels compiled, buffers cached
    with cuda_sync_sites() as sites:
        b = _batch(assets, seed=1, style=style, device=cuda_device, B=4, photo_background_prob=0.5, blur_prob=0.5)
    assert sites == [], "\n".join(sites)
    import warp as wp

    if not wp.is_cpu_available():  # a CUDA-only warp build (the GPU hosts'): no CPU scene to compare with
        return
    ref = _batch(assets, seed=1, style=style, device="cpu", B=4, photo_background_prob=0.5, blur_prob=0.5)
    assert torch.equal(b.T_init.cpu(), ref.T_init)  # drawn on the CPU: the same on every device
