"""Synthetic training scenes, rendered on the training device inside the step (paper sections 4.1, 4.4, 4.5).

:func:`synthesize` draws a batch of scenes from an asset bundle (:mod:`deepim_warp.training.assets`) and
returns everything one DeepIM training step needs of the *observed* side, plus the ground truth and the
initial (rendered) pose:

1. Objects. Style ``"ycb"`` (YCB-Video, paper 4.5): the target plus one other object placed close to it,
   in front of it, overlapping it in the image, so that the target is partially occluded. Style
   ``"occlusion"`` (Occlusion LINEMOD, paper 4.4): 3 to 8 objects clustered around the target. Style
   ``"single"`` (LINEMOD): the target alone. Objects come from one split of the bundle only (``"train"``
   by default: an unseen object is never drawn for training), all different within a scene when the split
   has enough of them.
2. Poses. Rotations uniform among those whose elevation (the angle of the camera above the object's
   horizontal plane, objects being z up) lies in a range; translations from a normal distribution (the
   YCB-Video camera and depths by default), kept so the target's centre projects inside the image and
   its projected size stays within bounds.
3. Rendering. One :func:`~deepim_warp.render.render` call per batch draws every object of every scene
   (``mesh_ids (B, N)`` with -1 for empty slots), with a random light per image and the background
   replaced by a real photo from the bundle or a procedural image (noise, gradient, stripes, checks). A
   visibility-only :func:`~deepim_warp.render.zbuffer` pass before it measures how much of the target
   each scene leaves visible: a scene that hides more than ``1 - min_visible_fraction`` of the target
   loses the objects in front of it (so every sample has a usable observed mask). Scenes of at most two
   slots (``"ycb"``, ``"single"``) are then shaded from that pass's z-buffers (the scene's, or the target's
   alone where its occluder went), not rasterized again.
4. Observation. Colour (brightness, contrast, saturation, hue; one affine map per image in kornia's YUV),
   Gaussian blur (kornia) and pixel noise; the target's visible mask from the instance map, randomly dilated
   by up to 10 px (3x3 steps, alternating square and cross); the scene's depth.
5. Initial pose (paper 4.1): each Euler angle of the ground truth + N(0, 15 deg^2), redrawn while the
   angular distance to the ground truth exceeds 45 deg; translation + N(0, 1 cm), N(0, 1 cm), N(0, 5 cm)
   (:func:`sample_pose_noise`).

Randomness: every draw comes from one CPU ``torch.Generator``; small parameters are drawn on the CPU
(float64 for poses, so a seed gives the same poses on every device), and image-sized noise from a device
generator seeded from it. A seed therefore reproduces a batch exactly on a given device.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Literal

import kornia
import torch
import torch.nn.functional as F
from deepim_warp.kernels.raster import EMPTY_KEY
from deepim_warp.training.assets import Assets
from torch.profiler import record_function

from deepim_warp.checks import (
    check_bool,
    check_float,
    check_image_size,
    check_int,
    check_int_pair,
    check_shape,
    trusted,
)
from deepim_warp.geometry import angular_distance, euler_to_rotation_matrix, rotation_matrix_to_euler
from deepim_warp.render import HEADLIGHT, project_vertices, random_lights, render, zbuffer
from deepim_warp.transfer import to_device

__all__ = ["MissingObjectsError", "SynthBatch", "SynthConfig", "check_objects", "draw_euler_noise",
           "sample_pose_noise", "synthesize"]

_REF_SIZE = (480, 640)


def _finite(v) -> bool:
    """A finite real number (not a bool: ``True`` would pass for 1)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _pair(x, name: str, lo: float | None = None, hi: float | None = None, ordered: bool = True) -> None:
    if not (isinstance(x, tuple) and len(x) == 2 and all(_finite(v) for v in x)):
        raise ValueError(f"{name}: expected a tuple of 2 finite numbers, got {x!r}")
    if ordered and x[0] > x[1]:
        raise ValueError(f"{name}: expected (low, high) with low <= high, got {x!r}")
    if (lo is not None and min(x) < lo) or (hi is not None and max(x) > hi):
        raise ValueError(f"{name}: expected values in [{lo}, {hi}], got {x!r}")


def _triple(x, name: str, nonneg: bool = False) -> None:
    if not (isinstance(x, tuple) and len(x) == 3 and all(_finite(v) for v in x)):
        raise ValueError(f"{name}: expected a tuple of 3 finite numbers, got {x!r}")
    if nonneg and min(x) < 0:
        raise ValueError(f"{name}: expected non-negative values, got {x!r}")


def _unit(x, name: str, hi: float = 1.0) -> None:
    if not _finite(x) or not (0.0 <= x <= hi):
        raise ValueError(f"{name}: expected a number in [0, {hi}], got {x!r}")


