"""Tests of the QCNet adapter: reference equivalence, gradients, the diffusion loss, invariances.

Every map here is a small synthetic road (``mapdiffusion.synthetic``) converted by
``map_to_heterodata``; the online map is the ground truth moved by a per-element offset and
jitter, so the two correspond point for point.
"""

from __future__ import annotations

import copy
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from mapdiffusion.adapters.qcnet import (
    GT_KEYS,
    STAGES,
    TRAINING_DEFAULTS,
    QCNetMapDiffusion,
    default_diffusion,
    fit_scales,
    with_ground_truth,
    wrap_map_encoder,
)
from mapdiffusion.adapters.qcnet_layout import set_layout
from mapdiffusion.adapters.qcnet_relations import pl2pl_relation
from mapdiffusion.codecs import cartesian, polar
from mapdiffusion.config import MapDiffusionConfig
from mapdiffusion.diffusion import MapDiffusion
from mapdiffusion.models.map_heterodata import map_to_heterodata
from mapdiffusion.models.qcnet_fields import (
    PointSide,
    PointType,
    PolygonIsIntersection,
    PolygonType,
    wrap_angle,
)
from mapdiffusion.models.qcnet_map_encoder import QCNetMapEncoder
from mapdiffusion.synthetic import synthetic_scene

PATHS = [("argoverse_v2", 2), ("argoverse_v2", 3), ("nuscenes", 2)]
STAGE_SETS = [(), ("pt2pl",), ("pl2pl",), ("cart",), STAGES]
SMALL = dict(
    hidden_dim=16,
    num_historical_steps=2,
    pl2pl_radius=12.0,
    num_freq_bands=4,
    num_layers=2,
    num_heads=2,
    head_dim=8,
    dropout=0.0,
)
REFINER = dict(hidden_dim=16, depth=1, num_heads=2)


def make_encoder(dataset="argoverse_v2", input_dim=2, cls=QCNetMapEncoder):
    torch.manual_seed(0)
    return cls(dataset=dataset, input_dim=input_dim, **SMALL).eval()


def make_scene(seed, dim=2, dataset="argoverse_v2", num_elements=None):
    """Ground truth + online map in one HeteroData; ``num_elements`` truncates the road."""
    rng = np.random.default_rng(seed)
    polylines, classes = synthetic_scene(rng, num_points=5)
    if num_elements is not None:
        polylines, classes = polylines[:num_elements], classes[:num_elements]
    if dim == 3:
        polylines = [np.c_[p, 0.05 * p[:, 0] + np.sin(p[:, 1] / 5)] for p in polylines]
    online = [
        p + rng.normal(scale=0.4, size=(1, dim)) + rng.normal(scale=0.05, size=p.shape) for p in polylines
    ]
    n = len(polylines)
    topology = dict(
        dataset=dataset,
        successors=[(i, i + 1) for i in range(0, n - 1, 3)],
        left_neighbors=[(1, 0)] if n > 1 else None,
    )
    data = with_ground_truth(
        map_to_heterodata(online, classes, **topology), map_to_heterodata(polylines, classes, **topology)
    )
    if n == 0 and dim == 3:  # map_to_heterodata cannot tell the dimension of an empty map
        for node in ("map_point", "map_polygon"):
            data[node].position = data[node].gt_position = torch.zeros(0, 3)
            data[node].height = torch.zeros(0)
    return data


def make_batch(dim=2, dataset="argoverse_v2"):
    """Three scenes of different sizes and an empty one, as a torch_geometric Batch."""
    scenes = [
        make_scene(1, dim, dataset),
        make_scene(2, dim, dataset, 0),
        make_scene(3, dim, dataset, 4),
        make_scene(4, dim, dataset),
    ]
    return Batch.from_data_list(scenes), scenes


def refiners(stages, input_dim):
    torch.manual_seed(1)
    return {s: default_diffusion(s, input_dim, **REFINER) for s in stages}


