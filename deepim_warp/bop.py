"""The BOP format: reading datasets, reading and writing results, exporting synthetic scenes.

BOP (https://bop.felk.cvut.cz) stores millimetres; this module converts at its boundary, so everything it
returns is in metres (``T_co`` translations, depth maps) except fields documented as raw millimetres.

Layout read and written (``root`` is a dataset folder such as ``lm/``)::

    root/camera.json                                   optional: fx, fy, cx, cy, width, height, depth_scale
    root/models/models_info.json                       per obj id: diameter, min_x.., size_x.. (mm), symmetries
    root/models/obj_{obj_id:06d}.ply                   model in mm
    root/{split}/{scene_id:06d}/scene_camera.json      per im id: cam_K (row-major 9), depth_scale
    root/{split}/{scene_id:06d}/scene_gt.json          per im id: list of cam_R_m2c (row-major), cam_t_m2c (mm), obj_id
    root/{split}/{scene_id:06d}/scene_gt_info.json     per im id: list of bbox_obj, bbox_visib, px_count_*, visib_fract
    root/{split}/{scene_id:06d}/rgb/{im_id:06d}.png    (or .jpg; gray/ where there is no rgb/)
    root/{split}/{scene_id:06d}/depth/{im_id:06d}.png  uint16, depth in mm = value * depth_scale
    root/{split}/{scene_id:06d}/mask_visib/{im_id:06d}_{gt_index:06d}.png
    root/{split}/{scene_id:06d}/mask/{im_id:06d}_{gt_index:06d}.png   (written by the exporter; not read)

Results CSV (the BOP challenge format): a header ``scene_id,im_id,obj_id,score,R,t,time`` then one line per
estimate, ``R`` the row-major rotation (9 numbers separated by spaces), ``t`` the translation in mm (3
numbers), ``time`` seconds per image (-1 if unknown).
"""

from __future__ import annotations

import io
import json
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset

from deepim_warp.checks import check_finite, check_int, check_int_pair, check_rotation, check_shape, checking_values
from deepim_warp.files import atomic_write, check_file, check_path, check_write_path

if TYPE_CHECKING:
    from deepim_warp.mesh import Mesh

__all__ = [
    "RESULTS_HEADER",
    "BopDataset",
    "BopResult",
    "export_synthetic_bop",
    "read_bop_results",
    "read_models_info",
    "read_scene_camera",
    "read_scene_gt",
    "write_bop_results",
]

RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"
"""The header line of a BOP results CSV."""

PathLike = str | os.PathLike


# --------------------------------------------------------------------------------------------------- JSON


def _read_json(path: Path) -> Any:
    if not path.is_file():
        raise FileNotFoundError(f"no such BOP file: {path}")
    with open(path, encoding="utf-8") as f:
        try:
            return json.load(f)
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from e


def _write_json(path: Path, data: Any) -> None:
    def write(tmp: Path) -> None:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=2)

    atomic_write(path, write)


def _field(entry: dict, key: str, n: int | None, where: str) -> Any:
    if key not in entry:
        raise ValueError(f"{where}: expected a field {key!r}, got fields {sorted(entry)}")
    value = entry[key]
    if n is not None and (not isinstance(value, list) or len(value) != n):
        raise ValueError(f"{where}: expected {key!r} to be a list of {n} numbers, got {value!r:.120}")
    return value


