"""The VectorNet predictor and its winner-takes-all loss."""

from __future__ import annotations

import math

import pytest
import torch

from mapdiffusion.models.vectornet_predictor import (
    TrajectoryPrediction,
    VectorNetPredictor,
    VectorNetPredictorConfig,
    trajectory_loss,
)

D_MAP, D_AGENT, T, K = 6, 6, 4, 3


def _config(**overrides):
    return VectorNetPredictorConfig(
        map_vector_dim=D_MAP,
        agent_vector_dim=D_AGENT,
        future_steps=T,
        num_modes=K,
        hidden_dim=16,
        **overrides,
    )


def _scene(seed, num_map=3, num_agents=2):
    """One scene: map rows, agent rows (target first), each with its local polyline index."""
    g = torch.Generator().manual_seed(seed)
    map_rows = torch.randn(num_map * 3, D_MAP, generator=g) * 10
    map_index = torch.arange(num_map).repeat_interleave(3)
    agent_rows = torch.randn(num_agents * 4, D_AGENT, generator=g) * 5
    agent_index = torch.arange(num_agents).repeat_interleave(4)
    return map_rows, map_index, num_map, agent_rows, agent_index, num_agents


def _batch(scenes):
    mr, mi, mb, ar, ai, ab, target = [], [], [], [], [], [], []
    m_base = a_base = 0
    for b, (map_rows, map_index, n_map, agent_rows, agent_index, n_agents) in enumerate(scenes):
        mr.append(map_rows)
        mi.append(map_index + m_base)
        mb += [b] * n_map
        ar.append(agent_rows)
        ai.append(agent_index + a_base)
        ab += [b] * n_agents
        target.append(a_base)
        m_base += n_map
        a_base += n_agents
    return dict(
        map_vectors=torch.cat(mr),
        map_polyline_index=torch.cat(mi),
        map_polyline_batch=torch.tensor(mb, dtype=torch.long),
        agent_vectors=torch.cat(ar),
        agent_polyline_index=torch.cat(ai),
        agent_polyline_batch=torch.tensor(ab, dtype=torch.long),
        target_polyline=torch.tensor(target),
    )


@pytest.fixture
def model():
    torch.manual_seed(0)
    return VectorNetPredictor(_config()).eval()


def test_shapes_and_every_parameter_gets_a_gradient(model):
    inputs = _batch([_scene(0), _scene(1, num_map=5, num_agents=3)])
    out = model(**inputs, origin=torch.randn(2, 2), heading=torch.randn(2))
    assert out.trajectories.shape == (2, K, T, 2) and out.logits.shape == (2, K)
    torch.testing.assert_close(out.probabilities.sum(-1), torch.ones(2))
    loss = trajectory_loss(out, torch.randn(2, T, 2))
    loss.total.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_a_scene_does_not_change_when_another_scene_changes(model):
    model.train()
    a = _scene(0)
    out1 = model(**_batch([a, _scene(1)]), origin=torch.tensor([[0.0, 0.0], [5.0, 5.0]]))
    out2 = model(**_batch([a, _scene(2)]), origin=torch.tensor([[0.0, 0.0], [-50.0, 9.0]]))
    assert torch.equal(out1.trajectories[0], out2.trajectories[0])
    assert torch.equal(out1.logits[0], out2.logits[0])
    assert not torch.allclose(out1.trajectories[1], out2.trajectories[1])


def test_prediction_moves_with_the_scene_frame(model):
    """Move every input by a rigid motion and the frame with it: the trajectories follow."""
    inputs = _batch([_scene(3)])
    origin, heading = torch.tensor([[1.0, 2.0]]), torch.tensor([0.2])
    ref = model(**inputs, origin=origin, heading=heading)
    angle, shift = 0.7, torch.tensor([30.0, -10.0])
    rot = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])

    def move(rows):
        rows = rows.clone()
        rows[:, 0:2] = rows[:, 0:2] @ rot.T + shift
        rows[:, 2:4] = rows[:, 2:4] @ rot.T + shift
        return rows

    moved = dict(inputs, map_vectors=move(inputs["map_vectors"]), agent_vectors=move(inputs["agent_vectors"]))
    out = model(**moved, origin=origin @ rot.T + shift, heading=heading + angle)
    torch.testing.assert_close(out.trajectories, ref.trajectories @ rot.T + shift, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out.logits, ref.logits, rtol=1e-4, atol=1e-5)


