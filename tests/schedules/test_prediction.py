import torch
from hypothesis import given
from hypothesis import strategies as st

from mapdiffusion.schedules import NoiseSchedule, Prediction, from_x0, to_x0
from mapdiffusion.schedules.prediction import (
    eps_from_v,
    eps_from_x0,
    v_from_x0_eps,
    x0_from_eps,
    x0_from_v,
)


@given(
    st.integers(1, 999),
    st.integers(0, 10_000),
    st.sampled_from(list(Prediction)),
    st.sampled_from(["linear", "squaredcos_cap_v2", "sigmoid"]),
)
def test_to_x0_inverts_from_x0(t, seed, kind, schedule):
    sched = NoiseSchedule(schedule, 1000)
    g = torch.Generator().manual_seed(seed)
    x0, eps = (
        torch.randn(2, 5, 3, generator=g, dtype=torch.float64),
        torch.randn(2, 5, 3, generator=g, dtype=torch.float64),
    )
    tt = torch.full((2,), t)
    ab = sched.alpha_bar(tt, like=x0)
    xt = sched.add_noise(x0, eps, tt)
    pred = from_x0(x0, xt, ab, kind)
    torch.testing.assert_close(to_x0(pred, xt, ab, kind), x0, rtol=1e-9, atol=1e-9)


@given(st.floats(1e-4, 1 - 1e-4), st.integers(0, 10_000))
def test_x0_eps_v_are_consistent(alpha_bar, seed):
    g = torch.Generator().manual_seed(seed)
    x0, eps = (
        torch.randn(50, generator=g, dtype=torch.float64),
        torch.randn(50, generator=g, dtype=torch.float64),
    )
    ab = torch.tensor(alpha_bar, dtype=torch.float64)
    xt = ab.sqrt() * x0 + (1 - ab).sqrt() * eps
    v = v_from_x0_eps(x0, eps, ab)
    tol = dict(rtol=1e-7, atol=1e-7)
    torch.testing.assert_close(eps_from_x0(xt, x0, ab), eps, **tol)
    torch.testing.assert_close(x0_from_eps(xt, eps, ab), x0, **tol)
    torch.testing.assert_close(x0_from_v(xt, v, ab), x0, **tol)
    torch.testing.assert_close(eps_from_v(xt, v, ab), eps, **tol)
    # (x_t, v) is a rotation of (x0, eps), so the summed squares agree
    torch.testing.assert_close(xt**2 + v**2, x0**2 + eps**2, **tol)


def test_conversions_stay_finite_at_the_ends():
    x = torch.randn(10)
    for ab in (torch.tensor(0.0), torch.tensor(1.0)):
        for kind in Prediction:
            assert torch.isfinite(to_x0(x, x, ab, kind)).all()
            assert torch.isfinite(from_x0(x, x, ab, kind)).all()