def read_models_info(path: PathLike) -> dict[int, dict[str, Any]]:
    """Read ``models_info.json``.

    Returns:
        ``{obj_id: info}``. Each ``info`` holds the raw JSON fields unchanged (millimetres: ``diameter``,
        ``min_x``, ``min_y``, ``min_z``, ``size_x``, ``size_y``, ``size_z``; ``symmetries_discrete`` as
        lists of 16 numbers, row-major 4x4 with the translation in mm; ``symmetries_continuous`` as dicts
        with ``axis`` and ``offset`` in mm), plus these added fields in metres:

        - ``diameter_m``: float, metres.
        - ``min_m``: ``(3,)`` float32 tensor, the bounding-box corner (min_x, min_y, min_z), metres, or
          None when the file lacks it; ``extents_m``: ``(3,)`` float32 (size_x, size_y, size_z), metres, or None.
        - ``symmetries_discrete_m``: ``(S, 4, 4)`` float32 tensor, object-frame transforms with the
          translation in metres (``S = 0`` when there are none).
        - ``symmetries_continuous_m``: list of ``{"axis": (3,) float32, "offset_m": (3,) float32 metres}``.

    Raises:
        FileNotFoundError: the file does not exist (the message names it).
        ValueError: malformed JSON or an entry without ``diameter`` (naming the object id).
    """
    path = Path(path)
    raw = _read_json(path)
    if not isinstance(raw, dict):
        # A malformed file, not a wrongly typed argument: ValueError like every other format error here.
        raise ValueError(f"{path}: expected a JSON object keyed by object id, got {type(raw).__name__}")
    out: dict[int, dict[str, Any]] = {}
    for key, info in raw.items():
        where = f"{path} (obj_id {key})"
        obj_id = int(key)
        d = dict(info)
        d["diameter_m"] = float(_field(info, "diameter", None, where)) / 1000.0
        if all(k in info for k in ("min_x", "min_y", "min_z")):
            d["min_m"] = torch.tensor([info["min_x"], info["min_y"], info["min_z"]], dtype=torch.float32) / 1000
        else:
            d["min_m"] = None
        if all(k in info for k in ("size_x", "size_y", "size_z")):
            d["extents_m"] = torch.tensor([info["size_x"], info["size_y"], info["size_z"]], dtype=torch.float32) / 1000
        else:
            d["extents_m"] = None
        sym = []
        for i, s in enumerate(info.get("symmetries_discrete", [])):
            if len(s) != 16:
                raise ValueError(f"{where}: expected symmetries_discrete[{i}] to hold 16 numbers, got {len(s)}")
            T = torch.tensor(s, dtype=torch.float64).reshape(4, 4)
            T[:3, 3] /= 1000.0
            sym.append(T.float())
        d["symmetries_discrete_m"] = torch.stack(sym) if sym else torch.zeros(0, 4, 4)
        d["symmetries_continuous_m"] = [
            {
                "axis": torch.tensor(_field(s, "axis", 3, where), dtype=torch.float32),
                "offset_m": torch.tensor(s.get("offset", [0.0, 0.0, 0.0]), dtype=torch.float32) / 1000,
            }
            for s in info.get("symmetries_continuous", [])
        ]
        out[obj_id] = d
    return out


def read_scene_camera(path: PathLike) -> dict[int, dict[str, Any]]:
    """Read ``scene_camera.json``: ``{im_id: {"K": (3, 3) float32 pixels, "depth_scale": float (mm per unit)}}``.

    ``depth_scale`` defaults to 1.0 where an entry lacks it. Other raw fields (``cam_R_w2c``, ...) are kept.
    """
    path = Path(path)
    raw = _read_json(path)
    out = {}
    for key, entry in raw.items():
        where = f"{path} (im_id {key})"
        d = dict(entry)
        d["K"] = torch.tensor(_field(entry, "cam_K", 9, where), dtype=torch.float32).reshape(3, 3)
        d["depth_scale"] = float(entry.get("depth_scale", 1.0))
        out[int(key)] = d
    return out


def read_scene_gt(path: PathLike) -> dict[int, list[dict[str, Any]]]:
    """Read ``scene_gt.json``: ``{im_id: [{"obj_id": int, "T_co": (4, 4) float32, metres}, ...]}``.

    The list index is the BOP ``gt_index`` (it names the mask files). ``T_co`` is built from ``cam_R_m2c``
    (row-major) and ``cam_t_m2c`` (mm, converted to metres).
    """
    path = Path(path)
    raw = _read_json(path)
    out = {}
    for key, entries in raw.items():
        rows = []
        for gt_index, e in enumerate(entries):
            where = f"{path} (im_id {key}, gt_index {gt_index})"
            R = np.asarray(_field(e, "cam_R_m2c", 9, where), dtype=np.float64).reshape(3, 3)
            t = np.asarray(_field(e, "cam_t_m2c", 3, where), dtype=np.float64) / 1000.0
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
            rows.append({"obj_id": int(_field(e, "obj_id", None, where)), "T_co": torch.from_numpy(T).float()})
        out[int(key)] = rows
    return out


# ------------------------------------------------------------------------------------------------ dataset


