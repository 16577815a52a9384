"""High-resolution zoom-in (DeepIM paper, section 3.1, equation 1).

Three steps, each a public function:

1. :func:`zoom_box` computes the crop box from the rendered (and, in training, observed) masks, centred on
   the projection of the object origin and enlarged by ``lam``, with the aspect ratio of the network input.
2. :func:`crop_intrinsics` gives the intrinsics of that crop once resampled to the network size.
3. :func:`zoom` crops and resamples images, masks and depth maps with that box.

Coordinates follow the project convention: pixel centres sit at integer coordinates, pixel ``(u, v)`` covers
``[u-0.5, u+0.5] x [v-0.5, v+0.5]``. A box ``(x0, y0, x1, y1)`` is given by its *edges* in the continuous
coordinates of the full image, so the image itself is the box ``(-0.5, -0.5, W-0.5, H-0.5)``. Resampling a
box to an output of ``(h, w)`` pixels maps the box edges onto the output's pixel edges:

    x_out = (x - x0) * w / (x1 - x0) - 0.5,        y_out = (y - y0) * h / (y1 - y0) - 0.5,

so ``x0 -> -0.5`` and ``x1 -> w - 0.5``. :func:`crop_intrinsics` and :func:`zoom` both use exactly this
mapping: a 3D point projected with ``K_crop`` lands on the output pixel where :func:`zoom` put the input
pixel it was projected to with ``K``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import torch
import torch.nn.functional as F

from deepim_warp.checks import (
    ShapeError,
    check_finite,
    check_float,
    check_image_size,
    check_intrinsics,
    check_number,
    check_same_device,
    check_shape,
    checking_values,
)

__all__ = ["ResampleMode", "ZoomResult", "crop_intrinsics", "zoom", "zoom_box"]

ResampleMode = Literal["bilinear", "nearest", "depth"]
"""How :func:`zoom` resamples one input.

