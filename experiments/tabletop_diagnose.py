"""Open-loop diagnosis of a tabletop policy on held-out demo frames: where does it go wrong?

    python experiments/tabletop_diagnose.py data/checkpoints/tabletop/unildr --n 300

Prints, on ``n`` frames of held-out expert demos (:meth:`Tabletop.sample`):

- the cosine between the first predicted translation and the expert's, over the frames where
  the expert moves, overall and by the keyframe it is heading for (``above``, ``carry``, ...);
- for a latent policy, the same cosine when the action is decoded from the *teacher* chain
  z* (the encoder's blocks of the true next keyframe) and from a zeroed chain, and the error
  of each generated block against z*, as a fraction of z*'s variance across frames
  (1.0: no better than the mean block). A high teacher-chain cosine with a generated-chain
  cosine near the zeroed one says the action stream uses its latents and the generator is
  the bottleneck.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import torch
import torch.nn.functional as F

from unildr_lab.runs import load_run
from unildr_lab.sampler import decode, generate


def _cos(a: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    return F.cosine_similarity(a[:, 0, :3], y[:, 0, :3], dim=1)                  # (n,)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--data-seed", type=int, default=10_000)
    ap.add_argument("--ode-steps", type=int, default=None,
                    help="Euler steps per thought block (default: the model's ode_steps)")
    args = ap.parse_args(argv)
    model, task, _ = load_run(args.checkpoint)
    model.eval()
    ex = task.sample(args.n, args.data_seed)
    y = torch.stack([e.output.data for e in ex])                                  # (n, H, 7)
    moving = y[:, 0, :3].norm(dim=1) > 0.3
    with torch.no_grad():
        gen = generate(model, ex, steps=args.ode_steps, generator=torch.Generator().manual_seed(0))
    cos = _cos(gen.actions, y)
    print(f"{args.checkpoint}: {int(moving.sum())} of {args.n} frames move")
    print(f"action cosine (generated chain): {cos[moving].mean():.3f}")
    if model.cfg.reasoning:
        with torch.no_grad():
            z_star = model.encode(ex)
            teacher = decode(model, ex, z_star, generator=torch.Generator().manual_seed(0))
            zeroed = decode(model, ex, [torch.zeros_like(z) for z in z_star],
                            generator=torch.Generator().manual_seed(0))
        print(f"action cosine (teacher chain z*): {_cos(teacher.actions, y)[moving].mean():.3f}")
        print(f"action cosine (zeroed chain):     {_cos(zeroed.actions, y)[moving].mean():.3f}")
        print(f"mean chain length: {gen.n_blocks.float().mean():.2f} (teacher {len(task.cfg.step_order)})")
        for k, modality in enumerate(task.cfg.step_order):
            rows = [b for b in range(len(ex)) if len(gen.latents[b]) > k]
            if not rows:
                continue
            target = torch.stack([z_star[b][k] for b in rows])                    # (m, Q, d)
            err = torch.stack([gen.latents[b][k] for b in rows]) - target
            print(f"block {k + 1} ({modality}): generated error / variance of z* = "
                  f"{err.pow(2).mean() / target.var(0).mean():.3f}")
    by = defaultdict(list)
    for i, e in enumerate(ex):
        if moving[i]:
            by[e.meta["keyframe_name"]].append(float(cos[i]))
    print("by the keyframe ahead: " + ", ".join(f"{k} {sum(v) / len(v):.2f} (n={len(v)})"
                                                for k, v in sorted(by.items())))


if __name__ == "__main__":
    main()
