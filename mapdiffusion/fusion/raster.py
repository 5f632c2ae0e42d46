"""An agent-centred semantic BEV raster: map elements by class, agent boxes with faded history.

The input representation of MTP (Cui et al., 2018) and CoverNet as the nuScenes prediction
devkit draws it (``StaticLayerRasterizer`` + ``AgentBoxesWithFadedHistory``), as tensors:

* one channel per map element class (:class:`~mapdiffusion.data.schema.ElementClass`): lines
  one pixel wide for dividers, boundaries and centrelines, pedestrian crossings filled;
* the target agent's box and the other agents' boxes over the history, in two channels, each
  past step drawn at ``1 - age / (T + 1)`` so the newest is brightest (the devkit fades its
  colours the same way).

The frame is the target agent's (x ahead, y left, m). Row 0 of the image is the far edge ahead,
column 0 the far edge to the left, so the agent faces up, as in the devkit. Everything is
vectorised torch: lines and boxes are dense samples (half a pixel apart) scattered into their
pixels, crossings a point-in-polygon test of the pixel centres.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from mapdiffusion.data.schema import ElementClass

NUM_MAP_CHANNELS = len(ElementClass)
AGENT_CHANNELS = ("target", "others")


@dataclass(frozen=True)
class RasterConfig:
    """Extent and resolution of the raster (m).

    The extent is the nuScenes devkit's (``meters_ahead=40``, ``meters_behind=10``,
    ``meters_left = meters_right = 25``); the resolution is 0.5 m a pixel, five times coarser
    than the devkit's 0.1 m, so a 100 × 100 raster trains on a CPU.

    Args:
        ahead, behind, left, right: the extent around the agent (m).
        resolution: pixel side (m).
        history_stride: draw every this many history steps (the newest always).
    """

    ahead: float = 40.0
    behind: float = 10.0
    left: float = 25.0
    right: float = 25.0
    resolution: float = 0.5
    history_stride: int = 5

    def __post_init__(self) -> None:
        if min(self.ahead + self.behind, self.left + self.right) <= 0 or self.resolution <= 0:
            raise ValueError(f"the extent and resolution must be positive, got {self}")
        if self.history_stride < 1:
            raise ValueError(f"history_stride must be >= 1, got {self.history_stride}")

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` in pixels."""
        return (
            round((self.ahead + self.behind) / self.resolution),
            round((self.left + self.right) / self.resolution),
        )

    @property
    def channels(self) -> int:
        return NUM_MAP_CHANNELS + len(AGENT_CHANNELS)

    def to_dict(self) -> dict:
        return asdict(self)

    def pixel_of(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Row, column and inside-mask of agent-frame points ``(..., 2)`` (m)."""
        h, w = self.shape
        row = torch.floor((self.ahead - xy[..., 0]) / self.resolution).long()
        col = torch.floor((self.left - xy[..., 1]) / self.resolution).long()
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        return row, col, inside

    def pixel_centres(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """``(H, W, 2)`` agent-frame centres (m) of every pixel."""
        h, w = self.shape
        x = self.ahead - (torch.arange(h, device=device, dtype=dtype) + 0.5) * self.resolution
        y = self.left - (torch.arange(w, device=device, dtype=dtype) + 0.5) * self.resolution
        return torch.stack(torch.meshgrid(x, y, indexing="ij"), -1)


def _inside_polygons(centres: torch.Tensor, polygons: torch.Tensor) -> torch.Tensor:
    """Even-odd rule: ``(M, Q)`` True where point ``q`` lies inside polygon ``m``.

    Shapes:
        centres ``(Q, 2)``; polygons ``(M, V, 2)``, closed or not (the last edge closes it).
    """
    a = polygons
    b = torch.roll(polygons, -1, dims=1)
    px, py = centres[None, None, :, 0], centres[None, None, :, 1]
    ax, ay, bx, by = (t[..., None] for t in (a[..., 0], a[..., 1], b[..., 0], b[..., 1]))
    crosses = (ay > py) != (by > py)
    x_at = ax + (py - ay) * (bx - ax) / torch.where(by == ay, torch.ones_like(by), by - ay)
    hit = crosses & (px < x_at)
    return hit.sum(1) % 2 == 1


class Rasteriser:
    """Draw batches of scenes (see the module docstring).

    Args:
        config: the :class:`RasterConfig`.
    """

    def __init__(self, config: RasterConfig | None = None) -> None:
        self.config = config or RasterConfig()

    def __call__(
        self,
        map_points: torch.Tensor,
        map_mask: torch.Tensor,
        map_classes: torch.Tensor,
        agents: torch.Tensor,
        agent_heading: torch.Tensor,
        agent_size: torch.Tensor,
        agent_mask: torch.Tensor,
    ) -> torch.Tensor:
        """The raster of every scene, in its target agent's frame.

        Args:
            map_points: element polylines (m); crossings closed (first point repeated) or not.
            map_mask: True for real elements; classes: :class:`ElementClass` codes.
            agents: agent positions over the history (m), the last step now; agent 0 is the target.
            agent_heading: yaw (rad); agent_size: (length, width) (m); agent_mask: observed steps.

        Shapes:
            map_points ``(B, N, P, 2)``, map_mask / map_classes ``(B, N)``; agents ``(B, A, T, 2)``,
            agent_heading / agent_mask ``(B, A, T)``, agent_size ``(B, A, 2)``. Returns
            ``(B, NUM_MAP_CHANNELS + 2, H, W)`` in [0, 1].

        Raises:
            ValueError: shapes that do not agree.
        """
        b, n, p, _ = _check("map_points", map_points, 4)
        if map_mask.shape != (b, n) or map_classes.shape != (b, n):
            raise ValueError(
                f"map_mask and map_classes must have shape ({b}, {n}), got "
                f"{tuple(map_mask.shape)} and {tuple(map_classes.shape)}"
            )
        _, a, t, _ = _check("agents", agents, 4, b)
        if agent_heading.shape != (b, a, t) or agent_mask.shape != (b, a, t) or agent_size.shape != (b, a, 2):
            raise ValueError(
                f"agent_heading and agent_mask must have shape ({b}, {a}, {t}) and agent_size "
                f"({b}, {a}, 2), got {tuple(agent_heading.shape)}, {tuple(agent_mask.shape)}, "
                f"{tuple(agent_size.shape)}"
            )
        cfg = self.config
        h, w = cfg.shape
        out = map_points.new_zeros(b, cfg.channels, h, w)
        valid = map_mask.bool() & torch.isfinite(map_points).all(-1).all(-1)
        crossing = map_classes.long() == int(ElementClass.PED_CROSSING)
        self._lines(out, map_points, valid & ~crossing, map_classes.long())
        self._crossings(out, map_points, valid & crossing)
        self._agents(out, agents, agent_heading, agent_size, agent_mask.bool())
        return out

    def _lines(
        self, out: torch.Tensor, points: torch.Tensor, keep: torch.Tensor, classes: torch.Tensor
    ) -> None:
        bi, ni = keep.nonzero(as_tuple=True)
        if not len(bi):
            return
        pts = points[bi, ni]  # (L, P, 2)
        seg = pts[:, 1:] - pts[:, :-1]
        res = self.config.resolution
        samples = max(2, int(torch.ceil(seg.norm(dim=-1).max() / (res / 2)).item()) + 1)
        frac = torch.linspace(0.0, 1.0, samples, dtype=pts.dtype, device=pts.device)
        dense = pts[:, :-1, None] + frac[:, None] * seg[:, :, None]  # (L, P-1, S, 2)
        row, col, inside = self.config.pixel_of(dense)
        scene = bi[:, None, None].expand_as(row)
        channel = classes[bi, ni][:, None, None].expand_as(row)
        out[scene[inside], channel[inside], row[inside], col[inside]] = 1.0

    def _crossings(self, out: torch.Tensor, points: torch.Tensor, keep: torch.Tensor) -> None:
        bi, ni = keep.nonzero(as_tuple=True)
        if not len(bi):
            return
        centres = self.config.pixel_centres(points.device, points.dtype).reshape(-1, 2)
        poly = points[bi, ni]
        inside = _inside_polygons(centres, poly)
        h, w = self.config.shape
        filled = torch.zeros(out.shape[0], h * w, dtype=torch.bool, device=out.device)
        filled.index_put_((bi,), inside, accumulate=True)  # any crossing covers the pixel
        channel = int(ElementClass.PED_CROSSING)
        out[:, channel] = torch.maximum(out[:, channel], filled.reshape(-1, h, w).to(out.dtype))

    def _agents(self, out, agents, heading, size, mask) -> None:
        b, a, t, _ = agents.shape
        steps = torch.arange(t - 1, -1, -self.config.history_stride, device=agents.device).flip(0)
        fade = 1.0 - (t - 1 - steps).to(out.dtype) / (t + 1)  # newest step 1
        finite = torch.isfinite(agents[:, :, steps]).all(-1) & torch.isfinite(heading[:, :, steps])
        keep = mask[:, :, steps] & finite & (torch.isfinite(size).all(-1) & (size > 0).all(-1))[..., None]
        bi, ai, si = keep.nonzero(as_tuple=True)
        if not len(bi):
            return
        step = steps[si]
        # samples at the middles of cells at most half a pixel wide, strictly inside each box
        res = self.config.resolution
        dims = size[bi, ai]
        n = max(1, int(torch.ceil(dims.max() / (res / 2)).item()))
        u = (torch.arange(n, dtype=agents.dtype, device=agents.device) + 0.5) / n - 0.5  # cell middles
        grid = torch.stack(torch.meshgrid(u, u, indexing="ij"), -1).reshape(-1, 2)  # (n², 2)
        local = grid * dims[:, None]
        c, s_ = heading[bi, ai, step].cos()[:, None], heading[bi, ai, step].sin()[:, None]
        xy = torch.stack([c * local[..., 0] - s_ * local[..., 1], s_ * local[..., 0] + c * local[..., 1]], -1)
        xy = xy + agents[bi, ai, step][:, None]
        row, col, inside = self.config.pixel_of(xy)
        h, w = self.config.shape
        plane = bi * len(AGENT_CHANNELS) + (ai > 0).long()  # agent 0 is the target
        index = (plane[:, None] * h + row) * w + col
        value = fade[si, None].expand_as(index)
        flat = out.new_zeros(b * len(AGENT_CHANNELS) * h * w)
        flat.scatter_reduce_(0, index[inside], value[inside], "amax")
        out[:, NUM_MAP_CHANNELS:] = flat.reshape(b, len(AGENT_CHANNELS), h, w)


def _check(name: str, x: torch.Tensor, dims: int, b: int | None = None) -> tuple[int, ...]:
    if (
        not isinstance(x, torch.Tensor)
        or x.dim() != dims
        or x.shape[-1] != 2
        or (b is not None and x.shape[0] != b)
    ):
        lead = "B" if b is None else str(b)
        got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
        raise ValueError(f"{name} must have shape ({lead}, ..., 2) with {dims} dims (m), got {got}")
    return tuple(x.shape)
