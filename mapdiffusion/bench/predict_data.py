"""Data of the prediction benchmark: samples with simulated online maps, and each host's inputs.

:func:`build_prediction_set` reads the agent-centred samples of a split
(:mod:`mapdiffusion.data.prediction`, cached on disk) and simulates one online map per sample
(severity 1, seeded, no false positives so that every online element has a ground-truth slot;
dropped elements are absent from the online map). The host inputs are built for a batch of
samples and one map source, ``"gt"`` or ``"online"``:

* QCNet: a ``Batch`` of map graphs (:func:`~mapdiffusion.models.map_to_heterodata`) built once
  per sample and map source; the online graph carries the ground truth of the same elements
  under the adapter's ``gt_`` keys;
* VectorNet: flat vector rows ``[x_s, y_s, x_e, y_e, class one-hot (4), polyline id]`` of the map
  and ``[x_s, y_s, x_e, y_e, step / H, agent id]`` of the history.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from einops import rearrange, repeat

from mapdiffusion.data.cache import file_digest
from mapdiffusion.data.discover import SceneRef
from mapdiffusion.data.prediction import PredictionConfig, PredictionSamples, prediction_samples
from mapdiffusion.data.schema import ElementClass
from mapdiffusion.evaluation.online_errors import OnlineErrorConfig, simulate_online_map

log = logging.getLogger(__name__)

NUM_CLASSES = len(ElementClass)
MAP_SOURCES = ("none", "gt", "online")
"""Map sources a host can be fed: no map (every element slot masked), the ground truth, the online map."""


@dataclass
class PredictionSet:
    """Samples, their online maps (``online``/``online_mask`` on the ground truth's N slots) and
    lazily built QCNet graphs per map source."""

    samples: PredictionSamples
    online: np.ndarray
    online_mask: np.ndarray
    graphs: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.samples)

    def points(self, source: str) -> tuple[np.ndarray, np.ndarray]:
        """``(points (S, N, P, 2), mask (S, N))`` of one map source (``"none"``: nothing valid)."""
        if source == "none":
            return self.samples.gt, np.zeros_like(self.samples.gt_mask)
        if source == "gt":
            return self.samples.gt, self.samples.gt_mask
        if source == "online":
            return self.online, self.online_mask
        raise ValueError(f"source must be one of {MAP_SOURCES}, got {source!r}")


def mirrored(pset: PredictionSet) -> PredictionSet:
    """The set mirrored left-right in the agent frame: every y and every heading negated (maps,
    history, future), so a left turn becomes a right turn on a mirrored map."""
    flip = np.array([1.0, -1.0], np.float32)
    s = pset.samples
    samples = PredictionSamples(
        **{
            **{k: getattr(s, k) for k in PredictionSamples.__dataclass_fields__},
            "gt": s.gt * flip,
            "history": s.history * flip,
            "history_heading": -s.history_heading,
            "future": s.future * flip,
            "future_heading": -s.future_heading,
        }
    )
    return PredictionSet(samples, pset.online * flip, pset.online_mask)


def _cache_key(refs: list[SceneRef], config: PredictionConfig, seed: int) -> str:
    files = [file_digest(Path(p)) for r in refs for p in r.files]  # bytes: a copy keeps its entry
    payload = {
        "version": 2,
        "refs": [r.name for r in refs],
        "files": files,
        "config": repr(config),
        "seed": seed,
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:24]


def _load_or_build(path: Path | None, build, fields: tuple[str, ...]) -> dict:
    """The arrays saved at ``path`` (``.npz``, no pickle), or ``build()``'s, saved there first."""
    if path is not None and path.exists():
        with np.load(path) as z:
            return {k: z[k] for k in fields}
    arrays = build()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, **arrays)
        tmp.replace(path)
    return arrays


def cached_samples(
    refs: list[SceneRef], config: PredictionConfig, cache_dir: Path | None, seed: int = 0
) -> PredictionSamples:
    """:func:`~mapdiffusion.data.prediction.prediction_samples`, cached as one ``.npz`` (no pickle)."""
    path = None if cache_dir is None else Path(cache_dir) / f"prediction-{_cache_key(refs, config, seed)}.npz"
    hit = path is not None and path.exists()
    fields = tuple(PredictionSamples.__dataclass_fields__)
    samples = PredictionSamples(
        **_load_or_build(path, lambda: asdict(prediction_samples(refs, config, seed)), fields)
    )
    if hit:
        log.info("  %d samples from the cache (%s)", len(samples), path.name)
    return samples


def online_maps(gt: np.ndarray, gt_mask: np.ndarray, seed: int, severity: float = 1.0) -> dict:
    """One simulated online map per sample, on the ground truth's ``N`` slots: ``{"online",
    "online_mask"}`` (seeded by ``seed + 1``; no false positives, so every online element has a
    ground-truth slot, and dropped elements are masked)."""
    online, mask, _ = simulate_online_map(
        gt, gt_mask, OnlineErrorConfig(severity=severity, false_positive_rate=0.0), rng=seed + 1
    )
    n = gt.shape[1]
    return {"online": online[:, :n].astype(np.float32), "online_mask": gt_mask & mask[:, :n]}


