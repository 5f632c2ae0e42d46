"""Flat vector rows ↔ padded (B, N, P, D): exact round trip, order kept, masks right, errors clear."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from mapdiffusion.models.vectornet_layout import group_slots, vector_layout


@st.composite
def flat_batches(draw):
    """Random scenes / polyline lengths / attribute widths, rows and polylines shuffled."""
    num_scenes = draw(st.integers(0, 4))
    lengths = [draw(st.lists(st.integers(0, 5), max_size=5)) for _ in range(num_scenes)]
    num_attributes = draw(st.integers(0, 3))
    polyline_batch = [b for b, scene in enumerate(lengths) for _ in scene]
    counts = [k for scene in lengths for k in scene]
    polyline_index = [pl for pl, k in enumerate(counts) for _ in range(k)]
    seed = draw(st.integers(0, 2**16))
    g = torch.Generator().manual_seed(seed)
    pl_perm = torch.randperm(len(counts), generator=g) if counts else torch.zeros(0, dtype=torch.long)
    inverse = torch.argsort(pl_perm)
    polyline_batch = torch.tensor(polyline_batch, dtype=torch.long)[pl_perm]
    polyline_index = (
        inverse[torch.tensor(polyline_index, dtype=torch.long)]
        if polyline_index
        else torch.zeros(0, dtype=torch.long)
    )
    if draw(st.booleans()):  # rows in any order, not grouped by polyline
        row_perm = torch.randperm(polyline_index.numel(), generator=g)
        polyline_index = polyline_index[row_perm]
    d = 5 + num_attributes
    rows = torch.randn(polyline_index.numel(), d, generator=g, dtype=torch.float64)
    rows[:, -1] = polyline_index.to(rows.dtype)  # the polyline-id column
    min_points = draw(st.integers(1, 3))
    return rows, polyline_index, polyline_batch, num_scenes, min_points


@given(flat_batches())
def test_round_trip_is_exact_and_keeps_row_order(batch):
    rows, polyline_index, polyline_batch, num_scenes, min_points = batch
    layout = vector_layout(polyline_index, polyline_batch, num_scenes, min_points=min_points)
    dense = layout.to_dense(rows)
    b, n, p = layout.shape
    assert dense.shape == (b, n, p, rows.shape[1]) and b == num_scenes
    assert p >= min_points
    back = layout.to_rows(dense)
    assert torch.equal(back, rows)  # exact, same order
    # every valid slot holds exactly one row, padding is zero
    assert int(layout.point_mask.sum()) == rows.shape[0]
    assert torch.equal(dense[~layout.point_mask], torch.zeros_like(dense[~layout.point_mask]))
    # a polyline's vectors are consecutive points of one element, in row order
    for pl in range(polyline_batch.numel()):
        own = (polyline_index == pl).nonzero()[:, 0]
        if own.numel():
            assert torch.equal(layout.point[own], torch.arange(own.numel()))
            assert layout.element[own].unique().numel() == 1
            assert torch.equal(layout.scene[own], polyline_batch[pl].expand(own.numel()))
    assert torch.equal(layout.element_mask, layout.point_mask.any(-1))


@given(flat_batches())
def test_dense_to_rows_to_dense_is_exact_on_valid_slots(batch):
    rows, polyline_index, polyline_batch, num_scenes, _ = batch
    layout = vector_layout(polyline_index, polyline_batch, num_scenes)
    dense = torch.randn(*layout.shape, rows.shape[1], dtype=torch.float64)
    again = layout.to_dense(layout.to_rows(dense))
    mask = layout.point_mask
    assert torch.equal(again[mask], dense[mask])


def test_polylines_keep_their_order_within_a_scene():
    polyline_batch = torch.tensor([1, 0, 1, 1, 0])
    polyline_index = torch.tensor([4, 0, 3, 3, 2, 1])
    layout = vector_layout(polyline_index, polyline_batch)
    assert layout.shape == (2, 3, 2)
    # scene 0 holds polylines 1, 4 (in that order); scene 1 holds 0, 2, 3
    assert layout.element.tolist() == [1, 0, 2, 2, 1, 0]
    assert layout.point.tolist() == [0, 0, 0, 1, 0, 0]
    assert layout.element_mask.tolist() == [[True, True, False], [True, True, True]]


def test_round_trip_keeps_the_autograd_graph():
    rows = torch.randn(4, 6, requires_grad=True)
    layout = vector_layout(torch.tensor([0, 0, 1, 2]), torch.tensor([0, 1, 1]))
    (layout.to_rows(layout.to_dense(rows) * 2)).sum().backward()
    assert torch.equal(rows.grad, torch.full_like(rows, 2.0))


def test_group_slots_ranks_by_position():
    slot, counts = group_slots(torch.tensor([2, 0, 2, 2, 0]), 4)
    assert slot.tolist() == [0, 0, 1, 2, 1]
    assert counts.tolist() == [2, 0, 3, 0]


def test_empty_batch():
    layout = vector_layout(torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long))
    assert layout.shape == (0, 0, 1)
    assert layout.to_rows(layout.to_dense(torch.zeros(0, 5))).shape == (0, 5)


@pytest.mark.parametrize(
    ("index", "batch", "kwargs", "error", "match"),
    [
        (torch.tensor([0, 3]), torch.tensor([0, 0]), {}, ValueError, "polyline_index values"),
        (torch.tensor([0.0]), torch.tensor([0]), {}, TypeError, "polyline_index must be an integer"),
        (torch.tensor([[0]]), torch.tensor([0]), {}, ValueError, r"polyline_index must have shape \(V,\)"),
        (torch.tensor([0]), torch.tensor([-1]), {}, ValueError, "polyline_batch values"),
        (torch.tensor([0]), torch.tensor([2]), {"num_scenes": 1}, ValueError, "num_scenes=1"),
        ([0], torch.tensor([0]), {}, TypeError, "torch.Tensor"),
    ],
)
def test_bad_indices_name_the_argument(index, batch, kwargs, error, match):
    with pytest.raises(error, match=match):
        vector_layout(index, batch, **kwargs)


def test_wrong_row_count_is_refused():
    layout = vector_layout(torch.tensor([0, 0]), torch.tensor([0]))
    with pytest.raises(ValueError, match=r"rows must have shape \(V=2, D\)"):
        layout.to_dense(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="dense must have shape"):
        layout.to_rows(torch.zeros(1, 1, 3, 5))