class BopDataset(Dataset):
    """One item per annotated object instance of a BOP split (a torch ``Dataset``).

    Items are dicts:

    - ``image``: ``(3, H, W)`` float32 in [0, 1] (a gray image is repeated over the 3 channels).
    - ``K``: ``(3, 3)`` float32, pixels.
    - ``obj_id``, ``scene_id``, ``im_id``, ``gt_index``: int (``gt_index`` indexes ``scene_gt.json``'s list).
    - ``T_co``: ``(4, 4)`` float32, object-to-camera, metres.
    - ``mask_visib``: ``(1, H, W)`` float32, 1 where the object is visible (only when ``load_mask``).
    - ``depth``: ``(1, H, W)`` float32, metres, 0 where unknown (only when ``load_depth``).
    - ``bbox_visib``: ``(4,)`` float32, BOP's visible box ``(x, y, w, h)`` in pixels (-1s when invisible).
    - ``visib_fract``: float, visible fraction of the object's silhouette.
    - ``diameter``: float, the model diameter in metres (from ``models_info.json``).

    Args:
        root: the dataset folder (holding ``models/`` and the split folders).
        split: the split folder name (``"test"``, ``"train_pbr"``, ``"test_primesense"``, ...).
        obj_ids: keep only instances of these objects (all when None); each must be in ``models_info.json``.
        models_dir: the models folder under ``root`` (``"models"``; some datasets also ship ``"models_eval"``).
        min_visib_fract: drop instances less visible than this.
        targets: optional path of a BOP targets file (e.g. ``test_targets_bop19.json``): keep only the
            listed (scene_id, im_id, obj_id) triples (every annotated instance of them; ``inst_count`` is
            not enforced).
        load_depth: read the depth maps (the ``depth/`` folder must exist).
        load_mask: read the ``mask_visib/`` masks.

    Raises:
        FileNotFoundError: a required folder or file is missing (the message names its path); missing
            images, depth maps and masks are reported when the item is read.
        ValueError: an object id of ``obj_ids`` or of ``scene_gt.json`` is not in ``models_info.json`` (the
            message names the id), or a file is malformed.
    """

    def __init__(
        self,
        root: PathLike,
        split: str = "test",
        obj_ids: Sequence[int] | None = None,
        models_dir: str = "models",
        min_visib_fract: float = 0.0,
        targets: PathLike | None = None,
        load_depth: bool = True,
        load_mask: bool = True,
    ):
        self.root = check_path(root, "root", "a BOP dataset folder path")
        if self.root.exists() and not self.root.is_dir():
            raise NotADirectoryError(f"root: expected a BOP dataset folder, got the file {self.root}")
        for arg, value in (("split", split), ("models_dir", models_dir)):
            if not isinstance(value, str) or not value:
                raise ValueError(f"{arg}: expected a folder name (str) under root, got {value!r}")
        if targets is not None:
            targets = check_file(targets, "targets", "BOP targets file")
        self.split = split
        self.load_depth = load_depth
        self.load_mask = load_mask
        self.models_dir = self.root / models_dir
        self.models_info = read_models_info(self.models_dir / "models_info.json")
        camera_path = self.root / "camera.json"
        self.camera: dict[str, Any] | None = _read_json(camera_path) if camera_path.is_file() else None
        if obj_ids is not None:
            obj_ids = [int(o) for o in obj_ids]
            unknown = [o for o in obj_ids if o not in self.models_info]
            if unknown:
                raise ValueError(
                    f"obj_ids: expected ids listed in {self.models_dir / 'models_info.json'} "
                    f"({sorted(self.models_info)}), got unknown obj_id {unknown}"
                )
        keep_ids = set(obj_ids) if obj_ids is not None else None
        keep_targets = None
        if targets is not None:
            keep_targets = {
                (int(t["scene_id"]), int(t["im_id"]), int(t["obj_id"])) for t in _read_json(targets)
            }

        split_dir = self.root / split
        if not split_dir.is_dir():
            raise FileNotFoundError(f"split: no such BOP split folder: {split_dir}")
        scene_dirs = sorted(p for p in split_dir.iterdir() if p.is_dir() and p.name.isdigit())
        if not scene_dirs:
            raise FileNotFoundError(f"split: no scene folders (six-digit names) in {split_dir}")

        self.scene_cameras: dict[int, dict[int, dict[str, Any]]] = {}
        self._items: list[tuple[int, int, int, dict[str, Any], dict[str, Any]]] = []
        for scene_dir in scene_dirs:
            scene_id = int(scene_dir.name)
            cams = read_scene_camera(scene_dir / "scene_camera.json")
            gts = read_scene_gt(scene_dir / "scene_gt.json")
            info_path = scene_dir / "scene_gt_info.json"
            infos = _read_json(info_path)
            self.scene_cameras[scene_id] = cams
            for im_id in sorted(gts):
                if im_id not in cams:
                    raise ValueError(
                        f"{scene_dir / 'scene_camera.json'}: expected an entry for im_id {im_id} "
                        f"(listed in scene_gt.json), got none"
                    )
                info_list = infos.get(str(im_id))
                if info_list is None or len(info_list) != len(gts[im_id]):
                    got = "none" if info_list is None else f"{len(info_list)} entries"
                    raise ValueError(
                        f"{info_path}: expected {len(gts[im_id])} entries for im_id {im_id}, got {got}"
                    )
                for gt_index, (gt, info) in enumerate(zip(gts[im_id], info_list)):
                    obj_id = gt["obj_id"]
                    if obj_id not in self.models_info:
                        raise ValueError(
                            f"{scene_dir / 'scene_gt.json'} (im_id {im_id}, gt_index {gt_index}): obj_id "
                            f"{obj_id} is not in {self.models_dir / 'models_info.json'} ({sorted(self.models_info)})"
                        )
                    if keep_ids is not None and obj_id not in keep_ids:
                        continue
                    if keep_targets is not None and (scene_id, im_id, obj_id) not in keep_targets:
                        continue
                    if float(info.get("visib_fract", 1.0)) < min_visib_fract:
                        continue
                    self._items.append((scene_id, im_id, gt_index, gt, info))
        self._meshes: dict[int, Mesh] = {}

    def __len__(self) -> int:
        """Number of object instances (items)."""
        return len(self._items)

    def scene_dir(self, scene_id: int) -> Path:
        """The folder of one scene: ``root/split/{scene_id:06d}``."""
        return self.root / self.split / f"{scene_id:06d}"

    def model_path(self, obj_id: int) -> Path:
        """The model file of ``obj_id``: ``root/models/obj_{obj_id:06d}.ply`` (millimetres)."""
        return self.models_dir / f"obj_{obj_id:06d}.ply"

    def mesh(self, obj_id: int) -> Mesh:
        """The model of ``obj_id`` as a :class:`deepim_warp.mesh.Mesh` in metres (loaded once, then cached).

        Raises:
            ValueError: ``obj_id`` is not in ``models_info.json``. FileNotFoundError: the PLY is missing.
        """
        from deepim_warp.mesh import load_mesh

        if obj_id not in self.models_info:
            raise ValueError(f"obj_id: expected one of {sorted(self.models_info)}, got {obj_id}")
        if obj_id not in self._meshes:
            path = self.model_path(obj_id)
            if not path.is_file():
                raise FileNotFoundError(f"no such BOP model file: {path}")
            self._meshes[obj_id] = load_mesh(path, units="mm", name=f"obj_{obj_id:06d}")
        return self._meshes[obj_id]

    def __getitem__(self, index: int) -> dict[str, Any]:
        """The item ``index`` (see the class docstring for its fields)."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"index: expected an int in [{-len(self)}, {len(self)}), got {index}")
        scene_id, im_id, gt_index, gt, info = self._items[index]
        scene_dir = self.scene_dir(scene_id)
        cam = self.scene_cameras[scene_id][im_id]
        item: dict[str, Any] = {
            "image": _read_rgb(scene_dir, im_id),
            "K": cam["K"].clone(),
            "obj_id": gt["obj_id"],
            "T_co": gt["T_co"].clone(),
            "scene_id": scene_id,
            "im_id": im_id,
            "gt_index": gt_index,
            "bbox_visib": torch.tensor(info.get("bbox_visib", [-1, -1, -1, -1]), dtype=torch.float32),
            "visib_fract": float(info.get("visib_fract", -1.0)),
            "diameter": self.models_info[gt["obj_id"]]["diameter_m"],
        }
        H, W = item["image"].shape[-2:]
        if self.load_depth:
            path = scene_dir / "depth" / f"{im_id:06d}.png"
            raw = _read_png(path).astype(np.float32)
            item["depth"] = torch.from_numpy(raw * (cam["depth_scale"] / 1000.0)).reshape(1, *raw.shape[-2:])
            _check_size(item["depth"], (H, W), path)
        if self.load_mask:
            path = scene_dir / "mask_visib" / f"{im_id:06d}_{gt_index:06d}.png"
            m = _read_png(path)
            m = m[..., 0] if m.ndim == 3 else m
            item["mask_visib"] = torch.from_numpy(m > 0).float().unsqueeze(0)
            _check_size(item["mask_visib"], (H, W), path)
        return item


def _read_png(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileNotFoundError(f"no such BOP image file: {path}")
    with Image.open(path) as im:
        return np.array(im)


def _read_rgb(scene_dir: Path, im_id: int) -> torch.Tensor:
    tried = []
    for folder in ("rgb", "gray"):
        for ext in (".png", ".jpg", ".jpeg", ".tif"):
            path = scene_dir / folder / f"{im_id:06d}{ext}"
            tried.append(path)
            if path.is_file():
                with Image.open(path) as im:
                    arr = np.array(im.convert("RGB"))
                return torch.from_numpy(arr).permute(2, 0, 1).float() / 255.0
    raise FileNotFoundError(f"no such BOP image file: {tried[0]} (also tried {', '.join(map(str, tried[1:]))})")


def _check_size(x: torch.Tensor, size: tuple[int, int], path: Path) -> None:
    if tuple(x.shape[-2:]) != tuple(size):
        raise ValueError(
            f"{path}: expected an image of (H, W) = {tuple(size)} like the RGB image, got {tuple(x.shape[-2:])}"
        )


# ------------------------------------------------------------------------------------------------ results


@dataclass
class BopResult:
    """One pose estimate, a row of a BOP results CSV.

    Attributes:
        scene_id, im_id, obj_id: BOP ids (ints).
        score: confidence (float).
        T_co: ``(4, 4)`` float tensor (or array), object-to-camera, metres; the CSV holds its rotation
            row-major and its translation in mm.
        time: seconds spent on the whole image (BOP wants the same value on every row of an image), -1 if
            unknown.
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    T_co: torch.Tensor
    time: float = -1.0


