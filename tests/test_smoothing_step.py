"""``MapDiffusionConfig.smoothing``: a learned smoothing step after the denoiser that starts as the
identity, is the smoothing spline at gate 1 on every refine path, and trains on the
deterministic-start rows only."""

from __future__ import annotations

import pytest
import torch

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, TrustConfig
from mapdiffusion.diffusion import SMOOTHING_GAIN
from mapdiffusion.smoothing import length_lambda, whittaker_smooth
from mapdiffusion.sparse import SMOOTHING_BUCKETS

LAM = 2.0


def model(smoothing: float = LAM, **kw) -> MapDiffusion:
    torch.manual_seed(0)
    cfg = DenoiserConfig(kind="unet1d", hidden_dim=16, depth=1, num_heads=4)
    return MapDiffusion(MapDiffusionConfig(denoiser=cfg, smoothing=smoothing, **kw)).double()


def jittered(b: int = 2, n: int = 4, p: int = 16) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    s = torch.linspace(0, 30, p, dtype=torch.float64)
    line = torch.stack([s, 0.02 * s**2], dim=-1).expand(b, n, p, 2)
    return line + torch.randn(b, n, p, 2, generator=g, dtype=torch.float64) * 0.3


def sparse_mask(b: int, n: int, p: int) -> torch.Tensor:
    """Most slots padded, so refine takes its valid-points path."""
    mask = torch.zeros(b, n, p, dtype=torch.bool)
    mask[:, 0, :6] = True
    mask[:, 1, :4] = True
    return mask


@pytest.mark.parametrize("path", ["dense", "sparse"])
def test_a_fresh_step_returns_the_input_and_gate_one_is_the_smoothing_spline(path):
    x = jittered()
    mask = torch.ones(x.shape[:3], dtype=torch.bool) if path == "dense" else sparse_mask(*x.shape[:3])
    x = x.masked_fill(~mask[..., None], float("nan"))  # padded slots come back as given
    m = model()
    with torch.no_grad():
        assert torch.equal(m.refine(x, point_mask=mask).refined.nan_to_num(7.0), x.nan_to_num(7.0))
        m.smoothing_weight.fill_(1 / SMOOTHING_GAIN)
        out = m.refine(x, point_mask=mask).refined
    clean = x.nan_to_num(0.0)
    expected = whittaker_smooth(clean, mask, length_lambda(clean, mask, LAM))  # the denoiser is still 0
    torch.testing.assert_close(out[mask], expected[mask])
    assert torch.isnan(out[~mask]).all()
    assert (out[mask] - x[mask]).abs().max() > 0.05  # the spline moved the jitter


def test_every_hypothesis_of_sample_takes_the_step():
    x = jittered()
    m = model()
    with torch.no_grad():
        m.smoothing_weight.fill_(1 / SMOOTHING_GAIN)
        out = m.sample(x, num_samples=2, generator=torch.Generator().manual_seed(0))
        m.smoothing_weight.fill_(0.0)
        plain = m.sample(x, num_samples=2, generator=torch.Generator().manual_seed(0))
    mask = torch.ones(x.shape[:3], dtype=torch.bool)
    for k in range(2):
        s = plain.samples[k]
        torch.testing.assert_close(out.samples[k], whittaker_smooth(s, mask, length_lambda(s, mask, LAM)))


def test_the_gate_trains_on_the_deterministic_start_rows_only():
    x = jittered()
    target = whittaker_smooth(x, torch.ones(x.shape[:3], dtype=torch.bool), 50.0)
    m = model()
    gen = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    m.loss(x, target, generator=gen(), deterministic_fraction=0.0).backward()
    assert m.smoothing_weight.grad is None or m.smoothing_weight.grad == 0
    m.zero_grad()
    m.loss(x, target, generator=gen(), deterministic_fraction=1.0).backward()
    assert m.smoothing_weight.grad < 0  # smoothing the jitter lowers the error: the gate opens
    opt = torch.optim.Adam([m.smoothing_weight], lr=1e-2)
    for _ in range(30):
        opt.zero_grad()
        m.loss(x, target, generator=gen(), deterministic_fraction=1.0).backward()
        opt.step()
    assert 0.3 < SMOOTHING_GAIN * float(m.smoothing_weight.detach()) < 3.0  # the gate opened


