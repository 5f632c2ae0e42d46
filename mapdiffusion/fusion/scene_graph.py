"""A heterogeneous traffic-scene graph and its encoder, and the graph → BEV scatter.

DiffSemanticFusion encodes the scene as a heterogeneous graph (SemanticFormer's, not released)
whose node features are scattered onto the BEV grid. This is an open version of it, one
``torch_geometric`` ``HeteroData`` per scene, in the agent's frame (m):

Node types (``x`` features, ``pos`` the node's anchor in m):

* ``agent``: ``[x, y, cos ψ, sin ψ, vx, vy, length, width]`` now (agent 0 is the target);
* ``lane`` (centrelines), ``line`` (dividers and boundaries), ``crossing``: per element, its
  mean point, its direction from first to last point as ``cos, sin``, its length (m) and its
  ``P`` points relative to the mean, flattened (``5 + 2P`` features); ``pos`` is the mean point.

Edge types (each with its reverse, prefixed ``rev_``, so every node type receives messages):

* ``(agent, near, agent)``: agents within ``agent_radius`` of each other (both directions);
* ``(agent, on, lane)``: each agent to the lanes whose nearest point is within ``lane_radius``
  and whose local direction is within 45° of the agent's heading;
* ``(lane, succ, lane)``: the last point of one lane within ``join_radius`` of the first of the
  next; ``(lane, neighbour, lane)``: lanes whose mean points are within ``neighbour_radius``
  and whose directions agree within 30°, not already successors;
* ``(line, bounds, lane)`` and ``(crossing, crosses, lane)``: an element with a point within
  ``lane_radius`` of a point of the lane.

:class:`SceneGraphEncoder` embeds each node type with its own MLP and runs ``HGTConv`` layers
(Hu et al., 2020; pure Python in PyG). :func:`scatter_to_bev` adds every node's feature into the
pixel of its ``pos`` (channel-wise addition onto the raster's grid).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch_geometric.data import Batch, HeteroData

from mapdiffusion.data.schema import ElementClass
from mapdiffusion.fusion.raster import RasterConfig

NODE_TYPES = ("agent", "lane", "line", "crossing")
EDGE_TYPES = (
    ("agent", "near", "agent"),
    ("agent", "on", "lane"),
    ("lane", "succ", "lane"),
    ("lane", "neighbour", "lane"),
    ("line", "bounds", "lane"),
    ("crossing", "crosses", "lane"),
)
AGENT_FEATURES = 8


def element_features(num_points: int) -> int:
    """Width of a map node's ``x`` for elements of ``num_points`` points."""
    return 5 + 2 * num_points


def metadata(include_reverse: bool = True) -> tuple[list[str], list[tuple[str, str, str]]]:
    """``(node types, edge types)`` of every scene graph, as PyG's ``metadata()`` gives them."""
    edges = list(EDGE_TYPES)
    if include_reverse:
        edges += [(d, f"rev_{r}", s) for s, r, d in EDGE_TYPES]
    return list(NODE_TYPES), edges


@dataclass(frozen=True)
class GraphConfig:
    """Distances (m) and angles that make the edges (see the module docstring)."""

    agent_radius: float = 30.0
    lane_radius: float = 2.5
    join_radius: float = 1.0
    neighbour_radius: float = 6.0


def _direction(points: torch.Tensor) -> torch.Tensor:
    d = points[:, -1] - points[:, 0]
    return d / d.norm(dim=-1, keepdim=True).clamp(min=1e-6)


def _pairs(mask: torch.Tensor) -> torch.Tensor:
    return torch.nonzero(mask).T.contiguous()


