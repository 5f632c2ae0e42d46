"""Tests of the QCNet adapter's padded layouts: exact round trips, point order, set grouping."""

from __future__ import annotations

import pytest
import torch

from mapdiffusion.adapters.qcnet_layout import sequence_layout, set_layout


def _polygons(counts, scenes):
    """pt2pl-like rows: ``counts[e]`` points per element, points numbered consecutively."""
    element = torch.repeat_interleave(torch.arange(len(counts)), torch.tensor(counts))
    point = torch.arange(element.numel())
    return element, point, torch.tensor(scenes)


def test_sequence_layout_round_trip_is_exact_and_keeps_point_order():
    element, point, batch = _polygons([3, 1, 4, 0, 2], scenes=[0, 0, 1, 1, 2])
    perm = torch.randperm(element.numel(), generator=torch.Generator().manual_seed(0))
    element, point = element[perm], point[perm]  # edges in any order
    layout = sequence_layout(element, point, batch, num_batches=4, min_points=2)
    assert layout.shape == (4, 2, 4)  # 4 scenes (the last empty), <= 2 polygons, <= 4 points
    rows = torch.randn(element.numel(), 3, dtype=torch.float64)
    padded = layout.gather(rows)
    assert torch.equal(layout.scatter(padded), rows)
    # each polygon's points sit in point-index order along P
    index = layout.gather(point[:, None].double())[..., 0]
    assert torch.equal(index[0, 0, :3], torch.tensor([0.0, 1.0, 2.0], dtype=torch.float64))
    assert torch.equal(index[1, 0], torch.tensor([4.0, 5.0, 6.0, 7.0], dtype=torch.float64))
    assert torch.equal(layout.point_mask.sum(-1), torch.tensor([[3, 1], [4, 0], [2, 0], [0, 0]]))
    # element 3 has no point: not a valid element
    assert torch.equal(layout.element_mask, layout.point_mask.any(-1))
    assert not layout.element_mask[1, 1]
    assert (padded[~layout.point_mask] == 0).all()


def test_sequence_layout_pads_to_min_points_and_handles_no_rows():
    element, point, batch = _polygons([1, 1], scenes=[0, 0])
    assert sequence_layout(element, point, batch, 1, min_points=2).shape == (1, 2, 2)
    empty = torch.zeros(0, dtype=torch.long)
    layout = sequence_layout(empty, empty, empty, 1, min_points=2)
    assert layout.shape == (1, 0, 2) and layout.num_rows == 0
    assert layout.scatter(layout.gather(torch.zeros(0, 3))).shape == (0, 3)


def test_set_layout_groups_rows_by_target():
    target = torch.tensor([2, 0, 2, 5, 2, 0])
    layout = set_layout(target)
    assert layout.shape == (3, 3, 1)  # targets 0, 2, 5; in-degree up to 3
    assert torch.equal(layout.element_mask.sum(-1), torch.tensor([2, 3, 1]))
    rows = torch.randn(6, 4)
    padded = layout.gather(rows)
    assert torch.equal(layout.scatter(padded), rows)
    assert torch.equal(padded[1, :3, 0], rows[[0, 2, 4]])  # target 2, in the given order
    assert set_layout(torch.zeros(0, dtype=torch.long)).shape == (0, 0, 1)


def test_gather_and_scatter_keep_the_autograd_graph():
    layout = set_layout(torch.tensor([1, 1, 0]))
    rows = torch.randn(3, 2, requires_grad=True)
    (layout.scatter(layout.gather(rows) * 2.0) * torch.arange(6.0).view(3, 2)).sum().backward()
    assert torch.equal(rows.grad, 2.0 * torch.arange(6.0).view(3, 2))


def test_layout_errors_name_the_argument():
    element, point, batch = _polygons([2, 2], scenes=[1, 0])
    with pytest.raises(ValueError, match="batch_of_element must be sorted"):
        sequence_layout(element, point, batch, 2)
    with pytest.raises(ValueError, match="element_of_row must index"):
        sequence_layout(element + 5, point, torch.tensor([0, 0]), 1)
    layout = set_layout(torch.tensor([0, 1]))
    with pytest.raises(ValueError, match=r"rows must have shape \(E=2, D\)"):
        layout.gather(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="padded must have shape"):
        layout.scatter(torch.zeros(1, 1, 1, 2))