def perturb(module, seed=0, scale=0.05):
    """Move every parameter off its (identity) initialisation."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(torch.randn(p.shape, generator=gen, dtype=p.dtype) * scale)
    return module


def outputs_equal(a, b):
    return all(torch.equal(a[k], b[k]) for k in ("x_pt", "x_pl"))


# ---------------------------------------------------------------------- reference equivalence
@pytest.mark.parametrize("stages", STAGE_SETS, ids=lambda s: "+".join(s) or "none")
@pytest.mark.parametrize(("dataset", "input_dim"), PATHS)
def test_fresh_refiners_leave_the_encoder_bit_identical(dataset, input_dim, stages):
    encoder = make_encoder(dataset, input_dim)
    data, _ = make_batch(input_dim, dataset)
    reference = encoder(data)
    handle = wrap_map_encoder(encoder, refiners(stages, input_dim), stages=stages)
    assert outputs_equal(encoder(data), reference)
    if stages:  # the hooks do act: a trained (here perturbed) refiner changes the outputs
        perturb(handle)
        assert not torch.equal(encoder(data)["x_pl"], reference["x_pl"])
    handle.remove()
    assert outputs_equal(encoder(data), reference)
    handle.remove()  # idempotent


def test_context_manager_removes_every_hook():
    encoder = make_encoder()
    data, _ = make_batch()
    reference = encoder(data)
    with perturb(wrap_map_encoder(encoder, refiners(STAGES, 2), stages=STAGES)) as handle:
        assert isinstance(handle, QCNetMapDiffusion)
        assert not torch.equal(encoder(data)["x_pl"], reference["x_pl"])
    assert outputs_equal(encoder(data), reference)
    for module in encoder.modules():
        assert not module._forward_pre_hooks and not module._forward_hooks


# ---------------------------------------------------------------------- training
@pytest.mark.parametrize(("dataset", "input_dim"), PATHS)
def test_a_host_loss_reaches_every_refiner_through_refine(dataset, input_dim):
    encoder = make_encoder(dataset, input_dim)
    data, _ = make_batch(input_dim, dataset)
    handle = wrap_map_encoder(encoder, refiners(STAGES, input_dim), stages=STAGES)
    out = encoder(data)
    (out["x_pl"].square().sum() + out["x_pt"].square().sum()).backward()
    for stage in STAGES:
        grad = handle.diffusion[stage].denoiser.out.weight.grad
        assert grad is not None and torch.isfinite(grad).all(), stage
        assert grad.abs().sum() > 0, stage


@pytest.mark.parametrize(("dataset", "input_dim"), PATHS)
def test_diffusion_loss_backpropagates_into_every_denoiser(dataset, input_dim):
    encoder = make_encoder(dataset, input_dim)
    data, _ = make_batch(input_dim, dataset)
    handle = wrap_map_encoder(encoder, refiners(STAGES, input_dim), stages=STAGES)
    loss = handle.diffusion_loss(data, generator=torch.Generator().manual_seed(0))
    assert loss.dim() == 0 and torch.isfinite(loss) and loss > 0
    again = handle.diffusion_loss(data, generator=torch.Generator().manual_seed(0))
    assert torch.equal(loss, again)
    loss.backward()
    for stage in STAGES:
        grad = handle.diffusion[stage].denoiser.out.weight.grad
        assert grad is not None and grad.abs().sum() > 0, stage
    for p in encoder.parameters():  # the loss needs no encoder forward
        assert p.grad is None


def test_diffusion_loss_regresses_the_ground_truth():
    """With the ground truth as the online map the loss is that of a perfect map: lower."""
    encoder = make_encoder()
    data, _ = make_batch()
    handle = wrap_map_encoder(encoder, refiners(STAGES, 2), stages=STAGES)
    clean = copy.copy(data)
    for node in ("map_point", "map_polygon"):
        clean[node].position, clean[node].orientation = data[node].gt_position, data[node].gt_orientation
    for stage in STAGES:
        one = QCNetMapDiffusion(encoder, {stage: handle.diffusion[stage]}, (stage,))
        noisy = one.diffusion_loss(data, torch.Generator().manual_seed(0))
        ideal = one.diffusion_loss(clean, torch.Generator().manual_seed(0))
        one.remove()
        assert ideal < noisy, stage
    handle.remove()


def test_the_tangent_term_reaches_the_point_stages_only():
    """``tangent_weight`` adds the segment error of the rows with ordered points (pt2pl, cart);
    pl2pl's rows hold one vector each, so its loss is unchanged; a negative weight is refused."""
    encoder = make_encoder()
    data, _ = make_batch()
    handle = perturb(wrap_map_encoder(encoder, refiners(STAGES, 2), stages=STAGES))
    for stage in STAGES:
        one = QCNetMapDiffusion(encoder, {stage: handle.diffusion[stage]}, (stage,))
        plain, tangent = (
            one.diffusion_loss(data, torch.Generator().manual_seed(0), tangent_weight=w) for w in (0.0, 1.0)
        )
        one.remove()
        if stage == "pl2pl":
            assert torch.equal(plain, tangent)
        else:
            assert tangent > plain, stage
    with pytest.raises(ValueError, match="tangent_weight"):
        handle.diffusion_loss(data, tangent_weight=-1.0)
    handle.remove()


def test_the_deterministic_fraction_trains_at_the_start_refinement_begins_from():
    """At fraction 1 every stage trains at ``t_trunc`` without noise, so the loss does not depend
    on the generator; at 0 it does; by default each stage trains as :data:`TRAINING_DEFAULTS`
    says; a fraction outside [0, 1] is refused by name."""
    encoder = make_encoder()
    data, _ = make_batch()
    handle = perturb(wrap_map_encoder(encoder, refiners(STAGES, 2), stages=STAGES))
    for stage in STAGES:
        one = QCNetMapDiffusion(encoder, {stage: handle.diffusion[stage]}, (stage,))

        def loss(seed: int, one=one, **kw) -> torch.Tensor:
            return one.diffusion_loss(data, torch.Generator().manual_seed(seed), **kw)

        assert torch.equal(loss(0, deterministic_fraction=1.0), loss(1, deterministic_fraction=1.0)), stage
        assert not torch.equal(loss(0, deterministic_fraction=0.0), loss(1, deterministic_fraction=0.0)), (
            stage
        )
        assert torch.equal(loss(3), loss(3, **TRAINING_DEFAULTS[stage])), stage
        one.remove()
    assert TRAINING_DEFAULTS["cart"] != TRAINING_DEFAULTS["pt2pl"]  # so the check above tells them apart
    with pytest.raises(ValueError, match="deterministic_fraction"):
        handle.diffusion_loss(data, deterministic_fraction=1.5)
    handle.remove()


