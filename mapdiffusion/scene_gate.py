"""A scene-level gate: does this online map show truncation, the error the refiner fixes?

From one element, an end the mapper cut short and an end where the road really ends look alike,
so a refiner trained on maps that are mostly truncated lengthens ends everywhere, and a trust head
that judges one element at a time cannot tell it not to (benchmarks, issue 12). A whole map shows
more. Where the lane graph joined elements end to start, truncation opens gaps of metres; offset,
rotation and bending move ends by decimetres; a correct map's junctions meet. The gate pools that
over the map: for every element end that is not on the border of the mapper's crop (where the
ground truth is clipped too), the distance to the nearest endpoint of another element. Its
features (:func:`end_gap_features`) are the histogram of those distances, the share of ends that
touch another element, the number of ends and their median gap; a few small MLPs read them.

Where the gap points tells the errors apart at places the gate never saw. A cut end leaves the
next element ahead of it, along its outward tangent; a rotation or a bend moves an end across the
element; an offset moves both ends either way. So the features also hold the histogram of each
gap's part across the end's tangent and the shares of gaps (of 0.25 m or more) that lie mostly
ahead of the end or mostly behind it. Fitted without them on the places of one dataset, the gate
opened on 6–9 % of the bent maps of the other, with them on 2 % (``docs/benchmarks.md``,
session 30).

A closed gate limits the trust head to the online side of its choice (the online element or its
smoothing) for every element of the map; an open one leaves the head's verdict as it is. The gate
reads the online map alone, never the denoiser, so it is fitted after training
(:func:`fit_scene_gate`) on maps whose truncation is known, and a new place's maps look to it as
its training maps did. An unfitted gate is open everywhere: a model with one refines as without.
In a model with an end stage the gate is fitted on another label: whether the fitted stage mends
the map (:func:`~mapdiffusion.bench.map_methods.stage_gain_labels`). The stage mends most offset
maps too, and harms rotated, bent and correct ones.

Positions are the first two input channels, in metres (a Cartesian codec).
"""

from __future__ import annotations

import torch
from torch import nn

from mapdiffusion._fitting import check_table, fit_mlp
from mapdiffusion._validation import check_mask
from mapdiffusion.denoisers.trust import ONLINE, SMOOTHED_ONLINE, TrustConfig

GAP_BINS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 16.0)
"""Upper edges (m) of the gap histogram; gaps beyond the last fall in one more bin."""

NUM_FEATURES = 2 * (len(GAP_BINS) + 1) + 5
_AHEAD_MIN_M = 0.25  # gaps this long or longer count as ahead of or behind their end
_TOUCH_M = 0.5  # an end this close to any point of another element touches it
_MEDIAN_CAP_M = 50.0
_NO_NEIGHBOUR_M = 1e3  # the gap of an end with no other element in the map
_CROP = TrustConfig.gate_crop  # the online-mapping crop (mapdiffusion.evaluation's DEFAULT_CROP)