def build_prediction_set(
    refs: list[SceneRef],
    config: PredictionConfig,
    cache_dir: Path | None,
    seed: int = 0,
    severity: float = 1.0,
) -> PredictionSet:
    """Samples of ``refs`` with one simulated online map each (seeded); both cached on disk."""
    samples = cached_samples(refs, config, cache_dir, seed)
    path = None
    if cache_dir is not None:
        key = f"{_cache_key(refs, config, seed)}-{severity:g}"
        path = Path(cache_dir) / f"online-{key}.npz"
    arrays = _load_or_build(
        path, lambda: online_maps(samples.gt, samples.gt_mask, seed, severity), ("online", "online_mask")
    )
    return PredictionSet(samples, arrays["online"], arrays["online_mask"])


# ---------------------------------------------------------------------- QCNet
def qcnet_graph(pset: PredictionSet, i: int, source: str):
    """The QCNet map graph of sample ``i`` (cached on the set); online graphs carry the gt_ keys."""
    from mapdiffusion.adapters.qcnet import with_ground_truth
    from mapdiffusion.models import map_to_heterodata

    key = (source, i)
    if key not in pset.graphs:
        points, mask = pset.points(source)
        keep = np.flatnonzero(mask[i])
        classes = [int(c) for c in pset.samples.classes[i, keep]]
        graph = map_to_heterodata(list(points[i, keep]), classes)
        if source == "online":
            graph = with_ground_truth(graph, map_to_heterodata(list(pset.samples.gt[i, keep]), classes))
        pset.graphs[key] = graph
    return pset.graphs[key]


def qcnet_inputs(pset: PredictionSet, idx: np.ndarray, source: str) -> dict:
    """Keyword inputs of :class:`~mapdiffusion.models.qcnet_predictor.QCNetPredictor`."""
    from torch_geometric.data import Batch

    s = pset.samples
    return dict(
        map_data=Batch.from_data_list([qcnet_graph(pset, int(i), source) for i in idx]),
        history=torch.as_tensor(s.history[idx]),
        history_heading=torch.as_tensor(s.history_heading[idx]),
        history_mask=torch.as_tensor(s.history_mask[idx]),
    )


# ---------------------------------------------------------------------- VectorNet
def map_vectors(points: torch.Tensor, mask: torch.Tensor, classes: torch.Tensor):
    """Flat map rows of the valid elements, their polyline index and the scene of every polyline.

    Shapes:
        points ``(B, N, P, 2)`` m, mask / classes ``(B, N)``. Returns rows ``(L·(P-1), 9)``,
        index ``(L·(P-1),)`` and batch ``(L,)`` for the ``L`` valid elements.
    """
    b_idx, n_idx = mask.nonzero(as_tuple=True)
    pts = points[b_idx, n_idx]
    v = pts.shape[1] - 1
    onehot = F.one_hot(classes[b_idx, n_idx].long(), NUM_CLASSES).to(points.dtype)
    rows = torch.cat(
        [
            pts[:, :-1],
            pts[:, 1:],
            repeat(onehot, "l a -> l v a", v=v),
            repeat(n_idx.to(points.dtype), "l -> l v 1", v=v),
        ],
        dim=-1,
    )
    index = torch.arange(len(b_idx)).repeat_interleave(v)
    return rearrange(rows, "l v d -> (l v) d"), index, b_idx


def vectornet_inputs(pset: PredictionSet, idx: np.ndarray, source: str) -> tuple[dict, torch.Tensor]:
    """Keyword inputs of :class:`~mapdiffusion.models.VectorNetPredictor` and the GT map rows.

    The ground-truth rows are the same elements (the source's valid ones) from the ground truth;
    the diffusion loss of the VectorNet adapter regresses them.
    """
    s = pset.samples
    points, mask = pset.points(source)
    mask_t = torch.as_tensor(mask[idx])
    classes = torch.as_tensor(s.classes[idx])
    rows, index, batch = map_vectors(torch.as_tensor(points[idx]), mask_t, classes)
    gt_rows, _, _ = map_vectors(torch.as_tensor(s.gt[idx]), mask_t, classes)
    b = len(idx)
    inputs = dict(
        map_vectors=rows,
        map_polyline_index=index,
        map_polyline_batch=batch,
        **history_inputs(torch.as_tensor(s.history[idx])),
        origin=torch.zeros(b, 2),
        heading=torch.zeros(b),
    )
    return inputs, gt_rows


def history_inputs(history: torch.Tensor) -> dict:
    """The agent keywords of a VectorNetPredictor call: one history polyline per scene, the target.

    Rows are ``[x_s, y_s, x_e, y_e, step / H, agent id]`` for the ``H`` segments of each history.

    Shapes:
        history ``(B, H + 1, 2)`` m. Returns agent_vectors ``(B·H, 6)``, agent_polyline_index
        ``(B·H,)``, agent_polyline_batch and target_polyline ``(B,)``.
    """
    b, k = history.shape[0], history.shape[1] - 1
    step = repeat(torch.arange(1, k + 1, dtype=history.dtype) / k, "k -> b k 1", b=b)
    ids = repeat(torch.arange(b, dtype=history.dtype), "b -> b k 1", k=k)
    rows = torch.cat([history[:, :-1], history[:, 1:], step, ids], -1)
    return dict(
        agent_vectors=rearrange(rows, "b k d -> (b k) d"),
        agent_polyline_index=torch.arange(b).repeat_interleave(k),
        agent_polyline_batch=torch.arange(b),
        target_polyline=torch.arange(b),
    )
