"""The end stage: how far each end of an online element should move along the element.

Most of an online map's error is where its elements end. Moving only the ends of the online
elements to the ground truth's, keeping their shape, takes the bench's per-point L2 at severity 1
from 1.41 to 0.75 m on the place-held-out validation (``docs/benchmarks.md``, session 26): the
points of an element are spaced evenly along it, so an end cut short or run on shifts every point.
A cut end is seen in the rest of the map, not in the element: most ground-truth ends meet another
element's end or lie on the crop's edge.

For every end of every open element the stage reads (:func:`end_features`) the element's class,
length and range, the distance along its outward tangent to the crop's edge and to that edge, the
``K`` nearest endpoints of other elements (where each lies along and across the tangent, its
direction, whether it starts or ends its element, its class), and the nearest point of any other
element. A few small MLPs regress the signed move (m; positive extends the element along its end
tangent, negative cuts it back along the element) and their mean is applied (:func:`move_ends`).

Like the scene gate it reads the online map alone, never the denoiser, so it is fitted after
training (:func:`fit_end_stage`) on simulated maps whose ground truth is known, with the moves
:func:`ideal_end_moves` gives as targets. An unfitted stage moves nothing. In a model
(``TrustConfig.end_stage``) it acts where the scene gate opens: every element it can move is
returned as the online side of the trust head's choice (the online element or its smoothing) with
its ends moved; a closed gate returns what the head chose, as before.

Elements it leaves alone: closed rings, elements with a padded point, elements of zero length.
Positions are the first two input channels, in metres (a Cartesian codec); other channels are
interpolated along the element like the positions.

Shapes:
    points ``(B, N, P, D ≥ 2)``; element_mask ``(B, N)``; element_class ``(B, N)`` int;
    point_mask ``(B, N, P)`` → features ``(B, N, 2, NUM_FEATURES)``, moves ``(B, N, 2)``
    (start, end).
"""

from __future__ import annotations

import math

import torch
from einops import rearrange, repeat
from torch import nn

from mapdiffusion._fitting import check_table, fit_mlp
from mapdiffusion._validation import check_mask
from mapdiffusion.denoisers.trust import TrustConfig

NUM_NEIGHBOURS = 6
"""Endpoints of other elements each end reads, nearest first."""
NUM_CLASSES = 4
_OWN = NUM_CLASSES + 6
_PER_NEIGHBOUR = 6 + NUM_CLASSES + 1
_BODY = 4
NUM_FEATURES = _OWN + NUM_NEIGHBOURS * _PER_NEIGHBOUR + _BODY
MAX_MOVE_M = 15.0
"""Targets and predictions are clipped to this many metres either way."""
MAX_CUT = 0.45
"""No end is cut back by more than this share of its element's length."""
_FAR = 1e3
_CROP = TrustConfig.gate_crop


