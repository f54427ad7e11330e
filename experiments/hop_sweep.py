"""The look-up gap across the hop-count knob: both policies trained and evaluated at each
``relay_hops``, one run per policy, hop count and training seed.

    python experiments/hop_sweep.py --hops 1 2 3 --seeds 0 1 2 --jobs 2 --runs runs/hops \\
        --json figures/hop_sweep.json

Within one training mix (the preset, relays of 1..3 hops) the latent policy's lead over `direct`
is level across hop counts (``docs/tabletop.md``). This asks the other question the knob allows:
as the deepest look-up the task asks for grows, how does the lead grow? At each ``H`` both
policies are the preset's own training (``unildr-lab train --task tabletop --variant V --seed
S``) with ``t.relay_hops=H``: held-out relays of 1..H hops, the chain's ``max_blocks``, the demos,
all follow it. A training hop mix (``relay_hop_weights``, the preset's or ``t.``'s) is carried
to each ``H`` by :func:`unildr_lab.tasks.tabletop.config.carry_hop_weights`: the 1-hop relays
keep their share of the relays.

Run folders are ``RUNS/{policy}-h{H}-s{seed}``. A finished folder is reused only if it holds the
run this would train (:func:`unildr_lab.runs.check_finished`: the same model, train and task
configuration, so one trained by ``curve.py --out`` with the same fields passes); once every
reused folder has passed, the missing ones are trained, one thread per job, longest first. Each
run is then evaluated as ``tabletop_table.py`` does: ``--n`` held-out rollouts at evaluation seed
``HELD_OUT_SEED + s``. Prints the table (mean ± std over the seeds) and writes every row, with
the commit and the command, to ``--json`` (``docs/tabletop.md``'s hop-sweep table is generated
from it).
``t.FIELD=V``, ``m.FIELD=V``, ``r.FIELD=V`` change the task, model or train preset for every run
(the tests' tiny runs); ``--steps`` the step count.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from curve import parse_fields  # noqa: E402  (the sibling scripts' t. / m. / r. fields)
from tabletop_table import _ms, _run, _signed  # noqa: E402  (evaluation and formatting)

POLICIES = ("unildr", "direct")                   # longest first


def folder(runs: Path, policy: str, hops: int, seed: int) -> Path:
    return Path(runs) / f"{policy}-h{hops}-s{seed}"


def _task(hops: int, task_kw: dict):
    from unildr_lab.tasks import get_task
    from unildr_lab.tasks.tabletop.config import PRESET_HOP_WEIGHTS, carry_hop_weights

    weights = task_kw.get("relay_hop_weights", PRESET_HOP_WEIGHTS)
    return get_task("tabletop", **{**task_kw, "relay_hops": hops,
                                   "relay_hop_weights": carry_hop_weights(weights, hops)})


def _finished(job: tuple) -> bool:
    """Whether the job's folder holds its finished run; one of another configuration is refused."""
    from unildr_lab import runs

    policy, hops, seed, out, steps, task_kw, model_kw, train_kw = job
    if not (Path(out) / "metrics.json").exists():
        return False
    runs.check_finished(Path(out), "tabletop", policy, seed, steps=steps, model_overrides=model_kw,
                        task=_task(hops, task_kw), **train_kw)
    return True


def _train(job: tuple) -> None:
    """Train one run of the sweep, on one thread."""
    import torch

    from unildr_lab import runs

    policy, hops, seed, out, steps, task_kw, model_kw, train_kw = job
    torch.set_num_threads(1)
    runs.train("tabletop", policy, seed, Path(out), steps=steps, progress=False,
               task=_task(hops, task_kw), model_overrides=model_kw, **train_kw)


