"""Training configuration: :class:`TrainConfig`, its named presets, JSON IO and command-line flags.

A run is fully described by one frozen :class:`TrainConfig` (network, losses, scene synthesis and the
optimisation). The resolved config is written beside the run (``config.json``) and inside every checkpoint,
so a checkpoint rebuilds its own run. Presets are functions returning configs:

- :func:`tiny`: CPU smoke runs and tests (width 0.125, 64x64 input, batch 2).
- :func:`h100_20min`: what one H100 trains in about 20 minutes, with shipped weights under 25 MB.
- :func:`paper`: the paper's network (full width, 480x640) and optimisation.

``deepim-warp train`` exposes every field as a flag (``--batch-size``, ``--network.width-mult``, ...) whose
help text is the field's docstring (:func:`field_docs`), applied on top of ``--preset``.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import itertools
import json
import math
import os
import textwrap
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from deepim_warp.training.synth import SynthConfig

from deepim_warp.checks import check_bool, check_int, check_number
from deepim_warp.files import atomic_write
from deepim_warp.geometry import DeltaMode
from deepim_warp.losses import LossConfig
from deepim_warp.network import NetworkConfig

__all__ = [
    "PRESETS",
    "TrainConfig",
    "add_config_arguments",
    "config_from_dict",
    "config_to_dict",
    "field_docs",
    "flat_fields",
    "h100_20min",
    "overrides_from_args",
    "paper",
    "parse_value",
    "preset",
    "replace_path",
    "replace_paths",
    "tiny",
]

_DELTA_MODES = typing.get_args(DeltaMode)


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run (the resolved copy is saved with every checkpoint)."""

    network: NetworkConfig = field(default_factory=NetworkConfig)
    """The network architecture (width, input size, reduce_channels, aux heads, ...)."""

    loss: LossConfig = field(default_factory=LossConfig)
    """Loss weights alpha, beta, gamma and the pose-loss choice (paper 4.1)."""

    synth: SynthConfig = field(default_factory=SynthConfig)
    """On-the-fly scene synthesis: image size, scene type, pose distributions, augmentation."""

    batch_size: int = 16
    """Scenes per step and per process (one process per GPU): the global batch is batch_size x world_size.
    The paper: 16 in total."""

    train_iter: int = 4
    """Unrolled iterations per scene (paper 3.5): the pose predicted in iteration i is rendered in
    iteration i + 1, without gradient through it. Each iteration is one optimizer update."""

    total_steps: int = 1000
    """Length of the run in steps; a step is one synthesised batch and train_iter optimizer updates."""

    time_budget_minutes: float | None = None
    """If set, the run also ends after this much training time (the steps' own wall time, summed over
    resumed chunks; checkpointing and start-up excluded), and the learning-rate milestones are fractions of
    this budget instead of total_steps: a run sized by the clock (reproducible up to where the milestones
    fall). None: steps only (a fixed seed reproduces the run)."""

    lr: float = 1e-4
    """Adam learning rate (paper: 1e-4)."""

    lr_milestones: tuple[float, float] = (0.5, 0.75)
    """Fractions of total_steps after which the learning rate is multiplied by lr_gamma (paper: after 4 and 6
    of 8 epochs)."""

    lr_gamma: float = 0.1
    """Factor applied to the learning rate at each milestone (paper: divided by 10)."""

    warmup_steps: int = 0
    """Linear learning-rate warm-up over this many steps (0: none, as the paper)."""

    grad_clip: float | None = None
    """Clip the global gradient norm to this value before each update (None: no clipping, as the paper)."""

    delta_mode: Literal["disentangled", "camera", "model"] = "disentangled"
    """Parameterisation of the predicted pose update (paper 3.3); refine() must be told the same."""

    observed_mask_input: Literal["rendered", "observed"] = "rendered"
    """What fills the observed-mask input channel. "rendered": the rendered mask, exactly what refine()
    feeds at test time (it has no observed mask), so training and testing see the same inputs. "observed":
    the synthesised (dilated) observed mask, the paper's training input; a network trained so must be
    given an observed mask at test time too."""

    zoom_lambda: float = 1.4
    """Expansion ratio of the zoom box (paper eq. 1)."""

    amp: Literal["auto", "bf16", "off"] = "auto"
    """Mixed precision of the network: "auto" = bfloat16 autocast on CUDA, float32 on CPU."""

    channels_last: bool = True
    """Keep the network and its input in channels_last memory format (faster convolutions on GPUs)."""

    conv1_space_to_depth: bool = False
    """Compute conv1 as the equal stride-1 convolution over 4x the channels
    (``DeepIMNet.conv1_space_to_depth``): the same network and gradients, a choice of speed only."""

    seed: int = 0
    """Seed of the run: the network initialisation, and (plus the rank) each process's scenes."""

    init_weights: str | None = None
    """Start a new run from the weights in this file instead of a random initialisation: fine-tuning, e.g.
    of the bundled ``deepim_warp/weights/deepim_warp.safetensors`` on your own objects (with its
    ``deepim_warp.train.json`` as --config). A file written by export or ``save_model``; its network must be
    config.network apart from aux_heads: the auxiliary heads, which exported files leave out, start from
    their random initialisation, except from a run's ``snapshot.safetensors`` with its
    ``snapshot_aux.safetensors`` beside it, which holds them too. Read only when a run starts: a resumed run
    continues from its checkpoint."""

    log_interval: int = 10
    """Write a CSV row (and update the progress bar's losses) every this many steps."""

    checkpoint_interval: int = 500
    """Write a checkpoint every this many steps (and always at the end and when stopped early)."""

    out_dir: str = "runs/deepim"
    """Folder of the run: config.json, log.csv, checkpoint.pt and the exported model.safetensors."""

    export_dtype: Literal["auto", "float32", "bfloat16"] = "auto"
    """dtype of the exported weights: "auto" stores float32 unless that would exceed max_export_mb, then
    bfloat16."""

    max_export_mb: float = 25.0
    """Size budget of the exported weights file in MB (10^6 bytes); exporting above it is an error."""

    def __post_init__(self) -> None:
        for name, typ in (("network", NetworkConfig), ("loss", LossConfig), ("synth", SynthConfig)):
            if not isinstance(getattr(self, name), typ):
                raise TypeError(f"{name}: expected a {typ.__name__}, got {type(getattr(self, name)).__name__}")
        for name, lower in (("batch_size", 1), ("train_iter", 1), ("total_steps", 1), ("log_interval", 1),
                            ("checkpoint_interval", 1), ("warmup_steps", 0), ("seed", 0)):
            object.__setattr__(self, name, check_int(getattr(self, name), name, lower))
        for name in ("lr", "lr_gamma", "zoom_lambda", "max_export_mb"):
            check_number(getattr(self, name), name)
        ms = self.lr_milestones
        if (
            not isinstance(ms, (tuple, list))
            or len(ms) != 2
            or not all(isinstance(m, (int, float)) and not isinstance(m, bool) for m in ms)
            or not 0 < ms[0] <= ms[1] <= 1
        ):
            raise ValueError(f"lr_milestones: expected two fractions 0 < a <= b <= 1, got {ms!r}")
        object.__setattr__(self, "lr_milestones", (float(ms[0]), float(ms[1])))
        tb = self.time_budget_minutes
        if tb is not None and (isinstance(tb, bool) or not isinstance(tb, (int, float)) or not 0 < tb < math.inf):
            raise ValueError(f"time_budget_minutes: expected None or a finite number > 0, got {tb!r}")
        if self.grad_clip is not None and (
            isinstance(self.grad_clip, bool) or not isinstance(self.grad_clip, (int, float)) or not self.grad_clip > 0
        ):
            raise ValueError(f"grad_clip: expected None or a number > 0, got {self.grad_clip!r}")
        _check_choice(self.delta_mode, "delta_mode", _DELTA_MODES)
        _check_choice(self.observed_mask_input, "observed_mask_input", ("rendered", "observed"))
        _check_choice(self.amp, "amp", ("auto", "bf16", "off"))
        _check_choice(self.export_dtype, "export_dtype", ("auto", "float32", "bfloat16"))
        for name in ("channels_last", "conv1_space_to_depth"):  # (a numpy.bool_ stored as a bool: JSON takes it)
            object.__setattr__(self, name, check_bool(getattr(self, name), name))
        if self.init_weights is not None and (not isinstance(self.init_weights, str) or not self.init_weights):
            raise ValueError(f"init_weights: expected None or a non-empty path string, got {self.init_weights!r}")
        if not isinstance(self.out_dir, str) or not self.out_dir:
            raise ValueError(f"out_dir: expected a non-empty path string, got {self.out_dir!r}")
        if self.network.regressor == "separate" and self.network.num_objects > 1:
            raise ValueError(
                "network.regressor: 'separate' (one head per object, the paper's Table 2 'sep.') is not trained "
                "by this program: it maps no bundle object to a head, and a per-object head could not refine the "
                "unseen objects; train with regressor='shared'"
            )
        if self.loss.beta > 0 and not self.network.aux_heads:
            raise ValueError("network.aux_heads: the flow loss (loss.beta > 0) needs the auxiliary heads; "
                             "set network.aux_heads=True or loss.beta=0")
        if self.loss.gamma > 0 and not self.network.aux_heads:
            raise ValueError("network.aux_heads: the mask loss (loss.gamma > 0) needs the auxiliary heads; "
                             "set network.aux_heads=True or loss.gamma=0")

    def progress(self, step: int, train_seconds: float = 0.0) -> float:
        """How far the run is, in [0, 1] (and beyond once done): ``step / total_steps``, or the larger of that
        and the spent fraction of ``time_budget_minutes`` when a budget is set."""
        p = step / self.total_steps
        if self.time_budget_minutes is not None:
            p = max(p, train_seconds / (60.0 * self.time_budget_minutes))
        return p

    def lr_at(self, step: int, train_seconds: float = 0.0) -> float:
        """The learning rate of step ``step`` (0-based) after ``train_seconds`` of training: warm-up, then
        lr_gamma at each milestone (fractions of :meth:`progress`)."""
        if self.time_budget_minutes is None:
            passed = sum(step >= round(m * self.total_steps) for m in self.lr_milestones)
        else:
            passed = sum(self.progress(step, train_seconds) >= m for m in self.lr_milestones)
        lr = self.lr * self.lr_gamma**passed
        if self.warmup_steps and step < self.warmup_steps:
            lr *= (step + 1) / self.warmup_steps
        return lr

    def to_dict(self) -> dict:
        """The config as nested JSON-serialisable dicts (see :func:`config_to_dict`)."""
        return config_to_dict(self)

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        """Rebuild a config from :meth:`to_dict`'s output; unknown keys raise ``ValueError``."""
        return config_from_dict(cls, d)

    def to_json(self, path: str | os.PathLike | None = None) -> str:
        """The config as JSON text; written to ``path`` too when given (atomically)."""
        text = json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n"
        if path is not None:
            atomic_write(path, lambda tmp: tmp.write_text(text))
        return text

    @classmethod
    def from_json(cls, source: str | os.PathLike) -> TrainConfig:
        """Read a config from a JSON file path, or from JSON text (a string starting with ``{``)."""
        if isinstance(source, str) and source.lstrip().startswith("{"):
            text = source
        else:
            path = Path(source)
            if not path.is_file():
                raise FileNotFoundError(f"source: no config file at {path}")
            text = path.read_text()
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"source: not valid JSON ({e})") from None
        return cls.from_dict(d)


