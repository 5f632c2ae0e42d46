import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from mapdiffusion.schedules import Truncation


@st.composite
def truncations(draw):
    T = draw(st.integers(2, 2000))
    t_trunc = draw(st.integers(1, T))
    return Truncation(t_trunc, T)


@given(truncations(), st.data())
def test_inference_grid_is_strictly_decreasing_from_t_trunc_to_zero(trunc, data):
    k = data.draw(st.integers(1, trunc.t_trunc))
    grid = trunc.inference_timesteps(k)
    assert grid.dtype == torch.int64 and grid.shape == (k + 1,)
    assert int(grid[0]) == trunc.t_trunc and int(grid[-1]) == 0
    assert (grid[1:] < grid[:-1]).all()


@given(truncations())
def test_training_timesteps_cover_exactly_one_to_t_trunc(trunc):
    t = trunc.training_timesteps(4000, generator=torch.Generator().manual_seed(0))
    assert int(t.min()) >= 1 and int(t.max()) <= trunc.t_trunc
    if trunc.t_trunc <= 50:  # every step is drawn: the range is [1, t_trunc], not [0, t_trunc)
        assert set(t.tolist()) == set(range(1, trunc.t_trunc + 1))


def test_training_timesteps_are_uniform():
    trunc = Truncation(10, 1000)
    n = 100_000
    counts = torch.bincount(trunc.training_timesteps(n, torch.Generator().manual_seed(1)), minlength=11)[1:]
    expected = n / 10
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 27.9  # 99.9 % quantile of chi-square with 9 degrees of freedom


def test_bad_truncations_are_refused():
    with pytest.raises(ValueError, match="t_trunc"):
        Truncation(0, 100)
    with pytest.raises(ValueError, match="t_trunc"):
        Truncation(101, 100)
    with pytest.raises(ValueError, match="num_steps"):
        Truncation(5, 100).inference_timesteps(6)
    with pytest.raises(ValueError, match="num_steps"):
        Truncation(5, 100).inference_timesteps(0)