def test_host_gradient_scales_only_the_refiners_share():
    data = make_scene(1)
    data["map_point"].position = data["map_point"].position.clone().requires_grad_(True)
    grads = {}
    for share in (1.0, 0.0):
        encoder = make_encoder()
        handle = perturb(wrap_map_encoder(encoder, refiners(STAGES, 2), stages=STAGES, host_gradient=share))
        out = encoder(data)["x_pl"]
        out.square().sum().backward()
        grads[share] = [handle.diffusion[s].denoiser.out.weight.grad.abs().sum() for s in STAGES]
        assert data["map_point"].position.grad.abs().sum() > 0  # the host's gradient still flows on
        data["map_point"].position.grad = None
        if share == 1.0:
            reference = out.detach()
        else:
            torch.testing.assert_close(out.detach(), reference)  # same values
            handle.zero_grad()
            handle.diffusion_loss(data).backward()
            assert all(handle.diffusion[s].denoiser.out.weight.grad.abs().sum() > 0 for s in STAGES)
    assert all(g > 0 for g in grads[1.0]) and all(g == 0 for g in grads[0.0])


@pytest.mark.parametrize(
    ("stage", "key"),
    [
        ("pt2pl", ("map_point", "gt_orientation")),
        ("pl2pl", ("map_polygon", "gt_position")),
        ("cart", ("map_point", "gt_position")),
    ],
)
def test_missing_ground_truth_raises_a_key_error_naming_it(stage, key):
    encoder = make_encoder()
    data = make_scene(1)
    del data[key[0]][key[1]]
    handle = wrap_map_encoder(encoder, refiners([stage], 2), stages=[stage])
    with pytest.raises(KeyError, match=rf"data\['{key[0]}'\]\['{key[1]}'\] is missing"):
        handle.diffusion_loss(data)
    encoder(data)  # inference needs no ground truth


def test_ground_truth_with_the_wrong_shape_is_refused():
    data = make_scene(1)
    data["map_polygon"].gt_orientation = data["map_polygon"].gt_orientation[:-1]
    handle = wrap_map_encoder(make_encoder(), refiners(["pl2pl"], 2), stages=["pl2pl"])
    with pytest.raises(ValueError, match=r"gt_orientation'\] must have shape \(\d+,\)"):
        handle.diffusion_loss(data)


# ---------------------------------------------------------------------- the stages' contracts
def test_cart_never_modifies_the_callers_map():
    encoder = make_encoder()
    data, _ = make_batch()
    before = {
        (n, k): (v, v.clone())
        for n in ("map_point", "map_polygon")
        for k, v in data[n].items()
        if torch.is_tensor(v)
    }
    reference = encoder(data)
    handle = perturb(wrap_map_encoder(encoder, refiners(["cart"], 2), stages=["cart"]))
    assert not torch.equal(encoder(data)["x_pl"], reference["x_pl"])  # positions were refined
    rows = handle.stage_rows(data, "cart")
    assert not torch.equal(rows.refined, rows.online)
    handle.diffusion_loss(data).backward()
    for (node, key), (tensor, copy_) in before.items():
        assert data[node][key] is tensor and torch.equal(tensor, copy_), (node, key)


def test_pl2pl_refinement_is_permutation_equivariant_over_incoming_edges():
    encoder = make_encoder()
    data, _ = make_batch()
    handle = perturb(wrap_map_encoder(encoder, refiners(["pl2pl"], 2), stages=["pl2pl"]))
    relation = pl2pl_relation(data, 2, encoder.pl2pl_radius, 300)
    rows, target = relation.rows, relation.edge_index[1]
    # the adapter's sets are the edges into one target polygon (row 1 of the edge index)
    layout = relation.layout
    grouped = layout.gather(target[:, None].double())[..., 0, 0]
    first = grouped[:, :1].expand_as(grouped)
    assert torch.equal(grouped[layout.element_mask], first[layout.element_mask])
    assert layout.shape[0] == target.unique().numel()
    with torch.no_grad():
        refined = handle.refine_rows("pl2pl", rows, set_layout(target))
        assert not torch.allclose(refined, rows)
        for seed in range(3):
            perm = torch.randperm(len(rows), generator=torch.Generator().manual_seed(seed))
            permuted = handle.refine_rows("pl2pl", rows[perm], set_layout(target[perm]))
            torch.testing.assert_close(permuted, refined[perm], atol=1e-5, rtol=1e-5)


def test_pt2pl_rows_follow_the_point_order_whatever_the_edge_order():
    encoder = make_encoder()
    data = make_scene(1)
    handle = perturb(wrap_map_encoder(encoder, refiners(["pt2pl"], 2), stages=["pt2pl"]))
    shuffled = copy.copy(data)
    perm = torch.randperm(data["map_point"].num_nodes, generator=torch.Generator().manual_seed(0))
    shuffled["map_point", "to", "map_polygon"].edge_index = data["map_point", "to", "map_polygon"].edge_index[
        :, perm
    ]
    with torch.no_grad():
        plain, mixed = handle.stage_rows(data, "pt2pl"), handle.stage_rows(shuffled, "pt2pl")
    assert torch.equal(mixed.online, plain.online[perm])
    torch.testing.assert_close(mixed.refined, plain.refined[perm])


