"""The DeepIM network: a FlowNetSimple encoder, a pose branch and two auxiliary heads (paper section 3.2).

Input: a ``(B, C, H, W)`` stack of the zoomed crops, channels in the order of :data:`INPUT_CHANNELS`:

=====  ====================================================================================
0-2    observed RGB, [0, 1]
3-5    rendered RGB, [0, 1]
6      observed mask, {0, 1}
7      rendered mask, {0, 1}
8      (depth variant) rendered depth minus the object centre's depth, metres, 0 where empty
9      (depth variant) observed depth minus the object centre's depth, metres, 0 where empty
=====  ====================================================================================

("The object centre's depth" is z of the current (rendered) pose's translation; the crops are made by the
zoom module, the network only fixes the channel order.)

Architecture (widths at ``width_mult=1``; every width is multiplied by ``width_mult``, rounded to a multiple
of 8, at least 8). All convolutions use "same" padding ``k // 2`` and LeakyReLU(0.1), as FlowNetS:

====================  ======  ======  =======  ==========================================
layer                 kernel  stride  width    output size (input H x W)
====================  ======  ======  =======  ==========================================
conv1                 7x7     2       64       H/2
conv2                 5x5     2       128      H/4
conv3, conv3_1        5x5/3x3 2, 1    256      H/8
conv4, conv4_1        3x3     2, 1    512      H/16
conv5, conv5_1        3x3     2, 1    512      H/32
conv6, conv6_1        3x3     2, 1    1024     ceil(H/64)
====================  ======  ======  =======  ==========================================

Pose branch: [optional 1x1 conv to ``reduce_channels`` + LeakyReLU] -> flatten -> FC ``fc_dim`` -> LeakyReLU
-> FC ``fc_dim`` -> LeakyReLU -> quaternion head (4, normalised, (w, x, y, z)) and translation head (3,
the disentangled (v_x, v_y, v_z) of paper section 3.3; decoding it into a pose is the geometry module's job).
With ``regressor="separate"`` (paper Table 2, "sep.") each object has its own quaternion and translation
head after the last FC256 layer, picked per sample by ``obj_idx``; everything before them is shared.

Auxiliary heads (``aux_heads=True``, computed only when ``forward(..., aux=True)``), the first two of
FlowNetS's refinement blocks, without FlowNetS's intermediate flow predictions (flow6, flow5) and their
upsampled copies, which DeepIM does not use:

- ``deconv5``: ConvTranspose2d(conv6_1 width -> 512, 4x4, stride 2, padding 1) + LeakyReLU, cropped to the
  size of conv5_1 (top-left, like FlowNetS's ``crop_like``: needed when H or W is not a multiple of 64,
  e.g. 480 -> conv6 at 8 rows -> deconv5 at 16, conv5_1 at 15), concatenated with conv5_1 (1/32).
- ``deconv4``: ConvTranspose2d(1024 -> 256, 4x4, stride 2, padding 1) + LeakyReLU, concatenated with
  conv4_1: a 768-channel feature map at 1/16 of the input (the paper's "spatial scale 0.0625").
- ``flow``: 1x1 conv to 2 channels, ``mask``: 1x1 conv to 1 channel, both bilinearly upsampled
  (``align_corners=False``, in float32) to the input size. Flow is (dx, dy) in input-crop pixels, from the rendered to
  the observed crop; the mask channel holds logits of the observed mask.

Initialisation. The paper starts from pretrained FlowNetS weights; none can be downloaded here, so every
layer is initialised from scratch: convolutions, deconvolutions and the two hidden FC layers with Kaiming
normal (fan-in, LeakyReLU slope 0.1; a deconvolution's fan-in is the taps one output sums, input channels
times (4 / 2)^2), biases zero; the 1x1 auxiliary convs with Kaiming normal for a linear
output. As in the paper, the conv1 weights of the mask channels (and, for the depth variant, of the depth
channels) start at zero; conv1's RGB weights are drawn with the fan-in of the 6 RGB channels only. The
quaternion head starts at the identity (weight 0, bias (1, 0, 0, 0)) and the translation head at zero
(weight and bias 0), so an untrained network predicts exactly "no change". A consequence worth knowing: with
zero head weights the first backward pass of the pose loss reaches only the heads; the encoder and FC layers
receive pose gradients from the second step on (and from the auxiliary losses at once).

Parameter counts, computed with :func:`count_parameters` on built models (8 input channels and a shared
regressor unless the row says otherwise; "encoder" is the ten convolutions):

==================================================  ==========  ==========  ============  ==============
setting                                             encoder     FC1         total no aux  total with aux
==================================================  ==========  ==========  ============  ==============
480x640, width 1.0 (paper)                          24,057,024  20,971,776  45,096,391    57,682,378
480x640, width 1.0, depth variant (10 channels)     24,063,296  20,971,776  45,102,663    57,688,650
480x640, width 1.0, separate heads, 13 objects      24,057,024  20,971,776  45,117,979    57,703,966
480x640, width 1.0, reduce_channels=128             24,057,024  2,621,696   26,877,511    39,463,498
480x640, width 0.5                                  6,021,728   10,486,016  16,575,335    19,722,602
480x640, width 0.25                                 1,509,168   5,243,136   6,819,895     7,607,098
128x128, width 0.125                                379,160     131,328     578,079       775,074
==================================================  ==========  ==========  ============  ==============

At 480x640 conv6_1 is 8 x 10 (ceil(480/64) = 8), so the first FC layer holds 1024 * 8 * 10 * 256 weights:
nearly half of the pose network. ``reduce_channels=C`` shrinks it to C * 8 * 10 * 256 (+ 1025 * C for the
1x1 conv). A float32 safetensors file of the full paper model with aux heads is 230.7 MB (115.4 MB in
bfloat16, ``save_model(..., dtype=torch.bfloat16)``).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
import torch.nn.functional as F
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import nn

from deepim_warp.checks import (
    ShapeError,
    check_bool,
    check_float,
    check_has_data,
    check_image_size,
    check_int,
    check_number,
    check_shape,
    checking_values,
)
from deepim_warp.files import atomic_write, check_file, check_write_path
from deepim_warp.fused import (
    bilinear_resize,
    conv_leaky_relu,
    space_to_depth_input,
    space_to_depth_layout,
    stack_channels_last,
)

__all__ = [
    "DEFAULT_WEIGHTS",
    "INPUT_CHANNELS",
    "WEIGHTS_ENV",
    "DeepIMNet",
    "NetworkConfig",
    "count_parameters",
    "default_weights_path",
    "depth_parts",
    "load_model",
    "save_model",
    "stack_input",
    "trained_iterations",
    "weights_config",
]

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "deepim_warp.safetensors"
"""Where the bundled weights live inside the package (see the README for what they are and how they score)."""

WEIGHTS_ENV = "DEEPIM_WARP_WEIGHTS"
"""Environment variable that points ``refine(model=None)``, the demo and ``deepim-warp eval`` elsewhere."""


def default_weights_path() -> Path:
    """The weights used when none are given: ``$DEEPIM_WARP_WEIGHTS`` if set, else :data:`DEFAULT_WEIGHTS`."""
    env = os.environ.get(WEIGHTS_ENV)
    return Path(env) if env else DEFAULT_WEIGHTS


INPUT_CHANNELS: tuple[str, ...] = (
    "observed_r",
    "observed_g",
    "observed_b",
    "rendered_r",
    "rendered_g",
    "rendered_b",
    "observed_mask",
    "rendered_mask",
    "rendered_depth_minus_centre",
    "observed_depth_minus_centre",
)
"""Names of the input channels in order; the first 8 for the RGB network, all 10 for the depth variant."""

_LEAK = 0.1
_CENTRED = 8  # channels 0 - 7 (RGB x2, masks) are what center_input shifts; the depth ones are not
# (name, kernel, stride, width at width_mult=1): FlowNetSimple's ten encoder convolutions.
_ENCODER = (
    ("conv1", 7, 2, 64),
    ("conv2", 5, 2, 128),
    ("conv3", 5, 2, 256),
    ("conv3_1", 3, 1, 256),
    ("conv4", 3, 2, 512),
    ("conv4_1", 3, 1, 512),
    ("conv5", 3, 2, 512),
    ("conv5_1", 3, 1, 512),
    ("conv6", 3, 2, 1024),
    ("conv6_1", 3, 1, 1024),
)
_DECONV5_WIDTH = 512
_DECONV4_WIDTH = 256
_FORMAT = "deepim-warp-network"
_FORMAT_VERSION = "1"


@dataclass(frozen=True)
class NetworkConfig:
    """Architecture of a :class:`DeepIMNet`; saved with the weights, so a file rebuilds its own network."""

    use_depth: bool = False
    """Depth variant: 10 input channels (adds rendered and observed depth minus the object centre's depth)
    instead of 8."""

    width_mult: float = 1.0
    """Multiplier on every convolution width (FlowNetS: 64 ... 1024); each width is rounded to a multiple of
    8, at least 8. Use 1.0 for the paper's network, small values (0.125) for tests and CPU."""

    input_size: tuple[int, int] = (480, 640)
    """(H, W) of the network input in pixels; both multiples of 32 (the encoder's 1/32 maps must be exact for
    the auxiliary skip connections; conv6 at 1/64 rounds up). The first FC layer's size follows from it."""

    num_objects: int = 1
    """Number of objects the network knows; with ``regressor="separate"`` one pose head per object."""

    regressor: Literal["shared", "separate"] = "shared"
    """``"shared"``: one quaternion and one translation head for all objects (paper default);
    ``"separate"``: one pair of heads per object after the last FC layer (paper Table 2, "sep."),
    selected per sample by ``forward``'s ``obj_idx``."""

    fc_dim: int = 256
    """Width of the two hidden fully connected layers (paper: 256)."""

    reduce_channels: int | None = None
    """If set, a 1x1 conv (+ LeakyReLU) maps conv6_1 to this many channels before flattening, shrinking the
    first FC layer from conv6_1-width * h6 * w6 * fc_dim to reduce_channels * h6 * w6 * fc_dim weights
    (480x640, width 1: 21.0M -> 2.6M with 128). None: the paper's network, no reduction."""

    aux_heads: bool = True
    """Build the auxiliary flow and observed-mask heads (used in training; ``forward(..., aux=True)``)."""

    center_input: bool = True
    """Subtract 0.5 from the RGB and mask channels inside ``forward``, or in :meth:`DeepIMNet.make_input` for
    ``forward(..., centered=True)`` (depth channels are already centred on the object), so the first layer
    sees zero-centred inputs, as FlowNet subtracts the image mean. In two otherwise identical 12-minute CPU
    runs (benchmarks/RESULTS.md) it reached the same pose loss about 200 steps earlier and ended 4% lower."""

    def __post_init__(self) -> None:
        for name in ("use_depth", "aux_heads", "center_input"):  # (a numpy.bool_ stored as a bool: JSON takes it)
            object.__setattr__(self, name, check_bool(getattr(self, name), name))
        check_number(self.width_mult, "width_mult")
        size = check_image_size(self.input_size, "input_size", 1)
        if any(s % 32 for s in size):
            raise ValueError(f"input_size: expected H and W positive multiples of 32, got {size}")
        object.__setattr__(self, "input_size", size)
        object.__setattr__(self, "num_objects", check_int(self.num_objects, "num_objects", 1))
        if self.regressor not in ("shared", "separate"):
            raise ValueError(f"regressor: expected 'shared' or 'separate', got {self.regressor!r}")
        object.__setattr__(self, "fc_dim", check_int(self.fc_dim, "fc_dim", 1))
        if self.reduce_channels is not None:
            object.__setattr__(self, "reduce_channels", check_int(self.reduce_channels, "reduce_channels", 1))

    @property
    def in_channels(self) -> int:
        """Number of input channels: 8 (RGB variant) or 10 (depth variant)."""
        return 10 if self.use_depth else 8

    @property
    def num_heads(self) -> int:
        """Number of quaternion/translation head pairs: ``num_objects`` if separate, else 1."""
        return self.num_objects if self.regressor == "separate" else 1

    def width(self, base: int) -> int:
        """A layer width scaled by ``width_mult``: ``base * width_mult`` to the nearest multiple of 8 (ties
        up), at least 8."""
        return max(8, math.floor(base * self.width_mult / 8.0 + 0.5) * 8)

    def feature_size(self) -> tuple[int, int]:
        """(h6, w6): spatial size of conv6_1's output, ``ceil(H / 64), ceil(W / 64)``."""
        h, w = self.input_size
        return -(-h // 64), -(-w // 64)

    def to_dict(self) -> dict:
        """The config as a JSON-serialisable dict (``input_size`` as a list)."""
        d = dataclasses.asdict(self)
        d["input_size"] = list(self.input_size)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> NetworkConfig:
        """Rebuild a config from :meth:`to_dict`'s output; unknown keys raise ``ValueError``."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"d: unknown NetworkConfig fields {unknown}; known: {sorted(known)}")
        d = dict(d)
        if "input_size" in d and isinstance(d["input_size"], list):
            d["input_size"] = tuple(d["input_size"])
        return cls(**d)


class _HeadBank(nn.Module):
    """``num_heads`` linear heads ``fc_dim -> out_dim``; each sample uses the head its index picks."""

    def __init__(self, num_heads: int, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(num_heads, out_dim, in_dim))
        self.bias = nn.Parameter(torch.zeros(num_heads, out_dim))

    def forward(self, h: torch.Tensor, idx: torch.Tensor | None) -> torch.Tensor:
        if idx is None:  # one shared head
            return F.linear(h, self.weight[0], self.bias[0])
        return torch.einsum("bi,boi->bo", h, self.weight[idx]) + self.bias[idx]


_AUTOCAST_DTYPES = {torch.float16, torch.bfloat16, torch.float32}


def _autocast_casts(x: torch.Tensor, w: torch.Tensor) -> bool:
    """Whether autocast is on for ``x``'s device and casts both ``x`` and the weights ``w`` for the convolutions
    and linear layers (it casts float16, bfloat16 and float32 tensors, never float64)."""
    try:
        on = torch.is_autocast_enabled(x.device.type)
    except RuntimeError:  # a device type autocast does not know (meta)
        return False
    return on and {x.dtype, w.dtype} <= _AUTOCAST_DTYPES


class DeepIMNet(nn.Module):
    """DeepIM's pose-matching network (FlowNetSimple encoder, FC256 x 2, quaternion and translation heads).

    Args:
        config: the architecture; ``NetworkConfig()`` is the paper's 8-channel 480x640 network.

    See the module docstring for layers, initialisation and parameter counts.
    """

    _conv1_space_to_depth: bool = False

    @property
    def conv1_space_to_depth(self) -> bool:
        """Compute conv1 (7x7/2) as the equal stride-1 4x4 convolution over 4x the channels
        (:func:`deepim_warp.fused.space_to_depth_conv`): the same result to rounding, from the same weights (so
        nothing saved changes); a choice of speed on CUDA, where cuDNN runs the few-channel strided form slowly
        (``benchmarks/conv1.py``). False by default; set it on an instance, to a bool (a ``BoolTypeError``
        otherwise: ``"no"`` was taken as True)."""
        return self._conv1_space_to_depth

    @conv1_space_to_depth.setter
    def conv1_space_to_depth(self, value: bool) -> None:
        self._conv1_space_to_depth = check_bool(value, "conv1_space_to_depth")

    def __init__(self, config: NetworkConfig | None = None) -> None:
        super().__init__()
        if config is None:
            config = NetworkConfig()
        if not isinstance(config, NetworkConfig):
            raise TypeError(f"config: expected a NetworkConfig, got {type(config).__name__}")
        self.config = config
        self.delta_mode = "disentangled"
        """How the predicted update is applied (:func:`deepim_warp.geometry.delta_to_pose`'s ``mode``): the
        training run's ``delta_mode``, recorded by :func:`save_model` and read back by :func:`load_model`;
        :func:`deepim_warp.refine.refine` applies it."""
        self.zoom_lambda = 1.4
        """The zoom box's enlargement (paper eq. 1's lambda) the network was trained with, recorded and read
        back likewise; :func:`deepim_warp.refine.refine` crops with it."""

        self.encoder = nn.ModuleDict()
        c_in = config.in_channels
        self._widths: dict[str, int] = {}
        for name, k, s, base in _ENCODER:
            c_out = config.width(base)
            self.encoder[name] = nn.Conv2d(c_in, c_out, k, stride=s, padding=k // 2)
            self._widths[name] = c_out
            c_in = c_out

        c6 = self._widths["conv6_1"]
        if config.reduce_channels is not None:
            self.reduce = nn.Conv2d(c6, config.reduce_channels, 1)
            c_flat = config.reduce_channels
        else:
            self.reduce = None
            c_flat = c6
        h6, w6 = config.feature_size()
        self.fc1 = nn.Linear(c_flat * h6 * w6, config.fc_dim)
        self.fc2 = nn.Linear(config.fc_dim, config.fc_dim)
        self.quat_head = _HeadBank(config.num_heads, config.fc_dim, 4)
        self.trans_head = _HeadBank(config.num_heads, config.fc_dim, 3)

        if config.aux_heads:
            d5, d4 = config.width(_DECONV5_WIDTH), config.width(_DECONV4_WIDTH)
            c5, c4 = self._widths["conv5_1"], self._widths["conv4_1"]
            self.aux = nn.ModuleDict(
                {
                    "deconv5": nn.ConvTranspose2d(c6, d5, 4, stride=2, padding=1),
                    "deconv4": nn.ConvTranspose2d(d5 + c5, d4, 4, stride=2, padding=1),
                    "flow": nn.Conv2d(d4 + c4, 2, 1),
                    "mask": nn.Conv2d(d4 + c4, 1, 1),
                }
            )
        else:
            self.aux = None
        self._init_weights()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.ConvTranspose2d):
                # torch's fan-in of a transposed conv's (in, out, kh, kw) weight is out * kh * kw; an output
                # pixel sums in * (kh / sh) * (kw / sw) taps (1024 * 2 * 2 for deconv5, not 512 * 4 * 4).
                taps = m.in_channels * m.kernel_size[0] * m.kernel_size[1] // (m.stride[0] * m.stride[1])
                gain = nn.init.calculate_gain("leaky_relu", _LEAK)
                nn.init.normal_(m.weight, 0.0, gain / math.sqrt(taps))
                nn.init.zeros_(m.bias)
            elif isinstance(m, (nn.Conv2d, nn.Linear)):
                nn.init.kaiming_normal_(m.weight, a=_LEAK, mode="fan_in", nonlinearity="leaky_relu")
                nn.init.zeros_(m.bias)
        # conv1: draw the RGB weights with the fan-in of the 6 RGB channels, zero the mask/depth ones.
        conv1 = self.encoder["conv1"]
        with torch.no_grad():
            rgb = torch.empty_like(conv1.weight[:, :6])
            nn.init.kaiming_normal_(rgb, a=_LEAK, mode="fan_in", nonlinearity="leaky_relu")
            conv1.weight.zero_()
            conv1.weight[:, :6] = rgb
            self.quat_head.weight.zero_()
            self.quat_head.bias.zero_()
            self.quat_head.bias[:, 0] = 1.0
            self.trans_head.weight.zero_()
            self.trans_head.bias.zero_()
        if self.aux is not None:
            for name in ("flow", "mask"):
                nn.init.kaiming_normal_(self.aux[name].weight, mode="fan_in", nonlinearity="linear")
                nn.init.zeros_(self.aux[name].bias)

    @property
    def num_parameters(self) -> int:
        """Total number of parameters, auxiliary heads included (see :func:`count_parameters`)."""
        return count_parameters(self)

    def forward(
        self, x: torch.Tensor, obj_idx: torch.Tensor | None = None, aux: bool = False, centered: bool = False
    ) -> dict[str, torch.Tensor]:
        """Predict the relative pose (and, with ``aux``, flow and observed-mask logits) of a crop stack.

        Args:
            x: (B, C, H, W) float, C = ``config.in_channels`` in the order of :data:`INPUT_CHANNELS`,
                (H, W) = ``config.input_size``.
            obj_idx: (B,) int64 object index in [0, num_objects). Required with ``regressor="separate"``
                and more than one object; otherwise optional (checked if given, unused when shared).
            aux: also run the auxiliary heads (needs ``config.aux_heads``).
            centered: ``x`` comes from :meth:`make_input`, centred already (``center_input``), so ``forward``
                does not subtract 0.5 again.

        Returns:
            dict with ``"quat"`` (B, 4) unit quaternion (w, x, y, z) of the rotation update, ``"trans"``
            (B, 3) disentangled translation update (v_x, v_y, v_z), both at least float32; and with ``aux``:
            ``"flow"`` (B, 2, H, W) flow from the rendered to the observed crop in input-crop pixels,
            ``"mask_logits"`` (B, 1, H, W) logits of the observed mask.

        Raises:
            ShapeError: ``x`` or ``obj_idx`` has the wrong shape.
            TypeError: ``x`` is not floating point, or (outside autocast) not of the weights' dtype; ``obj_idx``
                not an integer tensor.
            ValueError: ``x`` is not on the weights' device; ``obj_idx`` is missing when needed, out of range
                or on the meta device; ``aux`` without aux heads.
        """
        cfg = self.config
        h, w = cfg.input_size
        aux = check_bool(aux, "aux")
        centered = check_bool(centered, "centered")
        prepared = self.conv1_space_to_depth and x.dim() == 4 and x.shape[1] == 4 * cfg.in_channels
        try:
            if prepared:  # make_input's space-to-depth layout (conv1_space_to_depth)
                if not centered:
                    raise ValueError("x: a space-to-depth input comes from make_input, centred: pass centered=True")
                (B,) = check_shape(x, ("B", 4 * cfg.in_channels, *self._s2d_size()), "x").values()
            else:
                (B,) = check_shape(x, ("B", cfg.in_channels, h, w), "x").values()
        except ShapeError as e:
            raise ShapeError(
                f"{e}; this network was built for in_channels={cfg.in_channels} (use_depth={cfg.use_depth}) "
                f"and input_size={cfg.input_size} (H and W multiples of 32; conv6 is at 1/64, rounded up)"
                + (f", or make_input's space-to-depth layout (B, {4 * cfg.in_channels}, {self._s2d_size()[0]}, "
                   f"{self._s2d_size()[1]})" if self.conv1_space_to_depth else "")
            ) from None
        check_float(x, "x")
        wt = self.encoder["conv1"].weight  # (torch's own error for either mismatch names a conv's bias)
        if x.device != wt.device or (x.dtype != wt.dtype and not _autocast_casts(x, wt)):
            want, got = str(wt.dtype).removeprefix("torch."), str(x.dtype).removeprefix("torch.")
            raise (ValueError if x.device != wt.device else TypeError)(
                f"x: expected {want} on {wt.device}, the network's weights (under autocast float16, bfloat16 or "
                f"float32), got {got} on {x.device}"
            )
        idx = self._check_obj_idx(obj_idx, B, x.device)
        if aux and self.aux is None:
            raise ValueError("aux: this network was built with aux_heads=False, so aux=True is not available")

        feats: dict[str, torch.Tensor] = {}
        f = x
        if cfg.center_input and not centered:  # RGB x2 and the two masks; the depth channels stay as they are
            f = x - 0.5 if not cfg.use_depth else torch.cat([x[:, :_CENTRED] - 0.5, x[:, _CENTRED:]], dim=1)
        for name, *_ in _ENCODER:
            s2d = name == "conv1" and self.conv1_space_to_depth
            f = conv_leaky_relu(self.encoder[name], f, _LEAK, space_to_depth=s2d, prepared=s2d and prepared)
            feats[name] = f
        c6 = f

        if self.reduce is not None:
            f = conv_leaky_relu(self.reduce, f, _LEAK)
        hid = F.leaky_relu(self.fc1(f.flatten(1)), _LEAK)
        hid = F.leaky_relu(self.fc2(hid), _LEAK)
        q = self.quat_head(hid, idx)
        t = self.trans_head(hid, idx)
        out_dtype = torch.promote_types(q.dtype, torch.float32)
        q = q.to(out_dtype)
        q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(1e-12)
        out = {"quat": q, "trans": t.to(out_dtype)}

        if aux:
            c5, c4 = feats["conv5_1"], feats["conv4_1"]
            d5 = conv_leaky_relu(self.aux["deconv5"], c6, _LEAK)[..., : c5.shape[-2], : c5.shape[-1]]
            d4 = conv_leaky_relu(self.aux["deconv4"], torch.cat([c5, d5], 1), _LEAK)
            g = torch.cat([c4, d4[..., : c4.shape[-2], : c4.shape[-1]]], 1)
            # Both heads upsampled together, bilinearly, as matrix products (fused.bilinear_resize: no atomics in
            # the backward pass), in float32.
            up = bilinear_resize(torch.cat([self.aux["flow"](g), self.aux["mask"](g)], 1), (h, w))
            out["flow"] = up[:, :2]
            out["mask_logits"] = up[:, 2:]
        return out

    def make_input(self, parts: list[torch.Tensor], dtype: torch.dtype | None = None) -> torch.Tensor:
        """The network input from its parts, for ``forward(x, centered=True)``: stacked along channels in the
        order of :data:`INPUT_CHANNELS`, in the memory format of the network's weights and in ``dtype`` (default:
        the parts' promoted float type; bfloat16 under autocast saves the cast), with ``center_input``'s
        ``- 0.5`` applied, all in one write per part (one warp kernel on CUDA). With :attr:`conv1_space_to_depth`
        the stack comes in conv1's space-to-depth layout (:func:`deepim_warp.fused.space_to_depth_input`:
        ``(B, 4 C, (H + 6) / 2, (W + 6) / 2)``), which ``forward`` takes as is.

        Args:
            parts: ``(B, C_i, H, W)`` tensors (float or bool) whose channels add up to ``config.in_channels``; a
                part may not straddle the RGB/mask channels (0 - 7) and the depth ones (8, 9).
        """
        cfg = self.config
        _check_parts(parts)
        shifts, c = [], 0
        for i, p in enumerate(parts):
            k = p.shape[1]
            if c < _CENTRED < c + k:
                raise ValueError(f"parts[{i}]: channels {c} - {c + k - 1} straddle the RGB/mask channels (0 - 7) "
                                 "and the depth ones (8, 9); split it there")
            shifts.append(-0.5 if cfg.center_input and c < _CENTRED else 0.0)
            c += k
        if c != cfg.in_channels:
            raise ShapeError(f"parts: expected {cfg.in_channels} channels in all, got {c}")
        fmt = self.encoder["conv1"].weight.is_contiguous(memory_format=torch.channels_last)
        k = self.encoder["conv1"].kernel_size[0] if self.conv1_space_to_depth else 0
        return stack_input(parts, channels_last=fmt, dtype=dtype, shifts=shifts, space_to_depth=k)

    def _s2d_size(self) -> tuple[int, int]:
        """The height and width of :meth:`make_input`'s space-to-depth layout."""
        _, hh, wh = space_to_depth_layout(*self.config.input_size, self.encoder["conv1"].kernel_size[0])
        return hh, wh

    def _check_obj_idx(self, obj_idx: torch.Tensor | None, B: int, device: torch.device) -> torch.Tensor | None:
        cfg = self.config
        if obj_idx is None:
            if cfg.regressor == "separate" and cfg.num_objects > 1:
                raise ValueError(
                    f"obj_idx: required with regressor='separate' and num_objects={cfg.num_objects}, got None"
                )
            return None
        check_shape(obj_idx, (B,), "obj_idx")
        if obj_idx.is_floating_point() or obj_idx.is_complex() or obj_idx.dtype == torch.bool:
            raise TypeError(f"obj_idx: expected an integer tensor, got {obj_idx.dtype}")
        if device.type != "meta" and obj_idx.device.type == "meta":  # (a network on the meta device, for shapes,
            check_has_data(obj_idx, "obj_idx")  # takes meta indices, unread; one on mps takes them there)
        readable = B and obj_idx.device.type != "meta"
        if checking_values() and readable and (int(obj_idx.min()) < 0 or int(obj_idx.max()) >= cfg.num_objects):
            raise ValueError(
                f"obj_idx: expected values in [0, {cfg.num_objects}), got min {int(obj_idx.min())}, "
                f"max {int(obj_idx.max())}"
            )
        if cfg.regressor == "shared":
            return None
        return obj_idx.to(device=device, dtype=torch.long)


def depth_parts(rendered: torch.Tensor, observed: torch.Tensor, T: torch.Tensor) -> list[torch.Tensor]:
    """The depth variant's two input channels (8, 9 of :data:`INPUT_CHANNELS`) from the zoomed depth crops:
    rendered and observed depth minus the current pose's ``t_z``, 0 where a crop has no depth. One definition
    for refinement and training.

    Args:
        rendered: ``(B, 1, h, w)`` rendered depth crop at pose ``T``, metres, 0 where empty.
        observed: ``(B, 1, h, w)`` observed depth crop, metres, 0 where unknown.
        T: ``(B, 4, 4)`` the current (rendered) poses.
    """
    dims = check_shape(rendered, ("B", 1, "h", "w"), "rendered")
    check_shape(observed, (dims["B"], 1, dims["h"], dims["w"]), "observed")
    check_shape(T, (dims["B"], 4, 4), "T")
    tz = T[:, 2, 3].float()[:, None, None, None]
    d_r, d_o = rendered.float(), observed.float()
    return [torch.where(d_r > 0, d_r - tz, 0.0), torch.where(d_o > 0, d_o - tz, 0.0)]


def stack_input(parts: list[torch.Tensor], channels_last: bool = False, dtype: torch.dtype | None = None,
                shifts: list[float] | None = None, space_to_depth: int = 0) -> torch.Tensor:
    """The network input: ``(B, C_i, H, W)`` parts stacked along channels (``torch.cat(parts, 1)``), written
    once straight into channels_last memory where asked (a cat followed by a layout copy is two passes), in
    ``dtype`` (default: the parts' promoted type, at least float32 where a part is bool), each part plus its
    ``shifts[i]`` (default 0) in the same pass. On CUDA, channels_last, from float32 parts: one warp kernel for
    all the parts (:func:`deepim_warp.fused.stack_channels_last`); else one torch write per part.
    ``space_to_depth=k``: that stack in the layout of :func:`deepim_warp.fused.space_to_depth_input` ``(stack,
    k)`` (the kernel writes it in the same pass; elsewhere it is rearranged after)."""
    channels_last = check_bool(channels_last, "channels_last")
    _check_parts(parts)
    b, _, h, w = parts[0].shape
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    if dtype is None:
        dtype = functools.reduce(torch.promote_types, (p.dtype for p in parts))
        if not dtype.is_floating_point:
            dtype = torch.promote_types(dtype, torch.get_default_dtype())
    if channels_last and parts[0].is_cuda:  # one warp kernel where the parts allow (fused.stack_channels_last)
        x = stack_channels_last(parts, dtype, shifts if shifts is not None else [0.0] * len(parts), space_to_depth)
        if x is not None:
            return x
    x = torch.empty(b, sum(p.shape[1] for p in parts), h, w, dtype=dtype, device=parts[0].device, memory_format=fmt)
    c = 0
    for i, p in enumerate(parts):
        out = x[:, c : c + p.shape[1]]
        shift = shifts[i] if shifts is not None else 0.0
        if shift:
            torch.add(p, shift, out=out)
        else:
            out.copy_(p)
        c += p.shape[1]
    return space_to_depth_input(x, space_to_depth) if space_to_depth else x


def _check_parts(parts: list[torch.Tensor]) -> None:
    """Each part a ``(B, C_i, H, W)`` tensor with the first one's B, H and W, as ``torch.cat(parts, 1)``
    asks (the writes into slices of one buffer would broadcast a smaller part, or leave a slice unwritten)."""
    if not isinstance(parts, (list, tuple)) or not parts:
        raise ValueError(f"parts: expected a non-empty list of (B, C_i, H, W) tensors, got {parts!r:.80}")
    dims = check_shape(parts[0], ("B", "C", "H", "W"), "parts[0]")
    for i, p in enumerate(parts[1:], 1):
        check_shape(p, (dims["B"], "C", dims["H"], dims["W"]), f"parts[{i}]")


def count_parameters(model: nn.Module, include_aux: bool = True, trainable_only: bool = False) -> int:
    """Number of parameters of ``model``.

    Args:
        model: any module; for a :class:`DeepIMNet` the auxiliary heads live under ``aux.``.
        include_aux: count the auxiliary heads' parameters (names starting with ``aux.``).
        trainable_only: count only parameters with ``requires_grad``.
    """
    include_aux = check_bool(include_aux, "include_aux")
    trainable_only = check_bool(trainable_only, "trainable_only")
    total = 0
    for name, p in model.named_parameters():
        if not include_aux and name.startswith("aux."):
            continue
        if trainable_only and not p.requires_grad:
            continue
        total += p.numel()
    return total


def save_model(model: DeepIMNet, path: str | os.PathLike, dtype: torch.dtype | None = None,
               train_iter: int | None = None) -> Path:
    """Write a network's weights as safetensors, its config (and its :attr:`~DeepIMNet.delta_mode` and
    :attr:`~DeepIMNet.zoom_lambda`) in the file's metadata and in a ``.json`` beside it.

    The file is written atomically (temporary file, then rename). No pickle is involved.

    Args:
        model: the network to save.
        path: the weights file, conventionally ``*.safetensors``; the config goes to the same path with the
            suffix ``.json``.
        dtype: store floating-point tensors in this dtype (e.g. ``torch.bfloat16`` halves the size);
            None keeps the model's dtype. :func:`load_model` converts back into a float32 model.
        train_iter: the number of unrolled iterations the network was trained with, recorded so that a
            tool can refine with that many by default (:func:`trained_iterations`); None: not recorded.

    Returns:
        The path of the weights file.

    Raises:
        PathTypeError: ``path`` is not a path (None, ``""``). IsADirectoryError: ``path`` or its ``.json`` is a
        folder. NotADirectoryError: a file is in the way of its folder. All before anything is written.
    """
    if not isinstance(model, DeepIMNet):
        raise TypeError(f"model: expected a DeepIMNet, got {type(model).__name__}")
    path = check_write_path(path, "path")
    if path.suffix == ".json":
        raise ValueError(f"path: the weights file must not end in .json (the config goes there), got {path}")
    check_write_path(path.with_suffix(".json"), "path")  # (the config beside it: both refused before either is written)
    if dtype is not None and not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise ValueError(f"dtype: expected a floating-point torch.dtype or None, got {dtype!r}")
    if train_iter is not None:
        train_iter = check_int(train_iter, "train_iter", 1)
    tensors = {}
    for k, v in model.state_dict().items():
        v = v.detach()
        if dtype is not None and v.is_floating_point():
            v = v.to(dtype)
        tensors[k] = v.cpu().contiguous()
    config_json = json.dumps(model.config.to_dict(), sort_keys=True)
    usage = _usage(model)
    metadata = {"format": _FORMAT, "format_version": _FORMAT_VERSION, "config": config_json,
                "delta_mode": usage["delta_mode"], "zoom_lambda": repr(usage["zoom_lambda"])}
    if train_iter is not None:
        metadata["train_iter"] = str(train_iter)
    atomic_write(path, lambda tmp: save_file(tensors, str(tmp), metadata=metadata))
    beside = {
        "format": _FORMAT,
        "format_version": _FORMAT_VERSION,
        "weights": path.name,
        "dtype": str(dtype or next(model.parameters()).dtype).removeprefix("torch."),
        "num_parameters": count_parameters(model),
        "config": model.config.to_dict(),
        **usage,
        **({"train_iter": train_iter} if train_iter is not None else {}),
    }
    atomic_write(path.with_suffix(".json"), lambda tmp: tmp.write_text(json.dumps(beside, indent=2) + "\n"))
    return path


def _usage(model: DeepIMNet) -> dict:
    """The model's :attr:`~DeepIMNet.delta_mode` and :attr:`~DeepIMNet.zoom_lambda`, checked."""
    from deepim_warp.geometry import DeltaMode

    if model.delta_mode not in typing.get_args(DeltaMode):
        raise ValueError(f"model.delta_mode: expected one of {typing.get_args(DeltaMode)}, got {model.delta_mode!r}")
    lam = model.zoom_lambda
    if isinstance(lam, bool) or not isinstance(lam, (int, float)) or not 0 < lam < math.inf:
        raise ValueError(f"model.zoom_lambda: expected a finite number > 0, got {lam!r}")
    return {"delta_mode": model.delta_mode, "zoom_lambda": float(lam)}


def trained_iterations(path: str | os.PathLike) -> int | None:
    """The unrolled iterations a weights file's network was trained with (:func:`save_model`'s
    ``train_iter``), or None where the file does not record it."""
    value = _read_metadata(path).get("train_iter")
    return int(value) if value is not None else None


def weights_config(path: str | os.PathLike) -> NetworkConfig:
    """The :class:`NetworkConfig` a weights file records (read from its metadata, no tensors loaded), e.g. to
    tell a depth variant before loading it."""
    return NetworkConfig.from_dict(json.loads(_read_metadata(path)["config"]))


def _read_metadata(path: object) -> dict:
    path = check_file(path, "path", "weights file")
    try:
        with safe_open(str(path), framework="pt") as f:
            metadata = f.metadata() or {}
    except SafetensorError as e:
        raise ValueError(f"path: {path} is not a safetensors file ({e})") from None
    if metadata.get("format") != _FORMAT or "config" not in metadata:
        raise ValueError(
            f"path: {path} is not a deepim-warp network weights file (metadata format "
            f"{metadata.get('format')!r}, expected {_FORMAT!r} with a 'config' entry)"
        )
    return metadata


def load_model(path: str | os.PathLike, device: torch.device | str | None = None) -> DeepIMNet:
    """Rebuild a network from a file written by :func:`save_model` (float32, eval mode).

    The config is read from the safetensors metadata (the ``.json`` beside it is for people and tools), and
    with it :attr:`DeepIMNet.delta_mode` and :attr:`DeepIMNet.zoom_lambda`.

    Args:
        path: the ``.safetensors`` weights file.
        device: where to put the model; None: CPU.

    Raises:
        FileNotFoundError: ``path`` does not exist. IsADirectoryError: ``path`` is a folder.
        PathTypeError: ``path`` is not a path (None, ``""``); a ``TypeError`` and a ``ValueError``.
        ValueError: ``path`` is not a safetensors file, or not a deepim-warp network file, or its tensors
            do not match the stored config.
    """
    path = check_file(path, "path", "weights file")
    metadata = _read_metadata(path)
    config = NetworkConfig.from_dict(json.loads(metadata["config"]))
    model = DeepIMNet(config)
    state = load_file(str(path))
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(f"path: the tensors in {path} do not match its stored config: {e}") from None
    # Files written before these were recorded hold the defaults they were trained with.
    model.delta_mode = metadata.get("delta_mode", "disentangled")
    model.zoom_lambda = float(metadata.get("zoom_lambda", 1.4))
    _usage(model)
    if device is not None:
        model = model.to(device)
    return model.eval()
