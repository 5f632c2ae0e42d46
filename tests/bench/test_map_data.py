import numpy as np
import pytest

from mapdiffusion.bench.map_data import (
    AGENT_DIM,
    AGENT_SCALE,
    HISTORY_STEPS,
    PatchSet,
    agent_polylines,
    agent_tokens,
    end_kinds,
    simulate,
    training_draws,
)
from mapdiffusion.cli import build_parser
from mapdiffusion.data import AgentType, PatchConfig, Tracks
from mapdiffusion.synthetic import synthetic_batch


def _tracks():
    t = 30
    pos = np.zeros((3, t, 2))
    pos[0, :, 0] = 100.0 + np.arange(t)  # drives along +x through the pose
    pos[0, :, 1] = 100.0
    pos[1] = [500.0, 500.0]  # far away: never in the crop
    pos[2, :, 0] = 100.0
    pos[2, :, 1] = 105.0
    valid = np.ones((3, t), bool)
    valid[2, :25] = False  # seen only in the last 5 steps
    return Tracks(
        timestamps=np.arange(t) * 0.1,
        position=pos,
        heading=np.zeros((3, t)),
        velocity=np.zeros((3, t, 2)),
        valid=valid,
        type=np.array([int(AgentType.VEHICLE)] * 2 + [int(AgentType.PEDESTRIAN)]),
        size=np.ones((3, 2)),
        track_ids=["a", "b", "c"],
        frame="test",
    )


def test_agent_tokens_hold_the_history_of_agents_seen_in_the_crop():
    tracks = _tracks()
    origin = np.array([120.0, 100.0])
    tokens, mask = agent_tokens(tracks, origin, 0.0, time_index=29, crop=PatchConfig(), max_agents=4)
    assert tokens.shape == (4, AGENT_DIM) and mask.tolist() == [True, True, False, False]
    hist = tokens[:, :-1].reshape(4, HISTORY_STEPS, 3)
    # nearest first: agent 0 is at x = 129 - 120 = 9 m, agent 2 at (-20, 5)
    np.testing.assert_allclose(hist[0, -1, :2], [9.0 / AGENT_SCALE, 0.0], atol=1e-6)
    np.testing.assert_allclose(hist[1, -1, :2], [-20.0 / AGENT_SCALE, 5.0 / AGENT_SCALE], atol=1e-6)
    assert hist[1, :, 2].sum() == 5  # only its valid steps are flagged
    assert tokens[0, -1] == 1.0 and tokens[1, -1] == 0.0  # vehicle flag
    assert not tokens[2:].any()


def test_agent_polylines_are_the_tokens_histories_in_metres():
    tracks = _tracks()
    tokens, mask = agent_tokens(
        tracks, np.array([120.0, 100.0]), 0.0, time_index=29, crop=PatchConfig(), max_agents=4
    )
    points, valid = agent_polylines(tokens, mask)
    assert points.shape == (4, HISTORY_STEPS, 2) and valid.shape == (4, HISTORY_STEPS)
    np.testing.assert_allclose(points[0, :, 0], np.arange(10, 30) - 20.0, atol=1e-5)  # x = 100 + t - 120
    np.testing.assert_allclose(points[1, -1], [-20.0, 5.0], atol=1e-5)
    assert valid[0].all() and valid[1].sum() == 5 and not valid[2:].any()
    _, vehicles = agent_polylines(tokens, mask, vehicles_only=True)
    assert vehicles[0].all() and not vehicles[1:].any()  # agent 1 (second nearest) is a pedestrian


def test_simulate_keeps_classes_of_false_positives():
    batch = synthetic_batch(6, seed=0)
    n = batch.points.shape[1]
    patches = PatchSet(
        batch.points,
        batch.element_mask,
        np.where(batch.element_mask, batch.classes, 0),
        np.zeros((6, 1, AGENT_DIM), np.float32),
        np.zeros((6, 1), bool),
        np.array(["s"] * 6),
    )
    sim = simulate(patches, 1.0, "false_positive", seed=0, false_positive_rate=5.0)
    assert sim.online.shape[1] > n and sim.online_mask[:, n:].any()
    np.testing.assert_array_equal(sim.classes[:, :n][sim.joint], patches.classes[sim.joint])
    with pytest.raises(ValueError):
        simulate(patches, -1.0)