def build_scene_graph(
    map_points: torch.Tensor,
    map_classes: torch.Tensor,
    agents: torch.Tensor,
    agent_heading: torch.Tensor,
    agent_velocity: torch.Tensor,
    agent_size: torch.Tensor,
    config: GraphConfig | None = None,
) -> HeteroData:
    """The graph of one scene (see the module docstring); only valid entries are passed.

    Args:
        map_points: the scene's valid elements (m), agent frame.
        map_classes: their :class:`~mapdiffusion.data.schema.ElementClass` codes.
        agents: the valid agents' positions now (m); the target first.
        agent_heading: yaw (rad); agent_velocity: (m/s); agent_size: (length, width) (m).

    Shapes:
        map_points ``(N, P, 2)``, map_classes ``(N,)``; agents ``(A, 2)``, agent_heading ``(A,)``,
        agent_velocity ``(A, 2)``, agent_size ``(A, 2)``.

    Raises:
        ValueError: shapes that do not agree, or non-finite values.
    """
    cfg = config or GraphConfig()
    if map_points.dim() != 3 or map_points.shape[-1] != 2 or map_classes.shape != map_points.shape[:1]:
        raise ValueError(
            f"map_points must be (N, P, 2) m with map_classes (N,), got {tuple(map_points.shape)} "
            f"and {tuple(map_classes.shape)}"
        )
    a = agents.shape[0]
    if (
        agents.shape != (a, 2)
        or agent_heading.shape != (a,)
        or agent_velocity.shape != (a, 2)
        or agent_size.shape != (a, 2)
    ):
        raise ValueError(
            f"agents (A, 2), agent_heading (A,), agent_velocity (A, 2) and agent_size (A, 2) must agree, got "
            f"{tuple(agents.shape)}, {tuple(agent_heading.shape)}, {tuple(agent_velocity.shape)}, "
            f"{tuple(agent_size.shape)}"
        )
    for name, value in (("map_points", map_points), ("agents", agents), ("agent_velocity", agent_velocity)):
        if not torch.isfinite(value).all():
            raise ValueError(f"{name} holds non-finite values; pass only the valid entries")
    data = HeteroData()
    data["agent"].x = torch.cat(
        [agents, agent_heading.cos()[:, None], agent_heading.sin()[:, None], agent_velocity, agent_size], -1
    )
    data["agent"].pos = agents
    classes = map_classes.long()
    kinds = {
        "lane": classes == int(ElementClass.CENTERLINE),
        "line": (classes == int(ElementClass.DIVIDER)) | (classes == int(ElementClass.BOUNDARY)),
        "crossing": classes == int(ElementClass.PED_CROSSING),
    }
    points = {}
    for kind, keep in kinds.items():
        pts = map_points[keep]
        mean = pts.mean(1) if len(pts) else pts.new_zeros(0, 2)
        length = (pts[:, 1:] - pts[:, :-1]).norm(dim=-1).sum(-1, keepdim=True)
        rel = (pts - mean[:, None]).flatten(1)
        data[kind].x = torch.cat([mean, _direction(pts) if len(pts) else mean, length, rel], -1)
        data[kind].pos = mean
        points[kind] = pts

    near = torch.cdist(agents, agents) <= cfg.agent_radius
    near.fill_diagonal_(False)
    data["agent", "near", "agent"].edge_index = _pairs(near)

    lanes = points["lane"]
    if len(lanes) and a:
        flat = lanes.reshape(-1, 2)
        seg = torch.cat([lanes[:, 1:] - lanes[:, :-1], lanes[:, -1:] - lanes[:, -2:-1]], 1).reshape(-1, 2)
        dist = torch.cdist(agents, flat).reshape(a, len(lanes), -1)
        best = dist.argmin(-1)  # (A, L) nearest point of each lane
        direction = seg.reshape(len(lanes), -1, 2)[torch.arange(len(lanes))[None], best]  # (A, L, 2)
        heading = torch.stack([agent_heading.cos(), agent_heading.sin()], -1)[:, None]
        cos = (direction * heading).sum(-1) / direction.norm(dim=-1).clamp(min=1e-6)
        on = (dist.min(-1).values <= cfg.lane_radius) & (cos >= math.cos(math.pi / 4))
    else:
        on = torch.zeros(a, len(lanes), dtype=torch.bool, device=map_points.device)
    data["agent", "on", "lane"].edge_index = _pairs(on)

    if len(lanes):
        succ = torch.cdist(lanes[:, -1], lanes[:, 0]) <= cfg.join_radius
        succ.fill_diagonal_(False)
        d = _direction(lanes)
        aligned = d @ d.T >= math.cos(math.pi / 6)
        neighbour = (
            (torch.cdist(lanes.mean(1), lanes.mean(1)) <= cfg.neighbour_radius) & aligned & ~succ & ~succ.T
        )
        neighbour.fill_diagonal_(False)
    else:
        succ = neighbour = torch.zeros(0, 0, dtype=torch.bool, device=map_points.device)
    data["lane", "succ", "lane"].edge_index = _pairs(succ)
    data["lane", "neighbour", "lane"].edge_index = _pairs(neighbour)
    for kind, rel in (("line", "bounds"), ("crossing", "crosses")):
        other = points[kind]
        if len(other) and len(lanes):
            gap = torch.cdist(other.reshape(-1, 2), lanes.reshape(-1, 2))
            gap = gap.reshape(len(other), other.shape[1], len(lanes), -1).amin((1, 3))
            touch = gap <= cfg.lane_radius
        else:
            touch = torch.zeros(len(other), len(lanes), dtype=torch.bool, device=map_points.device)
        data[kind, rel, "lane"].edge_index = _pairs(touch)
    for src, rel, dst in EDGE_TYPES:
        data[dst, f"rev_{rel}", src].edge_index = data[src, rel, dst].edge_index.flip(0)
    return data


