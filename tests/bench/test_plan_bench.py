"""The planning benchmark: its baselines, the drawn inputs, joint training and an end-to-end run."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from mapdiffusion.bench import plan_bench as plb
from mapdiffusion.data.planning import PlanningConfig, concatenate_planning, scene_planning_samples
from mapdiffusion.data.sampling import PoseSampler
from mapdiffusion.data.schema import AgentType, ElementClass, MapData, Scene, Tracks

TINY = plb.PlanBenchConfig(seeds=(0,), steps=2, batch_size=4, hidden_dim=8, bev_channels=4, num_anchors=3)


def _scene(speed=5.0, name="toy"):
    """An ego at ``speed`` along x on a centreline, a divider and a crossing ahead, a parked car."""
    t = np.arange(70) * 0.1
    ego = np.stack([speed * t, np.zeros_like(t)], -1)
    parked = np.broadcast_to([10.0, 4.0], (70, 2))
    tracks = Tracks(
        timestamps=t,
        position=np.stack([ego, parked]),
        heading=np.zeros((2, 70)),
        velocity=np.stack([np.broadcast_to([speed, 0.0], (70, 2)), np.zeros((70, 2))]),
        valid=np.ones((2, 70), bool),
        type=[AgentType.VEHICLE, AgentType.VEHICLE],
        size=np.array([[4.5, 2.0], [4.5, 2.0]]),
        track_ids=["ego", "parked"],
        frame="f",
        ego=0,
    )
    lane = np.array([[-50.0, 0.0], [200.0, 0.0]])
    crossing = np.array([[20.0, -5.0], [24.0, -5.0], [24.0, 5.0], [20.0, 5.0], [20.0, -5.0]])
    elements = [lane, lane + [0.0, 1.75], crossing]
    classes = [ElementClass.CENTERLINE, ElementClass.DIVIDER, ElementClass.PED_CROSSING]
    return Scene(MapData(elements, classes, "f", "x"), tracks, name)


def _toy_set() -> plb.PlanningSet:
    cfg = PlanningConfig(max_agents=3, sampler=PoseSampler(stride=5, min_speed=1.0))
    s = concatenate_planning([scene_planning_samples(_scene(v, f"toy{v}"), cfg) for v in (4.0, 8.0)])
    online = s.gt + np.float32(0.5) * s.gt_mask[..., None, None]
    return plb.PlanningSet(s, online.astype(np.float32), s.gt_mask.copy())


@pytest.fixture(scope="module")
def drawn():
    return plb.Drawn(_toy_set(), seed=0)


def test_constant_velocity_holds_the_last_velocity_and_the_nearest_anchor_is_nearest():
    s = _toy_set().samples
    plans = plb.constant_velocity(s)
    np.testing.assert_allclose(plans, s.ego_future, atol=1e-4)  # the toy ego keeps its speed
    anchors = np.stack([plans[0] * 0.5, plans[0], plans[0] * 2.0])
    assert (plb.nearest_anchor(anchors, plans[:1] * 1.9) == anchors[2]).all()


def test_the_logged_future_scores_full_progress_and_no_collision():
    s = _toy_set().samples
    got = plb.score(s, s.ego_future)
    assert got["EP"] == pytest.approx(1.0) and got["NC"] == 1.0 and got["collision"] == 0.0
    assert got["L2@4s"] == 0.0 and set(plb.METRIC_KEYS) <= set(got)
    # a plan that drives onto the parked car (agent slot 0) collides
    assert s.agents_future_mask[:, 0].all()
    onto = s.agents_future[:, 0, 1:].copy()
    got = plb.score(s, onto)
    assert got["collision"] == 1.0 and got["NC"] == 0.0


def test_the_drawn_rasters_and_graphs_are_those_of_their_map(drawn):
    from mapdiffusion.fusion.stack import stack_inputs

    p = drawn.pset
    idx = np.array([0, 3])
    for source in ("gt", "online"):
        pts, mask = p.points(source)
        fresh = stack_inputs(p.samples, idx, pts, mask, drawn.rasteriser, graph=True)
        v = plb.PlanVariant("x", map=source)
        got = drawn.inputs(v, idx)
        assert torch.allclose(got.raster, fresh.raster, atol=1 / 255)
        assert torch.allclose(got.graph["lane"].x, fresh.graph["lane"].x)
    # the online map's raster is not the ground truth's
    assert not torch.equal(drawn.raster["gt"], drawn.raster["online"])
    assert drawn.bev.shape == (len(p), 6, 25, 25)


def test_the_refined_row_draws_its_map_and_passes_a_gradient_through_the_graph(drawn):
    p = drawn.pset
    idx = np.array([1, 2])
    refined = torch.as_tensor(p.samples.gt[idx]).clone().requires_grad_(True)
    v = plb.PlanVariant("r", map="online+diffusion")
    got = drawn.inputs(v, idx, refined)
    gt = drawn.inputs(plb.PlanVariant("g"), idx)
    # the refined map is the ground truth here: its map channels are the ground truth's, the
    # agent channels are the drawn ones
    assert torch.allclose(got.raster, gt.raster, atol=1 / 255)
    got.graph["lane"].x.sum().backward()
    assert refined.grad is not None and refined.grad.abs().sum() > 0


def test_bad_variants_and_splits_name_the_choices():
    with pytest.raises(ValueError, match="map must be one of"):
        plb.PlanVariant("x", map="lidar")
    with pytest.raises(ValueError, match="eval_split"):
        plb.PlanBenchConfig(eval_split="train")


@pytest.mark.parametrize("variant", plb.default_variants(), ids=lambda v: v.name)
def test_every_row_trains_and_plans(drawn, variant):
    trained = plb.train(variant, drawn, TINY, seed=0)
    plans, every = trained.plan(drawn, seed=0)
    assert plans.shape == drawn.pset.samples.ego_future.shape and np.isfinite(plans).all()
    assert every.shape == (len(drawn.pset), TINY.num_anchors, 8, 2)
    assert (trained.refiner is not None) == (variant.map == "online+diffusion")


def test_the_planner_loss_reaches_the_refiner(drawn, monkeypatch):
    # with its own loss switched off, the refiner still learns: from the planner, through the graph
    cfg = dataclasses.replace(TINY, diffusion_weight=0.0, steps=1, lr=1e-2)
    v = plb.PlanVariant("r", map="online+diffusion", raster=False, bev=False)
    before = {}

    real = plb._refiner

    def spy(c):
        model = real(c)
        before.update({n: q.detach().clone() for n, q in model.named_parameters()})
        return model

    monkeypatch.setattr(plb, "_refiner", spy)
    trained = plb.train(v, drawn, cfg, seed=0)
    moved = [n for n, q in trained.refiner.named_parameters() if not torch.equal(q, before[n])]
    assert moved


def test_the_table_gives_mean_and_spread_over_seeds():
    rows = [
        {"row": "a", "split": "test", "seed": s, **{k: float(s) for k in plb.METRIC_KEYS}} for s in (0, 1, 2)
    ]
    table = plb.format_table(rows, "test")
    assert "| a | 1.000 ± 1.000 |" in table


def test_end_to_end_on_real_data(shared_data, tmp_path):
    variants = (plb.PlanVariant("fusion, gt map"), plb.PlanVariant("od", map="online+diffusion"))
    cfg = dataclasses.replace(TINY, max_scenes=2, max_per_scene=2, variants=variants)
    result = plb.run(shared_data, tmp_path, cfg=cfg)
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["rows"] == json.loads(json.dumps(result["rows"]))
    names = [r["row"] for r in saved["rows"]]
    assert names == ["constant velocity", "nearest anchor", "fusion, gt map", "od"]
    for r in saved["rows"]:
        assert r["split"] == "test" and all(np.isfinite(r[k]) for k in plb.METRIC_KEYS)
    assert (tmp_path / "planning.png").stat().st_size > 10_000
    assert 0 < result["num_samples"]["test"] <= 2 * 2
