import math

import torch

from mapdiffusion.bench.map_data import AGENT_DIM, HISTORY_STEPS
from mapdiffusion.bench.map_methods import _rotate


def test_rotation_turns_maps_and_agent_histories_together_and_keeps_the_flags():
    g = torch.Generator().manual_seed(0)
    gt, online = torch.randn(2, 3, 5, 2, generator=g), torch.randn(2, 3, 5, 2, generator=g)
    agents = torch.randn(2, 4, AGENT_DIM, generator=g)
    gt_r, on_r, ag_r = _rotate(gt, online, agents, math.pi / 2)
    torch.testing.assert_close(gt_r, torch.stack([-gt[..., 1], gt[..., 0]], -1))
    torch.testing.assert_close(on_r, torch.stack([-online[..., 1], online[..., 0]], -1))
    hist, hist_r = (a[..., :-1].reshape(2, 4, HISTORY_STEPS, 3) for a in (agents, ag_r))
    torch.testing.assert_close(hist_r[..., :2], torch.stack([-hist[..., 1], hist[..., 0]], -1))
    torch.testing.assert_close(hist_r[..., 2], hist[..., 2])  # validity flags
    torch.testing.assert_close(ag_r[..., -1], agents[..., -1])  # vehicle flag
