"""Cached vs uncached block generation (docs/design.md#inference): the prefix KV cache lets each ODE step run
only the noisy block's Q tokens instead of the whole sequence.

    python benchmarks/generation_cache.py [--blocks 1 2 4 8] [--steps 10] [--reps 5]

Prints the median seconds of generating K blocks (10 Euler steps each) with and without the
cache, their ratio, and the ratio of their matmul FLOPs, on a randomly initialised
pointer-chase-sized model (the speed does not depend on the weights); x is 24 tokens.
The same measurement is part of ``benchmarks/run.py``.
"""

from __future__ import annotations

import argparse

import torch
from flops import count_flops
from timing import paired_medians, single_thread

from unildr_lab import UniLaDiR, UniLaDiRConfig
from unildr_lab.chain import Example, Piece


def make(batch: int, x_len: int, seed: int = 0):
    torch.manual_seed(seed)
    cfg = UniLaDiRConfig(vocab_size=64, feature_dims={"image": 48}, hidden_size=128, num_layers=4,
                         num_heads=4, d_latent=32, max_blocks=16)
    model = UniLaDiR(cfg).eval()
    exs = [Example([Piece("image", torch.randn(x_len - 4, 48)), Piece("text", torch.randint(5, 64, (4,)))],
                   [], Piece("text", torch.randint(5, 64, (1,)))) for _ in range(batch)]
    return model, exs


def generation(model, exs, K: int, steps: int, use_cache: bool):
    """One timed call: K blocks per example, ``steps`` Euler steps each, no output decoding."""
    return lambda: model.generate(exs, force_blocks=[K] * len(exs), steps=steps, use_cache=use_cache,
                                  generator=torch.Generator().manual_seed(0), decode=False)


def measure(blocks=(1, 2, 4, 8), steps: int = 10, reps: int = 5, batch: int = 1, x_len: int = 24):
    """Median seconds with and without the cache (calls interleaved) and their ratio, per K."""
    model, exs = make(batch, x_len)
    rows = []
    for K in blocks:
        t = paired_medians({"cached": generation(model, exs, K, steps, True),
                            "uncached": generation(model, exs, K, steps, False)}, reps)
        fc = count_flops(generation(model, exs, K, steps, True))
        fu = count_flops(generation(model, exs, K, steps, False))
        rows.append({"K": K, "batch": batch, "cached_s": t["cached"], "uncached_s": t["uncached"],
                     "speedup": t["uncached"] / t["cached"], "cached_gflop": fc / 1e9,
                     "uncached_gflop": fu / 1e9, "flop_ratio": fu / fc})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--blocks", type=int, nargs="+", default=[1, 2, 4, 8])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1)
    args = ap.parse_args()
    single_thread()
    print(f"{'K':>3} {'cached s':>10} {'uncached s':>11} {'speed-up':>9} {'FLOP ratio':>11}")
    for r in measure(args.blocks, args.steps, args.reps, args.batch):
        print(f"{r['K']:>3} {r['cached_s']:>10.4f} {r['uncached_s']:>11.4f} {r['speedup']:>8.2f}x "
              f"{r['flop_ratio']:>10.2f}x")


if __name__ == "__main__":
    main()
