"""The neighbour-geometry layer: tangents, nearest points of other elements, rigid invariance."""

import math

import pytest
import torch

from mapdiffusion.denoisers import CORES, DenoiserConfig, build_denoiser
from mapdiffusion.denoisers.neighbours import (
    NeighbourGeometry,
    _moving,
    element_ends,
    nearest_other,
    tangents,
)


def _scene(seed=0, b=2, n=4, p=6):
    g = torch.Generator().manual_seed(seed)
    pos = torch.randn(b, n, p, 2, generator=g)
    mask = torch.ones(b, n, p, dtype=torch.bool)
    mask[0, 2, 4:] = False
    mask[1, 3] = False
    return pos, mask


def _layer(k=3, num_classes=3):
    torch.manual_seed(0)
    return NeighbourGeometry(16, 4, k=k, scale=0.5, num_classes=num_classes).eval()


def test_tangents_of_a_line_and_a_masked_tail():
    pos = torch.zeros(1, 1, 5, 2)
    pos[..., 0] = torch.tensor([0.0, 1.0, 2.0, 3.0, 9.0])
    pos[..., 1] = torch.tensor([0.0, 0.0, 0.0, 0.0, 9.0])  # the last point is masked out
    mask = torch.tensor([[[True, True, True, True, False]]])
    tan = tangents(pos, mask)
    assert torch.allclose(tan[0, 0, :4], torch.tensor([1.0, 0.0]).expand(4, 2))


def test_tangents_follow_a_turn():
    s = torch.linspace(0, math.pi / 2, 9)
    pos = torch.stack([torch.cos(s), torch.sin(s)], -1)[None, None]
    tan = tangents(pos, torch.ones(1, 1, 9, dtype=torch.bool))
    expected = torch.stack([-torch.sin(s), torch.cos(s)], -1)
    assert torch.allclose(tan[0, 0, 1:-1], expected[1:-1], atol=1e-3)


def test_nearest_other_matches_brute_force():
    pos, mask = _scene()
    index, ok = nearest_other(pos, mask, k=3)
    b, n, p, _ = pos.shape
    flat, valid = pos.reshape(b, n * p, 2), mask.reshape(b, n * p)
    element = torch.arange(n).repeat_interleave(p)
    for bi in range(b):
        for i in range(n * p):
            if not valid[bi, i]:
                assert not ok[bi, i].any()
                continue
            other = [j for j in range(n * p) if valid[bi, j] and element[j] != element[i]]
            d = {j: float((flat[bi, j] - flat[bi, i]).norm()) for j in other}
            expected = sorted(other, key=d.get)[:3]
            assert sorted(index[bi, i][ok[bi, i]].tolist()) == sorted(expected)


def test_element_ends_are_the_first_and_last_valid_points():
    mask = torch.tensor(
        [[[True, True, True, False], [False, True, True, True], [False, False, False, False]]]
    )
    first, last = element_ends(mask)
    assert first.tolist() == [[[True, False, False, False], [False, True, False, False], [False] * 4]]
    assert last.tolist() == [[[False, False, True, False], [False, False, False, True], [False] * 4]]


def test_nearest_ends_match_brute_force_over_other_elements_endpoints():
    pos, mask = _scene(seed=3, n=5, p=6)
    index, ok = nearest_other(pos, mask, k=2, ends=3)
    assert index.shape[-1] == 2 + 3
    b, n, p, _ = pos.shape
    first, last = element_ends(mask)
    flat, is_end = pos.reshape(b, n * p, 2), (first | last).reshape(b, n * p)
    element = torch.arange(n).repeat_interleave(p)
    for bi in range(b):
        for i in torch.nonzero(mask.reshape(b, -1)[bi]).flatten().tolist():
            other = [j for j in range(n * p) if is_end[bi, j] and element[j] != element[i]]
            expected = sorted(other, key=lambda j: float((flat[bi, j] - flat[bi, i]).norm()))[:3]
            assert sorted(index[bi, i, 2:][ok[bi, i, 2:]].tolist()) == sorted(expected)


def test_an_end_beyond_the_k_nearest_points_is_read_with_ends():
    # element 0 ends at x = 3; element 1 runs beside it and ends there too; element 2 starts 4 ahead
    pos = torch.zeros(1, 3, 4, 2)
    pos[0, 0, :, 0] = torch.arange(4.0)
    pos[0, 1, :, 0], pos[0, 1, :, 1] = torch.arange(4.0) * 4 - 9, 1.0
    pos[0, 2, :, 0] = torch.arange(4.0) + 7.0
    mask = torch.ones(1, 3, 4, dtype=torch.bool)
    h = torch.randn(1, 3, 4, 16)
    moved = pos.clone()
    moved[0, 2, :, 0] += 1.0  # the next element starts further ahead
    for ends, reads in ((0, False), (2, True)):
        torch.manual_seed(0)
        layer = NeighbourGeometry(16, 4, k=1, scale=0.5, ends=ends).eval()
        a, b = layer(h, layer.edges(pos, mask, None)), layer(h, layer.edges(moved, mask, None))
        assert torch.allclose(a[0, 0, -1], b[0, 0, -1]) is not reads


