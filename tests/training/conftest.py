"""Fixtures of the training workflow: small StreamMapNet / MapTR result files and their ground truth."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mapdiffusion.data.layouts import LAYOUT_LABELS, Layout
from mapdiffusion.data.schema import ElementClass
from mapdiffusion.evaluation.online_errors import OnlineErrorConfig, simulate_online_map
from mapdiffusion.synthetic import synthetic_batch

SYNTHETIC_CLASSES = {0: ElementClass.DIVIDER, 1: ElementClass.BOUNDARY, 2: ElementClass.PED_CROSSING}
"""Synthetic class ids (see :class:`mapdiffusion.synthetic.SyntheticBatch`) that the layouts label."""


def write_pair(
    folder: Path, num_samples: int = 8, layout: str = "streammapnet", seed: int = 0
) -> tuple[Path, Path]:
    """An online result file (simulated errors, scores) and its ground truth, in one layout.

    Returns ``(online path, ground-truth path)``; the online elements come in reverse order of the
    ground truth's, so matching has work to do.
    """
    batch = synthetic_batch(num_samples, seed=seed)
    rng = np.random.default_rng(seed)
    labels = LAYOUT_LABELS[Layout(layout)]
    online_results, gt_results = {}, {}
    for b in range(num_samples):
        keep = [
            i for i in np.flatnonzero(batch.element_mask[b]) if int(batch.classes[b, i]) in SYNTHETIC_CLASSES
        ]
        gt = batch.points[b, keep]
        cls = [int(labels[SYNTHETIC_CLASSES[int(batch.classes[b, i])]]) for i in keep]
        online, seen, _ = simulate_online_map(
            gt,
            np.ones(len(keep), bool),
            OnlineErrorConfig(severity=1.0, false_positive_rate=0.0),
            rng=int(rng.integers(2**31)),
        )
        seen = seen[: len(keep)]
        online = online[: len(keep)][seen][
            ::-1
        ]  # a dropped element is one the ground truth has and the online map missed
        on_cls = [c for c, s in zip(cls, seen) if s][::-1]
        token = f"sample_{b:03d}"
        scores = rng.uniform(0.3, 1.0, len(online)).round(4).tolist()
        if layout == "streammapnet":
            online_results[token] = {"vectors": online.tolist(), "scores": scores, "labels": on_cls}
            gt_results[token] = {"vectors": gt.tolist(), "labels": cls}
        else:
            online_results[token] = [
                {"pts": v.tolist(), "pts_num": len(v), "cls_name": "x", "type": c, "confidence_level": s}
                for v, c, s in zip(online, on_cls, scores)
            ]
            gt_results[token] = [{"pts": v.tolist(), "pts_num": len(v), "type": c} for v, c in zip(gt, cls)]
    on_path, gt_path = folder / f"online_{layout}.json", folder / f"gt_{layout}.json"
    on_path.write_text(json.dumps({"meta": {"use_camera": True}, "results": online_results}))
    gt_path.write_text(json.dumps({"results": gt_results}))
    return on_path, gt_path


@pytest.fixture
def stream_pair(tmp_path) -> tuple[Path, Path]:
    return write_pair(tmp_path)
