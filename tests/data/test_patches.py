"""Ego-centric patches: frame, clipping, resampling, batching; real element counts."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mapdiffusion.data.patches import MapPatch, PatchConfig, extract_patch, stack_patches
from mapdiffusion.data.schema import ElementClass, MapData
from mapdiffusion.geometry import polyline_length, to_global


def _map(elements, classes, frame="test"):
    return MapData(elements=elements, classes=classes, frame=frame, source="synthetic")


@pytest.fixture
def road():
    """A long divider along x, a crossing straddling x = 30, a short stub, a far line."""
    return _map(
        [
            np.array([[-100.0, 2.0], [100.0, 2.0]]),
            np.array([[28.0, -3.0], [32.0, -3.0], [32.0, 3.0], [28.0, 3.0], [28.0, -3.0]]),
            np.array([[0.0, -14.0], [0.0, -14.6]]),  # 0.6 m: dropped
            np.array([[500.0, 0.0], [600.0, 0.0]]),
        ],
        [
            ElementClass.DIVIDER,
            ElementClass.PED_CROSSING,
            ElementClass.BOUNDARY,
            ElementClass.DIVIDER,
        ],
    )


def test_default_crop_is_60_by_30_metres():
    config = PatchConfig()
    assert config.x_range == (-30.0, 30.0) and config.y_range == (-15.0, 15.0)
    assert config.num_points == 20 and config.min_length == 1.0
    assert PatchConfig.from_dict(config.to_dict()) == config


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"x_range": (1, 1)}, "x_range"),
        ({"num_points": 1}, "num_points"),
        ({"min_length": -1}, "min_length"),
        ({"classes": ()}, "classes"),
    ],
)
def test_bad_config_is_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PatchConfig(**kwargs)


def test_patch_clips_resamples_and_drops_short_pieces(road):
    patch = extract_patch(road, np.zeros(2), 0.0, scene="s", time_index=3, track_index=1)
    assert patch.points.dtype == np.float32 and patch.points.shape == (2, 20, 2)
    assert patch.classes.tolist() == [ElementClass.DIVIDER, ElementClass.PED_CROSSING]
    assert patch.mask.all() and patch.scene == "s" and patch.time_index == 3
    divider = patch.points[0]
    assert np.allclose(divider[[0, -1], 0], [-30, 30]) and np.allclose(divider[:, 1], 2)
    assert np.allclose(np.diff(divider[:, 0]), 60 / 19, atol=1e-5)
    crossing = patch.points[1]
    assert np.allclose(crossing[0], crossing[-1])  # still a closed ring, cut at x = 30
    assert crossing[:, 0].max() == pytest.approx(30.0) and crossing[:, 0].min() == pytest.approx(28)


def test_patch_frame_is_x_forward_y_left(road):
    # facing +y from (0, -20): the divider (along global x at y = 2) is 22 m ahead, lateral
    patch = extract_patch(
        road, np.array([0.0, -20.0]), np.pi / 2, PatchConfig(classes=[ElementClass.DIVIDER])
    )
    (divider,) = patch.points
    assert np.allclose(divider[:, 0], 22.0, atol=1e-5)
    assert sorted(divider[[0, -1], 1].round(4).tolist()) == [-15.0, 15.0]
    # global +x is to the right of a +y heading: the walk from -100 to 100 goes left to right
    assert divider[0, 1] > divider[-1, 1]


@given(
    st.floats(-1000, 1000),
    st.floats(-1000, 1000),
    st.floats(-np.pi, np.pi),
    st.floats(-20, 20),
    st.floats(-10, 10),
    st.floats(-np.pi, np.pi),
)
def test_patch_is_invariant_to_moving_the_whole_world(ox, oy, yaw, px, py, heading):
    rng = np.random.default_rng(0)
    local_lines = [np.cumsum(rng.normal(size=(6, 2)) * 8, axis=0) - 20 for _ in range(5)]
    classes = [ElementClass.DIVIDER] * 5
    base = extract_patch(_map(local_lines, classes), np.array([px, py]), heading)
    moved_map = _map([to_global(line, [ox, oy], yaw) for line in local_lines], classes)
    moved_pose = to_global(np.array([px, py]), [ox, oy], yaw)
    moved = extract_patch(moved_map, moved_pose, heading + yaw)
    assert moved.points.shape == base.points.shape
    assert np.allclose(moved.points, base.points, atol=1e-3)


def test_all_pieces_lie_in_the_crop_and_are_long_enough():
    rng = np.random.default_rng(1)
    lines = [np.cumsum(rng.normal(size=(30, 2)) * 5, axis=0) for _ in range(40)]
    config = PatchConfig(x_range=(-20, 40), y_range=(-10, 10), num_points=11, min_length=2.0)
    patch = extract_patch(_map(lines, [ElementClass.BOUNDARY] * 40), np.array([3.0, -2.0]), 0.7, config)
    assert len(patch) > 10 and patch.points.shape[1] == 11
    assert (patch.points[..., 0] >= -20 - 1e-4).all() and (patch.points[..., 0] <= 40 + 1e-4).all()
    assert (np.abs(patch.points[..., 1]) <= 10 + 1e-4).all()
    assert min(polyline_length(p) for p in patch.points) >= 2.0 - 1e-4


def test_stack_patches_pads_with_masks(road):
    a = extract_patch(road, np.zeros(2), 0.0)
    b = extract_patch(road, np.array([550.0, 0.0]), 0.0)
    c = extract_patch(road, np.array([1e4, 0.0]), 0.0)  # empty
    batch = stack_patches([a, b, c], num_elements=4)
    assert batch.points.shape == (3, 4, 20, 2) and batch.points.dtype == np.float32
    assert batch.mask.tolist() == [
        [True, True, False, False],
        [True, False, False, False],
        [False] * 4,
    ]
    assert (batch.classes[~batch.mask] == -1).all() and (batch.points[~batch.mask] == 0).all()
    assert np.array_equal(batch.points[0, :2], a.points)
    assert batch.origins.shape == (3, 2) and batch.headings.shape == (3,)
    assert stack_patches([a, b]).points.shape[1] == 2
    with pytest.raises(ValueError, match="num_elements=1 is smaller"):
        stack_patches([a], num_elements=1)
    with pytest.raises(ValueError, match="at least one"):
        stack_patches([])


def test_map_patch_validates_shapes():
    with pytest.raises(ValueError, match=r"points must have shape \(N, P, 2\)"):
        MapPatch(np.zeros((2, 3)), np.zeros(2), np.ones(2), np.zeros(2), 0.0)
    with pytest.raises(ValueError, match="classes and mask"):
        MapPatch(np.zeros((2, 3, 2)), np.zeros(3), np.ones(2), np.zeros(2), 0.0)


@pytest.mark.realdata
def test_real_patches_hold_a_plausible_number_of_elements(real_scenes):
    from mapdiffusion.data.sampling import PoseSampler, sample_patches

    sampler = PoseSampler(stride=20, max_poses=30, seed=0)
    for name in ("av2-sensor:7fab2350", "nuscenes:0655"):
        patches = sample_patches(real_scenes[name], sampler=sampler)
        counts = np.array([len(p) for p in patches])
        assert len(patches) == 30 and 5 <= counts.mean() <= 120, (name, counts.mean())
        dividers = np.mean([(p.classes == ElementClass.DIVIDER).sum() for p in patches])
        centers = np.mean([(p.classes == ElementClass.CENTERLINE).sum() for p in patches])
        assert dividers >= 1 and centers >= 3