def test_cli_has_the_benchmarks():
    parser = build_parser()
    args = parser.parse_args(["bench-map", "--data", "d", "--out", "o", "--quick"])
    assert args.quick and args.data == "d"
    assert parser.parse_args(["bench-latency"]).repeats == 10


def test_training_draws_hold_the_share_of_clean_maps_asked_for():
    batch = synthetic_batch(40, seed=1)
    patches = PatchSet(
        batch.points.astype(np.float32),
        batch.element_mask,
        np.where(batch.element_mask, batch.classes, 0),
        np.zeros((40, 1, AGENT_DIM), np.float32),
        np.zeros((40, 1), bool),
        np.array(["s"] * 40),
    )

    def clean_share(fraction):
        online, joint = training_draws(patches, 2, seed=0, clean_fraction=fraction)
        gt = np.concatenate([patches.gt, patches.gt])
        same = [np.array_equal(online[i][joint[i]], gt[i][joint[i]]) for i in range(len(online))]
        return np.mean(same)

    # a draw of the dropout component alone also leaves its kept elements exact (about 5 %)
    base = clean_share(0.0)
    assert base < 0.2
    assert 0.35 < clean_share(0.5) - base < 0.65
    with pytest.raises(ValueError, match="clean_fraction"):
        training_draws(patches, 1, clean_fraction=0.9)


def test_end_kinds_tell_border_joined_and_free_ends_apart():
    line = lambda a, b: np.linspace(a, b, 5)  # noqa: E731
    gt = np.zeros((1, 5, 5, 2), np.float32)
    gt[0, 0] = line((-30.0, 0.0), (0.0, 0.0))  # starts on the crop border, ends where 1 starts
    gt[0, 1] = line((0.3, 0.0), (10.0, 5.0))
    gt[0, 2] = line((5.0, -5.0), (8.0, -5.0))  # free at both ends
    ring = np.array([[1.0, 1.0], [2.0, 1.0], [2.0, 2.0], [1.0, 2.0], [1.0, 1.0]])
    gt[0, 3] = ring + np.array([-1.0, -1.0])  # a crossing whose corner touches 0's end: never a join
    mask = np.array([[True, True, True, True, False]])
    kinds = end_kinds(gt, mask)
    assert kinds.tolist() == [[[0, 1], [1, 2], [2, 2], [-1, -1], [-1, -1]]]
    assert end_kinds(gt, mask, join_m=0.2)[0, :2].tolist() == [[0, 2], [2, 2]]


def test_concatenate_patch_sets_pads_element_slots():
    from mapdiffusion.bench.map_data import PatchSet, concatenate_patch_sets

    def part(b, n, fill):
        return PatchSet(
            gt=np.full((b, n, 3, 2), fill, np.float32),
            mask=np.ones((b, n), bool),
            classes=np.full((b, n), 1),
            agents=np.zeros((b, 4, 7), np.float32),
            agent_mask=np.ones((b, 4), bool),
            scenes=np.array([f"s{fill}"] * b),
        )

    out = concatenate_patch_sets([part(2, 3, 1.0), part(1, 5, 2.0)])
    assert out.gt.shape == (3, 5, 3, 2) and len(out) == 3
    assert out.mask[:2, 3:].sum() == 0 and out.mask[2].all()
    assert (out.gt[2] == 2.0).all() and (out.gt[:2, :3] == 1.0).all() and (out.gt[:2, 3:] == 0).all()
    assert out.scenes.tolist() == ["s1.0", "s1.0", "s2.0"]
    bad = part(1, 2, 0.0)
    bad.agents = np.zeros((1, 3, 7), np.float32)
    with pytest.raises(ValueError, match="agent tokens"):
        concatenate_patch_sets([part(1, 2, 0.0), bad])
