"""Tests of the classical smoothing baselines and their tuning."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from mapdiffusion.evaluation import (
    Baseline,
    apply_baseline,
    default_grid,
    gaussian_smooth,
    masked_mean,
    per_point_l2,
    savgol_smooth,
    spline_smooth,
    tune_baseline,
)
from mapdiffusion.geometry import polyline_length, resample_polyline

pytest.importorskip("scipy")

# One moderate setting per smoother, plus GCV for the spline.
SETTINGS = [
    (gaussian_smooth, {"sigma": 1.0}),
    (gaussian_smooth, {"sigma": 1.5, "truncate": 2.0}),
    (savgol_smooth, {"window_length": 9}),
    (savgol_smooth, {"window_length": 19, "polyorder": 3}),
    (spline_smooth, {"lam": 100.0}),
    (spline_smooth, {"lam": None}),
]
IDS = ["gauss1", "gauss1.5", "savgol9", "savgol19p3", "spline100", "spline_gcv"]


def _arcs(num: int, seed: int, noise: float):
    """``num`` arcs of radius 40-200 m and length 20-50 m with N(0, noise^2) jitter."""
    rng = np.random.default_rng(seed)
    clean = np.zeros((num, 20, 2))
    for i in range(num):
        radius = rng.uniform(40, 200) * rng.choice([-1, 1])
        s = np.linspace(0, rng.uniform(20, 50), 20)
        start, heading = rng.uniform(-10, 10, 2), rng.uniform(0, 2 * np.pi)
        local = np.stack([radius * np.sin(s / radius), radius * (1 - np.cos(s / radius))], -1)
        rot = np.array([[np.cos(heading), -np.sin(heading)], [np.sin(heading), np.cos(heading)]])
        clean[i] = start + local @ rot.T
    return clean, clean + rng.normal(scale=noise, size=clean.shape)


@pytest.mark.parametrize(
    ("smoother", "kwargs"),
    [*SETTINGS, (gaussian_smooth, {"sigma": 6.0}), (spline_smooth, {"lam": 1e6})],
    ids=[*IDS, "gauss6", "spline1e6"],
)
def test_a_straight_line_is_unchanged(smoother, kwargs):
    line = np.linspace([-12.0, 3.0], [25.0, -4.0], 20)[None]
    np.testing.assert_allclose(smoother(line, None, **kwargs), line, atol=1e-9)


@pytest.mark.parametrize(("smoother", "kwargs"), SETTINGS, ids=IDS)
def test_noise_is_reduced_on_smooth_curves(smoother, kwargs):
    clean, noisy = _arcs(24, seed=0, noise=0.15)
    before = masked_mean(per_point_l2(noisy, clean))
    after = masked_mean(per_point_l2(smoother(noisy, None, **kwargs), clean))
    assert after < 0.9 * before, (before, after)


@pytest.mark.parametrize(("smoother", "kwargs"), SETTINGS, ids=IDS)
def test_masked_elements_are_untouched_and_shapes_kept(smoother, kwargs):
    _, noisy = _arcs(6, seed=1, noise=0.2)
    batch = noisy.reshape(2, 3, 20, 2).copy()
    batch[0, 1] = np.nan  # padding may hold anything
    mask = np.array([[True, False, True], [False, True, True]])
    out = smoother(batch, mask, **kwargs)
    assert out.shape == batch.shape and out.dtype == np.float64
    np.testing.assert_array_equal(out[~mask], batch[~mask])
    assert not np.allclose(out[mask], batch[mask])
    # Elements are smoothed independently of each other.
    np.testing.assert_allclose(out[1, 1], smoother(batch[1, 1:2], None, **kwargs)[0], atol=1e-12)


@pytest.mark.parametrize(("smoother", "kwargs"), SETTINGS, ids=IDS)
def test_output_is_resampled_by_arc_length_when_asked(smoother, kwargs):
    _, noisy = _arcs(4, seed=2, noise=0.3)
    raw = smoother(noisy, None, **kwargs)
    out = smoother(noisy, None, resample=True, **kwargs)
    np.testing.assert_allclose(out, [resample_polyline(x, 20) for x in raw], atol=1e-12)
    assert not np.allclose(out, raw, atol=1e-3)


def test_identity_settings_are_the_identity():
    _, noisy = _arcs(3, seed=3, noise=0.2)
    np.testing.assert_array_equal(gaussian_smooth(noisy, sigma=0.0, resample=False), noisy)
    np.testing.assert_allclose(
        savgol_smooth(noisy, window_length=3, polyorder=2, resample=False), noisy, atol=1e-9
    )
    np.testing.assert_allclose(spline_smooth(noisy, lam=0.0, resample=False), noisy, atol=1e-6)


def test_gaussian_endpoints_pin_keeps_the_length_nearest_shortens_it():
    line = np.linspace([0.0, 0.0], [38.0, 0.0], 20)[None]
    pinned = gaussian_smooth(line, sigma=2.0, endpoints="pin")
    nearest = gaussian_smooth(line, sigma=2.0, endpoints="nearest")
    assert polyline_length(pinned[0]) == pytest.approx(38.0)
    # Edge replication pulls each end in by ~sigma / sqrt(2 pi) = 0.8 spacings of 2 m.
    assert polyline_length(nearest[0]) == pytest.approx(38.0 - 2 * 0.8 * 2.0, abs=0.2)


def test_tune_baseline_finds_the_grid_minimum():
    clean, noisy = _arcs(12, seed=4, noise=0.15)
    for baseline in Baseline:
        grid = default_grid(baseline, 20)[:: 2 if baseline is Baseline.SPLINE else 1]
        result = tune_baseline(baseline, noisy, clean, grid=grid)
        assert result.values == tuple(grid) and len(result.errors) == len(grid)
        best = int(np.argmin(result.errors))
        assert result.best_value == grid[best] and result.best_value != grid[0]
        smoothed = apply_baseline(baseline, noisy, None, result.best_value)
        assert masked_mean(per_point_l2(smoothed, clean)) == pytest.approx(result.errors[best])
    # Without noise, no smoothing is best: the grid starts with the identity.
    result = tune_baseline("gaussian", clean, clean)
    assert result.best_value == 0.0 and result.parameter == "sigma"


def test_default_grids_start_at_the_identity_and_fit_p():
    assert default_grid("gaussian", 20)[0] == 0.0
    assert default_grid("savgol", 20) == tuple(float(w) for w in range(3, 20, 2))
    assert default_grid("savgol", 20, polyorder=3) == tuple(float(w) for w in range(5, 20, 2))
    assert default_grid("spline", 20)[0] == 0.0


def test_bad_parameters_name_the_argument():
    line = np.zeros((1, 20, 2))
    with pytest.raises(ValueError, match="window_length"):
        savgol_smooth(line, window_length=8)
    with pytest.raises(ValueError, match="window_length"):
        savgol_smooth(line, window_length=21)
    with pytest.raises(ValueError, match="sigma"):
        gaussian_smooth(line, sigma=-1.0)
    with pytest.raises(ValueError, match="endpoints"):
        gaussian_smooth(line, endpoints="wrap")
    with pytest.raises(ValueError, match="lam"):
        spline_smooth(line, lam=-1.0)
    with pytest.raises(ValueError, match="baseline"):
        apply_baseline("median", line, None, 1.0)
    with pytest.raises(ValueError, match="mask"):
        tune_baseline("gaussian", line, line, np.zeros(1, bool))


def test_missing_scipy_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "scipy.signal", None)
    with pytest.raises(ImportError, match=r"mapdiffusion\[bench\]"):
        savgol_smooth(np.linspace([0.0, 0.0], [1.0, 1.0], 20)[None])


def _noisy_ring(seed: int) -> np.ndarray:
    """A noisy closed ring (first point repeated last): an ellipse of 8 m x 3 m, P = 20."""
    rng = np.random.default_rng(seed)
    angle = np.linspace(0, 2 * np.pi, 20)
    ring = np.stack([8 * np.cos(angle), 3 * np.sin(angle)], -1) + rng.normal(scale=0.2, size=(20, 2))
    ring[-1] = ring[0]
    return ring


@pytest.mark.parametrize(("smoother", "kwargs"), SETTINGS, ids=IDS)
def test_rings_stay_closed_and_are_smoothed_periodically(smoother, kwargs):
    ring = _noisy_ring(5)
    out = smoother(ring[None], None, **kwargs)[0]
    np.testing.assert_array_equal(out[0], out[-1])
    assert not np.allclose(out, ring)
    # No vertex is special: starting the ring elsewhere gives the same ring, shifted.
    shift = 7
    rolled = np.concatenate([ring[shift:-1], ring[: shift + 1]])
    out_rolled = smoother(rolled[None], None, resample=False, **kwargs)[0]
    out_plain = smoother(ring[None], None, resample=False, **kwargs)[0]
    expected = np.concatenate([out_plain[shift:-1], out_plain[: shift + 1]])
    tol = 1e-6 if smoother is not spline_smooth else 1e-4
    np.testing.assert_allclose(out_rolled, expected, atol=tol)
