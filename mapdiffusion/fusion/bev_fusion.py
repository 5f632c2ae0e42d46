"""Semantic raster BEV fusion: raster features, scene-graph features and a BEV tensor, one grid U.

DiffSemanticFusion fuses three views of the scene into one BEV tensor ``U`` (C × H × W):

* the raster branch, :class:`~mapdiffusion.fusion.mobilenet_v2.RasterEncoder` on the
  :class:`~mapdiffusion.fusion.raster.Rasteriser`'s image, at output stride ``s``;
* the graph branch, :class:`~mapdiffusion.fusion.scene_graph.SceneGraphEncoder`'s node
  features scattered onto the same grid (:func:`~mapdiffusion.fusion.scene_graph.scatter_to_bev`
  at resolution ``s`` times the raster's), channel-wise addition;
* an optional BEV tensor ``(B, C_bev, H', W')`` from a camera encoder, resized bilinearly to the
  grid (no camera images ship with this project: benchmarks feed a stand-in and say which).

The raster branch's cell ``j`` is centred on raster pixel ``stride·j`` (a stride-2 convolution
with padding 1 centres its output on every second input pixel), half a cell less one pixel from
the grid cell's centre the graph scatter and the planner use (0.75 m at the defaults); the
convolutions' receptive fields cover that shift.

``mode="concat"`` concatenates the branches and mixes them with a 1 × 1 convolution;
``mode="add"`` projects each branch to ``out_channels`` (1 × 1) and sums them. A branch can be
switched off (``None``) for the ablations.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn.functional as F
from torch import nn
from torch_geometric.data import HeteroData

from mapdiffusion.fusion.mobilenet_v2 import RasterEncoder
from mapdiffusion.fusion.raster import RasterConfig
from mapdiffusion.fusion.scene_graph import SceneGraphEncoder, scatter_to_bev

MODES = ("concat", "add")


class BEVFusion(nn.Module):
    """Fuse the raster, graph and BEV branches into ``U`` (see the module docstring).

    Args:
        raster: the raster's grid (its extent and resolution).
        out_channels: channels of ``U``.
        raster_channels: channels of the raster branch (None: no raster branch).
        graph_points: ``P`` of the graph's map elements (None: no graph branch).
        bev_channels: channels of the optional BEV input (None: no BEV branch).
        hidden_dim: width of the raster and graph features.
        stride: output stride of ``U`` against the raster; the raster's pixel counts must be
            multiples of it (the default raster's 100 × 100 gives a 25 × 25 grid of 2 m at 4).
        mode: ``"concat"`` or ``"add"``.
        width_mult: MobileNet-v2's channel multiplier.

    Shapes:
        raster ``(B, raster_channels, H, W)``; bev ``(B, bev_channels, H', W')``. Returns
        ``(B, out_channels, ⌈H/stride⌉, ⌈W/stride⌉)``.
    """

    def __init__(
        self,
        raster: RasterConfig,
        out_channels: int,
        raster_channels: int | None,
        graph_points: int | None,
        bev_channels: int | None = None,
        hidden_dim: int = 32,
        stride: int = 4,
        mode: str = "concat",
        width_mult: float = 0.5,
    ) -> None:
        super().__init__()
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if raster_channels is None and graph_points is None and bev_channels is None:
            raise ValueError("at least one of raster_channels, graph_points and bev_channels must be given")
        h, w = raster.shape
        if h % stride or w % stride:
            raise ValueError(f"the raster's {h} x {w} pixels must be a multiple of stride {stride}")
        self.raster_config, self.stride, self.mode = raster, stride, mode
        self.grid = dataclasses.replace(raster, resolution=raster.resolution * stride)
        self.raster_encoder = (
            None
            if raster_channels is None
            else RasterEncoder(raster_channels, hidden_dim, stride, width_mult)
        )
        self.graph_encoder = None if graph_points is None else SceneGraphEncoder(graph_points, hidden_dim)
        widths = [c for c in (raster_channels and hidden_dim, graph_points and hidden_dim, bev_channels) if c]
        self.bev_channels = bev_channels
        if mode == "concat":
            self.mix = nn.Conv2d(sum(widths), out_channels, 1)
        else:
            self.mix = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in widths)
        self.out_channels = out_channels

    @property
    def shape(self) -> tuple[int, int]:
        """``(H / stride, W / stride)`` of ``U``."""
        return self.grid.shape

    def forward(
        self,
        raster: torch.Tensor | None = None,
        graph: HeteroData | None = None,
        bev: torch.Tensor | None = None,
        num_scenes: int | None = None,
    ) -> torch.Tensor:
        """``U`` of a batch; pass exactly the branches the module was built with.

        Raises:
            ValueError: a branch given that was not built, or missing, or of the wrong shape.
        """
        for name, given, built in (
            ("raster", raster, self.raster_encoder),
            ("graph", graph, self.graph_encoder),
            ("bev", bev, self.bev_channels),
        ):
            if (given is None) != (built is None):
                raise ValueError(
                    f"{name} must be {'given' if built is not None else 'None'} for this BEVFusion"
                )
        branches = []
        if raster is not None:
            branches.append(self.raster_encoder(raster))
        b = branches[0].shape[0] if branches else num_scenes if bev is None else bev.shape[0]
        if graph is not None:
            if b is None:
                raise ValueError("num_scenes must be given when only the graph branch is used")
            branches.append(scatter_to_bev(self.graph_encoder(graph), graph, self.grid, b))
        if bev is not None:
            if bev.dim() != 4 or bev.shape[:2] != (b, self.bev_channels):
                raise ValueError(
                    f"bev must have shape ({b}, {self.bev_channels}, H', W'), got {tuple(bev.shape)}"
                )
            branches.append(F.interpolate(bev, size=self.shape, mode="bilinear", align_corners=False))
        if self.mode == "concat":
            return self.mix(torch.cat(branches, 1))
        return torch.stack([conv(x) for conv, x in zip(self.mix, branches, strict=True)]).sum(0)
