"""Tests of the bird's-eye plots."""

from __future__ import annotations

import numpy as np
import pytest

from mapdiffusion.evaluation import OnlineErrorConfig, plot_patches, simulate_online_map

pytest.importorskip("matplotlib")


def test_plot_patches_writes_a_png(lane_patches, tmp_path):
    gt, mask, labels = lane_patches
    gt, mask, labels = gt[:5], mask[:5], labels[:5]
    cfg = OnlineErrorConfig(false_positive_rate=1.0)
    online, online_mask, _ = simulate_online_map(gt, mask, cfg, 0)  # N + 2 slots
    refined = online.copy()
    refined[:, : gt.shape[1]] = 0.5 * (online[:, : gt.shape[1]] + gt)
    path = tmp_path / "patches.png"
    fig = plot_patches(
        gt,
        online,
        refined,
        gt_mask=mask,
        online_mask=online_mask,
        refined_mask=online_mask,
        labels=labels,
        class_names=["divider", "ped_crossing", "boundary"],
        titles=[f"patch {i}" for i in range(5)],
        ncols=3,
        path=path,
    )
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    visible = [ax for ax in fig.axes if ax.axison]
    assert len(visible) == 5
    # One line per valid element and source, plus the ego marker.
    expected = mask[0].sum() + 2 * online_mask[0].sum() + 1
    assert len(visible[0].lines) == expected


def test_plot_patches_accepts_one_patch_and_checks_shapes(lane_patches, tmp_path):
    gt, mask, _ = lane_patches
    fig = plot_patches(gt[0], gt[0] + 0.3, gt_mask=mask[0], online_mask=mask[0])
    assert len([ax for ax in fig.axes if ax.axison]) == 1
    with pytest.raises(ValueError, match="online"):
        plot_patches(gt[:2], gt[:3])
    with pytest.raises(ValueError, match="labels"):
        plot_patches(gt[:2], gt[:2], labels=np.zeros((2, 3), int))