def test_scene_without_map_polylines(model):
    no_map = _scene(4, num_map=0)
    inputs = _batch([_scene(5), no_map])
    out = model(**inputs)
    assert torch.isfinite(out.trajectories).all()
    empty = _batch([no_map])
    assert model(**empty).trajectories.shape == (1, K, T, 2)


def test_loss_picks_the_best_mode_and_respects_the_mask():
    future = torch.zeros(1, T, 2)
    traj = torch.stack([torch.full((T, 2), 5.0), torch.zeros(T, 2), torch.full((T, 2), 1.0)])[None]
    logits = torch.tensor([[0.0, 3.0, 0.0]])
    loss = trajectory_loss(TrajectoryPrediction(traj, logits), future)
    assert float(loss.regression) == 0.0 and float(loss.min_ade) == 0.0 and float(loss.min_fde) == 0.0
    torch.testing.assert_close(
        loss.classification, torch.nn.functional.cross_entropy(logits, torch.tensor([1]))
    )
    # unobserved (even NaN) steps are ignored; the final displacement is at the last valid step
    future = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [float("nan"), 0.0], [9.0, 9.0]]])
    mask = torch.tensor([[True, True, False, False]])
    masked = trajectory_loss(TrajectoryPrediction(traj, logits), future, mask)
    assert float(masked.total) == float(loss.total)
    # a scene with no valid step adds nothing
    both = TrajectoryPrediction(traj.repeat(2, 1, 1, 1), logits.repeat(2, 1))
    two = trajectory_loss(both, torch.zeros(2, T, 2), torch.tensor([[True] * T, [False] * T]))
    torch.testing.assert_close(two.total, loss.total)


def test_a_few_steps_fit_one_batch():
    torch.manual_seed(0)
    model = VectorNetPredictor(_config())
    inputs = _batch([_scene(6), _scene(7)])
    future = torch.randn(2, T, 2) * 3
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    first = None
    for _ in range(30):
        loss = trajectory_loss(model(**inputs), future).total
        first = first if first is not None else float(loss.detach())
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert float(loss.detach()) < 0.5 * first


@pytest.mark.parametrize(
    ("change", "error", "match"),
    [
        (dict(map_vectors=torch.zeros(18, 5)), ValueError, r"map_vectors must have shape \(V, D=6\)"),
        (
            dict(agent_polyline_index=torch.zeros(3, dtype=torch.long)),
            ValueError,
            "agent_polyline_index must have shape",
        ),
        (dict(target_polyline=torch.tensor([2, 0])), ValueError, "must be an agent polyline of scene b"),
        (dict(target_polyline=torch.tensor([0, 7])), ValueError, "target_polyline values"),
        (dict(map_polyline_batch=torch.tensor([0, 0, 3, 1, 1, 1])), ValueError, "map_polyline_batch values"),
    ],
)
def test_bad_inputs_name_the_argument(model, change, error, match):
    inputs = _batch([_scene(8), _scene(9)])
    with pytest.raises(error, match=match):
        model(**{**inputs, **change})


def test_bad_loss_inputs_and_config():
    pred = TrajectoryPrediction(torch.zeros(2, K, T, 2), torch.zeros(2, K))
    with pytest.raises(ValueError, match=r"future must have shape \(B=2, T=4, 2\)"):
        trajectory_loss(pred, torch.zeros(2, T + 1, 2))
    with pytest.raises(ValueError, match="future_mask must be a bool"):
        trajectory_loss(pred, torch.zeros(2, T, 2), torch.ones(2, T))
    with pytest.raises(ValueError, match="map_vector_dim must be >= 5"):
        VectorNetPredictorConfig(map_vector_dim=4, agent_vector_dim=6)
    assert VectorNetPredictorConfig(**_config().to_dict()) == _config()
