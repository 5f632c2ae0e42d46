"""A reference QCNet map encoder: same constructor, submodules, call order and outputs as upstream.

Upstream is ``modules/qcnet_map_encoder.py`` of QCNet (Zhou et al., CVPR 2023). This module is an
independent implementation of the same interface, so that adapters written and tested against it
hook the upstream module unchanged: identical attribute names (``x_pt_emb``, ``x_pl_emb``,
``r_pt2pl_emb``, ``r_pl2pl_emb``, ``type_pt_emb``, ``side_pt_emb``, ``type_pl_emb``,
``int_pl_emb``, ``type_pl2pl_emb``, ``pt2pl_layers``, ``pl2pl_layers``), identical parameter shapes
for ``dataset="argoverse_v2"`` (state dicts load both ways), and submodules called in the same
order with the same (keyword or positional) arguments. The fields it reads and the relative
descriptor it computes are defined in :mod:`mapdiffusion.models.qcnet_fields` (``relative_descriptors``
stays importable from here).
"""

from __future__ import annotations

import torch
from einops import repeat
from torch import nn
from torch_geometric.data import Batch, HeteroData

from mapdiffusion.graph import merge_edges, radius_graph
from mapdiffusion.models.attention_layer import AttentionLayer
from mapdiffusion.models.fourier_embedding import FourierEmbedding
from mapdiffusion.models.qcnet_fields import (
    PL2PL,
    PT2PL,
    PolygonToPolygonType,
    dataset_vocabulary,
    relative_descriptors,
)
from mapdiffusion.models.weight_init import weight_init

__all__ = ["PL2PL", "PT2PL", "QCNetMapEncoder", "relative_descriptors"]


