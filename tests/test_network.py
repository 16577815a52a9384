"""Tests of deepim_warp.network: shapes, initialisation, input checks, weights IO, training signal."""

from __future__ import annotations

import copy as copy_module
import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, quaternion_to_rotation_matrix
from safetensors.torch import save_file

from deepim_warp.checks import BoolTypeError, ShapeError
from deepim_warp.losses import deepim_loss, point_matching_loss
from deepim_warp.network import (
    INPUT_CHANNELS,
    DeepIMNet,
    NetworkConfig,
    count_parameters,
    depth_parts,
    load_model,
    save_model,
    stack_input,
    trained_iterations,
)

TINY = 0.125


def _net(device=None, **kw) -> DeepIMNet:
    kw.setdefault("width_mult", TINY)
    kw.setdefault("input_size", (64, 64))
    torch.manual_seed(0)
    return DeepIMNet(NetworkConfig(**kw)).to(device or "cpu")


def _input(cfg: NetworkConfig, B: int, gen: torch.Generator, device=None) -> torch.Tensor:
    return torch.rand(B, cfg.in_channels, *cfg.input_size, generator=gen).to(device or "cpu")


def _randomise_heads(net: DeepIMNet, gen: torch.Generator, scale: float = 0.1) -> None:
    with torch.no_grad():
        for p in (net.quat_head.weight, net.trans_head.weight, net.quat_head.bias, net.trans_head.bias):
            p.add_(scale * torch.randn(p.shape, generator=gen).to(p.device))


@pytest.mark.parametrize("use_depth", [False, True])
@pytest.mark.parametrize("regressor", ["shared", "separate"])
@pytest.mark.parametrize("size", [(64, 64), (96, 160)])  # 96x160: conv6 rounds up, deconv5 is cropped
def test_output_shapes_and_dtypes(device, gen, use_depth, regressor, size):
    net = _net(device, use_depth=use_depth, regressor=regressor, num_objects=3, input_size=size)
    B = 2
    x = _input(net.config, B, gen, device)
    obj_idx = torch.tensor([0, 2], device=device)
    out = net(x, obj_idx=obj_idx, aux=True)
    assert set(out) == {"quat", "trans", "flow", "mask_logits"}
    assert out["quat"].shape == (B, 4) and out["quat"].dtype == torch.float32
    assert out["trans"].shape == (B, 3) and out["trans"].dtype == torch.float32
    assert out["flow"].shape == (B, 2, *size) and out["flow"].dtype == torch.float32
    assert out["mask_logits"].shape == (B, 1, *size) and out["mask_logits"].dtype == torch.float32
    assert out["quat"].device.type == device.type
    no_aux = net(x, obj_idx=obj_idx)
    assert set(no_aux) == {"quat", "trans"}
    assert net.config.in_channels == (10 if use_depth else 8)
    assert len(INPUT_CHANNELS[: net.config.in_channels]) == net.encoder["conv1"].in_channels


@pytest.mark.parametrize("regressor", ["shared", "separate"])
def test_untrained_network_predicts_no_change(gen, regressor):
    net = _net(regressor=regressor, num_objects=2, use_depth=True)
    x = _input(net.config, 3, gen) * 5 - 2
    out = net(x, obj_idx=torch.tensor([0, 1, 1]))
    assert torch.equal(out["quat"], torch.tensor([[1.0, 0, 0, 0]]).expand(3, 4))
    assert torch.equal(out["trans"], torch.zeros(3, 3))


def test_quaternion_output_is_normalised(gen):
    net = _net()
    _randomise_heads(net, gen, scale=1.0)
    out = net(_input(net.config, 4, gen))
    norms = out["quat"].norm(dim=-1)
    assert torch.allclose(norms, torch.ones(4), atol=1e-6)
    assert not torch.allclose(out["quat"], torch.tensor([1.0, 0, 0, 0]).expand(4, 4))


@pytest.mark.parametrize("use_depth", [False, True])
def test_conv1_mask_and_depth_weights_start_at_zero(use_depth):
    net = _net(use_depth=use_depth, width_mult=0.5)
    w = net.encoder["conv1"].weight
    assert w.shape[1] == (10 if use_depth else 8)
    assert torch.count_nonzero(w[:, 6:]) == 0
    rgb = w[:, :6]
    assert torch.count_nonzero(rgb) == rgb.numel()
    # Kaiming normal with the fan-in of the 6 RGB channels, LeakyReLU slope 0.1.
    want = math.sqrt(2.0 / (1 + 0.1**2)) / math.sqrt(6 * 7 * 7)
    assert abs(rgb.std().item() / want - 1) < 0.05


