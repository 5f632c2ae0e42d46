"""Tests of the map metrics on hand-computed cases, empty cases and properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mapdiffusion.evaluation import (
    average_precision,
    chamfer_ap,
    chamfer_distance,
    heading_error,
    masked_mean,
    pairwise_chamfer,
    per_point_l2,
    summarize_errors,
)


def _line(start, end, num_points=20):
    return np.linspace(np.asarray(start, float), np.asarray(end, float), num_points)


def _rotate(points, degrees, centre=(0.0, 0.0)):
    a = np.deg2rad(degrees)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    return (points - centre) @ rot.T + centre


# --- per-element errors ----------------------------------------------------------------------


def test_parallel_lines_one_metre_apart():
    a = _line((0, 0), (19, 0))[None]
    b = a + np.array([0.0, 1.0])
    assert per_point_l2(b, a)[0] == pytest.approx(1.0)
    assert chamfer_distance(b, a)[0] == pytest.approx(1.0)
    assert heading_error(b, a)[0] == pytest.approx(0.0, abs=1e-12)


def test_rotated_line_has_the_rotation_as_heading_error():
    a = _line((0, 0), (10, 0))[None]
    assert heading_error(_rotate(a, 10.0), a)[0] == pytest.approx(10.0)
    assert heading_error(_rotate(a, -10.0), a)[0] == pytest.approx(10.0)
    # Wrapping: 350 deg apart is 10 deg; a reversed element is 180 deg off.
    assert heading_error(_rotate(a, 350.0), a)[0] == pytest.approx(10.0)
    assert heading_error(a[:, ::-1], a)[0] == pytest.approx(180.0)


def test_heading_error_of_a_bent_line_averages_its_segments():
    a = np.array([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])
    b = np.array([[[0.0, 0.0], [1.0, 0.0], [1.0 + np.cos(0.5), np.sin(0.5)]]])
    assert heading_error(b, a)[0] == pytest.approx(np.degrees(0.5) / 2)


def test_heading_error_skips_zero_length_segments():
    a = np.array([[[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])
    b = np.array([[[0.0, 0.0], [1.0, 0.1], [2.0, 0.2], [3.0, 0.3]]])
    assert heading_error(b, a)[0] == pytest.approx(np.degrees(np.arctan(0.1)))
    point = np.zeros((1, 4, 2))
    assert np.isnan(heading_error(point, point)[0])


def test_chamfer_of_unequal_vertex_sets_by_hand():
    a = np.array([[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])
    b = np.array([[[0.0, 1.0], [2.0, 1.0]]])
    # d(a, b) = (1 + sqrt(2) + 1) / 3, d(b, a) = (1 + 1) / 2.
    expected = 0.5 * ((2 + math.sqrt(2)) / 3 + 1.0)
    assert chamfer_distance(a, b)[0] == pytest.approx(expected)
    assert pairwise_chamfer(a, b)[0, 0] == pytest.approx(expected)


def test_chamfer_resampling_removes_the_sampling_dependence():
    dense = _line((0, 0), (19, 0), 20)[None]
    sparse = _line((0, 0), (19, 0), 5)[None]
    assert chamfer_distance(sparse, dense)[0] > 0.5  # vertices 4.75 m apart
    assert chamfer_distance(sparse, dense, num_sample=100)[0] == pytest.approx(0.0, abs=1e-12)


def test_pairwise_chamfer_matches_the_elementwise_one():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(3, 7, 2)), rng.normal(size=(4, 5, 2))
    full = pairwise_chamfer(a, b)
    assert full.shape == (3, 4)
    for i in range(3):
        np.testing.assert_allclose(full[i], chamfer_distance(np.repeat(a[i : i + 1], 4, 0), b))


def test_masked_elements_are_nan_and_left_out_of_means():
    a = np.stack([_line((0, 0), (9, 0)), _line((0, 5), (9, 5))])
    b = a + np.array([[[0.0, 1.0]], [[0.0, 3.0]]])
    mask = np.array([True, False])
    for metric in (per_point_l2, chamfer_distance, heading_error):
        values = metric(b, a, mask)
        assert not np.isnan(values[0]) and np.isnan(values[1])
    summary = summarize_errors(b, a, mask)
    assert summary["l2"] == pytest.approx(1.0) and summary["chamfer"] == pytest.approx(1.0)
    assert summary["num_elements"] == 1


def test_padding_may_hold_nan():
    a = np.stack([_line((0, 0), (9, 0)), np.full((20, 2), np.nan)])
    mask = np.array([True, False])
    assert summarize_errors(a + 0.5, a, mask)["l2"] == pytest.approx(math.sqrt(0.5))
    with pytest.raises(ValueError, match="finite"):
        per_point_l2(a, a)


def test_empty_cases_are_nan():
    a = np.zeros((0, 20, 2))
    assert per_point_l2(a, a).shape == (0,)
    summary = summarize_errors(a, a)
    assert math.isnan(summary["l2"]) and math.isnan(summary["heading_deg"])
    assert summary["num_elements"] == 0
    b = np.zeros((2, 20, 2))
    assert math.isnan(summarize_errors(b, b, np.zeros(2, bool))["chamfer"])
    assert math.isnan(masked_mean(np.array([np.nan, 1.0]), np.array([True, False])))


def test_batched_inputs_keep_their_leading_shape():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(3, 4, 20, 2)), rng.normal(size=(3, 4, 20, 2))
    for metric in (per_point_l2, chamfer_distance, heading_error):
        out = metric(a, b, np.ones((3, 4), bool))
        assert out.shape == (3, 4)
        np.testing.assert_allclose(out[1], metric(a[1], b[1]))


def test_bad_inputs_name_the_argument():
    a = np.zeros((2, 20, 2))
    with pytest.raises(ValueError, match="pred and target"):
        per_point_l2(a, np.zeros((2, 19, 2)))
    with pytest.raises(ValueError, match="pred"):
        per_point_l2(np.zeros((2, 20)), a)
    with pytest.raises(ValueError, match="mask"):
        chamfer_distance(a, a, np.ones(3, bool))
    with pytest.raises(TypeError, match="mask"):
        heading_error(a, a, np.ones(2))


# --- average precision ----------------------------------------------------------------------


def test_average_precision_by_hand():
    # TP, FP, TP with 2 ground truths: interpolated precision 1 on [0, .5] and 2/3 on (.5, 1].
    recall = np.array([0.5, 0.5, 1.0])
    precision = np.array([1.0, 0.5, 2.0 / 3.0])
    assert average_precision(recall, precision) == pytest.approx(0.5 + 1.0 / 3.0)
    assert average_precision(np.array([0.5, 1.0]), np.array([1.0, 1.0])) == pytest.approx(1.0)
    assert average_precision(np.zeros(0), np.zeros(0)) == 0.0
    assert average_precision(np.array([0.0, 0.5]), np.array([0.0, 0.5])) == pytest.approx(0.25)


def _two_gt_three_preds():
    gt = np.stack([_line((0, 0), (10, 0), 11), _line((0, 4), (10, 4), 11)])
    pred = np.stack(
        [
            gt[0] + np.array([0.0, 0.2]),  # CD 0.2 to gt 0
            _line((0, 8), (10, 8), 11),  # 4 m from everything: a false positive
            gt[1] + np.array([0.0, 0.3]),  # CD 0.3 to gt 1
        ]
    )
    return pred, np.zeros(3, int), np.array([0.9, 0.8, 0.7]), gt, np.zeros(2, int)


def test_chamfer_ap_two_ground_truths_three_predictions_by_hand():
    pred, plab, score, gt, glab = _two_gt_three_preds()
    result = chamfer_ap(pred, plab, score, gt, glab, thresholds=(0.25, 0.5), num_sample=None)
    # At 0.25 m only the first prediction matches: TP FP FP -> AP = 0.5 * 1.
    # At 0.5 m: TP FP TP -> AP = 0.5 * 1 + 0.5 * 2/3.
    np.testing.assert_allclose(result.ap[:, 0], [0.5, 0.5 + 1.0 / 3.0])
    assert result.mean_ap == pytest.approx((0.5 + 0.5 + 1.0 / 3.0) / 2)
    assert result.num_gt.tolist() == [2] and result.num_pred.tolist() == [3]
    # The false positive ranked first: FP TP TP, precision 0, 1/2, 2/3 at recall 0, 1/2, 1; the
    # interpolated precision is 2/3 at every recall.
    result = chamfer_ap(pred, plab, np.array([0.5, 0.9, 0.1]), gt, glab, thresholds=(0.5,))
    assert result.ap[0, 0] == pytest.approx(2.0 / 3.0)


def test_chamfer_ap_uses_maptr_matching_without_fallback():
    gt = np.stack([_line((0, 0), (10, 0), 11), _line((0, 1), (10, 1), 11)])
    pred = np.stack([gt[0] + [0.0, 0.1], gt[0] + [0.0, 0.4]])  # both nearest to gt 0
    result = chamfer_ap(pred, [0, 0], [0.9, 0.8], gt, [0, 0], thresholds=(1.0,), num_sample=None)
    # The second prediction is within 1 m of gt 1 (0.6 m) but its nearest gt is taken: FP.
    assert result.ap[0, 0] == pytest.approx(0.5)


def test_chamfer_ap_sorts_predictions_across_patches():
    gt = _line((0, 0), (10, 0), 11)[None]
    hit, miss = gt, gt + np.array([0.0, 5.0])
    result = chamfer_ap([hit, miss], [[0], [0]], [[0.6], [0.9]], [gt, gt], [[0], [0]], thresholds=(0.5,))
    assert result.ap[0, 0] == pytest.approx(0.25)  # FP (0.9) then TP (0.6) of 2 ground truths
    batched = chamfer_ap(
        np.stack([hit, miss]),
        np.zeros((2, 1), int),
        np.array([[0.6], [0.9]]),
        np.stack([gt, gt]),
        np.zeros((2, 1), int),
        thresholds=(0.5,),
    )
    np.testing.assert_array_equal(batched.ap, result.ap)


def test_chamfer_ap_empty_and_per_class_cases():
    pred, plab, score, gt, glab = _two_gt_three_preds()
    # Class 1 has predictions but no ground truth: NaN, left out of the mAP.
    # Class 2 has ground truth but no predictions: AP 0.
    plab = np.array([0, 1, 0])
    gt3 = np.concatenate([gt, gt[:1] + [0.0, 20.0]])
    glab = np.array([0, 0, 2])
    result = chamfer_ap(pred, plab, score, gt3, glab, num_classes=3, num_sample=None)
    assert np.isnan(result.ap[:, 1]).all()
    assert (result.ap[:, 2] == 0).all()
    assert (result.ap[:, 0] == 1).all()  # the false positive moved to class 1
    assert result.mean_ap == pytest.approx(0.5)
    # Masked predictions are ignored; no ground truth anywhere gives NaN.
    masked = chamfer_ap(pred, plab, score, gt3, glab, pred_mask=np.array([True, False, True]), num_classes=3)
    assert np.isnan(masked.ap[:, 1]).all() and masked.num_pred.tolist() == [2, 0, 0]
    empty = chamfer_ap(pred, plab, score, gt3, glab, gt_mask=np.zeros(3, bool), num_classes=3)
    assert math.isnan(empty.mean_ap) and empty.num_gt.sum() == 0
    nothing = chamfer_ap(np.zeros((0, 20, 2)), np.zeros(0, int), np.zeros(0), gt, np.zeros(2, int))
    assert nothing.ap.tolist() == [[0.0], [0.0], [0.0]]


def test_chamfer_ap_rejects_bad_labels_and_shapes():
    pred, plab, score, gt, glab = _two_gt_three_preds()
    with pytest.raises(ValueError, match="labels"):
        chamfer_ap(pred, plab, score, gt, glab, num_classes=0)
    with pytest.raises(ValueError, match="pred_scores"):
        chamfer_ap(pred, plab, score[:2], gt, glab)
    with pytest.raises(ValueError, match="same number of patches"):
        chamfer_ap([pred, pred], [plab, plab], [score, score], [gt], [glab])


# --- properties ------------------------------------------------------------------------------

_coords = st.floats(-30, 30, allow_nan=False, width=64)


@given(
    a=arrays(np.float64, (3, 6, 2), elements=_coords),
    b=arrays(np.float64, (3, 6, 2), elements=_coords),
)
def test_metric_properties(a, b):
    l2, cd, head = per_point_l2(a, b), chamfer_distance(a, b), heading_error(a, b)
    np.testing.assert_allclose(l2, per_point_l2(b, a))
    np.testing.assert_allclose(cd, chamfer_distance(b, a))
    np.testing.assert_allclose(head, heading_error(b, a), atol=1e-9)
    assert (l2 >= 0).all() and (cd >= 0).all()
    assert (cd <= l2 + 1e-9).all()  # nearest vertices are never farther than corresponding ones
    finite = head[~np.isnan(head)]
    assert ((finite >= 0) & (finite <= 180)).all()
    np.testing.assert_allclose(chamfer_distance(a, a), 0.0, atol=1e-12)


@given(
    seed=st.integers(0, 2**32 - 1),
    num_pred=st.integers(0, 6),
    num_gt=st.integers(0, 4),
)
def test_chamfer_ap_lies_in_unit_interval_and_is_one_for_a_perfect_map(seed, num_pred, num_gt):
    rng = np.random.default_rng(seed)
    gt = rng.uniform(-15, 15, size=(num_gt, 1, 2)) + np.linspace(0, 5, 10)[:, None] * [1.0, 0.0]
    glab = rng.integers(0, 2, num_gt)
    pred = gt[rng.integers(0, max(num_gt, 1), num_pred)] if num_gt else np.zeros((num_pred, 10, 2))
    pred = pred + rng.normal(scale=1.0, size=(num_pred, 1, 2))
    result = chamfer_ap(pred, rng.integers(0, 2, num_pred), rng.random(num_pred), gt, glab, num_classes=2)
    finite = result.ap[~np.isnan(result.ap)]
    assert ((finite >= 0) & (finite <= 1 + 1e-12)).all()
    perfect = chamfer_ap(gt, glab, rng.random(num_gt), gt, glab, num_classes=2)
    assert np.isnan(perfect.mean_ap) if num_gt == 0 else perfect.mean_ap == pytest.approx(1.0)
