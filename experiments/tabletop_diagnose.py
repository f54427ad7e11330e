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
  action stream uses its latents and the generator is the bottleneck;
- with ``--hops N`` (a latent policy), on the first frame of N held-out ``relay`` demos, for
  each hop block: the share of generated blocks (free, and teacher-forced: from the true
  earlier blocks) nearest the block of the *right* pad among the blocks of the same imagined
  keyframe moved over each pad (chance: one in ``relay_pads``); and, per family, the spread
  of the first block z*_1 across scenes against the generator's error on it (a generator
  whose error is larger than the spread cannot tell the scenes' blocks apart).
  ``--train-scenes`` takes those relay demos from the *training* scenes instead (reset seeds
  of ``make_demos(..., demo_seed)``, unperturbed): right there and wrong on held-out scenes
  means the look-ups were memorised scene by scene, not learned (too few distinct scenes).
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from unildr_lab.chain import Example, Step
from unildr_lab.runs import load_run
from unildr_lab.sampler import _sample_block, decode, generate, generate_chain, start_prefix
from unildr_lab.seeds import HELD_OUT_SEED
from unildr_lab.tasks.tabletop.config import demo_scene_seed, eval_scene_seed
from unildr_lab.tasks.tabletop.expert import imagined_hops, run_expert
from unildr_lab.tasks.tabletop.families import relay_path
from unildr_lab.tasks.tabletop.scene import PAD_SIZE
from unildr_lab.tasks.tabletop.sim import TabletopEnv


def _xy_error(task, actions: torch.Tensor, ex) -> np.ndarray:
    """(n,) xy distance of the first decoded target pose to the expert's, table units."""
    pred = task.unnormalise(actions[:, 0].float())
    true = task.unnormalise(torch.stack([e.output.data[0] for e in ex]).float())
    return (pred[:, :2] - true[:, :2]).norm(dim=1).numpy()


def _share(err: np.ndarray) -> str:
    return f"{np.mean(err <= PAD_SIZE / 2):.2f}" if len(err) else "-"


def _first_frames(task, family: str, n: int, data_seed: int, train: bool = False):
    """Examples at tau0 = 0 of the first ``n`` successful held-out expert demos of ``family``
    (``train``: of the training demos' scenes, reset seeds as :func:`.expert.make_demos`)."""
    env, demos, i = TabletopEnv(task.sim_config if train else task.eval_sim_config), [], 0
    limit = min(10 * n, task.cfg.demos(family)) if train else 10 * n
    while len(demos) < n and i < limit:
        seed = demo_scene_seed(task.cfg.demo_seed, i) if train else eval_scene_seed(data_seed, i)
        d = run_expert(env, seed, family)
        i += 1
        if d.success:
            demos.append(d)
    return demos, [task.example_from_demo(d, 0, 1, 0) for d in demos]


def hop_blocks(model, task, n: int, data_seed: int, train: bool = False) -> None:
    """The ``--hops`` measures (see the module docstring)."""
    cfg, hm = model.cfg, task.cfg.hop_modalities
    g = torch.Generator().manual_seed(0)
    demos, exs = _first_frames(task, "relay", n, data_seed, train)
    right: dict[tuple[int, int], list[tuple[bool, bool]]] = defaultdict(list)
    with torch.no_grad():
        for d, ex in zip(demos, exs, strict=True):
            z_star = model.encode([ex])[0]                                    # (K, Q, d)
            free = generate_chain(model, [ex], generator=g)[0].latents[0]
            scene, path = d.scenes[0], relay_path(d.scenes[0])
            for j, hop in enumerate(imagined_hops(scene)):
                k = (j + 1) * len(hm) - 1                                     # the hop's last block
                cands = []
                for p in range(scene.n_pads):                                 # the hop moved over pad p
                    s = hop.copy()
                    s.gripper_pos = np.array([*scene.pad_pos[p], hop.gripper_pos[2]])
                    s.block_pos[scene.subject] = s.gripper_pos
                    e = task.encode(task.observe_hop(s, d.seed))
                    steps = list(ex.steps)
                    for i, m in enumerate(hm):
                        steps[j * len(hm) + i] = Step(m, task.step_features(e, m, d.instruction))
                    cands.append(model.encode([Example(ex.inputs, steps, ex.output, ex.meta)])[0][k])
                cands = torch.stack(cands).flatten(1)                          # (P, Q * d)
                noise = torch.randn(1, cfg.n_query, cfg.d_latent, generator=g) * cfg.latent_temperature
                forced = _sample_block(model, start_prefix(model, [ex], [z_star[:k]]), noise,
                                       cfg.ode_steps, cfg.ode_method, False)[0]
                near = [int((cands - z.flatten()).norm(dim=1).argmin()) == path[j]
                        for z in (free[k] if len(free) > k else forced, forced)]
                right[(scene.hops, j + 1)].append(tuple(near))
    print(f"relay hop blocks nearest the right pad's (chance {1 / task.sim_config.relay_pads:.2f}), "
          f"free / teacher-forced, {'training' if train else 'held-out'} scenes:")
    for (h, j), v in sorted(right.items()):
        a = np.array(v, dtype=float).mean(0)
        print(f"  {h} hop{'s' if h > 1 else ''}, block {j}: {a[0]:.2f} / {a[1]:.2f} (n={len(v)})")
    for family in task.cfg.families:
        _, exs = _first_frames(task, family, n, data_seed, train)
        with torch.no_grad():
            z1 = torch.stack([z[0] for z in model.encode(exs)]).flatten(1)              # (n, Q * d)
            pre = start_prefix(model, exs, [z[:0] for z in model.encode(exs)])
            noise = torch.randn(len(exs), cfg.n_query, cfg.d_latent, generator=g) * cfg.latent_temperature
            zg = _sample_block(model, pre, noise, cfg.ode_steps, cfg.ode_method, False).flatten(1)
        spread = (z1 - z1.mean(0)).norm(dim=1).mean()
        print(f"{family}, block 1 ({exs[0].steps[0].modality}): spread of z*_1 {spread:.2f}, "
              f"generator error {(zg - z1).norm(dim=1).mean():.2f}, generated to the mean "
              f"{(zg - z1.mean(0)).norm(dim=1).mean():.2f}")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--data-seed", type=int, default=HELD_OUT_SEED)
    ap.add_argument("--hops", type=int, default=0,
                    help="relay demos for the hop-block measures (0: skip them)")
    ap.add_argument("--train-scenes", action="store_true",
                    help="take the --hops demos from the training scenes (memorisation check)")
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
    if args.hops and model.cfg.reasoning:
        hop_blocks(model, task, args.hops, args.data_seed, args.train_scenes)


if __name__ == "__main__":
    main()