@dataclass(frozen=True)
class SynthConfig:
    """How :func:`synthesize` draws scenes. Frozen; checked on construction (errors name the field)."""

    style: Literal["ycb", "occlusion", "single"] = "ycb"
    """``"ycb"``: the target plus one nearby occluder (paper 4.5); ``"occlusion"``: ``num_objects`` objects
    clustered around the target (paper 4.4); ``"single"``: the target alone (LINEMOD-style)."""

    split: Literal["train", "unseen", "all"] = "train"
    """Which of the bundle's objects appear (targets and other objects alike). Training uses ``"train"``;
    the unseen-object benchmark ``"unseen"``."""

    target_names: tuple[str, ...] = ()
    """Restrict targets to these bundle names (e.g. the 21 YCB-Video objects; ``ycb/`` and ``user/`` may be left
    off where only one mesh has the rest); others still occlude. Empty: any object of ``split``."""

    image_size: tuple[int, int] = (480, 640)
    """(H, W) of the observed image, pixels."""

    focal_px: tuple[float, float] = (1066.778, 1067.487)
    """(fx, fy) at 640x480 (the YCB-Video camera), scaled with ``image_size``."""

    principal_px: tuple[float, float] = (312.9869, 241.3109)
    """(cx, cy) at 640x480, scaled with ``image_size`` (pixel centres at integers)."""

    focal_jitter: float = 0.0
    """Per-image relative jitter of the focal length: both multiplied by U(1 - j, 1 + j)."""

    elevation_deg: tuple[float, float] = (-20.0, 90.0)
    """Range of the camera's elevation above each object's x-y plane (objects are z up), degrees.
    (-90, 90) gives uniformly random rotations."""

    translation_mean: tuple[float, float, float] = (0.0, 0.0, 0.8)
    """Mean (x, y, z) of the target's translation in the camera frame, metres."""

    translation_std: tuple[float, float, float] = (0.08, 0.06, 0.15)
    """Standard deviation of (x, y, z) of the target's translation, metres."""

    depth_range: tuple[float, float] = (0.4, 1.5)
    """Every object's depth (camera z of its centre) is clamped into this range, metres."""

    size_fraction: tuple[float, float] = (0.08, 0.8)
    """The target's projected diameter, as a fraction of min(H, W), is kept in this range by clamping its
    depth (takes precedence over ``depth_range`` for the target); ``"occlusion"`` scenes keep the other
    objects from exceeding the upper bound (the ``"ycb"`` occluder stays in front of the target instead)."""

    center_margin: float = 0.1
    """The target's centre projects at least this fraction of the width/height inside the image borders."""

    occluder_overlap: tuple[float, float] = (0.4, 1.0)
    """``"ycb"``: how far the occluder's bounding circle reaches across the target's, as a fraction of the
    target's bounding-circle diameter (in the image; 0 touches its edge, 1 reaches the far side)."""

    occluder_gap: tuple[float, float] = (0.7, 1.4)
    """``"ycb"``: how far in front of the target the occluder's centre is, as a fraction of the sum of their
    radii (1 and above: their bounding spheres do not intersect)."""

    num_objects: tuple[int, int] = (3, 8)
    """``"occlusion"``: objects per scene, inclusive range (the target is one of them)."""

    cluster_std: tuple[float, float, float] = (0.08, 0.08, 0.1)
    """``"occlusion"``: other objects' translations are the target's plus N(0, std^2) per axis, metres."""

    min_visible_fraction: float = 0.15
    """A scene leaving less than this fraction of the target's (in-image) pixels visible has the objects
    that cover the target removed before rendering."""

    random_light: bool = True
    """A random directional light per image (:func:`~deepim_warp.render.random_lights`); else a headlight."""

    photo_background_prob: float = 0.8
    """Probability of a real photo (else procedural) behind each scene; procedural only if the bundle has none."""

    brightness: float = 0.15
    """Additive brightness jitter U(-b, b)."""

    contrast: float = 0.2
    """Multiplicative contrast jitter U(1 - c, 1 + c)."""

    saturation: float = 0.2
    """Saturation jitter U(1 - s, 1 + s)."""

    hue: float = 0.02
    """Hue shift U(-h, h) as a fraction of the colour circle."""

    blur_prob: float = 0.3
    """Probability that an image is Gaussian-blurred."""

    blur_sigma: tuple[float, float] = (0.3, 1.5)
    """Range of the blur's standard deviation, pixels."""

    noise_std: float = 0.02
    """Pixel noise: each image gets N(0, s^2) noise with s ~ U(0, noise_std)."""

    mask_dilation_max_px: int = 10
    """The observed mask is dilated by a radius drawn uniformly from {0, ..., this} pixels (at most 10)."""

    rotation_noise_deg: float = 15.0
    """Standard deviation of the Gaussian noise added to each Euler angle of the initial pose, degrees."""

    max_rotation_deg: float = 45.0
    """Initial rotations farther than this from the ground truth are redrawn, degrees."""

    translation_noise: tuple[float, float, float] = (0.01, 0.01, 0.05)
    """Standard deviation of the noise added to (x, y, z) of the initial translation, metres."""

    def __post_init__(self):
        if self.style not in ("ycb", "occlusion", "single"):
            raise ValueError(f"style: expected 'ycb', 'occlusion' or 'single', got {self.style!r}")
        if self.split not in ("train", "unseen", "all"):
            raise ValueError(f"split: expected 'train', 'unseen' or 'all', got {self.split!r}")
        if not isinstance(self.target_names, tuple) or not all(isinstance(n, str) for n in self.target_names):
            raise ValueError(f"target_names: expected a tuple of str, got {self.target_names!r}")
        object.__setattr__(self, "image_size", check_image_size(self.image_size, "image_size", 16, types=tuple))
        _pair(self.focal_px, "focal_px", lo=1e-6, ordered=False)
        _pair(self.principal_px, "principal_px", ordered=False)
        _unit(self.focal_jitter, "focal_jitter", hi=0.5)
        _pair(self.elevation_deg, "elevation_deg", lo=-90.0, hi=90.0)
        _triple(self.translation_mean, "translation_mean")
        _triple(self.translation_std, "translation_std", nonneg=True)
        _pair(self.depth_range, "depth_range", lo=0.05)
        _pair(self.size_fraction, "size_fraction", lo=1e-3, hi=10.0)
        _unit(self.center_margin, "center_margin", hi=0.49)
        _pair(self.occluder_overlap, "occluder_overlap", lo=0.0, hi=1.0)
        _pair(self.occluder_gap, "occluder_gap", lo=0.0)
        n = check_int_pair(self.num_objects, "num_objects", 1, "(low, high)", types=tuple)
        if n[0] > n[1]:
            raise ValueError(f"num_objects: expected (low, high) ints with 1 <= low <= high, got {n!r}")
        object.__setattr__(self, "num_objects", n)
        _triple(self.cluster_std, "cluster_std", nonneg=True)
        _unit(self.min_visible_fraction, "min_visible_fraction")
        # (a numpy.bool_ stored as a bool: JSON takes it)
        object.__setattr__(self, "random_light", check_bool(self.random_light, "random_light"))
        _unit(self.photo_background_prob, "photo_background_prob")
        _unit(self.brightness, "brightness")
        _unit(self.contrast, "contrast")
        _unit(self.saturation, "saturation")
        _unit(self.hue, "hue", hi=0.5)
        _unit(self.blur_prob, "blur_prob")
        _pair(self.blur_sigma, "blur_sigma", lo=1e-3, hi=10.0)
        _unit(self.noise_std, "noise_std")
        m = check_int(self.mask_dilation_max_px, "mask_dilation_max_px", 0, 10)
        object.__setattr__(self, "mask_dilation_max_px", m)
        if not _finite(self.rotation_noise_deg) or not self.rotation_noise_deg >= 0:
            raise ValueError(f"rotation_noise_deg: expected a finite number >= 0, got {self.rotation_noise_deg!r}")
        if not _finite(self.max_rotation_deg) or not (0 < self.max_rotation_deg <= 180):
            raise ValueError(f"max_rotation_deg: expected a number in (0, 180], got {self.max_rotation_deg!r}")
        _triple(self.translation_noise, "translation_noise", nonneg=True)

    @property
    def slots(self) -> int:
        """Object slots per scene N: 1 (single), 2 (ycb) or ``num_objects[1]`` (occlusion)."""
        return {"single": 1, "ycb": 2, "occlusion": self.num_objects[1]}[self.style]

    def intrinsics(self) -> torch.Tensor:
        """(3, 3) float64 nominal intrinsics at ``image_size`` (before ``focal_jitter``)."""
        H, W = self.image_size
        sx, sy = W / _REF_SIZE[1], H / _REF_SIZE[0]
        fx, fy = self.focal_px
        cx, cy = self.principal_px
        return torch.tensor([[fx * sx, 0, (cx + 0.5) * sx - 0.5], [0, fy * sy, (cy + 0.5) * sy - 0.5], [0, 0, 1.0]],
                            dtype=torch.float64)

    def field_docs(self) -> dict[str, str]:
        """Field name -> its docstring (for CLI help)."""
        import inspect

        src = inspect.getsource(type(self))
        out = {}
        for f in fields(self):
            i = src.find(f"    {f.name}:")
            j = src.find('"""', i)
            k = src.find('"""', j + 3)
            out[f.name] = " ".join(src[j + 3:k].split()) if i >= 0 and j >= 0 else ""
        return out