@pytest.mark.parametrize(("dataset", "input_dim"), PATHS)
def test_batched_scenes_are_refined_independently(dataset, input_dim):
    encoder = make_encoder(dataset, input_dim)
    data, scenes = make_batch(input_dim, dataset)
    perturb(wrap_map_encoder(encoder, refiners(STAGES, input_dim), stages=STAGES))
    with torch.no_grad():
        batched = encoder(data)["x_pl"]
        ptr = np.cumsum([0] + [s["map_polygon"].num_nodes for s in scenes])
        for k, scene in enumerate(scenes):
            torch.testing.assert_close(
                batched[ptr[k] : ptr[k + 1]], encoder(scene)["x_pl"], atol=1e-5, rtol=1e-4
            )


@pytest.mark.parametrize(("dataset", "input_dim"), PATHS)
@pytest.mark.parametrize("num_elements", [0, 1])
def test_empty_and_one_element_maps(dataset, input_dim, num_elements):
    encoder = make_encoder(dataset, input_dim)
    data = make_scene(5, input_dim, dataset, num_elements)
    reference = encoder(data)
    handle = wrap_map_encoder(encoder, refiners(STAGES, input_dim), stages=STAGES)
    assert outputs_equal(encoder(data), reference)
    loss = handle.diffusion_loss(data)
    assert torch.isfinite(loss) and (loss > 0) == (num_elements > 0)
    loss.backward()
    perturb(handle)
    assert torch.isfinite(encoder(data)["x_pl"]).all()


# ---------------------------------------------------------------------- a host that differs
class DroppedEdgeEncoder(QCNetMapEncoder):
    """A host that builds its pl2pl edges another way (drops the last one)."""

    def pl2pl_edges(self, data, pos_pl):
        edge_index, edge_type = super().pl2pl_edges(data, pos_pl)
        return edge_index[:, :-1], edge_type[:-1]


def test_a_host_with_other_pl2pl_edges_is_refused():
    encoder = make_encoder(cls=DroppedEdgeEncoder)
    wrap_map_encoder(encoder, refiners(["pl2pl"], 2), stages=["pl2pl"])
    with pytest.raises(RuntimeError, match="pl2pl relation differs from the adapter's recomputation"):
        encoder(make_scene(1))


def test_a_host_with_other_pt2pl_descriptors_is_refused():
    encoder = make_encoder()
    encoder.r_pt2pl_emb.register_forward_pre_hook(
        lambda m, a, kw: (a, {**kw, "continuous_inputs": kw["continuous_inputs"] * 2}), with_kwargs=True
    )
    wrap_map_encoder(encoder, refiners(["pt2pl"], 2), stages=["pt2pl"])
    with pytest.raises(RuntimeError, match="pt2pl relation differs"):
        encoder(make_scene(1))


def test_hooked_embeddings_called_outside_the_encoder_are_refused():
    encoder = make_encoder()
    wrap_map_encoder(encoder, refiners(["pt2pl"], 2), stages=["pt2pl"])
    with pytest.raises(RuntimeError, match="outside the wrapped encoder's forward"):
        encoder.r_pt2pl_emb(continuous_inputs=torch.zeros(2, 3))


# ---------------------------------------------------------------------- arguments
def test_handle_parameters_are_the_refiners_only():
    encoder = make_encoder()
    models = refiners(STAGES, 2)
    handle = wrap_map_encoder(encoder, models, stages=STAGES)
    ours = {id(p) for p in handle.parameters()}
    assert ours == {id(p) for m in models.values() for p in m.parameters()}
    assert not ours & {id(p) for p in encoder.parameters()}


def test_bad_arguments_are_refused_with_clear_errors():
    encoder = make_encoder()
    pt2pl = default_diffusion("pt2pl", 2)
    with pytest.raises(ValueError, match="stages must be distinct names"):
        wrap_map_encoder(encoder, pt2pl, stages=["pt2pl", "bogus"])
    with pytest.raises(ValueError, match="one MapDiffusion serves one stage"):
        wrap_map_encoder(encoder, pt2pl, stages=["pt2pl", "pl2pl"])
    with pytest.raises(ValueError, match="must map exactly the stages"):
        wrap_map_encoder(encoder, {"pt2pl": pt2pl}, stages=["pt2pl", "pl2pl"])
    with pytest.raises(ValueError, match="needs a polar codec over input_dim \\+ 1 = 4"):
        wrap_map_encoder(make_encoder(input_dim=3), pt2pl, stages=["pt2pl"])
    with pytest.raises(ValueError, match="needs a polar codec"):
        wrap_map_encoder(encoder, MapDiffusion(MapDiffusionConfig(codec=cartesian((30.0, 15.0, 5.0)))))
    with pytest.raises(ValueError, match="min_points=1"):
        wrap_map_encoder(encoder, MapDiffusion(MapDiffusionConfig(codec=polar())), stages=["pl2pl"])
    with pytest.raises(ValueError, match=r"diffusion\['cart'\] needs a codec over \[x, y\]"):
        wrap_map_encoder(encoder, MapDiffusion(MapDiffusionConfig(codec=polar())), stages=["cart"])
    with pytest.raises(TypeError, match="must be a MapDiffusion"):
        wrap_map_encoder(encoder, {"pt2pl": torch.nn.Linear(2, 2)})
    with pytest.raises(TypeError, match="QCNetMapEncoder-like"):
        wrap_map_encoder(torch.nn.Linear(2, 2), pt2pl)
    with pytest.raises(ValueError, match=r"host_gradient must lie in \[0, 1\]"):
        wrap_map_encoder(encoder, pt2pl, host_gradient=2.0)
    with pytest.raises(ValueError, match="start must be"):
        wrap_map_encoder(encoder, pt2pl, start="random")
    with pytest.raises(ValueError, match="use core='transformer'"):
        default_diffusion("pl2pl", 2, core="unet1d")
    assert not encoder.r_pt2pl_emb._forward_pre_hooks  # failed wraps leave no hook behind


