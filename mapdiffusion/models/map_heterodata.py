"""Convert plain map-element polylines into QCNet's ``HeteroData`` map graph.

Each element becomes one ``map_polygon``; each of its segments becomes one ``map_point`` placed at
the segment's start, as upstream QCNet's ``ArgoverseV2Dataset.get_map_features`` builds lanes (the
fields are those of :mod:`mapdiffusion.models.qcnet_fields`, the element being its own centerline).
Element classes (mapdiffusion's ``ElementClass``: divider, boundary, pedestrian crossing,
centerline) are taken as ints, names or Enum members, so this module does not import the data
package.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch_geometric.data import HeteroData

from mapdiffusion.models.qcnet_fields import (
    PL2PL,
    PT2PL,
    ElementType,
    PointSide,
    PointType,
    PolygonIsIntersection,
    PolygonToPolygonType,
    PolygonType,
    segment_magnitude,
    segment_orientation,
)

#: class-id order of mapdiffusion's ``ElementClass``.
DEFAULT_CLASS_NAMES: tuple[str, ...] = ("DIVIDER", "BOUNDARY", "PED_CROSSING", "CENTERLINE")


@dataclass(frozen=True)
class ElementEncoding:
    """The QCNet categories given to one element class.

    Attributes:
        polygon_type: code of ``map_polygon.type``.
        point_type: code of ``map_point.type`` for all the element's points.
        point_side: code of ``map_point.side`` for all the element's points.
        is_intersection: code of ``map_polygon.is_intersection``.
    """

    polygon_type: int
    point_type: int
    point_side: int = int(PointSide.CENTER)
    is_intersection: int = int(PolygonIsIntersection.NONE)


#: Default encodings per dataset. Every element is its own polygon, so its points are ``CENTER``
#: (upstream uses LEFT/RIGHT only for a lane's boundaries). Argoverse 2 has no road-edge mark:
#: boundaries use ``NONE`` (an unpainted lane edge), dividers ``DASHED_WHITE``.
DEFAULT_ENCODINGS: dict[str, dict[str, ElementEncoding]] = {
    "argoverse_v2": {
        "DIVIDER": ElementEncoding(int(PolygonType.VEHICLE), int(PointType.DASHED_WHITE)),
        "BOUNDARY": ElementEncoding(int(PolygonType.VEHICLE), int(PointType.NONE)),
        "PED_CROSSING": ElementEncoding(int(PolygonType.PEDESTRIAN), int(PointType.CROSSWALK)),
        "CENTERLINE": ElementEncoding(int(PolygonType.VEHICLE), int(PointType.CENTERLINE)),
    },
    "nuscenes": {e.name: ElementEncoding(int(e), int(e)) for e in ElementType},
}


def _class_name(value: int | str | enum.Enum, class_names: Sequence[str], index: int) -> str:
    if isinstance(value, enum.Enum):
        return value.name.upper()
    if isinstance(value, str):
        return value.upper()
    code = int(value)
    if not 0 <= code < len(class_names):
        raise ValueError(f"classes[{index}] = {code} is outside class_names (0..{len(class_names) - 1})")
    return class_names[code].upper()


def _pairs(name: str, pairs: Sequence[tuple[int, int]] | None, num: int) -> np.ndarray:
    array = np.asarray(pairs if pairs is not None else [], dtype=np.int64).reshape(-1, 2)
    if len(array) and (array.min() < 0 or array.max() >= num):
        raise ValueError(f"{name} must hold element indices in [0, {num}), got {array.tolist()}")
    return array


def _topology(
    num: int,
    successors: Sequence[tuple[int, int]] | None,
    left_neighbors: Sequence[tuple[int, int]] | None,
    right_neighbors: Sequence[tuple[int, int]] | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """pl2pl edges in upstream's convention and order: per target, PRED, SUCC, LEFT, RIGHT."""
    succ = _pairs("successors", successors, num)
    left = _pairs("left_neighbors", left_neighbors, num)
    right = _pairs("right_neighbors", right_neighbors, num)
    # (source, target, type): "b follows a" gives a -> b (PRED: a precedes b) and b -> a (SUCC).
    relations = (
        [(a, b, PolygonToPolygonType.PRED) for a, b in succ]
        + [(b, a, PolygonToPolygonType.SUCC) for a, b in succ]
        + [(n, e, PolygonToPolygonType.LEFT) for e, n in left]
        + [(n, e, PolygonToPolygonType.RIGHT) for e, n in right]
    )
    relations.sort(key=lambda rel: (rel[1], int(rel[2])))  # stable: keeps input order within
    edge_index = torch.tensor(
        [[s for s, _, _ in relations], [t for _, t, _ in relations]], dtype=torch.long
    ).reshape(2, -1)
    edge_type = torch.tensor([int(k) for _, _, k in relations], dtype=torch.uint8)
    return edge_index, edge_type