@dataclass
class SynthBatch:
    """One batch of synthetic observations, on the synthesis device. B scenes of N slots, H x W pixels.

    Attributes:
        image: (B, 3, H, W) float32 in [0, 1]: the observed image (background replaced, augmented).
        mask: (B, 1, H, W) float32 {0, 1}: the target's visible mask, randomly dilated (the network input).
        mask_visible: (B, 1, H, W) float32 {0, 1}: the target's visible mask, not dilated.
        depth: (B, 1, H, W) float32 metres, camera z of the scene (all objects), 0 on the background.
        K: (B, 3, 3) float32 intrinsics, pixels.
        target: (B,) int64 index of each scene's target into ``assets.meshes``.
        T_gt: (B, 4, 4) float32 object-to-camera pose of the target, metres.
        T_init: (B, 4, 4) float32 initial (rendered) pose, drawn around ``T_gt`` by :func:`sample_pose_noise`.
        visible_fraction: (B,) float32: visible target pixels / target pixels when rendered alone (in-image
            pixels; 0 if the target covers no pixel).
        mesh_ids: (B, N) int64 mesh in each slot (slot 0 is the target), -1 for an empty slot.
        poses: (B, N, 4, 4) float32 object-to-camera pose of each slot (identity in empty slots).
        instance: (B, 1, H, W) int64 instance map: 0 background, i + 1 where slot i is visible.
        dilation_px: (B,) int64 radius the observed mask was dilated by.
        background_kind: (B,) int64: -1 photo, 0 noise, 1 gradient, 2 stripes, 3 checks.
    """

    image: torch.Tensor
    mask: torch.Tensor
    mask_visible: torch.Tensor
    depth: torch.Tensor
    K: torch.Tensor
    target: torch.Tensor
    T_gt: torch.Tensor
    T_init: torch.Tensor
    visible_fraction: torch.Tensor
    mesh_ids: torch.Tensor
    poses: torch.Tensor
    instance: torch.Tensor
    dilation_px: torch.Tensor
    background_kind: torch.Tensor


# --------------------------------------------------------------------------------------------------------------
# pose noise (paper 4.1)


def _check_generator(generator, name: str = "generator") -> torch.Generator:
    if not isinstance(generator, torch.Generator):
        raise TypeError(f"{name}: expected a torch.Generator, got {type(generator).__name__}")
    if generator.device.type != "cpu":
        raise ValueError(f"{name}: expected a CPU torch.Generator (device-sized noise is seeded from it), "
                         f"got one on {generator.device}")
    return generator


def draw_euler_noise(n: int, std_deg: float, generator: torch.Generator) -> torch.Tensor:
    """(n, 3) float64 Gaussian noise for the three Euler angles, radians, std ``std_deg`` degrees (no rejection)."""
    n = check_int(n, "n")
    _check_generator(generator)
    return torch.randn(n, 3, generator=generator, dtype=torch.float64) * math.radians(std_deg)


def _project_rotation(R: torch.Tensor) -> torch.Tensor:
    """Nearest rotation (SVD), float64: removes float32 round-off before exact float64 geometry."""
    U, _, Vh = torch.linalg.svd(R)
    d = torch.linalg.det(U @ Vh)
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    return U @ D @ Vh


