"""Open-loop diagnosis of a tabletop policy on held-out demo frames: where does it go wrong?

    python experiments/tabletop_diagnose.py data/checkpoints/tabletop/unildr --n 600

Prints, on ``n`` frames of held-out expert demos (:meth:`Tabletop.sample`):

- the error of the first decoded target pose's xy against the expert's (table units; the
  share within half a pad side, ``PAD_SIZE / 2``, which lands a block inside the pad), overall
  and by the keyframe it is heading for (``above``, ``carry``, ...);
- for a latent policy, the same share when the action is decoded from the *teacher* chain z*
  (the encoder's blocks of the true steps) and from a zeroed chain, and the error of each
  generated block against z*, as a fraction of z*'s variance across frames (1.0: no better
  than the mean block);
- for ``relay`` frames heading for ``carry`` (where the hops decide the pad), the share per hop
  count for each chain. A high teacher-chain share with a low generated-chain one says the
  action stream uses its latents and the generator is the bottleneck.
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from unildr_lab.runs import load_run
from unildr_lab.sampler import decode, generate
from unildr_lab.seeds import HELD_OUT_SEED
from unildr_lab.tasks.tabletop.scene import PAD_SIZE


def _xy_error(task, actions: torch.Tensor, ex) -> np.ndarray:
    """(n,) xy distance of the first decoded target pose to the expert's, table units."""
    pred = task.unnormalise(actions[:, 0].float())
    true = task.unnormalise(torch.stack([e.output.data[0] for e in ex]).float())
    return (pred[:, :2] - true[:, :2]).norm(dim=1).numpy()


def _share(err: np.ndarray) -> str:
    return f"{np.mean(err <= PAD_SIZE / 2):.2f}" if len(err) else "-"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--data-seed", type=int, default=HELD_OUT_SEED)
    ap.add_argument("--ode-steps", type=int, default=None,
                    help="Euler steps per thought block (default: the model's ode_steps)")
    args = ap.parse_args(argv)
    model, task, _ = load_run(args.checkpoint)
    model.eval()
    task = task.for_config(model.cfg)
    ex = task.sample(args.n, args.data_seed)
    with torch.no_grad():
        gen = generate(model, ex, steps=args.ode_steps, generator=torch.Generator().manual_seed(0))
    errs = {"generated": _xy_error(task, gen.actions, ex)}
    print(f"{args.checkpoint}: {args.n} frames; share of first target poses within PAD_SIZE / 2 "
          f"of the expert's xy (median error)")
    if model.cfg.reasoning:
        with torch.no_grad():
            z_star = model.encode(ex)
            for name, chain in (("teacher", z_star), ("zeroed", [torch.zeros_like(z) for z in z_star])):
                out = decode(model, ex, chain, generator=torch.Generator().manual_seed(0))
                errs[name] = _xy_error(task, out.actions, ex)
    for name, e in errs.items():
        print(f"target pose ({name} chain): {_share(e)} ({np.median(e):.3f})")
    if model.cfg.reasoning:
        lengths = [len(z) for z in z_star]
        print(f"mean chain length: {gen.n_blocks.float().mean():.2f} (teacher {np.mean(lengths):.2f})")
        for k in range(max(lengths)):
            rows = [b for b in range(len(ex)) if len(z_star[b]) > k and len(gen.latents[b]) > k]
            if len(rows) < 2:
                continue
            target = torch.stack([z_star[b][k] for b in rows])                    # (m, Q, d)
            err = torch.stack([gen.latents[b][k] for b in rows]) - target
            modality = ex[rows[0]].steps[k].modality if len({ex[b].steps[k].modality for b in rows}) == 1 \
                else "mixed"
            print(f"block {k + 1} ({modality}, n={len(rows)}): generated error / variance of z* = "
                  f"{err.pow(2).mean() / target.var(0).mean().clamp(min=1e-12):.3f}")
    kf = np.array([e.meta["keyframe_name"] for e in ex])
    print("by the keyframe ahead (generated chain): " + ", ".join(
        f"{k} {_share(errs['generated'][kf == k])} (n={int((kf == k).sum())})" for k in sorted(set(kf))))
    hops = np.array([e.meta["hops"] if e.meta["family"] == "relay" else 0 for e in ex])
    carry = (hops > 0) & (kf == "carry")
    if carry.any():
        by = defaultdict(list)
        for h in sorted(set(hops[carry])):
            sel = carry & (hops == h)
            for name, e in errs.items():
                by[name].append(f"{h} hop{'s' if h > 1 else ''} {_share(e[sel])} (n={int(sel.sum())})")
        for name, parts in by.items():
            print(f"relay, heading for carry ({name} chain): " + ", ".join(parts))


if __name__ == "__main__":
    main()