# --------------------------------------------------------------------------------------------------------------
# presets


def tiny() -> TrainConfig:
    """CPU smoke preset for tests and CI: width 0.125, 64x64 network input, batch 2, 96x128 images.

    Two unrolled iterations instead of four keep a step near 50 ms on a 2-core CPU; the numbers it learns
    mean nothing.
    """
    return TrainConfig(
        network=NetworkConfig(width_mult=0.125, input_size=(64, 64)),
        synth=SynthConfig(image_size=(96, 128)),
        batch_size=2,
        train_iter=2,
        total_steps=4,
        log_interval=1,
        checkpoint_interval=2,
        out_dir="runs/tiny",
    )


def h100_20min() -> TrainConfig:
    """What one H100 trains in about 20 minutes (in resumable chunks), shipping weights under 25 MB.

    - Network input 192x256 (the zoomed crop; observed images stay 480x640). The zoom box is 1.4 times the
      object's extent, so a hand-sized object at 0.5 - 1 m (100 - 250 px wide in the VGA image) keeps about
      its own resolution in a 256-px-wide crop; the paper's 480x640 upsamples it 2 - 5 times, costs 6.25
      times the pixels, and in a budget of minutes buys fewer updates. The issue's throughput target is
      stated at 480x640; ``benchmarks/train_throughput.py`` measures both.
    - width_mult 0.5 (FlowNetS widths 32 ... 512): a quarter of the paper encoder's FLOPs.
    - reduce_channels 64: a 1x1 conv to 64 channels before the first FC layer. The exported network (aux
      heads dropped) has 6,319,015 parameters: 25.3 MB in float32, 12.6 MB in bfloat16, so it ships in
      bfloat16 (export_dtype "auto"). With the aux heads the training network has 9,466,282 parameters.
    - Batch 64 per GPU with lr 2e-4: the paper's 1e-4 at batch 16, scaled by sqrt(64 / 16) for Adam;
      500 warm-up steps because the network starts from scratch (no pretrained FlowNet).
    - A 20-minute time budget (``time_budget_minutes``): the learning-rate milestones fall at 10 and 15
      minutes of training time, however many steps that is; ``total_steps`` only caps the run.
    """
    return TrainConfig(
        network=NetworkConfig(width_mult=0.5, input_size=(192, 256), reduce_channels=64),
        synth=SynthConfig(),
        batch_size=64,
        train_iter=4,
        total_steps=1_000_000,
        time_budget_minutes=20.0,
        lr=2e-4,
        warmup_steps=500,
        log_interval=50,
        checkpoint_interval=500,
        out_dir="runs/h100_20min",
    )


