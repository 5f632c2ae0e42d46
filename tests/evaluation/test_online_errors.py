"""Tests of the online-mapper error simulator."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mapdiffusion.data.schema import ElementClass
from mapdiffusion.evaluation import (
    DEFAULT_CROP,
    ErrorComponent,
    OnlineErrorConfig,
    is_closed,
    per_point_l2,
    resolve_components,
    simulate_online_map,
)

BIG_CROP = ((-1e4, 1e4), (-1e4, 1e4))  # nothing is clipped: isolates the error components


def _joint_l2(gt, mask, noisy, noisy_mask):
    n = gt.shape[-3]
    joint = mask & noisy_mask[..., :n]
    values = per_point_l2(noisy[..., :n, :, :], gt, joint)
    return np.nanmean(values)


def _only(component: ErrorComponent, base: OnlineErrorConfig) -> OnlineErrorConfig:
    """``base`` with every component's magnitude except ``component``'s set to zero."""
    zero = {
        ErrorComponent.OFFSET: {"offset_std": (0.0, 0.0)},
        ErrorComponent.ROTATION: {"rotation_std_deg": (0.0, 0.0)},
        ErrorComponent.BENDING: {"bending_rms": (0.0, 0.0)},
        ErrorComponent.JITTER: {"jitter_std": (0.0, 0.0)},
        ErrorComponent.TRUNCATION: {"truncation_max_fraction": 0.0},
        ErrorComponent.DROPOUT: {"dropout_prob": 0.0},
        ErrorComponent.FALSE_POSITIVE: {"false_positive_rate": 0.0},
    }
    changes = {}
    for other, fields in zero.items():
        if other is not component:
            changes.update(fields)
    return dataclasses.replace(base, **changes)


# A config in which every component, false positives and dropout included, does something.
LOUD = OnlineErrorConfig(dropout_prob=0.3, false_positive_rate=2.0, max_false_positives=3)


def test_severity_zero_is_the_exact_identity(lane_patches):
    gt, mask, _ = lane_patches
    gt = gt.copy()
    gt[~mask] = np.nan  # padding may hold anything
    cfg = dataclasses.replace(LOUD, severity=0.0)
    noisy, noisy_mask, info = simulate_online_map(gt, mask, cfg, 0)
    np.testing.assert_array_equal(noisy, gt)  # NaN == NaN for assert_array_equal
    np.testing.assert_array_equal(noisy_mask, mask)
    assert not info.dropped.any() and not info.is_false_positive.any()


def test_error_grows_with_severity(lane_patches):
    gt, mask, _ = lane_patches
    errors = [
        _joint_l2(gt, mask, *simulate_online_map(gt, mask, OnlineErrorConfig(severity=s), 1)[:2])
        for s in (0.25, 0.5, 1.0, 2.0)
    ]
    assert all(a < b for a, b in zip(errors, errors[1:], strict=False)), errors
    assert errors[2] == pytest.approx(2 * errors[1], rel=0.25)  # magnitudes scale with severity


def test_error_grows_with_range_from_the_ego(short_segments):
    gt, mask = short_segments
    noisy, noisy_mask, _ = simulate_online_map(gt, mask, None, 5, crop=BIG_CROP)
    l2 = per_point_l2(noisy, gt, mask & noisy_mask)
    element_range = np.linalg.norm(gt.mean(axis=-2), axis=-1)
    near = np.nanmean(l2[element_range < 10])
    far = np.nanmean(l2[element_range > 20])
    assert far > 1.5 * near, (near, far)


def test_same_seed_same_map_different_seed_different_map(lane_patches):
    gt, mask, _ = lane_patches
    a = simulate_online_map(gt, mask, LOUD, 11)
    b = simulate_online_map(gt, mask, LOUD, np.random.default_rng(11))
    c = simulate_online_map(gt, mask, LOUD, 12)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2].source_index, b[2].source_index)
    assert not np.allclose(a[0], c[0])


def test_a_batch_draws_patch_by_patch(lane_patches):
    gt, mask, _ = lane_patches
    batch, batch_mask, _ = simulate_online_map(gt[:3], mask[:3], LOUD, 4)
    rng = np.random.default_rng(4)
    for b in range(3):
        single, single_mask, _ = simulate_online_map(gt[b], mask[b], LOUD, rng)
        np.testing.assert_array_equal(batch[b], single)
        np.testing.assert_array_equal(batch_mask[b], single_mask)


@pytest.mark.parametrize("component", list(ErrorComponent))
def test_each_component_alone_changes_the_map(lane_patches, component):
    gt, mask, _ = lane_patches
    noisy, noisy_mask, info = simulate_online_map(gt, mask, LOUD, 2, component=component)
    assert info.components == (component,)
    n = gt.shape[1]
    if component is ErrorComponent.DROPOUT:
        assert info.dropped.any()
        survived = noisy_mask[:, :n]
        np.testing.assert_array_equal(noisy[:, :n][survived], gt[survived])
    elif component is ErrorComponent.FALSE_POSITIVE:
        assert noisy_mask[:, n:].any() and info.is_false_positive[:, n:].any()
        np.testing.assert_array_equal(noisy[:, :n][mask], gt[mask])
    else:
        assert _joint_l2(gt, mask, noisy, noisy_mask) > 0.05


@pytest.mark.parametrize("component", list(ErrorComponent))
def test_a_single_component_leaves_the_others_off(lane_patches, component):
    """``component=c`` with every magnitude set equals ``"all"`` with only ``c``'s magnitude set."""
    gt, mask, _ = lane_patches
    alone = simulate_online_map(gt[:8], mask[:8], LOUD, 9, component=component)
    reference = simulate_online_map(gt[:8], mask[:8], _only(component, LOUD), 9, component="all")
    np.testing.assert_array_equal(alone[1], reference[1])
    np.testing.assert_allclose(alone[0], reference[0], atol=1e-9)


