"""How closed-loop tabletop rollouts end: success, or which way they failed.

    python experiments/tabletop_failures.py data/checkpoints/tabletop/unildr --family stack --n 60

Rolls ``n`` held-out scenes of one family out to the step limit (recorded) and sorts each by its
last scene: ``success``; ``grasped another block``; ``never grasped the block``; ``still
holding at the end``; ``released off the goal`` (the block's centre more than half a block
from the goal's in x or y: a goal pad's centre, or the target block's for ``stack``); or
``released on the goal, not resting`` (for instance at the wrong height). The held-out scenes
are those of ``evaluate`` at the same data seed, that family's only.

For ``relay`` it then says, by hop count, where the block ended up along the scene's marker
chain (the pads ``0 .. 3`` look-ups from the start pad; the goal is the one ``hops`` away):
released on the pad k look-ups away (``k`` = 0: the start pad), on another pad, off every
pad, or still held at the end. It shows whether a policy that misses the goal still follows
the markers part of the way.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np
import torch

from unildr_lab.runs import load_run
from unildr_lab.tasks.tabletop.config import eval_scene_seed
from unildr_lab.tasks.tabletop.rollout import rollout
from unildr_lab.tasks.tabletop.scene import HALF, PAD_SIZE

OUTCOMES = ("success", "grasped another block", "never grasped the block", "still holding at the end",
            "released off the goal", "released on the goal, not resting")


def outcome(episode) -> str:
    """The way ``episode`` (recorded) ended, one of OUTCOMES."""
    s = episode.scenes[-1]
    a = s.subject
    if episode.success:
        return "success"
    if any(s.grasped[j] for j in range(s.n_blocks) if j != a):
        return "grasped another block"
    if not s.grasped[a]:
        return "never grasped the block"
    if s.held == a:
        return "still holding at the end"
    goal = s.block_pos[s.target, :2] if s.family == "stack" else s.pad_pos[s.target]
    if (np.abs(s.block_pos[a, :2] - goal) >= HALF).any():
        return "released off the goal"
    return "released on the goal, not resting"


PLACES = ("on 0", "on 1", "on 2", "on 3", "on another pad", "off the pads", "still held")


def relay_place(episode) -> str:
    """Where a relay episode's block ended (recorded), one of PLACES: ``on k`` is the pad k marker
    look-ups from the start pad (the first pad of that distance, should the chain revisit one)."""
    s0, s = episode.scenes[0], episode.scenes[-1]
    if s.held == s.subject:
        return "still held"
    chain = [int(s0.start)]
    for _ in range(3):
        chain.append(int(s0.pad_marker[chain[-1]]))
    off = np.abs(s.pad_pos - s.block_pos[s.subject, :2]).max(1)                     # (M,)
    pad = int(off.argmin())
    if off[pad] > PAD_SIZE / 2:                                 # its centre on no pad
        return "off the pads"
    return f"on {chain.index(pad)}" if pad in chain else "on another pad"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint")
    ap.add_argument("--family", default="stack")
    ap.add_argument("--n", type=int, default=60)
    ap.add_argument("--data-seed", type=int, default=10000)
    args = ap.parse_args(argv)
    model, task, _ = load_run(args.checkpoint)
    task = task.for_config(model.cfg)
    if args.family not in task.cfg.families:
        raise SystemExit(f"--family must be one of {task.cfg.families}, got {args.family!r}")
    k, f = len(task.cfg.families), task.cfg.families.index(args.family)
    seeds = [eval_scene_seed(args.data_seed, k * i + f) for i in range(args.n)]   # evaluate's scenes
    res = rollout(model, task, seeds, [args.family] * args.n, record=True,
                  generator=torch.Generator().manual_seed(args.data_seed))
    counts = Counter(outcome(e) for e in res.episodes)
    print(f"{args.checkpoint}: {args.n} {args.family} rollouts, data seed {args.data_seed}")
    for name in OUTCOMES:
        print(f"  {name}: {counts[name]}")
    if args.family == "relay":
        places = Counter((e.scenes[0].hops, relay_place(e)) for e in res.episodes)
        print("  where the block ended, by hop count (pads along the marker chain from the start):")
        for h in sorted({e.scenes[0].hops for e in res.episodes}):
            print(f"    {h} hop(s): " + ", ".join(f"{p} {places[h, p]}" for p in PLACES))


if __name__ == "__main__":
    main()