def sample_pose_noise(
    T_gt: torch.Tensor, config: SynthConfig, generator: torch.Generator, max_rounds: int = 1000
) -> torch.Tensor:
    """Initial poses around ``T_gt`` drawn with DeepIM's noise (paper 4.1; the original code's convention).

    Rotation: the ground truth's Euler angles (static x, y, z; :func:`~deepim_warp.geometry.rotation_matrix_to_euler`)
    each get N(0, ``rotation_noise_deg``^2); a draw whose angular distance to the ground truth exceeds
    ``max_rotation_deg`` is redrawn (only the rejected samples are redrawn, vectorised). Translation: + N(0,
    ``translation_noise``^2) per axis (1 cm, 1 cm, 5 cm by default). Computed in float64 on the CPU from
    ``generator`` (so a seed gives the same poses on every device), returned in ``T_gt``'s dtype and device.

    Args:
        T_gt: (B, 4, 4) float object-to-camera poses, metres.
        config: a :class:`SynthConfig` (its ``rotation_noise_deg``, ``max_rotation_deg``, ``translation_noise``).
        generator: a CPU ``torch.Generator``.
        max_rounds: give up after this many redraw rounds (a noise far wider than the bound).

    Returns:
        (B, 4, 4) initial poses, each within ``max_rotation_deg`` of its ``T_gt``.

    Raises:
        ShapeError / TypeError / ValueError naming ``T_gt``, ``config`` or ``generator``; RuntimeError when
        ``max_rounds`` pass with samples still rejected.
    """
    if not isinstance(config, SynthConfig):
        raise TypeError(f"config: expected a SynthConfig, got {type(config).__name__}")
    _check_generator(generator)
    check_shape(T_gt, ("B", 4, 4), "T_gt")
    check_float(T_gt, "T_gt")
    from deepim_warp.checks import check_finite, check_rotation

    check_finite(T_gt, "T_gt")
    check_rotation(T_gt[:, :3, :3], "T_gt")
    T = T_gt.detach().to("cpu", torch.float64)
    R_gt = _project_rotation(T[:, :3, :3])
    euler_gt = rotation_matrix_to_euler(R_gt)
    B = T.shape[0]
    limit = math.radians(config.max_rotation_deg)
    euler = euler_gt + draw_euler_noise(B, config.rotation_noise_deg, generator)
    R = euler_to_rotation_matrix(euler)
    bad = angular_distance(R, R_gt) > limit
    rounds = 0
    while bool(bad.any()):
        rounds += 1
        if rounds > max_rounds:
            raise RuntimeError(
                f"config: {int(bad.sum())} initial rotations still farther than max_rotation_deg="
                f"{config.max_rotation_deg} after {max_rounds} redraws with rotation_noise_deg="
                f"{config.rotation_noise_deg}"
            )
        idx = bad.nonzero()[:, 0]
        e = euler_gt[idx] + draw_euler_noise(len(idx), config.rotation_noise_deg, generator)
        R_new = euler_to_rotation_matrix(e)
        R[idx] = R_new
        bad = torch.zeros_like(bad)
        bad[idx] = angular_distance(R_new, R_gt[idx]) > limit
    t = T[:, :3, 3] + torch.randn(B, 3, generator=generator, dtype=torch.float64) * torch.tensor(
        config.translation_noise, dtype=torch.float64)
    out = torch.eye(4, dtype=torch.float64).repeat(B, 1, 1)
    out[:, :3, :3] = R
    out[:, :3, 3] = t
    return to_device(out, T_gt.device, T_gt.dtype)


# --------------------------------------------------------------------------------------------------------------
# scene poses


def _align(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) rotations taking unit vectors ``a`` (B, 3) onto ``b`` (B, 3) (Rodrigues; antiparallel safe)."""
    v = torch.cross(a, b, dim=-1)
    c = (a * b).sum(-1)
    vx = torch.zeros(a.shape[0], 3, 3, dtype=a.dtype)
    vx[:, 0, 1], vx[:, 0, 2], vx[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    vx = vx - vx.transpose(1, 2)
    eye = torch.eye(3, dtype=a.dtype).expand_as(vx)
    R = eye + vx + vx @ vx / (1 + c).clamp(min=1e-12)[:, None, None]
    anti = c < -1 + 1e-9
    if bool(anti.any()):  # 180 degrees about any axis perpendicular to a
        aa = a[anti]
        helper = torch.where(aa[:, :1].abs() < 0.9, torch.tensor([[1.0, 0, 0]], dtype=a.dtype),
                             torch.tensor([[0, 1.0, 0]], dtype=a.dtype))
        n = F.normalize(torch.cross(aa, helper, dim=-1), dim=-1)
        R[anti] = 2 * n[:, :, None] * n[:, None, :] - torch.eye(3, dtype=a.dtype)
    return R


def _axis_angle(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """(B, 3, 3) rotations by ``angle`` (B,) radians about unit ``axis`` (B, 3)."""
    x, y, z = axis.unbind(-1)
    c, s, C = angle.cos(), angle.sin(), 1 - angle.cos()
    return torch.stack([
        c + x * x * C, x * y * C - z * s, x * z * C + y * s,
        y * x * C + z * s, c + y * y * C, y * z * C - x * s,
        z * x * C - y * s, z * y * C + x * s, c + z * z * C,
    ], -1).reshape(-1, 3, 3)


def _rotations(t: torch.Tensor, elevation_deg: tuple[float, float], g: torch.Generator) -> torch.Tensor:
    """(B, 3, 3) float64 R_co, uniform among rotations whose camera elevation (object z up) is in range.

    The camera direction in the object frame is drawn uniformly on the spherical band of the elevation range
    (sin of the elevation uniform, azimuth uniform), turned onto the object-to-camera ray ``-t``, then rolled
    uniformly about that ray: exactly the uniform distribution on rotations conditioned on the band.
    """
    B = t.shape[0]
    lo, hi = (math.sin(math.radians(e)) for e in elevation_deg)
    sin_el = lo + (hi - lo) * torch.rand(B, generator=g, dtype=torch.float64)
    az = 2 * math.pi * torch.rand(B, generator=g, dtype=torch.float64)
    cos_el = (1 - sin_el**2).clamp(min=0).sqrt()
    d_o = torch.stack([cos_el * az.cos(), cos_el * az.sin(), sin_el], -1)  # object -> camera, object frame
    to_cam = F.normalize(-t, dim=-1)  # object -> camera, camera frame
    roll = 2 * math.pi * torch.rand(B, generator=g, dtype=torch.float64)
    return _axis_angle(to_cam, roll) @ _align(d_o, to_cam)


def _clamp_into_view(t: torch.Tensor, K: torch.Tensor, size: tuple[int, int], margin: float) -> torch.Tensor:
    """Clamp x, y of translations (B, 3) so the centre projects at least ``margin`` inside the image."""
    H, W = size
    z = t[:, 2]
    fx, fy, cx, cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
    x = torch.maximum(torch.minimum(t[:, 0], ((1 - margin) * W - 0.5 - cx) * z / fx), (margin * W - 0.5 - cx) * z / fx)
    y = torch.maximum(torch.minimum(t[:, 1], ((1 - margin) * H - 0.5 - cy) * z / fy), (margin * H - 0.5 - cy) * z / fy)
    return torch.stack([x, y, z], -1)


class MissingObjectsError(ValueError):
    """The bundle has none of the objects a :class:`SynthConfig` draws: none in its ``split``, or a target name
    that is not in the bundle or not in that split (a bundle of your own meshes, all packed ``unseen``, has no
    ``"train"`` objects; one without held-out objects has no ``"unseen"`` ones)."""


def check_objects(assets: Assets, config: SynthConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The objects ``config`` draws from ``assets``: ``(pool, targets)``, (K,) int64 CPU indices into
    ``assets.meshes`` of the objects of ``config.split`` and of those that may be targets (``target_names``,
    else the whole pool).

    Raises:
        MissingObjectsError: the split is empty, or a target name is not in the bundle or not in the split.
    """
    pool = assets.indices(config.split)
    if len(pool) == 0:
        counts = {s: assets.splits.count(s) for s in ("train", "unseen")}
        raise MissingObjectsError(f"config.split: the bundle {assets.path!r} has no {config.split!r} objects "
                                  f"(it has {counts['train']} train and {counts['unseen']} unseen)")
    if not config.target_names:
        return pool, pool
    found, unknown = [], []
    for n in config.target_names:
        try:
            found.append(assets.index(n))
        except KeyError:
            unknown.append(n)
    if unknown:
        shown = ", ".join(assets.names[:10]) + (", ..." if len(assets.names) > 10 else "")
        raise MissingObjectsError(f"config.target_names: {unknown} are not in the bundle {assets.path!r} "
                                  f"(its objects: {shown})")
    tpool = torch.tensor(found, dtype=torch.long)
    in_split = set(pool.tolist())
    outside = [n for n, i in zip(config.target_names, tpool.tolist(), strict=True) if i not in in_split]
    if outside:
        raise MissingObjectsError(f"config.target_names: {outside} are not in split {config.split!r}")
    return pool, tpool


