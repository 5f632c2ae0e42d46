"""Tests of the reference QCNetMapEncoder: shapes, gradients, batching, descriptors, call order."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from mapdiffusion.models.map_heterodata import map_to_heterodata
from mapdiffusion.models.qcnet_map_encoder import QCNetMapEncoder, relative_descriptors
from mapdiffusion.models.qcnet_vocab import PolygonToPolygonType

UPSTREAM_CALL_ORDER = [
    "type_pt_emb",
    "side_pt_emb",
    "type_pl_emb",
    "int_pl_emb",
    "x_pt_emb",
    "x_pl_emb",
    "r_pt2pl_emb",
    "type_pl2pl_emb",
    "r_pl2pl_emb",
    "pt2pl_layers.0",
    "pl2pl_layers.0",
    "pt2pl_layers.1",
    "pl2pl_layers.1",
]


@pytest.mark.parametrize(
    ("dataset", "input_dim"), [("argoverse_v2", 2), ("argoverse_v2", 3), ("nuscenes", 2)]
)
def test_forward_backward_every_parameter_gets_a_gradient(scene, encoder, dataset, input_dim):
    torch.manual_seed(0)
    model = encoder(dataset, input_dim)
    data = scene(6, seed=1, dim=input_dim, dataset=dataset)
    out = model(data)
    n_pt, n_pl = data["map_point"].num_nodes, data["map_polygon"].num_nodes
    assert out["x_pt"].shape == (n_pt, 16) and out["x_pl"].shape == (n_pl, 3, 16)
    assert torch.equal(out["x_pl"][:, 0], out["x_pl"][:, 2])  # repeated over T
    assert out["x_pl"].is_contiguous()  # a copy, not an expanded view
    (out["x_pl"].square().mean() + out["x_pt"].square().mean()).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_batched_scenes_equal_separate_scenes(scene, encoder):
    torch.manual_seed(0)
    model = encoder().eval()
    scenes = [scene(5, seed=2), scene(0), scene(1, seed=3), scene(9, seed=4)]
    batched = model(Batch.from_data_list(scenes))
    ptr_pl = batched_ptr([s["map_polygon"].num_nodes for s in scenes])
    ptr_pt = batched_ptr([s["map_point"].num_nodes for s in scenes])
    for k, s in enumerate(scenes):
        alone = model(s)
        torch.testing.assert_close(batched["x_pl"][ptr_pl[k] : ptr_pl[k + 1]], alone["x_pl"])
        torch.testing.assert_close(batched["x_pt"][ptr_pt[k] : ptr_pt[k + 1]], alone["x_pt"])


def batched_ptr(counts):
    return np.concatenate([[0], np.cumsum(counts)]).tolist()


def test_empty_and_one_element_maps(scene, encoder):
    model = encoder()
    out = model(scene(0))
    assert out["x_pt"].shape == (0, 16) and out["x_pl"].shape == (0, 3, 16)
    out = model(scene(1))
    assert out["x_pl"].shape == (1, 3, 16) and torch.isfinite(out["x_pl"]).all()
    out["x_pl"].sum().backward()


def test_polygon_permutation_equivariance(encoder):
    torch.manual_seed(0)
    rng = np.random.default_rng(5)
    lines = [np.cumsum(rng.normal(size=(4, 2)), axis=0) * 3 for _ in range(5)]
    classes = [0, 1, 2, 3, 3]
    perm = [3, 0, 4, 1, 2]
    inv = np.argsort(perm)
    model = encoder().eval()
    a = model(map_to_heterodata(lines, classes, successors=[(3, 4)]))["x_pl"]
    b = model(
        map_to_heterodata(
            [lines[p] for p in perm],
            [classes[p] for p in perm],
            successors=[(int(inv[3]), int(inv[4]))],
        )
    )["x_pl"]
    torch.testing.assert_close(b, a[perm], atol=1e-5, rtol=1e-5)


def capture(model):
    """Record r_pt2pl / r_pl2pl (kwargs of the Fourier embeddings) and pl2pl_layers[0]'s args."""
    seen = {}

    def kw_hook(name):
        def hook(_module, _args, kwargs):
            seen[name] = kwargs

        return hook

    model.r_pt2pl_emb.register_forward_pre_hook(kw_hook("r_pt2pl"), with_kwargs=True)
    model.r_pl2pl_emb.register_forward_pre_hook(kw_hook("r_pl2pl"), with_kwargs=True)
    model.pl2pl_layers[0].register_forward_pre_hook(lambda _m, args: seen.update(pl2pl=args))
    model.pt2pl_layers[0].register_forward_pre_hook(lambda _m, args: seen.update(pt2pl=args))
    return seen


