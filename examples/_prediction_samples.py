"""Agent-centred prediction samples shared by the adapter examples (not part of the library).

Each sample is a dict: the ground-truth map patch around an agent's pose (``points (N, P, 2)`` m,
``classes (N,)``), the agent's ``history (HIST + 1, 2)`` and ``future (FUT, 2)`` in the patch frame
with ``future_mask``, and the pose (``origin``, ``heading``) in that frame. Real samples come from
the benchmark split of a data root laid out like ``../shared/data``; synthetic ones from
:mod:`mapdiffusion.synthetic` with the agent driving along a lane centerline.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

HIST, FUT, STEP, DT = 10, 15, 2, 0.2  # 2 s history, 3 s future, every 2nd 10 Hz step (s)
NUM_POINTS = 11  # points per map element
DATA = Path(os.environ.get("MAPDIFFUSION_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


def real_samples(root: Path, split: str, poses_per_scene: int, seed: int) -> list[dict]:
    """Poses on moving tracks with a full history (:mod:`mapdiffusion.data.prediction`)."""
    from mapdiffusion.data import PatchConfig, PoseSampler, discover_scenes, split_scenes
    from mapdiffusion.data.prediction import PredictionConfig, scene_samples

    config = PredictionConfig(
        history_steps=HIST,
        future_steps=FUT,
        step=STEP,
        min_future=5,
        patch=PatchConfig(num_points=NUM_POINTS),
        sampler=PoseSampler(stride=5, min_speed=2.0, seed=seed),
        max_per_scene=poses_per_scene,
    )
    out = []
    for ref in split_scenes(discover_scenes(root), split, strict=False, womd=False):
        s = scene_samples(ref.load(), config, seed=seed)
        for i in range(0 if s is None else len(s)):
            keep = s.gt_mask[i]
            out.append(
                dict(
                    points=s.gt[i, keep],
                    classes=s.classes[i, keep],
                    history=s.history[i],
                    future=s.future[i],
                    future_mask=s.future_mask[i],
                    origin=np.zeros(2),
                    heading=0.0,
                )
            )
    return out


def synthetic_samples(num: int, seed: int) -> list[dict]:
    """Synthetic roads; the agent drives along a random lane centerline at 4-12 m/s."""
    from mapdiffusion.synthetic import CENTERLINE, synthetic_batch

    batch = synthetic_batch(num, NUM_POINTS, seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(num):
        lanes = np.flatnonzero(batch.element_mask[i] & (batch.classes[i] == CENTERLINE))
        if lanes.size == 0:
            continue
        lane = batch.points[i, rng.choice(lanes)].astype(np.float64)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(lane, axis=0), axis=-1))])
        s_now, speed = rng.uniform(0.3, 0.6) * arc[-1], rng.uniform(4.0, 12.0)

        def at(s, arc=arc, lane=lane):
            return np.stack([np.interp(s, arc, lane[:, 0]), np.interp(s, arc, lane[:, 1])], -1)

        s_hist = s_now + speed * DT * np.arange(-HIST, 1)
        s_fut = s_now + speed * DT * np.arange(1, FUT + 1)
        tangent = at(s_now + 0.5) - at(s_now - 0.5)
        n = int(batch.element_mask[i].sum())
        out.append(
            dict(
                points=batch.points[i, :n],
                classes=batch.classes[i, :n],
                history=at(np.maximum(s_hist, 0.0)),
                future=at(s_fut),
                future_mask=s_fut <= arc[-1],
                origin=at(s_now),
                heading=float(np.arctan2(tangent[1], tangent[0])),
            )
        )
    return out


def load_samples(root: Path, seed: int) -> tuple[list[dict], list[dict], str]:
    """Train and test samples from ``root``, or synthetic ones when it holds no usable scene."""
    try:
        train, test = real_samples(root, "train", 80, seed), real_samples(root, "test", 40, seed + 1)
        if not train or not test:
            raise FileNotFoundError(f"no usable scenes under {root}")
        return train, test, f"real tracks and maps from {root}"
    except (FileNotFoundError, ImportError, ValueError) as error:
        return synthetic_samples(512, seed), synthetic_samples(128, seed + 1), f"synthetic roads ({error})"


def parse_args(description: str, batch: int) -> argparse.Namespace:
    """The command line both adapter examples take."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--batch", type=int, default=batch)
    parser.add_argument(
        "--diffusion-weight",
        type=float,
        default=100.0,
        help="weight of the diffusion loss (latent units are small) against the host loss",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--data", type=Path, default=DATA, help="data root ($MAPDIFFUSION_DATA or ../shared/data)"
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads; these tensors are small, and one thread does not fight over shared cores",
    )
    return parser.parse_args()
