"""The target-driven decoder (TNT) of the QCNet-style predictor."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from mapdiffusion.models.map_heterodata import map_to_heterodata
from mapdiffusion.models.qcnet_predictor import QCNetPredictor, QCNetPredictorConfig
from mapdiffusion.models.target_decoder import SEGMENT_FRACTIONS, TargetDecoder
from mapdiffusion.models.vectornet_predictor import trajectory_loss

CFG = QCNetPredictorConfig(
    history_steps=5,
    future_steps=8,
    num_modes=4,
    hidden_dim=16,
    num_heads=2,
    num_freq_bands=4,
    decoder="targets",
)
GRID = 16 * 13


def _lane(y=0.0, bend=0.0):
    x = np.linspace(0.0, 30.0, 7)
    return np.stack([x, y + bend * (x / 30.0) ** 2], -1).astype(np.float32)


def _inputs(graphs, speed=1.0):
    b = len(graphs)
    t = torch.arange(-CFG.history_steps, 1, dtype=torch.float32)
    history = torch.stack([speed * t, torch.zeros_like(t)], -1).expand(b, -1, -1).contiguous()
    return dict(
        map_data=Batch.from_data_list(graphs),
        history=history,
        history_heading=torch.zeros(b, len(t)),
        history_mask=torch.ones(b, len(t), dtype=torch.bool),
    )


def _scene(bend=0.0):
    # a centreline, a divider beside it (no candidates: not a centreline)
    return map_to_heterodata([_lane(0.0, bend), _lane(1.8)], [3, 0])


@pytest.fixture
def model():
    torch.manual_seed(0)
    return QCNetPredictor(CFG).eval()


def test_every_parameter_gets_a_gradient_from_both_losses(model):
    model.train()
    inputs = _inputs([_scene(), map_to_heterodata([], []), _scene(5.0)])
    out = model(**inputs)
    assert out.trajectories.shape == (3, 4, 8, 2) and out.logits.shape == (3, 4)
    future = torch.stack([torch.arange(1.0, 9.0), torch.zeros(8)], -1).expand(3, -1, -1)
    mask = torch.ones(3, 8, dtype=torch.bool)
    (trajectory_loss(out, future, mask).total + model.auxiliary_loss(out, future, mask)).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing
    assert not hasattr(model, "mode_emb")  # the regression decoder is not built


def test_candidates_are_the_centreline_segments_and_the_grid(model):
    with torch.no_grad():
        out = model(**_inputs([_scene(), map_to_heterodata([], [])], speed=2.0))
    lane = torch.as_tensor(_lane())
    expected = torch.cat([lane[:-1] + f * (lane[1:] - lane[:-1]) for f in SEGMENT_FRACTIONS])
    n_map = 6 * len(SEGMENT_FRACTIONS)
    assert out.candidate_mask.sum(1).tolist() == [n_map + GRID, GRID]
    got = out.candidates[0, :n_map]
    # the same set of points (order is the decoder's)
    d = torch.cdist(got, expected)
    assert d.min(1).values.max() < 1e-5 and d.min(0).values.max() < 1e-5
    # the grid reaches grid_reach x (speed x F) straight ahead, at +-90 deg at the sides
    grid = out.candidates[1, :GRID]
    assert torch.allclose(grid.norm(dim=-1).max(), torch.tensor(1.6 * 2.0 * 8), atol=1e-4)
    assert grid[:, 0].min() > -1e-4  # nothing behind the agent


def test_paths_end_on_their_targets_and_targets_are_apart(model):
    with torch.no_grad():
        out = model(**_inputs([_scene(), _scene(4.0)]))
    ends = out.trajectories[:, :, -1]
    b = torch.arange(2)[:, None]
    logits = out.candidate_logits
    targets = out.candidates + out.candidate_offsets
    picked = torch.stack([(logits[i, None] == out.logits[i, :, None]).float().argmax(-1) for i in range(2)])
    assert torch.allclose(ends, targets[b, picked], atol=1e-5)
    gaps = torch.cdist(ends, ends) + torch.eye(4) * 1e3
    assert gaps.min() >= CFG.nms_radius - 1e-5
    # the first mode is the best candidate
    assert torch.equal(out.logits[:, 0], logits.max(-1).values)


def test_selection_skips_near_targets_then_falls_back_to_the_next_best():
    dec = TargetDecoder(8, 4, num_modes=3, num_freq_bands=2, grid_radii=1, grid_angles=3, nms_radius=1.0)
    targets = torch.tensor([[[0.0, 0.0], [0.5, 0.0], [5.0, 0.0], [0.2, 0.1]]])
    logits = torch.tensor([[4.0, 3.0, 1.0, -math.inf]])  # the last slot is padding
    assert dec._select(targets, logits).tolist() == [[0, 2, 1]]


def test_a_scene_does_not_change_when_another_scene_changes(model):
    with torch.no_grad():
        a = model(**_inputs([_scene(), _scene(3.0)]))
        b = model(**_inputs([_scene(), map_to_heterodata([_lane(5.0)] * 3, [3, 3, 3])]))
    assert torch.allclose(a.trajectories[0], b.trajectories[0], atol=1e-5)
    assert torch.allclose(a.logits[0], b.logits[0], atol=1e-5)


def test_the_centreline_moves_the_modes(model):
    with torch.no_grad():
        a = model(**_inputs([_scene()]))
        b = model(**_inputs([_scene(6.0)]))
    assert not torch.allclose(a.trajectories, b.trajectories, atol=1e-3)


def test_the_auxiliary_loss_labels_the_nearest_candidate_and_skips_scenes_without_a_future(model):
    with torch.no_grad():
        out = model(**_inputs([_scene(), _scene()]))
    future = torch.stack([torch.arange(1.0, 9.0), torch.zeros(8)], -1).expand(2, -1, -1).clone()
    mask = torch.ones(2, 8, dtype=torch.bool)
    mask[1] = False
    future[1] = float("nan")
    one = model.auxiliary_loss(out, future, mask)
    assert torch.isfinite(one)
    # scene 1 has no valid step: the loss is scene 0's alone
    single = QCNetPredictor.auxiliary_loss(
        model,
        type(out)(**{k: getattr(out, k)[:1] for k in out.__dataclass_fields__}),
        future[:1],
        mask[:1],
    )
    assert torch.allclose(one, single)


def test_training_on_a_turn_puts_a_mode_on_the_turning_lane():
    torch.manual_seed(0)
    model = QCNetPredictor(CFG)
    scene = map_to_heterodata([_lane(0.0, 8.0), _lane(0.0, -8.0)], [3, 3])
    inputs = _inputs([scene] * 4)
    x = torch.linspace(3.0, 24.0, 8)
    future = torch.stack([x, 8.0 * (x / 30.0) ** 2], -1).expand(4, -1, -1)
    mask = torch.ones(4, 8, dtype=torch.bool)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(150):
        out = model(**inputs)
        loss = trajectory_loss(out, future, mask).total + model.auxiliary_loss(out, future, mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        out = model(**inputs)
    best = out.trajectories[0, out.logits[0].argmax()]
    assert (best[-1] - future[0, -1]).norm() < 1.0, best[-1]


def test_bad_decoder_names_the_choices():
    with pytest.raises(ValueError, match="decoder must be one of"):
        QCNetPredictorConfig(decoder="tnt")
    with pytest.raises(ValueError, match="num_modes"):
        TargetDecoder(8, 4, num_modes=7, num_freq_bands=2, grid_radii=2, grid_angles=3)


# ---------------------------------------------------------------------- on VectorNet
def _vectornet_inputs(origin, heading):
    """Two scenes: a centreline and a divider, and an empty map; given in a world frame."""
    from mapdiffusion.bench.predict_data import history_inputs, map_vectors

    pts = torch.zeros(2, 2, 7, 2)
    pts[:, 0] = torch.as_tensor(_lane(0.0, 4.0))
    pts[:, 1] = torch.as_tensor(_lane(1.8))
    rows, index, batch = map_vectors(
        pts, torch.tensor([[True, True], [False, False]]), torch.tensor([[3, 0], [3, 0]])
    )
    t = torch.arange(-5, 1.0)
    history = torch.stack([t, 0.1 * t], -1).expand(2, -1, -1).contiguous()
    cos, sin = heading.cos()[:, None, None], heading.sin()[:, None, None]

    def world(p, scene):  # agent frame -> world frame
        c, s = cos[scene, 0], sin[scene, 0]
        x, y = p[..., :1], p[..., 1:2]
        return torch.cat([c * x - s * y, s * x + c * y], -1) + origin[scene]

    rows = rows.clone()
    scene = batch[index]
    rows[:, 0:2], rows[:, 2:4] = world(rows[:, 0:2], scene), world(rows[:, 2:4], scene)
    hist = world(history, torch.arange(2)[:, None])
    return dict(
        map_vectors=rows, map_polyline_index=index, map_polyline_batch=batch, **history_inputs(hist)
    ), world


def _vectornet():
    from mapdiffusion.models.vectornet_predictor import VectorNetPredictor, VectorNetPredictorConfig

    torch.manual_seed(0)
    cfg = VectorNetPredictorConfig(
        map_vector_dim=9,
        agent_vector_dim=6,
        future_steps=8,
        num_modes=4,
        hidden_dim=16,
        decoder="targets",
        centreline_column=7,
    )
    return VectorNetPredictor(cfg)


def test_vectornet_targets_lie_on_its_centreline_rows_and_every_parameter_learns():
    model = _vectornet()
    zero = torch.zeros(2, 2)
    inputs, _ = _vectornet_inputs(zero, torch.zeros(2))
    out = model(**inputs, origin=zero, heading=torch.zeros(2))
    assert out.candidate_mask.sum(1).tolist() == [6 * len(SEGMENT_FRACTIONS) + GRID, GRID]
    future = torch.stack([torch.arange(1.0, 9.0), torch.zeros(8)], -1).expand(2, -1, -1)
    mask = torch.ones(2, 8, dtype=torch.bool)
    loss = trajectory_loss(out, future, mask).total + model.auxiliary_loss(
        out, future, mask, zero, torch.zeros(2)
    )
    loss.backward()
    assert not [n for n, p in model.named_parameters() if p.grad is None]
    assert not hasattr(model, "decoder")


def test_vectornet_targets_follow_the_scene_frame():
    model = _vectornet().eval()
    zero = torch.zeros(2, 2)
    local, _ = _vectornet_inputs(zero, torch.zeros(2))
    origin, heading = torch.tensor([[100.0, -40.0], [5.0, 7.0]]), torch.tensor([0.7, -2.0])
    moved, world = _vectornet_inputs(origin, heading)
    future = torch.stack([torch.arange(1.0, 9.0), torch.zeros(8)], -1).expand(2, -1, -1).contiguous()
    mask = torch.ones(2, 8, dtype=torch.bool)
    with torch.no_grad():
        a = model(**local, origin=zero, heading=torch.zeros(2))
        b = model(**moved, origin=origin, heading=heading)
        loss_a = model.auxiliary_loss(a, future, mask, zero, torch.zeros(2))
        loss_b = model.auxiliary_loss(b, world(future, torch.arange(2)[:, None]), mask, origin, heading)
    assert torch.allclose(world(a.trajectories, torch.arange(2)[:, None, None]), b.trajectories, atol=1e-3)
    assert torch.allclose(loss_a, loss_b, atol=1e-4)


def test_vectornet_targets_need_the_centreline_column():
    from mapdiffusion.models.vectornet_predictor import VectorNetPredictorConfig

    with pytest.raises(ValueError, match="centreline_column"):
        VectorNetPredictorConfig(map_vector_dim=9, agent_vector_dim=6, decoder="targets")
    with pytest.raises(ValueError, match="centreline_column"):
        VectorNetPredictorConfig(map_vector_dim=9, agent_vector_dim=6, decoder="targets", centreline_column=8)


def test_the_nuscenes_vocabulary_finds_its_centrelines_too():
    cfg = QCNetPredictorConfig(**{**CFG.to_dict(), "dataset": "nuscenes"})
    torch.manual_seed(0)
    model = QCNetPredictor(cfg).eval()
    graph = map_to_heterodata([_lane(), _lane(1.8)], [3, 0], dataset="nuscenes")
    with torch.no_grad():
        out = model(**_inputs([graph]))
    assert out.candidate_mask.sum() == 6 * len(SEGMENT_FRACTIONS) + GRID


def test_a_truncated_future_labels_no_end_point(model):
    with torch.no_grad():
        out = model(**_inputs([_scene(), _scene(2.0)]))
    future = torch.stack([torch.arange(1.0, 9.0), torch.zeros(8)], -1).expand(2, -1, -1).clone()
    mask = torch.ones(2, 8, dtype=torch.bool)
    mask[1, 5:] = False  # the agent leaves the log: its last valid point is no end point
    both = model.auxiliary_loss(out, future, mask)
    first = model.auxiliary_loss(
        type(out)(**{k: getattr(out, k)[:1] for k in out.__dataclass_fields__}), future[:1], mask[:1]
    )
    assert torch.allclose(both, first)
