import torch
from hypothesis import given
from hypothesis import strategies as st

from mapdiffusion.schedules import BetaSchedule, NoiseSchedule, make_betas

schedule_configs = st.fixed_dictionaries(
    {
        "kind": st.sampled_from(list(BetaSchedule)),
        "num_train_timesteps": st.integers(2, 2000),
        "beta_start": st.floats(1e-5, 1e-2),
        "beta_span": st.floats(0.0, 0.5),
        "zero_terminal_snr": st.booleans(),
    }
)


def _build(cfg) -> NoiseSchedule:
    return NoiseSchedule(
        cfg["kind"],
        cfg["num_train_timesteps"],
        beta_start=cfg["beta_start"],
        beta_end=min(cfg["beta_start"] + cfg["beta_span"], 0.999),
        zero_terminal_snr=cfg["zero_terminal_snr"],
    )


@given(schedule_configs)
def test_betas_in_unit_interval_and_alpha_bar_strictly_decreasing(cfg):
    sched = _build(cfg)
    betas, ab = sched.betas[1:], sched.alphas_cumprod
    assert betas.dtype == torch.float64 and ab.dtype == torch.float64
    assert torch.isfinite(betas).all() and torch.isfinite(ab).all()
    assert betas.shape == (cfg["num_train_timesteps"],)
    if cfg["zero_terminal_snr"]:
        assert ((betas[:-1] > 0) & (betas[:-1] < 1)).all()
        assert betas[-1] == 1.0 and ab[-1] == 0.0
        assert (ab[:-1] > 0).all()
    else:
        assert ((betas > 0) & (betas < 1)).all()
        assert (ab > 0).all()
    assert ab[0] == 1.0 and (ab <= 1).all()
    assert (ab[1:] < ab[:-1]).all(), "alpha_bar must be strictly decreasing"


@given(schedule_configs)
def test_sigma_and_lookups_are_finite_except_at_zero_snr(cfg):
    sched = _build(cfg)
    t = torch.arange(cfg["num_train_timesteps"] + 1)
    sigma = sched.sigma(t)
    last = -1 if cfg["zero_terminal_snr"] else None
    assert torch.isfinite(sigma[:last]).all()
    assert (sigma[1:last] > 0).all() and sigma[0] == 0
    x0 = torch.randn(len(t), 3, dtype=torch.float64)
    assert torch.isfinite(sched.add_noise(x0, torch.randn_like(x0), t)).all()


def test_schedules_are_buffers_saved_with_the_module():
    sched = NoiseSchedule("squaredcos_cap_v2", 100)
    assert set(sched.state_dict()) == {"betas", "alphas_cumprod"}
    assert sched.state_dict()["alphas_cumprod"].dtype == torch.float64


def test_known_values():
    betas = make_betas("linear", 5, 0.1, 0.5)
    torch.testing.assert_close(betas, torch.tensor([0.1, 0.2, 0.3, 0.4, 0.5], dtype=torch.float64))
    betas = make_betas("scaled_linear", 3, 0.01, 0.09)
    torch.testing.assert_close(betas, torch.tensor([0.01, 0.04, 0.09], dtype=torch.float64))


def test_bad_arguments_are_refused():
    import pytest

    with pytest.raises(ValueError, match="num_train_timesteps"):
        make_betas("linear", 1)
    with pytest.raises(ValueError, match="beta_start"):
        make_betas("linear", 10, 0.5, 0.1)
    with pytest.raises(ValueError):
        make_betas("quadratic", 10)
    with pytest.raises(TypeError, match="integer"):
        NoiseSchedule("linear", 10).alpha_bar(torch.tensor([1.5]))
    with pytest.raises(ValueError, match=r"\[0, 10\]"):
        NoiseSchedule("linear", 10).alpha_bar(torch.tensor([11]))