def _scene_layout(assets: Assets, config: SynthConfig, B: int, g: torch.Generator):
    """Meshes and poses of every slot (CPU, float64 poses): mesh_ids (B, N), T (B, N, 4, 4), K (B, 3, 3)."""
    pool, tpool = check_objects(assets, config)
    N = config.slots
    target = tpool[torch.randint(len(tpool), (B,), generator=g)]
    ids = torch.full((B, N), -1, dtype=torch.long)
    ids[:, 0] = target
    if N > 1:
        P = len(pool)
        if P == 1:
            ids[:, 1:] = pool[0]
        else:  # a random order of the pool without the target; repeated only if the split is too small
            score = torch.rand(B, P, generator=g)
            score[pool[None, :] == target[:, None]] = 2.0  # sorts last
            order = score.argsort(dim=1)
            n_other = P - 1 if bool((pool[None, :] == target[:, None]).any(1).all()) else P
            ids[:, 1:] = pool[order[:, torch.arange(N - 1) % n_other]]
        if config.style == "occlusion":
            lo, hi = config.num_objects
            n_obj = torch.randint(lo, hi + 1, (B,), generator=g)
            ids[torch.arange(N)[None, :] >= n_obj[:, None]] = -1

    K = config.intrinsics().expand(B, 3, 3).clone()
    if config.focal_jitter > 0:
        j = 1 + config.focal_jitter * (2 * torch.rand(B, generator=g, dtype=torch.float64) - 1)
        K[:, 0, 0] *= j
        K[:, 1, 1] *= j
    H, W = config.image_size
    diam = assets.diameters.to(torch.float64)
    radius = diam[ids.clamp(min=0)] / 2  # (B, N)
    f = 0.5 * (K[:, 0, 0] + K[:, 1, 1])

    mean = torch.tensor(config.translation_mean, dtype=torch.float64)
    std = torch.tensor(config.translation_std, dtype=torch.float64)
    t0 = mean + std * torch.randn(B, 3, generator=g, dtype=torch.float64)
    near_fit = f[:, None] * 2 * radius / (config.size_fraction[1] * min(H, W))  # (B, N) nearer: too big
    lo_fit = near_fit[:, 0]
    hi_fit = f * 2 * radius[:, 0] / (config.size_fraction[0] * min(H, W))  # farther: too small
    z_lo = torch.maximum(torch.full_like(lo_fit, config.depth_range[0]), lo_fit)
    z_hi = torch.maximum(torch.minimum(torch.full_like(hi_fit, config.depth_range[1]), hi_fit), z_lo)
    t0[:, 2] = torch.maximum(torch.minimum(t0[:, 2], z_hi), z_lo)
    t0 = _clamp_into_view(t0, K, (H, W), config.center_margin)
    t = t0[:, None].repeat(1, N, 1)

    if config.style == "ycb":
        r_t, r_o = radius[:, 0], radius[:, 1]
        gap = config.occluder_gap[0] + (config.occluder_gap[1] - config.occluder_gap[0]) * torch.rand(
            B, generator=g, dtype=torch.float64)
        z_o = (t0[:, 2] - gap * (r_t + r_o)).clamp(min=r_o + 0.1)  # in front, however large it then looks
        r_o_at_target = r_o * t0[:, 2] / z_o  # the occluder's radius as it looks at the target's depth
        lo, hi = config.occluder_overlap
        reach = lo + (hi - lo) * torch.rand(B, generator=g, dtype=torch.float64)
        ang = 2 * math.pi * torch.rand(B, generator=g, dtype=torch.float64)
        d = (r_t + r_o_at_target - reach * 2 * r_t).clamp(min=0) / t0[:, 2]  # centre distance, x / z units
        xn = t0[:, 0] / t0[:, 2] + d * ang.cos()
        yn = t0[:, 1] / t0[:, 2] + d * ang.sin()
        t[:, 1] = torch.stack([xn * z_o, yn * z_o, z_o], -1)
    elif config.style == "occlusion" and N > 1:
        cs = torch.tensor(config.cluster_std, dtype=torch.float64)
        t[:, 1:] = t0[:, None] + cs * torch.randn(B, N - 1, 3, generator=g, dtype=torch.float64)
        t[:, 1:, 2] = torch.maximum(t[:, 1:, 2].clamp(config.depth_range[0], config.depth_range[1]),
                                    torch.maximum(radius[:, 1:] + 0.1, near_fit[:, 1:]))
    R = _rotations(t.reshape(-1, 3), config.elevation_deg, g).reshape(B, N, 3, 3)
    T = torch.eye(4, dtype=torch.float64).repeat(B, N, 1, 1)
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[ids < 0] = torch.eye(4, dtype=torch.float64)
    return ids, T, K


