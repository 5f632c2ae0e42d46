"""What the trust head costs at inference: ``refine()`` per scene with and without it, same denoiser.

The recommended refiner (README: a Transformer with 8 neighbours, hidden 64, depth 1) is built twice
with identical denoiser weights, once without a trust head and once with one (smoothing on), and
``refine(num_steps=1)`` is timed on one scene of N elements (P = 20), no grad, after a warm-up:

    python benchmarks/trust_latency.py [--repeats 20]
"""

from __future__ import annotations

import argparse

import torch

from mapdiffusion import DenoiserConfig, MapDiffusion, MapDiffusionConfig, TrustConfig, cartesian
from mapdiffusion.bench.latency import _time


def build(trust: bool) -> MapDiffusion:
    torch.manual_seed(0)
    den = DenoiserConfig(
        kind="transformer", hidden_dim=64, depth=1, num_classes=4, neighbours=8, neighbour_scale=0.1
    )
    cfg = MapDiffusionConfig(
        codec=cartesian((30.0, 30.0)),
        denoiser=den,
        t_trunc=11,
        trust=TrustConfig(hidden_dim=64, smoothing=1.0) if trust else None,
    )
    return MapDiffusion(cfg).eval()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    plain, trusted = build(False), build(True)
    trusted.denoiser.load_state_dict(plain.denoiser.state_dict())
    with torch.no_grad():  # a refiner that moves maps, so every candidate is a real one
        for p in trusted.trust.parameters():
            p.normal_(0, 0.1)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, one scene, P = 20, no grad")
    print(f"{'N':>5}{'refine ms':>12}{'+ trust head ms':>17}{'ratio':>8}")
    for n in (50, 200):
        g = torch.Generator().manual_seed(n)
        online = torch.randn(1, n, 20, 2, generator=g).cumsum(2) * 2
        cls = torch.randint(0, 4, (1, n), generator=g)
        with torch.no_grad():
            a = _time(lambda x=online, c=cls: plain.refine(x, element_class=c), args.repeats)
            b = _time(lambda x=online, c=cls: trusted.refine(x, element_class=c), args.repeats)
        print(f"{n:>5}{a:>12.2f}{b:>17.2f}{b / a:>8.2f}")


if __name__ == "__main__":
    main()