def _num(x: float) -> str:
    # repr of a Python float is the shortest string that reads back to the same double.
    return repr(float(x))


_RESULT_FIELDS = ("scene_id", "im_id", "obj_id", "score", "T_co", "time")

_ROTATION_ATOL = 1e-2
"""How far a results row's ``R`` may be from a rotation (``max |R R^T - I|``; ``det R`` within ten times it): loose
enough for a file that rounds ``R`` to a few decimals (three decimals are up to about 1.7e-3 off) and for a row
written from a bfloat16 ``T_co`` (about 6e-3 off), tight enough for a scaled (by 2 % or more), reflected or garbled
matrix."""


def _scalar(v: object) -> object:
    """A one-element tensor or numpy array as its Python number (what ``int()``/``float()`` took before);
    anything else as it is."""
    if (isinstance(v, torch.Tensor) and v.numel() == 1) or (isinstance(v, np.ndarray) and v.size == 1):
        return v.item()
    return v


def _result_number(v: object, where: str) -> float:
    v = _scalar(v)
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) \
            or not math.isfinite(v):
        raise ValueError(f"{where}: expected a finite number, got {v!r:.80}")
    return float(v)


def _check_pose(T: torch.Tensor, where: str) -> None:
    """``T (4, 4)`` float64 on the CPU: finite, a rotation in ``T[:3, :3]``, last row ``(0, 0, 0, 1)``."""
    check_finite(T, where)
    check_rotation(T[:3, :3], f"{where}[:3, :3]", atol=_ROTATION_ATOL)
    if checking_values():
        last = T[3].tolist()
        if any(abs(a - b) > 1e-6 for a, b in zip(last, (0.0, 0.0, 0.0, 1.0))):
            raise ValueError(f"{where}: expected the last row (0, 0, 0, 1) of a rigid transform, got {last} "
                             "(a transposed pose?)")