def end_gap_features(
    points: torch.Tensor,
    element_mask: torch.Tensor,
    point_mask: torch.Tensor | None = None,
    crop: tuple[tuple[float, float], tuple[float, float]] = _CROP,
    border_m: float = 1.0,
) -> torch.Tensor:
    """The gate's pooled features of each map: ``(B, N, P, D ≥ 2)`` → ``(B, NUM_FEATURES)``.

    For each end (first and last valid point) of a valid element farther than ``border_m`` from the
    edge of ``crop`` ``((xmin, xmax), (ymin, ymax))`` (m), its gap is the vector to the nearest end
    of another element, and its tangent points outward from the next valid point inward. The
    features are the share of those ends in each bin of ``GAP_BINS`` (and beyond), the share within
    0.5 m of any point of another element, ``log(1 + ends)``, the median gap (capped at 50 m); then
    the share of ends in each bin by the gap's part across the tangent (the whole gap where the
    element has one valid point), and the shares whose gap, at least 0.25 m long, lies more along
    the tangent than across it, ahead of the end and behind it. A map with fewer than two elements
    or no such end gets zeros.
    """
    if points.dim() != 4 or points.shape[-1] < 2:
        raise ValueError(f"points must have shape (B, N, P, D >= 2), got {tuple(points.shape)}")
    b, n, p, _ = points.shape
    element_mask = check_mask("element_mask", element_mask, (b, n), "(B, N)", points.device)
    if point_mask is None:
        point_mask = torch.ones(b, n, p, dtype=torch.bool, device=points.device)
    point_mask = check_mask("point_mask", point_mask, (b, n, p), "(B, N, P)", points.device)
    if n == 0:
        return torch.zeros(b, NUM_FEATURES, device=points.device)
    xy = points[..., :2].float()
    valid = point_mask & element_mask[..., None]
    has = valid.any(-1)
    at = torch.arange(p, device=points.device)
    forward = torch.where(valid, at, p).sort(-1).values.clamp(max=p - 1)  # valid indices first
    backward = torch.where(valid, at, -1).sort(-1, descending=True).values.clamp(min=0)
    second = (valid.sum(-1) > 1).long()  # the next valid point inward, where there is one
    index = [forward[..., 0], backward[..., 0]]
    inward = [forward.gather(-1, second[..., None])[..., 0], backward.gather(-1, second[..., None])[..., 0]]

    def at_index(ids):
        return torch.cat([xy.gather(2, i[..., None, None].expand(-1, -1, 1, 2))[:, :, 0] for i in ids], 1)

    ends = at_index(index)
    tangent = ends - at_index(inward)
    length = tangent.norm(dim=-1, keepdim=True)
    tangent = torch.where(length > 0, tangent / length.clamp(min=1e-12), 0.0)
    end_ok = torch.cat([has, has], dim=1)  # (B, 2N)
    owner = torch.arange(n, device=points.device).repeat(2)
    inf = torch.tensor(float("inf"), device=points.device)
    exact = "donot_use_mm_for_euclid_dist"  # the same distances whatever the element order
    gap = torch.cdist(ends, ends, compute_mode=exact)
    gap, nearest = torch.where((owner[:, None] == owner[None, :])[None] | ~end_ok[:, None, :], inf, gap).min(
        -1
    )
    vector = ends.gather(1, nearest[..., None].expand(-1, -1, 2)) - ends
    along = (vector * tangent).sum(-1)
    across = (vector[..., 0] * tangent[..., 1] - vector[..., 1] * tangent[..., 0]).abs()
    across = torch.where(length[..., 0] > 0, across, vector.norm(dim=-1))
    across = torch.where(torch.isfinite(gap), across, _NO_NEIGHBOUR_M)  # no other end: gap as a whole
    flat = xy.reshape(b, n * p, 2)
    point_owner = torch.arange(n, device=points.device).repeat_interleave(p)
    near = torch.cdist(ends, flat, compute_mode=exact)
    near = torch.where(
        (owner[:, None] == point_owner[None, :])[None] | ~valid.reshape(b, 1, n * p), inf, near
    ).amin(-1)
    (x0, x1), (y0, y1) = crop
    ex, ey = ends[..., 0], ends[..., 1]
    edge = torch.minimum(torch.minimum(ex - x0, x1 - ex), torch.minimum(ey - y0, y1 - ey))
    keep = end_ok & (edge >= border_m)
    count = keep.sum(-1)
    denom = count.clamp(min=1).to(xy.dtype)
    gap = gap.clamp(max=_NO_NEIGHBOUR_M)
    edges = torch.tensor(GAP_BINS, device=points.device, dtype=gap.dtype)

    def histogram(values):  # bin k holds [edge_{k-1}, edge_k)
        buckets = torch.bucketize(values, edges, right=True)
        return (
            torch.stack([(keep & (buckets == k)).sum(-1) for k in range(len(GAP_BINS) + 1)], -1)
            / denom[:, None]
        )

    hist, side = histogram(gap), histogram(across)
    far = keep & (gap >= _AHEAD_MIN_M)
    ahead, behind = ((far & (sign * along > across)).sum(-1) / denom for sign in (1, -1))
    touch = (keep & (near < _TOUCH_M)).sum(-1) / denom
    ordered = torch.where(keep, gap.clamp(max=_MEDIAN_CAP_M), inf).sort(-1).values
    lo, hi = ((count - 1).clamp(min=0) // 2), (count // 2).clamp(max=2 * n - 1)
    median = (ordered.gather(1, lo[:, None]) + ordered.gather(1, hi[:, None]))[:, 0] / 2
    scalars = [touch, torch.log1p(count.to(xy.dtype)), median]
    feats = torch.cat([hist, torch.stack(scalars, -1), side, torch.stack([ahead, behind], -1)], -1)
    usable = (has.sum(-1) >= 2) & (count > 0)
    return torch.where(usable[:, None], feats, torch.zeros_like(feats))


class SceneGate(nn.Module):
    """``members`` small MLPs on :func:`end_gap_features`; their mean probability that the map is
    truncated opens the gate above ``threshold`` (see the module doc).

    Shapes:
        ``probability(points (B, N, P, D), element_mask (B, N), point_mask (B, N, P) | None)`` →
        ``(B,)``; ``is_open(...)`` → ``(B,)`` bool (all True until :func:`fit_scene_gate` ran).
    """

    def __init__(
        self,
        hidden_dim: int = 32,
        members: int = 3,
        threshold: float = 0.5,
        crop: tuple[tuple[float, float], tuple[float, float]] = _CROP,
        border_m: float = 1.0,
    ) -> None:
        super().__init__()
        self.threshold, self.crop, self.border_m = float(threshold), crop, float(border_m)
        self.members = nn.ModuleList(
            nn.Sequential(nn.Linear(NUM_FEATURES, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, 1))
            for _ in range(members)
        )
        self.register_buffer("mean", torch.zeros(NUM_FEATURES))
        self.register_buffer("std", torch.ones(NUM_FEATURES))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    def features(self, points, element_mask, point_mask=None) -> torch.Tensor:
        return end_gap_features(points, element_mask, point_mask, self.crop, self.border_m)

    def probability_of(self, features: torch.Tensor) -> torch.Tensor:
        x = (features.to(self.mean.dtype) - self.mean) / self.std
        return torch.stack([torch.sigmoid(m(x)[:, 0]) for m in self.members]).mean(0)

    def probability(self, points, element_mask, point_mask=None) -> torch.Tensor:
        return self.probability_of(self.features(points, element_mask, point_mask))

    def is_open(self, points, element_mask, point_mask=None) -> torch.Tensor:
        if not bool(self.fitted):
            return torch.ones(points.shape[0], dtype=torch.bool, device=points.device)
        return self.probability(points, element_mask, point_mask) > self.threshold

    def gate(self, choice, logits, points, element_mask, point_mask=None, opened=None) -> torch.Tensor:
        """The trust head's ``choice (B, N)``, with every element of a map the gate keeps shut
        limited to the online side (the online element, or its smoothing where the head's
        ``logits (B, N, C)`` rate that higher). ``opened``: :meth:`is_open`'s answer, if the
        caller has it."""
        closed = ~(self.is_open(points, element_mask, point_mask) if opened is None else opened)
        online_side = torch.full_like(choice, ONLINE)
        if logits.shape[-1] > SMOOTHED_ONLINE:
            smoother = logits[..., SMOOTHED_ONLINE] > logits[..., ONLINE]
            online_side = torch.where(smoother, SMOOTHED_ONLINE, online_side)
        return torch.where(closed[:, None], online_side, choice)


def build_scene_gate(trust, codec_name: str) -> SceneGate | None:
    """The gate a ``TrustConfig`` asks for (None without one).

    Raises:
        ValueError: a gate on a codec other than ``cartesian`` (it reads positions in metres).
    """
    if trust is None or not trust.scene_gate:
        return None
    if codec_name != "cartesian":
        raise ValueError(
            f"TrustConfig.scene_gate reads positions in metres: it needs the cartesian codec, got {codec_name!r}"
        )
    return SceneGate(threshold=trust.gate_threshold, crop=trust.gate_crop, border_m=trust.gate_border_m)


def fit_scene_gate(
    gate: SceneGate,
    features: torch.Tensor,
    truncated: torch.Tensor,
    steps: int = 2000,
    batch_size: int = 256,
    lr: float = 3e-3,
    seed: int = 0,
) -> list[float]:
    """Fit ``gate`` by cross-entropy: ``features (S, NUM_FEATURES)`` of ``S`` maps
    (:meth:`SceneGate.features`) and whether each is ``truncated (S,)``. Each member starts from
    its own seed. Returns the mean loss of the last 100 steps of each member.

    Raises:
        ValueError: shapes that do not fit, NaN / inf features, or labels of one class only.
    """
    check_table(features, NUM_FEATURES, truncated, "truncated", "map")
    y = truncated.to(torch.bool)
    if y.all() or not y.any():
        raise ValueError("truncated must hold both truncated and untruncated maps")
    x = features.to(gate.mean.dtype)
    mean, std = x.mean(0), x.std(0) + 1e-6
    xs, ys = (x - mean) / std, y.to(x.dtype)
    out = []
    for k, member in enumerate(gate.members):

        def batch_loss(idx, member=member):
            return nn.functional.binary_cross_entropy_with_logits(member(xs[idx])[:, 0], ys[idx])

        out.append(fit_mlp(member, batch_loss, len(xs), steps, batch_size, lr, seed + k, 1e-4, cosine=False))
    with torch.no_grad():
        gate.mean.copy_(mean)
        gate.std.copy_(std)
        gate.fitted.fill_(True)
    return out