class QCNetMapEncoder(nn.Module):
    """Encode map points and polygons (lanes, crossings) with pt2pl then pl2pl graph attention.

    Points are embedded from their segment length (and height change), type and side; polygons
    from their type and intersection flag (and height change). Each of ``num_layers`` rounds runs
    a bipartite pt2pl attention (points -> their polygon) and a pl2pl self-attention over the
    union of the map's lane-topology edges and all polygon pairs closer than ``pl2pl_radius``;
    every edge carries the :func:`relative_descriptors` embedding.

    Args:
        dataset: ``"argoverse_v2"`` (upstream's) or ``"nuscenes"`` (mapdiffusion's 2-D extension).
        input_dim: coordinates used: 2 (x, y) or 3 (x, y, z; needs ``height`` fields).
        hidden_dim: feature width ``H``.
        num_historical_steps: ``T``; ``x_pl`` is repeated over it, as upstream does.
        pl2pl_radius: radius (m) of the polygon-to-polygon proximity edges.
        num_freq_bands: Fourier frequencies per continuous input.
        num_layers: pt2pl + pl2pl rounds.
        num_heads: attention heads.
        head_dim: width of each head.
        dropout: dropout rate inside the attention layers.

    Raises:
        ValueError: unknown ``dataset`` or an ``input_dim`` the dataset does not support.
    """

    #: neighbour cap of the pl2pl radius graph (hard-coded upstream).
    pl2pl_max_num_neighbors = 300

    def __init__(
        self,
        dataset: str,
        input_dim: int,
        hidden_dim: int,
        num_historical_steps: int,
        pl2pl_radius: float,
        num_freq_bands: int,
        num_layers: int,
        num_heads: int,
        head_dim: int,
        dropout: float,
    ) -> None:
        super().__init__()
        vocab = dataset_vocabulary(dataset)
        if input_dim not in vocab.input_dims:
            raise ValueError(
                f"input_dim must be one of {vocab.input_dims} for dataset {dataset!r}, got {input_dim}"
            )
        self.dataset = dataset
        self.input_dim = input_dim
        self.hidden_dim = hidden_dim
        self.num_historical_steps = num_historical_steps
        self.pl2pl_radius = pl2pl_radius
        self.num_freq_bands = num_freq_bands
        self.num_layers = num_layers
        self.num_heads = num_heads
        self.head_dim = head_dim
        self.dropout = dropout

        self.type_pt_emb = nn.Embedding(len(vocab.point_type), hidden_dim)
        self.side_pt_emb = nn.Embedding(len(vocab.point_side), hidden_dim)
        self.type_pl_emb = nn.Embedding(len(vocab.polygon_type), hidden_dim)
        self.int_pl_emb = nn.Embedding(len(vocab.polygon_is_intersection), hidden_dim)
        self.type_pl2pl_emb = nn.Embedding(len(vocab.polygon_to_polygon_type), hidden_dim)

        def fourier(dim: int) -> FourierEmbedding:
            return FourierEmbedding(dim, hidden_dim, num_freq_bands)

        # point: magnitude [, height]; polygon: [height]; relations: input_dim + 1 descriptors
        self.x_pt_emb = fourier(input_dim - 1)
        self.x_pl_emb = fourier(input_dim - 2)
        self.r_pt2pl_emb = fourier(input_dim + 1)
        self.r_pl2pl_emb = fourier(input_dim + 1)

        def layers(bipartite: bool) -> nn.ModuleList:
            return nn.ModuleList(
                AttentionLayer(hidden_dim, num_heads, head_dim, dropout, bipartite, True)
                for _ in range(num_layers)
            )

        self.pt2pl_layers = layers(bipartite=True)
        self.pl2pl_layers = layers(bipartite=False)
        self.apply(weight_init)

    def forward(self, data: HeteroData) -> dict[str, torch.Tensor]:
        """Encode the map of ``data`` (one scene, or a ``torch_geometric`` ``Batch`` of scenes).

        Args:
            data: QCNet map graph, e.g. from :func:`~mapdiffusion.models.map_to_heterodata`:
                ``map_point`` (position, orientation, magnitude, type, side[, height]),
                ``map_polygon`` (position, orientation, type, is_intersection[, height]) and the
                edge stores ``('map_point', 'to', 'map_polygon')`` (``edge_index``) and
                ``('map_polygon', 'to', 'map_polygon')`` (``edge_index``, ``type``).

        Shapes:
            ``N_pt`` points, ``N_pl`` polygons. Returns ``x_pt`` ``(N_pt, H)`` and
            ``x_pl`` ``(N_pl, T, H)``.

        Returns:
            ``{"x_pt": point embeddings (before any attention), "x_pl": polygon features
            repeated over the ``T`` historical steps}``.

        Raises:
            ValueError: positions have fewer than ``input_dim`` columns.
            KeyError: a required field is missing.
        """
        pt, pl = data["map_point"], data["map_polygon"]
        for name, store in (("map_point", pt), ("map_polygon", pl)):
            if store["position"].dim() != 2 or store["position"].size(1) < self.input_dim:
                raise ValueError(
                    f"data[{name!r}].position must have shape (N, >={self.input_dim}) for "
                    f"input_dim {self.input_dim}, got {tuple(store['position'].shape)}"
                )
        pos_pt = pt["position"][:, : self.input_dim].contiguous()
        orient_pt = pt["orientation"].contiguous()
        pos_pl = pl["position"][:, : self.input_dim].contiguous()
        orient_pl = pl["orientation"].contiguous()

        if self.input_dim == 2:
            x_pt = pt["magnitude"].unsqueeze(-1)
            x_pl = None
        else:
            x_pt = torch.stack([pt["magnitude"], pt["height"]], dim=-1)
            x_pl = pl["height"].unsqueeze(-1)
        x_pt_categorical_embs = [
            self.type_pt_emb(pt["type"].long()),
            self.side_pt_emb(pt["side"].long()),
        ]
        x_pl_categorical_embs = [
            self.type_pl_emb(pl["type"].long()),
            self.int_pl_emb(pl["is_intersection"].long()),
        ]
        x_pt = self.x_pt_emb(continuous_inputs=x_pt, categorical_embs=x_pt_categorical_embs)
        x_pl = self.x_pl_emb(continuous_inputs=x_pl, categorical_embs=x_pl_categorical_embs)

        edge_index_pt2pl = data[PT2PL]["edge_index"]
        r_pt2pl = relative_descriptors(pos_pt, orient_pt, pos_pl, orient_pl, edge_index_pt2pl)
        r_pt2pl = self.r_pt2pl_emb(continuous_inputs=r_pt2pl, categorical_embs=None)

        edge_index_pl2pl, type_pl2pl = self.pl2pl_edges(data, pos_pl)
        r_pl2pl = relative_descriptors(pos_pl, orient_pl, pos_pl, orient_pl, edge_index_pl2pl)
        r_pl2pl = self.r_pl2pl_emb(
            continuous_inputs=r_pl2pl, categorical_embs=[self.type_pl2pl_emb(type_pl2pl.long())]
        )

        for i in range(self.num_layers):
            x_pl = self.pt2pl_layers[i]((x_pt, x_pl), r_pt2pl, edge_index_pt2pl)
            x_pl = self.pl2pl_layers[i](x_pl, r_pl2pl, edge_index_pl2pl)
        # a real copy, as upstream's repeat_interleave: callers may write into it
        x_pl = repeat(x_pl, "n h -> n t h", t=self.num_historical_steps).contiguous()
        return {"x_pt": x_pt, "x_pl": x_pl}

    def pl2pl_edges(self, data: HeteroData, pos_pl: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The pl2pl edges: lane topology merged with the ``pl2pl_radius`` proximity graph.

        Radius edges get type ``NONE``; an edge present in both keeps the larger (topology) type.
        Computed inside ``forward`` upstream too, so a hook sees the result only as the
        ``edge_index`` argument of ``pl2pl_layers[0]``.

        Args:
            data: the map graph (a ``Batch`` keeps the proximity edges within each scene).
            pos_pl: polygon positions (m); only x, y are used.

        Shapes:
            pos_pl: ``(N_pl, >=2)``. Returns ``(2, E)`` sorted by source then target, and ``(E,)``.

        Returns:
            ``edge_index`` (row 0 source, row 1 target) and the ``uint8`` edge types.
        """
        store = data[PL2PL]
        batch = data["map_polygon"]["batch"] if isinstance(data, Batch) else None
        edge_index_radius = radius_graph(
            pos_pl[:, :2],
            r=self.pl2pl_radius,
            batch=batch,
            loop=False,
            max_num_neighbors=self.pl2pl_max_num_neighbors,
        )
        type_radius = store["type"].new_full(
            (edge_index_radius.size(1),), int(PolygonToPolygonType.NONE), dtype=torch.uint8
        )
        edge_index, edge_type = merge_edges(
            [edge_index_radius, store["edge_index"]], [type_radius, store["type"]], reduce="max"
        )
        assert edge_type is not None
        return edge_index, edge_type