def write_bop_results(path: PathLike, rows: Iterable[BopResult]) -> Path:
    """Write ``rows`` as a BOP results CSV at ``path`` (header ``scene_id,im_id,obj_id,score,R,t,time``).

    Numbers are written with Python's shortest round-trip ``repr``, so :func:`read_bop_results` gives back
    the same values: exactly for float32 poses read back as float32, to the last bit of the mm conversion
    otherwise. The file is written to a temporary name and then renamed (no half-written results).

    Returns:
        The path written.

    Raises:
        ShapeError: a row's ``T_co`` is not ``(4, 4)``. TypeError: ``rows`` is not an iterable of rows, or a
        row's ``T_co`` is not a real tensor or array. ValueError: a row without one of the fields, an id that is
        not an int >= 0, a score or time that is not a finite number, a ``T_co`` with non-finite entries, a
        rotation that is not one, or a last row other than ``(0, 0, 0, 1)``. Each message names the row
        (``rows[3].score: ...``); nothing is written.
    """
    path = check_write_path(path, "path")
    if isinstance(rows, BopResult) or not isinstance(rows, Iterable):
        raise TypeError(f"rows: expected an iterable of BopResult, got {type(rows).__name__}")
    lines = [RESULTS_HEADER]
    for i, r in enumerate(rows):
        where = f"rows[{i}]"
        missing = [k for k in _RESULT_FIELDS if not hasattr(r, k)]
        if missing:
            raise ValueError(f"{where}: expected a BopResult (fields {', '.join(_RESULT_FIELDS)}), got "
                             f"{type(r).__name__} without {', '.join(missing)}")
        ids = [check_int(_scalar(getattr(r, k)), f"{where}.{k}") for k in ("scene_id", "im_id", "obj_id")]
        score, time = (_result_number(getattr(r, k), f"{where}.{k}") for k in ("score", "time"))
        T = r.T_co
        if not isinstance(T, torch.Tensor):
            try:
                T = torch.as_tensor(np.asarray(T))
            except (TypeError, ValueError, RuntimeError):
                raise TypeError(f"{where}.T_co: expected a (4, 4) tensor or array, got {type(r.T_co).__name__}") \
                    from None
        if T.dtype.is_complex or T.dtype == torch.bool:  # (as_tensor took them, and .to(float64) dropped imag)
            raise TypeError(f"{where}.T_co: expected a real-valued tensor or array, got {T.dtype}")
        T = T.detach().cpu().to(torch.float64)
        check_shape(T, (4, 4), f"{where}.T_co")
        _check_pose(T, f"{where}.T_co")
        R = " ".join(_num(x) for x in T[:3, :3].reshape(-1).tolist())
        t = " ".join(_num(x * 1000.0) for x in T[:3, 3].tolist())
        lines.append(f"{ids[0]},{ids[1]},{ids[2]},{_num(score)},{R},{t},{_num(time)}")
    return atomic_write(path, lambda tmp: tmp.write_text("\n".join(lines) + "\n", encoding="utf-8"))


