"""Decisions per second of the latent tabletop policy against the direct policy (batch 1).

    python benchmarks/control_rate.py [--reps 3] [--decisions 160]

Follows :func:`unildr_lab.tasks.tabletop.rollout.control_rate` (the paper's protocol: one
environment, batch 1; observation encoding, reasoning updates and action prediction, i.e.
:meth:`Policy.act`, are timed; rendering, point-cloud sampling and simulator stepping are not),
timed with the benchmarks' clock (thread CPU time, see ``timing.py``), for randomly
initialised models of the tabletop preset: the latent policy (``unildr``) with one reasoning
chain every 4 decisions, and ``direct``.

Speed does not depend on the weights, except through the chain length K that the stop head
chooses. A trained policy generates the next keyframe's three blocks (state, point cloud,
image) at every update, and one more state block per relay hop, so the latent model's stop head
is set to always continue and ``max_blocks`` to 3 (K = 3, 3 ODE steps each: a chain without
hops), and, as the worst case, to the preset's ``max_blocks`` (a relay of the most hops).
The same measurement is part of ``benchmarks/run.py``.
"""

from __future__ import annotations

import argparse
import statistics

import torch
from timing import clock, single_thread

from unildr_lab import UniLaDiR
from unildr_lab.runs import model_config
from unildr_lab.tasks import get_task
from unildr_lab.tasks.tabletop.families import instruction, success
from unildr_lab.tasks.tabletop.rollout import Policy
from unildr_lab.tasks.tabletop.sim import TabletopEnv


def make_policy_model(task, variant: str, blocks: int | None = None, seed: int = 0) -> UniLaDiR:
    """A random model of the tabletop preset; with ``blocks`` the stop head always says <bot>,
    so every reasoning update generates exactly ``blocks`` thought blocks."""
    torch.manual_seed(seed)
    if blocks is None:
        return UniLaDiR(model_config(task, variant)).eval()
    model = UniLaDiR(model_config(task, variant, max_blocks=blocks)).eval()
    with torch.no_grad():
        model.heads.stop.weight.zero_()
        model.heads.stop.bias.copy_(torch.tensor([-30.0, 30.0]))   # logits of (end, continue)
    return model


def control_rate(model, task, seed: int, warmup: int, decisions: int, reason_every: int) -> float:
    """Decisions per second of ``Policy.act`` over ``decisions`` decisions after ``warmup`` untimed
    ones, one held-out scene after another (the loop of ``rollout.control_rate``)."""
    model.eval()
    policy = Policy(model, task, "intact", reason_every, torch.Generator().manual_seed(seed), seed)
    seeds, fams = task.eval_episodes(64, seed)
    ep, env, scene, steps, timed = -1, TabletopEnv(task.sim_config), None, 0, 0.0
    for i in range(warmup + decisions):
        if scene is None or success(scene) or steps >= task.max_steps(fams[ep % len(fams)]):
            ep += 1
            scene, steps = env.reset(seeds[ep % len(seeds)], fams[ep % len(fams)]), 0
            policy.reset()
        obs = task.observe(scene, seeds[ep % len(seeds)], full=policy.needs_observation)
        text = instruction(scene)
        t0 = clock()
        action = policy.act([obs], [text])
        if i >= warmup:
            timed += clock() - t0
        scene = env.step(action[0])
        steps += 1
    return decisions / timed


def measure(reps: int = 3, decisions: int = 160, warmup: int = 20, reason_every: int = 4) -> dict:
    """Median decisions per second over ``reps`` runs of :func:`control_rate` per policy (each run
    after its own warm-up decisions; the policies take turns, so machine noise hits them alike)."""
    task = get_task("tabletop")
    max_blocks = model_config(task, "unildr").max_blocks
    models = {"direct": make_policy_model(task, "direct"),
              **{K: make_policy_model(task, "unildr", K) for K in (3, max_blocks)}}
    rates: dict = {name: [] for name in models}
    for r in range(reps):
        for name, model in models.items():
            rates[name].append(control_rate(model, task, r, warmup, decisions, reason_every))
    direct = statistics.median(rates.pop("direct"))
    rows = [{"K": K, "latent_dps": statistics.median(v), "direct_dps": direct,
             "ratio": statistics.median(v) / direct} for K, v in rates.items()]
    return {"reason_every": reason_every, "decisions": decisions, "batch": 1, "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--decisions", type=int, default=160)
    args = ap.parse_args()
    single_thread()
    res = measure(args.reps, args.decisions)
    print(f"{'K':>3} {'latent dec/s':>13} {'direct dec/s':>13} {'ratio':>6}")
    for r in res["rows"]:
        print(f"{r['K']:>3} {r['latent_dps']:>13.1f} {r['direct_dps']:>13.1f} {r['ratio']:>5.2f}x")


if __name__ == "__main__":
    main()
