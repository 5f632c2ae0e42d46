"""A reference VectorNet (Gao et al., CVPR 2020): polyline subgraphs, then a global interaction graph.

Every map element (and, in :class:`~mapdiffusion.models.vectornet_predictor.VectorNetPredictor`,
every agent history) is a polyline of *vectors*, one row each, laid out as in the paper::

    [x_start, y_start, x_end, y_end, attributes..., polyline_id]      (m for the coordinates)

Input follows torch_geometric's flat convention: vector rows ``(V, D)``, the polyline of every row
``polyline_index (V,)`` and the scene of every polyline ``polyline_batch (L,)``.

Normalisation never mixes scenes of a batch: coordinates are centred (and optionally rotated) per
scene on that scene's target agent and divided by a fixed ``coord_scale``; the networks use
LayerNorm (never BatchNorm); the polyline features are L2-normalised one by one, as in the paper;
the global graph attends only within a scene. So a scene's output does not depend on the other
scenes in its batch.

The ``polyline_id`` column is kept for fidelity to the paper's layout (and carried untouched by
the map-diffusion adapter) but is not fed to the MLPs: grouping is given by ``polyline_index``, and
an arbitrary integer input would make the output depend on the order of the polylines.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from einops import rearrange
from torch import nn

from mapdiffusion.graph import scatter_max
from mapdiffusion.models.vectornet_layout import check_index, group_slots

#: coordinate channels of a vector row: x_start, y_start, x_end, y_end (m).
COORD_DIMS = 4


class SubgraphLayer(nn.Module):
    """One polyline-subgraph layer (eq. 2 of the paper).

    ``v_i^{l+1} = [g_enc(v_i^l), max_{j ∈ P(i)} g_enc(v_j^l)]`` with ``g_enc`` a per-vector
    ``Linear → LayerNorm → ReLU`` and the max taken over the vectors of the same polyline.

    Args:
        in_dim: width of the incoming vector features.
        hidden_dim: width of the output (half from ``g_enc``, half from the pool); even.

    Shapes:
        x: ``(V, in_dim)``; polyline_index: ``(V,)``. Returns ``(V, hidden_dim)``.
    """

    def __init__(self, in_dim: int, hidden_dim: int) -> None:
        super().__init__()
        if hidden_dim < 2 or hidden_dim % 2:
            raise ValueError(f"hidden_dim must be an even integer >= 2, got {hidden_dim}")
        half = hidden_dim // 2
        self.mlp = nn.Sequential(nn.Linear(in_dim, half), nn.LayerNorm(half), nn.ReLU())

    def forward(self, x: torch.Tensor, polyline_index: torch.Tensor, num_polylines: int) -> torch.Tensor:
        h = self.mlp(x)
        pooled = scatter_max(h, polyline_index, 0, num_polylines)
        return torch.cat([h, pooled[polyline_index]], dim=-1)


class PolylineSubgraph(nn.Module):
    """Stacked :class:`SubgraphLayer` s; the polyline feature is the max-pool of the last layer.

    Args:
        in_dim: width of the vector features.
        hidden_dim: width ``H`` of every layer and of the polyline feature.
        num_layers: subgraph layers (3 in the paper).

    Shapes:
        x: ``(V, in_dim)``; polyline_index: ``(V,)``. Returns ``(L, H)`` with ``L = num_polylines``;
        a polyline without vectors gets zeros.
    """

    def __init__(self, in_dim: int, hidden_dim: int, num_layers: int = 3) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"num_layers must be >= 1, got {num_layers}")
        dims = [in_dim] + [hidden_dim] * num_layers
        self.layers = nn.ModuleList(SubgraphLayer(a, hidden_dim) for a in dims[:-1])

    def forward(self, x: torch.Tensor, polyline_index: torch.Tensor, num_polylines: int) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x, polyline_index, num_polylines)
        pooled = scatter_max(x, polyline_index, 0, num_polylines)
        return F.normalize(pooled, p=2.0, dim=-1)


class GlobalGraph(nn.Module):
    """Self-attention over the polylines of each scene (eq. 3), never across scenes.

    Each layer is ``h ← LayerNorm(h + softmax(Q Kᵀ / sqrt(d)) V)`` with multi-head ``Q, K, V``
    projections of ``h``, masked so that a polyline attends only to polylines of its own scene.

    Args:
        hidden_dim: feature width ``H``.
        num_heads: attention heads (dividing ``H``).
        num_layers: attention layers (1 in the paper).

    Shapes:
        x: ``(L, H)``; polyline_batch: ``(L,)``. Returns ``(L, H)``.
    """

    def __init__(self, hidden_dim: int, num_heads: int = 1, num_layers: int = 1) -> None:
        super().__init__()
        if hidden_dim % num_heads:
            raise ValueError(f"num_heads={num_heads} must divide hidden_dim={hidden_dim}")
        self.num_heads = num_heads
        self.qkv = nn.ModuleList(nn.Linear(hidden_dim, 3 * hidden_dim) for _ in range(num_layers))
        self.norms = nn.ModuleList(nn.LayerNorm(hidden_dim) for _ in range(num_layers))

    def forward(self, x: torch.Tensor, polyline_batch: torch.Tensor, num_scenes: int) -> torch.Tensor:
        if x.shape[0] == 0:
            return x
        slot, counts = group_slots(polyline_batch, num_scenes)
        dense = x.new_zeros(num_scenes, int(counts.max()), x.shape[1])
        dense = dense.index_put((polyline_batch, slot), x)
        valid = torch.zeros(dense.shape[:2], dtype=torch.bool, device=x.device)
        valid[polyline_batch, slot] = True
        # A scene without polylines attends to its (zero) padding: all-masked rows would give NaN,
        # and a NaN anywhere poisons the weight gradients even where the output is not read.
        keys = valid | ~valid.any(-1, keepdim=True)
        for qkv, norm in zip(self.qkv, self.norms):
            q, k, v = rearrange(qkv(dense), "s l (three h d) -> three s h l d", three=3, h=self.num_heads)
            scores = torch.einsum("shid,shjd->shij", q, k) / q.shape[-1] ** 0.5
            scores = scores.masked_fill(~keys[:, None, None, :], float("-inf"))
            att = torch.einsum("shij,shjd->shid", scores.softmax(-1), v)
            dense = norm(dense + rearrange(att, "s h l d -> s l (h d)"))
        return dense[polyline_batch, slot]


def normalise_vectors(
    vectors: torch.Tensor,
    row_scene: torch.Tensor,
    origin: torch.Tensor | None,
    heading: torch.Tensor | None,
    coord_scale: float,
) -> torch.Tensor:
    """Per-scene frame change of vector rows, dropping the polyline-id column.

    ``xy' = R(-heading_b) (xy - origin_b) / coord_scale`` for both ends of every vector of scene
    ``b``; attributes pass unchanged.

    Args:
        vectors: rows ``[x_s, y_s, x_e, y_e, attributes..., polyline_id]`` (m).
        row_scene: scene of every row.
        origin: per-scene centre (m), e.g. the target agent's position; None keeps the frame.
        heading: per-scene yaw (rad) to rotate by; None does not rotate.
        coord_scale: length (m) that becomes 1.

    Shapes:
        vectors: ``(V, D)``; row_scene: ``(V,)``; origin: ``(B, 2)``; heading: ``(B,)``.
        Returns ``(V, D - 1)``.
    """
    start, end, attributes = vectors[:, 0:2], vectors[:, 2:4], vectors[:, COORD_DIMS:-1]
    if origin is not None:
        start, end = start - origin[row_scene], end - origin[row_scene]
    if heading is not None:
        cos, sin = heading.cos()[row_scene, None], heading.sin()[row_scene, None]

        def rotate(p: torch.Tensor) -> torch.Tensor:
            x, y = p[:, :1], p[:, 1:]
            return torch.cat([cos * x + sin * y, cos * y - sin * x], dim=-1)

        start, end = rotate(start), rotate(end)
    return torch.cat([start / coord_scale, end / coord_scale, attributes], dim=-1)


def check_vectors(
    prefix: str,
    vectors: object,
    polyline_index: object,
    polyline_batch: object,
    vector_dim: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Validate one flat polyline set; errors name ``<prefix>vectors`` etc. and the shapes expected."""
    name = f"{prefix}vectors"
    if not isinstance(vectors, torch.Tensor) or not vectors.is_floating_point():
        raise TypeError(f"{name} must be a floating-point torch.Tensor of shape (V, D={vector_dim})")
    if vectors.dim() != 2 or vectors.shape[1] != vector_dim:
        raise ValueError(
            f"{name} must have shape (V, D={vector_dim}) = [x_s, y_s, x_e, y_e, attributes..., "
            f"polyline_id], got {tuple(vectors.shape)}"
        )
    index = check_index(f"{prefix}polyline_index", polyline_index, f"(V={vectors.shape[0]},)")
    batch = check_index(f"{prefix}polyline_batch", polyline_batch, "(L,)")
    if index.numel() != vectors.shape[0]:
        raise ValueError(
            f"{prefix}polyline_index must have shape (V={vectors.shape[0]},), got {tuple(index.shape)}"
        )
    if index.numel() and (int(index.min()) < 0 or int(index.max()) >= batch.numel()):
        raise ValueError(f"{prefix}polyline_index values must lie in [0, L={batch.numel()})")
    return vectors, index, batch