def test_descriptor_channels_reach_the_polar_codec_in_its_order():
    """QCNet's 3-D rows are [dist, angle, d_z, Δheading]; polar wants d_z behind the angles."""
    handle = wrap_map_encoder(make_encoder(input_dim=3), refiners(["pt2pl"], 3), stages=["pt2pl"])
    rows = torch.tensor([[4.0, 0.3, 1.5, 1.0]])
    latent = handle.diffusion["pt2pl"].codec.encode(handle._codec_order("pt2pl", rows))
    # latent: [dist / 20, d_z / 2, sin angle, sin Δheading, cos angle, cos Δheading]
    expected = torch.tensor([[0.2, 0.75, np.sin(0.3), np.sin(1.0), np.cos(0.3), np.cos(1.0)]])
    torch.testing.assert_close(latent, expected.float())
    assert torch.equal(handle._codec_order("pt2pl", handle._codec_order("pt2pl", rows)), rows)


def test_with_ground_truth_needs_a_one_to_one_map():
    gt = make_scene(1)
    shorter = make_scene(1, num_elements=3)
    with pytest.raises(ValueError, match="same map_point count"):
        with_ground_truth(shorter, gt)
    data = with_ground_truth(gt, gt)
    for node, key in GT_KEYS:
        assert torch.equal(data[node][key], gt[node][key.removeprefix("gt_")])


def test_a_codec_scale_that_puts_most_rows_far_outside_warns_once_naming_stage_and_scale():
    import warnings

    data, _ = make_batch()
    tiny = default_diffusion("cart", 2, position_scale=(1.0, 1.0), **REFINER)
    handle = wrap_map_encoder(make_encoder(), {"cart": tiny}, stages=["cart"])
    with pytest.warns(
        UserWarning, match=r"cart: \d+% of the rows lie more than 2x outside .*position_scale="
    ):
        handle.encoder(data)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        handle.encoder(data)  # once per stage and handle
    handle.remove()
    fits = default_diffusion("cart", 2, position_scale=(100.0, 100.0), **REFINER)
    handle = wrap_map_encoder(make_encoder(), {"cart": fits}, stages=["cart"])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        handle.encoder(data)
    handle.remove()


def test_scale_advice_suggests_the_90th_percentile():
    from mapdiffusion.adapters.qcnet_stages import scale_advice, stage_codec

    rows = torch.zeros(1, 1, 10, 3)
    rows[0, 0, :, 0] = torch.arange(1.0, 11.0) * 100  # x: 100 .. 1000 m
    rows[0, 0, :, 1] = 5.0
    valid = torch.ones(1, 1, 10, dtype=torch.bool)
    advice = scale_advice("cart", stage_codec("cart", 2), rows, valid)
    assert "(910.0, 5.0)" in advice and "(30.0, 15.0)" in advice
    assert scale_advice("cart", stage_codec("cart", 2, position_scale=(1000.0, 10.0)), rows, valid) is None


# ---------------------------------------------------------------------- cart: one consistent map
class MovingRefiner(MapDiffusion):
    """A stand-in for a trained cart refiner: ``move`` rewrites polygon ``polygon``'s rows of scene 0."""

    def __init__(self, config, polygon, move):
        super().__init__(config)
        self.polygon, self.move = polygon, move

    def refine(self, online, element_mask=None, point_mask=None, **kw):
        out = online.clone()
        valid = point_mask[0, self.polygon]
        out[0, self.polygon, valid] = self.move(online[0, self.polygon, valid])
        return SimpleNamespace(refined=out)


def rigid(angle, shift):
    """Rotate rows ``[x, y, (z,) (orientation)]`` by ``angle`` (rad) about their first point, then shift."""

    def move(rows):
        c, s = math.cos(angle), math.sin(angle)
        rotation = torch.tensor([[c, -s], [s, c]], dtype=rows.dtype)
        out = rows.clone()
        pivot = rows[:1, :2]
        out[:, :2] = (rows[:, :2] - pivot) @ rotation.T + pivot + torch.tensor(shift[:2], dtype=rows.dtype)
        dim = len(shift)
        if dim == 3:
            out[:, 2] = rows[:, 2] + shift[2]
        if rows.size(1) > dim:
            out[:, dim] = rows[:, dim] + angle
        return out

    return move


