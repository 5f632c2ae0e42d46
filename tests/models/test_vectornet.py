"""The reference VectorNet: shapes, gradients, per-scene normalisation, invariances, edge cases."""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from mapdiffusion.models.vectornet import (
    GlobalGraph,
    PolylineSubgraph,
    VectorNet,
    normalise_vectors,
)

D = 7  # 4 coordinates, 2 attributes, polyline id
H = 16


def vectors_of(polylines, attributes=None, first_id=0):
    """Vector rows of a list of point sequences ``(P_i, 2)``; ids count from ``first_id``."""
    rows, index = [], []
    for i, pts in enumerate(polylines):
        pts = torch.as_tensor(pts, dtype=torch.float32)
        k = pts.shape[0] - 1
        attr = torch.zeros(k, D - 5) if attributes is None else attributes[i].expand(k, D - 5)
        ident = torch.full((k, 1), float(first_id + i))
        rows.append(torch.cat([pts[:-1], pts[1:], attr, ident], dim=-1))
        index += [i] * k
    return torch.cat(rows), torch.tensor(index)


def random_scene(num_polylines, seed, offset=(0.0, 0.0)):
    g = torch.Generator().manual_seed(seed)
    polylines = []
    for _ in range(num_polylines):
        k = int(torch.randint(2, 7, (1,), generator=g))
        start = torch.rand(2, generator=g) * 30 - 15 + torch.tensor(offset)
        steps = torch.randn(k - 1, 2, generator=g) + torch.tensor([2.0, 0.0])
        polylines.append(torch.cat([start[None], start + steps.cumsum(0)]))
    attributes = [torch.rand(1, D - 5, generator=g) for _ in range(num_polylines)]
    return polylines, attributes


def batch_of(scenes):
    """Concatenate scenes ``(polylines, attributes)`` into flat rows with scene indices."""
    rows, index, batch, base = [], [], [], 0
    for b, (polylines, attributes) in enumerate(scenes):
        if not polylines:
            continue
        r, i = vectors_of(polylines, attributes)
        rows.append(r)
        index.append(i + base)
        batch += [b] * len(polylines)
        base += len(polylines)
    if not rows:
        return torch.zeros(0, D), torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long)
    return torch.cat(rows), torch.cat(index), torch.tensor(batch)


@pytest.fixture
def model():
    torch.manual_seed(0)
    return VectorNet(D, hidden_dim=H, num_heads=2).eval()


def test_shapes_and_every_parameter_gets_a_gradient(model):
    scenes = [random_scene(4, 0), random_scene(2, 1), random_scene(5, 2)]
    rows, index, batch = batch_of(scenes)
    out = model(rows, index, batch)
    assert out.shape == (11, H) and torch.isfinite(out).all()
    out.square().sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_no_batch_norm_anywhere(model):
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in model.modules())


def test_a_scene_does_not_change_when_another_scene_in_the_batch_changes(model):
    """Normalisation and attention never mix scenes (train mode too: no batch statistics)."""
    model.train()
    a, b, c = random_scene(3, 0), random_scene(4, 1), random_scene(4, 2, offset=(80.0, -40.0))
    rows1, index1, batch1 = batch_of([a, b])
    rows2, index2, batch2 = batch_of([a, c])  # same counts: exactly equal
    origin1 = torch.tensor([[1.0, 2.0], [3.0, 4.0]])
    origin2 = torch.tensor([[1.0, 2.0], [90.0, -30.0]])
    out1 = model(rows1, index1, batch1, origin=origin1)
    out2 = model(rows2, index2, batch2, origin=origin2)
    assert torch.equal(out1[:3], out2[:3])
    assert not torch.allclose(out1[3:], out2[3:])
    # a different number of polylines elsewhere pads differently: equal to float rounding
    rows3, index3, batch3 = batch_of([a, random_scene(9, 3)])
    out3 = model(rows3, index3, batch3, origin=origin1)
    torch.testing.assert_close(out1[:3], out3[:3], rtol=1e-5, atol=1e-6)
    alone = model(*batch_of([a]), origin=origin1[:1])
    torch.testing.assert_close(out1[:3], alone, rtol=1e-5, atol=1e-6)


