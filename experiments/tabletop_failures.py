"""How closed-loop tabletop rollouts end: success, or which way they failed.

    python experiments/tabletop_failures.py data/checkpoints/tabletop/unildr --family stack --n 60

Rolls ``n`` held-out scenes of one family out to the step limit (recorded) and sorts each by its
last scene: ``success``; ``grasped another block``; ``never grasped the block``; ``still
holding at the end``; ``released off the goal`` (the block's centre more than half a block
from the goal's in x or y: a goal pad's centre, or the target block's for ``stack``); or
``released on the goal, not resting`` (for instance at the wrong height). The held-out scenes
are those of ``evaluate`` at the same data seed, that family's only.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np
import torch

from unildr_lab.runs import load_run
from unildr_lab.tasks.tabletop.config import eval_scene_seed
from unildr_lab.tasks.tabletop.rollout import rollout
from unildr_lab.tasks.tabletop.scene import HALF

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


if __name__ == "__main__":
    main()
