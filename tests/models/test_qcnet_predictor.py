"""The QCNet-style reference predictor."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from mapdiffusion.models.map_heterodata import map_to_heterodata
from mapdiffusion.models.qcnet_predictor import QCNetPredictor, QCNetPredictorConfig
from mapdiffusion.models.vectornet_predictor import trajectory_loss

CFG = QCNetPredictorConfig(
    history_steps=5,
    future_steps=8,
    num_modes=3,
    hidden_dim=16,
    num_heads=2,
    num_freq_bands=4,
    a2m_radius=40.0,
)


def _graph(seed, far=False):
    rng = np.random.default_rng(seed)
    lines = [
        np.cumsum(rng.normal(size=(6, 2)) + [2.0, 0.0], axis=0) + rng.uniform(-10, 10, 2) for _ in range(3)
    ]
    if far:
        lines.append(np.array([[80.0, 0.0], [85.0, 1.0], [90.0, 0.0]]))
    return map_to_heterodata(lines, [0, 1, 3] + ([0] if far else []))


def _inputs(b, seed=0, far=False):
    gen = torch.Generator().manual_seed(seed)
    t = torch.arange(-CFG.history_steps, 1, dtype=torch.float32)
    speed = 1.0 + torch.rand(b, 1, generator=gen)
    history = torch.stack([speed * t * 0.5, 0.1 * torch.randn(b, len(t), generator=gen)], -1)
    return dict(
        map_data=Batch.from_data_list([_graph(seed + i, far) for i in range(b)]),
        history=history,
        history_heading=0.05 * torch.randn(b, len(t), generator=gen),
        history_mask=torch.ones(b, len(t), dtype=torch.bool),
    )


@pytest.fixture
def model():
    torch.manual_seed(0)
    return QCNetPredictor(CFG).eval()


def test_shapes_and_every_parameter_gets_a_gradient(model):
    model.train()
    out = model(**_inputs(3))
    assert out.trajectories.shape == (3, 3, 8, 2) and out.logits.shape == (3, 3)
    loss = trajectory_loss(out, torch.randn(3, 8, 2), None).total
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing
    zero = [n for n, p in model.named_parameters() if p.grad.abs().sum() == 0]
    assert not zero


def test_a_scene_does_not_change_when_another_scene_changes(model):
    a, b = _inputs(3, seed=0), _inputs(3, seed=0)
    b["history"][1] += 1.0
    b["map_data"] = Batch.from_data_list([_graph(0), _graph(7), _graph(2)])
    out_a, out_b = model(**a).trajectories, model(**b).trajectories
    torch.testing.assert_close(out_a[[0, 2]], out_b[[0, 2]])
    assert not torch.allclose(out_a[1], out_b[1])


def test_the_map_matters_and_polygons_beyond_the_a2m_radius_only_reach_it_through_the_encoder(model):
    base = model(**_inputs(2)).trajectories
    other = _inputs(2)
    other["map_data"] = Batch.from_data_list([_graph(5), _graph(6)])
    assert not torch.allclose(base, model(**other).trajectories)
    # a far polygon (beyond a2m_radius and pl2pl_radius of every other) changes nothing
    far = model(**_inputs(2, far=True)).trajectories
    torch.testing.assert_close(base, far)


def test_masked_history_steps_change_nothing(model):
    a = _inputs(2)
    a["history_mask"][:, 0] = False
    b = {k: v.clone() if torch.is_tensor(v) else v for k, v in a.items()}
    b["history"][:, 0] += 100.0
    torch.testing.assert_close(model(**a).trajectories, model(**b).trajectories)


def test_a_few_steps_fit_one_batch():
    torch.manual_seed(0)
    model = QCNetPredictor(CFG)
    inputs = _inputs(4)
    future = torch.stack([torch.linspace(1, 8, 8), torch.zeros(8)], -1).expand(4, 8, 2)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(60):
        loss = trajectory_loss(model(**inputs), future, None)
        first = first if first is not None else float(loss.min_ade)
        opt.zero_grad()
        loss.total.backward()
        opt.step()
    assert float(loss.min_ade) < 0.3 * first


def test_wrapping_its_map_encoder_with_a_fresh_refiner_changes_nothing(model):
    from mapdiffusion.adapters.qcnet import default_diffusion, wrap_map_encoder

    inputs = _inputs(2)
    before = model(**inputs).trajectories
    handle = wrap_map_encoder(model.map_encoder, default_diffusion("pt2pl", 2, hidden_dim=16, depth=1))
    torch.testing.assert_close(model(**inputs).trajectories, before, rtol=0, atol=0)
    handle.remove()


@pytest.mark.parametrize(
    "change, error, match",
    [
        (lambda d: d.update(history=d["history"][:, :-1]), ValueError, "history must have shape"),
        (lambda d: d.update(history_heading=d["history_heading"][:, :-1]), ValueError, "history_heading"),
        (lambda d: d.update(history_mask=d["history_mask"].float()), ValueError, "history_mask"),
        (lambda d: d.update(map_data=d["map_data"].to_data_list()[0]), TypeError, "map_data must be"),
    ],
)
def test_bad_inputs_name_the_argument(model, change, error, match):
    inputs = _inputs(2)
    change(inputs)
    with pytest.raises(error, match=match):
        model(**inputs)


def test_bad_config():
    with pytest.raises(ValueError, match="multiple of num_heads"):
        QCNetPredictorConfig(hidden_dim=10, num_heads=4)
    with pytest.raises(ValueError, match="num_modes"):
        QCNetPredictorConfig(num_modes=0)