def paper() -> TrainConfig:
    """The paper's network and optimisation: full width at 480x640, batch 16, Adam 1e-4, /10 at 1/2, 3/4.

    78,000 steps: the paper's LINEMOD schedule (8 epochs of 12,000 samples for each of 13 objects, batch 16)
    is 13 x 12,000 x 8 / 16 = 78,000 batches, each unrolled over 4 iterations. The exported weights
    (45.1M parameters) are 180 MB in float32, so this preset is not for shipping inside the package.
    """
    return TrainConfig(
        network=NetworkConfig(width_mult=1.0, input_size=(480, 640)),
        synth=SynthConfig(),
        batch_size=16,
        train_iter=4,
        total_steps=78_000,
        lr=1e-4,
        log_interval=50,
        checkpoint_interval=2000,
        max_export_mb=1000.0,
        out_dir="runs/paper",
    )


PRESETS: dict[str, typing.Callable[[], TrainConfig]] = {"tiny": tiny, "h100_20min": h100_20min, "paper": paper}
"""The named presets, by name."""


def preset(name: str) -> TrainConfig:
    """The preset called ``name`` (one of :data:`PRESETS`)."""
    if name not in PRESETS:
        raise ValueError(f"name: expected one of {sorted(PRESETS)}, got {name!r}")
    return PRESETS[name]()