def encoder_inputs(encoder, data):
    """What the encoder reads: the map it is called with and its embeddings' continuous inputs."""
    seen = {}
    hooks = [
        encoder.register_forward_pre_hook(lambda m, a, kw: seen.__setitem__("data", a[0]), with_kwargs=True)
    ]
    for name in ("x_pt_emb", "x_pl_emb", "r_pt2pl_emb", "r_pl2pl_emb"):
        hooks.append(
            getattr(encoder, name).register_forward_pre_hook(
                lambda m, a, kw, name=name: seen.__setitem__(name, kw["continuous_inputs"]), with_kwargs=True
            )
        )
    with torch.no_grad():
        encoder(data)
    for hook in hooks:
        hook.remove()
    return seen


def assert_same_map(got, expected):
    """The two maps and the encoder's inputs agree (angles up to 2 pi)."""
    for name in ("x_pt_emb", "x_pl_emb"):
        if expected[name] is None:
            assert got[name] is None
        else:
            torch.testing.assert_close(got[name], expected[name], atol=1e-5, rtol=1e-5)
    for name in ("r_pt2pl_emb", "r_pl2pl_emb"):
        a, b = got[name], expected[name]
        assert a.shape == b.shape, name
        angles = [1, a.size(1) - 1]
        linear = [c for c in range(a.size(1)) if c not in angles]
        torch.testing.assert_close(a[:, linear], b[:, linear], atol=1e-5, rtol=1e-5)
        assert wrap_angle(a[:, angles] - b[:, angles]).abs().max() < 1e-5, name
    for node in ("map_point", "map_polygon"):
        a, b = got["data"][node], expected["data"][node]
        torch.testing.assert_close(a.position, b.position, atol=1e-5, rtol=1e-5)
        assert wrap_angle(a.orientation - b.orientation).abs().max() < 1e-5, node
        for key in ("magnitude", "height"):
            if key in b:
                torch.testing.assert_close(a[key], b[key], atol=1e-5, rtol=1e-5)


def road(seed, dim):
    rng = np.random.default_rng(seed)
    polylines, classes = synthetic_scene(rng, num_points=5)
    if dim == 3:
        polylines = [np.c_[p, 0.05 * p[:, 0] + np.sin(p[:, 1] / 5)] for p in polylines]
    n = len(polylines)
    topology = dict(successors=[(i, i + 1) for i in range(0, n - 1, 3)], left_neighbors=[(1, 0)])
    return polylines, classes, topology


@pytest.mark.parametrize("orientation", [True, False], ids=["orientation", "positions-only"])
@pytest.mark.parametrize("input_dim", [2, 3])
def test_cart_moves_a_polygon_rigidly_and_the_encoder_sees_qcnets_fields_of_the_moved_map(
    input_dim, orientation
):
    """A polygon's rigid offset reaches every field QCNet derives from its points, and so the
    encoder's inputs: magnitudes (and heights), polygon poses, pt2pl, pl2pl and the radius graph."""
    polylines, classes, topology = road(1, input_dim)
    polygon, angle, shift = 2, 0.3, (1.5, -0.7, 0.2)[:input_dim]
    moved = [p.copy() for p in polylines]
    moved[polygon] = rigid(angle, shift)(torch.tensor(moved[polygon])).numpy()
    online = map_to_heterodata(polylines, classes, **topology)
    expected_map = map_to_heterodata(moved, classes, **topology)

    encoder = make_encoder(input_dim=input_dim)
    config = default_diffusion("cart", input_dim, orientation=orientation, **REFINER).config
    handle = wrap_map_encoder(encoder, MovingRefiner(config, polygon, rigid(angle, shift)), stages=["cart"])
    got = encoder_inputs(encoder, online)
    handle.remove()
    expected = encoder_inputs(encoder, expected_map)
    assert_same_map(got, expected)
    # the polygon did move, and its pose with it (cart used to leave the pose where it was)
    shifted = got["data"]["map_polygon"].position[polygon] - online["map_polygon"].position[polygon]
    torch.testing.assert_close(shifted, torch.tensor(shift, dtype=torch.float32))
    turned = got["data"]["map_polygon"].orientation - online["map_polygon"].orientation
    torch.testing.assert_close(turned[polygon], torch.tensor(angle))
    assert torch.equal(turned[:polygon], torch.zeros(polygon))