def test_centring_on_the_origin_makes_it_translation_and_rotation_invariant(model):
    polylines, attributes = random_scene(5, 4)
    rows, index, batch = batch_of([(polylines, attributes)])
    origin = torch.tensor([[2.0, -1.0]])
    heading = torch.tensor([0.3])
    ref = model(rows, index, batch, origin=origin, heading=heading)
    angle, shift = 1.1, torch.tensor([50.0, -20.0])
    rot = torch.tensor([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    moved = [pts @ rot.T + shift for pts in polylines]
    rows2, _, _ = batch_of([(moved, attributes)])
    out = model(rows2, index, batch, origin=origin @ rot.T + shift, heading=heading + angle)
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)


def test_permuting_polylines_permutes_the_output_and_ids_are_not_features(model):
    polylines, attributes = random_scene(5, 5)
    rows, index, batch = batch_of([(polylines, attributes)])
    ref = model(rows, index, batch)
    perm = [3, 0, 4, 1, 2]
    rows2, index2, batch2 = batch_of([([polylines[i] for i in perm], [attributes[i] for i in perm])])
    torch.testing.assert_close(model(rows2, index2, batch2), ref[perm], rtol=1e-5, atol=1e-6)
    shuffled_ids = rows.clone()
    shuffled_ids[:, -1] = torch.randn(rows.shape[0]) * 100
    assert torch.equal(model(shuffled_ids, index, batch), ref)


def test_row_order_within_the_batch_does_not_matter(model):
    rows, index, batch = batch_of([random_scene(3, 6), random_scene(2, 7)])
    ref = model(rows, index, batch)
    shuffled = [5, 0, 7, 3] + [i for i in range(rows.shape[0]) if i not in (5, 0, 7, 3)]
    # rows of one polyline keep their relative order (the subgraph is order-free anyway)
    out = model(rows[shuffled], index[shuffled], batch)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)


def test_empty_map_one_polyline_and_scenes_without_polylines(model):
    empty = model(torch.zeros(0, D), torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long))
    assert empty.shape == (0, H)
    one_rows, one_index, one_batch = batch_of([random_scene(1, 8)])
    one = model(one_rows, one_index, one_batch)
    assert one.shape == (1, H) and torch.isfinite(one).all()
    # scene 1 of 3 has no polylines: no NaN in the output or in any gradient
    model.zero_grad()
    rows, index, batch = batch_of([random_scene(2, 9), ([], []), random_scene(3, 10)])
    out = model(rows, index, batch, num_scenes=3, origin=torch.zeros(3, 2))
    assert out.shape == (5, H) and torch.isfinite(out).all()
    out.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters())


def test_single_vector_polylines(model):
    rows, index = vectors_of([[[0.0, 0.0], [1.0, 0.0]], [[3.0, 1.0], [3.0, 4.0]]])
    out = model(rows, index, torch.tensor([0, 0]))
    assert out.shape == (2, H) and torch.isfinite(out).all()


def test_subgraph_output_is_the_max_pool_and_l2_normalised():
    torch.manual_seed(0)
    sub = PolylineSubgraph(4, 8, num_layers=3)
    assert len(sub.layers) == 3
    x = torch.randn(6, 4)
    out = sub(x, torch.tensor([0, 0, 0, 1, 1, 1]), 3)
    torch.testing.assert_close(out[:2].norm(dim=-1), torch.ones(2))
    assert torch.equal(out[2], torch.zeros(8))  # a polyline without vectors


def test_global_graph_attends_only_within_a_scene():
    torch.manual_seed(0)
    graph = GlobalGraph(8, num_heads=2)
    x = torch.randn(5, 8)
    batch = torch.tensor([0, 1, 0, 1, 1])
    out = graph(x, batch, 2)
    x2 = x.clone()
    x2[1] += 10.0
    out2 = graph(x2, batch, 2)
    assert torch.equal(out[[0, 2]], out2[[0, 2]])
    assert not torch.allclose(out[[3, 4]], out2[[3, 4]])


def test_normalise_vectors_drops_the_id_and_keeps_attributes():
    rows = torch.tensor([[11.0, 2.0, 12.0, 2.0, 0.5, 0.25, 7.0]])
    out = normalise_vectors(
        rows, torch.tensor([0]), torch.tensor([[10.0, 2.0]]), torch.tensor([math.pi / 2]), 2.0
    )
    torch.testing.assert_close(out, torch.tensor([[0.0, -0.5, 0.0, -1.0, 0.5, 0.25]]), atol=1e-6, rtol=0)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        (dict(vectors=torch.zeros(3, 5)), ValueError, r"vectors must have shape \(V, D=7\)"),
        (dict(vectors=torch.zeros(3, D, dtype=torch.long)), TypeError, "floating-point"),
        (dict(polyline_index=torch.tensor([0, 0])), ValueError, r"polyline_index must have shape \(V=3,\)"),
        (dict(polyline_index=torch.tensor([0, 0, 5])), ValueError, "polyline_index values"),
        (dict(origin=torch.zeros(2)), ValueError, r"origin must have shape \(B=1, 2\)"),
        (dict(origin=torch.zeros(1, 3)), ValueError, r"origin must have shape \(B=1, 2\)"),
        (dict(heading=torch.zeros(2)), ValueError, r"heading must have shape \(B=1,\)"),
        (dict(num_scenes=0), ValueError, "num_scenes=0"),
    ],
)
def test_bad_inputs_name_the_argument(model, kwargs, error, match):
    args = dict(
        vectors=torch.zeros(3, D), polyline_index=torch.tensor([0, 0, 1]), polyline_batch=torch.tensor([0, 0])
    )
    with pytest.raises(error, match=match):
        model(**{**args, **kwargs})


def test_bad_construction():
    with pytest.raises(ValueError, match="vector_dim must be >= 5"):
        VectorNet(4)
    with pytest.raises(ValueError, match="hidden_dim must be an even"):
        VectorNet(D, hidden_dim=15)
