"""The agent-centred semantic raster."""

from __future__ import annotations

import pytest
import torch

from mapdiffusion.data.schema import ElementClass
from mapdiffusion.fusion.raster import NUM_MAP_CHANNELS, RasterConfig, Rasteriser

CFG = RasterConfig()
RES = CFG.resolution


def _scene(b=2, n=3, p=11, a=3, t=21):
    pts = torch.zeros(b, n, p, 2)
    pts[:, 0, :, 0] = torch.linspace(-5.0, 35.0, p)  # a divider 40 m long at y = 1.75
    pts[:, 0, :, 1] = 1.75
    crossing = torch.tensor([[5.0, -5.0], [5.0, 5.0], [8.0, 5.0], [8.0, -5.0], [5.0, -5.0]])
    pts[:, 1, :5] = crossing
    pts[:, 1, 5:] = crossing[-1]
    pts[:, 2, :, 0] = torch.linspace(0.0, 30.0, p)
    pts[:, 2, :, 1] = -10.0
    mask = torch.ones(b, n, dtype=torch.bool)
    classes = torch.tensor(
        [int(ElementClass.DIVIDER), int(ElementClass.PED_CROSSING)] + [int(ElementClass.CENTERLINE)] * (n - 2)
    )
    agents = torch.zeros(b, a, t, 2)
    agents[..., 0] = torch.linspace(-10.0, 0.0, t)
    agents[:, 1, :, 1] = -6.0
    agents[:, 2, :, 1] = 6.0
    return dict(
        map_points=pts,
        map_mask=mask,
        map_classes=classes.expand(b, n).clone(),
        agents=agents,
        agent_heading=torch.zeros(b, a, t),
        agent_size=torch.tensor([4.0, 2.0]).expand(b, a, 2).clone(),
        agent_mask=torch.ones(b, a, t, dtype=torch.bool),
    )


def test_each_class_is_drawn_in_its_channel_with_its_size():
    out = Rasteriser()(**_scene())
    assert out.shape == (2, NUM_MAP_CHANNELS + 2, 100, 100) and out.min() >= 0 and out.max() <= 1
    px = out[0].flatten(1).sum(-1)
    assert px[int(ElementClass.DIVIDER)] == pytest.approx(40.0 / RES + 1)  # one pixel wide
    assert px[int(ElementClass.PED_CROSSING)] == pytest.approx(3.0 * 10.0 / RES**2)  # filled
    assert px[int(ElementClass.CENTERLINE)] == pytest.approx(30.0 / RES + 1)
    assert px[int(ElementClass.BOUNDARY)] == 0
    # the newest box is drawn at full intensity and covers length x width
    target = out[0, NUM_MAP_CHANNELS]
    assert (target == 1.0).sum() == pytest.approx(4.0 * 2.0 / RES**2)
    # older steps are dimmer: the box 7.5 m back, 15 of 21 steps old, at 1 - 15 / 22
    row, col, _ = CFG.pixel_of(torch.tensor([-7.5, 0.0]))
    assert target[row, col] == pytest.approx(1 - 15 / 22)


def test_the_agent_faces_up_and_left_is_left():
    row, col, inside = CFG.pixel_of(torch.tensor([[0.1, 0.1], [30.0, 0.1], [0.1, 20.0]]))
    assert inside.all()
    assert row[1] < row[0] and col[2] < col[0]
    centres = CFG.pixel_centres()
    r, c, ok = CFG.pixel_of(centres)
    h, w = CFG.shape
    assert ok.all() and torch.equal(r, torch.arange(h)[:, None].expand(h, w))
    assert torch.equal(c, torch.arange(w)[None].expand(h, w))


def test_others_go_to_their_channel_and_their_order_does_not_matter():
    s = _scene()
    out = Rasteriser()(**s)
    others = out[:, NUM_MAP_CHANNELS + 1]
    assert (others == 1.0).sum() == 2 * 2 * 4.0 * 2.0 / RES**2
    perm = {k: v.clone() for k, v in s.items()}
    for k in ("agents", "agent_heading", "agent_mask", "agent_size"):
        perm[k] = perm[k][:, [0, 2, 1]]
    for k in ("map_points", "map_mask", "map_classes"):
        perm[k] = perm[k][:, [2, 0, 1]]
    assert torch.equal(Rasteriser()(**perm), out)


def test_masked_entries_change_nothing_even_holding_nan():
    s = _scene(n=5, a=4)
    s["map_mask"][:, 3:] = False
    s["map_points"][:, 3] = float("nan")
    s["map_points"][:, 4, :, 1] = 12.0  # masked but finite
    s["agent_mask"][:, 3] = False
    s["agents"][:, 3] = float("nan")
    s["agent_mask"][:, 1, :10] = False
    s["agents"][:, 1, :10] = float("nan")
    out = Rasteriser()(**s)
    assert torch.isfinite(out).all()
    ref = _scene(n=3, a=4)
    ref["agent_mask"][:, 3] = False
    ref["agent_mask"][:, 1, :10] = False
    assert torch.equal(out, Rasteriser()(**ref))


def test_scenes_are_independent():
    s = _scene()
    other = {k: v.clone() for k, v in s.items()}
    other["map_points"][1] += 3.0
    other["agents"][1, 1:] -= 2.0
    a, b = Rasteriser()(**s), Rasteriser()(**other)
    assert torch.equal(a[0], b[0]) and not torch.equal(a[1], b[1])


def test_bad_inputs_name_the_argument():
    s = _scene()
    with pytest.raises(ValueError, match="map_mask and map_classes"):
        Rasteriser()(**{**s, "map_mask": s["map_mask"][:, :2]})
    with pytest.raises(ValueError, match="agents must have shape"):
        Rasteriser()(**{**s, "agents": s["agents"][0]})
    with pytest.raises(ValueError, match="agent_size"):
        Rasteriser()(**{**s, "agent_size": s["agent_size"][..., :1]})
    with pytest.raises(ValueError, match="resolution"):
        RasterConfig(resolution=0)