def upstream_lanes(lanes, dim):
    """A map graph built by hand as upstream's ``get_map_features`` builds lanes.

    ``lanes`` holds ``(left, right, center)`` vertex arrays per lane; its points are the segment
    starts of the left boundary, the right boundary and the centerline, in that order, and the
    polygon's pose is the centerline's first vertex and segment.
    """
    data = {k: [] for k in ("position", "orientation", "magnitude", "height", "side", "polygon")}
    poses = {k: [] for k in ("position", "orientation", "height")}
    for n, lines in enumerate(lanes):
        for side, line in zip((PointSide.LEFT, PointSide.RIGHT, PointSide.CENTER), lines):
            v = line[1:] - line[:-1]
            data["position"].append(line[:-1])
            data["orientation"].append(np.arctan2(v[:, 1], v[:, 0]))
            data["magnitude"].append(np.hypot(v[:, 0], v[:, 1]))
            data["height"].append(v[:, 2] if dim == 3 else np.zeros(len(v)))
            data["side"].append(np.full(len(v), int(side)))
            data["polygon"].append(np.full(len(v), n))
        center = lines[2]
        poses["position"].append(center[0])
        poses["orientation"].append(math.atan2(*(center[1] - center[0])[1::-1]))
        poses["height"].append(center[1, -1] - center[0, -1])
    cat = {k: torch.tensor(np.concatenate(v)) for k, v in data.items()}
    graph = map_to_heterodata([np.zeros((2, dim))] * len(lanes), ["centerline"] * len(lanes))
    pt, pl = graph["map_point"], graph["map_polygon"]
    pt.num_nodes = len(cat["side"])
    for key in ("position", "orientation", "magnitude") + (("height",) if dim == 3 else ()):
        pt[key] = cat[key].float()
    pt.type = torch.full((pt.num_nodes,), int(PointType.SOLID_WHITE), dtype=torch.uint8)
    pt.side = cat["side"].to(torch.uint8)
    pl.position = torch.tensor(np.array(poses["position"])).float()
    pl.orientation = torch.tensor(poses["orientation"]).float()
    if dim == 3:
        pl.height = torch.tensor(poses["height"]).float()
    pl.type = torch.full((len(lanes),), int(PolygonType.VEHICLE), dtype=torch.uint8)
    pl.is_intersection = torch.full((len(lanes),), int(PolygonIsIntersection.FALSE), dtype=torch.uint8)
    graph["map_point", "to", "map_polygon"].edge_index = torch.stack(
        [torch.arange(pt.num_nodes), cat["polygon"]]
    )
    return graph


@pytest.mark.parametrize("input_dim", [2, 3])
def test_cart_recomputes_an_upstream_lane_by_qcnets_definitions(input_dim):
    """Left boundary, right boundary and centerline are separate sub-polylines of one polygon:
    moving their points (the anchor too) gives the fields upstream would build from the moved lane."""
    rng = np.random.default_rng(0)

    def line(k, y):
        x = np.linspace(0.0, 12.0, k)
        return np.c_[x, y + 0.3 * np.sin(x / 3), 0.1 * x][:, :input_dim] + rng.normal(
            scale=0.05, size=(k, input_dim)
        )

    lanes = [(line(4, 1.75), line(3, -1.75), line(5, 0.0)), (line(4, 5.25), line(4, 1.75), line(5, 3.5))]
    # lane 0's points: left 0-2, right 3-4, centre 5-8 (the anchor is 5)
    offset = torch.zeros(9, input_dim)
    offset[0] = torch.tensor([0.3, -0.4, 0.2][:input_dim])  # the left boundary's first point
    offset[5] = torch.tensor([-0.5, 0.6, 0.3][:input_dim])  # the anchor
    offset[6] = torch.tensor([0.2, 0.5, -0.1][:input_dim])  # the next centre point
    moved = [tuple(v.copy() for v in lane) for lane in lanes]
    moved[0][0][0] += offset[0].numpy()
    moved[0][2][:2] += offset[5:7].numpy()

    encoder = make_encoder(input_dim=input_dim)
    config = default_diffusion("cart", input_dim, orientation=False, **REFINER).config
    refiner = MovingRefiner(config, 0, lambda rows: rows + offset.to(rows.dtype))
    handle = wrap_map_encoder(encoder, refiner, stages=["cart"])
    got = encoder_inputs(encoder, upstream_lanes(lanes, input_dim))
    handle.remove()
    assert_same_map(got, encoder_inputs(encoder, upstream_lanes(moved, input_dim)))


@pytest.mark.parametrize("orientation", [True, False])
def test_cart_with_an_unchanged_row_leaves_every_derived_field_bit_for_bit(orientation):
    encoder = make_encoder(input_dim=3)
    data, _ = make_batch(3)
    config = default_diffusion("cart", 3, orientation=orientation, **REFINER).config
    handle = wrap_map_encoder(encoder, MovingRefiner(config, 0, lambda rows: rows), stages=["cart"])
    got = encoder_inputs(encoder, data)["data"]
    handle.remove()
    for node in ("map_point", "map_polygon"):
        for key in ("position", "orientation", "magnitude", "height"):
            if key in data[node]:
                assert torch.equal(got[node][key], data[node][key]), (node, key)


def test_the_host_loss_reaches_the_cart_refiner_through_the_derived_fields_alone():
    """Magnitudes and polygon poses carry the refinement's gradient, not only point positions."""
    encoder = make_encoder()
    data = make_scene(1)
    handle = wrap_map_encoder(encoder, refiners(["cart"], 2), stages=["cart"])
    seen = {}
    encoder.x_pt_emb.register_forward_pre_hook(
        lambda m, a, kw: seen.__setitem__("x_pt", kw["continuous_inputs"]), with_kwargs=True
    )
    encoder.register_forward_pre_hook(lambda m, a, kw: seen.__setitem__("data", a[0]), with_kwargs=True)
    encoder(data)
    for value in (
        seen["x_pt"],
        seen["data"]["map_polygon"].position,
        seen["data"]["map_polygon"].orientation,
    ):
        handle.zero_grad()
        value.sum().backward(retain_graph=True)
        grad = handle.diffusion["cart"].denoiser.out.weight.grad
        assert grad is not None and torch.isfinite(grad).all() and grad.abs().sum() > 0