# --------------------------------------------------------------------------------------------------------------
# generic dataclass <-> dict, field docs, dotted replacement


def config_to_dict(cfg) -> dict:
    """A (nested) config dataclass as JSON-serialisable dicts: tuples become lists."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = config_to_dict(v) if dataclasses.is_dataclass(v) else _jsonable(v)
    return out


def _jsonable(v):
    if isinstance(v, (tuple, list)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    return v


def config_from_dict(cls, d: dict):
    """Rebuild a config dataclass ``cls`` from :func:`config_to_dict`'s output (nested configs included).

    Lists become tuples where the field is a tuple; missing keys take the defaults; unknown keys raise.

    Raises:
        ValueError: ``d`` has keys that are not fields of ``cls`` (the message lists them).
        TypeError: ``d`` is not a dict.
    """
    if not isinstance(d, dict):
        raise TypeError(f"d: expected a dict for {cls.__name__}, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"d: unknown {cls.__name__} fields {unknown}; known: {sorted(known)}")
    kwargs = {}
    for name, value in d.items():
        kwargs[name] = _from_json_value(hints[name], value)
    return cls(**kwargs)


def _from_json_value(hint, value):
    if dataclasses.is_dataclass(hint) and isinstance(value, dict):
        return config_from_dict(hint, value)
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(hint):
            if arg is type(None):
                if value is None:
                    return None
                continue
            if dataclasses.is_dataclass(arg) and isinstance(value, dict):
                return config_from_dict(arg, value)
            if typing.get_origin(arg) is tuple and isinstance(value, list):
                return _from_json_value(arg, value)
        return value
    if origin is tuple and isinstance(value, list):
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_from_json_value(args[0], v) for v in value)
        if args and len(args) == len(value):
            return tuple(_from_json_value(a, v) for a, v in zip(args, value, strict=True))
        return tuple(value)
    return value


def field_docs(cls) -> dict[str, str]:
    """The docstring of each field of a dataclass: the string literal written right after the field.

    Python keeps no attribute docstrings at run time, so they are read from the class source with ``ast``
    (the convention of this package's configs); fields without one are missing from the result.
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            source = textwrap.dedent(inspect.getsource(klass))
        except (OSError, TypeError):
            continue
        tree = ast.parse(source)
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for a, b in itertools.pairwise(body):
            if (
                isinstance(a, ast.AnnAssign)
                and isinstance(a.target, ast.Name)
                and isinstance(b, ast.Expr)
                and isinstance(b.value, ast.Constant)
                and isinstance(b.value.value, str)
            ):
                docs[a.target.id] = " ".join(inspect.cleandoc(b.value.value).split())
    return docs


def flat_fields(cls, prefix: str = "") -> list[tuple[str, Any, Any, str]]:
    """Every leaf field of a (nested) config class: ``(dotted path, type hint, default, docstring)``.

    Nested dataclass fields are expanded (``network.width_mult``); the default is the class default (the
    presets override some).
    """
    out = []
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    defaults = cls()
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            out += flat_fields(hint, f"{prefix}{f.name}.")
        else:
            out.append((f"{prefix}{f.name}", hint, getattr(defaults, f.name), docs.get(f.name, "")))
    return out


def replace_path(cfg, path: str, value):
    """A copy of the (nested) config ``cfg`` with the field at dotted ``path`` set to ``value``.

    Validation runs again on every rebuilt level (``__post_init__``), so a bad value is reported by name.

    Raises:
        ValueError: ``path`` names no field.
    """
    return replace_paths(cfg, {path: value})


def replace_paths(cfg, changes: dict):
    """A copy of the (nested) config ``cfg`` with every dotted path of ``changes`` set to its value, all at
    once: each rebuilt level is validated once, with all its changes in place, so the order of the changes
    never matters (setting ``network.aux_heads=False`` before ``loss.beta=0`` is as valid as after).

    Raises:
        ValueError: a path names no field, or the changed config is invalid (by name).
    """
    names = {f.name for f in dataclasses.fields(cfg)}
    direct: dict = {}
    nested: dict[str, dict] = {}
    for path, value in changes.items():
        head, _, rest = path.partition(".")
        if head not in names:
            raise ValueError(f"path: {type(cfg).__name__} has no field {head!r} (fields: {sorted(names)})")
        if rest:
            if not dataclasses.is_dataclass(getattr(cfg, head)):
                raise ValueError(f"path: {type(cfg).__name__}.{head} is not a nested config, cannot set {path!r}")
            nested.setdefault(head, {})[rest] = value
        else:
            direct[head] = value
    for head, sub in nested.items():
        inner = direct.get(head, getattr(cfg, head))  # a whole nested config given, then some of its fields
        direct[head] = replace_paths(inner, sub)
    return dataclasses.replace(cfg, **direct) if direct else cfg


def parse_value(text: str, hint, name: str):
    """Parse the command-line string ``text`` as a value of the type ``hint`` of field ``name``.

    Supports bool (true/false/1/0/yes/no), int, float, str, Literal choices, ``X | None`` ("none"), and
    tuples (comma-separated, e.g. ``480,640``).

    Raises:
        ValueError: ``text`` does not parse; the message names the field.
    """
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if text.strip().lower() in ("none", "null") and len(args) < len(typing.get_args(hint)):
            return None
        errors = []
        for a in args:
            try:
                return parse_value(text, a, name)
            except ValueError as e:
                errors.append(str(e))
        raise ValueError(f"{name}: cannot parse {text!r} ({'; '.join(errors)})")
    if origin is Literal:
        choices = typing.get_args(hint)
        for c in choices:
            if str(c) == text:
                return c
        raise ValueError(f"{name}: expected one of {list(choices)}, got {text!r}")
    if origin is tuple:
        parts = [p for p in text.replace(" ", ",").split(",") if p]
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(parse_value(p, args[0], name) for p in parts)
        if len(parts) != len(args):
            raise ValueError(f"{name}: expected {len(args)} comma-separated values, got {text!r}")
        return tuple(parse_value(p, a, name) for p, a in zip(parts, args, strict=True))
    if hint is bool:
        t = text.strip().lower()
        if t in ("1", "true", "yes", "on"):
            return True
        if t in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"{name}: expected true or false, got {text!r}")
    if hint is int:
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"{name}: expected an int, got {text!r}") from None
    if hint is float:
        try:
            return float(text)
        except ValueError:
            raise ValueError(f"{name}: expected a number, got {text!r}") from None
    if hint is str:
        return text
    raise ValueError(f"{name}: fields of type {hint!r} cannot be set from the command line")


