import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from mapdiffusion.samplers import ddim, ddpm
from mapdiffusion.schedules import BetaSchedule, NoiseSchedule, Truncation


@st.composite
def setups(draw):
    kind = draw(st.sampled_from(list(BetaSchedule)))
    T = draw(st.integers(2, 1000))
    ztsnr = draw(st.booleans())
    t_trunc = draw(st.integers(1, T - 1 if ztsnr else T))
    k = draw(st.integers(1, t_trunc))
    seed = draw(st.integers(0, 2**31 - 1))
    return NoiseSchedule(kind, T, zero_terminal_snr=ztsnr), Truncation(t_trunc, T), k, seed


def _start(sched, trunc, seed):
    g = torch.Generator().manual_seed(seed)
    x0 = torch.randn(3, 4, 6, 2, generator=g, dtype=torch.float64)
    eps = torch.randn(x0.shape, generator=g, dtype=torch.float64)
    sigma = sched.sigma(torch.tensor([trunc.t_trunc]))[0]
    return x0, eps, x0 + sigma * eps, g


@given(setups())
def test_ddim_with_an_oracle_follows_the_deterministic_path_to_x0(setup):
    sched, trunc, k, seed = setup
    x0, eps, x_start, _ = _start(sched, trunc, seed)
    grid = trunc.inference_timesteps(k)
    out = ddim(lambda x, t: x0, x_start, grid, sched)
    assert torch.equal(out.timesteps, grid)
    torch.testing.assert_close(out.sample, x0, rtol=1e-9, atol=1e-9)
    # every intermediate state is x0 + σ_s·ε with the *same* ε: the current sample is what moves
    for state, s in zip(out.trajectory, grid.tolist()):
        expected = x0 + sched.sigma(torch.tensor([s]))[0] * eps
        torch.testing.assert_close(state, expected, rtol=1e-6, atol=1e-6)


@given(setups())
def test_ddpm_with_an_oracle_ends_at_x0(setup):
    sched, trunc, k, seed = setup
    x0, _, x_start, g = _start(sched, trunc, seed)
    out = ddpm(lambda x, t: x0, x_start, trunc.inference_timesteps(k), sched, generator=g)
    torch.testing.assert_close(out.sample, x0, rtol=1e-9, atol=1e-9)
    assert len(out.trajectory) == k + 1


def test_the_network_sees_the_current_sample_not_the_initial_one():
    sched, trunc = NoiseSchedule("linear", 1000), Truncation(100, 1000)
    seen = []

    def oracle(x, t):
        seen.append(x.clone())
        return torch.zeros_like(x)

    x_start = torch.randn(2, 3, 5, 2, dtype=torch.float64)
    for sampler in (ddim, ddpm):
        seen.clear()
        out = sampler(oracle, x_start, trunc.inference_timesteps(4), sched)
        assert len(seen) == 4
        for x_seen, state in zip(seen, out.trajectory):
            assert torch.equal(x_seen, state)
        assert not torch.equal(seen[1], x_start)


def test_identity_denoiser_returns_its_input_bit_for_bit():
    sched, trunc = NoiseSchedule("linear", 1000), Truncation(50, 1000)
    x = torch.randn(2, 3, 20, 2)
    out = ddim(lambda x, t: x, x, trunc.inference_timesteps(7), sched)
    assert torch.equal(out.sample, x)


def test_ddpm_adds_the_posterior_variance():
    # one step 2 -> 1 with an oracle: the spread of x̃_1 is the posterior std over sqrt(ᾱ_1)
    sched = NoiseSchedule("linear", 10, beta_start=0.1, beta_end=0.2)
    grid = torch.tensor([2, 1, 0])
    x0 = torch.zeros(20_000, 1, dtype=torch.float64)
    states = ddpm(
        lambda x, t: x0, x0.clone(), grid, sched, generator=torch.Generator().manual_seed(0)
    ).trajectory
    ab1, ab2 = sched.alphas_cumprod[1], sched.alphas_cumprod[2]
    std = (((1 - ab1) / (1 - ab2) * (1 - ab2 / ab1)).sqrt() / ab1.sqrt()).item()
    assert abs(states[1].std().item() - std) < 5 * std / (2 * 20_000) ** 0.5


def test_bad_grids_are_refused():
    sched = NoiseSchedule("linear", 100, zero_terminal_snr=True)
    x = torch.zeros(1, 2)
    with pytest.raises(ValueError, match="strictly decreasing"):
        ddim(lambda x, t: x, x, torch.tensor([5, 5, 0]), sched)
    with pytest.raises(ValueError, match="end at 0"):
        ddim(lambda x, t: x, x, torch.tensor([5, 1]), sched)
    with pytest.raises(ValueError, match="zero terminal SNR"):
        ddim(lambda x, t: x, x, torch.tensor([100, 0]), sched)