# ---------------------------------------------------------------------- codec scales from the host, the data
def test_default_scales_come_from_the_host_then_the_data_then_the_keyword():
    encoder = make_encoder(input_dim=3)
    assert default_diffusion("pl2pl", encoder=encoder).codec.scale == (encoder.pl2pl_radius, 2.0)
    assert default_diffusion("pt2pl", encoder=encoder).codec.scale == (20.0, 2.0)  # QCNet has no pt2pl radius
    encoder.pt2pl_radius = 8.0  # a host that has one
    assert default_diffusion("pt2pl", encoder=encoder).codec.scale == (8.0, 2.0)
    data, _ = make_batch(3)
    fitted = fit_scales(data, encoder)
    for stage in STAGES:
        model = default_diffusion(stage, encoder=encoder, data=data, **REFINER)
        assert model.codec.scale == tuple(np.ravel(list(fitted[stage].values())).tolist()), stage
    assert default_diffusion("pl2pl", encoder=encoder, data=data, distance_scale=7.0).codec.scale[0] == 7.0
    assert default_diffusion("cart", 3).codec.scale == (30.0, 15.0, 2.0)  # no host, no data: the fallback


def test_fit_scales_is_the_90th_percentile_of_each_linear_channel():
    # one polyline along x, points at 0, 1, ..., 10 m (mean 5): |x - 5| = 5, 4, ..., 0, ..., 5
    line = np.c_[np.arange(12.0), np.zeros(12)]
    data = map_to_heterodata([line], ["divider"])
    encoder = make_encoder()
    scales = fit_scales(data, encoder)
    dx = np.abs(np.arange(11.0) - 5.0)
    assert scales["cart"] == {"position_scale": (float(f"{np.quantile(dx, 0.9):.2g}"), 0.001)}
    assert scales["pt2pl"] == {"distance_scale": float(f"{np.quantile(np.arange(11.0), 0.9):.2g}")}
    assert scales["pl2pl"] == {}  # a single polygon has no pl2pl edge
    # 3-D: d_z of the points to their anchor, z about the scene's mean
    data = map_to_heterodata([np.c_[line, 0.5 * np.arange(12.0)]], ["divider"])
    scales = fit_scales(data, make_encoder(input_dim=3), ["pt2pl", "cart"])
    dz = float(f"{np.quantile(0.5 * np.arange(11.0), 0.9):.2g}")
    assert scales["pt2pl"]["height_scale"] == dz
    assert scales["cart"]["position_scale"][2] == float(f"{np.quantile(0.5 * dx, 0.9):.2g}")


def test_fitted_scales_put_the_rows_inside_the_codec_and_do_not_warn():
    import warnings

    encoder = make_encoder()
    data, _ = make_batch()
    fitted = fit_scales(data, encoder)
    for stage in STAGES:
        handle = wrap_map_encoder(encoder, stages=[stage], data=data)
        rows = handle._codec_order(stage, handle._relation(stage, data, gt=False).rows)
        lin = list(handle.diffusion[stage].codec.linear_dims)
        inside = (rows[:, lin].abs() <= torch.tensor(handle.diffusion[stage].codec.scale)).float().mean(0)
        assert ((inside > 0.8) & (inside < 0.97)).all(), (stage, inside, fitted[stage])
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            encoder(data)
        handle.remove()


def test_wrap_map_encoder_builds_fresh_refiners_from_the_host_and_the_data():
    encoder = make_encoder()
    data, _ = make_batch()
    reference = encoder(data)
    handle = wrap_map_encoder(encoder, stages=STAGES, data=data)
    assert outputs_equal(encoder(data), reference)  # fresh: the encoder is unchanged
    fitted = fit_scales(data, encoder)
    assert handle.diffusion["pl2pl"].codec.scale == (fitted["pl2pl"]["distance_scale"],)
    assert handle.diffusion["cart"].codec.scale == fitted["cart"]["position_scale"]
    handle.remove()
    handle = wrap_map_encoder(encoder, stages=["pl2pl"])  # no data: the host's radius
    assert handle.diffusion["pl2pl"].codec.scale == (encoder.pl2pl_radius,)
    handle.remove()


def test_scale_arguments_are_checked():
    encoder = make_encoder()
    data = make_scene(1)
    with pytest.raises(ValueError, match="pass encoder="):
        default_diffusion("cart", 2, data=data)
    with pytest.raises(ValueError, match="differs from the encoder's input_dim=2"):
        default_diffusion("cart", 3, encoder=encoder)
    with pytest.raises(ValueError, match="needs input_dim or encoder="):
        default_diffusion("cart")
    with pytest.raises(ValueError, match="data fits the scales of the default refiners"):
        wrap_map_encoder(encoder, refiners(["pt2pl"], 2), stages=["pt2pl"], data=data)
    with pytest.raises(ValueError, match=r"quantile must lie in \(0, 1\]"):
        fit_scales(data, encoder, quantile=0.0)
    with pytest.raises(ValueError, match="stages must be names from"):
        fit_scales(data, encoder, ["bogus"])
    with pytest.raises(TypeError, match="QCNetMapEncoder-like"):
        wrap_map_encoder(torch.nn.Linear(2, 2), stages=["pt2pl"])
