"""The tabletop results table: closed-loop success of the shipped policies on held-out scenes.

    python experiments/tabletop_table.py --jobs 2 --json figures/tabletop.json

For each evaluation seed (default 10000, 10001, 10002: held-out reset seeds, never a training
scene) it runs ``n`` rollouts (families in turn) of ``direct`` (intact) and of ``unildr``
(intact and each latent intervention, applied at every reasoning update), then times both
policies' decisions per second at batch size 1, back to back, alternating, ``--rate-repeats``
times each (the paper's protocol, :func:`unildr_lab.tasks.tabletop.rollout.control_rate`).
Prints one markdown table per analysis (mean and std over the seeds, per family and
overall) and writes every measurement, with seeds and commit, to ``--json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

CHECKPOINTS = {"direct": "data/checkpoints/tabletop/direct", "unildr": "data/checkpoints/tabletop/unildr"}
INTERVENTIONS = ("intact", "zeroed", "shuffled", "cross")


def _run(job: tuple[str, str, int, str, int]) -> dict:
    import torch

    torch.set_num_threads(1)
    from unildr_lab.runs import load_run

    name, folder, data_seed, intervention, n = job
    model, task, _ = load_run(Path(folder))
    r = task.evaluate(model, n=n, data_seed=data_seed, intervention=intervention, timing=False)
    return {"model": name, "data_seed": data_seed, "intervention": intervention,
            **{k: r[k] for k in ("success", "by_task", "n_rollouts", "mean_steps", "mean_blocks",
                                 "unchanged", "seconds")}}


def _rates(folders: dict[str, str], repeats: int, decisions: int) -> dict[str, list[float]]:
    import torch

    torch.set_num_threads(1)
    from unildr_lab.runs import load_run
    from unildr_lab.tasks.tabletop.rollout import control_rate

    loaded = {k: load_run(Path(f)) for k, f in folders.items()}
    out: dict[str, list[float]] = {k: [] for k in folders}
    for i in range(repeats):
        for k, (model, task, _) in loaded.items():
            rate = control_rate(model, task, seed=10_000 + i, decisions=decisions)
            out[k].append(rate.decisions_per_second)
    return out


def _mean_std(values: list[float]) -> str:
    return f"{np.mean(values):.2f} ± {np.std(values):.2f}"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[10_000, 10_001, 10_002])
    ap.add_argument("--n", type=int, default=100, help="rollouts per evaluation seed")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--rate-repeats", type=int, default=3)
    ap.add_argument("--rate-decisions", type=int, default=160)
    ap.add_argument("--direct", default=CHECKPOINTS["direct"])
    ap.add_argument("--unildr", default=CHECKPOINTS["unildr"])
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    folders = {"direct": args.direct, "unildr": args.unildr}
    jobs = [("direct", folders["direct"], s, "intact", args.n) for s in args.seeds]
    jobs += [("unildr", folders["unildr"], s, iv, args.n) for s in args.seeds for iv in INTERVENTIONS]
    t0 = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            rows = list(pool.map(_run, jobs))
    else:
        rows = [_run(job) for job in jobs]
    rates = _rates(folders, args.rate_repeats, args.rate_decisions)
    wall = time.perf_counter() - t0

    families = list(rows[0]["by_task"])
    print(f"## Success on held-out scenes (n = {args.n} rollouts per seed, seeds {args.seeds})\n")
    print("| policy | " + " | ".join(families) + " | overall |")
    print("|---" * (len(families) + 2) + "|")
    for name, iv in [("direct", "intact")] + [("unildr", iv) for iv in INTERVENTIONS]:
        sel = [r for r in rows if r["model"] == name and r["intervention"] == iv]
        label = name if iv == "intact" else f"unildr, {iv} chain"
        cells = [_mean_std([r["by_task"][f] for r in sel]) for f in families]
        print(f"| {label} | " + " | ".join(cells) + f" | {_mean_std([r['success'] for r in sel])} |")
    ratio = [u / d for u, d in zip(rates["unildr"], rates["direct"], strict=True)]
    print(f"\n## Decisions per second (batch 1, {args.rate_decisions} timed decisions, "
          f"{args.rate_repeats} alternating repeats)\n")
    print(f"direct {_mean_std(rates['direct'])}, unildr {_mean_std(rates['unildr'])}, "
          f"ratio unildr / direct {_mean_std(ratio)}")
    print(f"\nwall time {wall:.0f} s")
    if args.json:
        try:
            commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                                    check=True).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            commit = "unknown"
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": rows, "decisions_per_second": rates, "ratio": ratio,
                                         "seeds": args.seeds, "n": args.n, "commit": commit,
                                         "wall_seconds": wall, "checkpoints": folders}, indent=1))


if __name__ == "__main__":
    main()
