import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mapdiffusion.smoothing import element_spacing, length_lambda, second_difference_matrix, whittaker_smooth


def test_second_difference_matrix():
    d = second_difference_matrix(4)
    assert d.tolist() == [[1, -2, 1, 0], [0, 1, -2, 1]]


@settings(max_examples=30, deadline=None)
@given(lam=st.floats(0.0, 1e4), slope=st.floats(-5, 5), offset=st.floats(-50, 50))
def test_straight_evenly_spaced_lines_are_fixed_points(lam, slope, offset):
    s = torch.linspace(-10, 10, 20, dtype=torch.float64)
    x = torch.stack([s, slope * s + offset], -1)[None, None]
    pm = torch.ones(1, 1, 20, dtype=torch.bool)
    torch.testing.assert_close(whittaker_smooth(x, pm, lam), x, rtol=0, atol=1e-8)


def test_smoothing_reduces_jitter_and_lambda_zero_is_the_identity():
    g = torch.Generator().manual_seed(0)
    s = torch.linspace(-10, 10, 20)
    clean = torch.stack([s, torch.zeros(20)], -1).expand(3, 4, 20, 2)
    noisy = clean + 0.3 * torch.randn(clean.shape, generator=g)
    pm = torch.ones(3, 4, 20, dtype=torch.bool)
    assert whittaker_smooth(noisy, pm, 0.0) is noisy
    smooth = whittaker_smooth(noisy, pm, 20.0)
    assert (smooth - clean).norm(dim=-1).mean() < 0.6 * (noisy - clean).norm(dim=-1).mean()


def test_padding_is_untouched_and_carries_no_weight():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, 3, 10, 2, generator=g)
    pm = torch.ones(2, 3, 10, dtype=torch.bool)
    pm[0, 1, 7:] = False
    pm[1, 2, 2:] = False  # two valid points: left as they are
    out = whittaker_smooth(x, pm, 5.0)
    assert torch.equal(out[0, 1, 7:], x[0, 1, 7:]) and torch.equal(out[1, 2], x[1, 2])
    x2 = x.clone()
    x2[0, 1, 7:] = 1e3
    assert torch.allclose(whittaker_smooth(x2, pm, 5.0)[0, 1, :7], out[0, 1, :7], atol=1e-5)
    # each element on its own
    assert torch.allclose(whittaker_smooth(x[:1, :1], pm[:1, :1], 5.0), out[:1, :1], atol=1e-6)


@pytest.mark.parametrize("lam", [-1.0, float("nan"), float("inf")])
def test_bad_lambda(lam):
    with pytest.raises(ValueError, match="lam must be a finite number >= 0"):
        whittaker_smooth(torch.zeros(1, 1, 5, 2), torch.ones(1, 1, 5, dtype=torch.bool), lam)


def _line(num_points=20, spacing=1.0):
    s = torch.arange(num_points, dtype=torch.float64) * spacing
    return torch.stack([s, 0.02 * (s - s.mean()) ** 2], -1)[None, None]


def test_element_spacing_is_the_mean_step_between_valid_points():
    x = torch.cat([_line(10, 0.5), _line(10, 2.0)], dim=1)
    pm = torch.ones(1, 2, 10, dtype=torch.bool)
    pm[0, 1, 6:] = False  # padding after point 5 does not count
    h = element_spacing(x, pm)
    steps = torch.diff(x, dim=2).norm(dim=-1)
    torch.testing.assert_close(h[0], torch.stack([steps[0, 0].mean(), steps[0, 1, :5].mean()]))
    assert element_spacing(x[:, :, :1], pm[:, :, :1]).eq(0).all()  # one point: no step


@pytest.mark.parametrize("spacing", [0.3, 3.0])
def test_length_lambda_matches_a_cubic_smoothing_spline_over_arc_length(spacing):
    interpolate = pytest.importorskip("scipy.interpolate")
    g = torch.Generator().manual_seed(0)
    clean = _line(20, spacing)
    noisy = clean + 0.1 * torch.randn(clean.shape, generator=g, dtype=clean.dtype)
    s = torch.arange(20, dtype=torch.float64).numpy() * spacing
    pm = torch.ones(1, 1, 20, dtype=torch.bool)
    lam = 1.0  # m³
    spline = torch.as_tensor(interpolate.make_smoothing_spline(s, noisy[0, 0].numpy(), lam=lam)(s))
    per_length = whittaker_smooth(noisy, pm, length_lambda(noisy, pm, lam))[0, 0]
    per_point = whittaker_smooth(noisy, pm, lam)[0, 0]
    # the same λ per point spacing is a different smoother wherever the spacing is not 1 m
    assert (per_length - spline).abs().max() < 0.3 * (per_point - spline).abs().max()


@settings(max_examples=20, deadline=None)
@given(scale=st.floats(0.1, 10.0), lam=st.floats(0.01, 30.0))
def test_smoothing_per_length_commutes_with_a_change_of_unit(scale, lam):
    g = torch.Generator().manual_seed(1)
    x = torch.cat([_line(12, 0.4), _line(12, 4.0)], dim=1) + 0.1 * torch.randn(
        1, 2, 12, 2, generator=g, dtype=torch.float64
    )
    pm = torch.ones(1, 2, 12, dtype=torch.bool)
    base = whittaker_smooth(x, pm, length_lambda(x, pm, lam))
    y = scale * x  # the same map in another unit: λ in that unit cubed
    torch.testing.assert_close(whittaker_smooth(y, pm, length_lambda(y, pm, lam * scale**3)), scale * base)


def test_one_lambda_per_element_smooths_each_element_as_alone():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(2, 3, 10, 2, generator=g, dtype=torch.float64)
    pm = torch.ones(2, 3, 10, dtype=torch.bool)
    lam = torch.tensor([[0.0, 1.0, 30.0], [5.0, 0.1, 2.0]], dtype=torch.float64)
    out = whittaker_smooth(x, pm, lam)
    for i in range(2):
        for j in range(3):
            alone = whittaker_smooth(x[i : i + 1, j : j + 1], pm[i : i + 1, j : j + 1], float(lam[i, j]))
            torch.testing.assert_close(out[i : i + 1, j : j + 1], alone)


def test_coincident_points_get_a_capped_lambda_not_an_overflow():
    x = torch.zeros(1, 1, 8, 2, dtype=torch.float64)
    pm = torch.ones(1, 1, 8, dtype=torch.bool)
    lam = length_lambda(x, pm, 1.0)
    assert torch.isfinite(lam).all() and lam.item() > 0
    assert torch.equal(whittaker_smooth(x, pm, lam), x)


def test_bad_lambda_tensors():
    x, pm = torch.zeros(1, 2, 5, 2), torch.ones(1, 2, 5, dtype=torch.bool)
    with pytest.raises(ValueError, match=r"one per element, shape \(1, 2\), got \(2,\)"):
        whittaker_smooth(x, pm, torch.ones(2))
    with pytest.raises(ValueError, match="finite numbers >= 0"):
        whittaker_smooth(x, pm, torch.tensor([[1.0, -1.0]]))
    with pytest.raises(ValueError, match="lam must be a finite number >= 0"):
        length_lambda(x, pm, -1.0)
