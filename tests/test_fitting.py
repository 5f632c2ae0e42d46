"""The post-hoc fitters' shared checks and Adam loop (``mapdiffusion._fitting``)."""

import pytest
import torch
from torch import nn

from mapdiffusion._fitting import check_table, fit_mlp


def _net() -> nn.Sequential:
    return nn.Sequential(nn.Linear(3, 16), nn.SiLU(), nn.Linear(16, 1))


@pytest.mark.parametrize(
    "features, targets, message",
    [
        (torch.zeros(4, 2), torch.zeros(4), r"features must have shape \(S, 3\), got \(4, 2\)"),
        (torch.zeros(4, 3), torch.zeros(5), r"moves must have shape \(4,\), got \(5,\)"),
        (torch.zeros(0, 3), torch.zeros(0), "at least one end"),
        (torch.full((2, 3), float("nan")), torch.zeros(2), "features and moves must be finite"),
        (torch.zeros(2, 3), torch.tensor([0.0, float("inf")]), "features and moves must be finite"),
    ],
)
def test_a_table_that_does_not_fit_is_refused_by_name(features, targets, message):
    with pytest.raises(ValueError, match=message):
        check_table(features, 3, targets, "moves", "end")


def test_a_fit_starts_afresh_from_its_seed_whatever_came_before():
    x = torch.randn(64, 3, generator=torch.Generator().manual_seed(1))
    y = x.sum(-1)
    fits = []
    for pre in (0.0, 5.0):
        net = _net()
        with torch.no_grad():
            for param in net.parameters():
                param.fill_(pre)
        net.requires_grad_(False)  # a frozen net is made trainable

        def batch_loss(idx, net=net):
            return ((net(x[idx])[:, 0] - y[idx]) ** 2).mean()

        fit_mlp(net, batch_loss, len(x), 20, 16, 1e-2, seed=3)
        fits.append(torch.cat([p.detach().flatten() for p in net.parameters()]))
    assert torch.equal(fits[0], fits[1])


def test_a_fit_learns_a_simple_table():
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(512, 3, generator=gen)
    y = x @ torch.tensor([1.0, -2.0, 0.5])
    net = _net()

    def batch_loss(idx):
        return ((net(x[idx])[:, 0] - y[idx]) ** 2).mean()

    with torch.no_grad():
        before = float(((net(x)[:, 0] - y) ** 2).mean())
    last = fit_mlp(net, batch_loss, len(x), 400, 64, 1e-2, seed=0)
    assert last < 0.05 * before