# --------------------------------------------------------------------------------------------------------------
# backgrounds and augmentation


def _photo_backgrounds(bank: torch.Tensor, n: int, size, g: torch.Generator, device) -> torch.Tensor:
    """(n, 3, H, W) random crops (35 to 100 % of the area, output aspect), flips of the (NB, 3, h, w) bank."""
    H, W = size
    NB, _, h, w = bank.shape
    idx = torch.randint(NB, (n,), generator=g)
    area = 0.35 + 0.65 * torch.rand(n, generator=g)
    aspect = (W / H) / (w / h)  # crop width / height in normalised units
    cw = (area * aspect).sqrt().clamp(max=1.0)
    ch = (area / aspect).sqrt().clamp(max=1.0)
    ox = (2 * torch.rand(n, generator=g) - 1) * (1 - cw)
    oy = (2 * torch.rand(n, generator=g) - 1) * (1 - ch)
    flip = torch.where(torch.rand(n, generator=g) < 0.5, -1.0, 1.0)
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0], theta[:, 0, 2], theta[:, 1, 1], theta[:, 1, 2] = cw * flip, ox, ch, oy
    src = bank[to_device(idx, bank.device)].to(device=device, dtype=torch.float32) / 255.0
    grid = F.affine_grid(to_device(theta, device), [n, 3, H, W], align_corners=False)
    return F.grid_sample(src, grid, mode="bilinear", padding_mode="border", align_corners=False)


def _procedural_backgrounds(kind: torch.Tensor, size, g: torch.Generator, gd: torch.Generator, device) -> torch.Tensor:
    """(n, 3, H, W) procedural images: kind 0 smooth noise, 1 gradient, 2 stripes, 3 checks."""
    H, W = size
    n = len(kind)
    out = torch.empty(n, 3, H, W, device=device)
    c0 = to_device(torch.rand(n, 3, 1, 1, generator=g), device)
    c1 = to_device(torch.rand(n, 3, 1, 1, generator=g), device)
    theta = to_device(math.pi * torch.rand(n, generator=g), device)
    freq = to_device(2 + 18 * torch.rand(n, generator=g), device)
    phase = to_device(2 * math.pi * torch.rand(n, generator=g), device)
    levels = torch.randint(0, 4, (n,), generator=g)
    ys = (torch.arange(H, device=device, dtype=torch.float32) + 0.5) / max(H, W)
    xs = (torch.arange(W, device=device, dtype=torch.float32) + 0.5) / max(H, W)
    yy, xx = torch.meshgrid(ys, xs, indexing="ij")
    u = xx[None] * theta.cos()[:, None, None] + yy[None] * theta.sin()[:, None, None]  # (n, H, W)
    v = -xx[None] * theta.sin()[:, None, None] + yy[None] * theta.cos()[:, None, None]
    for k in range(4):
        sel = (kind == k).nonzero()[:, 0]
        if len(sel) == 0:
            continue
        sd = to_device(sel, device)
        if k == 0:
            for lv in range(4):
                s2 = sel[levels[sel] == lv]
                if len(s2) == 0:
                    continue
                r = 3 * 2**lv
                low = torch.rand(len(s2), 3, r, r, generator=gd, device=device)
                fine = torch.rand(len(s2), 3, 4 * r, 4 * r, generator=gd, device=device)
                img = F.interpolate(low, size=(H, W), mode="bicubic", align_corners=False)
                img = img + 0.3 * (F.interpolate(fine, size=(H, W), mode="bicubic", align_corners=False) - 0.5)
                out[to_device(s2, device)] = img.clamp(0, 1)
        else:
            if k == 1:
                tt = (u[sd] - u[sd].amin((1, 2), keepdim=True)) / (u[sd].amax((1, 2), keepdim=True)
                                                                   - u[sd].amin((1, 2), keepdim=True)).clamp(min=1e-6)
            elif k == 2:
                tt = torch.sigmoid(8 * torch.sin(2 * math.pi * freq[sd, None, None] * u[sd] + phase[sd, None, None]))
            else:
                fq = freq[sd, None, None] / 2
                tt = ((torch.floor(u[sd] * fq) + torch.floor(v[sd] * fq)) % 2).float()
            out[sd] = c0[sd] + (c1[sd] - c0[sd]) * tt[:, None]
    grain = 0.03 * torch.randn(n, 1, H, W, generator=gd, device=device)
    return (out + grain).clamp(0, 1)


