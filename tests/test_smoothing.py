import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from mapdiffusion.smoothing import second_difference_matrix, whittaker_smooth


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