def read_bop_results(path: PathLike, dtype: torch.dtype = torch.float32) -> list[BopResult]:
    """Read a BOP results CSV into :class:`BopResult` rows (``T_co`` ``(4, 4)`` in ``dtype``, metres).

    Raises:
        FileNotFoundError: no such file. IsADirectoryError: a folder. ValueError: a file that is not UTF-8 text,
        a wrong header, or a malformed line: a wrong number of fields, an id that is not an int >= 0, a number
        that is not one or not finite, an ``R`` that is not a rotation (the message names the file and line
        number, ``results.csv:7: ...``); a ``dtype`` that is not a floating-point one.
    """
    path = check_file(path, "path", "BOP results file")
    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point):
        raise ValueError(f"dtype: expected a floating-point torch.dtype, got {dtype!r}")
    data = path.read_bytes()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        lineno = data.count(b"\n", 0, e.start) + 1
        raise ValueError(f"{path}:{lineno}: expected UTF-8 text (a BOP results CSV), got the byte "
                         f"{data[e.start:e.start + 1]!r} at offset {e.start}") from None
    lines = io.StringIO(text, newline=None).readlines()  # (the lines reading the file as text gave, \r\n or \r)
    header = lines[0].strip() if lines else ""
    if header.replace(" ", "") != RESULTS_HEADER:
        raise ValueError(f"{path}: expected the header {RESULTS_HEADER!r}, got {header!r:.120}")
    rows: list[BopResult] = []
    for lineno, line in enumerate(lines[1:], start=2):
        line = line.strip()
        if not line:
            continue
        parts = line.split(",")
        where = f"{path}:{lineno}"
        if len(parts) != 7:
            raise ValueError(f"{where}: expected 7 comma-separated fields, got {len(parts)}: {line!r:.120}")
        try:
            ids = [_parse_id(parts[k], name) for k, name in enumerate(("scene_id", "im_id", "obj_id"))]
            score, time = _parse_numbers(parts[3], "score", 1)[0], _parse_numbers(parts[6], "time", 1)[0]
            R, t = _parse_numbers(parts[4], "R", 9), _parse_numbers(parts[5], "t", 3)
            T = torch.eye(4, dtype=torch.float64)
            T[:3, :3] = torch.tensor(R, dtype=torch.float64).reshape(3, 3)
            T[:3, 3] = torch.tensor(t, dtype=torch.float64) / 1000.0
            check_rotation(T[:3, :3], "R", atol=_ROTATION_ATOL)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
        rows.append(BopResult(scene_id=ids[0], im_id=ids[1], obj_id=ids[2], score=score, T_co=T.to(dtype),
                              time=time))
    return rows


def _parse_id(text: str, name: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"{name}: expected an int >= 0, got {text.strip()!r:.40}") from None
    return check_int(value, name)


def _parse_numbers(text: str, name: str, n: int) -> list[float]:
    words = text.split()
    try:
        values = [float(w) for w in words]
    except ValueError:
        values = None
    if values is None or len(values) != n or not all(math.isfinite(v) for v in values):
        what = "a finite number" if n == 1 else f"{n} finite numbers separated by spaces"
        raise ValueError(f"{name}: expected {what}, got {text.strip()!r:.120}")
    return values


