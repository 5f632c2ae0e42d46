"""Tests of the QCNet adapter: reference equivalence, gradients, the diffusion loss, invariances.

Every map here is a small synthetic road (``mapdiffusion.synthetic``) converted by
``map_to_heterodata``; the online map is the ground truth moved by a per-element offset and
jitter, so the two correspond point for point.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch_geometric.data import Batch

from mapdiffusion.adapters.qcnet import (
    GT_KEYS,
    STAGES,
    QCNetMapDiffusion,
    default_diffusion,
    with_ground_truth,
    wrap_map_encoder,
)
from mapdiffusion.adapters.qcnet_layout import set_layout
from mapdiffusion.adapters.qcnet_relations import pl2pl_relation
from mapdiffusion.codecs import cartesian, polar
from mapdiffusion.config import MapDiffusionConfig
from mapdiffusion.diffusion import MapDiffusion
from mapdiffusion.models.map_heterodata import map_to_heterodata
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
