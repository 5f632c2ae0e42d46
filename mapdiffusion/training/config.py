"""The one config of ``mapdiffusion train-refiner``: the model, the data and the schedule.

A JSON file with three sections, every field optional (the defaults train the README's recommended
refiner); flags on the command line override it (``--set schedule.steps=200``). The checkpoint
stores the whole config, so a run is rebuilt from its checkpoint alone. Every field is listed with
its meaning in :data:`FIELD_DOCS` (``mapdiffusion train-refiner --print-config`` prints them).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from mapdiffusion.config import MapDiffusionConfig


@dataclass(frozen=True)
class ModelSpec:
    core: str = "transformer"
    hidden_dim: int = 64
    depth: int = 1
    num_heads: int = 4
    neighbours: int = 8
    neighbour_scale: float = 0.1
    scale_m: float = 30.0
    t_trunc: int = 11
    trust: bool = True
    smoothing: float = 1.0
    loss_reduction: str = "mean"
    scene_gate: bool = True
    end_stage: bool = True
    spread_calibrator: bool = True

    def build(self) -> MapDiffusionConfig:
        """The :class:`~mapdiffusion.MapDiffusionConfig` of this spec (Cartesian 2-D points)."""
        from mapdiffusion import DenoiserConfig, cartesian
        from mapdiffusion.denoisers.trust import TrustConfig

        return MapDiffusionConfig(
            codec=cartesian((self.scale_m, self.scale_m)),
            denoiser=DenoiserConfig(
                kind=self.core,
                hidden_dim=self.hidden_dim,
                depth=self.depth,
                num_heads=self.num_heads,
                num_classes=4,
                neighbours=self.neighbours,
                neighbour_scale=self.neighbour_scale,
            ),
            t_trunc=self.t_trunc,
            loss_reduction=self.loss_reduction,
            trust=(
                TrustConfig(
                    hidden_dim=self.hidden_dim,
                    smoothing=self.smoothing,
                    scene_gate=self.scene_gate,
                    end_stage=self.end_stage and self.scene_gate,
                    spread_calibrator=self.spread_calibrator,
                )
                if self.trust
                else None
            ),
        )


@dataclass(frozen=True)
class DataSpec:
    root: str | None = None
    online: str | None = None
    ground_truth: str | None = None
    layout: str | None = None
    num_points: int = 20
    draws: int = 8
    clean_fraction: float = 0.1
    max_patches_per_scene: int | None = None
    max_patches: int | None = 1000
    max_match_m: float = 5.0
    val_fraction: float = 0.1


@dataclass(frozen=True)
class ScheduleSpec:
    steps: int = 3600
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 1e-4
    deterministic_fraction: float = 0.5
    grad_clip: float = 1.0
    flip: bool = True
    bucket: bool = True
    val_every: int = 200
    checkpoint_every: int = 200
    seed: int = 0
    spread_steps: int = 600


@dataclass(frozen=True)
class TrainConfig:
    model: ModelSpec = field(default_factory=ModelSpec)
    data: DataSpec = field(default_factory=DataSpec)
    schedule: ScheduleSpec = field(default_factory=ScheduleSpec)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, raw: object, source: str = "config") -> TrainConfig:
        """Build and check a config from a dict of sections (missing fields take their defaults).

        Raises:
            ValueError: an unknown section or field, a value of the wrong type, or out of range;
                the message names ``source`` and the field (``schedule.steps``).
        """
        if not isinstance(raw, dict):
            raise ValueError(f"{source}: must be a JSON object with sections {list(SECTIONS)}")
        unknown = sorted(set(raw) - set(SECTIONS))
        if unknown:
            raise ValueError(f"{source}: unknown section(s) {unknown}; the sections are {list(SECTIONS)}")
        parts = {}
        for name, spec in SECTIONS.items():
            values = raw.get(name, {})
            if not isinstance(values, dict):
                raise ValueError(f"{source}: section {name!r} must be an object, got {type(values).__name__}")
            known = {f.name: f for f in dataclasses.fields(spec)}
            bad = sorted(set(values) - set(known))
            if bad:
                raise ValueError(
                    f"{source}: unknown field(s) {[f'{name}.{b}' for b in bad]}; {name} has {sorted(known)}"
                )
            parts[name] = spec(
                **{k: _coerce(f"{source}: {name}.{k}", known[k], v) for k, v in values.items()}
            )
        cfg = cls(**parts)
        cfg.check(source)
        return cfg

    def check(self, source: str = "config") -> None:
        """Raise a ValueError naming the first field out of range."""
        m, d, s = self.model, self.data, self.schedule

        def need(ok: bool, name: str, what: str, value: object) -> None:
            if not ok:
                raise ValueError(f"{source}: {name} must be {what}, got {value!r}")

        need(m.core in ("transformer", "unet1d"), "model.core", "'transformer' or 'unet1d'", m.core)
        for name in ("hidden_dim", "depth", "num_heads", "t_trunc"):
            need(getattr(m, name) >= 1, f"model.{name}", ">= 1", getattr(m, name))
        need(
            m.hidden_dim % m.num_heads == 0, "model.hidden_dim", "a multiple of model.num_heads", m.hidden_dim
        )
        need(m.neighbours >= 0, "model.neighbours", ">= 0", m.neighbours)
        for name in ("neighbour_scale", "scale_m"):
            need(getattr(m, name) > 0, f"model.{name}", "> 0", getattr(m, name))
        need(m.smoothing >= 0, "model.smoothing", ">= 0", m.smoothing)
        need(m.loss_reduction in ("mean", "sum"), "model.loss_reduction", "'mean' or 'sum'", m.loss_reduction)
        need(
            (d.root is None) != (d.online is None),
            "data.root / data.online",
            "exactly one of a data folder (data.root) or an online result file (data.online)",
            (d.root, d.online),
        )
        need(
            (d.online is None) == (d.ground_truth is None),
            "data.ground_truth",
            "given with data.online",
            d.ground_truth,
        )
        need(
            d.layout in (None, "maptr", "streammapnet"),
            "data.layout",
            "'maptr', 'streammapnet' or null",
            d.layout,
        )
        need(d.num_points >= 2, "data.num_points", ">= 2", d.num_points)
        need(d.draws >= 1, "data.draws", ">= 1", d.draws)
        need(0 <= d.clean_fraction <= 0.7, "data.clean_fraction", "in [0, 0.7]", d.clean_fraction)
        need(
            d.max_patches_per_scene is None or d.max_patches_per_scene >= 1,
            "data.max_patches_per_scene",
            ">= 1 or null",
            d.max_patches_per_scene,
        )
        need(d.max_patches is None or d.max_patches >= 1, "data.max_patches", ">= 1 or null", d.max_patches)
        need(d.max_match_m > 0, "data.max_match_m", "> 0", d.max_match_m)
        need(0 <= d.val_fraction < 1, "data.val_fraction", "in [0, 1)", d.val_fraction)
        need(s.steps >= 3, "schedule.steps", ">= 3", s.steps)
        need(s.batch_size >= 1, "schedule.batch_size", ">= 1", s.batch_size)
        for name in ("lr", "grad_clip"):
            need(getattr(s, name) > 0, f"schedule.{name}", "> 0", getattr(s, name))
        need(s.weight_decay >= 0, "schedule.weight_decay", ">= 0", s.weight_decay)
        need(
            0 <= s.deterministic_fraction <= 1,
            "schedule.deterministic_fraction",
            "in [0, 1]",
            s.deterministic_fraction,
        )
        for name in ("val_every", "checkpoint_every"):
            need(getattr(s, name) >= 1, f"schedule.{name}", ">= 1", getattr(s, name))
        need(s.spread_steps == 0 or s.spread_steps >= 3, "schedule.spread_steps", "0 or >= 3", s.spread_steps)


SECTIONS = {"model": ModelSpec, "data": DataSpec, "schedule": ScheduleSpec}

FIELD_DOCS = {
    "model.core": "denoiser core: 'transformer' (attention along P) or 'unet1d' (1-D U-Net along P)",
    "model.hidden_dim": "width of the denoiser (and of the trust head)",
    "model.depth": "blocks of the core",
    "model.num_heads": "attention heads (hidden_dim must be a multiple)",
    "model.neighbours": "nearest points on other elements each point reads (0: none)",
    "model.neighbour_scale": "neighbour offsets are multiplied by this in latent units (0.1: 3 m -> 1 with scale_m 30)",
    "model.scale_m": "codec scale (m): x and y are divided by it, so a patch spans about [-1, 1]",
    "model.t_trunc": "truncation step: training noises up to it, refine starts there",
    "model.trust": "build the trust head (refine only what it trusts; per-point spread in m)",
    "model.smoothing": "smoothing lambda (m^3, per length as a cubic smoothing spline) of the trust head's smoothed candidates",
    "model.loss_reduction": "'mean' over valid points or 'sum' per scene (see MapDiffusionConfig)",
    "model.end_stage": "with model.scene_gate: add the end stage (where the gate opens, each element's online side with its ends moved to where the stage puts them), fitted with the gate",
    "model.spread_calibrator": "with model.trust: add the spread calibrator (one model of each returned point's error), fitted last on the training pairs the refiner returns",
    "model.scene_gate": "with model.trust: add the scene gate (keeps the online side of the head's choice on maps it judges untruncated, or with model.end_stage on maps the stage would not mend), fitted after training on the data folder's simulated maps; a paired-file run leaves it unfitted (open)",
    "data.root": "(a) a data folder of any layout the readers know; online maps are simulated",
    "data.online": "(b) an online result file (MapTR nuscmap_results.json / StreamMapNet submission_vector.json)",
    "data.ground_truth": "(b) the matching ground truth: the same layout, or MapTR's GT file ({'GTs': ...})",
    "data.layout": "(b) 'maptr' or 'streammapnet'; null: detected from the file",
    "data.num_points": "(b) points per element: elements are resampled to it",
    "data.draws": "(a) simulated online maps per ground-truth patch",
    "data.clean_fraction": "(a) share of draws left clean, so the refiner learns to leave a correct map alone",
    "data.max_patches_per_scene": "(a) at most this many patches per scene (null: all)",
    "data.max_patches": "(a) at most this many patches in all, a seeded random subset across the scenes (null: all): the simulator draws about 95 maps a second on 2 cores, so ../shared/data's 15,000 patches x 8 draws would take 20 minutes before the first step",
    "data.max_match_m": "(b) online and ground-truth elements farther apart (Chamfer, m) stay unmatched",
    "data.val_fraction": "share of scenes (a) or samples (b) held out for the validation metric",
    "schedule.steps": "optimiser steps",
    "schedule.batch_size": "scenes per step and per process (under torchrun the global batch is this x world size)",
    "schedule.lr": "peak learning rate of the one-cycle schedule (AdamW)",
    "schedule.weight_decay": "AdamW weight decay",
    "schedule.deterministic_fraction": "share of scenes trained at the deterministic start refine begins from",
    "schedule.grad_clip": "gradient-norm clip",
    "schedule.flip": "mirror scenes left-right with probability 1/2",
    "schedule.bucket": "batch maps of similar element counts together (less padding; bench-map trains so too)",
    "schedule.val_every": "steps between validation metrics",
    "schedule.checkpoint_every": "steps between checkpoints (also written on SIGTERM / SIGINT and at the end)",
    "schedule.seed": "seed of the data order, the noise and the augmentation",
    "schedule.spread_steps": "steps of the spread stage after the training (trust head): its spread alone, at 3x lr, the rest frozen (0: none)",
}


def _coerce(name: str, spec: dataclasses.Field, value: object) -> object:
    """``value`` checked against the field's type (ints promote to floats, not the reverse)."""
    kind = spec.type if isinstance(spec.type, str) else getattr(spec.type, "__name__", str(spec.type))
    optional = "None" in kind
    if value is None:
        if optional:
            return None
        raise ValueError(f"{name} must not be null")
    if kind.startswith("bool"):
        if isinstance(value, bool):
            return value
        raise ValueError(f"{name} must be true or false, got {value!r}")
    if kind.startswith("int"):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if kind.startswith("float"):
        if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
            return float(value)
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    if kind.startswith("str"):
        if isinstance(value, str):
            return value
        raise ValueError(f"{name} must be a string, got {value!r}")
    raise AssertionError(f"unhandled field type {kind}")


def parse_override(text: str) -> tuple[str, str, object]:
    """``"section.field=value"`` (value in JSON, bare words as strings) → ``(section, field, value)``.

    Raises:
        ValueError: not of that form.
    """
    key, sep, value = text.partition("=")
    section, dot, name = key.strip().partition(".")
    if not sep or not dot or not name:
        raise ValueError(f"--set needs section.field=value, got {text!r}")
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        parsed = value
    return section, name, parsed


def load_train_config(path: str | Path | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """The config of ``path`` (JSON; defaults when None) with ``overrides`` (``section.field=value``).

    Raises:
        ValueError: unreadable JSON, or a bad field (named).
    """
    raw: dict = {}
    source = "config"
    if path is not None:
        source = str(path)
        try:
            raw = json.loads(Path(path).read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: cannot read the config ({e})") from None
        if not isinstance(raw, dict):
            raise ValueError(f"{path}: must be a JSON object with sections {list(SECTIONS)}")
    raw = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}
    for text in overrides or []:
        section, name, value = parse_override(text)
        if not isinstance(raw.setdefault(section, {}), dict):
            raise ValueError(f"{source}: section {section!r} must be an object")
        raw[section][name] = value
    return TrainConfig.from_dict(raw, source)
