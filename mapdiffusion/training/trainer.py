"""``train_refiner``: the training loop of ``mapdiffusion train-refiner``, resumable and data-parallel.

* **Resume.** ``state.pt`` in the output folder holds the weights, the optimiser, the scheduler,
  every RNG state and the data position; it is written every ``checkpoint_every`` steps, at the end,
  and when the process gets SIGTERM or SIGINT (after the step in flight). ``resume=True`` carries
  on from it and gives, on CPU, the same weights bit for bit as a run that was never stopped.
* **Data parallel.** Under ``torchrun`` (``WORLD_SIZE > 1``) every rank trains a
  DistributedDataParallel copy (gloo on CPU, nccl on GPUs) on its share of each global batch, which
  a :class:`~torch.utils.data.DistributedSampler` per rank deals out; rank 0 alone writes. The random
  draws of a step (noise, steps, flips) are made for the global batch on every rank and each rank
  takes its rows, so with ``model.loss_reduction = "sum"`` (a per-scene loss) the averaged update
  equals one process on the whole global batch. With ``"mean"`` each rank averages over its own
  points, as data-parallel training of a per-point mean always does.

* **Spread stage.** A model with a trust head trains ``schedule.spread_steps`` more steps at the
  end: the head's spread alone, at 3× the learning rate, with everything else frozen (as
  :func:`~mapdiffusion.bench.map_methods.fit_spread` does in ``bench-map``). Its optimiser and
  schedule are saved with the state, so a run stopped inside it resumes bit for bit too.
* **Scene gate.** With ``model.scene_gate`` the gate is fitted after the last step, on maps the
  error simulator draws from the training scenes' patches (truncation known), as ``bench-map``
  fits it (:func:`~mapdiffusion.bench.map_methods.gate_training_set`); the report gives its open
  rates on the validation scenes. A paired-file run does not know which of its maps are truncated
  and leaves the gate unfitted, so open everywhere.
* **End stage.** With ``model.end_stage`` it is fitted first, on the same maps' ends
  (:func:`~mapdiffusion.bench.map_methods.fit_sets`), and the gate then learns to open on the maps
  the fitted stage mends (:func:`~mapdiffusion.bench.map_methods.stage_gain_labels`); a paired-file
  run leaves it unfitted too (it acts where the gate opens). Unlike ``bench-map``, the spread stage
  runs before both, so the spread was trained on the maps the head returns without them.

The data order is a pure function of ``(seed, epoch)``, so the data position is the step count.
"""

from __future__ import annotations

import json
import logging
import os
import random
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from mapdiffusion.checkpoint import save_checkpoint
from mapdiffusion.diffusion import LossDraws, MapDiffusion
from mapdiffusion.training.config import TrainConfig
from mapdiffusion.training.pairs import TrainingPairs, at_most, build_pairs

log = logging.getLogger(__name__)

STATE_FILE = "state.pt"
REFINER_FILE = "refiner.safetensors"
METRICS_FILE = "metrics.jsonl"


@dataclass
class TrainResult:
    """What a run did: the steps done, whether a signal stopped it (its number), the files it wrote."""

    steps_done: int
    stopped_by: int | None
    refiner: Path | None
    state: Path
    validation: dict | None


class _Loss(nn.Module):
    """The loss as a forward pass, so DistributedDataParallel sees it."""

    def __init__(self, model: MapDiffusion) -> None:
        super().__init__()
        self.model = model

    def forward(self, online, gt, mask, classes, draws: LossDraws) -> torch.Tensor:
        return self.model.loss(online, gt, element_mask=mask, element_class=classes, draws=draws)


@dataclass(frozen=True)
class _Dist:
    rank: int = 0
    world: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.world > 1:
            torch.distributed.barrier()


def _init_distributed() -> _Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    dist = torch.distributed
    cuda = torch.cuda.is_available()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if cuda else "gloo")
    device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0"))) if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    return _Dist(dist.get_rank(), dist.get_world_size(), device)