def _arc(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Arc length at each point ``(..., P)`` and segment lengths ``(..., P - 1)`` (first two channels)."""
    seg = (points[..., 1:, :2] - points[..., :-1, :2]).norm(dim=-1)
    return torch.cat([torch.zeros_like(seg[..., :1]), seg.cumsum(-1)], -1), seg


def movable(points: torch.Tensor, element_mask: torch.Tensor, point_mask: torch.Tensor | None = None):
    """``(B, N)`` bool: valid elements with every point valid, open (not a ring) and of positive length."""
    whole = element_mask if point_mask is None else element_mask & point_mask.all(-1)
    xy = points[..., :2]
    ring = (xy[..., 0, :] - xy[..., -1, :]).abs().amax(-1) <= 1e-9
    return whole & ~ring & (_arc(points)[0][..., -1] > 0)


def _check(points, element_mask, element_class, point_mask):
    if points.dim() != 4 or points.shape[-1] < 2 or points.shape[2] < 2:
        raise ValueError(f"points must have shape (B, N, P >= 2, D >= 2), got {tuple(points.shape)}")
    b, n, p, _ = points.shape
    element_mask = check_mask("element_mask", element_mask, (b, n), "(B, N)", points.device)
    if point_mask is not None:
        point_mask = check_mask("point_mask", point_mask, (b, n, p), "(B, N, P)", points.device)
    if element_class is None:
        element_class = torch.zeros(b, n, dtype=torch.long, device=points.device)
    elif tuple(element_class.shape) != (b, n):
        raise ValueError(f"element_class must have shape (B, N) = {(b, n)}, got {tuple(element_class.shape)}")
    if not torch.isfinite(points[..., :2]).all():
        raise ValueError("points must be finite")
    return element_mask, element_class.long().clamp(0, NUM_CLASSES - 1), point_mask


def end_features(
    points: torch.Tensor,
    element_mask: torch.Tensor,
    element_class: torch.Tensor | None = None,
    point_mask: torch.Tensor | None = None,
    crop: tuple[tuple[float, float], tuple[float, float]] = _CROP,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-end features ``(B, N, 2, NUM_FEATURES)`` (start, end) and which elements the stage may
    move ``(B, N)`` (:func:`movable`); see the module doc. Other elements are read only where
    :func:`movable` says their ends are real (open or ring, every point valid)."""
    element_mask, element_class, point_mask = _check(points, element_mask, element_class, point_mask)
    b, n, p, _ = points.shape
    ok = movable(points, element_mask, point_mask)
    whole = element_mask if point_mask is None else element_mask & point_mask.all(-1)
    xy = points[..., :2].float()
    ends = torch.stack([xy[:, :, 0], xy[:, :, -1]], 2)  # (B, N, 2, 2)
    tangent = torch.stack([xy[:, :, 0] - xy[:, :, 1], xy[:, :, -1] - xy[:, :, -2]], 2)
    tangent = tangent / tangent.norm(dim=-1, keepdim=True).clamp(min=1e-6)
    length = _arc(xy)[0][..., -1]
    onehot = nn.functional.one_hot(element_class, NUM_CLASSES).to(xy.dtype)
    (x0, x1), (y0, y1) = crop
    ex, ey, tx, ty = ends[..., 0], ends[..., 1], tangent[..., 0], tangent[..., 1]
    far = torch.full_like(tx, _FAR)
    rx = torch.where(
        tx > 1e-6,
        (x1 - ex) / tx.clamp(min=1e-6),
        torch.where(tx < -1e-6, (x0 - ex) / tx.clamp(max=-1e-6), far),
    )
    ry = torch.where(
        ty > 1e-6,
        (y1 - ey) / ty.clamp(min=1e-6),
        torch.where(ty < -1e-6, (y0 - ey) / ty.clamp(max=-1e-6), far),
    )
    ray = torch.minimum(rx, ry).clamp(0.0, 40.0)  # along the tangent to the crop's edge (m)
    edge = torch.minimum(torch.minimum(ex - x0, x1 - ex), torch.minimum(ey - y0, y1 - ey)).clamp(-5.0, 20.0)
    which = torch.tensor([0.0, 1.0], device=xy.device).expand(b, n, 2)
    own = torch.cat(
        [
            repeat(onehot, "b n c -> b n e c", e=2),
            repeat(torch.log1p(length), "b n -> b n e 1", e=2),
            ends.norm(dim=-1, keepdim=True) / 30.0,
            (ray / 10.0)[..., None],
            torch.log1p(ray)[..., None],
            (edge / 10.0)[..., None],
            which[..., None],
        ],
        -1,
    )
    # the K nearest endpoints of other elements
    e_flat, t_flat = rearrange(ends, "b n e d -> b (n e) d"), rearrange(tangent, "b n e d -> b (n e) d")
    owner = torch.arange(n, device=xy.device).repeat_interleave(2)
    rel = e_flat[:, None, :, :] - e_flat[:, :, None, :]  # (B, 2N me, 2N other, 2)
    dist = rel.norm(dim=-1)
    other_ok = whole.repeat_interleave(2, 1)
    dist = torch.where((owner[:, None] == owner[None, :])[None] | ~other_ok[:, None, :], _FAR, dist)
    k = min(NUM_NEIGHBOURS, 2 * n)
    pair_cos = (t_flat[:, None, :, :] * t_flat[:, :, None, :]).sum(-1)
    other_class = element_class.repeat_interleave(2, 1)[:, None, :].to(xy.dtype)
    other_end = torch.arange(2, device=xy.device).repeat(n).to(xy.dtype)
    key = _tie_broken(dist, rel, t_flat[:, :, None, :], other_class, other_end, pair_cos)
    ik = key.topk(k, dim=-1, largest=False).indices
    dk = dist.gather(-1, ik)
    vk = rel.gather(2, ik[..., None].expand(-1, -1, -1, 2))
    me = t_flat[:, :, None, :]
    along = (vk * me).sum(-1)
    across = vk[..., 0] * me[..., 1] - vk[..., 1] * me[..., 0]
    t_other = t_flat.gather(1, rearrange(ik, "b m k -> b (m k)")[..., None].expand(-1, -1, 2))
    t_other = rearrange(t_other, "b (m k) d -> b m k d", k=k)
    cos = (t_other * me).sum(-1)
    sin = t_other[..., 0] * me[..., 1] - t_other[..., 1] * me[..., 0]
    other_which = (ik % 2).to(xy.dtype)
    other_class = onehot.repeat_interleave(2, 1).gather(
        1, rearrange(ik, "b m k -> b (m k)")[..., None].expand(-1, -1, NUM_CLASSES)
    )
    other_class = rearrange(other_class, "b (m k) c -> b m k c", k=k)
    present = (dk < _FAR / 2).to(xy.dtype)
    near = (
        torch.cat(
            [
                (along / 10.0).clamp(-3.0, 3.0)[..., None],
                (across / 10.0).clamp(-3.0, 3.0)[..., None],
                torch.log1p(dk.clamp(max=30.0))[..., None],
                cos[..., None],
                sin[..., None],
                other_which[..., None],
                other_class,
                present[..., None],
            ],
            -1,
        )
        * present[..., None]
    )
    if k < NUM_NEIGHBOURS:
        near = torch.cat([near, near.new_zeros(b, 2 * n, NUM_NEIGHBOURS - k, _PER_NEIGHBOUR)], 2)
    near = rearrange(near, "b (n e) k f -> b n e (k f)", e=2)
    # the nearest point of any other element
    flat = rearrange(xy, "b n p d -> b (n p) d")
    point_owner = torch.arange(n, device=xy.device).repeat_interleave(p)
    to_point = flat[:, None] - e_flat[:, :, None]  # (B, 2N, N·P, 2)
    d_point = to_point.norm(dim=-1)
    point_ok = whole.repeat_interleave(p, 1)
    d_point = torch.where(
        (owner[:, None] == point_owner[None, :])[None] | ~point_ok[:, None, :], _FAR, d_point
    )
    i_min = _tie_broken(d_point, to_point, t_flat[:, :, None, :]).argmin(-1)
    d_min = d_point.gather(-1, i_min[..., None])[..., 0]
    v = to_point.gather(2, i_min[..., None, None].expand(-1, -1, 1, 2))[:, :, 0]
    has = (d_min < _FAR / 2).to(xy.dtype)
    body = (
        torch.stack(
            [
                ((v * t_flat).sum(-1) / 10.0).clamp(-3.0, 3.0),
                ((v[..., 0] * t_flat[..., 1] - v[..., 1] * t_flat[..., 0]) / 10.0).clamp(-3.0, 3.0),
                torch.log1p(d_min.clamp(max=30.0)),
                has,
            ],
            -1,
        )
        * has[..., None]
    )
    body = rearrange(body, "b (n e) f -> b n e f", e=2)
    features = torch.cat([own, near, body], -1)
    return torch.where(ok[..., None, None], features, torch.zeros_like(features)), ok


def _tie_broken(dist: torch.Tensor, rel: torch.Tensor, tangent: torch.Tensor, *extra: torch.Tensor):
    """``dist`` (float64) with ties between equally far candidates broken by what they are (where
    they lie along and across ``tangent``, then ``extra``), not by their index, so that the
    features are the same in any element order. ``rel (..., 2)`` are the candidates' offsets."""
    along = (rel * tangent).sum(-1)
    across = rel[..., 0] * tangent[..., 1] - rel[..., 1] * tangent[..., 0]
    key, scale = dist.double(), 1e-6
    for term in (along, across, *extra):
        key = key + scale * torch.tanh(term.double())
        scale *= 0.1
    return key


def _project(points: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
    """Arc length (m) of each ``query (B, N, 2)`` projected on its element ``(B, N, P, ≥2)``, the
    first and last segments extended past the ends (negative before the start, beyond the length
    after the end)."""
    cum, seg = _arc(points)
    a = points[..., :-1, :2]
    s = points[..., 1:, :2] - a
    u = ((query[..., None, :] - a) * s).sum(-1) / (seg**2).clamp(min=1e-12)
    lo = torch.zeros(seg.shape[-1], dtype=u.dtype, device=u.device)
    hi = torch.ones_like(lo)
    lo[0], hi[-1] = -math.inf, math.inf
    u = torch.maximum(torch.minimum(u, hi), lo)
    gap = (a + u[..., None] * s - query[..., None, :]).norm(dim=-1)
    gap = torch.where(seg > 0, gap, math.inf)
    i = gap.argmin(-1, keepdim=True)
    return (cum[..., :-1].gather(-1, i) + u.gather(-1, i) * seg.gather(-1, i))[..., 0]


def ideal_end_moves(online: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The moves ``(B, N, 2)`` (m) that put each online element's ends where the target's project
    onto it (start, end; positive extends): the stage's training targets. Shapes: online and
    target ``(B, N, P, ≥2)``."""
    if online.shape[:3] != target.shape[:3] or online.dim() != 4:
        raise ValueError(
            f"online and target must both be (B, N, P, D >= 2), got {tuple(online.shape)} and {tuple(target.shape)}"
        )
    length = _arc(online)[0][..., -1]
    start = _project(online, target[:, :, 0, :2])
    end = _project(online, target[:, :, -1, :2])
    return torch.stack([-start, end - length], -1)


def move_ends(points: torch.Tensor, moves: torch.Tensor) -> torch.Tensor:
    """Each element with its start and end moved by ``moves (B, N, 2)`` (m; positive extends along
    the end tangent, negative cuts back along the element, at most :data:`MAX_CUT` of its length),
    resampled to ``P`` points equally spaced by arc length on the new extent. An element whose two
    moves are 0 is returned exactly. Shapes: points ``(B, N, P, D ≥ 2)``."""
    if points.dim() != 4 or points.shape[-1] < 2 or points.shape[2] < 2:
        raise ValueError(f"points must have shape (B, N, P >= 2, D >= 2), got {tuple(points.shape)}")
    if tuple(moves.shape) != (*points.shape[:2], 2):
        raise ValueError(
            f"moves must have shape (B, N, 2) = {(*points.shape[:2], 2)}, got {tuple(moves.shape)}"
        )
    p = points.shape[2]
    cum, seg = _arc(points)
    length = cum[..., -1]
    start = torch.maximum(moves[..., 0], -MAX_CUT * length)
    end = torch.maximum(moves[..., 1], -MAX_CUT * length)
    w = torch.linspace(0.0, 1.0, p, dtype=points.dtype, device=points.device)
    s = -start[..., None] + w * (length + start + end)[..., None]  # (B, N, P) arc length of each new point
    i = torch.searchsorted(cum.contiguous(), s.clamp(min=0).contiguous()).clamp(1, p - 1)
    c0, c1 = cum.gather(-1, i - 1), cum.gather(-1, i)
    d = points.shape[-1]
    x0 = points.gather(-2, (i - 1)[..., None].expand(-1, -1, -1, d))
    x1 = points.gather(-2, i[..., None].expand(-1, -1, -1, d))
    r = ((s - c0) / (c1 - c0).clamp(min=1e-12)).clamp(0.0, 1.0)[..., None]
    out = x0 + r * (x1 - x0)
    head = (points[..., 1, :] - points[..., 0, :]) / seg[..., :1].clamp(min=1e-12)
    tail = (points[..., -1, :] - points[..., -2, :]) / seg[..., -1:].clamp(min=1e-12)
    before = points[..., :1, :] + s[..., None] * head[..., None, :]
    after = points[..., -1:, :] + (s - length[..., None])[..., None] * tail[..., None, :]
    out = torch.where((s < 0)[..., None], before, out)
    out = torch.where((s > length[..., None])[..., None], after, out)
    still = (moves == 0).all(-1) | (length <= 0)
    return torch.where(still[..., None, None], points, out)


def _mlp(hidden_dim: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(NUM_FEATURES, hidden_dim),
        nn.ReLU(),
        nn.Linear(hidden_dim, hidden_dim),
        nn.ReLU(),
        nn.Linear(hidden_dim, 1),
    )


class EndStage(nn.Module):
    """``members`` small MLPs on :func:`end_features`; their mean is each end's move (see the module
    doc). As many more (``spread_members``) predict how far off each moved end still is (m, the
    mean absolute residual of the moves on the maps it was fitted on); a moved element's point a
    share ``w`` of the way from start to end gets the spread ``c·sqrt((r_s(1 - w))² + (r_e w)²)``,
    ``c`` (``spread_scale``) set so that 68 % of the fitted ends lie within it.

    Shapes:
        ``moves(points (B, N, P, D), element_mask (B, N), element_class (B, N) | None,
        point_mask (B, N, P) | None)`` → ``(B, N, 2)`` (m), 0 for elements it leaves alone and
        everywhere until :func:`fit_end_stage` ran; ``moves_and_spread(...)`` also → the spread
        ``(B, N, P)`` (m), 0 where it moves nothing.
    """

    def __init__(
        self,
        hidden_dim: int = 128,
        members: int = 3,
        crop: tuple[tuple[float, float], tuple[float, float]] = _CROP,
    ) -> None:
        super().__init__()
        self.crop = crop
        self.members = nn.ModuleList(_mlp(hidden_dim) for _ in range(members))
        self.spread_members = nn.ModuleList(_mlp(hidden_dim) for _ in range(members))
        self.register_buffer("mean", torch.zeros(NUM_FEATURES))
        self.register_buffer("std", torch.ones(NUM_FEATURES))
        self.register_buffer("spread_scale", torch.ones(()))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    def features(self, points, element_mask, element_class=None, point_mask=None):
        return end_features(points, element_mask, element_class, point_mask, self.crop)

    def _mean_of(self, members, features: torch.Tensor) -> torch.Tensor:
        x = (features.to(self.mean.dtype) - self.mean) / self.std
        return torch.stack([m(x)[..., 0] for m in members]).mean(0)

    def moves_of(self, features: torch.Tensor) -> torch.Tensor:
        """The members' mean move (m) for features ``(..., NUM_FEATURES)`` → ``(...)``."""
        return self._mean_of(self.members, features).clamp(-MAX_MOVE_M, MAX_MOVE_M)

    def residuals_of(self, features: torch.Tensor) -> torch.Tensor:
        """The spread members' mean absolute residual (m, at least 1 mm) of each end's move → ``(...)``."""
        return self._mean_of(self.spread_members, features).clamp(1e-3, MAX_MOVE_M)

    def moves(self, points, element_mask, element_class=None, point_mask=None) -> torch.Tensor:
        return self.moves_and_spread(points, element_mask, element_class, point_mask)[0]

    def moves_and_spread(
        self, points, element_mask, element_class=None, point_mask=None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        b, n, p = points.shape[:3]
        if not bool(self.fitted):
            _check(points, element_mask, element_class, point_mask)
            return points.new_zeros(b, n, 2), points.new_zeros(b, n, p)
        features, ok = self.features(points, element_mask, element_class, point_mask)
        moves = torch.where(ok[..., None], self.moves_of(features).to(points.dtype), 0.0)
        r = self.residuals_of(features).to(points.dtype)
        w = torch.linspace(0.0, 1.0, p, dtype=points.dtype, device=points.device)
        spread = self.spread_scale * torch.sqrt((r[..., :1] * (1 - w)) ** 2 + (r[..., 1:] * w) ** 2)
        return moves, torch.where(ok[..., None], spread, 0.0)


def build_end_stage(trust, codec_name: str) -> EndStage | None:
    """The end stage a ``TrustConfig`` asks for (None without one).

    Raises:
        ValueError: an end stage on a codec other than ``cartesian`` (it reads positions in metres).
    """
    if trust is None or not trust.end_stage:
        return None
    if codec_name != "cartesian":
        raise ValueError(
            f"TrustConfig.end_stage reads positions in metres: it needs the cartesian codec, got {codec_name!r}"
        )
    return EndStage(crop=trust.gate_crop)


def _fit_members(members, xs, ys, steps, batch_size, lr, seed) -> list[float]:
    out = []
    for k, member in enumerate(members):

        def batch_loss(idx, member=member):
            return nn.functional.smooth_l1_loss(member(xs[idx])[:, 0], ys[idx])

        out.append(fit_mlp(member, batch_loss, len(xs), steps, batch_size, lr, seed + k, 1e-4))
    return out


def fit_end_stage(
    stage: EndStage,
    features: torch.Tensor,
    moves: torch.Tensor,
    steps: int = 3000,
    batch_size: int = 512,
    lr: float = 3e-3,
    seed: int = 0,
) -> list[float]:
    """Fit ``stage`` by a Huber loss (1 m) on the moves: ``features (S, NUM_FEATURES)`` of ``S`` ends
    (:meth:`EndStage.features`) and their ideal ``moves (S,)`` (m, :func:`ideal_end_moves`; clipped
    to :data:`MAX_MOVE_M`); then its spread members on the absolute residuals of those moves (in
    sample); then ``spread_scale``, so that 68 % of the fitted ends' residuals lie within their
    spread (the error along the element at its ends; a moved element's points also carry the error
    across it, which the stage does not rank). Each member starts from its own seed;
    cosine learning-rate decay. Returns the mean loss of the last 100 steps of each move member.

    Raises:
        ValueError: shapes that do not fit, NaN / inf, or no ends.
    """
    check_table(features, NUM_FEATURES, moves, "moves", "end")
    x = features.to(stage.mean.dtype)
    mean, std = x.mean(0), x.std(0, correction=0) + 1e-6
    xs, ys = (x - mean) / std, moves.to(x.dtype).clamp(-MAX_MOVE_M, MAX_MOVE_M)
    out = _fit_members(stage.members, xs, ys, steps, batch_size, lr, seed)
    with torch.no_grad():
        stage.mean.copy_(mean)
        stage.std.copy_(std)
        residual = (ys - stage.moves_of(x)).abs()
    _fit_members(stage.spread_members, xs, residual, steps, batch_size, lr, seed + len(stage.members))
    with torch.no_grad():
        ratio = residual / stage.residuals_of(x)
        stage.spread_scale.fill_(float(torch.quantile(ratio.flatten()[: 2**24], 0.6827)))
        stage.fitted.fill_(True)
    return out