- ``"bilinear"``: bilinear interpolation (RGB images, soft masks; the paper's choice).
- ``"nearest"``: the nearest input pixel (label maps, binary validity masks; integer inputs always use it).
- ``"depth"``: bilinear where all contributing input pixels hold depth (> 0), the nearest input pixel
  elsewhere. Plain bilinear would blend an object's depth with the 0 of the background at its silhouette
  and create depths that lie on no surface; plain nearest would make the inside of the object stair-stepped.
  This mode keeps the silhouette of nearest sampling and the smoothness of bilinear sampling inside it.
"""

_MODES = ("bilinear", "nearest", "depth")


@dataclass
class ZoomResult:
    """What :func:`zoom` returns.

    Attributes:
        boxes: ``(B, 4)`` float, the crop boxes ``(x0, y0, x1, y1)`` in pixels of the full image (box edges,
            pixel-centre convention; see the module docstring).
        K_crop: ``(B, 3, 3)`` float, the intrinsics of the crops at ``out_size``; ``None`` when :func:`zoom`
            was called without ``K``.
        crops: the resampled inputs, keyed like the input mapping (a single tensor comes back under
            ``"image"``); each ``(B, C, h, w)`` with the dtype of its input.
        out_size: ``(h, w)``, the output size in pixels.
    """

    boxes: torch.Tensor
    K_crop: torch.Tensor | None
    crops: dict[str, torch.Tensor] = field(default_factory=dict)
    out_size: tuple[int, int] = (480, 640)

    def __getitem__(self, key: str) -> torch.Tensor:
        """The crop stored under ``key``: ``result["rgb_obs"]`` is ``result.crops["rgb_obs"]``."""
        return self.crops[key]


def zoom_box(
    mask_rend: torch.Tensor | None,
    T_co: torch.Tensor,
    K: torch.Tensor,
    mask_obs: torch.Tensor | None = None,
    lam: float = 1.4,
    aspect: float = 640 / 480,
    fallback_points: torch.Tensor | None = None,
    min_size: float = 8.0,
    rend_bounds: torch.Tensor | None = None,
) -> torch.Tensor:
    """The DeepIM zoom box (paper eq. 1), vectorised over the batch.

    The box is centred on ``(x_c, y_c)``, the projection of the object origin under ``T_co``. With
    ``x_dist``/``y_dist`` the largest horizontal/vertical distance from the centre to a bound of the masks
    (the rendered mask, and the observed one where given and not empty) and ``r = aspect``:
    ``width = max(x_dist, y_dist * r) * 2 * lam`` and ``height = max(x_dist / r, y_dist) * 2 * lam``, so
    ``width / height == r`` always.

    Mask bounds are pixel extents: a foreground pixel ``u`` (mask > 0.5) covers ``[u - 0.5, u + 0.5]``, so a
    single-pixel mask has bounds ``u +- 0.5``. Where the rendered mask is empty (the object is rendered off
    screen or too small to cover a pixel centre) its bounds are the bounding box of ``fallback_points``
    projected with ``T_co`` and ``K`` (points behind the camera are ignored).

    Instead of ``mask_rend``, ``rend_bounds`` may give the rendered object's bounds directly
    (:func:`deepim_warp.refine.projected_bounds`: its projected vertices, clipped to the image, with no
    rasterization; what :func:`deepim_warp.refine.refine` and training use).

    Args:
        mask_rend: ``(B, 1, H, W)`` bool or float, the rendered mask at ``T_co`` (foreground where > 0.5); None
            with ``rend_bounds``.
        T_co: ``(B, 4, 4)`` float, object-to-camera pose the mask was rendered at, metres; the object
            origin must lie in front of the camera (``t_z > 0``).
        K: ``(B, 3, 3)`` or ``(3, 3)`` float, intrinsics of the full image, pixels.
        mask_obs: ``(B, 1, H, W)`` bool or float, optional observed mask (training); an empty one is ignored
            for its sample.
        lam: expansion ratio (paper: 1.4), finite, > 0.
        aspect: ``r``, width / height of the network input (640 / 480 in the paper), finite, > 0.
        fallback_points: ``(B, N, 3)`` or ``(N, 3)`` float, model points in the object frame, metres; used
            where ``mask_rend`` is empty.
        min_size: the smallest box width and height in pixels (a tiny object still gets a box of at least
            ``min_size`` pixels on its shorter side, never a zero-size one), finite, > 0.
        rend_bounds: ``(B, 4)`` float ``(left, top, right, bottom)`` in full-image pixels (box edges), the
            rendered object's bounds, in place of ``mask_rend`` (exactly one of the two), finite (checked
            outside :func:`~deepim_warp.checks.trusted`; ``fallback_points`` is not used with them).

    Returns:
        ``(B, 4)`` float (dtype of ``T_co``): boxes ``(x0, y0, x1, y1)`` in continuous pixel coordinates of
        the full image (box edges; pixel-centre convention). They may reach past the image border.

    Raises:
        ShapeError: an argument has the wrong shape.
        ValueError: ``mask_rend`` is empty for some sample and ``fallback_points`` is not given (or all its
            points are behind the camera); the object origin is behind the camera; a scalar is not a finite
            number > 0.
    """
    if (mask_rend is None) == (rend_bounds is None):
        raise ValueError("mask_rend, rend_bounds: expected exactly one of the two, got "
                         + ("both" if mask_rend is not None else "neither"))
    if mask_rend is not None:
        dims = check_shape(mask_rend, ("B", 1, "H", "W"), "mask_rend")
        _check_real(mask_rend, "mask_rend")
        B, H, W = dims["B"], dims["H"], dims["W"]
    else:
        B = check_shape(rend_bounds, ("B", 4), "rend_bounds")["B"]
        check_float(rend_bounds, "rend_bounds")
        check_finite(rend_bounds, "rend_bounds")  # (NaN / inf gave NaN / infinite boxes; skipped under trusted())
        H, W = "H", "W"  # any size for mask_obs
    check_shape(T_co, (B, 4, 4), "T_co")
    check_float(T_co, "T_co")
    check_finite(T_co, "T_co")
    check_intrinsics(K, "K")
    K = _batch_K(K, B)
    for name, value in (("lam", lam), ("aspect", aspect), ("min_size", min_size)):
        check_number(value, name)  # (inf would give infinite boxes)
    if mask_obs is not None:
        check_shape(mask_obs, (B, 1, H, W), "mask_obs")
        _check_real(mask_obs, "mask_obs")
    check_same_device({"T_co": T_co, "mask_rend": mask_rend, "mask_obs": mask_obs, "rend_bounds": rend_bounds})
    dtype, device = T_co.dtype, T_co.device
    K = K.to(dtype=dtype, device=device)

    t = T_co[:, :3, 3]
    if checking_values() and bool((t[:, 2] <= 0).any()):
        bad = (t[:, 2] <= 0).nonzero().flatten().tolist()
        raise ValueError(
            f"T_co: expected the object origin in front of the camera (t_z > 0), got t_z <= 0 for samples {bad}"
        )
    p = (K @ t.unsqueeze(-1)).squeeze(-1)
    c = p[:, :2] / p[:, 2:3]  # (B, 2): (x_c, y_c); x and y go together (each tensor op is a kernel launch)

    if rend_bounds is not None:
        bounds = rend_bounds.to(dtype)
    else:
        bounds = _rendered_bounds(mask_rend, T_co, K, B, dtype, fallback_points)

    # (x_dist, y_dist): the larger distance from the centre to the (left, right) and (top, bottom) bounds.
    dist = (bounds.reshape(B, 2, 2) - c[:, None]).abs().amax(dim=1)
    if mask_obs is not None:
        ob, ob_ok = _mask_bounds(mask_obs, dtype)
        ob_dist = (ob.reshape(B, 2, 2) - c[:, None]).abs().amax(dim=1)
        dist = torch.where(ob_ok[:, None], torch.maximum(dist, ob_dist), dist)
    x_dist, y_dist = dist.unbind(-1)

    width = torch.maximum(x_dist, y_dist * aspect) * (2 * lam)
    # The smaller side is at least min_size: width >= min_size and height = width / r >= min_size.
    width = width.clamp(min=min_size * max(1.0, aspect))
    half = torch.stack([width, width / aspect], dim=-1) / 2
    return torch.cat([c - half, c + half], dim=-1)


def crop_intrinsics(K: torch.Tensor, boxes: torch.Tensor, out_size: tuple[int, int]) -> torch.Tensor:
    """The intrinsics of a crop ``boxes`` of the image seen by ``K``, resampled to ``out_size``.

    With ``s_x = w / (x1 - x0)`` and ``s_y = h / (y1 - y0)``, a full-image coordinate ``x`` becomes
    ``s_x (x - x0) - 0.5`` in the output (box edges onto output pixel edges, see the module docstring), so

        K_crop = [[s_x, 0, -s_x x0 - 0.5], [0, s_y, -s_y y0 - 0.5], [0, 0, 1]] @ K.

    Args:
        K: ``(B, 3, 3)`` or ``(3, 3)`` float, intrinsics of the full image, pixels.
        boxes: ``(B, 4)`` float, ``(x0, y0, x1, y1)`` box edges in full-image pixels, ``x1 > x0``, ``y1 > y0``.
        out_size: ``(h, w)``, the output size in pixels.

    Returns:
        ``(B, 3, 3)``, dtype of ``boxes``: the crop intrinsics in output pixels.
    """
    B = _check_boxes(boxes)
    h, w = _check_size(out_size)
    check_intrinsics(K, "K")
    K = _batch_K(K, B).to(dtype=boxes.dtype, device=boxes.device)
    extent = boxes[:, 2:] - boxes[:, :2]  # (B, 2)
    s = torch.stack([w / extent[:, 0], h / extent[:, 1]], dim=-1)  # (s_x, s_y)
    offset = -s * boxes[:, :2] - 0.5  # (-s_x x0 - 0.5, -s_y y0 - 0.5)
    # The product with K written out (the first two rows; the third is K's): a handful of kernels, no
    # host-to-device copy (CUDA-graph safe).
    top = s[..., None] * K[:, :2] + offset[..., None] * K[:, 2:3]
    return torch.cat([top, K[:, 2:3]], dim=1)


def zoom(
    images: Mapping[str, torch.Tensor] | torch.Tensor,
    boxes: torch.Tensor,
    K: torch.Tensor | None = None,
    out_size: tuple[int, int] = (480, 640),
    modes: Mapping[str, ResampleMode] | None = None,
) -> ZoomResult:
    """Crop ``images`` with ``boxes`` and resample them to ``out_size``.

    Every output pixel ``(i, j)`` samples the full image at ``x = x0 + (j + 0.5) (x1 - x0) / w``,
    ``y = y0 + (i + 0.5) (y1 - y0) / h`` (the inverse of the mapping of :func:`crop_intrinsics`).
    Sampling is done with ``torch.nn.functional.grid_sample(align_corners=False)`` on a grid built from that
    formula: kornia's ``crop_and_resize`` maps the box *corners* onto output pixel *centres*
    (``align_corners=True``), a half-pixel off our convention, so it is not used. Samples past the image
    border read zeros (``padding_mode="zeros"``). Gradients flow to the inputs (and to ``boxes``).

    Each input is resampled by its mode (see :data:`ResampleMode`): given ``modes[key]`` if present,
    otherwise ``"depth"`` for keys containing ``"depth"`` and ``"bilinear"`` for the rest (RGB images and
    masks, as the paper does; a bilinear mask crop is soft at its edge: threshold it at 0.5 for a binary mask).
    Integer and bool inputs are always sampled nearest and keep their dtype.

    Args:
        images: a mapping of name to ``(B, C, H, W)`` tensor (RGB ``(B, 3, H, W)`` in [0, 1], masks
            ``(B, 1, H, W)``, depth ``(B, 1, H, W)`` metres with 0 where empty, label maps), all of one
            ``H, W``; or a single such tensor, returned under the key ``"image"``.
        boxes: ``(B, 4)`` float, crop boxes ``(x0, y0, x1, y1)`` in full-image pixels (see :func:`zoom_box`).
            Keep ``(x1 - x0) / (y1 - y0) == w / h`` so nothing is distorted (:func:`zoom_box` does).
        K: ``(B, 3, 3)`` or ``(3, 3)`` float, optional intrinsics of the full image; when given the result
            holds ``K_crop``.
        out_size: ``(h, w)`` of the output in pixels (network size; 480 x 640 in the paper).
        modes: optional per-key resampling modes.

    Returns:
        :class:`ZoomResult` with the boxes, ``K_crop`` and the crops ``(B, C, h, w)``.
    """
    B = _check_boxes(boxes)
    h, w = _check_size(out_size)
    if isinstance(images, torch.Tensor):
        images = {"image": images}
    if not isinstance(images, Mapping) or len(images) == 0:
        raise TypeError(f"images: expected a tensor or a non-empty mapping of tensors, got {images!r:.80}")
    if modes is not None and not isinstance(modes, Mapping):  # (dict("nearest") said "dictionary update sequence")
        raise TypeError(f"modes: expected None or a mapping of image key to one of {_MODES}, got {modes!r:.80}")
    bad_keys = [k for k in images if not isinstance(k, str)]
    if bad_keys:  # ("depth" in 3 came to a bare TypeError)
        raise TypeError(f"images: expected str keys, got {bad_keys!r:.80}")
    modes = dict(modes or {})
    unknown = [k for k in modes if k not in images]
    if unknown:
        raise KeyError(f"modes: expected keys of images {list(images)}, got unknown keys {unknown}")
    first = next(iter(images.values()))
    HW = tuple(first.shape[-2:]) if isinstance(first, torch.Tensor) else None
    for key, x in images.items():
        dims = check_shape(x, (B, "C", "H", "W"), f"images[{key!r}]")
        if (dims["H"], dims["W"]) != HW:
            raise ShapeError(
                f"images[{key!r}]: expected the image size (H, W) = {HW} shared by all inputs, "
                f"got {(dims['H'], dims['W'])}"
            )
        _check_real(x, f"images[{key!r}]")
        mode = modes.get(key, "depth" if "depth" in key else "bilinear")
        if mode not in _MODES:
            raise ValueError(f"modes[{key!r}]: expected one of {_MODES}, got {mode!r}")
        modes[key] = mode
    H, W = HW
    check_same_device({"boxes": boxes, **{f"images[{k!r}]": x for k, x in images.items()}})

    grid = _sampling_grid(boxes, (H, W), (h, w))
    crops: dict[str, torch.Tensor] = {}
    for key, x in images.items():
        crops[key] = _resample(x, grid, modes[key])
    K_crop = crop_intrinsics(K, boxes, (h, w)) if K is not None else None
    return ZoomResult(boxes=boxes, K_crop=K_crop, crops=crops, out_size=(h, w))


def _sampling_grid(boxes: torch.Tensor, in_size: tuple[int, int], out_size: tuple[int, int]) -> torch.Tensor:
    """``(B, h, w, 2)`` grid_sample coordinates (align_corners=False) of the output pixel centres."""
    H, W = in_size
    h, w = out_size
    dtype = boxes.dtype
    j = torch.arange(w, dtype=dtype, device=boxes.device) + 0.5
    i = torch.arange(h, dtype=dtype, device=boxes.device) + 0.5
    x = boxes[:, 0:1] + j * ((boxes[:, 2:3] - boxes[:, 0:1]) / w)  # (B, w) full-image pixels
    y = boxes[:, 1:2] + i * ((boxes[:, 3:4] - boxes[:, 1:2]) / h)  # (B, h)
    # align_corners=False: pixel centre u sits at (2u + 1) / W - 1, the image edges at -1 and 1.
    gx = (2 * x + 1) / W - 1
    gy = (2 * y + 1) / H - 1
    return torch.stack(
        [gx.unsqueeze(1).expand(-1, h, -1), gy.unsqueeze(2).expand(-1, -1, w)], dim=-1
    )


def _resample(x: torch.Tensor, grid: torch.Tensor, mode: str) -> torch.Tensor:
    if not x.is_floating_point():
        # float64 holds every int32 and every int64 label below 2**53 exactly.
        xf = x.to(torch.float64)
        out = F.grid_sample(xf, grid.to(xf.dtype), mode="nearest", padding_mode="zeros", align_corners=False)
        return out.round().to(x.dtype) if x.dtype != torch.bool else out > 0.5
    g = grid.to(x.dtype)
    if mode == "bilinear":
        return F.grid_sample(x, g, mode="bilinear", padding_mode="zeros", align_corners=False)
    nearest = F.grid_sample(x, g, mode="nearest", padding_mode="zeros", align_corners=False)
    if mode == "nearest":
        return nearest
    bilinear = F.grid_sample(x, g, mode="bilinear", padding_mode="zeros", align_corners=False)
    # Weight of the valid (depth > 0) input pixels among the bilinear taps: 1 when no tap is empty.
    weight = F.grid_sample((x > 0).to(x.dtype), g, mode="bilinear", padding_mode="zeros", align_corners=False)
    return torch.where(weight > 1 - 1e-4, bilinear, nearest)


def _rendered_bounds(mask_rend: torch.Tensor, T_co: torch.Tensor, K: torch.Tensor, B: int, dtype: torch.dtype,
                     fallback_points: torch.Tensor | None) -> torch.Tensor:
    """:func:`zoom_box`'s ``(B, 4)`` bounds of the rendered mask, with the projected ``fallback_points``' where
    it is empty."""
    bounds, nonempty = _mask_bounds(mask_rend, dtype)  # (B, 4) l, t, r, b
    if fallback_points is not None and not checking_values():
        # Inside trusted(): every sample's fallback bounds, taken where its mask is empty, with no host read
        # (which samples are empty is never read back; nor whether their points are in front of the camera).
        return torch.where(nonempty.unsqueeze(-1), bounds, _projected_bounds(fallback_points, T_co, K, B, None))
    # Inside trusted() without fallback points, the caller guarantees non-empty masks (no host sync).
    if (fallback_points is not None or checking_values()) and not bool(nonempty.all()):
        empty = (~nonempty).nonzero().flatten().tolist()
        if fallback_points is None:
            raise ValueError(
                f"mask_rend: expected a non-empty rendered mask, got an empty one for samples {empty}; "
                "pass fallback_points (model points in the object frame) to use their projection instead"
            )
        fb = _projected_bounds(fallback_points, T_co, K, B, empty)
        bounds = torch.where(nonempty.unsqueeze(-1), bounds, fb)
    return bounds


def _mask_bounds(mask: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Pixel-extent bounds ``(B, 4)`` = (left, top, right, bottom) of ``mask > 0.5`` and ``(B,)`` non-empty."""
    fg = mask[:, 0] > 0.5 if mask.dtype != torch.bool else mask[:, 0]
    _, H, W = fg.shape
    cols = fg.any(dim=1)  # (B, W)
    rows = fg.any(dim=2)  # (B, H)
    u = torch.arange(W, device=mask.device)
    v = torch.arange(H, device=mask.device)
    left = torch.where(cols, u, W).amin(dim=1)
    right = torch.where(cols, u, -1).amax(dim=1)
    top = torch.where(rows, v, H).amin(dim=1)
    bottom = torch.where(rows, v, -1).amax(dim=1)
    bounds = torch.stack([left - 0.5, top - 0.5, right + 0.5, bottom + 0.5], dim=-1).to(dtype)
    return bounds, cols.any(dim=1)


