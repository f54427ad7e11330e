"""Learning curve of one run on held-out data: accuracy (pointer-chase) or rollout success
(tabletop) by hop count every few steps.

    python experiments/curve.py --variant direct --steps 1500 --every 250 \\
        t.grid=3 t.n_colours=6 t.distinct_colours=false t.max_hops=1 r.batch_size=64
    python experiments/curve.py --task tabletop --steps 4000 --every 500 --n 150 --seed 1 m.num_layers=2

``t.FIELD=V`` sets a field of the task config, ``m.FIELD=V`` of the model preset,
``r.FIELD=V`` of the ``TrainConfig`` preset (values are read as JSON where they parse, e.g.
``true``, ``3``, ``0.003``). One line per evaluation: step, the metric (by family too on
tabletop), by hops, seconds and the last logged losses. The evaluations do not change the
training (the trainer restores the RNG), so ``--out DIR`` keeps a run that is the preset's own
with those fields. This is how the lab notes' learning curves were made.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from unildr_lab import runs
from unildr_lab.tasks import get_task


def parse_fields(items: list[str]) -> tuple[dict, dict, dict]:
    groups: dict[str, dict] = {"t": {}, "m": {}, "r": {}}
    for item in items:
        key, sep, raw = item.partition("=")
        prefix, dot, name = key.partition(".")
        if not sep or not dot or prefix not in groups or not name:
            raise SystemExit(f"expected t.FIELD=V, m.FIELD=V or r.FIELD=V, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        groups[prefix][name] = value
    return groups["t"], groups["m"], groups["r"]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="pointer-chase", choices=("pointer-chase", "tabletop"))
    ap.add_argument("--variant", default="unildr")
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--every", type=int, default=250, help="evaluate every this many steps")
    ap.add_argument("--n", type=int, default=200, help="held-out examples per evaluation")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="keep the run in this folder (default: not saved)")
    ap.add_argument("fields", nargs="*", help="t.FIELD=V, m.FIELD=V, r.FIELD=V")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    task_kw, model_kw, train_kw = parse_fields(args.fields)
    task = get_task(args.task, **task_kw)
    metric = "success" if args.task == "tabletop" else "accuracy"
    t0 = time.perf_counter()

    def show(trainer) -> None:
        rec = trainer.result.evals[-1]
        last = trainer.result.history[-1] if trainer.result.history else {}
        losses = {k: round(v, 4) for k, v in last.items() if k in ("cont", "out", "stop", "diff")}
        hops = {k: round(v, 2) for k, v in rec["by_hops"].items()}
        tasks = {k: round(v, 2) for k, v in rec.get("by_task", {}).items()}
        print(f"step {rec['step']:5d}  {metric} {rec[metric]:.3f}  {f'by family {tasks}  ' if tasks else ''}"
              f"by hops {hops}  {time.perf_counter() - t0:6.0f} s  {losses}", flush=True)

    runs.train(args.task, args.variant, args.seed, args.out, steps=args.steps, progress=False,
               task=task, eval_n=args.n, eval_every=args.every, model_overrides=model_kw,
               on_eval=show, **train_kw)


if __name__ == "__main__":
    main()
