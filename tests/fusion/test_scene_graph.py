"""The heterogeneous scene graph, its encoder, the BEV scatter and the fusion."""

from __future__ import annotations

import pytest
import torch

from mapdiffusion.fusion.bev_fusion import BEVFusion
from mapdiffusion.fusion.raster import RasterConfig, Rasteriser
from mapdiffusion.fusion.scene_graph import (
    EDGE_TYPES,
    SceneGraphEncoder,
    batch_graphs,
    build_scene_graph,
    scatter_to_bev,
)

P = 11


def _elements(shift=0.0):
    x = torch.linspace(0.0, 20.0, P)
    lanes = [torch.stack([x, torch.full_like(x, y + shift)], -1) for y in (0.0, 3.5)]
    lanes.append(torch.stack([x + 20.0, torch.full_like(x, shift)], -1))  # lane 0's successor
    divider = torch.stack([x, torch.full_like(x, 1.75 + shift)], -1)
    cw = torch.tensor([[5.0, -3.0], [5.0, 5.0], [8.0, 5.0], [8.0, -3.0], [5.0, -3.0]])
    crossing = torch.cat([cw, cw[-1:].expand(P - 5, 2)])
    return torch.stack([*lanes, divider, crossing]), torch.tensor([3, 3, 3, 0, 2])


def _graph(shift=0.0, agents=None):
    pts, cls = _elements(shift)
    agents = torch.tensor([[0.0, 0.0], [10.0, 3.5], [50.0, 50.0]]) if agents is None else agents
    a = len(agents)
    return build_scene_graph(
        pts,
        cls,
        agents,
        torch.zeros(a),
        torch.tensor([[5.0, 0.0]]).expand(a, 2),
        torch.tensor([[4.5, 2.0]]).expand(a, 2),
    )


def _edges(g, rel):
    return sorted(map(tuple, g[rel].edge_index.T.tolist()))


def test_the_edges_of_a_hand_built_scene():
    g = _graph()
    assert _edges(g, ("agent", "near", "agent")) == [(0, 1), (1, 0)]
    assert _edges(g, ("agent", "on", "lane")) == [(0, 0), (1, 1)]
    assert _edges(g, ("lane", "succ", "lane")) == [(0, 2)]
    assert _edges(g, ("lane", "neighbour", "lane")) == [(0, 1), (1, 0)]
    assert _edges(g, ("line", "bounds", "lane")) == [(0, 0), (0, 1), (0, 2)]
    assert _edges(g, ("crossing", "crosses", "lane")) == [(0, 1)]
    for s, r, d in EDGE_TYPES:
        assert torch.equal(g[d, f"rev_{r}", s].edge_index, g[s, r, d].edge_index.flip(0))
    assert g["lane"].x.shape == (3, 5 + 2 * P) and torch.allclose(g["lane"].pos[1], torch.tensor([10.0, 3.5]))


def test_an_agent_against_the_lane_direction_is_not_on_it():
    g = build_scene_graph(
        _elements()[0],
        _elements()[1],
        torch.tensor([[5.0, 0.0]]),
        torch.tensor([3.1]),
        torch.zeros(1, 2),
        torch.ones(1, 2),
    )
    assert _edges(g, ("agent", "on", "lane")) == []


@pytest.fixture
def encoder():
    torch.manual_seed(0)
    return SceneGraphEncoder(P, hidden_dim=16, num_layers=2, num_heads=2)


def test_every_parameter_gets_a_gradient_and_empty_maps_work(encoder):
    empty = build_scene_graph(
        torch.zeros(0, P, 2),
        torch.zeros(0),
        torch.zeros(1, 2),
        torch.zeros(1),
        torch.zeros(1, 2),
        torch.ones(1, 2),
    )
    out = encoder(batch_graphs([_graph(), empty]))
    assert out["agent"].shape == (4, 16) and torch.isfinite(torch.cat(list(out.values()))).all()
    sum(v.square().sum() for v in out.values()).backward()
    assert not [n for n, p in encoder.named_parameters() if p.grad is None]