def resolve_num_scenes(
    num_scenes: int | None, origin: torch.Tensor | None, polyline_batch: torch.Tensor
) -> int:
    """``num_scenes``, else ``len(origin)``, else ``polyline_batch.max() + 1`` (0 when empty)."""
    if num_scenes is not None:
        inferred = int(polyline_batch.max()) + 1 if polyline_batch.numel() else 0
        if num_scenes < inferred:
            raise ValueError(f"num_scenes={num_scenes} but polyline_batch refers to scene {inferred - 1}")
        return int(num_scenes)
    if origin is not None and origin.dim() == 2:
        return int(origin.shape[0])
    return int(polyline_batch.max()) + 1 if polyline_batch.numel() else 0


def check_scene_frame(
    origin: torch.Tensor | None, heading: torch.Tensor | None, num_scenes: int, like: torch.Tensor
) -> None:
    """``origin (B, 2)`` (m) and ``heading (B,)`` (rad), in the dtype and device of ``like``."""
    if origin is not None and (origin.dim() != 2 or origin.shape != (num_scenes, 2)):
        raise ValueError(f"origin must have shape (B={num_scenes}, 2) in m, got {tuple(origin.shape)}")
    if heading is not None and heading.shape != (num_scenes,):
        raise ValueError(f"heading must have shape (B={num_scenes},) in rad, got {tuple(heading.shape)}")
    for name, value in (("origin", origin), ("heading", heading)):
        if value is not None and (value.dtype != like.dtype or value.device != like.device):
            raise TypeError(f"{name} must have the vectors' dtype {like.dtype} on {like.device}")