def test_offset_is_a_translation_and_rotation_is_rigid(lane_patches):
    gt, mask, _ = lane_patches
    shifted, _, _ = simulate_online_map(gt, mask, None, 3, component="offset", crop=BIG_CROP)
    delta = (shifted - gt)[mask]  # (M, P, 2)
    np.testing.assert_allclose(delta, np.broadcast_to(delta[:, :1], delta.shape), atol=1e-9)
    assert np.abs(delta).max() > 0.1

    turned, _, _ = simulate_online_map(gt, mask, None, 3, component="rotation", crop=BIG_CROP)
    for a, b in zip(gt[mask], turned[mask], strict=True):
        pair = np.linalg.norm(a[:, None] - a[None], axis=-1)
        np.testing.assert_allclose(np.linalg.norm(b[:, None] - b[None], axis=-1), pair, atol=1e-9)
    assert np.abs(turned - gt)[mask].max() > 0.05


def test_truncation_moves_points_along_the_element(lane_patches):
    gt, mask, _ = lane_patches
    noisy, _, _ = simulate_online_map(gt, mask, None, 8, component="truncation", crop=BIG_CROP)
    # Straight dividers stay on their own line: the cross-track distance of every point is ~0.
    straight = []
    for a, b in zip(gt[mask], noisy[mask], strict=True):
        if is_closed(a):  # rings have no ends: untouched
            np.testing.assert_array_equal(a, b)
            continue
        direction = (a[-1] - a[0]) / np.linalg.norm(a[-1] - a[0])
        offsets = (a - a[0]) @ np.array([-direction[1], direction[0]])
        if np.abs(offsets).max() < 1e-6:  # this ground-truth element is straight
            straight.append(np.abs((b - a[0]) @ np.array([-direction[1], direction[0]])).max())
            assert not np.allclose(a, b)
    assert straight and max(straight) < 1e-6


def test_elements_keep_their_index_and_false_positives_come_last(lane_patches):
    gt, mask, _ = lane_patches
    cfg = dataclasses.replace(LOUD, severity=0.2, dropout_prob=0.0)
    noisy, noisy_mask, info = simulate_online_map(gt, mask, cfg, 6)
    n = gt.shape[1]
    assert noisy.shape == (gt.shape[0], n + 3) + gt.shape[2:]
    for b in range(len(gt)):
        for i in np.flatnonzero(mask[b] & noisy_mask[b, :n]):
            valid = np.flatnonzero(mask[b])
            distances = np.linalg.norm(noisy[b, i] - gt[b, valid], axis=-1).mean(axis=-1)
            assert valid[int(np.argmin(distances))] == i
    assert not info.is_false_positive[:, :n].any()
    np.testing.assert_array_equal(info.is_false_positive[:, n:], noisy_mask[:, n:])
    sources = info.source_index[:, n:][info.is_false_positive[:, n:]]
    assert sources.size and (sources >= 0).all() and (sources < n).all()
    np.testing.assert_array_equal(info.source_index[:, :n], np.broadcast_to(np.arange(n), mask.shape))


def test_false_positives_off_by_default_keep_the_shape(lane_patches):
    gt, mask, _ = lane_patches
    noisy, noisy_mask, info = simulate_online_map(gt, mask, None, 0)
    assert noisy.shape == gt.shape and noisy_mask.shape == mask.shape
    assert info.is_false_positive.shape == mask.shape