def _describe(hint) -> str:
    origin = typing.get_origin(hint)
    if origin is Literal:
        return "|".join(str(c) for c in typing.get_args(hint))
    if origin is tuple:
        args = typing.get_args(hint)
        if len(args) == 2 and args[1] is Ellipsis:
            return _describe(args[0]) + ",..."
        return ",".join(_describe(a) for a in args)
    if origin in (typing.Union, types.UnionType):
        return "|".join("none" if a is type(None) else _describe(a) for a in typing.get_args(hint))
    return getattr(hint, "__name__", str(hint))


def _show(v) -> str:
    if isinstance(v, tuple):
        return ",".join(_show(x) for x in v)
    if v is None:
        return "none"
    return str(v).lower() if isinstance(v, bool) else str(v)


def add_config_arguments(parser, cls, prefix: str = "", defaults=None, defaults_label: str = "default") -> None:
    """Add one ``--flag`` per leaf field of the config class ``cls`` to an argparse parser.

    Flags are the dotted field paths with dashes (``--batch-size``, ``--network.width-mult``); the help text
    is the field's docstring with its type and its value in ``defaults`` (a config instance; the class
    defaults when None). Flags that are not given do not appear in the parsed namespace (so only the values
    a user typed override a preset; see :func:`overrides_from_args`).

    Args:
        parser: an ``argparse.ArgumentParser`` (or argument group).
        cls: a config dataclass (nested configs are expanded).
        prefix: put before every path (``"synth."`` to expose a nested config alone).
        defaults: an instance whose values the help shows (the class defaults when None).
        defaults_label: how the help names those values (e.g. the preset's name).
    """
    import argparse

    for path, hint, default, doc in flat_fields(cls):
        if defaults is not None:
            obj = defaults
            for part in path.split("."):
                obj = getattr(obj, part)
            default = obj
        full = prefix + path
        flag = "--" + full.replace("_", "-")
        parser.add_argument(
            flag, dest=f"cfg:{full}", default=argparse.SUPPRESS, metavar=_describe(hint).upper()
            if typing.get_origin(hint) is not Literal else "{" + _describe(hint) + "}",
            help=f"{doc} [{_describe(hint)}; {defaults_label}: {_show(default)}]".replace("%", "%%"),
        )


def overrides_from_args(args, cls, prefix: str = "") -> dict[str, Any]:
    """The values of the flags of :func:`add_config_arguments` that were given, parsed, by field path.

    Raises:
        ValueError: a flag's value does not parse (the message names the field).
    """
    hints = {path: hint for path, hint, _, _ in flat_fields(cls)}
    out = {}
    for key, text in vars(args).items():
        if not key.startswith("cfg:" + prefix):
            continue
        path = key[len("cfg:" + prefix):]
        if path in hints:
            out[path] = parse_value(text, hints[path], path)
    return out


def _check_choice(v, name: str, choices) -> None:
    if v not in choices:
        raise ValueError(f"{name}: expected one of {list(choices)}, got {v!r}")
