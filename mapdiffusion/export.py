"""Export the deterministic k-step :meth:`~mapdiffusion.MapDiffusion.refine` as a fixed-shape program.

:class:`RefineProgram` is ``refine(online, element_mask, point_mask, element_class=…, num_steps=k,
start="deterministic", sampler="ddim", eta=0.0)`` as a module whose forward takes tensors only
and never branches on their values. ``refine`` itself does not trace: its input checks read tensor
values (NaN, the class range, the step range and the order of the grid). The program works out
the grid and the DDIM coefficients once, when it is built, from the model's own truncation and
schedule, and calls the model's codec, denoiser core, trust head and candidate pick.
:func:`export_refine` traces it with :func:`torch.export.export` for one ``(B, N, P)``;
:func:`export_onnx` and :func:`save_onnx` write ONNX (``pip install 'mapdiffusion[export]'``).

The program takes no condition tokens or context polylines (it refines as ``refine`` does without
them). It has no noised start and no stochastic sampler, since both need a random source.
"""

from __future__ import annotations

import os

import torch
from torch import nn

from mapdiffusion import trust_steps
from mapdiffusion._optional import require
from mapdiffusion._validation import check_mask, check_tensor
from mapdiffusion.denoisers.trust import ONLINE, REFINED, SMOOTHED_REFINED
from mapdiffusion.diffusion import MapDiffusion
from mapdiffusion.schedules import Prediction