def test_an_end_and_a_middle_point_read_differently():
    pos = torch.zeros(1, 2, 3, 2)
    pos[0, 0, :, 0] = torch.arange(3.0)
    pos[0, 1, :, 0], pos[0, 1, :, 1] = torch.arange(3.0) - 1.0, 1.0  # its middle point beside 0's start
    mask = torch.ones(1, 2, 3, dtype=torch.bool)
    layer = _layer(k=1, num_classes=0)
    h = torch.zeros(1, 2, 3, 16)
    out = layer(h, layer.edges(pos, mask, None))
    shifted = pos.clone()
    shifted[0, 1, :, 0] += 1.0  # the same relative geometry, but the neighbour is now an end
    out_shifted = layer(h, layer.edges(shifted, mask, None))
    # point 0 of element 0 sees (0, 1) both times: element 1's middle point, then its start
    assert not torch.allclose(out[0, 0, 0], out_shifted[0, 0, 0])


def test_nearest_other_with_one_element_has_no_neighbour():
    pos = torch.randn(1, 1, 5, 2)
    _, ok = nearest_other(pos, torch.ones(1, 1, 5, dtype=torch.bool), k=3)
    assert not ok.any()


def test_output_is_invariant_to_a_rigid_motion_of_the_scene():
    pos, mask = _scene()
    layer = _layer()
    h = torch.randn(*pos.shape[:3], 16)
    cls = torch.randint(0, 3, pos.shape[:2])
    a = 0.7
    rot = torch.tensor([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    moved = pos @ rot.T + torch.tensor([5.0, -3.0])
    out = layer(h, layer.edges(pos, mask, cls))
    out_moved = layer(h, layer.edges(moved, mask, cls))
    assert torch.allclose(out, out_moved, atol=1e-4)


def test_moving_a_neighbour_changes_the_output_but_a_far_element_does_not():
    pos = torch.zeros(1, 3, 4, 2)
    pos[0, :, :, 0] = torch.arange(4.0)
    pos[0, 1, :, 1] = 1.0  # a parallel element 1 unit to the left
    pos[0, 2, :, 1] = 50.0  # far away: never among the 2 nearest of element 0
    mask = torch.ones(1, 3, 4, dtype=torch.bool)
    layer = _layer(k=2, num_classes=0)
    h = torch.randn(1, 3, 4, 16)
    base = layer(h, layer.edges(pos, mask, None))
    shifted = pos.clone()
    shifted[0, 1, :, 1] = 1.5
    assert not torch.allclose(layer(h, layer.edges(shifted, mask, None))[0, 0], base[0, 0])
    far = pos.clone()
    far[0, 2, :, 1] = 60.0
    assert torch.allclose(layer(h, layer.edges(far, mask, None))[0, 0], base[0, 0])


def test_a_neighbours_class_matters():
    pos, mask = _scene()
    layer = _layer()
    h = torch.randn(*pos.shape[:3], 16)
    cls = torch.zeros(pos.shape[:2], dtype=torch.long)
    other = cls.clone()
    other[0, 1] = 2
    a = layer(h, layer.edges(pos, mask, cls))
    b = layer(h, layer.edges(pos, mask, other))
    assert not torch.allclose(a[0, 0], b[0, 0])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(k=0), "k must be"),
        (dict(scale=0.0), "scale must be"),
        (dict(num_heads=5), "divisible"),
        (dict(ends=-1), "ends must be"),
    ],
)
def test_bad_arguments_name_themselves(kwargs, match):
    args = dict(dim=16, num_heads=4, k=3, scale=1.0) | kwargs
    with pytest.raises(ValueError, match=match):
        NeighbourGeometry(**args)