def _rank_batches(
    n: int, dist: _Dist, seed: int, epoch: int, batch: int, sizes: np.ndarray | None = None
) -> list[list[np.ndarray]]:
    """Every rank's index list of ``epoch`` (its DistributedSampler), cut into batches.

    With ``sizes`` (each row's element count) the global order those lists make is sorted by size
    plus a little noise, cut into global batches of ``world × batch`` rows and the batches shuffled
    (``schedule.bucket``), so a batch pads to few more slots than its rows use; rank ``r`` takes rows
    ``[r::world]`` of each, so one process on the ``world×`` batch still sees the same global batches.
    """
    from torch.utils.data import DistributedSampler

    orders = []
    for r in range(dist.world):
        sampler = DistributedSampler(range(n), num_replicas=dist.world, rank=r, shuffle=True, seed=seed)
        sampler.set_epoch(epoch)
        orders.append(np.fromiter(iter(sampler), dtype=np.int64))
    if sizes is None:
        return [[idx[s : s + batch] for s in range(0, len(idx), batch)] for idx in orders]
    order = np.stack(orders, axis=1).reshape(-1)  # rank r's row j at r + world·j
    rng = np.random.default_rng([seed, epoch])
    order = order[np.argsort(sizes[order] + 4.0 * rng.random(len(order)), kind="stable")]
    step = batch * dist.world
    chunks = [order[s : s + step] for s in range(0, len(order), step)]
    chunks = [chunks[i] for i in rng.permutation(len(chunks))]
    return [[c[r :: dist.world] for c in chunks] for r in range(dist.world)]