def _projected_bounds(
    points: torch.Tensor, T_co: torch.Tensor, K: torch.Tensor, B: int, empty: list[int] | None
) -> torch.Tensor:
    """Bounds ``(B, 4)`` of the model points projected with ``T_co`` and ``K`` (points in front only).

    ``empty``: the samples that will use them, checked to have a point in front; None checks none (no host read).
    """
    if points.ndim == 2:
        check_shape(points, ("N", 3), "fallback_points")
        points = points.unsqueeze(0).expand(B, -1, -1)
    check_shape(points, (B, "N", 3), "fallback_points")
    check_float(points, "fallback_points")
    points = points.to(dtype=T_co.dtype, device=T_co.device)
    pc = points @ T_co[:, :3, :3].transpose(-1, -2) + T_co[:, None, :3, 3]  # (B, N, 3) camera frame
    front = pc[..., 2] > 1e-9
    ok = front.any(dim=1)
    if empty is not None and not bool(ok[torch.tensor(empty, device=T_co.device)].all()):
        bad = [i for i in empty if not bool(ok[i])]
        raise ValueError(
            f"fallback_points: expected some points in front of the camera for the samples with an empty "
            f"mask_rend, got none in front for samples {bad}"
        )
    proj = pc @ K.transpose(-1, -2)
    z = torch.where(front, proj[..., 2], torch.ones_like(proj[..., 2]))
    u, v = proj[..., 0] / z, proj[..., 1] / z
    inf = float("inf")  # a Python number: no host-to-device copy
    left = torch.where(front, u, inf).amin(dim=1)
    right = torch.where(front, u, -inf).amax(dim=1)
    top = torch.where(front, v, inf).amin(dim=1)
    bottom = torch.where(front, v, -inf).amax(dim=1)
    bounds = torch.stack([left, top, right, bottom], dim=-1)
    # Samples that do not use the fallback may have no point in front; keep their entries finite.
    return torch.where(ok.unsqueeze(-1), bounds, torch.zeros_like(bounds))


