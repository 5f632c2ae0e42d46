"""The methods of the map-denoising benchmark: learned refiners (trained here) and their inference."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, cartesian
from mapdiffusion.bench.map_data import AGENT_DIM, HISTORY_STEPS, PatchSet, agent_polylines
from mapdiffusion.denoisers.trust import TrustConfig
from mapdiffusion.smoothing import length_lambda, whittaker_smooth

log = logging.getLogger(__name__)

CODEC_SCALE = (30.0, 30.0)
"""Isotropic latent scale (m): the metrics weigh x and y errors alike, so the loss does too."""
NEIGHBOUR_SCALE = 3.0 / CODEC_SCALE[0]
"""3 m (about a lane width) maps to 1 in the neighbour descriptor."""


@dataclass(frozen=True)
class LearnedMethod:
    """A learned refiner of the benchmark.

    Attributes:
        name: the method's name in ``results.json``.
        core: ``"unet1d"`` or ``"transformer"``.
        agents: condition on agent-history tokens.
        regression: train as a plain one-shot regressor (no diffusion noise), the ablation.
        neighbours: ``DenoiserConfig.neighbours`` (0: the core reads no neighbour geometry).
        tracks: the neighbour layer also reads the vehicles' histories as context polylines.
        ends: ``DenoiserConfig.neighbour_ends`` (nearest endpoints of other elements per point).
        trust: build a trust head (``MapDiffusionConfig.trust``): refine only the elements it
            trusts, and predict each point's error.
        tangent_weight: ``MapDiffusion.loss(tangent_weight=...)``.
        smoothing: ``MapDiffusionConfig.smoothing``, the ``λ`` (m³) of the learned smoothing step
            after the denoiser (0: none).
        scene_gate: with ``trust``, a scene gate (``TrustConfig.scene_gate``) fitted after
            training (:func:`fit_gate`) and applied by :func:`refine_set`.
        end_stage: with ``scene_gate``, an end stage (``TrustConfig.end_stage``) fitted with the
            gate on the same simulated maps.
        spread_calibrator: with ``trust``, a spread calibrator (``TrustConfig.spread_calibrator``)
            fitted last (:func:`fit_calibrator`) and applied by :func:`refine_set`.
        view: another method's model scored with its gate or its end stage off
            (``bench-map --quality``), at the default setting only.
    """

    name: str
    core: str
    agents: bool = False
    regression: bool = False
    neighbours: int = 0
    tracks: bool = False
    ends: int = 0
    trust: bool = False
    tangent_weight: float = 0.0
    smoothing: float = 0.0
    scene_gate: bool = False
    end_stage: bool = False
    spread_calibrator: bool = False
    view: bool = False


SMOOTHING_GRID = (0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0)


def choose_smoothing(online: np.ndarray, gt: np.ndarray, joint: np.ndarray, unit: str = "length") -> float:
    """The ``λ`` of the trust head's smoothing candidates: the one of :data:`SMOOTHING_GRID` whose
    smoothed online maps have the lowest mean point distance plus mean segment distance to the
    ground truth, the error the trust head judges candidates by (training maps only). ``unit`` is
    :attr:`TrustConfig.smoothing_unit <mapdiffusion.TrustConfig>`: ``λ`` in m³ or per point spacing.

    Shapes:
        online, gt ``(B, N, P, 2)``; joint ``(B, N)``.
    """
    x = torch.as_tensor(online, dtype=torch.float64)
    pm = torch.as_tensor(joint)[..., None].expand(x.shape[:3])
    gt_t = torch.as_tensor(gt, dtype=torch.float64)

    def error(lam: float) -> float:
        miss = whittaker_smooth(x, pm, length_lambda(x, pm, lam) if unit == "length" else lam) - gt_t
        seg = torch.diff(miss, dim=2).norm(dim=-1)[pm[..., 1:]].mean()
        return float(miss.norm(dim=-1)[pm].mean() + seg)

    errors = {lam: error(lam) for lam in SMOOTHING_GRID}
    return min(errors, key=errors.get)


def build_model(
    method: LearnedMethod,
    t_trunc: int,
    hidden_dim: int,
    depth: int,
    smoothing: float = 0.0,
    smoothing_unit: str = "length",
    geometry: bool = True,
) -> MapDiffusion:
    """The refiner of ``method``; ``smoothing`` is the trust head's ``λ`` in ``smoothing_unit``,
    ``geometry`` its :attr:`TrustConfig.geometry <mapdiffusion.TrustConfig>` (trust methods only)."""
    cfg = MapDiffusionConfig(
        codec=cartesian(CODEC_SCALE),
        denoiser=DenoiserConfig(
            kind=method.core,
            hidden_dim=hidden_dim,
            depth=depth,
            num_heads=4,
            cond_dim=AGENT_DIM if method.agents else 0,
            num_classes=4,
            channel_mult=(1, 2),
            neighbours=method.neighbours,
            neighbour_scale=NEIGHBOUR_SCALE,
            neighbour_ends=method.ends,
            context_polylines=method.tracks,
        ),
        t_trunc=t_trunc,
        trust=TrustConfig(
            hidden_dim=hidden_dim,
            smoothing=smoothing,
            smoothing_unit=smoothing_unit,
            geometry=geometry,
            scene_gate=method.scene_gate,
            end_stage=method.end_stage,
            spread_calibrator=method.spread_calibrator,
        )
        if method.trust
        else None,
        smoothing=method.smoothing,
    )
    return MapDiffusion(cfg)


def _flip_y(gt, online, agents):
    """Mirror patches left-right (y → -y): a mirrored road is still a road."""
    gt, online, agents = gt.clone(), online.clone(), agents.clone()
    gt[..., 1] *= -1
    online[..., 1] *= -1
    agents[..., 1 : 3 * HISTORY_STEPS : 3] *= -1
    return gt, online, agents


def _rotate(gt, online, agents, angle: float):
    """Rotate patches about the ego by ``angle`` (rad): the road turned a little is still a road."""
    c, s = math.cos(angle), math.sin(angle)
    rot = torch.tensor([[c, -s], [s, c]], dtype=gt.dtype)
    xy = agents[..., : 3 * HISTORY_STEPS].reshape(*agents.shape[:-1], HISTORY_STEPS, 3)
    xy = torch.cat([xy[..., :2] @ rot.T, xy[..., 2:]], dim=-1).reshape(*agents.shape[:-1], -1)
    return gt @ rot.T, online @ rot.T, torch.cat([xy, agents[..., 3 * HISTORY_STEPS :]], dim=-1)


def _check_steps(steps: int) -> None:
    if steps < 3:
        raise ValueError(f"steps must be >= 3 (the warm-up and the decay of the schedule), got {steps}")


def one_cycle(opt: torch.optim.Optimizer, lr: float, steps: int) -> torch.optim.lr_scheduler.OneCycleLR:
    """The benchmarks' one-cycle schedule: a warm-up of 5 % of ``steps`` but at least two steps.

    Raises:
        ValueError: ``steps < 3`` (a shorter warm-up divides by zero inside ``OneCycleLR``).
    """
    _check_steps(steps)
    return torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=lr, total_steps=steps, pct_start=max(0.05, 2.0 / steps)
    )


def train_model(
    model: MapDiffusion,
    method: LearnedMethod,
    patches: PatchSet,
    online: np.ndarray,
    joint: np.ndarray,
    steps: int,
    batch_size: int = 16,
    lr: float = 1e-3,
    seed: int = 0,
    progress: Callable | None = None,
    deterministic_fraction: float = 0.0,
    rotation_deg: float = 0.0,
) -> list[float]:
    """Train on draw-major online maps (``online[i]`` belongs to patch ``i % len(patches)``).

    Each batch is mirrored left-right with probability 1/2 and, with ``rotation_deg > 0``, rotated
    about the ego by an angle drawn from ``U(-rotation_deg, rotation_deg)``.

    ``deterministic_fraction`` goes to :meth:`~mapdiffusion.MapDiffusion.loss` (ignored by the
    regression ablation, which always trains the deterministic start).
    """
    _check_steps(steps)
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    b = len(patches)
    gt_all = torch.as_tensor(patches.gt)
    cls_all = torch.as_tensor(patches.classes)
    agents_all = torch.as_tensor(patches.agents)
    amask_all = torch.as_tensor(patches.agent_mask)
    online_all, joint_all = torch.as_tensor(online), torch.as_tensor(joint)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = one_cycle(opt, lr, steps)
    model.train()
    losses = []
    bar = progress(range(steps), desc=f"train {method.name}", leave=False) if progress else range(steps)
    start = time.perf_counter()
    counts = joint_all.sum(1).double()
    batches: list[torch.Tensor] = []
    for _ in bar:
        if not batches:  # an epoch of batches of similar element counts, in random order
            order = torch.argsort(counts + 4 * torch.rand(len(counts), generator=gen, dtype=torch.float64))
            chunks = list(order.split(batch_size))
            batches = [chunks[i] for i in torch.randperm(len(chunks), generator=gen).tolist()]
        idx = batches.pop()
        p = idx % b
        em = joint_all[idx]
        n = _trim(em)
        gt, on, agents = gt_all[p, :n], online_all[idx, :n], agents_all[p]
        if torch.rand((), generator=gen) < 0.5:
            gt, on, agents = _flip_y(gt, on, agents)
        if rotation_deg > 0:
            angle = math.radians(rotation_deg) * (2 * float(torch.rand((), generator=gen)) - 1)
            gt, on, agents = _rotate(gt, on, agents, angle)
        kw = dict(element_mask=em[:, :n], element_class=cls_all[p, :n])
        if method.agents:
            kw.update(cond=agents, cond_mask=amask_all[p])
        if method.tracks:
            kw.update(_track_inputs(agents, amask_all[p]))
        loss = model.loss(
            on,
            gt,
            generator=gen,
            noise=not method.regression,
            deterministic_fraction=0.0 if method.regression else deterministic_fraction,
            tangent_weight=method.tangent_weight,
            **kw,
        )
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
    log.info(
        "trained %s: %d steps in %.0f s, final loss %.5f",
        method.name,
        steps,
        time.perf_counter() - start,
        np.mean(losses[-50:]),
    )
    model.eval()
    return losses


GATE_DRAWS = 6
"""Online maps per training patch that the scene gate is fitted on."""
GATE_CLEAN_FRACTION = 0.15
"""Their share of correct maps; the rest draw one of six conditions (each component alone, or all)
at a severity ~U(0.25, 2), with false positives as in evaluation (chosen on place-held-out validation)."""
GATE_GAIN_MARGIN_M = 0.02
"""With an end stage the gate learns to open on the maps whose ends, moved by the fitted stage,
lower the map's mean per-point L2 by more than this (m): :func:`stage_gain_labels`. At 0, 39 % of
the jittered maps are labelled open for gains of millimetres (chosen on place-held-out validation)."""


@dataclass(frozen=True)
class FitSets:
    """What the scene gate and the end stage are fitted on: the gate's features of each simulated
    map ``(S, NUM_FEATURES)`` and whether it is truncated ``(S,)``; with ends, the end stage's
    features of every end of every movable ground-truth element ``(E, end_stage.NUM_FEATURES)`` and
    its ideal move ``(E,)`` (m)."""

    gate_features: torch.Tensor
    truncated: torch.Tensor
    end_features: torch.Tensor | None = None
    end_moves: torch.Tensor | None = None
    maps: tuple | None = None
    """With ends: each map's ``(online (1, N, P, 2), its element mask (1, N), classes (1, N),
    the ground truth (1, n, P, 2), the slots valid in both (1, n))``, for :func:`stage_gain_labels`."""


def fit_sets(
    patches: PatchSet,
    num_draws: int = GATE_DRAWS,
    seed: int = 0,
    clean_fraction: float = GATE_CLEAN_FRACTION,
    ends: bool = False,
) -> FitSets:
    """``num_draws`` online maps per patch under the gate's mixture (truncated: truncation alone or
    every component, at a severity above 0), simulated once for the gate and, with ``ends``, the
    end stage."""
    from mapdiffusion.end_stage import end_features, ideal_end_moves
    from mapdiffusion.evaluation.online_errors import OnlineErrorConfig, simulate_online_map
    from mapdiffusion.scene_gate import end_gap_features

    rng = np.random.default_rng(seed)
    conditions = ["offset", "rotation", "bending", "jitter", "truncation", "all"]
    feats, truncated, end_feats, end_moves, maps = [], [], [], [], []
    n = patches.gt.shape[1]
    for _ in range(num_draws):
        for b in range(len(patches)):
            severity = 0.0 if rng.random() < clean_fraction else float(rng.uniform(0.25, 2.0))
            component = str(rng.choice(conditions))
            config = OnlineErrorConfig(severity=severity, false_positive_rate=0.5)
            online, mask, info = simulate_online_map(
                patches.gt[b], patches.mask[b], config, rng=int(rng.integers(2**31)), component=component
            )
            x, m = torch.as_tensor(online[None], dtype=torch.float32), torch.as_tensor(mask[None])
            feats.append(end_gap_features(x, m))
            truncated.append(severity > 0 and component in ("truncation", "all"))
            if ends:
                source = np.clip(info.source_index, 0, None)
                classes = np.where(mask, patches.classes[b][source], 0)
                f, ok = end_features(x, m, torch.as_tensor(classes[None]))
                gt_mask = torch.as_tensor(patches.mask[b][None])
                keep = ok[:, :n] & gt_mask
                gt = torch.as_tensor(patches.gt[b][None], dtype=torch.float32)
                end_feats.append(f[:, :n][keep].reshape(-1, f.shape[-1]))
                end_moves.append(ideal_end_moves(x[:, :n], gt)[keep].reshape(-1))
                maps.append((x, m, torch.as_tensor(classes[None]), gt, gt_mask & m[:, :n]))
    if not ends:
        return FitSets(torch.cat(feats), torch.tensor(truncated))
    return FitSets(
        torch.cat(feats), torch.tensor(truncated), torch.cat(end_feats), torch.cat(end_moves), tuple(maps)
    )


def stage_gain_labels(stage, sets: FitSets, margin: float = GATE_GAIN_MARGIN_M) -> torch.Tensor:
    """``(S,)`` bool: whether moving each of ``sets``' maps' ends with the fitted end ``stage``
    lowers the map's mean per-point L2 (m, over the slots valid in both) by more than ``margin``:
    the gate's label with an end stage, which also mends most offset maps and harms rotated, bent
    and correct ones (``docs/benchmarks.md``, session 28)."""
    from mapdiffusion.end_stage import move_ends

    if sets.maps is None:
        raise ValueError("sets must hold the maps: build them with fit_sets(..., ends=True)")
    out = []
    with torch.no_grad():
        for x, m, classes, gt, joint in sets.maps:
            if not bool(joint.any()):
                out.append(False)
                continue
            moved = move_ends(x, stage.moves(x, m, classes))
            n = gt.shape[1]
            before = (x[:, :n] - gt).norm(dim=-1)[joint].mean()
            after = (moved[:, :n] - gt).norm(dim=-1)[joint].mean()
            out.append(bool(before - after > margin))
    return torch.tensor(out, dtype=torch.bool)


def gate_training_set(
    patches: PatchSet, num_draws: int = GATE_DRAWS, seed: int = 0, clean_fraction: float = GATE_CLEAN_FRACTION
) -> tuple[torch.Tensor, torch.Tensor]:
    """Scene-gate features of ``num_draws`` online maps per patch, and whether each is truncated
    (:func:`fit_sets` without ends): ``(S, NUM_FEATURES)``, ``(S,)``."""
    sets = fit_sets(patches, num_draws, seed, clean_fraction)
    return sets.gate_features, sets.truncated


def fit_gate(
    model: MapDiffusion, gate_set: FitSets | tuple[torch.Tensor, torch.Tensor], seed: int = 0
) -> None:
    """Fit ``model``'s end stage on :func:`fit_sets`'s ends where it has one, then its scene gate
    on the same maps: on whether the fitted stage mends each map (:func:`stage_gain_labels`) with
    an end stage, on whether it is truncated without (neither reads the denoiser)."""
    from mapdiffusion.end_stage import fit_end_stage
    from mapdiffusion.scene_gate import fit_scene_gate

    if not isinstance(gate_set, FitSets):
        gate_set = FitSets(*gate_set)
    labels = gate_set.truncated
    if model.end_stage is not None:
        if gate_set.end_features is None or gate_set.maps is None:
            raise ValueError("the model has an end stage: fit it on fit_sets(..., ends=True)")
        start = time.perf_counter()
        losses = fit_end_stage(model.end_stage, gate_set.end_features, gate_set.end_moves, seed=seed)
        log.info(
            "end stage fitted on %d ends in %.0f s, final losses %s",
            len(gate_set.end_moves),
            time.perf_counter() - start,
            [round(x, 4) for x in losses],
        )
        labels = stage_gain_labels(model.end_stage, gate_set)
        log.info("the stage mends %.2f of the gate's maps", float(labels.float().mean()))
    start = time.perf_counter()
    losses = fit_scene_gate(model.scene_gate, gate_set.gate_features, labels, seed=seed)
    log.info(
        "scene gate fitted in %.0f s, final losses %s",
        time.perf_counter() - start,
        [round(x, 4) for x in losses],
    )


SPREAD_LR_FACTOR = 3.0
"""The spread stage's peak learning rate, as a multiple of the training's (chosen on place-held-out validation)."""


def spread_only(model: MapDiffusion) -> dict[str, bool]:
    """Let only the trust head's spread train (the spread stage); returns every weight's previous
    ``requires_grad``, by name."""
    flags = {name: p.requires_grad for name, p in model.named_parameters()}
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith("trust.spread"))
    return flags


def fit_spread(
    model: MapDiffusion,
    method: LearnedMethod,
    patches: PatchSet,
    online: np.ndarray,
    joint: np.ndarray,
    steps: int,
    batch_size: int = 16,
    lr: float = 3e-3,
    seed: int = 0,
    progress: Callable | None = None,
    deterministic_fraction: float = 0.5,
) -> list[float]:
    """The spread stage: train the trust head's spread alone, for ``steps`` more steps on the same
    training maps, with the denoiser and the head's choice frozen, so the spread learns the error
    of the maps the trained model returns (trained beside the denoiser, it chases maps that change
    until the last step). The choices, and so the refined maps, do not move. On the place-held-out
    validation (U-Net, 600 steps) 600 such steps at 3× the learning rate raised the spread's
    Spearman correlation with the error from 0.28 to 0.33.

    Raises:
        ValueError: the model has no trust head, or ``steps < 3``.
    """
    if model.trust is None:
        raise ValueError(f"fit_spread needs a model with a trust head; {method.name} has none")
    _check_steps(steps)
    flags = spread_only(model)
    try:
        args = (patches, online, joint, steps, batch_size, lr, seed, progress, deterministic_fraction)
        return train_model(model, method, *args)
    finally:
        for name, p in model.named_parameters():
            p.requires_grad_(flags[name])


CALIBRATION_PATCHES = 1200
"""At most this many training patches (``--quality`` has 650: all) give the calibrator's maps, one
per condition: 400 of them moved its validation Spearman by 0.05 between two draws, all by 0.003."""
CALIBRATION_COMPONENTS = ("all", "offset", "rotation", "bending", "jitter", "truncation")
"""Their error conditions: fitted on ``"all"`` alone, a calibrator gives every map one scale (a
rotation alone 1.0 m for an error of 0.15 m) and cannot rank what a single component does."""


@torch.no_grad()
def calibration_set(
    model: MapDiffusion,
    method: LearnedMethod,
    patches: PatchSet,
    severity: float = 1.0,
    seed: int = 0,
    num_patches: int = CALIBRATION_PATCHES,
    components: tuple[str, ...] = CALIBRATION_COMPONENTS,
) -> tuple[torch.Tensor, torch.Tensor]:
    """What the spread calibrator reads of every ground-truth point of the maps ``model`` returns
    for (at most ``num_patches`` of) ``patches``, one simulated online map at ``severity`` per
    component of ``components`` (``"all"`` or one of the simulator's), and each point's error:
    ``(S, NUM_FEATURES)``, ``(S,)`` (m)."""
    from mapdiffusion.bench.map_data import simulate

    if model.spread_calibrator is None:
        raise ValueError(f"calibration_set needs a model with a spread calibrator; {method.name} has none")
    if not components:
        raise ValueError("components must name at least one error condition ('all' or a component), got ()")
    pick = np.random.default_rng(seed).permutation(len(patches))[:num_patches]
    sub = patches.subset(np.sort(pick))
    n = sub.gt.shape[1]
    feats, errs = [], []
    for ci, component in enumerate(components):
        sim = simulate(sub, severity, component, seed=seed + ci)
        for sl, k, x, kw in _batch_inputs(method, sub, sim.online, sim.online_mask, sim.classes, 64):
            res = model.refine(x, scene_gate=method.scene_gate, end_stage=method.end_stage, **kw)
            k = min(k, n)
            joint = torch.as_tensor(sim.joint[sl, :k])
            err = (res.refined[:, :k] - torch.as_tensor(sub.gt[sl, :k])).norm(dim=-1)
            feats.append(res.spread_features[:, :k][joint].flatten(0, 1))
            errs.append(err[joint].flatten())
    return torch.cat(feats), torch.cat(errs)


def fit_calibrator(model: MapDiffusion, method: LearnedMethod, patches: PatchSet, seed: int = 0) -> None:
    """Fit ``model``'s spread calibrator on :func:`calibration_set`'s points (severity 1, the
    mapper the benchmark scores, every component together and each alone: a calibrator learns the
    error of the maps it is fitted on)."""
    from mapdiffusion.spread_calibration import fit_spread_calibrator

    start = time.perf_counter()
    features, errors = calibration_set(model, method, patches, seed=seed)
    loss = fit_spread_calibrator(model.spread_calibrator, features, errors, seed=seed)
    took = time.perf_counter() - start
    log.info("spread calibrator fitted on %d points in %.0f s, final loss %.4f", len(errors), took, loss)


def _track_inputs(agents: torch.Tensor, agent_mask: torch.Tensor) -> dict:
    """The vehicles' histories as the ``context_polylines`` keyword inputs of a tracks method."""
    points, valid = agent_polylines(agents, agent_mask, vehicles_only=True)
    return {"context_polylines": points, "context_mask": valid}


def _trim(mask: torch.Tensor) -> int:
    """Element slots a batch needs: up to its last valid slot (patches pad at the end)."""
    valid = mask.any(0).nonzero()
    return int(valid.max()) + 1 if len(valid) else 1


def _batch_inputs(method, patches, online, online_mask, classes, size: int):
    """Batches of patches with similar element counts (little padding), trimmed to the slots they use.

    Yields ``(index, n, online (b, n, P, 2), keyword inputs of refine/sample)``.
    """
    order = np.argsort(online_mask.sum(1), kind="stable")
    for s in range(0, len(order), size):
        sl = order[s : s + size]
        em = torch.as_tensor(online_mask[sl])
        n = _trim(em)
        kw = dict(element_mask=em[:, :n], element_class=torch.as_tensor(classes[sl, :n]))
        agents, agent_mask = torch.as_tensor(patches.agents[sl]), torch.as_tensor(patches.agent_mask[sl])
        if method.agents:
            kw.update(cond=agents, cond_mask=agent_mask)
        if method.tracks:
            kw.update(_track_inputs(agents, agent_mask))
        yield sl, n, torch.as_tensor(online[sl, :n]), kw


@torch.no_grad()
def refine_set(
    model: MapDiffusion,
    method: LearnedMethod,
    patches: PatchSet,
    online: np.ndarray,
    online_mask: np.ndarray,
    classes: np.ndarray,
    start: str,
    num_steps: int,
    seed: int = 0,
    batch_size: int = 64,
    with_spread: bool = False,
    choices: list | None = None,
):
    """Refine every online map of a set (all slots, false positives included).

    Returns the refined maps, and with ``with_spread`` also the trust head's per-point spread
    (m; the model needs a trust head). ``choices``, when given, receives the trust head's choice
    of each valid element (``CANDIDATES`` indices).
    """
    out = online.copy()
    spread = np.zeros(online.shape[:-1], np.float32)
    gen = torch.Generator().manual_seed(seed)
    for sl, n, x, kw in _batch_inputs(method, patches, online, online_mask, classes, batch_size):
        res = model.refine(
            x,
            num_steps=num_steps,
            start=start,
            generator=gen,
            scene_gate=method.scene_gate,
            end_stage=method.end_stage,
            spread_calibrator=method.spread_calibrator,
            **kw,
        )
        out[sl, :n] = res.refined.numpy()
        if with_spread:
            spread[sl, :n] = res.spread.numpy()
        if choices is not None and res.choice is not None:
            choices.extend(res.choice[kw["element_mask"]].tolist())
    return (out, spread) if with_spread else out


@torch.no_grad()
def sample_spread(
    model: MapDiffusion,
    method: LearnedMethod,
    patches: PatchSet,
    online: np.ndarray,
    online_mask: np.ndarray,
    classes: np.ndarray,
    num_samples: int,
    num_steps: int,
    seed: int = 0,
    batch_size: int = 32,
) -> tuple[np.ndarray, np.ndarray]:
    """Mean of K hypotheses and their per-point spread (m) for every online map of a set."""
    mean = online.copy()
    spread = np.zeros(online.shape[:-1], np.float32)
    gen = torch.Generator().manual_seed(seed)
    for sl, n, x, kw in _batch_inputs(method, patches, online, online_mask, classes, batch_size):
        out = model.sample(x, num_samples=num_samples, num_steps=num_steps, generator=gen, **kw)
        mean[sl, :n], spread[sl, :n] = out.mean.numpy(), out.spread.numpy()
    return mean, spread