def test_heads_start_at_identity_and_zero():
    net = _net(regressor="separate", num_objects=4)
    assert torch.count_nonzero(net.quat_head.weight) == 0
    assert torch.count_nonzero(net.trans_head.weight) == 0
    assert torch.count_nonzero(net.trans_head.bias) == 0
    assert torch.equal(net.quat_head.bias, torch.tensor([[1.0, 0, 0, 0]]).expand(4, 4))


@pytest.mark.parametrize("width_mult", [0.25, 1.0])
def test_deconvolutions_keep_the_kaiming_variance(width_mult):
    # Kaiming fan-in: a unit-variance input gives pre-activation variance gain^2 = 2 / (1 + 0.1^2). torch's
    # fan-in for a transposed conv (out * 4 * 4) is not the taps an output sums (in * 2 * 2): deconv5,
    # which halves the channels, started at half that variance.
    net = DeepIMNet(NetworkConfig(width_mult=width_mult, aux_heads=True))
    gen = torch.Generator().manual_seed(0)
    for name in ("deconv5", "deconv4"):
        m = net.aux[name]
        x = torch.randn(2, m.in_channels, 8, 8, generator=gen)
        with torch.no_grad():
            y = m(x)[:, :, 1:-1, 1:-1]  # the border sums fewer taps
        assert y.var().item() == pytest.approx(2 / (1 + 0.1**2), rel=0.05), name


def test_wrong_input_raises_naming_x(gen):
    net = _net()
    with pytest.raises(ShapeError, match=r"^x: .*input_size=\(64, 64\)"):
        net(torch.rand(1, 8, 64, 96, generator=gen))
    with pytest.raises(ShapeError, match=r"^x: .*in_channels=8"):
        net(torch.rand(1, 10, 64, 64, generator=gen))
    with pytest.raises(ShapeError, match=r"^x: "):
        net(torch.rand(8, 64, 64, generator=gen))
    with pytest.raises(TypeError, match=r"^x: "):
        net(torch.ones(1, 8, 64, 64, dtype=torch.int64))


def test_input_size_must_be_multiple_of_32():
    with pytest.raises(ValueError, match="input_size"):
        NetworkConfig(input_size=(100, 128))
    with pytest.raises(ValueError, match="input_size"):
        NetworkConfig(input_size=(64,))
    assert NetworkConfig(input_size=(480, 640)).feature_size() == (8, 10)


def test_obj_idx_checks(gen):
    net = _net(regressor="separate", num_objects=3)
    x = _input(net.config, 2, gen)
    with pytest.raises(ValueError, match="obj_idx"):
        net(x)
    with pytest.raises(ValueError, match="obj_idx"):
        net(x, obj_idx=torch.tensor([0, 3]))
    with pytest.raises(TypeError, match="obj_idx"):
        net(x, obj_idx=torch.tensor([0.0, 1.0]))
    with pytest.raises(ShapeError, match="obj_idx"):
        net(x, obj_idx=torch.tensor([0, 1, 2]))


def test_separate_heads_are_selected_by_obj_idx(gen):
    net = _net(regressor="separate", num_objects=3)
    x = _input(net.config, 4, gen)
    idx = torch.tensor([0, 1, 2, 1])
    before = net(x, obj_idx=idx)
    with torch.no_grad():
        net.quat_head.bias[1] = torch.tensor([0.0, 1.0, 0.0, 0.0])
        net.trans_head.bias[1] = torch.tensor([0.1, 0.2, 0.3])
    after = net(x, obj_idx=idx)
    changed = (after["trans"] != before["trans"]).any(dim=1)
    assert changed.tolist() == [False, True, False, True]
    assert torch.equal(after["quat"][1], torch.tensor([0.0, 1.0, 0.0, 0.0]))
    assert torch.equal(after["quat"][0], before["quat"][0])


def test_shared_regressor_ignores_obj_idx(gen):
    net = _net(num_objects=3)
    _randomise_heads(net, gen)
    x = _input(net.config, 1, gen).expand(3, -1, -1, -1)
    out = net(x, obj_idx=torch.tensor([0, 1, 2]))
    assert torch.equal(out["trans"][0], out["trans"][2])
    assert net.quat_head.weight.shape[0] == 1


