"""The kit's thread policy (``unildr_lab.threads``): a tiny-model training step at 1 and 2 torch
threads, on an idle machine and beside CPU-bound background processes.

    OMP_NUM_THREADS=2 .venv/bin/python benchmarks/threads.py [--steps 20] [--busy 1] [--json out.json]

One step = the pointer-chase preset's ``model.loss(batch).total.backward()`` and an AdamW step
(the shipped ``unildr`` run's model size and batch). Times are **wall** seconds per step (the
median of ``--steps`` steps after 3 warm-up steps): the point is the time a learner waits, which
CPU time hides when threads spin on each other. ``--busy N`` starts N processes that spin a
core each (a stand-in for the other work on a shared machine) for the loaded rows, and stops
them afterwards. Start it with ``OMP_NUM_THREADS`` at least 2 so torch's OpenMP pool has two
threads to use.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import time


def _spin(stop) -> None:
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


def step_seconds(threads: int, steps: int) -> float:
    import torch

    from unildr_lab import runs
    from unildr_lab.model import UniLaDiR
    from unildr_lab.tasks import get_task

    torch.set_num_threads(threads)
    task = get_task("pointer-chase")
    torch.manual_seed(0)
    model = UniLaDiR(runs.model_config(task, "unildr")).train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    batch_size = task.train_preset()["batch_size"]
    times = []
    for step in range(steps + 3):
        batch = task.batch(step, batch_size, 0)
        t = time.perf_counter()
        loss = model.loss(batch).total
        opt.zero_grad()
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t)
    return statistics.median(times[3:])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--busy", type=int, default=1, help="CPU-bound background processes for the loaded rows")
    p.add_argument("--json", default=None, help="also write the rows to this file")
    args = p.parse_args()
    rows = []
    for load in ("idle", "busy"):
        stop, procs = mp.Event(), []
        if load == "busy":
            procs = [mp.Process(target=_spin, args=(stop,), daemon=True) for _ in range(args.busy)]
            for pr in procs:
                pr.start()
            time.sleep(0.5)
        try:
            per = {n: step_seconds(n, args.steps) for n in (1, 2)}
        finally:
            stop.set()
            for pr in procs:
                pr.join(timeout=5)
        rows.append({"load": load if load == "idle" else f"{args.busy} busy process(es)",
                     "1_thread_s": per[1], "2_threads_s": per[2], "ratio_2_over_1": per[2] / per[1]})
    print(f"cores {os.cpu_count()}; OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '(unset)')}; "
          f"pointer-chase unildr training step, wall seconds (median of {args.steps})")
    print(f"{'load':20s} {'1 thread':>9s} {'2 threads':>10s} {'2 / 1':>6s}")
    for r in rows:
        print(f"{r['load']:20s} {r['1_thread_s']:9.4f} {r['2_threads_s']:10.4f} {r['ratio_2_over_1']:6.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"cores": os.cpu_count(), "steps": args.steps, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
