"""Training pairs for a refiner: online maps matched to their ground truth, with a validation split.

Two sources, as :class:`~mapdiffusion.training.config.DataSpec` says:

* **(a) a data folder** of any layout the readers know: the ground truth is cut into ego-centred
  patches and the error simulator draws ``draws`` online maps of each; the validation split holds
  out whole scenes.
* **(b) paired files**: a MapTR / StreamMapNet result file and its ground truth. Per sample,
  elements are matched by Hungarian matching on Chamfer distance within each class, every element
  resampled to ``num_points`` and each target oriented like its online element. Unmatched online
  elements (false positives) and missed ground-truth elements are counted, not trained on. The
  validation split holds out whole samples.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mapdiffusion.geometry import resample_polyline
from mapdiffusion.training.config import DataSpec

log = logging.getLogger(__name__)


@dataclass
class TrainingPairs:
    """Online maps and their targets, padded to one N.

    Shapes:
        online, gt ``(S, N, P, 2)`` float32 (m); mask ``(S, N)`` bool (valid in both);
        classes ``(S, N)`` int64; groups ``(S,)`` str, the scene or sample each row comes from.

    ``patches``: the ground-truth patches of a data folder's rows (its ``PatchSet``, the scenes of
    ``groups`` only), from which the scene gate draws maps of known truncation; None for paired files.
    """

    online: np.ndarray
    gt: np.ndarray
    mask: np.ndarray
    classes: np.ndarray
    groups: np.ndarray
    report: dict
    patches: object | None = None

    def __len__(self) -> int:
        return len(self.online)

    def subset(self, index: np.ndarray) -> TrainingPairs:
        patches = self.patches
        if patches is not None:  # the patches of the scenes the rows keep
            patches = patches.subset(np.flatnonzero(np.isin(patches.scenes.astype(str), self.groups[index])))
        return TrainingPairs(
            self.online[index],
            self.gt[index],
            self.mask[index],
            self.classes[index],
            self.groups[index],
            self.report,
            patches,
        )

    def split(self, val_fraction: float, seed: int) -> tuple[TrainingPairs, TrainingPairs | None]:
        """``(train, validation)``: ``val_fraction`` of the groups (at least one when there are
        two or more and the fraction is positive) held out whole; None when none is."""
        names = np.unique(self.groups)
        k = int(np.ceil(val_fraction * len(names))) if val_fraction > 0 and len(names) > 1 else 0
        k = min(k, len(names) - 1)
        if k == 0:
            return self, None
        held = np.random.default_rng(seed).permutation(names)[:k]
        val = np.isin(self.groups, held)
        return self.subset(np.flatnonzero(~val)), self.subset(np.flatnonzero(val))


def at_most(patches, count: int, seed: int):
    """``patches`` (a ``PatchSet``), or a seeded random ``count`` of them in their order."""
    if len(patches) <= count:
        return patches
    return patches.subset(np.sort(np.random.default_rng(seed).permutation(len(patches))[:count]))


def pairs_from_folder(spec: DataSpec, cache_dir: str | Path, seed: int = 0) -> TrainingPairs:
    """(a): patches of every scene under ``spec.root`` and ``spec.draws`` simulated online maps each.

    Raises:
        ValueError: the folder holds no scene the readers know, or no patch.
    """
    from mapdiffusion.bench.map_data import build_patch_set, training_draws
    from mapdiffusion.data import discover_scenes

    refs = discover_scenes(spec.root)
    if not refs:
        raise ValueError(f"data.root {spec.root!r} holds no scene of a layout the readers know")
    patches = build_patch_set(refs, cache_dir, max_patches_per_scene=spec.max_patches_per_scene, seed=seed)
    available = len(patches)
    if spec.max_patches is not None:
        patches = at_most(patches, spec.max_patches, seed)
    online, joint = training_draws(patches, spec.draws, seed=seed, clean_fraction=spec.clean_fraction)
    reps = spec.draws
    report = {"source": "folder", "scenes": len(refs), "patches": len(patches), "draws": reps}
    report["patches_available"] = available
    log.info("data: %d scenes, %d of %d patches, %d draws each", len(refs), len(patches), available, reps)
    return TrainingPairs(
        online=online,
        gt=np.tile(patches.gt, (reps, 1, 1, 1)),
        mask=joint,
        classes=np.tile(patches.classes, (reps, 1)),
        groups=np.tile(patches.scenes.astype(str), reps),
        report=report,
        patches=patches,
    )


def pairs_from_files(spec: DataSpec) -> TrainingPairs:
    """(b): an online result file matched, sample by sample, to its ground truth.

    Raises:
        ResultFileError: a file that does not fit its layout.
        ValueError: no sample of the result file is in the ground truth, or nothing matched.
    """
    from mapdiffusion.data.result_files import read_ground_truth, read_result_file
    from mapdiffusion.evaluation.matching import align_target, match_elements

    result = read_result_file(spec.online, spec.layout)
    truth = read_ground_truth(spec.ground_truth, result.layout)
    tokens = [t for t in result.samples if t in truth]
    if not tokens:
        raise ValueError(
            f"data.ground_truth {spec.ground_truth!r} holds none of the {len(result.samples)} sample tokens "
            f"of data.online {spec.online!r}"
        )
    p = spec.num_points
    rows = []
    counts = {"matched": 0, "false_positives": 0, "missed": 0}
    for token in tokens:
        on, gt = result.samples[token], truth[token]
        m = match_elements(on.points, on.classes, gt.points, gt.classes, max_distance=spec.max_match_m)
        keep = np.flatnonzero(m.online_to_gt >= 0)
        counts["matched"] += len(keep)
        counts["false_positives"] += m.num_false_positives
        counts["missed"] += m.num_missed
        if len(keep):
            online = np.stack([resample_polyline(on.points[i], p) for i in keep])
            target = np.stack([align_target(o, gt.points[m.online_to_gt[i]]) for o, i in zip(online, keep)])
            rows.append((token, online, target, on.classes[keep]))
    if not rows:
        raise ValueError(
            f"no online element of {spec.online!r} matched the ground truth within {spec.max_match_m} m"
        )
    n = max(len(r[1]) for r in rows)
    s = len(rows)
    online = np.zeros((s, n, p, 2), np.float32)
    gt = np.zeros((s, n, p, 2), np.float32)
    mask = np.zeros((s, n), bool)
    classes = np.zeros((s, n), np.int64)
    for k, (_, o, g, c) in enumerate(rows):
        online[k, : len(o)], gt[k, : len(o)], mask[k, : len(o)], classes[k, : len(o)] = o, g, True, c
    report = {"source": "files", "layout": result.layout.value, "samples": len(tokens), **counts}
    report["samples_without_ground_truth"] = len(result.samples) - len(tokens)
    log.info(
        "data: %d samples, %d elements matched, %d false positives and %d missed left out",
        len(tokens),
        counts["matched"],
        counts["false_positives"],
        counts["missed"],
    )
    return TrainingPairs(online, gt, mask, classes, np.asarray([r[0] for r in rows]), report)


def build_pairs(spec: DataSpec, cache_dir: str | Path, seed: int = 0) -> TrainingPairs:
    """The training pairs ``spec`` names (a data folder or paired files)."""
    return pairs_from_folder(spec, cache_dir, seed) if spec.root is not None else pairs_from_files(spec)