def _steps_per_epoch(n: int, dist: _Dist, batch: int) -> int:
    per_rank = -(-n // dist.world)
    return -(-per_rank // batch)


def _global_batch(per_rank: list[list[np.ndarray]], k: int) -> np.ndarray:
    """Batch ``k`` of every rank interleaved: rank ``r``'s row ``j`` sits at ``r + world·j``, so each
    rank's rows of the global batch are ``[r::world]``."""
    return np.stack([b[k] for b in per_rank], axis=1).reshape(-1)


def _rng_state(gen: torch.Generator) -> dict:
    return {
        "generator": gen.get_state(),
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def _set_rng_state(state: dict, gen: torch.Generator) -> None:
    gen.set_state(state["generator"])
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def _atomic_save(obj: object, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _used_slots(mask: np.ndarray) -> int:
    """Element slots a batch ``(B, N)`` uses: up to its last valid one (at least one)."""
    return int(np.flatnonzero(mask.any(0)).max(initial=0)) + 1


def _refined_batches(model: MapDiffusion, pairs: TrainingPairs, batch: int):
    """``(online, gt, element mask, refine's output)`` for batches of ``pairs`` with similar element
    counts (little padding), trimmed to the slots they use: one deterministic step each."""
    dev = next(model.parameters()).device
    order = np.argsort(pairs.mask.sum(1), kind="stable")
    for s in range(0, len(pairs), batch):
        rows = order[s : s + batch]
        n = _used_slots(pairs.mask[rows])
        on = torch.as_tensor(pairs.online[rows, :n], device=dev)
        gt = torch.as_tensor(pairs.gt[rows, :n], device=dev)
        m = torch.as_tensor(pairs.mask[rows, :n], device=dev)
        cls = torch.as_tensor(pairs.classes[rows, :n], device=dev)
        yield on, gt, m, model.refine(on, element_mask=m, element_class=cls)


@torch.no_grad()
def validation_metric(model: MapDiffusion, pairs: TrainingPairs, batch: int = 64) -> dict:
    """Mean point distance (m) to the ground truth of the one-step deterministic refinement and of
    the online map itself, over the valid elements of ``pairs``."""
    was_training = model.training
    model.eval()
    err_ref = err_on = count = 0.0
    for on, gt, m, res in _refined_batches(model, pairs, batch):
        err_ref += float((res.refined - gt).norm(dim=-1)[m].sum())
        err_on += float((on - gt).norm(dim=-1)[m].sum())
        count += float(m.sum()) * on.shape[2]
    model.train(was_training)
    count = max(count, 1.0)
    return {"val_l2_m": err_ref / count, "val_online_l2_m": err_on / count}


class _Signals:
    """SIGTERM / SIGINT set a flag the loop reads after each step (then it checkpoints and stops)."""

    def __init__(self) -> None:
        self.received: int | None = None
        self._old: dict = {}

    def __enter__(self) -> _Signals:
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: leave the handlers alone
                pass
        return self

    def _handle(self, signum, frame) -> None:
        self.received = signum

    def __exit__(self, *exc) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, desc="train-refiner", unit="step", dynamic_ncols=True)


def train_refiner(
    config: TrainConfig, out_dir: str | Path, resume: bool = False, progress: bool = True
) -> TrainResult:
    """Train the refiner ``config`` describes; write ``state.pt``, ``metrics.jsonl`` and, when all
    steps are done, ``refiner.safetensors`` (the model with its config and the training config).

    Raises:
        FileExistsError: ``out_dir`` holds a run and ``resume`` is False.
        FileNotFoundError: ``resume`` without a run in ``out_dir``.
        ValueError: the state was written by another config or other data.
    """
    out = Path(out_dir)
    state_path = out / STATE_FILE
    if state_path.exists() and not resume:
        raise FileExistsError(
            f"{out} holds a run ({STATE_FILE}); pass --resume to carry on, or choose another --out"
        )
    if resume and not state_path.exists():
        raise FileNotFoundError(f"--resume: {out} holds no {STATE_FILE} to resume from")
    dist = _init_distributed()
    sched_cfg = config.schedule
    if dist.main:
        out.mkdir(parents=True, exist_ok=True)
    # rank 0 builds the patch cache first; the others then read it
    pairs = build_pairs(config.data, out / "patch_cache", seed=sched_cfg.seed) if dist.main else None
    dist.barrier()
    if pairs is None:
        pairs = build_pairs(config.data, out / "patch_cache", seed=sched_cfg.seed)
    train, val = pairs.split(config.data.val_fraction, sched_cfg.seed)

    torch.manual_seed(sched_cfg.seed)
    model = MapDiffusion(config.model.build()).to(dist.device)
    model.train()
    loss_module: nn.Module = _Loss(model)
    if dist.world > 1:
        from torch.nn.parallel import DistributedDataParallel

        loss_module = DistributedDataParallel(loss_module, find_unused_parameters=True)
    # the end stage and the spread calibrator are fitted after the last step, never by the loop; out
    # of the optimiser, so a state written before the model had one resumes (its optimiser holds
    # the other parameters)
    fitted_after = ("end_stage.", "spread_calibrator.")
    trained = [p for name, p in model.named_parameters() if not name.startswith(fitted_after)]
    opt = torch.optim.AdamW(trained, lr=sched_cfg.lr, weight_decay=sched_cfg.weight_decay)
    from mapdiffusion.bench.map_methods import SPREAD_LR_FACTOR, one_cycle, spread_only

    sched = one_cycle(opt, sched_cfg.lr, sched_cfg.steps)
    # the spread stage (bench.map_methods.fit_spread): the spread alone, the rest frozen, at the end
    spread_steps = sched_cfg.spread_steps if model.trust is not None else 0
    total = sched_cfg.steps + spread_steps
    spread_opt = spread_sched = None
    if spread_steps:
        spread_params = [p for name, p in model.named_parameters() if name.startswith("trust.spread")]
        lr = sched_cfg.lr * SPREAD_LR_FACTOR
        spread_opt = torch.optim.AdamW(spread_params, lr=lr, weight_decay=sched_cfg.weight_decay)
        spread_sched = one_cycle(spread_opt, lr, spread_steps)
    gen = torch.Generator().manual_seed(sched_cfg.seed)
    spe = _steps_per_epoch(len(train), dist, sched_cfg.batch_size)
    position = {"num_train": len(train), "world": dist.world, "batch_size": sched_cfg.batch_size}
    step = 0
    if resume:
        state = torch.load(state_path, map_location="cpu", weights_only=False)
        # filled in with today's defaults, so a state written before a field was added still resumes
        if TrainConfig.from_dict(state["config"], str(state_path)).to_dict() != config.to_dict():
            raise ValueError(f"{state_path} was written by another config; resume with the config it holds")
        if state["position"]["data"] != position:
            raise ValueError(
                f"{state_path} was written on other data or another world size: {state['position']['data']}"
            )
        _load_weights(model, state["model"], state_path)
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        if spread_opt is not None and "spread_optimizer" in state:  # absent: written before the stage
            spread_opt.load_state_dict(state["spread_optimizer"])
            spread_sched.load_state_dict(state["spread_scheduler"])
        _set_rng_state(state["rng"], gen)
        step = state["position"]["step"]
        log.info("resumed %s at step %d of %d", out, step, total)

    def save_state() -> None:
        if dist.main:
            _atomic_save(
                {
                    "model": model.state_dict(),
                    "optimizer": opt.state_dict(),
                    "scheduler": sched.state_dict(),
                    **(
                        {}
                        if spread_opt is None
                        else {
                            "spread_optimizer": spread_opt.state_dict(),
                            "spread_scheduler": spread_sched.state_dict(),
                        }
                    ),
                    "rng": _rng_state(gen),
                    "position": {"step": step, "epoch": step // spe, "batch": step % spe, "data": position},
                    "config": config.to_dict(),
                },
                state_path,
            )
        dist.barrier()

    t_lat = model.codec.latent_dim
    bar = _progress(total, step, progress and dist.main)
    started, metrics = time.perf_counter(), None
    with _Signals() as signals:
        per_rank, epoch, frozen = None, -1, False
        while step < total:
            stage = step >= sched_cfg.steps  # the spread stage
            if stage and not frozen:  # entered it, or resumed inside it
                spread_only(model)
                frozen = True
            if step // spe != epoch:
                epoch = step // spe
                sizes = train.mask.sum(1) if sched_cfg.bucket else None
                per_rank = _rank_batches(len(train), dist, sched_cfg.seed, epoch, sched_cfg.batch_size, sizes)
            idx = _global_batch(per_rank, step % spe)
            n = _used_slots(train.mask[idx])
            flip = (
                torch.rand(len(idx), generator=gen) < 0.5
                if sched_cfg.flip
                else torch.zeros(len(idx), dtype=torch.bool)
            )
            draws = model.draw_loss(
                (len(idx), n, train.online.shape[2], t_lat), gen, sched_cfg.deterministic_fraction
            )
            mine = slice(dist.rank, None, dist.world)
            local = idx[mine]
            sign = torch.ones(len(local), 1, 1, 2)
            sign[flip[mine], ..., 1] = -1.0
            dev = dist.device
            loss = loss_module(
                (torch.as_tensor(train.online[local, :n]) * sign).to(dev),
                (torch.as_tensor(train.gt[local, :n]) * sign).to(dev),
                torch.as_tensor(train.mask[local, :n]).to(dev),
                torch.as_tensor(train.classes[local, :n]).to(dev),
                draws.rows(mine),
            )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), sched_cfg.grad_clip)
            (spread_opt if stage else opt).step()
            (spread_sched if stage else sched).step()
            step += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
            if dist.main and val is not None and (step % sched_cfg.val_every == 0 or step == total):
                metrics = {"step": step, "loss": float(loss.detach()), **validation_metric(model, val)}
                with open(out / METRICS_FILE, "a", encoding="utf-8") as f:
                    f.write(json.dumps(metrics) + "\n")
                log.info("step %d: %s", step, metrics)
            stop = _agree(signals.received, dist)
            if stop is not None or step % sched_cfg.checkpoint_every == 0 or step == total:
                save_state()
            if stop is not None:
                log.warning("stopped by signal %d at step %d; carry on with --resume", stop, step)
                if bar is not None:
                    bar.close()
                return TrainResult(step, stop, None, state_path, metrics)
    if bar is not None:
        bar.close()
    refiner = out / REFINER_FILE
    if dist.main:
        report = {"train_config": config.to_dict(), "data": train.report, "steps": step}
        if model.scene_gate is not None:
            report["scene_gate"] = fit_gate_on_pairs(model, train, val, sched_cfg.seed)
        if model.spread_calibrator is not None:  # last: it reads what every other stage returns
            report["spread_calibrator"] = fit_calibrator_on_pairs(model, train, sched_cfg.seed)
        save_checkpoint(model, refiner, extra=report)
        seconds = time.perf_counter() - started
        (out / "train_report.json").write_text(
            json.dumps({**report, "seconds": seconds, "validation": metrics}, indent=1)
        )
        log.info("wrote %s (%d steps, %.0f s)", refiner, step, seconds)
    dist.barrier()
    return TrainResult(step, None, refiner, state_path, metrics)


def _load_weights(model: MapDiffusion, weights: dict, path: Path) -> None:
    """Load a state's weights; one written before the model had a scene gate, an end stage or a
    spread calibrator lacks their weights, which the loop never trains (they are fitted after the
    last step)."""
    missing, unexpected = model.load_state_dict(weights, strict=False)
    missing = [k for k in missing if not k.startswith(("scene_gate.", "end_stage.", "spread_calibrator."))]
    if missing or unexpected:
        raise ValueError(f"{path} does not fit the model: missing {missing}, unexpected {unexpected}")


@torch.no_grad()
def fit_calibrator_on_pairs(model: MapDiffusion, pairs: TrainingPairs, seed: int, batch: int = 64) -> dict:
    """Fit ``model``'s spread calibrator on what it returns for the training pairs (a data folder's
    simulated maps, or the mapper's own output of a paired-file run: the error it will meet) and
    report the points and the final loss."""
    from mapdiffusion.spread_calibration import fit_spread_calibrator

    start = time.perf_counter()
    was_training = model.training
    model.eval()
    feats, errs = [], []
    for _, gt, m, out in _refined_batches(model, pairs, batch):
        feats.append(out.spread_features[m].flatten(0, 1).cpu())
        errs.append((out.refined - gt).norm(dim=-1)[m].flatten().cpu())
    model.train(was_training)
    with torch.enable_grad():
        loss = fit_spread_calibrator(model.spread_calibrator, torch.cat(feats), torch.cat(errs), seed=seed)
    report = {"points": int(sum(len(e) for e in errs)), "loss": loss, "seconds": time.perf_counter() - start}
    log.info("spread calibrator: %s", report)
    return report


GATE_PATCHES = 650
"""The scene gate is fitted on at most this many training patches (6 maps each), as many as in
``bench-map --quality``; a larger folder gives a random subset, so the fit stays a minute or two."""
END_STAGE_STEPS = 3000
"""Steps of each of the end stage's members (:func:`~mapdiffusion.end_stage.fit_end_stage`'s default)."""


def fit_gate_on_pairs(
    model: MapDiffusion, train: TrainingPairs, val: TrainingPairs | None, seed: int
) -> dict:
    """Fit ``model``'s end stage and then its scene gate on simulated maps of the training scenes'
    patches (the gate on whether the fitted stage mends each map, or without a stage on whether it
    is truncated: :func:`~mapdiffusion.bench.map_methods.fit_gate`) and report it: whether it was
    fitted (and why not), its maps, the share the stage mends, the ends the end stage was fitted
    on, its open rates on the validation scenes' truncated and untruncated maps, and the validation
    metric with the gate and the end stage (``val_l2_m``)."""
    from mapdiffusion.bench.map_methods import fit_sets, gate_training_set, stage_gain_labels
    from mapdiffusion.end_stage import fit_end_stage
    from mapdiffusion.scene_gate import fit_scene_gate

    if train.patches is None:
        why = "paired files: which maps are truncated is not known, so the gate stays open"
        log.info("scene gate not fitted (%s)", why)
        return {"fitted": False, "why": why}
    start = time.perf_counter()
    ends = model.end_stage is not None
    sets = fit_sets(at_most(train.patches, GATE_PATCHES, seed), seed=seed, ends=ends)
    truncated, report = sets.truncated, {}
    labels = truncated
    if ends and len(sets.end_moves):  # the end stage first, on the same maps' ends; the gate
        fit_end_stage(model.end_stage, sets.end_features, sets.end_moves, END_STAGE_STEPS, seed=seed)
        report["end_stage_ends"] = len(sets.end_moves)
        labels = stage_gain_labels(model.end_stage, sets)  # then opens where it mends the map
    if bool(labels.all()) or not bool(labels.any()):
        why = f"its {len(labels)} training maps hold one class only"
        log.info("scene gate not fitted (%s)", why)
        return {"fitted": False, "why": why, **report}
    fit_scene_gate(model.scene_gate, sets.gate_features, labels, seed=seed)
    report.update(fitted=True, maps=len(truncated), truncated_share=float(truncated.float().mean()))
    if labels is not truncated:
        report["mended_share"] = float(labels.float().mean())
    if val is not None:  # a folder's held-out scenes: their patches, and the metric with the gate
        vf, vt = gate_training_set(at_most(val.patches, GATE_PATCHES, seed + 1), seed=seed + 1)
        opened = model.scene_gate.probability_of(vf) > model.scene_gate.threshold
        for name, rows in (("val_open_truncated", vt), ("val_open_untruncated", ~vt)):
            report[name] = float(opened[rows].float().mean()) if bool(rows.any()) else None
        report["val_l2_m"] = validation_metric(model, val)["val_l2_m"]
    report["seconds"] = time.perf_counter() - start
    log.info("scene gate: %s", report)
    return report


def _agree(received: int | None, dist: _Dist) -> int | None:
    """The signal any rank received (every rank must stop at the same step)."""
    if dist.world == 1:
        return received
    flag = torch.tensor([received or 0], dtype=torch.long, device=dist.device)
    torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
    return int(flag) or None