def map_to_heterodata(
    polylines: Sequence[np.ndarray | torch.Tensor],
    classes: Sequence[int | str | enum.Enum],
    *,
    class_names: Sequence[str] = DEFAULT_CLASS_NAMES,
    dataset: str = "argoverse_v2",
    successors: Sequence[tuple[int, int]] | None = None,
    left_neighbors: Sequence[tuple[int, int]] | None = None,
    right_neighbors: Sequence[tuple[int, int]] | None = None,
    encodings: Mapping[str, ElementEncoding] | None = None,
) -> HeteroData:
    """Build QCNet's map graph from element polylines.

    Polygon ``n`` sits at the first vertex of polyline ``n`` with the heading of its first segment
    (rad); its points are the ``K_n - 1`` segment start vertices with the segment heading
    (``orientation``, rad) and planar length (``magnitude``, m). With 3-D polylines ``height`` is
    the segment's z change (m) and the polygon's the first segment's z change, as upstream.
    Unlike upstream, a pedestrian crossing stays one polygon (upstream adds a reversed copy).

    Args:
        polylines: one ``(K_n, C)`` vertex array per element, ``C`` 2 (x, y) or 3 (x, y, z), in
            metres, ``K_n >= 2``; all elements share ``C``. Tensors keep their device and autograd
            graph (converted to float32), so positions and descriptors stay differentiable.
        classes: the class of every element: an int id (indexing ``class_names``), a name, or an
            Enum member (its ``name`` is used).
        class_names: names of the int ids, in mapdiffusion's ``ElementClass`` order by default.
        dataset: vocabulary of the codes written: ``"argoverse_v2"`` or ``"nuscenes"``.
        successors: pairs ``(a, b)``: element ``b`` continues element ``a`` (lane topology).
        left_neighbors: pairs ``(e, n)``: ``n`` is the left neighbour of ``e``.
        right_neighbors: pairs ``(e, n)``: ``n`` is the right neighbour of ``e``.
        encodings: QCNet categories per upper-case class name; defaults to
            ``DEFAULT_ENCODINGS[dataset]``.

    Shapes:
        ``N`` elements, ``P = sum_n (K_n - 1)`` points. ``map_polygon``: position ``(N, C)``,
        orientation ``(N,)``, [height ``(N,)``], type / is_intersection ``(N,)`` uint8.
        ``map_point``: position ``(P, C)``, orientation / magnitude [/ height] ``(P,)``,
        type / side ``(P,)`` uint8. pt2pl ``edge_index`` ``(2, P)``; pl2pl ``edge_index`` ``(2, E)``
        and ``type`` ``(E,)`` uint8.

    Returns:
        The ``HeteroData``; several of them collate with ``torch_geometric.data.Batch``.

    Raises:
        ValueError: mismatched lengths, a polyline that is not ``(K, 2|3)`` with ``K >= 2``, mixed
            ``C``, an unknown class or dataset, or connectivity indices out of range.
    """
    if len(polylines) != len(classes):
        raise ValueError(
            f"polylines and classes must have the same length, got {len(polylines)} and {len(classes)}"
        )
    if encodings is None:
        if dataset not in DEFAULT_ENCODINGS:
            raise ValueError(f"dataset must be one of {sorted(DEFAULT_ENCODINGS)}, got {dataset!r}")
        encodings = DEFAULT_ENCODINGS[dataset]
    arrays = [
        p.to(torch.float32)
        if isinstance(p, torch.Tensor)
        else torch.as_tensor(np.asarray(p, dtype=np.float32))
        for p in polylines
    ]
    for n, a in enumerate(arrays):
        if a.dim() != 2 or a.size(0) < 2 or a.size(1) not in (2, 3):
            raise ValueError(
                f"polylines[{n}] must have shape (K, 2) or (K, 3) with K >= 2, got {tuple(a.shape)}"
            )
    dims = {a.size(1) for a in arrays}
    if len(dims) > 1:
        raise ValueError(f"all polylines must share their coordinate count, got {sorted(dims)}")
    dim = dims.pop() if dims else 2
    device = arrays[0].device if arrays else torch.device("cpu")
    codes = []
    for n, value in enumerate(classes):
        name = _class_name(value, class_names, n)
        if name not in encodings:
            raise ValueError(f"classes[{n}] = {name!r} has no encoding; known: {sorted(encodings)}")
        codes.append(encodings[name])

    def cat(parts: list[torch.Tensor]) -> torch.Tensor:
        return torch.cat(parts) if parts else torch.zeros(0, dim, device=device)

    def codes_of(field: str) -> torch.Tensor:
        return torch.tensor([getattr(c, field) for c in codes], dtype=torch.uint8, device=device)

    num = len(arrays)
    vectors = [a[1:] - a[:-1] for a in arrays]
    counts = torch.tensor([len(v) for v in vectors], dtype=torch.long, device=device)
    seg = cat(vectors)
    first = cat([v[:1] for v in vectors])

    data = HeteroData()
    pl = data["map_polygon"]
    pl.num_nodes = num
    pl.position = cat([a[:1] for a in arrays])
    pl.orientation = segment_orientation(first)
    if dim == 3:
        pl.height = first[:, 2]
    pl.type = codes_of("polygon_type")
    pl.is_intersection = codes_of("is_intersection")

    pt = data["map_point"]
    pt.num_nodes = int(counts.sum())
    pt.position = cat([a[:-1] for a in arrays])
    pt.orientation = segment_orientation(seg)
    pt.magnitude = segment_magnitude(seg)
    if dim == 3:
        pt.height = seg[:, 2]
    pt.type = codes_of("point_type").repeat_interleave(counts)
    pt.side = codes_of("point_side").repeat_interleave(counts)

    polygon_of_point = torch.arange(num, device=device).repeat_interleave(counts)
    data[PT2PL].edge_index = torch.stack([torch.arange(pt.num_nodes, device=device), polygon_of_point])
    edge_index, edge_type = _topology(num, successors, left_neighbors, right_neighbors)
    data[PL2PL].edge_index, data[PL2PL].type = edge_index.to(device), edge_type.to(device)
    return data