def test_widths_follow_width_mult():
    cfg = NetworkConfig(width_mult=0.125)
    assert [cfg.width(c) for c in (64, 128, 256, 512, 1024)] == [8, 16, 32, 64, 128]
    assert NetworkConfig(width_mult=0.01).width(64) == 8
    assert NetworkConfig(width_mult=0.3).width(1024) == 304  # 307.2 -> nearest multiple of 8
    net = _net(width_mult=0.25)
    widths = [net.encoder[n].out_channels for n in net.encoder]
    assert widths == [16, 32, 64, 64, 128, 128, 128, 128, 256, 256]
    kernels = [net.encoder[n].kernel_size[0] for n in net.encoder]
    strides = [net.encoder[n].stride[0] for n in net.encoder]
    assert kernels == [7, 5, 5, 3, 3, 3, 3, 3, 3, 3]
    assert strides == [2, 2, 2, 1, 2, 1, 2, 1, 2, 1]


def test_paper_network_parameter_count():
    # Built on the meta device: counts without allocating 230 MB.
    with torch.device("meta"):
        net = DeepIMNet(NetworkConfig())
        reduced = DeepIMNet(NetworkConfig(reduce_channels=128, aux_heads=False))
    assert net.fc1.in_features == 1024 * 8 * 10
    assert net.fc1.weight.numel() + net.fc1.bias.numel() == 20_971_776
    assert count_parameters(net, include_aux=False) == 45_096_391
    assert net.num_parameters == 57_682_378
    encoder = sum(p.numel() for n, p in net.named_parameters() if n.startswith("encoder."))
    assert encoder == 24_057_024
    assert count_parameters(reduced) == 26_877_511
    assert reduced.fc1.in_features == 128 * 8 * 10


def test_reduce_channels_shrinks_fc1(gen):
    plain = _net(input_size=(128, 128))
    reduced = _net(input_size=(128, 128), reduce_channels=16)
    assert plain.fc1.in_features == 128 * 2 * 2
    assert reduced.fc1.in_features == 16 * 2 * 2
    assert reduced.num_parameters < plain.num_parameters
    out = reduced(_input(reduced.config, 2, gen))
    assert out["trans"].shape == (2, 3)


def test_aux_needs_aux_heads(gen):
    net = _net(aux_heads=False)
    assert net.aux is None
    assert count_parameters(net) == count_parameters(net, include_aux=False)
    with pytest.raises(ValueError, match="aux"):
        net(_input(net.config, 1, gen), aux=True)


def test_config_validation_and_round_trip():
    with pytest.raises(ValueError, match="regressor"):
        NetworkConfig(regressor="sep")
    with pytest.raises(ValueError, match="width_mult"):
        NetworkConfig(width_mult=0)
    with pytest.raises(ValueError, match="num_objects"):
        NetworkConfig(num_objects=0)
    with pytest.raises(ValueError, match="reduce_channels"):
        NetworkConfig(reduce_channels=0)
    with pytest.raises(ValueError, match="fc_dim"):
        NetworkConfig(fc_dim=0)
    with pytest.raises(ValueError, match="input_size"):
        NetworkConfig(input_size=(True, 64))
    numpy_ints = NetworkConfig(num_objects=np.int64(2), fc_dim=np.int32(64), input_size=(np.int64(64), 64))
    assert numpy_ints == NetworkConfig(num_objects=2, fc_dim=64, input_size=(64, 64))
    json.dumps(numpy_ints.to_dict())  # stored as Python ints
    with pytest.raises(TypeError, match="use_depth"):
        NetworkConfig(use_depth=1)
    cfg = NetworkConfig(use_depth=True, width_mult=0.5, input_size=(96, 128), num_objects=4,
                        regressor="separate", fc_dim=64, reduce_channels=32, aux_heads=False)
    assert NetworkConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="unknown"):
        NetworkConfig.from_dict({**cfg.to_dict(), "dropout": 0.5})