class SceneGraphEncoder(nn.Module):
    """Per-type input MLPs, then ``HGTConv`` layers over :func:`metadata`'s types.

    Args:
        num_points: ``P`` of the map elements.
        hidden_dim: node feature width.
        num_layers, num_heads: HGT layers and heads.

    Shapes:
        a ``Batch`` of :func:`build_scene_graph` graphs in; ``{node type: (num nodes, hidden_dim)}`` out.
    """

    def __init__(
        self, num_points: int, hidden_dim: int = 64, num_layers: int = 2, num_heads: int = 2
    ) -> None:
        super().__init__()
        from torch_geometric.nn import HGTConv

        widths = {"agent": AGENT_FEATURES, **{k: element_features(num_points) for k in NODE_TYPES[1:]}}
        self.embed = nn.ModuleDict(
            {
                k: nn.Sequential(
                    nn.Linear(w, hidden_dim),
                    nn.LayerNorm(hidden_dim),
                    nn.ReLU(),
                    nn.Linear(hidden_dim, hidden_dim),
                )
                for k, w in widths.items()
            }
        )
        self.layers = nn.ModuleList(
            HGTConv(hidden_dim, hidden_dim, metadata(), num_heads) for _ in range(num_layers)
        )
        self.scale = 10.0  # m that become 1 at the input
        self.num_points = num_points

    def forward(self, graph: HeteroData) -> dict[str, torch.Tensor]:
        x = {}
        for kind in NODE_TYPES:
            feat = graph[kind].x
            if feat.shape[-1] != self.embed[kind][0].in_features:
                raise ValueError(
                    f"graph[{kind!r}].x must have {self.embed[kind][0].in_features} features "
                    f"(P = {self.num_points}), got {feat.shape[-1]}"
                )
            x[kind] = self.embed[kind](feat / self.scale)
        edges = {k: graph[k].edge_index for k in metadata()[1]}
        for layer in self.layers:
            out = layer(x, edges)
            # HGTConv drops types that receive no message; keep them as they were
            x = {k: x[k] + out[k] if out.get(k) is not None else x[k] for k in x}
        return x


def scatter_to_bev(
    features: dict[str, torch.Tensor], graph: HeteroData, config: RasterConfig, num_scenes: int
) -> torch.Tensor:
    """Add every node's feature into the BEV pixel of its ``pos`` (nodes outside are dropped).

    Args:
        features: ``{node type: (num nodes, C)}``, e.g. :class:`SceneGraphEncoder`'s output.
        graph: the ``Batch`` the features came from (``pos`` and, for a batch, ``batch``).
        config: the raster's grid.
        num_scenes: ``B``.

    Shapes:
        Returns ``(B, C, H, W)``.
    """
    h, w = config.shape
    c = next(iter(features.values())).shape[-1]
    flat = next(iter(features.values())).new_zeros(num_scenes * h * w, c)
    for kind, feat in features.items():
        store = graph[kind]
        row, col, inside = config.pixel_of(store.pos)
        scene = store.batch if "batch" in store else torch.zeros_like(row)
        index = (scene * h + row) * w + col
        flat.index_add_(0, index[inside], feat[inside])
    return flat.reshape(num_scenes, h, w, c).permute(0, 3, 1, 2)


def batch_graphs(graphs: list[HeteroData]) -> Batch:
    """A ``Batch`` of scene graphs (every node and edge type present in each)."""
    return Batch.from_data_list(graphs)