@pytest.mark.parametrize("kind", sorted(CORES))
def test_each_core_puts_the_layer_on_its_path(kind):
    torch.manual_seed(0)
    model = build_denoiser(DenoiserConfig(kind=kind, latent_dim=2, hidden_dim=16, depth=1, neighbours=3))
    with torch.no_grad():
        for p in model.parameters():
            if p.abs().max() == 0:
                p.normal_(0, 0.05)
    x, t = torch.randn(2, 3, 8, 2), torch.tensor([3, 7])
    out = model(x, t)
    with torch.no_grad():
        model.neighbours.out.weight.zero_()
        model.neighbours.out.bias.zero_()
    assert not torch.allclose(model(x, t), out)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(neighbours=-1), "neighbours must be >= 0"),
        (dict(neighbour_scale=0.0), "neighbour_scale must be > 0"),
        (dict(neighbours=4, latent_dim=1), "latent_dim >= 2"),
        (dict(neighbours=4, neighbour_ends=-1), "neighbour_ends must be >= 0"),
        (dict(neighbour_ends=2), "neighbour_ends needs neighbours"),
    ],
)
def test_bad_neighbour_configs_name_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DenoiserConfig(**kwargs)


def _line_scene():
    pos = torch.zeros(1, 1, 4, 2)
    pos[0, 0, :, 0] = torch.arange(4.0)
    track = torch.zeros(1, 2, 5, 2)
    track[0, 0, :, 0] = torch.arange(5.0) * 0.5
    track[0, 0, :, 1] = 1.0  # a track driving parallel, 1 unit to the left
    track[0, 1] = torch.tensor([40.0, 40.0])  # standing, far away
    return pos, torch.ones(1, 1, 4, dtype=torch.bool), track, torch.ones(1, 2, 5, dtype=torch.bool)


def test_context_points_join_the_neighbours():
    pos, mask, track, tmask = _line_scene()
    torch.manual_seed(0)
    layer = NeighbourGeometry(16, 4, k=3, scale=0.5, context=True).eval()
    h = torch.randn(1, 1, 4, 16)
    index, ok = nearest_other(pos, mask, 3, track, tmask)
    assert ok.all() and (index >= 4).all() and (index < 4 + 5).all()  # the near track, never itself
    base = layer(h, layer.edges(pos, mask, None, track, tmask))
    assert base.abs().sum() > 0  # a lone element now has neighbours
    moved = track.clone()
    moved[0, 0, :, 1] = 1.5
    assert not torch.allclose(layer(h, layer.edges(pos, mask, None, moved, tmask)), base)
    far = track.clone()
    far[0, 1] = torch.tensor([60.0, -60.0])
    torch.testing.assert_close(layer(h, layer.edges(pos, mask, None, far, tmask)), base)
    hidden = tmask.clone()
    hidden[0, 0] = False  # the near track masked out: only the far one is left
    assert not torch.allclose(layer(h, layer.edges(pos, mask, None, track, hidden)), base)


def test_a_standing_agent_has_no_direction():
    _, _, track, tmask = _line_scene()
    moving = _moving(track, tmask)
    assert moving[0, 0].all() and not moving[0, 1].any()


def test_context_needs_a_layer_built_for_it():
    pos, mask, track, tmask = _line_scene()
    layer = NeighbourGeometry(16, 4, k=3, scale=0.5)
    with pytest.raises(ValueError, match="context=False"):
        layer.edges(pos, mask, None, track, tmask)
    with pytest.raises(ValueError, match="context_polylines needs neighbours"):
        DenoiserConfig(context_polylines=True)
    core = build_denoiser(DenoiserConfig(latent_dim=2, hidden_dim=16, depth=1, neighbours=3))
    with pytest.raises(ValueError, match="built with context_polylines=False"):
        core(pos, torch.tensor([3]), context_polylines=track)
    core = build_denoiser(
        DenoiserConfig(latent_dim=2, hidden_dim=16, depth=1, neighbours=3, context_polylines=True)
    )
    with pytest.raises(ValueError, match=r"context_polylines must have shape \(B=1, M, S, D=2\)"):
        core(pos, torch.tensor([3]), context_polylines=torch.zeros(2, 1, 5, 2))
    with pytest.raises(ValueError, match="context_mask was given without context_polylines"):
        core(pos, torch.tensor([3]), context_mask=tmask)


def test_bad_context_names_the_argument():
    pos, mask, track, tmask = _line_scene()
    core = build_denoiser(
        DenoiserConfig(latent_dim=2, hidden_dim=16, depth=1, neighbours=3, context_polylines=True)
    )
    t = torch.tensor([3])
    bad = track.clone()
    bad[0, 0, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="context_polylines"):
        core(pos, t, context_polylines=bad)
    hidden = tmask.clone()
    hidden[0, 0, 2] = False  # a masked NaN is padding, not an error
    core(pos, t, context_polylines=bad, context_mask=hidden)
    with pytest.raises(ValueError, match="context_mask"):
        core(pos, t, context_polylines=track, context_mask=tmask[:, :1])
    with pytest.raises(TypeError, match="context_polylines is torch.float64"):
        core(pos, t, context_polylines=track.double())