def test_permuting_agents_permutes_their_features_and_scenes_are_independent(encoder):
    agents = torch.tensor([[0.0, 0.0], [10.0, 3.5], [12.0, 0.0]])
    with torch.no_grad():
        a = encoder(batch_graphs([_graph(agents=agents), _graph(1.0)]))
        b = encoder(batch_graphs([_graph(agents=agents[[2, 0, 1]]), _graph(-2.0)]))
    assert torch.allclose(a["agent"][:3][[2, 0, 1]], b["agent"][:3], atol=1e-5)
    assert torch.allclose(a["lane"][:3], b["lane"][:3], atol=1e-5)
    assert not torch.allclose(a["lane"][3:], b["lane"][3:], atol=1e-3)


def test_scatter_adds_each_node_into_its_pixel():
    grid = RasterConfig(resolution=2.0)
    g = batch_graphs([_graph(), _graph()])
    feats = {k: torch.ones(g[k].num_nodes, 1) for k in ("agent", "lane", "line", "crossing")}
    bev = scatter_to_bev(feats, g, grid, 2)
    assert bev.shape == (2, 1, 25, 25)
    inside = sum(int(grid.pixel_of(g[k].pos)[2].sum()) for k in feats)
    assert bev.sum() == inside == 2 * 7  # the agent at (50, 50) lies outside
    row, col, _ = grid.pixel_of(torch.tensor([10.0, 3.5]))  # lane 1 and agent 1 share a pixel
    assert bev[0, 0, row, col] == 2


def _raster(b=2):
    pts, cls = _elements()
    agents = torch.zeros(b, 2, 21, 2)
    agents[..., 0] = torch.linspace(-10.0, 0.0, 21)
    return Rasteriser()(
        pts.expand(b, -1, -1, -1),
        torch.ones(b, 5, dtype=torch.bool),
        cls.expand(b, -1),
        agents,
        torch.zeros(b, 2, 21),
        torch.ones(b, 2, 2) * 2,
        torch.ones(b, 2, 21, dtype=torch.bool),
    )


@pytest.mark.parametrize("mode", ["concat", "add"])
def test_fusion_shapes_branches_and_gradients(mode):
    torch.manual_seed(0)
    cfg = RasterConfig()
    fusion = BEVFusion(cfg, 8, raster_channels=6, graph_points=P, bev_channels=3, hidden_dim=8, mode=mode)
    u = fusion(_raster(), batch_graphs([_graph(), _graph(1.0)]), torch.rand(2, 3, 40, 40))
    assert u.shape == (2, 8, 25, 25) == (2, 8, *fusion.shape)
    u.square().mean().backward()
    assert not [n for n, p in fusion.named_parameters() if p.grad is None]
    graph_only = BEVFusion(cfg, 8, raster_channels=None, graph_points=P, hidden_dim=8, mode=mode)
    assert graph_only(graph=batch_graphs([_graph()]), num_scenes=1).shape == (1, 8, 25, 25)
    with pytest.raises(ValueError, match="bev must be None"):
        graph_only(graph=batch_graphs([_graph()]), bev=torch.rand(1, 3, 8, 8), num_scenes=1)
    with pytest.raises(ValueError, match=r"bev must have shape \(2, 3"):
        fusion(_raster(), batch_graphs([_graph(), _graph()]), torch.rand(2, 4, 8, 8))


def test_fusion_rejects_a_grid_the_stride_does_not_divide():
    with pytest.raises(ValueError, match="multiple of stride"):
        BEVFusion(RasterConfig(), 8, raster_channels=6, graph_points=None, stride=8)
    with pytest.raises(ValueError, match="mode must be"):
        BEVFusion(RasterConfig(), 8, raster_channels=6, graph_points=None, mode="sum")
