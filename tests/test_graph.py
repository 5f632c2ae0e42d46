"""Tests of mapdiffusion.graph against brute-force references and torch_cluster's examples."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from torch_geometric.utils import coalesce as pyg_coalesce
from torch_geometric.utils import softmax as pyg_softmax

from mapdiffusion.graph import (
    coalesce,
    merge_edges,
    radius,
    radius_graph,
    scatter_max,
    scatter_mean,
    scatter_softmax,
    scatter_sum,
)


def brute_radius(x, y, r, batch_x, batch_y, k):
    """O(N M) reference: per query in index order, the first k same-example x with d^2 < r^2."""
    rows, cols = [], []
    for i in range(len(y)):
        found = 0
        for j in range(len(x)):
            if found >= k:
                break
            if batch_x[j] == batch_y[i] and float(((y[i] - x[j]) ** 2).sum()) < r * r:
                rows.append(i)
                cols.append(j)
                found += 1
    return torch.tensor([rows, cols], dtype=torch.long).reshape(2, -1)


def brute_radius_graph(x, r, batch, loop, k, flow="source_to_target"):
    e = brute_radius(x, x, r, batch, batch, k if loop else k + 1)
    row, col = (e[1], e[0]) if flow == "source_to_target" else (e[0], e[1])
    if not loop:
        keep = row != col
        row, col = row[keep], col[keep]
    return torch.stack([row, col])


@st.composite
def point_sets(draw, max_n=14, grid=False):
    n = draw(st.integers(0, max_n))
    m = draw(st.integers(0, max_n))
    f = draw(st.integers(1, 3))
    num_b = draw(st.integers(1, 3))
    coord = st.integers(-3, 3).map(float) if grid else st.floats(-5, 5, width=32)
    x = torch.tensor(
        draw(st.lists(st.lists(coord, min_size=f, max_size=f), min_size=n, max_size=n)),
        dtype=torch.float64,
    ).reshape(n, f)
    y = torch.tensor(
        draw(st.lists(st.lists(coord, min_size=f, max_size=f), min_size=m, max_size=m)),
        dtype=torch.float64,
    ).reshape(m, f)
    sort = draw(st.booleans())
    bx = torch.tensor(draw(st.lists(st.integers(0, num_b - 1), min_size=n, max_size=n)), dtype=torch.long)
    by = torch.tensor(draw(st.lists(st.integers(0, num_b - 1), min_size=m, max_size=m)), dtype=torch.long)
    if sort:
        bx, by = bx.sort().values, by.sort().values
    r = draw(st.sampled_from([0.5, 1.0, 2.0, 3.0])) if grid else draw(st.floats(0.1, 6.0))
    k = draw(st.integers(1, 6))
    chunk = draw(st.sampled_from([1, 3, 17, 1 << 20]))
    return x, y, bx, by, r, k, chunk


def test_radius_documented_example():
    # torch_cluster's docstring example: row 0 indexes y, row 1 indexes x.
    x = torch.tensor([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]])
    y = torch.tensor([[-1.0, 0.0], [1.0, 0.0]])
    out = radius(x, y, 1.5, torch.zeros(4, dtype=torch.long), torch.zeros(2, dtype=torch.long))
    assert out.tolist() == [[0, 0, 1, 1], [0, 1, 2, 3]]


def test_radius_graph_documented_example_and_flow():
    x = torch.tensor([[-1.0, -1.0], [-1.0, 1.0], [1.0, -1.0], [1.0, 1.0]])
    out = radius_graph(x, r=2.5, batch=torch.zeros(4, dtype=torch.long), loop=False)
    # source_to_target: row 1 is the centre (sorted), row 0 its neighbours (ascending).
    assert out.tolist() == [[1, 2, 0, 3, 0, 3, 1, 2], [0, 0, 1, 1, 2, 2, 3, 3]]
    swapped = radius_graph(x, r=2.5, flow="target_to_source")
    assert swapped.tolist() == out.flip(0).tolist()
    with pytest.raises(ValueError, match="flow"):
        radius_graph(x, r=1.0, flow="sideways")


def test_radius_is_strict_and_truncates_in_index_order():
    x = torch.tensor([[1.0], [0.0], [2.0], [-1.0], [0.5]])
    y = torch.tensor([[0.0]])
    assert radius(x, y, 1.0).tolist() == [[0, 0], [1, 4]]  # |1| and |-1| are not < 1
    assert radius(x, y, 1.5, max_num_neighbors=2).tolist() == [[0, 0], [0, 1]]


def test_radius_graph_max_neighbors_quirk():
    # loop=False asks for k + 1 neighbours then drops the self-match; when the self-match is not
    # among the first k + 1 in index order, k + 1 neighbours remain (torch_cluster CUDA too).
    x = torch.zeros(4, 1)
    out = radius_graph(x, r=1.0, max_num_neighbors=1)
    assert out.tolist() == [[1, 0, 0, 1, 0, 1], [0, 1, 2, 2, 3, 3]]


def test_radius_empty_inputs():
    x, y = torch.zeros(0, 2), torch.rand(3, 2)
    for a, b in ((x, y), (y, x), (x, x)):
        out = radius(a, b, 1.0)
        assert out.shape == (2, 0) and out.dtype == torch.long
    assert radius_graph(torch.zeros(0, 2), 1.0, batch=torch.zeros(0, dtype=torch.long)).shape == (
        2,
        0,
    )
    assert radius_graph(torch.rand(1, 2), 1.0).shape == (2, 0)


def test_radius_rejects_bad_shapes():
    with pytest.raises(ValueError, match="feature count"):
        radius(torch.rand(3, 2), torch.rand(3, 3), 1.0)
    with pytest.raises(ValueError, match="batch_x"):
        radius(torch.rand(3, 2), torch.rand(3, 2), 1.0, batch_x=torch.zeros(2, dtype=torch.long))
    with pytest.raises(TypeError, match="x must be"):
        radius([[0.0]], torch.rand(1, 1), 1.0)


def test_radius_examples_with_no_queries_or_candidates():
    x = torch.tensor([[0.0], [0.1], [0.2]])
    bx = torch.tensor([0, 2, 2])
    y = torch.tensor([[0.0], [0.0], [0.0]])
    by = torch.tensor([1, 2, 3])
    assert radius(x, y, 1.0, bx, by).tolist() == [[1, 1], [1, 2]]


@given(point_sets())
def test_radius_matches_brute_force(case):
    x, y, bx, by, r, k, chunk = case
    expected = brute_radius(x, y, r, bx, by, k)
    assert radius(x, y, r, bx, by, k, max_chunk_pairs=chunk).tolist() == expected.tolist()


@given(point_sets(grid=True))
def test_radius_matches_brute_force_on_ties(case):
    x, y, bx, by, r, k, chunk = case  # integer grid: many distances equal r exactly
    expected = brute_radius(x, y, r, bx, by, k)
    assert radius(x, y, r, bx, by, k, max_chunk_pairs=chunk).tolist() == expected.tolist()


@given(point_sets(), st.booleans(), st.sampled_from(["source_to_target", "target_to_source"]))
def test_radius_graph_matches_brute_force(case, loop, flow):
    x, _, bx, _, r, k, chunk = case
    expected = brute_radius_graph(x, r, bx, loop, k, flow)
    out = radius_graph(x, r, bx, loop, k, flow, max_chunk_pairs=chunk)
    assert out.tolist() == expected.tolist()


@given(point_sets())
def test_radius_graph_properties(case):
    x, _, bx, _, r, _, chunk = case
    out = radius_graph(x, r, bx, loop=False, max_num_neighbors=10_000, max_chunk_pairs=chunk)
    pairs = set(map(tuple, out.t().tolist()))
    assert all(i != j for i, j in pairs)
    assert all((j, i) in pairs for i, j in pairs)  # no cap: the graph is symmetric
    assert all(bx[i] == bx[j] for i, j in pairs)
    assert len(pairs) == out.size(1)


def test_radius_float32_uses_the_inputs_dtype_for_the_threshold():
    x = torch.tensor([[0.1, 0.2]], dtype=torch.float32)
    y = torch.tensor([[0.4, 0.6]], dtype=torch.float32)
    d2 = float(((x - y) ** 2).sum())
    assert radius(x, y, d2**0.5 * 1.0001).size(1) == 1
    assert radius(x, y, d2**0.5 * 0.9999).size(1) == 0


def test_scatter_reductions_match_loops():
    src = torch.randn(7, 3)
    index = torch.tensor([2, 0, 2, 2, 0, 4, 4])
    s = scatter_sum(src, index, dim_size=5)
    m = scatter_mean(src, index, dim_size=5)
    mx = scatter_max(src, index, dim_size=5)
    for g in range(5):
        rows = src[index == g]
        if len(rows) == 0:
            assert s[g].abs().sum() == 0 and m[g].abs().sum() == 0 and mx[g].abs().sum() == 0
        else:
            torch.testing.assert_close(s[g], rows.sum(0))
            torch.testing.assert_close(m[g], rows.mean(0))
            torch.testing.assert_close(mx[g], rows.max(0).values)
    assert scatter_sum(src, index).shape == (5, 3)
    along1 = scatter_sum(src.t(), index, dim=1, dim_size=5)
    torch.testing.assert_close(along1, s.t())
    with pytest.raises(ValueError, match="index must have shape"):
        scatter_sum(src, index[:3])


def test_scatter_softmax_matches_pyg_and_sums_to_one():
    src = torch.randn(9, 2, requires_grad=True)
    index = torch.tensor([1, 1, 0, 3, 3, 3, 0, 1, 5])
    out = scatter_softmax(src, index, dim_size=6)
    torch.testing.assert_close(out, pyg_softmax(src, index, num_nodes=6))
    torch.testing.assert_close(scatter_sum(out, index, dim_size=6)[[0, 1, 3, 5]], torch.ones(4, 2))
    out.square().sum().backward()
    assert src.grad is not None and torch.isfinite(src.grad).all()
    assert scatter_softmax(torch.zeros(0, 2), torch.zeros(0, dtype=torch.long)).shape == (0, 2)


def test_coalesce_matches_pyg():
    edge_index = torch.tensor([[3, 1, 0, 1, 3, 2], [0, 2, 1, 2, 0, 2]])
    attr = torch.tensor([1, 4, 2, 3, 0, 1], dtype=torch.uint8)
    ours = coalesce(edge_index, attr, reduce="max")
    ref = pyg_coalesce(edge_index, attr.long(), reduce="max")
    assert ours[0].tolist() == ref[0].tolist()
    assert ours[1].tolist() == ref[1].tolist() and ours[1].dtype == torch.uint8
    merged, types = merge_edges([edge_index[:, :3], edge_index[:, 3:]], [attr[:3], attr[3:]], "max")
    assert merged.tolist() == ref[0].tolist() and types.tolist() == ref[1].tolist()
    empty, empty_attr = coalesce(torch.zeros(2, 0, dtype=torch.long), torch.zeros(0))
    assert empty.shape == (2, 0) and empty_attr.shape == (0,)


@given(st.lists(st.tuples(st.integers(0, 6), st.integers(0, 6)), max_size=6), st.integers(1, 20))
def test_chunks_cover_every_query_within_budget(sizes, budget):
    from mapdiffusion.graph import _chunks

    ptr_y, ptr_x = [0], [0]
    for ny, nx in sizes:
        ptr_y.append(ptr_y[-1] + ny)
        ptr_x.append(ptr_x[-1] + nx)
    blocks = _chunks(ptr_x, ptr_y, budget)
    covered = [i for ys, ye, _, _ in blocks for i in range(ys, ye)]
    assert covered == sorted(set(covered))  # disjoint, in order
    for b, (_ny, nx) in enumerate(sizes):
        if nx:  # every query with candidates is in exactly one block that holds its candidates
            for i in range(ptr_y[b], ptr_y[b + 1]):
                (blk,) = [k for k in blocks if k[0] <= i < k[1]]
                assert blk[2] <= ptr_x[b] and ptr_x[b + 1] <= blk[3]
    for ys, ye, xs, xe in blocks:
        assert (ye - ys) * (xe - xs) <= budget or ye - ys == 1