def test_save_load_round_trip(tmp_path, gen):
    net = _net(use_depth=True, regressor="separate", num_objects=3, input_size=(64, 96), reduce_channels=16,
               fc_dim=32)
    _randomise_heads(net, gen)
    x = _input(net.config, 2, gen)
    idx = torch.tensor([2, 0])
    ref = net(x, obj_idx=idx, aux=True)
    path = save_model(net, tmp_path / "sub" / "model.safetensors")
    beside = json.loads((tmp_path / "sub" / "model.json").read_text())
    assert beside["config"] == net.config.to_dict()
    assert beside["num_parameters"] == net.num_parameters

    loaded = load_model(path)
    assert loaded.config == net.config
    assert not loaded.training
    got = loaded(x, obj_idx=idx, aux=True)
    for k in ref:
        assert torch.equal(got[k], ref[k]), k

    half = save_model(net, tmp_path / "model_bf16.safetensors", dtype=torch.bfloat16)
    assert half.stat().st_size < 0.6 * path.stat().st_size
    loaded16 = load_model(half)
    assert next(loaded16.parameters()).dtype == torch.float32
    got16 = loaded16(x, obj_idx=idx)
    assert torch.allclose(got16["trans"], ref["trans"], atol=0.05 * ref["trans"].abs().max().item() + 1e-3)
    assert not torch.equal(got16["trans"], ref["trans"])


def test_trained_iterations_are_recorded(tmp_path):
    net = _net()
    plain = save_model(net, tmp_path / "plain.safetensors")
    assert trained_iterations(plain) is None and "train_iter" not in json.loads(plain.with_suffix(".json").read_text())
    two = save_model(net, tmp_path / "two.safetensors", train_iter=2)
    assert trained_iterations(two) == 2 and json.loads(two.with_suffix(".json").read_text())["train_iter"] == 2
    for bad in (0, 2.0, "2", True):
        with pytest.raises(ValueError, match="train_iter"):
            save_model(net, tmp_path / "bad.safetensors", train_iter=bad)
    # a numpy integer is taken and written to the JSON as a plain int
    assert trained_iterations(save_model(net, tmp_path / "np.safetensors", train_iter=np.int64(3))) == 3
    with pytest.raises(FileNotFoundError, match="path"):
        trained_iterations(tmp_path / "missing.safetensors")


@pytest.mark.parametrize("bad", ["bfloat16", torch.int8, 16])
def test_save_model_names_a_bad_dtype(tmp_path, bad):
    # a dtype given as a string raised AttributeError ('str' object has no attribute 'is_floating_point')
    with pytest.raises(ValueError, match="^dtype: expected a floating-point torch.dtype"):
        save_model(_net(), tmp_path / "bad.safetensors", dtype=bad)
    assert not (tmp_path / "bad.safetensors").exists()


def test_how_refine_uses_the_network_is_recorded(tmp_path):
    from safetensors import safe_open

    net = _net()
    assert (net.delta_mode, net.zoom_lambda) == ("disentangled", 1.4)
    net.delta_mode, net.zoom_lambda = "camera", 1.6
    path = save_model(net, tmp_path / "camera.safetensors")
    loaded = load_model(path)
    assert (loaded.delta_mode, loaded.zoom_lambda) == ("camera", 1.6)
    beside = json.loads(path.with_suffix(".json").read_text())
    assert (beside["delta_mode"], beside["zoom_lambda"]) == ("camera", 1.6)
    # A file written before they were recorded holds the defaults it was trained with.
    with safe_open(str(path), framework="pt") as f:
        meta = {k: v for k, v in f.metadata().items() if k not in ("delta_mode", "zoom_lambda")}
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    save_file(tensors, str(tmp_path / "old.safetensors"), metadata=meta)
    old = load_model(tmp_path / "old.safetensors")
    assert (old.delta_mode, old.zoom_lambda) == ("disentangled", 1.4)
    for attr, bad in (("delta_mode", "euler"), ("zoom_lambda", 0.0)):
        wrong = _net()
        setattr(wrong, attr, bad)
        with pytest.raises(ValueError, match=f"model.{attr}"):
            save_model(wrong, tmp_path / "bad.safetensors")


def test_bundled_weights_load_and_fit_the_size_budget():
    from deepim_warp.network import DEFAULT_WEIGHTS

    assert DEFAULT_WEIGHTS.stat().st_size < 25e6
    net = load_model(DEFAULT_WEIGHTS)
    assert not net.config.aux_heads and net.config.center_input
    assert trained_iterations(DEFAULT_WEIGHTS) == 4


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="path"):
        load_model(tmp_path / "missing.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"this is not a safetensors file at all")
    with pytest.raises(ValueError, match="path"):
        load_model(junk)
    other = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(3)}, str(other), metadata={"format": "pt"})
    with pytest.raises(ValueError, match="not a deepim-warp"):
        load_model(other)


