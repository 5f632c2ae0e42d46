"""q(x_t | x_0) has mean sqrt(ᾱ_t)·x_0 and variance 1 - ᾱ_t, checked on many draws."""

import math

import torch
from hypothesis import given
from hypothesis import strategies as st

from mapdiffusion.schedules import BetaSchedule, NoiseSchedule

N_DRAWS = 20_000
Z = 5.0  # a 5-sigma band: a correct implementation fails about once in 1.7 million checks


@given(
    kind=st.sampled_from(list(BetaSchedule)),
    steps=st.integers(2, 1000),
    frac=st.floats(0.0, 1.0),
    x0=st.floats(-3.0, 3.0),
    seed=st.integers(0, 2**31 - 1),
)
def test_forward_marginal_mean_and_variance(kind, steps, frac, x0, seed):
    sched = NoiseSchedule(kind, steps)
    t_int = max(1, round(frac * steps))
    t = torch.full((N_DRAWS,), t_int)
    gen = torch.Generator().manual_seed(seed)
    noise = torch.randn(N_DRAWS, 1, generator=gen, dtype=torch.float64)
    xt = sched.add_noise(torch.full((N_DRAWS, 1), x0, dtype=torch.float64), noise, t)
    ab = float(sched.alphas_cumprod[t_int])
    mean, var = math.sqrt(ab) * x0, 1 - ab
    # standard error of the sample mean and (for a Gaussian) of the sample variance
    assert abs(float(xt.mean()) - mean) <= Z * math.sqrt(var / N_DRAWS) + 1e-12
    assert abs(float(xt.var()) - var) <= Z * var * math.sqrt(2 / (N_DRAWS - 1)) + 1e-12


def test_scaled_state_matches_the_vp_state():
    sched = NoiseSchedule("linear", 1000)
    t = torch.tensor([1, 10, 100, 999])
    x0, eps = torch.randn(4, 7, dtype=torch.float64), torch.randn(4, 7, dtype=torch.float64)
    xt = sched.add_noise(x0, eps, t)
    scaled = x0 + sched.sigma(t, like=x0) * eps
    torch.testing.assert_close(scaled * sched.alpha_bar(t, like=x0).sqrt(), xt)


@given(st.sampled_from(list(BetaSchedule)), st.integers(2, 1000), st.floats(0.0, 2.0))
def test_timestep_for_noise_is_the_first_step_reaching_sigma(kind, steps, sigma):
    sched = NoiseSchedule(kind, steps)
    t = sched.timestep_for_noise(sigma)
    sig = sched.sigma(torch.arange(steps + 1))
    assert 1 <= t <= steps
    if sig[t] >= sigma:
        assert t == 1 or sig[t - 1] < sigma
    else:
        assert t == steps and (sig[1:] < sigma).all()