class VectorNet(nn.Module):
    """VectorNet encoder: polyline subgraph, then the global interaction graph (Gao et al. 2020).

    Args:
        vector_dim: ``D``, the width of a vector row: 4 coordinates, the attributes and the
            polyline id (so ``D = 5 + num_attributes``).
        hidden_dim: width ``H`` of the subgraph and the global graph; even.
        num_subgraph_layers: subgraph layers (3 in the paper).
        num_global_layers: global attention layers (1 in the paper).
        num_heads: attention heads of the global graph.
        coord_scale: length (m) mapped to 1 after centring.

    Shapes:
        vectors: ``(V, D)``; polyline_index: ``(V,)``; polyline_batch: ``(L,)``; origin:
        ``(B, 2)``; heading: ``(B,)``. Returns ``(L, H)``: one feature per polyline, after the
        global graph.

    Raises:
        ValueError: ``vector_dim < 5`` or an odd ``hidden_dim``.
    """

    def __init__(
        self,
        vector_dim: int,
        hidden_dim: int = 64,
        num_subgraph_layers: int = 3,
        num_global_layers: int = 1,
        num_heads: int = 1,
        coord_scale: float = 10.0,
    ) -> None:
        super().__init__()
        if vector_dim < COORD_DIMS + 1:
            raise ValueError(f"vector_dim must be >= 5 (4 coordinates + polyline id), got {vector_dim}")
        self.vector_dim = vector_dim
        self.coord_scale = float(coord_scale)
        self.subgraph = PolylineSubgraph(vector_dim - 1, hidden_dim, num_subgraph_layers)
        self.global_graph = GlobalGraph(hidden_dim, num_heads, num_global_layers)

    def forward(
        self,
        vectors: torch.Tensor,
        polyline_index: torch.Tensor,
        polyline_batch: torch.Tensor,
        num_scenes: int | None = None,
        origin: torch.Tensor | None = None,
        heading: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Encode the polylines of a batch of scenes.

        Args:
            vectors: vector rows (m).
            polyline_index: polyline of every row.
            polyline_batch: scene of every polyline.
            num_scenes: ``B``; ``len(origin)`` or ``polyline_batch.max() + 1`` when None.
            origin: per-scene centre (m), normally the target agent's position.
            heading: per-scene yaw (rad) of the frame to rotate into.

        Returns:
            ``(L, H)`` polyline features.
        """
        vectors, polyline_index, polyline_batch = check_vectors(
            "", vectors, polyline_index, polyline_batch, self.vector_dim
        )
        num_scenes = resolve_num_scenes(num_scenes, origin, polyline_batch)
        check_scene_frame(origin, heading, num_scenes, vectors)
        row_scene = polyline_batch[polyline_index]
        features = normalise_vectors(vectors, row_scene, origin, heading, self.coord_scale)
        polylines = self.subgraph(features, polyline_index, polyline_batch.numel())
        return self.global_graph(polylines, polyline_batch, num_scenes)