def test_in_a_mixed_batch_only_the_deterministic_start_rows_take_the_step():
    """With the sum reduction a batch's loss is the mean of its scenes' losses, so the gate's
    gradient from a batch whose second scene is noised is half the first scene's own."""
    from mapdiffusion.outputs import LossDraws

    x = jittered(b=2)
    target = whittaker_smooth(x, torch.ones(x.shape[:3], dtype=torch.bool), 50.0)
    m = model(loss_reduction="sum")
    with torch.no_grad():
        m.smoothing_weight.fill_(0.5 / SMOOTHING_GAIN)
    drawn = m.draw_loss(x.shape, torch.Generator().manual_seed(0), dtype=x.dtype)
    draws = LossDraws(drawn.t, drawn.eps, torch.tensor([True, False]))

    def gate_gradient(rows) -> torch.Tensor:
        m.zero_grad()
        m.loss(x[rows], target[rows], draws=draws.rows(rows)).backward()
        return m.smoothing_weight.grad.clone()

    first, second, both = gate_gradient([0]), gate_gradient([1]), gate_gradient([0, 1])
    assert first != 0 and second == 0
    torch.testing.assert_close(both, first / 2)


def test_the_gate_is_saved_and_loaded(tmp_path):
    m = model()
    with torch.no_grad():
        m.smoothing_weight.fill_(0.7)
    m.save(tmp_path / "m.safetensors")
    back = MapDiffusion.load(tmp_path / "m.safetensors")
    assert back.config.smoothing == LAM
    assert float(back.smoothing_weight) == pytest.approx(0.7)


def test_bad_smoothing_is_refused_by_name():
    with pytest.raises(ValueError, match="smoothing"):
        MapDiffusionConfig(smoothing=-1.0)
    with pytest.raises(ValueError, match="smoothing"):
        MapDiffusionConfig(smoothing=float("nan"))
    with pytest.raises(ValueError, match="trust"):
        MapDiffusionConfig(smoothing=1.0, trust=TrustConfig())
    assert model(0.0).smoothing_weight is None


def test_rows_are_smoothed_in_length_buckets_and_the_longest_are_left_alone():
    """Each row smoothed alone, whatever the lengths beside it; past the last bucket, unchanged."""
    lengths = (10, 40, 100, SMOOTHING_BUCKETS[-1] + 20)
    p = max(lengths)
    g = torch.Generator().manual_seed(2)
    x = torch.randn(1, len(lengths), p, 2, generator=g, dtype=torch.float64).cumsum(-2)
    mask = torch.zeros(1, len(lengths), p, dtype=torch.bool)
    for i, n in enumerate(lengths):
        mask[0, i, :n] = True
    m = model()
    with torch.no_grad():
        m.smoothing_weight.fill_(1 / SMOOTHING_GAIN)
        out = m.refine(x, point_mask=mask).refined
    for i, n in enumerate(lengths[:-1]):
        row, row_mask = x[:, i : i + 1, :n], mask[:, i : i + 1, :n]
        expected = whittaker_smooth(row, row_mask, length_lambda(row, row_mask, LAM))
        torch.testing.assert_close(out[:, i : i + 1, :n], expected)
        assert not torch.equal(out[:, i, :n], x[:, i, :n])
    assert torch.equal(out[0, -1], x[0, -1])


@pytest.mark.parametrize(
    "reach, groups",
    [
        ((16,) * 300 + (90, 90), [300, 2]),  # many short rows keep their own solve
        ((16,) * 3 + (40,) * 2 + (90,) * 2, [7]),  # a few rows join the longest solve
        ((20,) * 3 + (60,) * 40 + (120,) * 20, [43, 20]),
    ],
)
def test_a_bucket_joins_the_next_solve_only_while_that_is_cheap(monkeypatch, reach, groups):
    from mapdiffusion import sparse

    reach = torch.tensor(reach)
    got = sparse._buckets(reach, torch.full_like(reach, 5))
    assert [int(rows.sum()) for rows in got] == groups
    assert bool(torch.stack(got).sum(0).eq(1).all())  # every row in exactly one solve
    g = torch.Generator().manual_seed(0)
    shape = (1, len(reach), 128)
    slot = torch.cat([i * 128 + torch.arange(int(r)) for i, r in enumerate(reach)])
    values = torch.randn(len(slot), 2, generator=g, dtype=torch.float64).cumsum(0)
    merged = sparse.smoothing_delta(values, slot, shape, LAM, (1.0, 1.0))
    monkeypatch.setattr(sparse, "SMOOTHING_MERGE_WORK", -1)  # every bucket alone
    assert len(sparse._buckets(reach, torch.full_like(reach, 5))) == len(
        {min(b for b in SMOOTHING_BUCKETS if b >= r) for r in reach.tolist()}
    )
    torch.testing.assert_close(merged, sparse.smoothing_delta(values, slot, shape, LAM, (1.0, 1.0)))


def test_the_export_refuses_a_model_with_the_step():
    from mapdiffusion.export import RefineProgram

    with pytest.raises(ValueError, match="smoothing"):
        RefineProgram(model())