class RefineProgram(nn.Module):
    """Deterministic DDIM refinement in ``num_steps`` steps from ``t_trunc``, tensors in and out.

    Gives the same result as ``model.refine(..., num_steps=num_steps, start="deterministic",
    sampler="ddim", eta=0.0)``, which ``tests/test_export.py`` checks, but without that method's
    checks on tensor values, so give it only inputs that ``refine`` accepts. It holds the model
    itself, not a copy.

    Args:
        model: the refiner.
        num_steps: denoising steps ``k ∈ [1, t_trunc]``.

    Shapes:
        online ``(B, N, P, D_in)`` in physical units; element_mask ``(B, N)`` bool; point_mask
        ``(B, N, P)`` bool or None (all valid); element_class ``(B, N)`` int or None → refined
        ``(B, N, P, D_in)``. A model with a trust head also returns spread ``(B, N, P)``, in the
        codec's linear unit (m for Cartesian maps) and 0 at invalid points.

    Raises:
        ValueError: ``num_steps`` outside ``[1, t_trunc]``; a model with a learned smoothing step or
            a fitted scene gate or end stage; in forward, an input of the wrong shape.
        TypeError: a model that is not a MapDiffusion; in forward, a mask that is not bool.
    """

    def __init__(self, model: MapDiffusion, num_steps: int = 1) -> None:
        super().__init__()
        if not isinstance(model, MapDiffusion):
            raise TypeError(f"model must be a MapDiffusion, got {type(model).__name__}")
        if model.smoothing_weight is not None:  # its length buckets branch on the masks' values
            raise ValueError(
                "model has MapDiffusionConfig.smoothing > 0 (a learned smoothing step); the exported "
                "program does not cover it yet: refine such a model with model.refine"
            )
        if model.scene_gate is not None and bool(model.scene_gate.fitted):
            raise ValueError(
                "model has a fitted scene gate (TrustConfig.scene_gate); the exported program does not "
                "cover it yet: refine such a model with model.refine (scene_gate=False is what an export "
                "would compute)"
            )
        if model.end_stage is not None and bool(model.end_stage.fitted):
            raise ValueError(
                "model has a fitted end stage (TrustConfig.end_stage); the exported program does not "
                "cover it yet: refine such a model with model.refine (end_stage=False is what an export "
                "would compute)"
            )
        if model.spread_calibrator is not None and bool(model.spread_calibrator.fitted):
            raise ValueError(
                "model has a fitted spread calibrator (TrustConfig.spread_calibrator); the exported "
                "program does not cover it yet: refine such a model with model.refine"
            )
        self.model = model
        grid = [int(t) for t in model.truncation.inference_timesteps(num_steps)]
        self.num_steps, self.steps = num_steps, grid[:-1]
        # samplers.ddim at η = 0, step t → s, in float64 as the sampler does
        ab = model.schedule.alphas_cumprod
        ab_t, ab_s = ab[grid[:-1]], ab[grid[1:]]
        self.register_buffer("alpha_bar", ab_t, persistent=False)
        self.register_buffer("sigma", ((1 - ab_t) / ab_t).sqrt(), persistent=False)
        self.register_buffer("step_coef", (1 - ab_s).clamp(min=0).sqrt() / ab_s.sqrt(), persistent=False)

    def _x0_hat(self, x_scaled, i, element_mask, point_mask, element_class):
        """``MapDiffusion._x0_hat`` at grid step ``i``; calls the core the way ``Denoiser.forward`` does."""
        model, dtype = self.model, x_scaled.dtype
        ab = self.alpha_bar[i].to(dtype)
        t = torch.full((x_scaled.shape[0],), self.steps[i], dtype=torch.long, device=x_scaled.device)
        x_t = (ab.sqrt() * x_scaled).masked_fill(~point_mask[..., None], 0.0)
        raw = model.denoiser._forward(x_t, t, element_mask, point_mask, None, None, element_class, None)
        raw = raw.masked_fill(~point_mask[..., None], 0.0)
        if model.prediction is Prediction.X0:
            return x_scaled + raw
        if model.prediction is Prediction.EPSILON:
            return x_scaled - self.sigma[i].to(dtype) * raw
        return x_scaled - (1 - ab).sqrt() * raw

    def forward(
        self,
        online: torch.Tensor,
        element_mask: torch.Tensor,
        point_mask: torch.Tensor | None = None,
        element_class: torch.Tensor | None = None,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        model = self.model
        point_mask, element_class = self._check(online, element_mask, point_mask, element_class)
        point_mask = point_mask & element_mask[..., None]
        x = online.masked_fill(~point_mask[..., None], 0.0)
        z = model.codec.encode(x)
        masks = (element_mask, point_mask, element_class)
        hold = choice = spread = first = None
        if model.trust is not None:  # the verdict at the deterministic start (trust_steps.judge)
            first = self._x0_hat(z, 0, *masks)
            logits, log_spread = model.trust(z, first - z, element_mask, point_mask, element_class)
            spread = torch.exp(log_spread).masked_fill(~point_mask, 0.0)
            choice = logits.argmax(-1)  # padded elements have zero logits: ONLINE
            hold = ((choice == REFINED) | (choice == SMOOTHED_REFINED))[..., None, None]
        xs = z
        for i in range(self.num_steps):  # samplers.ddim under MapDiffusion._sample_latent's hold
            if hold is not None:  # the network sees held elements at their start; their own walk is unused
                xs = torch.where(hold, xs, z)
            x0 = first if i == 0 and first is not None else self._x0_hat(xs, i, *masks)
            if i == self.num_steps - 1:  # the last step (to t = 0) returns x̂_0
                xs = x0
            else:
                xs = x0 + self.step_coef[i].to(xs.dtype) * ((xs - x0) / self.sigma[i].to(xs.dtype))
        latent = (
            xs
            if choice is None
            else trust_steps.pick(trust_steps.candidates(model, z, xs, point_mask), choice)
        )
        refined = torch.where(point_mask[..., None], model.codec.apply_refinement(x, z, latent), online)
        if choice is None:
            return refined
        return torch.where((choice != ONLINE)[..., None, None], refined, online), spread

    def _check(self, online, element_mask, point_mask, element_class):
        """Shapes and dtypes only, so the checks cost nothing in an exported program."""
        cfg, d = self.model.config, self.model.codec.input_dim
        check_tensor("online", online, 4, f"(B, N, P, D={d})")
        b, n, p, dim = online.shape
        if dim != d or n < 1 or p < cfg.min_points:
            raise ValueError(
                f"online must have shape (B, N >= 1, P >= {cfg.min_points}, D={d}), got {tuple(online.shape)}"
            )
        check_mask("element_mask", element_mask, (b, n), "(B, N)", online.device)
        if point_mask is None:
            point_mask = torch.ones(b, n, p, dtype=torch.bool, device=online.device)
        check_mask("point_mask", point_mask, (b, n, p), "(B, N, P)", online.device)
        if element_class is not None:
            classes = cfg.denoiser.num_classes
            if classes == 0:
                raise ValueError("element_class was given but the model was built with num_classes=0")
            bad = not isinstance(element_class, torch.Tensor) or element_class.is_floating_point()
            if bad or tuple(element_class.shape) != (b, n):
                got = getattr(element_class, "shape", type(element_class).__name__)
                raise ValueError(
                    f"element_class must be an integer tensor of shape (B, N) = {(b, n)}, got {got}"
                )
            element_class = element_class.clamp(0, classes - 1)  # as Denoiser.forward does
        return point_mask, element_class


def _example_inputs(model: MapDiffusion, b: int, n: int, p: int, point_mask: bool, element_class: bool):
    """Placeholder ``(online, element_mask, point_mask, element_class)``; the values do not matter."""
    for name, value in (("num_elements", n), ("num_points", p), ("batch_size", b)):
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    w = next(model.parameters())
    ones = lambda *shape: torch.ones(*shape, dtype=torch.bool, device=w.device)  # noqa: E731
    online = torch.zeros(b, n, p, model.codec.input_dim, dtype=w.dtype, device=w.device)
    cls = torch.zeros(b, n, dtype=torch.long, device=w.device) if element_class else None
    return online, ones(b, n), ones(b, n, p) if point_mask else None, cls


def export_refine(
    model: MapDiffusion,
    num_elements: int,
    num_points: int,
    num_steps: int = 1,
    batch_size: int = 1,
    point_mask: bool = False,
    element_class: bool | None = None,
) -> torch.export.ExportedProgram:
    """:func:`torch.export.export` of :class:`RefineProgram` for inputs of one fixed shape.

    Args:
        model: the refiner, traced in eval mode (its own mode is restored afterwards).
        num_elements: ``N``.
        num_points: ``P``.
        num_steps: denoising steps ``k ∈ [1, t_trunc]``.
        batch_size: ``B``.
        point_mask: make the point mask an input (else every point of a valid element is valid).
        element_class: make the element classes an input; by default when the model embeds them.

    Returns:
        The program: ``program.module()(online, element_mask, point_mask=…, element_class=…)``,
        the last two only when made inputs.

    Raises:
        ValueError: a size below 1, ``num_steps`` outside ``[1, t_trunc]``, or ``num_points``
            below the model's ``min_points``.
    """
    program = RefineProgram(model, num_steps)
    if element_class is None:
        element_class = model.config.denoiser.num_classes > 0
    online, em, pm, cls = _example_inputs(
        model, batch_size, num_elements, num_points, point_mask, element_class
    )
    program._check(online, em, pm, cls)
    kwargs = {k: v for k, v in (("point_mask", pm), ("element_class", cls)) if v is not None}
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            return torch.export.export(program, (online, em), kwargs=kwargs)
    finally:
        model.train(was_training)


def _require_onnx() -> None:
    for module in ("onnx", "onnxscript"):
        require(module, "export")


def _solve_by_elimination(a: torch.Tensor, b: torch.Tensor, *, left: bool = True) -> torch.Tensor:
    """``torch.linalg.solve`` for ONNX, which has no solve: Gauss–Jordan elimination without
    pivoting, unrolled over the fixed size. Sound for the symmetric positive-definite systems of
    :func:`~mapdiffusion.smoothing.whittaker_smooth`, the only solve in the program."""
    if not left:
        return NotImplemented
    p = a.shape[-1]
    vector = b.dim() == a.dim() - 1
    m = torch.cat([a, b[..., None] if vector else b], dim=-1)
    pivot_row = torch.eye(p, dtype=torch.bool, device=a.device)
    for k in range(p):
        row = m[..., k : k + 1, :] / m[..., k : k + 1, k : k + 1]
        m = torch.where(pivot_row[:, k : k + 1], row, m - m[..., :, k : k + 1] * row)
    return m[..., p] if vector else m[..., p:]


def save_onnx(
    program: torch.export.ExportedProgram, path: str | os.PathLike, opset_version: int | None = None
) -> None:
    """Write a program from :func:`export_refine` to one ONNX file, weights included.

    Inputs keep their names (``online``, ``element_mask`` and, when made inputs, ``point_mask`` and
    ``element_class``). Outputs are ``refined`` and, with a trust head, ``spread``. ONNX has no
    linear solve, so a trust head's smoothing candidates solve their spline systems by unrolled
    elimination (in float64, like ``torch.linalg.solve``; the two agree to rounding).

    Uses ``torch.onnx.export(dynamo=True)``: it converts this same ExportedProgram, where the legacy
    TorchScript exporter (deprecated since torch 2.9) would trace the model a second time.

    Raises:
        ImportError: ``onnx`` or ``onnxscript`` is missing (``pip install 'mapdiffusion[export]'``).
    """
    _require_onnx()
    solve = torch.ops.aten.linalg_solve.default
    if any(node.target is solve for node in program.graph.nodes):
        program = program.run_decompositions({solve: _solve_by_elimination})
    inputs = list(program.graph_signature.user_inputs)
    outputs = ["refined", "spread"][: len(program.graph_signature.user_outputs)]
    torch.onnx.export(
        program,
        f=os.fspath(path),
        input_names=inputs,
        output_names=outputs,
        opset_version=opset_version,
        external_data=False,
        optimize=False,  # the onnxscript rewriter costs seconds here; onnxruntime optimises on load
        dynamo=True,
        verbose=False,
    )


def export_onnx(
    model: MapDiffusion,
    path: str | os.PathLike,
    num_elements: int,
    num_points: int,
    num_steps: int = 1,
    batch_size: int = 1,
    point_mask: bool = False,
    element_class: bool | None = None,
    opset_version: int | None = None,
) -> None:
    """:func:`export_refine`, then :func:`save_onnx` to ``path``; the arguments are theirs.

    Raises:
        ImportError: ``onnx`` or ``onnxscript`` is missing (``pip install 'mapdiffusion[export]'``).
        ValueError: as :func:`export_refine`.
    """
    _require_onnx()  # before the trace, which takes seconds
    program = export_refine(model, num_elements, num_points, num_steps, batch_size, point_mask, element_class)
    save_onnx(program, path, opset_version)
