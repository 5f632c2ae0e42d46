"""The configurations of the prediction benchmark: build, train jointly, predict.

A :class:`Variant` is one row group of the table: a predictor (``"qcnet"`` or ``"vectornet"``),
the map it is fed (``"none"``: the map input left empty; ``"gt"``; ``"online"``;
``"online+diffusion"``: the online map refined by map diffusion; ``"online+refiner"``: the same
refiner trained by the host loss alone, the capacity control), and for a refiner the
QCNet stage (``"pt2pl"``, ``"pl2pl"``, ``"cart"`` or ``"all"``; ``"-"`` for VectorNet, whose
adapter refines the map vectors) and the denoiser core. pl2pl refines unordered sets of edge
descriptors, which have no ordered axis to convolve along, so its refiner is always a
Transformer (``"all"`` with the U-Net core uses the U-Net for cart and pt2pl).

Joint training: every step minimises ``host loss + diffusion_weight · diffusion loss`` over the
host's and the refiners' parameters, and the refined map reaches the host with its autograd graph
(``host_gradient = 1``), so the host loss trains the refiners too — never detached.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from mapdiffusion.bench.map_methods import one_cycle
from mapdiffusion.bench.predict_data import (
    NUM_CLASSES,
    PredictionSet,
    mirrored,
    qcnet_inputs,
    vectornet_inputs,
)
from mapdiffusion.data.schema import ElementClass
from mapdiffusion.evaluation.prediction_metrics import prediction_metrics

log = logging.getLogger(__name__)

PREDICTORS = ("qcnet", "vectornet")
MAPS = ("none", "gt", "online", "online+diffusion", "online+refiner")
REFINED = ("online+diffusion", "online+refiner")
"""Maps that pass through a refiner; ``online+refiner`` trains it without its diffusion loss."""
BASELINE_MAPS = ("none", "gt", "online")
"""Maps fed to the host as they are, without a refiner: the map-reliance check compares them."""
QCNET_STAGES = ("pt2pl", "pl2pl", "cart", "all")


@dataclass(frozen=True)
class Variant:
    """One configuration (see the module docstring)."""

    predictor: str
    map: str
    stage: str = "-"
    core: str = "-"

    def __post_init__(self) -> None:
        if self.predictor not in PREDICTORS:
            raise ValueError(f"predictor must be one of {PREDICTORS}, got {self.predictor!r}")
        if self.map not in MAPS:
            raise ValueError(f"map must be one of {MAPS}, got {self.map!r}")
        if self.map in REFINED:
            if self.core not in ("unet1d", "transformer"):
                raise ValueError(
                    f"core must be 'unet1d' or 'transformer' with map diffusion, got {self.core!r}"
                )
            if self.predictor == "qcnet" and self.stage not in QCNET_STAGES:
                raise ValueError(f"stage must be one of {QCNET_STAGES} for qcnet, got {self.stage!r}")
            if self.predictor == "qcnet" and self.stage == "pl2pl" and self.core != "transformer":
                raise ValueError("pl2pl refines unordered sets: only the transformer core applies")

    @property
    def source(self) -> str:
        """The map source the host is fed before any refinement."""
        return self.map if self.map in ("none", "gt") else "online"

    @property
    def diffusion_weight_scale(self) -> float:
        """1 where the refiner learns from its diffusion loss, 0 for the capacity control."""
        return 0.0 if self.map == "online+refiner" else 1.0

    @property
    def name(self) -> str:
        parts = [self.predictor, self.map]
        if self.map in REFINED:
            parts += ([self.stage] if self.predictor == "qcnet" else []) + [self.core]
        return ":".join(parts)

    @classmethod
    def parse(cls, name: str) -> Variant:
        """The variant a :attr:`name` names: ``vectornet:gt``, ``vectornet:online+diffusion:unet1d``,
        ``qcnet:online+diffusion:pt2pl:transformer``."""
        parts = name.split(":")
        predictor, rest = parts[0], parts[1:]
        if predictor not in PREDICTORS or not rest:
            raise ValueError(
                f"variant {name!r}: expected PREDICTOR:MAP[:STAGE]:CORE, predictor one of {PREDICTORS}"
            )
        if rest[0] not in REFINED:
            if len(rest) != 1:
                raise ValueError(f"variant {name!r}: map {rest[0]!r} takes no stage or core")
            return cls(predictor, rest[0])
        want = 3 if predictor == "qcnet" else 2
        if len(rest) != want:
            form = "qcnet:MAP:STAGE:CORE" if predictor == "qcnet" else "vectornet:MAP:CORE"
            raise ValueError(f"variant {name!r}: a refined map is named {form}")
        stage, core = (rest[1], rest[2]) if predictor == "qcnet" else ("-", rest[1])
        return cls(predictor, rest[0], stage, core)


def default_variants() -> list[Variant]:
    """Every configuration of the benchmark, baselines first."""
    out = []
    for predictor in PREDICTORS:
        out += [Variant(predictor, "none"), Variant(predictor, "gt"), Variant(predictor, "online")]
        for core in ("unet1d", "transformer"):
            if predictor == "vectornet":
                out.append(Variant(predictor, "online+diffusion", "-", core))
                continue
            for stage in QCNET_STAGES:
                if stage == "pl2pl" and core == "unet1d":
                    continue
                out.append(Variant(predictor, "online+diffusion", stage, core))
    # the capacity control: the first refiner, trained by the host loss alone
    out.append(Variant("qcnet", "online+refiner", "pt2pl", "unet1d"))
    return out


@dataclass(frozen=True)
class TrainSettings:
    """How each variant is trained (the same for every variant of a predictor).

    Args:
        steps, batch_size, lr: AdamW steps under a one-cycle schedule, samples per step, peak rate.
        hidden_dim, refiner_hidden_dim: feature widths of the host and of the refiners.
        refiner_depth, refiner_heads: blocks and attention heads of the refiners.
        refiner_sizes: ``"bench"``: every refiner is the variant's core at the three sizes above
            (pl2pl's Transformer with the full set attention);
            ``"library"``: the QCNet-style refiners are what
            :func:`~mapdiffusion.adapters.qcnet.default_diffusion` builds by default for their
            stage (core and sizes; the variant's core where it names one the stage takes), the
            three sizes unused (VectorNet keeps ``"bench"``).
        diffusion_weight: weight of the diffusion loss next to the host loss.
        pl2pl_radius: the QCNet-style host's polygon-to-polygon radius (m).
        decoder: the host's decoder, ``"regress"`` or ``"targets"`` (map-anchored end points,
            :mod:`mapdiffusion.models.target_decoder`; VectorNet's candidates are its centreline
            rows).
        ema: decay of an exponential moving average of the weights, evaluated in their place
            (0: the last weights).
        mirror: train on each batch mirrored left-right with probability 1/2 (y, headings and the
            map negated together).
    """

    steps: int = 250
    batch_size: int = 16
    lr: float = 3e-3
    hidden_dim: int = 32
    refiner_hidden_dim: int = 32
    refiner_depth: int = 1
    refiner_heads: int = 4
    refiner_sizes: str = "bench"
    diffusion_weight: float = 10.0
    pl2pl_radius: float = 15.0
    decoder: str = "regress"
    ema: float = 0.0
    mirror: bool = False

    def __post_init__(self) -> None:
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"ema must lie in [0, 1), got {self.ema}")
        if self.refiner_sizes not in ("bench", "library"):
            raise ValueError(f"refiner_sizes must be 'bench' or 'library', got {self.refiner_sizes!r}")


class Trained(nn.Module):
    """A trained variant: the host, its refiner wrapper (if any) and how to call them."""

    def __init__(self, variant: Variant, host: nn.Module, refiner: nn.Module | None) -> None:
        super().__init__()
        self.variant = variant
        self.host = host
        self.refiner = refiner

    def inputs(self, pset: PredictionSet, idx: np.ndarray) -> tuple[dict, torch.Tensor | None]:
        if self.variant.predictor == "qcnet":
            return qcnet_inputs(pset, idx, self.variant.source), None
        return vectornet_inputs(pset, idx, self.variant.source)

    def auxiliary_loss(
        self, inputs: dict, prediction, future: torch.Tensor, future_mask: torch.Tensor
    ) -> torch.Tensor:
        """The host's loss beside the winner-takes-all loss (the target decoder's; else zero)."""
        if self.variant.predictor == "qcnet":
            return self.host.auxiliary_loss(prediction, future, future_mask)
        return self.host.auxiliary_loss(prediction, future, future_mask, inputs["origin"], inputs["heading"])

    def predict(self, inputs: dict):
        if self.variant.predictor == "vectornet" and self.refiner is not None:
            return self.refiner(**inputs)
        return self.host(**inputs)  # a wrapped QCNet map encoder refines inside the host

    def diffusion_loss(self, inputs: dict, gt_rows, generator) -> torch.Tensor:
        if self.refiner is None:
            return torch.zeros(())
        if self.variant.predictor == "qcnet":
            return self.refiner.diffusion_loss(inputs["map_data"], generator)
        return self.refiner.diffusion_loss(**inputs, target_vectors=gt_rows)


def build(variant: Variant, pset: PredictionSet, settings: TrainSettings, seed: int) -> Trained:
    """A fresh host (and refiner) for ``variant``, seeded."""
    from mapdiffusion import DenoiserConfig, MapDiffusion
    from mapdiffusion.models.qcnet_predictor import QCNetPredictor, QCNetPredictorConfig
    from mapdiffusion.models.vectornet_predictor import VectorNetPredictor, VectorNetPredictorConfig

    torch.manual_seed(seed)
    s = pset.samples
    hist, fut = s.history.shape[1] - 1, s.future.shape[1]
    refiner_kw = dict(
        hidden_dim=settings.refiner_hidden_dim, depth=settings.refiner_depth, num_heads=settings.refiner_heads
    )
    if variant.predictor == "qcnet":
        from mapdiffusion.adapters.qcnet import STAGES, default_diffusion, wrap_map_encoder

        host = QCNetPredictor(
            QCNetPredictorConfig(
                history_steps=hist,
                future_steps=fut,
                hidden_dim=settings.hidden_dim,
                pl2pl_radius=settings.pl2pl_radius,
                decoder=settings.decoder,
            )
        )
        refiner = None
        if variant.map in REFINED:
            stages = STAGES if variant.stage == "all" else (variant.stage,)
            library = settings.refiner_sizes == "library"
            # the bench's own sizes, with the full set attention its pl2pl rows were run with
            stage_kw = {} if library else {**refiner_kw, "set_inducing": 0}
            models = {
                st: default_diffusion(
                    st,
                    2,
                    core="transformer" if st == "pl2pl" else variant.core,
                    **({"distance_scale": host.config.pl2pl_radius / 2} if st == "pl2pl" else {}),
                    **stage_kw,
                )
                for st in stages
            }
            refiner = wrap_map_encoder(host.map_encoder, models, stages=stages, host_gradient=1.0)
        return Trained(variant, host, refiner)

    from mapdiffusion.adapters.vectornet import PREDICTOR, VectorNetRefiner, diffusion_config

    host = VectorNetPredictor(
        VectorNetPredictorConfig(
            map_vector_dim=4 + NUM_CLASSES + 1,
            agent_vector_dim=6,
            future_steps=fut,
            num_modes=6,
            hidden_dim=settings.hidden_dim,
            decoder=settings.decoder,
            centreline_column=4 + int(ElementClass.CENTERLINE) if settings.decoder == "targets" else None,
        )
    )
    refiner = None
    if variant.map in REFINED:
        diffusion = MapDiffusion(
            diffusion_config(NUM_CLASSES, denoiser=DenoiserConfig(kind=variant.core, **refiner_kw))
        )
        refiner = VectorNetRefiner(host, diffusion, schema=PREDICTOR)
    return Trained(variant, host, refiner)


def train(
    model: Trained,
    pset: PredictionSet,
    settings: TrainSettings,
    seed: int,
    progress: Callable | None = None,
) -> dict:
    """Joint training (see the module docstring); returns a short log."""
    from mapdiffusion.models.vectornet_predictor import trajectory_loss

    params = list(model.parameters())
    opt = torch.optim.AdamW(params, lr=settings.lr, weight_decay=1e-4)
    sched = one_cycle(opt, settings.lr, settings.steps)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    mirror = mirrored(pset) if settings.mirror else None
    average = [p.detach().clone() for p in params] if settings.ema else None
    model.train()
    start = time.perf_counter()
    host_hist, diff_hist = [], []
    steps = range(settings.steps)
    bar = progress(steps, desc=f"train {model.variant.name}", leave=False) if progress else steps
    for _ in bar:
        idx = rng.choice(len(pset), min(settings.batch_size, len(pset)), replace=False)
        batch_set = mirror if mirror is not None and rng.integers(2) else pset
        s = batch_set.samples
        inputs, gt_rows = model.inputs(batch_set, idx)
        fut = torch.as_tensor(s.future[idx])
        fmask = torch.as_tensor(s.future_mask[idx])
        prediction = model.predict(inputs)
        host = trajectory_loss(prediction, fut, fmask).total + model.auxiliary_loss(
            inputs, prediction, fut, fmask
        )
        diff = model.diffusion_loss(inputs, gt_rows, gen)
        loss = host + settings.diffusion_weight * model.variant.diffusion_weight_scale * diff
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 5.0)
        opt.step()
        sched.step()
        if average is not None:
            with torch.no_grad():
                torch._foreach_lerp_(average, [p.detach() for p in params], 1.0 - settings.ema)
        host_hist.append(float(host.detach()))
        diff_hist.append(float(diff.detach()))
    if average is not None:
        with torch.no_grad():
            for p, a in zip(params, average, strict=True):
                p.copy_(a)
    model.eval()
    out = {
        "seconds": time.perf_counter() - start,
        "host_loss": float(np.mean(host_hist[-50:])),
        "diffusion_loss": float(np.mean(diff_hist[-50:])),
    }
    log.info("trained %s in %.0f s: %s", model.variant.name, out["seconds"], out)
    return out


@torch.no_grad()
def predict(model: Trained, pset: PredictionSet, batch_size: int = 64) -> np.ndarray:
    """``(S, K, F, 2)`` predicted modes of every sample (agent frame, m)."""
    out = []
    for s in range(0, len(pset), batch_size):
        idx = np.arange(s, min(s + batch_size, len(pset)))
        inputs, _ = model.inputs(pset, idx)
        out.append(model.predict(inputs).trajectories.numpy())
    return np.concatenate(out)


def evaluate(
    model: Trained, pset: PredictionSet, subsets: dict[str, np.ndarray] | None = None
) -> dict[str, float] | dict[str, dict[str, float]]:
    """The metrics of :func:`~mapdiffusion.evaluation.prediction_metrics.prediction_metrics`.

    Args:
        subsets: named boolean masks ``(S,)`` of the samples; when given, the metrics of each
            subset (one prediction pass serves all of them), keyed by name.
    """
    s = pset.samples
    modes = torch.as_tensor(predict(model, pset))
    tensors = [torch.as_tensor(a) for a in (s.future, s.future_mask, s.future_heading)]
    if subsets is None:
        return prediction_metrics(modes, *tensors)
    out = {}
    for name, keep in subsets.items():
        keep = torch.as_tensor(np.asarray(keep, bool))
        if keep.shape != (len(pset),):
            raise ValueError(
                f"subsets[{name!r}] must be a bool mask of shape ({len(pset)},), got {tuple(keep.shape)}"
            )
        out[name] = prediction_metrics(modes[keep], *(t[keep] for t in tensors))
    return out