def _pose(q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    T = torch.eye(4, dtype=q.dtype).repeat(q.shape[0], 1, 1)
    T[:, :3, :3] = quaternion_to_rotation_matrix(q)
    T[:, :3, 3] = t
    return T


def test_gradients_reach_every_parameter(gen):
    net = _net(use_depth=True, regressor="separate", num_objects=2)
    x = _input(net.config, 2, gen)
    idx = torch.tensor([0, 1])
    pts = torch.rand(50, 3, generator=gen) * 0.1 - 0.05
    T_tgt = torch.eye(4).repeat(2, 1, 1)
    T_tgt[:, :3, 3] = torch.tensor([[0.02, -0.01, 0.03], [0.0, 0.01, -0.02]])

    # At initialisation the zero head weights block the pose gradient: only the heads receive it.
    out = net(x, obj_idx=idx)
    loss = point_matching_loss(_pose(out["quat"], out["trans"]), T_tgt, pts)
    loss.backward()
    assert net.trans_head.bias.grad.abs().sum() > 0
    assert net.fc1.weight.grad.abs().sum() == 0

    # With non-zero head weights every non-aux parameter gets a finite, non-zero gradient.
    net.zero_grad(set_to_none=True)
    _randomise_heads(net, gen)
    out = net(x, obj_idx=idx)
    point_matching_loss(_pose(out["quat"], out["trans"]), T_tgt, pts).backward()
    for name, p in net.named_parameters():
        if name.startswith("aux."):
            assert p.grad is None, name
            continue
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name

    # The auxiliary losses reach the aux heads and the encoder.
    net.zero_grad(set_to_none=True)
    out = net(x, obj_idx=idx, aux=True)
    flow_tgt = torch.randn(2, 2, 64, 64, generator=gen)
    mask_tgt = (torch.rand(2, 1, 64, 64, generator=gen) > 0.5).float()
    terms = deepim_loss(_pose(out["quat"], out["trans"]), T_tgt, pts, flow_pred=out["flow"], flow_tgt=flow_tgt,
                        flow_valid=mask_tgt > 0, mask_logits=out["mask_logits"], mask_tgt=mask_tgt)
    terms["total"].backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_overfits_fixed_pose_deltas(gen):
    """A tiny network learns four fixed, different pose deltas from four fixed random inputs."""
    net = _net()
    x = _input(net.config, 4, gen)
    axis_angle = torch.randn(4, 3, generator=gen)
    axis_angle = axis_angle / axis_angle.norm(dim=1, keepdim=True) * math.radians(20)
    T_tgt = torch.eye(4).repeat(4, 1, 1)
    T_tgt[:, :3, :3] = axis_angle_to_rotation_matrix(axis_angle)
    T_tgt[:, :3, 3] = torch.randn(4, 3, generator=gen) * 0.02
    pts = torch.rand(200, 3, generator=gen) * 0.1 - 0.05

    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    losses = []
    for _ in range(60):
        out = net(x)
        loss = point_matching_loss(_pose(out["quat"], out["trans"]), T_tgt, pts)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 5, losses[::10]
    # The four targets differ, so the encoder must tell the inputs apart: each sample's prediction is
    # closer to its own target than to any other sample's.
    with torch.no_grad():
        out = net(x)
        T_pred = _pose(out["quat"], out["trans"])
        cross = torch.stack(
            [point_matching_loss(T_pred, T_tgt[j : j + 1].expand(4, 4, 4), pts, reduction="none") for j in range(4)],
            dim=1,
        )
    assert torch.equal(cross.argmin(dim=1), torch.arange(4)), cross


@pytest.mark.parametrize("use_depth", [False, True])
def test_center_input_subtracts_half_from_rgb_and_masks_only(gen, use_depth):
    cfg = NetworkConfig(width_mult=TINY, input_size=(64, 64), use_depth=use_depth)
    torch.manual_seed(0)
    centred = DeepIMNet(cfg).eval()
    _randomise_heads(centred, gen)
    with torch.no_grad():  # give the mask and depth channels of conv1 weight, so a wrong offset shows
        centred.encoder["conv1"].weight[:, 6:].normal_(0, 0.1, generator=gen)
    plain = DeepIMNet(dataclasses.replace(cfg, center_input=False)).eval()
    plain.load_state_dict(centred.state_dict())  # the offset is no parameter or buffer: the same weights load
    x = torch.rand(2, cfg.in_channels, 64, 64, generator=gen)
    shifted = x.clone()
    shifted[:, :8] -= 0.5
    with torch.no_grad():
        a, b = centred(x, aux=True), plain(shifted, aux=True)
        c = plain(x, aux=True)
    for k in ("quat", "trans", "flow", "mask_logits"):
        assert torch.allclose(a[k], b[k], atol=1e-5), k
    assert not torch.allclose(a["trans"], c["trans"], atol=1e-5)


@pytest.mark.parametrize("channels_last", [False, True])
def test_stack_input_is_cat_in_the_asked_layout(channels_last):
    g = torch.Generator().manual_seed(0)
    parts = [torch.rand(2, 3, 8, 12, generator=g), torch.rand(2, 1, 8, 12, generator=g).bfloat16(),
             torch.rand(2, 5, 8, 12, generator=g)[:, 1:4]]  # a non-contiguous part
    x = stack_input(parts, channels_last=channels_last)
    assert x.dtype == torch.float32
    assert torch.equal(x, torch.cat([p.float() for p in parts], dim=1))
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    assert x.is_contiguous(memory_format=fmt)


@pytest.mark.parametrize("use_depth", [False, True])
def test_space_to_depth_conv1_gives_the_same_outputs_and_gradients(device, gen, use_depth):
    net = _net(device=device, use_depth=use_depth).double()
    _randomise_heads(net, gen)
    x = _input(net.config, 2, gen, device).double()
    out = net(x, aux=True)
    grads = torch.autograd.grad(out["trans"].sum() + out["flow"].sum(), list(net.encoder["conv1"].parameters()))
    net.conv1_space_to_depth = True
    s2d = net(x, aux=True)
    s2d_grads = torch.autograd.grad(s2d["trans"].sum() + s2d["flow"].sum(), list(net.encoder["conv1"].parameters()))
    for k in ("quat", "trans", "flow", "mask_logits"):
        torch.testing.assert_close(s2d[k], out[k], rtol=1e-10, atol=1e-10)
    for a, b in zip(s2d_grads, grads, strict=True):
        assert b.abs().max() > 0  # the gradient reaches conv1
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    assert not DeepIMNet(net.config).conv1_space_to_depth  # set on the instance, not the class


def test_conv1_space_to_depth_takes_bools_only():
    net = _net()
    assert net.conv1_space_to_depth is False
    keys = set(net.state_dict())
    for v, want in ((True, True), (np.bool_(False), False), (np.bool_(True), True), (False, False)):
        net.conv1_space_to_depth = v
        assert net.conv1_space_to_depth is want  # a Python bool
    for bad in ("no", 0, 1, None):  # 'no' and 1 were taken as True, 0 and None as False
        with pytest.raises(BoolTypeError, match=rf"^conv1_space_to_depth: expected a bool, got {bad!r}$"):
            net.conv1_space_to_depth = bad
        assert net.conv1_space_to_depth is False
    net.conv1_space_to_depth = True
    assert set(net.state_dict()) == keys  # not saved
    copy = copy_module.deepcopy(net)
    assert copy.conv1_space_to_depth is True and _net().conv1_space_to_depth is False


@pytest.mark.parametrize("use_depth", [False, True])
def test_make_input_is_the_centred_stack_forward_would_make(use_depth):
    net = _net(use_depth=use_depth).to(memory_format=torch.channels_last)
    g = torch.Generator().manual_seed(3)
    b, (h, w) = 2, net.config.input_size
    mask = torch.rand(b, 1, h, w, generator=g) > 0.5  # bool, as a mask may come
    parts = [torch.rand(b, 3, h, w, generator=g), torch.rand(b, 3, h, w, generator=g), mask, mask.float()]
    if use_depth:
        parts.append(torch.randn(b, 2, h, w, generator=g) * 0.05)
    x = net.make_input(parts)
    assert x.dtype == torch.float32 and x.is_contiguous(memory_format=torch.channels_last)
    plain = stack_input([p.float() for p in parts])
    torch.testing.assert_close(x[:, :8], plain[:, :8] - 0.5, rtol=0, atol=0)
    torch.testing.assert_close(x[:, 8:], plain[:, 8:], rtol=0, atol=0)  # depth channels are not shifted
    with torch.no_grad():
        a, c = net(x, centered=True), net(plain)
    torch.testing.assert_close(a["quat"], c["quat"], rtol=0, atol=0)
    torch.testing.assert_close(a["trans"], c["trans"], rtol=0, atol=0)
    # in bfloat16: the same values autocast would have cast, rounded once
    xb = net.make_input(parts, dtype=torch.bfloat16)
    assert xb.dtype == torch.bfloat16
    torch.testing.assert_close(xb, x.bfloat16(), rtol=0, atol=0)


@pytest.mark.parametrize("use_depth", [False, True])
def test_make_input_in_the_space_to_depth_layout_gives_the_same_outputs(gen, use_depth):
    # conv1_space_to_depth: make_input writes conv1's rearranged input, forward takes it as is; float64, against
    # the plain network on the plain stack.
    net = _net(use_depth=use_depth).double()
    _randomise_heads(net, gen)
    b, (h, w) = 2, net.config.input_size
    parts = [torch.rand(b, c, h, w, generator=gen, dtype=torch.float64) for c in (3, 3, 1, 1)]
    if use_depth:
        parts.append(torch.randn(b, 2, h, w, generator=gen, dtype=torch.float64) * 0.05)
    want = net(net.make_input(parts), aux=True, centered=True)
    net.conv1_space_to_depth = True
    x = net.make_input(parts)
    assert x.shape == (b, 4 * net.config.in_channels, (h + 6) // 2, (w + 6) // 2)
    got = net(x, aux=True, centered=True)
    for k in ("quat", "trans", "flow", "mask_logits"):
        torch.testing.assert_close(got[k], want[k], rtol=1e-10, atol=1e-10)
    with pytest.raises(ValueError, match="centered=True"):
        net(x)
    with pytest.raises(ShapeError, match="space-to-depth layout"):
        net(x[..., :-1], centered=True)


def test_make_input_checks_its_parts():
    net = _net(use_depth=True)
    b, (h, w) = 1, net.config.input_size
    p = lambda c: torch.zeros(b, c, h, w)
    with pytest.raises(ValueError, match=r"parts\[2\]: channels 6 - 9 straddle"):
        net.make_input([p(3), p(3), p(4)])
    with pytest.raises(ShapeError, match="expected 10 channels in all, got 8"):
        net.make_input([p(3), p(3), p(1), p(1)])


def test_stack_input_rejects_parts_that_torch_cat_rejects():
    """A part of another batch or spatial size: torch.cat raises, so must the stack (it broadcast a B=1 part
    over the batch, and left a slice of its buffer unwritten for a part of another height)."""
    g = torch.Generator().manual_seed(0)
    for bad in (torch.rand(1, 3, 8, 8, generator=g), torch.rand(4, 3, 1, 8, generator=g)):
        parts = [torch.rand(4, 3, 8, 8, generator=g), bad, torch.rand(4, 2, 8, 8, generator=g)]
        with pytest.raises(RuntimeError):
            torch.cat(parts, 1)
        with pytest.raises(ShapeError, match=r"parts\[1\]"):
            stack_input(parts)
    net = _net()
    b, (h, w) = 2, net.config.input_size
    parts = [torch.rand(b, 3, h, w), torch.rand(b, 3, 1, w), torch.rand(b, 1, h, w), torch.rand(b, 1, h, w)]
    with pytest.raises(ShapeError, match=r"parts\[1\]"):
        net.make_input(parts)


@pytest.mark.parametrize("bad", ["no", 0, 1, None])
def test_bool_flags_refuse_non_bools(gen, bad):
    # aux="no" ran the auxiliary heads, centered="no" skipped the centring: any truthy value was True.
    net = _net()
    x = _input(net.config, 2, gen)
    for name in ("aux", "centered"):
        with pytest.raises(TypeError, match=rf"^{name}: expected a bool, got {bad!r}$") as info:
            net(x, **{name: bad})
        assert isinstance(info.value, ValueError)
    with pytest.raises(TypeError, match=rf"^channels_last: expected a bool, got {bad!r}$"):
        stack_input([x[:, :4], x[:, 4:]], channels_last=bad)
    for name in ("include_aux", "trainable_only"):
        with pytest.raises(TypeError, match=rf"^{name}: expected a bool, got {bad!r}$"):
            count_parameters(net, **{name: bad})
    # numpy bools are bools
    assert set(net(x, aux=np.bool_(True))) == {"quat", "trans", "flow", "mask_logits"}
    assert count_parameters(net, include_aux=np.bool_(False)) < count_parameters(net)


def test_forward_names_an_input_of_another_dtype_or_device(gen):
    # torch's "Input type (double) and bias type (float) should be the same" /
    # "Tensor on device cpu is not on the expected device meta!" before.
    net = _net().eval()
    x = _input(net.config, 2, gen)
    for bad in (x.double(), x.half(), x.bfloat16()):
        name = str(bad.dtype).removeprefix("torch.")
        with pytest.raises(TypeError, match=rf"^x: expected float32 on cpu, the network's weights \(under autocast "
                                            rf"float16, bfloat16 or float32\), got {name} on cpu$"):
            net(bad)
    with pytest.raises(ValueError, match=r"^x: expected float32 on cpu, .*got float32 on meta$"):
        net(x.to("meta"))
    with pytest.raises(ValueError, match=r"^obj_idx: expected a tensor on the CPU or a CUDA device, got one on the"):
        net(x, obj_idx=torch.zeros(2, dtype=torch.long, device="meta"))
    # under autocast (refine's and training's bf16 input) the 16-bit and float32 inputs still run; float64, which
    # autocast does not cast, is named
    with torch.autocast("cpu", dtype=torch.bfloat16):
        for ok in (x.bfloat16(), x, x.half()):
            assert net(ok)["quat"].shape == (2, 4)
        with pytest.raises(TypeError, match=r"^x: expected float32 on cpu, .*got float64 on cpu$"):
            net(x.double())
    # a float64 network takes float64
    assert net.double()(x.double())["quat"].dtype == torch.float64
    with pytest.raises(TypeError, match=r"^x: expected float64 on cpu, .*got float32 on cpu$"):
        net(x)
    # a network on the meta device (shapes only) still runs on meta inputs
    meta = _net().to("meta")
    assert meta(x.to("meta"), obj_idx=torch.zeros(2, dtype=torch.long, device="meta"))["quat"].shape == (2, 4)


def test_depth_parts_hand_worked_and_checked():
    rendered = torch.tensor([0.0, 0.9, 1.1, 1.0]).reshape(1, 1, 2, 2).repeat(2, 1, 1, 1)
    observed = torch.tensor([1.2, 0.0, 0.7, 1.0]).reshape(1, 1, 2, 2).repeat(2, 1, 1, 1)
    T = torch.eye(4).repeat(2, 1, 1)
    T[:, 2, 3] = torch.tensor([1.0, 0.5])
    d_r, d_o = depth_parts(rendered, observed, T)
    want_r = torch.tensor([[0.0, -0.1, 0.1, 0.0], [0.0, 0.4, 0.6, 0.5]]).reshape(2, 1, 2, 2)
    want_o = torch.tensor([[0.2, 0.0, -0.3, 0.0], [0.7, 0.0, 0.2, 0.5]]).reshape(2, 1, 2, 2)
    torch.testing.assert_close(d_r, want_r)
    torch.testing.assert_close(d_o, want_o)
    # One pose for a batch of two crops, or one crop for two poses, broadcast silently before.
    with pytest.raises(ShapeError, match="T"):
        depth_parts(rendered, observed, T[:1])
    with pytest.raises(ShapeError, match="rendered|observed|T"):
        depth_parts(rendered[:1], observed[:1], T)
    with pytest.raises(ShapeError, match="observed"):
        depth_parts(rendered, observed[..., :1], T)


def test_weights_paths_that_are_not_files_are_named(tmp_path):
    # None came to pathlib's bare TypeError; a folder to save to ended in os.replace's IsADirectoryError naming the
    # temporary file, and a folder where the .json goes only after the weights had been written beside it; a file
    # in the way of the folders in mkdir's FileExistsError
    net = _net()
    (tmp_path / "file.txt").write_text("in the way")
    (tmp_path / "m.json").mkdir()  # where m.st's config goes
    for path, error, message in [
            (None, TypeError, r"^path: expected a file path \(str or os.PathLike\), got None$"),
            (tmp_path, IsADirectoryError, f"^path: expected a file to write, got the folder {tmp_path}$"),
            (tmp_path / "m.st", IsADirectoryError, "^path: expected a file to write, got the folder .*m.json$"),
            (tmp_path / "file.txt" / "m.st", NotADirectoryError, "^path: cannot write .*is a file, not a folder$")]:
        with pytest.raises(error, match=message):
            save_model(net, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt", "m.json"]  # nothing written
    for path, error, message in [
            (None, ValueError, r"^path: expected a file path \(str or os.PathLike\), got None$"),
            (tmp_path, IsADirectoryError, f"^path: expected a weights file, got the folder {tmp_path}$")]:
        for read in (load_model, trained_iterations):
            with pytest.raises(error, match=message):
                read(path)