def test_descriptors_by_hand(encoder):
    # polygon 0 at the origin heading +x, points at (0, 0) and (3, 4) (second segment heads +y);
    # polygon 1 at (0, 5) heading -x, 5 m away; polygon 2 at (30, 0): outside the 12 m radius
    # but a successor of polygon 0.
    lines = [
        np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 10.0]]),
        np.array([[0.0, 5.0], [-1.0, 5.0]]),
        np.array([[30.0, 0.0], [30.0, -1.0]]),
    ]
    data = map_to_heterodata(lines, [3, 0, 1], successors=[(0, 2)])
    # polygon 0 keeps the heading of its first segment: atan2(4, 3)
    model = encoder()
    seen = capture(model)
    model(data)
    assert set(seen["r_pt2pl"]) == {"continuous_inputs", "categorical_embs"}
    assert seen["r_pt2pl"]["categorical_embs"] is None
    r = seen["r_pt2pl"]["continuous_inputs"]
    h0 = math.atan2(4, 3)
    # point 1 (3, 4) -> polygon 0: distance 5, bearing 0 from the polygon heading,
    # dheading pi/2 - h0
    torch.testing.assert_close(r[1], torch.tensor([5.0, 0.0, math.pi / 2 - h0]))
    torch.testing.assert_close(r[0], torch.tensor([0.0, 0.0, 0.0]))
    # point 2 (0, 5) -> polygon 1 at itself, heading pi, dheading 0
    torch.testing.assert_close(r[2], torch.tensor([0.0, 0.0, 0.0]))

    x, r_pl2pl, edge_index = seen["pl2pl"]
    types = seen["r_pl2pl"]["categorical_embs"]
    assert len(types) == 1 and types[0].shape == (edge_index.size(1), 16)
    assert edge_index.tolist() == [[0, 0, 1, 2], [1, 2, 0, 0]]  # coalesced: sorted by source
    edge_type = model.pl2pl_edges(data, data["map_polygon"].position)[1]
    assert edge_type.tolist() == [
        PolygonToPolygonType.NONE,
        PolygonToPolygonType.PRED,
        PolygonToPolygonType.NONE,
        PolygonToPolygonType.SUCC,
    ]
    d = seen["r_pl2pl"]["continuous_inputs"]
    # edge 1 -> 0: from polygon 0 (heading h0) to (0, 5): bearing pi/2 - h0, dheading pi - h0
    torch.testing.assert_close(d[2], torch.tensor([5.0, math.pi / 2 - h0, math.pi - h0]))
    # edge 0 -> 1: polygon 1 heads pi; (0, -5) seen from it lies at bearing +pi/2
    torch.testing.assert_close(d[0], torch.tensor([5.0, math.pi / 2, h0 - math.pi]))
    # the pt2pl layer gets ((x_pt, x_pl), r_pt2pl, edge_index) positionally
    (x_pt, x_pl), r_emb, pt2pl = seen["pt2pl"]
    assert x_pt.shape == (4, 16) and x_pl.shape == (3, 16)
    assert pt2pl.tolist() == [[0, 1, 2, 3], [0, 0, 1, 2]] and r_emb.shape == (4, 16)


def test_merge_prefers_topology_type_on_overlap(encoder):
    lines = [np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([[1.0, 0.0], [2.0, 0.0]])]
    data = map_to_heterodata(lines, [3, 3], successors=[(0, 1)])
    edge_index, edge_type = encoder().pl2pl_edges(data, data["map_polygon"].position)
    assert edge_index.tolist() == [[0, 1], [1, 0]]
    assert edge_type.tolist() == [PolygonToPolygonType.PRED, PolygonToPolygonType.SUCC]


def test_relative_descriptors_three_d():
    pos_src = torch.tensor([[1.0, 1.0, 2.0]])
    pos_dst = torch.tensor([[0.0, 0.0, 0.5]])
    out = relative_descriptors(
        pos_src, torch.tensor([3.0]), pos_dst, torch.tensor([-3.0]), torch.tensor([[0], [0]])
    )
    torch.testing.assert_close(
        out, torch.tensor([[math.sqrt(2), math.pi / 4 + 3.0 - 2 * math.pi, 1.5, 6.0 - 2 * math.pi]])
    )
    with pytest.raises(ValueError, match="C in"):
        relative_descriptors(
            torch.zeros(1, 4),
            torch.zeros(1),
            torch.zeros(1, 4),
            torch.zeros(1),
            torch.zeros(2, 1, dtype=torch.long),
        )


def test_submodules_called_in_upstream_order(scene, encoder):
    model = encoder()
    order = []
    for name in UPSTREAM_CALL_ORDER:
        model.get_submodule(name).register_forward_pre_hook(lambda _m, _a, name=name: order.append(name))
    model(scene(4))
    assert order == UPSTREAM_CALL_ORDER


def test_upstream_parameter_shapes():
    model = QCNetMapEncoder("argoverse_v2", 3, 32, 5, 50.0, 8, 1, 4, 8, 0.1)
    sizes = {n: tuple(p.shape) for n, p in model.named_parameters()}
    assert sizes["type_pt_emb.weight"] == (17, 32) and sizes["side_pt_emb.weight"] == (3, 32)
    assert sizes["type_pl_emb.weight"] == (4, 32) and sizes["int_pl_emb.weight"] == (3, 32)
    assert sizes["type_pl2pl_emb.weight"] == (5, 32)
    assert sizes["x_pt_emb.freqs.weight"] == (2, 8) and sizes["x_pl_emb.freqs.weight"] == (1, 8)
    assert sizes["r_pt2pl_emb.freqs.weight"] == (4, 8) and sizes["r_pl2pl_emb.freqs.weight"] == (
        4,
        8,
    )
    assert sizes["pl2pl_layers.0.to_g.weight"] == (32, 64)
    assert "pt2pl_layers.0.attn_prenorm_x_dst.weight" in model.state_dict()


def test_errors(scene, encoder):
    with pytest.raises(ValueError, match="dataset must be one of"):
        encoder("waymo")
    with pytest.raises(ValueError, match="input_dim must be one of"):
        encoder("nuscenes", 3)
    with pytest.raises(ValueError, match="input_dim must be one of"):
        encoder("argoverse_v2", 4)
    with pytest.raises(ValueError, match=r"position must have shape \(N, >=3\)"):
        encoder("argoverse_v2", 3)(scene(3))
