"""Map diffusion inside a QCNet map encoder, by hooks: refine its relations, train with its loss.

:func:`wrap_map_encoder` takes the host's ``QCNetMapEncoder`` instance (upstream ZikangZhou/QCNet
or :class:`mapdiffusion.models.QCNetMapEncoder`) and hooks it; nothing of QCNet is copied. Any
subset of three stages refines what the encoder sees:

* ``"pt2pl"``: the point-to-polygon descriptors, at ``r_pt2pl_emb``, as the ordered point
  sequence of every polygon ``(B scenes, N polygons, P points, D)``;
* ``"pl2pl"``: the polygon-to-polygon descriptors, at ``r_pl2pl_emb``, as the *unordered set* of
  edges into every polygon ``(B targets, N in-degree, 1, D)`` (refiners with ``min_points=1``,
  permutation-equivariant across N);
* ``"cart"``: the point positions (and orientations), before the encoder runs, as ordered point
  sequences; every field QCNet derives from the points (segment magnitudes and heights, point
  orientations when cart does not refine them, polygon poses) is then recomputed from the refined
  points (:func:`~mapdiffusion.adapters.qcnet_relations.apply_cart`), so the encoder, its
  descriptors and its pl2pl radius graph see one consistent map. The caller's ``HeteroData`` is
  shallow-copied, never modified.

Refinement keeps the autograd graph, so the host's loss trains the refiners jointly
(``host_gradient`` scales that share; an unconstrained host loss can pull the refined rows away
from the ground truth, see ``examples/qcnet_adapter.py``); their own diffusion loss, :meth:`QCNetMapDiffusion.diffusion_loss`, needs the ground-truth map stored in the
same ``HeteroData`` under :data:`GT_KEYS` (``with_ground_truth`` puts it there)::

    data['map_point']['gt_position']      (N_pt, C)  m    same indexing as data['map_point']
    data['map_point']['gt_orientation']   (N_pt,)    rad
    data['map_polygon']['gt_position']    (N_pl, C)  m    same indexing as data['map_polygon']
    data['map_polygon']['gt_orientation'] (N_pl,)    rad

Freshly built refiners leave the encoder's outputs bit for bit unchanged, and so does
:meth:`QCNetMapDiffusion.remove`. Each refiner's codec scale comes from the host (``pl2pl_radius``)
or the data (:func:`fit_scales` on a batch: distances and the scene's extent), never from an ego
crop the host may not use (:mod:`~mapdiffusion.adapters.qcnet_stages`). Wrapping a host takes about
ten lines::

    from mapdiffusion.adapters.qcnet import wrap_map_encoder

    encoder = model.encoder.map_encoder            # the host's QCNetMapEncoder instance
    # fresh refiners, their scales from the host and a representative batch (or pass your own
    # {stage: default_diffusion(stage, encoder=encoder, data=batch, hidden_dim=...)})
    handle = wrap_map_encoder(encoder, stages=("pt2pl", "pl2pl"), data=batch)
    optimizer = torch.optim.AdamW([*model.parameters(), *handle.parameters()], lr=5e-4)
    # a training step; data carries the GT map under map_point/map_polygon gt_position, gt_orientation
    loss = host_loss(model(data), data) + handle.diffusion_loss(data)
    loss.backward(); optimizer.step(); optimizer.zero_grad()
    handle.remove()                                # the encoder is unwrapped again
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import torch
from torch import nn
from torch_geometric.data import HeteroData

from mapdiffusion.diffusion import MapDiffusion

from .qcnet_ground_truth import (
    GT_KEYS,
    GT_POINT_ORIENTATION,
    GT_POINT_POSITION,
    GT_POLYGON_ORIENTATION,
    GT_POLYGON_POSITION,
    gt_keys,
    with_ground_truth,
)
from .qcnet_layout import PaddedLayout
from .qcnet_online import GT_POINT_VALID, GT_POLYGON_VALID, MatchReport, OnlineMapFields, online_map_fields
from .qcnet_relations import (
    PL2PL_MAX_NUM_NEIGHBORS,
    Relation,
    apply_cart,
    cart_relation,
    check_descriptors,
    pl2pl_relation,
    polar_order,
    pt2pl_relation,
)
from .qcnet_stages import (
    STAGES,
    TRAINING_DEFAULTS,
    default_diffusion,
    fit_scales,
    host_scales,
    scale_advice,
    validate_stage,
)

__all__ = [
    "GT_KEYS",
    "GT_POINT_ORIENTATION",
    "GT_POINT_POSITION",
    "GT_POINT_VALID",
    "GT_POLYGON_ORIENTATION",
    "GT_POLYGON_POSITION",
    "GT_POLYGON_VALID",
    "MatchReport",
    "OnlineMapFields",
    "STAGES",
    "QCNetMapDiffusion",
    "StageRows",
    "TRAINING_DEFAULTS",
    "default_diffusion",
    "fit_scales",
    "host_scales",
    "online_map_fields",
    "with_ground_truth",
    "wrap_map_encoder",
]

_ENCODER_ATTRIBUTES = ("input_dim", "pl2pl_radius", "r_pt2pl_emb", "r_pl2pl_emb")


@dataclass(frozen=True)
class StageRows:
    """One stage's rows before and after refinement, and their ground truth (for diagnostics).

    Attributes:
        online: ``(E, D)`` rows of the online map in the host's channel order (pt2pl, pl2pl:
            ``[|d_xy| (m), angle (rad), (d_z (m),) Δheading (rad)]``; cart: ``[x, y, (z) (m),
            (orientation (rad))]``).
        refined: ``(E, D)`` the same rows after refinement.
        target: ``(E, D)`` the ground-truth rows, or ``None`` without ground truth.
    """

    online: torch.Tensor
    refined: torch.Tensor
    target: torch.Tensor | None


def _check_encoder(encoder: object) -> None:
    missing = [a for a in _ENCODER_ATTRIBUTES if not hasattr(encoder, a)]
    if not isinstance(encoder, nn.Module) or missing:
        raise TypeError(
            "encoder must be a QCNetMapEncoder-like nn.Module with attributes "
            f"{_ENCODER_ATTRIBUTES}; {type(encoder).__name__} lacks {missing}"
        )


def _continuous_inputs(args: tuple, kwargs: dict) -> torch.Tensor:
    if "continuous_inputs" in kwargs:
        return kwargs["continuous_inputs"]
    if args:
        return args[0]
    raise TypeError("the hooked embedding was called without continuous_inputs")


def _replace_continuous(args: tuple, kwargs: dict, value: torch.Tensor) -> tuple[tuple, dict]:
    if "continuous_inputs" in kwargs:
        return args, {**kwargs, "continuous_inputs": value}
    return (value, *args[1:]), kwargs


class QCNetMapDiffusion(nn.Module):
    """The hooks :func:`wrap_map_encoder` put on a QCNet map encoder, and the refiners they run.

    An ``nn.Module`` whose parameters are the refiners' only (``diffusion[stage]``), so
    ``handle.parameters()`` go to the host's optimizer and ``handle.to(device)`` /
    ``handle.state_dict()`` move and save them; the encoder is referenced, not owned. Use it as a
    context manager, or call :meth:`remove`, to unwrap the encoder.

    Attributes:
        diffusion: ``nn.ModuleDict`` stage -> :class:`~mapdiffusion.MapDiffusion`.
        stages: the active stages, in the order they act on the map.
        num_steps: denoising steps of every refinement.
        start: ``"deterministic"`` or ``"noised"`` (see :meth:`MapDiffusion.refine`).
        generator: random source of a noised start; set it for reproducible sampling.
        check: compare the host's descriptors with the recomputed ones at every call.
        host_gradient: scale of the host loss's gradient that reaches the refiners through the
            refinement: 1 trains them fully jointly; 0 leaves them to :meth:`diffusion_loss`
            while the host still trains on the refined rows (and its gradient still reaches
            whatever produced the online rows). Outputs are the same up to rounding.
    """

    def __init__(
        self,
        encoder: nn.Module,
        diffusion: Mapping[str, MapDiffusion],
        stages: tuple[str, ...],
        num_steps: int = 1,
        start: str = "deterministic",
        check: bool = True,
        host_gradient: float = 1.0,
    ) -> None:
        super().__init__()
        _check_encoder(encoder)
        if start not in ("deterministic", "noised"):
            raise ValueError(f"start must be 'deterministic' or 'noised', got {start!r}")
        if not isinstance(num_steps, int) or num_steps < 1:
            raise ValueError(f"num_steps must be an integer >= 1, got {num_steps!r}")
        object.__setattr__(self, "_encoder", encoder)
        self.input_dim = int(encoder.input_dim)
        self.stages = tuple(s for s in STAGES if s in stages)
        self.diffusion = nn.ModuleDict({s: diffusion[s] for s in self.stages})
        for s in self.stages:
            validate_stage(s, self.diffusion[s], self.input_dim)
        if not 0.0 <= host_gradient <= 1.0:
            raise ValueError(f"host_gradient must lie in [0, 1], got {host_gradient!r}")
        self.num_steps, self.start, self.check = num_steps, start, check
        self.host_gradient = float(host_gradient)
        self.generator: torch.Generator | None = None
        self._data: HeteroData | None = None
        self._pl2pl_edges: torch.Tensor | None = None
        self._hooks: list = []
        self._scale_checked: set[str] = set()
        if self.stages:
            self._hooks.append(encoder.register_forward_pre_hook(self._enter, with_kwargs=True))
            self._hooks.append(encoder.register_forward_hook(self._leave, always_call=True))
        if "pt2pl" in self.stages:
            self._hooks.append(
                encoder.r_pt2pl_emb.register_forward_pre_hook(self._pt2pl_hook, with_kwargs=True)
            )
        if "pl2pl" in self.stages:
            self._hooks.append(
                encoder.r_pl2pl_emb.register_forward_pre_hook(self._pl2pl_hook, with_kwargs=True)
            )
            layers = getattr(encoder, "pl2pl_layers", None)
            if layers is not None and len(layers) > 0:
                self._hooks.append(
                    layers[0].register_forward_pre_hook(self._pl2pl_layer_hook, with_kwargs=True)
                )

    @property
    def encoder(self) -> nn.Module:
        """The wrapped host encoder."""
        return self._encoder

    # ------------------------------------------------------------------ relations
    @property
    def _orientation(self) -> bool:
        return self.diffusion["cart"].codec.input_dim == self.input_dim + 1

    def _orientation_of(self, stage: str) -> bool:
        return stage != "cart" or self._orientation

    def _relation(self, stage: str, data: HeteroData, gt: bool) -> Relation:
        model = self.diffusion[stage]
        if stage == "pt2pl":
            return pt2pl_relation(data, self.input_dim, model.config.min_points, gt)
        if stage == "pl2pl":
            cap = getattr(self.encoder, "pl2pl_max_num_neighbors", PL2PL_MAX_NUM_NEIGHBORS)
            return pl2pl_relation(data, self.input_dim, float(self.encoder.pl2pl_radius), cap, gt)
        return cart_relation(data, self.input_dim, self._orientation, model.config.min_points, gt)

    def _codec_order(self, stage: str, rows: torch.Tensor) -> torch.Tensor:
        return rows if stage == "cart" else rows[:, polar_order(self.input_dim)]

    def refine_rows(self, stage: str, rows: torch.Tensor, layout: PaddedLayout) -> torch.Tensor:
        """Refine one stage's flat rows through a padded layout with the stage's refiner.

        The hooks call this; it is public for hosts that build their rows another way. The rows
        are refined as the valid points of the layout with ``num_steps`` / ``start`` /
        ``generator`` (:meth:`~mapdiffusion.MapDiffusion.refine_points`: ``refine``'s numbers,
        with the padded map built only for a dense layout or a trust head); with a freshly built
        refiner the result equals ``rows`` bit for bit, and the autograd graph is kept.

        Args:
            stage: an active stage.
            rows: rows in the host's channel order (see :class:`StageRows`).
            layout: where each row goes (``sequence_layout`` for pt2pl and cart, ``set_layout``
                for pl2pl).

        Shapes:
            rows: ``(E, D)`` with ``E = layout.num_rows``. Returns ``(E, D)``.

        Raises:
            ValueError: ``stage`` is not active, or ``rows`` does not fit ``layout``.
        """
        if stage not in self.stages:
            raise ValueError(f"stage must be one of the active stages {self.stages}, got {stage!r}")
        if rows.dim() != 2 or rows.size(0) != layout.num_rows:
            raise ValueError(f"rows must have shape (E={layout.num_rows}, D), got {tuple(rows.shape)}")
        if layout.num_rows == 0 or 0 in layout.shape:
            return rows
        values = self._codec_order(stage, rows)
        if stage not in self._scale_checked:  # once per stage: does the codec's scale fit the rows?
            self._scale_checked.add(stage)
            advice = scale_advice(stage, self.diffusion[stage].codec, values[None, None], None)
            if advice is not None:
                warnings.warn(advice, UserWarning, stacklevel=2)
        refined = self.diffusion[stage].refine_points(  # the padded layout is built only if needed
            values,
            layout.slot,
            layout.element_mask,
            layout.point_mask,
            num_steps=self.num_steps,
            start=self.start,
            generator=self.generator,
        )
        if self.host_gradient != 1.0 and torch.is_grad_enabled():
            # same values; the refiners' share of the gradient is scaled by host_gradient
            delta = refined - values
            refined = values + (delta.detach() + self.host_gradient * (delta - delta.detach()))
        return self._codec_order(stage, refined)

    # ------------------------------------------------------------------ hooks
    def _enter(self, module: nn.Module, args: tuple, kwargs: dict):
        data = args[0] if args else kwargs.get("data")
        if not isinstance(data, HeteroData):
            raise TypeError(f"the wrapped encoder expects a HeteroData map graph, got {type(data).__name__}")
        if "cart" in self.stages:
            relation = self._relation("cart", data, gt=False)
            refined = self.refine_rows("cart", relation.rows, relation.layout)
            data = apply_cart(data, relation, refined, self.input_dim, self._orientation)
            args, kwargs = ((data, *args[1:]), kwargs) if args else (args, {**kwargs, "data": data})
        self._data = data
        return args, kwargs

    def _leave(self, module: nn.Module, args: tuple, output: object) -> None:
        self._data = None
        self._pl2pl_edges = None

    def _captured(self, where: str) -> HeteroData:
        if self._data is None:
            raise RuntimeError(
                f"{where} ran outside the wrapped encoder's forward; the adapter needs the map "
                "graph the encoder was called with"
            )
        return self._data

    def _check(self, stage: str, hooked: torch.Tensor, relation: Relation) -> None:
        if self.check:
            check_descriptors(stage, hooked, relation.rows)
        elif hooked.dim() != 2 or hooked.size(0) != relation.layout.num_rows:
            raise RuntimeError(
                f"r_{stage}_emb got continuous_inputs of shape {tuple(hooked.shape)} but the "
                f"adapter finds {relation.layout.num_rows} {stage} edges"
            )

    def _pt2pl_hook(self, module: nn.Module, args: tuple, kwargs: dict):
        data = self._captured("r_pt2pl_emb")
        hooked = _continuous_inputs(args, kwargs)
        relation = self._relation("pt2pl", data, gt=False)
        self._check("pt2pl", hooked, relation)
        return _replace_continuous(args, kwargs, self.refine_rows("pt2pl", hooked, relation.layout))

    def _pl2pl_hook(self, module: nn.Module, args: tuple, kwargs: dict):
        data = self._captured("r_pl2pl_emb")
        hooked = _continuous_inputs(args, kwargs)
        relation = self._relation("pl2pl", data, gt=False)
        self._check("pl2pl", hooked, relation)
        self._pl2pl_edges = relation.edge_index
        return _replace_continuous(args, kwargs, self.refine_rows("pl2pl", hooked, relation.layout))

    def _pl2pl_layer_hook(self, module: nn.Module, args: tuple, kwargs: dict) -> None:
        edges = args[2] if len(args) > 2 else kwargs.get("edge_index")
        expected, self._pl2pl_edges = self._pl2pl_edges, None
        if self.check and expected is not None and edges is not None and not torch.equal(edges, expected):
            raise RuntimeError(
                "the host encoder's pl2pl edge list differs from the adapter's recomputation "
                "(radius_graph of the polygons merged with the lane topology, as upstream QCNet); "
                "the host builds its pl2pl edges another way, so the refined descriptors would not "
                "line up with its edges"
            )

    # ------------------------------------------------------------------ public
    def remove(self) -> None:
        """Remove every hook: the encoder behaves exactly as unwrapped again. Idempotent."""
        for hook in self._hooks:
            hook.remove()
        self._hooks.clear()
        self._data = None
        self._pl2pl_edges = None

    def __enter__(self) -> QCNetMapDiffusion:
        return self

    def __exit__(self, *exc: object) -> None:
        self.remove()

    def diffusion_loss(
        self,
        data: HeteroData,
        generator: torch.Generator | None = None,
        tangent_weight: float | None = None,
        deterministic_fraction: float | None = None,
    ) -> torch.Tensor:
        """The summed diffusion loss (:meth:`MapDiffusion.loss`) of the active stages.

        Each stage noises its online rows, computed from ``data`` as given, and regresses the
        ground-truth rows computed by the same formulas on the same edges and points from the
        fields in :data:`GT_KEYS`. Stages are trained independently (pt2pl and pl2pl on the online
        map, not on the cart-refined one). Needs no encoder forward.

        Args:
            data: the online map graph carrying the ground-truth fields.
            generator: random source of the steps and noise.
            tangent_weight: :meth:`MapDiffusion.loss`'s tangent term, on the segments between
                consecutive points of a row (pt2pl and cart; pl2pl's rows are single vectors,
                so it adds nothing there), for every stage; None: each stage's entry of
                :data:`TRAINING_DEFAULTS`.
            deterministic_fraction: the share of graphs of a batch (each drawn independently) a
                stage trains at the deterministic start its refinement begins from (step
                ``t_trunc``, no noise; :meth:`MapDiffusion.loss`), the rest at a drawn step with
                noise, for every stage; None: each stage's entry of :data:`TRAINING_DEFAULTS`.

        Returns:
            A scalar tensor; 0, with a gradient path to every refiner parameter, when no stage
            has a row.

        Raises:
            KeyError: a ground-truth field the active stages need is missing.
            ValueError: a ground-truth field does not have the online field's shape.
        """
        total = sum(p.sum() for p in self.parameters()) * 0.0
        for stage in self.stages:
            relation = self._relation(stage, data, gt=True)
            layout = relation.layout
            if layout.num_rows == 0:
                continue
            online = layout.gather(self._codec_order(stage, relation.rows))
            target = layout.gather(self._codec_order(stage, relation.target))
            point_mask = layout.point_mask
            valid = _rows_with_ground_truth(stage, data, relation.edge_index)
            if valid is not None:  # rows of online elements no ground truth matched are not trained
                point_mask = point_mask & layout.gather(valid[:, None].to(online.dtype))[..., 0].bool()
            defaults = TRAINING_DEFAULTS[stage]
            total = total + self.diffusion[stage].loss(
                online,
                target,
                layout.element_mask,
                point_mask,
                generator=generator,
                tangent_weight=defaults["tangent_weight"] if tangent_weight is None else tangent_weight,
                deterministic_fraction=(
                    defaults["deterministic_fraction"]
                    if deterministic_fraction is None
                    else deterministic_fraction
                ),
            )
        return total

    def forward(self, data: HeteroData, *args, **kwargs) -> torch.Tensor:
        """Same as :meth:`diffusion_loss`."""
        return self.diffusion_loss(data, *args, **kwargs)

    def stage_rows(self, data: HeteroData, stage: str) -> StageRows:
        """One stage's online rows, their refinement and (when stored) their ground truth.

        Refines the online map as given (for pt2pl and pl2pl, not the cart-refined map the
        wrapped encoder sees when cart is active); wrap in ``torch.no_grad()`` for diagnostics.

        Raises:
            ValueError: ``stage`` is not active.
        """
        if stage not in self.stages:
            raise ValueError(f"stage must be one of the active stages {self.stages}, got {stage!r}")
        has_gt = all(key in data[node] for node, key in gt_keys(stage, self._orientation_of(stage)))
        relation = self._relation(stage, data, gt=has_gt)
        refined = self.refine_rows(stage, relation.rows, relation.layout)
        if stage != "cart":
            return StageRows(relation.rows, refined, relation.target)
        center = relation.center
        pad = [center] + ([center.new_zeros(len(center), 1)] if self._orientation else [])
        shift = torch.cat(pad, dim=-1)
        target = None if relation.target is None else relation.target + shift
        return StageRows(relation.rows + shift, refined + shift, target)


def _rows_with_ground_truth(stage: str, data: HeteroData, edge_index: torch.Tensor) -> torch.Tensor | None:
    """``(E,)`` bool: the stage's rows whose points and polygons all have a ground truth, from the
    ``gt_valid`` fields (:data:`GT_POINT_VALID`, :data:`GT_POLYGON_VALID`) that
    :func:`online_map_fields` writes; None when ``data`` has none (every row has one)."""
    node_pt, key_pt = GT_POINT_VALID
    node_pl, key_pl = GT_POLYGON_VALID
    has_pt, has_pl = key_pt in data[node_pt], key_pl in data[node_pl]
    if not (has_pt or has_pl):
        return None
    src, dst = edge_index
    if stage == "pl2pl":
        pl = data[node_pl][key_pl].bool() if has_pl else None
        return None if pl is None else pl[src] & pl[dst]
    valid = torch.ones(src.shape[0], dtype=torch.bool, device=src.device)
    if has_pt:
        valid = valid & data[node_pt][key_pt].bool()[src]
    if has_pl:
        valid = valid & data[node_pl][key_pl].bool()[dst]
    return valid


def wrap_map_encoder(
    encoder: nn.Module,
    diffusion: MapDiffusion | Mapping[str, MapDiffusion] | None = None,
    stages: Iterable[str] = ("pt2pl",),
    num_steps: int = 1,
    start: str = "deterministic",
    *,
    data: HeteroData | None = None,
    check: bool = True,
    host_gradient: float = 1.0,
) -> QCNetMapDiffusion:
    """Hook map diffusion into a QCNet map encoder.

    Args:
        encoder: the host's ``QCNetMapEncoder`` instance (needs ``input_dim``, ``pl2pl_radius``,
            ``r_pt2pl_emb``, ``r_pl2pl_emb``; upstream's and mapdiffusion's reference have them).
        diffusion: one :class:`~mapdiffusion.MapDiffusion` for a single stage, a mapping
            stage -> MapDiffusion covering exactly ``stages`` (see :func:`default_diffusion`), or
            None: a fresh ``default_diffusion(stage, encoder=encoder, data=data)`` per stage, its
            codec scales from the host and the data.
        stages: any subset of ``("pt2pl", "pl2pl", "cart")``; empty wraps nothing.
        num_steps: denoising steps per refinement.
        start: ``"deterministic"`` (the online rows themselves at ``t_trunc``) or ``"noised"``.
        data: with ``diffusion=None``, a representative batch to fit the codec scales on
            (:func:`fit_scales`).
        check: at every forward, check that the host's descriptors (and pl2pl edges) match the
            adapter's recomputation, and raise if not.
        host_gradient: in ``[0, 1]``, the share of the host loss's gradient that trains the
            refiners through the refinement (see :class:`QCNetMapDiffusion`).

    Returns:
        The :class:`QCNetMapDiffusion` handle (its parameters are the refiners').

    Raises:
        ValueError: an unknown or repeated stage, a mapping whose keys differ from ``stages``, one
            MapDiffusion for several stages, a refiner whose codec does not fit its stage, or
            ``data`` with a ``diffusion`` given.
        TypeError: ``encoder`` lacks QCNet's attributes or a refiner is not a MapDiffusion.
    """
    stages = tuple(stages) if not isinstance(stages, str) else (stages,)
    unknown = [s for s in stages if s not in STAGES]
    if unknown or len(set(stages)) != len(stages):
        raise ValueError(f"stages must be distinct names from {STAGES}, got {stages}")
    if diffusion is None:
        _check_encoder(encoder)
        diffusion = {s: default_diffusion(s, encoder=encoder, data=data) for s in stages}
    elif data is not None:
        raise ValueError(
            "data fits the scales of the default refiners wrap_map_encoder builds; with diffusion "
            "given, fit them when building it: default_diffusion(stage, encoder=encoder, data=data)"
        )
    if isinstance(diffusion, MapDiffusion):
        if len(stages) != 1:
            raise ValueError(
                f"one MapDiffusion serves one stage, got stages={stages}; pass a dict "
                "stage -> MapDiffusion (each stage has its own codec)"
            )
        diffusion = {stages[0]: diffusion}
    if not isinstance(diffusion, Mapping) or set(diffusion) != set(stages):
        keys = sorted(diffusion) if isinstance(diffusion, Mapping) else type(diffusion).__name__
        raise ValueError(
            f"diffusion must map exactly the stages {stages} to MapDiffusion modules, got {keys}"
        )
    return QCNetMapDiffusion(encoder, diffusion, stages, num_steps, start, check, host_gradient)