def _colour_maps(B: int, config: SynthConfig, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Per image, the colour jitter as one affine map ``rgb -> A rgb + o``: ``A`` (B, 3, 3), ``o`` (B, 3) (CPU).

    Brightness ``b`` (additive, as ``kornia.enhance.adjust_brightness``), contrast ``c`` (multiplicative, as
    ``kornia.enhance.adjust_contrast``), then saturation ``s`` and hue ``h`` as a scaling and a rotation of the
    chroma plane in kornia's YUV (``kornia.color``, whose matrices are read off by converting the unit
    colours): ``A = c Y2R diag(1, s R(h)) R2Y`` and ``o = A (b, b, b)``. The factors are drawn from ``g``.
    """
    u = lambda lo, hi: lo + (hi - lo) * torch.rand(B, generator=g)
    b = u(-config.brightness, config.brightness)
    c = u(1 - config.contrast, 1 + config.contrast)
    sat = u(1 - config.saturation, 1 + config.saturation)
    hue = u(-config.hue, config.hue) * 2 * math.pi
    eye = torch.eye(3).reshape(3, 3, 1, 1)
    r2y = kornia.color.rgb_to_yuv(eye)[..., 0, 0].T  # column j: the YUV of unit colour j
    y2r = kornia.color.yuv_to_rgb(eye)[..., 0, 0].T
    chroma = torch.zeros(B, 3, 3)
    chroma[:, 0, 0] = 1
    chroma[:, 1, 1], chroma[:, 1, 2] = sat * hue.cos(), -sat * hue.sin()
    chroma[:, 2, 1], chroma[:, 2, 2] = sat * hue.sin(), sat * hue.cos()
    A = c[:, None, None] * (y2r @ chroma @ r2y)
    return A, (A @ b[:, None, None].expand(B, 3, 1))[..., 0]


def _augment(img: torch.Tensor, config: SynthConfig, g: torch.Generator, gd: torch.Generator) -> torch.Tensor:
    """Colour jitter, blur and noise per image, parameters drawn from ``g`` (CPU) and ``gd`` (device).

    The colour jitter (brightness, contrast, saturation, hue: :func:`_colour_maps`) is one affine map per image,
    applied in one batched matrix product and clamped to [0, 1] once (kornia's functions clamp after each
    step, so where a step saturates a pixel the results differ; a chain of them is some ten full-image passes,
    this is two); then Gaussian blur (``kornia.filters``) on the images drawn for it; then pixel noise.
    """
    B, C, H, W = img.shape
    dev = img.device
    A, o = _colour_maps(B, config, g)
    out = torch.baddbmm(to_device(o, dev)[:, :, None], to_device(A, dev), img.reshape(B, C, H * W))
    out = out.view(B, C, H, W).clamp_(0, 1)
    blur = torch.rand(B, generator=g) < config.blur_prob
    sigma = config.blur_sigma[0] + (config.blur_sigma[1] - config.blur_sigma[0]) * torch.rand(B, generator=g)
    if bool(blur.any()):
        ks = 2 * math.ceil(3 * config.blur_sigma[1]) + 1
        sel = to_device(blur.nonzero()[:, 0], dev)
        s = sigma[blur][:, None].expand(-1, 2)  # on the CPU: kornia checks it there and copies it without a wait
        out = out.index_copy(0, sel, kornia.filters.gaussian_blur2d(out[sel], (ks, ks), s))
    std = to_device(config.noise_std * torch.rand(B, generator=g), dev)
    noise = torch.randn(out.shape, generator=gd, device=dev)
    return out.addcmul_(noise, std[:, None, None, None]).clamp_(0, 1)


def _neighbour_max(x: torch.Tensor, src: torch.Tensor, dim: int) -> torch.Tensor:
    """``x`` made the larger of itself and ``src`` shifted by one pixel either way along ``dim`` (in place; what
    falls outside the image adds nothing)."""
    n = x.shape[dim] - 1
    for a, b in ((1, 0), (0, 1)):  # x[a : a + n] against src[b : b + n]: the neighbour before, then after
        xa = x.narrow(dim, a, n)
        torch.maximum(xa, src.narrow(dim, b, n), out=xa)
    return x


def _dilate(mask: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """Dilate each (1, H, W) mask by its ``radius`` (B,) pixels: 3x3 steps alternating square and cross, an
    octagon close to a disk of that radius (what ``kornia.morphology.dilation`` with those two kernels gives,
    step by step; ``tests/test_synth.py`` compares them). A step is a few in-place maxima with the mask shifted
    by one pixel (a square: along the rows, then the columns of that; a cross: the rows and the columns of the
    mask itself), where kornia's general dilation makes nine shifted copies and CPU max-pooling computes
    indices; step k only touches the masks whose radius is at least k, chosen on the CPU (``radius`` is a CPU
    tensor) and copied to the device without a wait (:func:`~deepim_warp.transfer.to_device`)."""
    radius = radius.cpu()
    out = mask.clone()
    live = (radius > 0).nonzero()[:, 0]
    cur = mask[to_device(live, mask.device)]
    for k in range(1, int(radius.max()) + 1 if len(radius) else 1):
        rows = _neighbour_max(cur.clone(), cur, -1)
        if k % 2:  # square: the rows' maxima, then their columns'
            cur = _neighbour_max(rows.clone(), rows, -2)
        else:  # cross: the rows' maxima and the columns' of the mask itself
            cur = _neighbour_max(rows, cur, -2)
        done = radius[live] == k  # CPU tensors; their indices go to the device without a wait
        if done.any():
            d, keep = done.nonzero()[:, 0], (~done).nonzero()[:, 0]
            out[to_device(live[d], mask.device)] = cur[to_device(d, mask.device)]
            live, cur = live[keep], cur[to_device(keep, mask.device)]
    return out


# --------------------------------------------------------------------------------------------------------------
# the batch


def synthesize(
    assets: Assets,
    config: SynthConfig,
    batch_size: int,
    generator: torch.Generator,
    device: torch.device | str = "cpu",
) -> SynthBatch:
    """Draw and render ``batch_size`` synthetic scenes on ``device`` (see the module docstring for the recipe).

    Args:
        assets: a loaded bundle (:func:`~deepim_warp.training.assets.load_assets`).
        config: a :class:`SynthConfig`.
        batch_size: B >= 1.
        generator: a CPU ``torch.Generator``; the same seed gives the same batch on the same device.
        device: where to render and return the batch.

    Returns:
        A :class:`SynthBatch`.

    Raises:
        TypeError / ValueError naming the argument; :class:`MissingObjectsError` (a ValueError) for an empty
        split or unknown target names.
    """
    if not isinstance(assets, Assets):
        raise TypeError(f"assets: expected an Assets (load_assets), got {type(assets).__name__}")
    if not isinstance(config, SynthConfig):
        raise TypeError(f"config: expected a SynthConfig, got {type(config).__name__}")
    batch_size = check_int(batch_size, "batch_size", 1)
    g = _check_generator(generator)
    device = torch.device(device)
    # Every pose, intrinsic and image inside is made here, finite by construction: the renderer's value checks
    # (which read the device back to the host) are skipped, so the synthesis never waits for the GPU.
    with trusted():
        return _draw_and_render(assets, config, batch_size, g, device)


def _draw_and_render(
    assets: Assets, config: SynthConfig, batch_size: int, g: torch.Generator, device: torch.device
) -> SynthBatch:
    """:func:`synthesize` after its argument checks. Each stage is a ``synth:NAME`` range in a torch.profiler
    trace (``benchmarks/train_throughput.py --kernel-profile`` lists their device time)."""
    B, (H, W) = batch_size, config.image_size
    with record_function("synth:layout"):
        gd = torch.Generator(device=device)
        gd.manual_seed(int(torch.randint(0, 2**62, (1,), generator=g)))

        ids, T64, K64 = _scene_layout(assets, config, B, g)
        N = ids.shape[1]
        mesh_set = assets.mesh_set
        T = to_device(T64, device, torch.float32)
        K = to_device(K64, device, torch.float32)
        ids_d = to_device(ids, device)

    with record_function("synth:visibility"):
        # Visibility pass: the scene and the target alone, rasterized together (no shading).
        ids2 = torch.cat([ids_d, torch.where(torch.arange(N, device=device) == 0, ids_d, -1)])
        _, vpix, _ = project_vertices(mesh_set, torch.cat([T, T]), torch.cat([K, K]), ids2)
        keys = zbuffer(mesh_set, vpix, ids2, (H, W))
        # A key's low 32 bits are slot * max_faces + face (all ones where empty, past every slot): slot s shows
        # where they lie in [s F, (s + 1) F). The target-alone views draw slot 0 only.
        F_, tri = mesh_set.max_faces, keys[:B] & 0xFFFFFFFF  # (B, H, W)
        alone = keys[B:] != EMPTY_KEY
        full = alone.sum((1, 2))
        visible = (tri < F_).sum((1, 2))
        hidden = visible.float() < config.min_visible_fraction * full.float()
        final_keys = keys[:B]
        if N > 1:
            # Remove whatever covers the target in the scenes that hide too much of it: one pass per occluder
            # slot, on the device, with no host read (a test of hidden.any() and a nonzero() would wait for it).
            cover = alone & hidden[:, None, None]

            def remove_covering(tri, ids):  # the occluder slots showing over the target, and the ids without them
                hit = torch.stack([(cover & (tri >= s * F_) & (tri < (s + 1) * F_)).any((1, 2))
                                   for s in range(1, N)], 1)  # (B, N - 1)
                return hit, torch.cat([ids[:, :1], torch.where(hit, -1, ids[:, 1:])], 1)

            hit, ids_d = remove_covering(tri, ids_d)
            # An occluder hidden over the target behind a removed one shows there next: the scene is drawn
            # again without the removed ones (slot projections do not depend on the others) until no object in
            # front of the target is left; N - 1 occluders stacked need N - 2 more passes (fixed: no host read).
            for _ in range(N - 2):
                if device.type == "cpu" and not bool(hit.any()):  # nothing removed: the rest change nothing
                    break
                hit, ids_d = remove_covering(zbuffer(mesh_set, vpix[:B], ids_d, (H, W)) & 0xFFFFFFFF, ids_d)
            # Two slots: a scene that lost its occluder is its target alone, already rasterized.
            final_keys = torch.where(hit[:, :1, None], keys[B:], keys[:B]) if N == 2 else None
        T = torch.where((ids_d < 0)[..., None, None], torch.eye(4, device=device), T)

    with record_function("synth:background"):
        # Background and light, for the one shaded render call after.
        kinds = torch.randint(0, 4, (B,), generator=g)
        photo = torch.rand(B, generator=g) < config.photo_background_prob
        if assets.backgrounds.shape[0] == 0:
            photo[:] = False
        kinds = torch.where(photo, -1, kinds)
        bg = torch.empty(B, 3, H, W, device=device)
        # Row indices from the CPU draw: a boolean index on the device would read it back (nonzero).
        rows_photo, rows_proc = photo.nonzero()[:, 0], (~photo).nonzero()[:, 0]
        if len(rows_photo):
            photos = _photo_backgrounds(assets.backgrounds, len(rows_photo), (H, W), g, device)
            bg.index_copy_(0, to_device(rows_photo, device), photos)
        if len(rows_proc):
            procedural = _procedural_backgrounds(kinds[~photo], (H, W), g, gd, device)
            bg.index_copy_(0, to_device(rows_proc, device), procedural)
        light = random_lights(B, g, device) if config.random_light else HEADLIGHT
    with record_function("synth:render"):
        out = render(mesh_set, T, K, (H, W), mesh_ids=ids_d, light=light, background=bg, differentiable=False,
                     outputs=("rgb", "depth", "instance"), zbuffer=final_keys)

    with record_function("synth:augment"):
        instance = out.instance
        mask_visible = (instance == 1).float()
        frac = mask_visible.sum((1, 2, 3)) / full.clamp(min=1).float()  # 0 where the target covers no pixel
        image = _augment(out.rgb.detach(), config, g, gd)
    with record_function("synth:mask"):
        radius = torch.randint(0, config.mask_dilation_max_px + 1, (B,), generator=g)
        mask = _dilate(mask_visible, radius)
    with record_function("synth:noise"):
        T_gt = T[:, 0].contiguous()
        # The noise is drawn on the CPU from the layout's own target poses (slot 0 is never removed, so they are
        # T_gt's values), not from T_gt read back from the device.
        T_init = to_device(sample_pose_noise(T64[:, 0].to(torch.float32), config, g), device)
    return SynthBatch(
        image=image,
        mask=mask,
        mask_visible=mask_visible,
        depth=out.depth.detach(),
        K=K,
        target=ids_d[:, 0].clone(),  # slot 0, the target, is never removed
        T_gt=T_gt,
        T_init=T_init,
        visible_fraction=frac,
        mesh_ids=ids_d,
        poses=T,
        instance=instance,
        dilation_px=to_device(radius, device),
        background_kind=to_device(kinds, device),
    )