def _batch_K(K: torch.Tensor, B: int) -> torch.Tensor:
    if K.ndim == 2:
        return K.unsqueeze(0).expand(B, 3, 3)
    check_shape(K, (B, 3, 3), "K")
    return K


def _check_boxes(boxes: torch.Tensor) -> int:
    B = check_shape(boxes, ("B", 4), "boxes")["B"]
    check_float(boxes, "boxes")
    check_finite(boxes, "boxes")
    if not checking_values():
        return B
    bad = (boxes[:, 2] <= boxes[:, 0]) | (boxes[:, 3] <= boxes[:, 1])
    if bool(bad.any()):
        first = int(bad.nonzero()[0])
        raise ValueError(
            f"boxes: expected x1 > x0 and y1 > y0, got {boxes[first].tolist()} for sample {first}"
        )
    return B


def _check_real(x: torch.Tensor, name: str) -> None:
    """A mask or image: float, integer or bool, never complex (grid_sample dropped the imaginary part with a
    warning, the mask threshold failed in "gt_cpu not implemented for 'ComplexFloat'")."""
    if x.is_complex():
        raise TypeError(f"{name}: expected a real tensor (float, integer or bool), got {x.dtype}")


def _check_size(out_size: tuple[int, int]) -> tuple[int, int]:
    return check_image_size(out_size, "out_size", 1, "(h, w)")