# ------------------------------------------------------------------------------------------------- export


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """A rotation uniform on SO(3) (a normalised 4-D Gaussian is a uniform unit quaternion)."""
    w, x, y, z = (q := rng.normal(size=4)) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _bbox(mask: np.ndarray) -> list[int]:
    """BOP box ``[x, y, w, h]`` of a boolean mask (pixels), ``[-1, -1, -1, -1]`` when empty."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def export_synthetic_bop(
    out_dir: PathLike,
    meshes: Sequence[tuple[int, Mesh]],
    n_scenes: int = 1,
    n_images_per_scene: int = 10,
    size: tuple[int, int] = (480, 640),
    seed: int = 0,
    split: str = "test",
    objects_per_image: tuple[int, int] = (1, 3),
    depth_range: tuple[float, float] = (0.5, 1.0),
    focal: float | None = None,
    depth_scale: float = 0.1,
    device: str = "cpu",
    progress: bool = True,
) -> Path:
    """Render a synthetic scene set with :func:`deepim_warp.render.render` and write it in BOP format.

    For each image, 1 to 3 (``objects_per_image``) objects drawn from ``meshes`` (with replacement) get a
    uniformly random rotation and a translation whose depth is uniform in ``depth_range`` and whose
    projection is uniform over the central 60% of the image; they occlude each other. Written: ``rgb/``
    (8-bit PNG of the shaded render under a random light, black background), ``depth/`` (uint16 PNG,
    mm = value * ``depth_scale``), ``mask_visib/`` (from the instance map) and ``mask/`` (each object
    rendered alone), ``scene_camera.json``, ``scene_gt.json`` (poses in full float precision),
    ``scene_gt_info.json`` (boxes, pixel counts, visible fraction), ``camera.json``,
    ``test_targets_bop19.json``, ``models/models_info.json`` (diameter and bounding box in mm; no
    symmetries) and ``models/obj_XXXXXX.ply`` (vertices in mm, vertex colours when the mesh has them;
    UV textures are not exported). The same seed writes the same files.

    Args:
        out_dir: the dataset root to create (existing files are overwritten).
        meshes: ``(obj_id, Mesh)`` pairs, distinct positive ids; meshes in metres.
        n_scenes, n_images_per_scene: how many scene folders, and images in each.
        size: ``(H, W)`` of the images, pixels.
        seed: seed of the poses, object choices and lights.
        split: the split folder name.
        objects_per_image: ``(min, max)`` objects per image, inclusive.
        depth_range: ``(min, max)`` depth of the object origins, metres.
        focal: focal length in pixels (default ``1.1 * W``, a ~50 degree horizontal field of view); the
            principal point is the image centre ``((W - 1) / 2, (H - 1) / 2)``.
        depth_scale: mm per depth-PNG unit (0.1 gives 0.1 mm steps and a 6.5 m range).
        device: where to render (``"cpu"`` or ``"cuda"``).
        progress: show a tqdm progress bar.

    Returns:
        ``out_dir`` as a ``Path``.
    """
    import trimesh
    from tqdm import tqdm

    from deepim_warp.render import random_lights, render

    out = Path(out_dir)
    H, W = check_int_pair(size, "size", 1)
    if not meshes:
        raise ValueError("meshes: expected at least one (obj_id, Mesh) pair, got none")
    ids = [int(o) for o, _ in meshes]
    if len(set(ids)) != len(ids) or min(ids) < 1:
        raise ValueError(f"meshes: expected distinct positive obj ids, got {ids}")
    lo, hi = check_int_pair(objects_per_image, "objects_per_image", 1, "(min, max)")
    if lo > hi:
        raise ValueError(f"objects_per_image: expected (min, max) with 1 <= min <= max, got {objects_per_image!r}")
    if not 0 < depth_range[0] <= depth_range[1]:
        raise ValueError(f"depth_range: expected (min, max) with 0 < min <= max metres, got {depth_range!r}")
    n_scenes = check_int(n_scenes, "n_scenes", 1)
    n_images_per_scene = check_int(n_images_per_scene, "n_images_per_scene", 1)
    seed = check_int(seed, "seed", 0, 2**64 - 1)  # (numpy's default_rng and torch's manual_seed both take it)
    if not depth_scale > 0:
        raise ValueError(f"depth_scale: expected a number > 0 (mm per unit), got {depth_scale!r}")
    f = float(focal) if focal is not None else 1.1 * W
    cx, cy = (W - 1) / 2, (H - 1) / 2
    K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    mesh_list = [m for _, m in meshes]

    # Models.
    models_info = {}
    for obj_id, mesh in meshes:
        v_mm = mesh.vertices.detach().cpu().double().numpy() * 1000.0
        colors = None
        if mesh.vertex_colors is not None:
            colors = (mesh.vertex_colors.detach().cpu().numpy().clip(0, 1) * 255).round().astype(np.uint8)
        tm = trimesh.Trimesh(v_mm, mesh.faces.cpu().numpy(), vertex_colors=colors, process=False)
        (out / "models").mkdir(parents=True, exist_ok=True)
        tm.export(out / "models" / f"obj_{obj_id:06d}.ply")
        lo_mm, hi_mm = v_mm.min(0), v_mm.max(0)
        models_info[str(obj_id)] = {
            "diameter": float(mesh.diameter) * 1000.0,
            "min_x": float(lo_mm[0]), "min_y": float(lo_mm[1]), "min_z": float(lo_mm[2]),
            "size_x": float(hi_mm[0] - lo_mm[0]), "size_y": float(hi_mm[1] - lo_mm[1]),
            "size_z": float(hi_mm[2] - lo_mm[2]),
        }
    _write_json(out / "models" / "models_info.json", models_info)
    _write_json(
        out / "camera.json",
        {"cx": cx, "cy": cy, "depth_scale": depth_scale, "fx": f, "fy": f, "height": H, "width": W},
    )

    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    Kt = torch.tensor(K, dtype=torch.float32, device=device).unsqueeze(0)
    targets = []
    bar = tqdm(total=n_scenes * n_images_per_scene, desc="bop-export", unit="img", disable=not progress)
    for scene_id in range(1, n_scenes + 1):
        scene_dir = out / split / f"{scene_id:06d}"
        for sub in ("rgb", "depth", "mask", "mask_visib"):
            (scene_dir / sub).mkdir(parents=True, exist_ok=True)
        scene_camera, scene_gt, scene_gt_info = {}, {}, {}
        for im_id in range(n_images_per_scene):
            n = int(rng.integers(lo, hi + 1))
            slots = rng.integers(0, len(meshes), size=n)
            T = np.tile(np.eye(4), (n, 1, 1))
            for i in range(n):
                T[i, :3, :3] = _random_rotation(rng)
                z = rng.uniform(*depth_range)
                u = rng.uniform(0.2 * W, 0.8 * W)
                v = rng.uniform(0.2 * H, 0.8 * H)
                T[i, :3, 3] = [(u - cx) * z / f, (v - cy) * z / f, z]
            T_t = torch.tensor(T, dtype=torch.float32, device=device)
            mesh_ids = torch.tensor(slots, dtype=torch.int64, device=device)
            light = random_lights(1, generator=gen, device=device)
            scene = render(mesh_list, T_t.unsqueeze(0), Kt, (H, W), mesh_ids=mesh_ids.unsqueeze(0), light=light)
            # Each object alone (one view per object) for the full masks and visible fractions.
            alone = render(mesh_list, T_t.unsqueeze(1), Kt.expand(n, 3, 3), (H, W), mesh_ids=mesh_ids.unsqueeze(1))

            rgb = (scene.rgb[0].clamp(0, 1).permute(1, 2, 0).cpu().numpy() * 255).round().astype(np.uint8)
            Image.fromarray(rgb).save(scene_dir / "rgb" / f"{im_id:06d}.png")
            depth_m = scene.depth[0, 0].double().cpu().numpy()
            depth_u = np.round(depth_m * 1000.0 / depth_scale)
            if depth_u.max() > 65535:
                raise ValueError(
                    f"depth_scale: {depth_scale} mm per unit cannot store a depth of {depth_m.max():.3f} m in "
                    "16 bits; raise depth_scale or lower depth_range"
                )
            Image.fromarray(depth_u.astype(np.uint16)).save(scene_dir / "depth" / f"{im_id:06d}.png")
            instance = scene.instance[0, 0].cpu().numpy()
            valid_depth = depth_m > 0

            gts, infos = [], []
            for i in range(n):
                visib = instance == i + 1
                full = alone.mask[i, 0].cpu().numpy() > 0.5
                Image.fromarray((visib * 255).astype(np.uint8)).save(
                    scene_dir / "mask_visib" / f"{im_id:06d}_{i:06d}.png"
                )
                Image.fromarray((full * 255).astype(np.uint8)).save(scene_dir / "mask" / f"{im_id:06d}_{i:06d}.png")
                n_all, n_visib = int(full.sum()), int(visib.sum())
                gts.append(
                    {
                        "cam_R_m2c": [float(x) for x in T_t[i, :3, :3].double().cpu().reshape(-1)],
                        "cam_t_m2c": [float(x) * 1000.0 for x in T_t[i, :3, 3].double().cpu()],
                        "obj_id": ids[int(slots[i])],
                    }
                )
                infos.append(
                    {
                        "bbox_obj": _bbox(full),
                        "bbox_visib": _bbox(visib),
                        "px_count_all": n_all,
                        "px_count_valid": int((full & valid_depth).sum()),
                        "px_count_visib": n_visib,
                        "visib_fract": n_visib / n_all if n_all > 0 else 0.0,
                    }
                )
            scene_camera[str(im_id)] = {"cam_K": K.reshape(-1).tolist(), "depth_scale": depth_scale}
            scene_gt[str(im_id)] = gts
            scene_gt_info[str(im_id)] = infos
            for obj_id in sorted({ids[int(s)] for s in slots}):
                count = sum(1 for s in slots if ids[int(s)] == obj_id)
                targets.append({"im_id": im_id, "inst_count": count, "obj_id": obj_id, "scene_id": scene_id})
            bar.update(1)
        _write_json(scene_dir / "scene_camera.json", scene_camera)
        _write_json(scene_dir / "scene_gt.json", scene_gt)
        _write_json(scene_dir / "scene_gt_info.json", scene_gt_info)
    bar.close()
    _write_json(out / "test_targets_bop19.json", targets)
    return out
