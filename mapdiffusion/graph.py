"""Graph primitives in plain torch: radius search, edge coalescing and scatter reductions.

These replace the compiled PyG extensions (``torch-cluster``, ``torch-scatter``) that mapdiffusion
never depends on. :func:`radius` and :func:`radius_graph` follow ``torch_cluster``'s signatures,
semantics and output order (see each docstring); the search is chunked so that peak memory is
bounded by ``max_chunk_pairs`` point pairs whatever the number of points.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

_DEFAULT_CHUNK_PAIRS = 1 << 22
_GROUP_PAIRS = 1 << 13
"""Consecutive examples share one block only while it stays this small: a block spanning several
examples also computes every cross-example pair, which is wasted work (measured on 32 map graphs of
52 polygons: 0.33 s per radius graph with one block for all, 0.026 s with blocks of 8192 pairs)."""
_REDUCTIONS = ("sum", "mean", "max", "min")
_FLOWS = ("source_to_target", "target_to_source")


def _check_points(name: str, points: torch.Tensor) -> torch.Tensor:
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(points).__name__}")
    if points.dim() == 1:
        points = points.view(-1, 1)
    if points.dim() != 2:
        raise ValueError(f"{name} must have shape (N, F) or (N,), got {tuple(points.shape)}")
    return points


def _check_batch(name: str, batch: torch.Tensor | None, num: int, like: torch.Tensor) -> torch.Tensor:
    if batch is None:
        return torch.zeros(num, dtype=torch.long, device=like.device)
    if batch.dim() != 1 or batch.numel() != num:
        raise ValueError(f"{name} must have shape ({num},), got {tuple(batch.shape)}")
    return batch.long()


def _is_sorted(values: torch.Tensor) -> bool:
    return values.numel() < 2 or bool((values[1:] >= values[:-1]).all())


def radius(
    x: torch.Tensor,
    y: torch.Tensor,
    r: float,
    batch_x: torch.Tensor | None = None,
    batch_y: torch.Tensor | None = None,
    max_num_neighbors: int = 32,
    num_workers: int = 1,
    batch_size: int | None = None,
    *,
    max_chunk_pairs: int = _DEFAULT_CHUNK_PAIRS,
) -> torch.Tensor:
    """For every point of ``y``, the points of ``x`` of the same example closer than ``r``.

    A pair ``(i, j)`` is an edge when ``batch_y[i] == batch_x[j]`` and
    ``sum_f (y[i, f] - x[j, f])**2 < r**2`` (strict, computed in the inputs' dtype, as
    ``torch_cluster`` does). For each ``i`` only the first ``max_num_neighbors`` such ``j`` in
    ascending index order are kept: this is ``torch_cluster``'s CUDA behaviour; its CPU kernel
    keeps an arbitrary subset (KD-tree order) when a point has more neighbours than that, and
    agrees with this function otherwise.

    Args:
        x: candidate neighbours (any unit; QCNet uses metres).
        y: query points, same unit and feature count as ``x``.
        r: search radius, same unit as the points.
        batch_x: example index of every point of ``x``. Unlike ``torch_cluster`` it need not be
            sorted.
        batch_y: example index of every point of ``y``.
        max_num_neighbors: most neighbours returned per query point.
        num_workers: accepted for signature compatibility with ``torch_cluster``; unused.
        batch_size: accepted for signature compatibility with ``torch_cluster``; unused.
        max_chunk_pairs: most ``(y, x)`` pairs held in memory at once.

    Shapes:
        x: ``(N, F)`` or ``(N,)``; y: ``(M, F)`` or ``(M,)``; batch_x: ``(N,)``; batch_y: ``(M,)``.
        Returns ``(2, E)``.

    Returns:
        ``edge_index`` (``torch.long``) with row 0 indexing ``y`` and row 1 indexing ``x``, sorted
        by row 0 and then by row 1.

    Raises:
        TypeError: ``x`` or ``y`` is not a tensor.
        ValueError: shapes disagree, or ``r`` or ``max_chunk_pairs`` is not positive.
    """
    del num_workers, batch_size  # scheduling knobs of the compiled kernel; irrelevant here
    x = _check_points("x", x)
    y = _check_points("y", y)
    if x.size(1) != y.size(1):
        raise ValueError(
            f"x and y must have the same feature count, got x {tuple(x.shape)}, y {tuple(y.shape)}"
        )
    if max_chunk_pairs < 1:
        raise ValueError(f"max_chunk_pairs must be >= 1, got {max_chunk_pairs}")
    batch_x = _check_batch("batch_x", batch_x, x.size(0), x)
    batch_y = _check_batch("batch_y", batch_y, y.size(0), y)
    empty = torch.empty(2, 0, dtype=torch.long, device=x.device)
    if x.size(0) == 0 or y.size(0) == 0 or max_num_neighbors < 1:
        return empty

    # Stable sorts by example: within an example the original index order is kept, so the
    # "first max_num_neighbors in ascending index" rule survives mapping the indices back.
    perm_x = perm_y = None
    if not _is_sorted(batch_x):
        batch_x, perm_x = torch.sort(batch_x, stable=True)
        x = x[perm_x]
    if not _is_sorted(batch_y):
        batch_y, perm_y = torch.sort(batch_y, stable=True)
        y = y[perm_y]

    num_examples = int(max(batch_x.max(), batch_y.max())) + 1
    bounds = torch.arange(num_examples + 1, device=x.device)
    ptr_x = torch.searchsorted(batch_x, bounds).tolist()
    ptr_y = torch.searchsorted(batch_y, bounds).tolist()
    width = x.size(1)
    r2 = r * r
    rows, cols = [], []
    x, y = x.detach(), y.detach()  # indices only: no autograd graph over the pair blocks
    blocks = _chunks(ptr_x, ptr_y, max(1, max_chunk_pairs // width), min(_GROUP_PAIRS, max_chunk_pairs))
    for y_start, y_end, x_start, x_end in blocks:
        y_c, x_c = y[y_start:y_end], x[x_start:x_end]
        dist2 = (y_c.unsqueeze(1) - x_c.unsqueeze(0)).pow(2).sum(-1)
        hit = (dist2 < r2) & (batch_y[y_start:y_end].unsqueeze(1) == batch_x[x_start:x_end])
        hit &= hit.cumsum(dim=1) <= max_num_neighbors
        row, col = hit.nonzero(as_tuple=True)  # row-major: sorted by y, then x
        rows.append(row + y_start)
        cols.append(col + x_start)
    if not rows:
        return empty
    row, col = torch.cat(rows), torch.cat(cols)
    if perm_x is not None:
        col = perm_x[col]
    if perm_y is not None:
        row = perm_y[row]
        order = torch.sort(row, stable=True).indices  # within a query, x order is ascending
        row, col = row[order], col[order]
    return torch.stack([row, col], dim=0)


def _chunks(
    ptr_x: list[int], ptr_y: list[int], max_pairs: int, group_pairs: int | None = None
) -> list[tuple[int, int, int, int]]:
    """Split sorted-by-example queries into ``(y_start, y_end, x_start, x_end)`` blocks.

    Consecutive examples are grouped while the block's ``queries x candidates`` stays within
    ``group_pairs`` (``max_pairs`` when None); an example larger than ``max_pairs`` on its own is
    split along its queries.
    """
    group_pairs = max_pairs if group_pairs is None else min(group_pairs, max_pairs)
    blocks: list[tuple[int, int, int, int]] = []
    group: list[int] | None = None  # [y_start, y_end, x_start, x_end]
    for b in range(len(ptr_y) - 1):
        ys, ye, xs, xe = ptr_y[b], ptr_y[b + 1], ptr_x[b], ptr_x[b + 1]
        if ys == ye or xs == xe:
            continue
        if group is not None and (ye - group[0]) * (xe - group[2]) <= group_pairs:
            group[1], group[3] = ye, xe
            continue
        if group is not None:
            blocks.append(tuple(group))  # type: ignore[arg-type]
        step = max(1, max_pairs // (xe - xs))
        for start in range(ys, ye, step):
            blocks.append((start, min(start + step, ye), xs, xe))
        group = list(blocks.pop())
    if group is not None:
        blocks.append(tuple(group))  # type: ignore[arg-type]
    return blocks


def radius_graph(
    x: torch.Tensor,
    r: float,
    batch: torch.Tensor | None = None,
    loop: bool = False,
    max_num_neighbors: int = 32,
    flow: str = "source_to_target",
    num_workers: int = 1,
    batch_size: int | None = None,
    *,
    max_chunk_pairs: int = _DEFAULT_CHUNK_PAIRS,
) -> torch.Tensor:
    """Edges between all points of the same example closer than ``r``, as ``torch_cluster``.

    Runs :func:`radius` of ``x`` against itself with ``max_num_neighbors`` (``loop=True``) or
    ``max_num_neighbors + 1`` (``loop=False``) and then drops self-loops when ``loop`` is false.
    As in ``torch_cluster``, a point whose self-match falls outside its first
    ``max_num_neighbors + 1`` neighbours in index order keeps ``max_num_neighbors + 1`` edges.

    Args:
        x: point coordinates (any unit).
        r: radius, same unit as ``x``.
        batch: example index of every point; need not be sorted.
        loop: keep self-loops.
        max_num_neighbors: most neighbours per point (see above for the ``loop=False`` quirk).
        flow: ``"source_to_target"``: row 0 is the neighbour (message source) and row 1 the
            centre point (message target); ``"target_to_source"`` swaps the rows.
        num_workers: unused; for ``torch_cluster`` compatibility.
        batch_size: unused; for ``torch_cluster`` compatibility.
        max_chunk_pairs: most point pairs held in memory at once.

    Shapes:
        x: ``(N, F)`` or ``(N,)``; batch: ``(N,)``. Returns ``(2, E)``.

    Returns:
        ``edge_index`` (``torch.long``) sorted by the centre point, then by the neighbour.

    Raises:
        ValueError: ``flow`` is not one of the two flows, or shapes are wrong.
    """
    if flow not in _FLOWS:
        raise ValueError(f"flow must be one of {_FLOWS}, got {flow!r}")
    edge_index = radius(
        x,
        x,
        r,
        batch,
        batch,
        max_num_neighbors if loop else max_num_neighbors + 1,
        num_workers,
        batch_size,
        max_chunk_pairs=max_chunk_pairs,
    )
    if flow == "source_to_target":
        row, col = edge_index[1], edge_index[0]
    else:
        row, col = edge_index[0], edge_index[1]
    if not loop:
        keep = row != col
        row, col = row[keep], col[keep]
    return torch.stack([row, col], dim=0)


def _expand_index(index: torch.Tensor, src: torch.Tensor, dim: int) -> torch.Tensor:
    if index.dim() != 1 or index.numel() != src.size(dim):
        raise ValueError(
            f"index must have shape ({src.size(dim)},) to match src {tuple(src.shape)} along "
            f"dim {dim}, got {tuple(index.shape)}"
        )
    shape = [1] * src.dim()
    shape[dim] = -1
    return index.long().view(shape).expand_as(src)


def _out_shape(src: torch.Tensor, index: torch.Tensor, dim: int, dim_size: int | None) -> list[int]:
    if dim_size is None:
        dim_size = int(index.max()) + 1 if index.numel() > 0 else 0
    shape = list(src.shape)
    shape[dim] = dim_size
    return shape


def scatter_sum(
    src: torch.Tensor, index: torch.Tensor, dim: int = 0, dim_size: int | None = None
) -> torch.Tensor:
    """Sum the slices of ``src`` along ``dim`` that share an ``index``.

    Args:
        src: values to reduce.
        index: group of every slice of ``src`` along ``dim``.
        dim: the reduced dimension.
        dim_size: number of groups; ``index.max() + 1`` when omitted.

    Shapes:
        src: ``(..., E, ...)`` with ``E`` at ``dim``; index: ``(E,)``. Returns ``src``'s shape with
        ``dim_size`` at ``dim``.

    Returns:
        Per-group sums; empty groups are zero.

    Raises:
        ValueError: ``index`` does not match ``src`` along ``dim``.
    """
    dim = dim % src.dim()
    out = src.new_zeros(_out_shape(src, index, dim, dim_size))
    _expand_index(index, src, dim)  # validates
    return out.index_add_(dim, index.long(), src)


def scatter_mean(
    src: torch.Tensor, index: torch.Tensor, dim: int = 0, dim_size: int | None = None
) -> torch.Tensor:
    """Average of the slices of ``src`` sharing an ``index``; empty groups are zero.

    Args, Shapes, Raises: as :func:`scatter_sum`.
    """
    dim = dim % src.dim()
    total = scatter_sum(src, index, dim, dim_size)
    count = torch.zeros(total.size(dim), dtype=src.dtype, device=src.device)
    count.index_add_(0, index.long(), torch.ones_like(index, dtype=src.dtype))
    shape = [1] * src.dim()
    shape[dim] = -1
    return total / count.clamp(min=1).view(shape)


def scatter_max(
    src: torch.Tensor, index: torch.Tensor, dim: int = 0, dim_size: int | None = None
) -> torch.Tensor:
    """Element-wise maximum of the slices of ``src`` sharing an ``index``; empty groups are zero.

    Args, Shapes, Raises: as :func:`scatter_sum`. Gradients flow to the maximal entries.
    """
    dim = dim % src.dim()
    out = src.new_zeros(_out_shape(src, index, dim, dim_size))
    return out.scatter_reduce(dim, _expand_index(index, src, dim), src, "amax", include_self=False)


def scatter_softmax(
    src: torch.Tensor, index: torch.Tensor, dim: int = 0, dim_size: int | None = None
) -> torch.Tensor:
    """Softmax of ``src`` over the entries that share an ``index`` (e.g. the edges into a node).

    ``out[e] = exp(src[e] - m) / (sum_{e': index[e'] = index[e]} exp(src[e'] - m) + 1e-16)`` with
    ``m`` the group maximum, as ``torch_geometric.utils.softmax``.

    Args, Raises: as :func:`scatter_sum`.

    Shapes:
        src: ``(..., E, ...)``; index: ``(E,)``. Returns ``src``'s shape.
    """
    dim = dim % src.dim()
    if src.size(dim) == 0:
        return src.clone()
    expanded = _expand_index(index, src, dim)
    group_max = scatter_max(src.detach(), index, dim, dim_size)
    shifted = (src - group_max.gather(dim, expanded)).exp()
    denom = scatter_sum(shifted, index, dim, dim_size).gather(dim, expanded)
    return shifted / (denom + 1e-16)


def coalesce(
    edge_index: torch.Tensor,
    edge_attr: torch.Tensor | None = None,
    num_nodes: int | None = None,
    reduce: str = "sum",
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Sort edges by ``(row 0, row 1)`` and merge duplicates, reducing their attributes.

    Matches ``torch_geometric.utils.coalesce`` (default ``sort_by_row=True``) on the edges and their
    order.

    Args:
        edge_index: edges.
        edge_attr: one attribute row per edge, or ``None``.
        num_nodes: node count; ``edge_index.max() + 1`` when omitted.
        reduce: how duplicate attributes merge: ``"sum"``, ``"mean"``, ``"max"`` or ``"min"``.

    Shapes:
        edge_index: ``(2, E)``; edge_attr: ``(E, ...)``. Returns ``(2, E')`` and ``(E', ...)``.

    Returns:
        The coalesced ``edge_index`` and ``edge_attr`` (``None`` if none was given).

    Raises:
        ValueError: bad shapes or an unknown ``reduce``.
    """
    if edge_index.dim() != 2 or edge_index.size(0) != 2:
        raise ValueError(f"edge_index must have shape (2, E), got {tuple(edge_index.shape)}")
    if reduce not in _REDUCTIONS:
        raise ValueError(f"reduce must be one of {_REDUCTIONS}, got {reduce!r}")
    if edge_attr is not None and edge_attr.size(0) != edge_index.size(1):
        raise ValueError(
            f"edge_attr must have {edge_index.size(1)} rows to match edge_index, got {tuple(edge_attr.shape)}"
        )
    if edge_index.size(1) == 0:
        return edge_index.long(), edge_attr
    if num_nodes is None:
        num_nodes = int(edge_index.max()) + 1
    key = edge_index[0].long() * num_nodes + edge_index[1].long()
    unique_key, inverse = torch.unique(key, sorted=True, return_inverse=True)
    out_index = torch.stack([unique_key // num_nodes, unique_key % num_nodes], dim=0)
    if edge_attr is None:
        return out_index, None
    size = unique_key.numel()
    if reduce == "sum":
        out_attr = scatter_sum(edge_attr, inverse, 0, size)
    elif reduce == "mean":
        out_attr = scatter_mean(edge_attr, inverse, 0, size)
    else:
        out_attr = edge_attr.new_zeros((size, *edge_attr.shape[1:])).scatter_reduce(
            0, _expand_index(inverse, edge_attr, 0), edge_attr, "a" + reduce, include_self=False
        )
    return out_index, out_attr


def merge_edges(
    edge_indices: Sequence[torch.Tensor],
    edge_attrs: Sequence[torch.Tensor] | None = None,
    reduce: str = "sum",
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Concatenate edge lists and :func:`coalesce` them (QCNet's ``utils.merge_edges``).

    Args:
        edge_indices: edge lists, each ``(2, E_k)``.
        edge_attrs: one attribute tensor per list, each ``(E_k, ...)``, or ``None``.
        reduce: how attributes of an edge present in several lists merge.

    Returns:
        The merged ``(2, E)`` edge index, sorted by row 0 then row 1, and its attributes.
    """
    edge_index = torch.cat(list(edge_indices), dim=1)
    edge_attr = torch.cat(list(edge_attrs), dim=0) if edge_attrs is not None else None
    return coalesce(edge_index, edge_attr, reduce=reduce)