@pytest.mark.parametrize("component", ["all", *ErrorComponent])
def test_closed_rings_stay_closed(lane_patches, component):
    gt, mask, labels = lane_patches
    rings = mask & (labels == ElementClass.PED_CROSSING)
    assert rings.any() and all(is_closed(x) for x in gt[rings])
    cfg = OnlineErrorConfig(severity=2.0)
    noisy, noisy_mask, _ = simulate_online_map(gt, mask, cfg, 1, component=component)
    kept = rings & noisy_mask
    assert kept.any()
    np.testing.assert_array_equal(noisy[kept][:, 0], noisy[kept][:, -1])


def test_elements_pushed_out_of_the_crop_are_dropped():
    line = np.stack([np.linspace(20.0, 29.0, 20), np.full(20, 14.0)], axis=-1)
    gt = np.stack([line, line * 0.5])
    cfg = OnlineErrorConfig(offset_std=(200.0, 200.0), dropout_prob=0.0)
    dropped_any = False
    for seed in range(10):
        noisy, noisy_mask, info = simulate_online_map(gt, np.array([True, True]), cfg, seed)
        np.testing.assert_array_equal(info.dropped, ~noisy_mask)
        assert (noisy[~noisy_mask] == 0).all()
        dropped_any |= bool(info.dropped.any())
    assert dropped_any


def test_masked_elements_are_copied_unchanged(lane_patches):
    gt, mask, _ = lane_patches
    gt = gt.copy()
    gt[~mask] = 123.0
    noisy, noisy_mask, _ = simulate_online_map(gt, mask, LOUD, 0)
    n = gt.shape[1]
    assert (noisy[:, :n][~mask] == 123.0).all() and not noisy_mask[:, :n][~mask].any()


@given(
    seed=st.integers(0, 2**32 - 1),
    severity=st.floats(0.0, 3.0),
    component=st.sampled_from(["all", *ErrorComponent]),
)
def test_outputs_stay_inside_the_crop_and_finite(seed, severity, component):
    rng = np.random.default_rng(seed)
    # Elements hugging the crop border, some longer than the crop.
    starts = rng.uniform([-30, -15], [30, 15], size=(6, 2))
    ends = starts + rng.uniform(-40, 40, size=(6, 2))
    gt = np.linspace(starts, ends, 20, axis=1)
    gt[..., 0] = np.clip(gt[..., 0], -30, 30)
    gt[..., 1] = np.clip(gt[..., 1], -15, 15)
    cfg = dataclasses.replace(LOUD, severity=severity)
    noisy, noisy_mask, _ = simulate_online_map(gt, np.ones(6, bool), cfg, seed, component=component)
    assert np.isfinite(noisy).all()
    (xmin, xmax), (ymin, ymax) = DEFAULT_CROP
    valid = noisy[noisy_mask]
    if severity > 0:
        assert (valid[..., 0] >= xmin).all() and (valid[..., 0] <= xmax).all()
        assert (valid[..., 1] >= ymin).all() and (valid[..., 1] <= ymax).all()


def test_components_resolve_by_name_and_reject_unknown_names():
    assert resolve_components("all") == tuple(ErrorComponent)
    assert resolve_components("jitter") == (ErrorComponent.JITTER,)
    assert resolve_components(["offset", ErrorComponent.ROTATION]) == (
        ErrorComponent.OFFSET,
        ErrorComponent.ROTATION,
    )
    with pytest.raises(ValueError, match="component"):
        resolve_components("wobble")


def test_config_round_trips_through_json_and_rejects_bad_values():
    cfg = OnlineErrorConfig(severity=1.5, offset_std=(0.2, 0.8))
    assert OnlineErrorConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(ValueError, match="severity"):
        OnlineErrorConfig(severity=-1.0)
    with pytest.raises(ValueError, match="offset_std"):
        OnlineErrorConfig(offset_std=(0.3,))
    with pytest.raises(ValueError, match="dropout_prob"):
        OnlineErrorConfig(dropout_prob=1.5)


def test_bad_inputs_name_the_argument():
    with pytest.raises(ValueError, match="points"):
        simulate_online_map(np.zeros((4, 20, 3)), None)
    with pytest.raises(ValueError, match="mask"):
        simulate_online_map(np.zeros((4, 20, 2)), np.ones(5, bool))
    with pytest.raises(TypeError, match="mask"):
        simulate_online_map(np.zeros((4, 20, 2)), np.ones(4))
    with pytest.raises(ValueError, match="points"):
        simulate_online_map(np.full((1, 20, 2), np.nan), None)
    with pytest.raises(ValueError, match="crop"):
        simulate_online_map(np.zeros((1, 20, 2)), None, crop=((1, 0), (0, 1)))