def gaps(rows: list[dict], hops: int) -> dict[int, float]:
    """Training seed -> `unildr` minus `direct` on relay at ``relay_hops=hops``, in points."""
    pick = {(r["policy"], r["train_seed"]): r for r in rows if r["relay_hops"] == hops}
    seeds = sorted({s for p, s in pick if p == "unildr"} & {s for p, s in pick if p == "direct"})
    return {s: 100 * (pick["unildr", s]["by_task"]["relay"] - pick["direct", s]["by_task"]["relay"])
            for s in seeds}


def markdown(stored: dict) -> str:
    """The sweep's table, as ``docs/tabletop.md`` shows it."""
    rows = stored["rows"]
    knob = sorted({r["relay_hops"] for r in rows})
    seeds = sorted({r["train_seed"] for r in rows})
    out = [f"Training seeds {seeds}; {rows[0]['n_rollouts']} held-out rollouts per run (evaluation "
           f"seed {stored['held_out_seed']} + training seed); mean ± std over the seeds.", "",
           "| `relay_hops` | policy | success | relay | relay by hops |", "|---|---|---|---|---|"]
    for h in knob:
        for policy in POLICIES:
            sel = [r for r in rows if r["relay_hops"] == h and r["policy"] == policy]
            if not sel:
                continue
            by_h = " / ".join(_ms([r["by_hops"].get(str(k), np.nan) for r in sel]) for k in range(1, h + 1))
            out.append(f"| {h} | {policy} | {_ms([r['success'] for r in sel])} | "
                       f"{_ms([r['by_task']['relay'] for r in sel])} | {by_h} |")
    lines = []
    for h in knob:
        g = gaps(rows, h)
        if g:
            per = ", ".join(f"seed {s}: {v:+.0f}" for s, v in g.items())
            lines.append(f"`relay_hops={h}`: {_signed(list(g.values()))} ({per})")
    if lines:
        out += ["", "Relay, `unildr` minus `direct` (points): " + "; ".join(lines) + "."]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hops", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--runs", type=Path, default=Path("runs/hops"))
    ap.add_argument("--n", type=int, default=300, help="held-out rollouts per run")
    ap.add_argument("--steps", type=int, default=None, help="training steps (default: the preset's)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("fields", nargs="*", help="t.FIELD=V, m.FIELD=V, r.FIELD=V")
    args = ap.parse_args(argv)
    task_kw, model_kw, train_kw = parse_fields(args.fields)
    if "relay_hops" in task_kw:
        raise SystemExit("the hop count is --hops, not t.relay_hops")
    from unildr_lab.seeds import HELD_OUT_SEED

    plan = [(p, h, s) for p in POLICIES for h in sorted(args.hops, reverse=True) for s in args.seeds]
    t0 = time.perf_counter()
    train_jobs = [(p, h, s, str(folder(args.runs, p, h, s)), args.steps, task_kw, model_kw, train_kw)
                  for p, h, s in plan]
    eval_jobs = [(p, str(folder(args.runs, p, h, s)), "intact", args.n) for p, h, s in plan]
    todo = [job for job in train_jobs if not _finished(job)]      # every reused folder checked first
    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            list(pool.map(_train, todo))
            rows = list(pool.map(_run, eval_jobs))
    else:
        for job in todo:
            _train(job)
        rows = [_run(job) for job in eval_jobs]
    for row, (_, h, _) in zip(rows, plan, strict=True):
        row["relay_hops"] = h
    from unildr_lab.reproduce import commit  # short hash, -dirty for uncommitted changes

    stored = {"rows": rows, "held_out_seed": HELD_OUT_SEED, "n": args.n, "commit": commit(),
              "trained": len(todo), "reused": len(plan) - len(todo),
              "wall_seconds": time.perf_counter() - t0,
              "command": "python experiments/hop_sweep.py " + " ".join(argv or [])}
    print(markdown(stored))
    print(f"\n{stored['trained']} runs trained, {stored['reused']} reused; wall time "
          f"{stored['wall_seconds']:.0f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(stored, indent=1) + "\n")


if __name__ == "__main__":
    main(sys.argv[1:])
