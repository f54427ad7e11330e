"""The tabletop results: closed-loop success of trained policies, one run per training seed.

    python experiments/tabletop_table.py --jobs 2 --json figures/tabletop.json \
        --unildr data/checkpoints/tabletop/unildr runs/tabletop/unildr-s1 runs/tabletop/unildr-s2 \
        --direct data/checkpoints/tabletop/direct runs/tabletop/direct-s1 runs/tabletop/direct-s2

Each run (its training seed s read from its ``metrics.json``) is evaluated on ``--n`` held-out
rollouts of evaluation seed ``HELD_OUT_SEED + s`` (families in turn; reset seeds never met in
training), ``unildr`` runs also under every latent intervention (applied at every reasoning
update, paper App. B.4); then both policies' decisions per second are timed at batch size 1,
back to back, alternating (the paper's protocol,
:func:`unildr_lab.tasks.tabletop.rollout.control_rate`). Prints markdown tables (mean and
std over the training seeds; per family, the look-up family per hop count, the gap on 2+ hops
per seed) and writes every measurement, with seeds, train seconds and commit, to ``--json``
(``docs/tabletop.md``'s status tables are generated from it, :mod:`unildr_lab.docs_gen`).
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from unildr_lab.seeds import HELD_OUT_SEED

INTERVENTIONS = ("intact", "zeroed", "shuffled", "cross")


def _meta(folder: str) -> dict:
    return json.loads((Path(folder) / "metrics.json").read_text())


def _run(job: tuple[str, str, str, int]) -> dict:
    import torch

    torch.set_num_threads(1)
    from unildr_lab.runs import load_run

    name, folder, intervention, n = job
    meta = _meta(folder)
    seed = int(meta["seed"])
    model, task, _ = load_run(Path(folder))
    task = task.for_config(model.cfg)
    r = task.evaluate(model, n=n, data_seed=HELD_OUT_SEED + seed, intervention=intervention,
                      timing=False)
    return {"policy": name, "run": folder, "train_seed": seed, "intervention": intervention,
            "train_seconds": meta.get("train_seconds"),
            **{k: r[k] for k in ("success", "by_task", "n_by_task", "by_hops", "n_by_hops",
                                 "n_rollouts", "data_seed", "mean_steps", "mean_blocks",
                                 "unchanged", "seconds")}}


def _rates(pairs: list[tuple[str, str]], repeats: int, decisions: int) -> dict[str, list[float]]:
    """Decisions per second of the first run of each policy, alternating, ``repeats`` times."""
    import torch

    torch.set_num_threads(1)
    from unildr_lab.runs import load_run
    from unildr_lab.tasks.tabletop.rollout import control_rate

    loaded = {}
    for name, folder in pairs:
        model, task, _ = load_run(Path(folder))
        loaded[name] = (model, task.for_config(model.cfg))
    out: dict[str, list[float]] = {k: [] for k in loaded}
    for i in range(repeats):
        for k, (model, task) in loaded.items():
            out[k].append(control_rate(model, task, seed=HELD_OUT_SEED + i,
                                       decisions=decisions).decisions_per_second)
    return out


def _ms(values: list[float], digits: int = 2) -> str:
    """Mean ± std over the training seeds (the value alone for one seed)."""
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.{digits}f}"
    return f"{np.mean(values):.{digits}f} ± {np.std(values):.{digits}f}"


def two_plus(row: dict) -> float:
    """Success on the look-up family's rollouts of 2 or more hops (weighted by their counts)."""
    hops = [h for h in row["by_hops"] if int(h) >= 2]
    n = sum(row["n_by_hops"][h] for h in hops)
    return sum(row["by_hops"][h] * row["n_by_hops"][h] for h in hops) / n if n else float("nan")


def markdown(stored: dict) -> str:
    """The tables of a stored result (``--json``), as ``docs/tabletop.md`` shows them."""
    rows = stored["rows"]
    fams = list(rows[0]["by_task"])
    hops = sorted({h for r in rows for h in r["by_hops"]}, key=int)
    seeds = sorted({r["train_seed"] for r in rows})
    spread = "mean ± std over the seeds" if len(seeds) > 1 else "one training seed, so no spread yet"
    out = [f"Training seeds {seeds}; {rows[0]['n_rollouts']} held-out rollouts per run and "
           f"condition (evaluation seed {HELD_OUT_SEED} + training seed); {spread}.",
           "", "| policy | success | " + " | ".join(fams) + " | relay by hops "
           + " / ".join(hops) + " | train seconds |", "|---" * (len(fams) + 4) + "|"]
    for name in ("unildr", "direct"):
        for iv in INTERVENTIONS:
            sel = [r for r in rows if r["policy"] == name and r["intervention"] == iv]
            if not sel:
                continue
            label = name if iv == "intact" else f"{name}, {iv} chain"
            by_h = " / ".join(_ms([r["by_hops"].get(h, np.nan) for r in sel]) for h in hops)
            secs = _ms([r["train_seconds"] for r in sel], digits=0) if iv == "intact" else ""
            out.append(f"| {label} | {_ms([r['success'] for r in sel])} | "
                       + " | ".join(_ms([r["by_task"][f] for r in sel]) for f in fams)
                       + f" | {by_h} | {secs} |")
    gaps = [f"seed {s}: {g:+.0f}" for s, g in two_plus_gaps(rows).items()]
    if gaps:
        out += ["", "Relay, 2+ hops, `unildr` minus `direct` (points): " + ", ".join(gaps) + "."]
    rates = stored.get("decisions_per_second")
    if rates and "unildr" in rates and "direct" in rates:
        ratio = [u / d for u, d in zip(rates["unildr"], rates["direct"], strict=True)]
        out += ["", f"Decisions per second at batch size 1 (one thread): `unildr` "
                f"{_ms(rates['unildr'])}, `direct` {_ms(rates['direct'])}, ratio {_ms(ratio)}."]
    return "\n".join(out)


def _by_seed(rows: list[dict], policy: str, intervention: str = "intact") -> dict[int, dict]:
    """Training seed -> the row of ``policy`` under ``intervention``."""
    return {r["train_seed"]: r for r in rows if r["policy"] == policy and r["intervention"] == intervention}


def two_plus_gaps(rows: list[dict]) -> dict[int, float]:
    """Training seed -> `unildr` minus `direct` on 2+ hops, in points (seeds with both policies)."""
    u, d = _by_seed(rows, "unildr"), _by_seed(rows, "direct")
    return {s: 100 * (two_plus(u[s]) - two_plus(d[s])) for s in sorted(u.keys() & d.keys())}


def _signed(values: list[float]) -> str:
    """A gap in points, signed: mean ± std over the seeds (the value alone for one seed)."""
    if len(values) == 1:
        return f"{values[0]:+.0f}"
    return f"{np.mean(values):+.0f} ± {np.std(values):.0f}" if values else "-"


GAP_TARGET = 25     # points on 2+ hops by which the latent policy should beat `direct` (issue 20)
SEED_GAP_TARGET = 10  # ... and at every training seed at least this many


def headline(stored: dict) -> str:
    """One paragraph for the README: both policies' success, the 2+ hop gap, the zeroed chain's
    cost, and whether the look-up claim holds, from a stored result."""
    rows = stored["rows"]
    seeds = sorted({r["train_seed"] for r in rows})
    u, d, z = _by_seed(rows, "unildr"), _by_seed(rows, "direct"), _by_seed(rows, "unildr", "zeroed")
    gap = list(two_plus_gaps(rows).values())
    cost = [100 * (u[s]["success"] - z[s]["success"]) for s in sorted(u.keys() & z.keys())]
    holds = bool(gap) and np.mean(gap) >= GAP_TARGET and min(gap) >= SEED_GAP_TARGET
    verdict = ("the latent policy does the relay look-ups that `direct` cannot" if holds else
               f"the method's claim on this toy (`unildr` ahead by {GAP_TARGET}+ points on 2+ hops, "
               f"{SEED_GAP_TARGET}+ at every seed) does not hold yet")
    spread = "mean ± std over the seeds" if len(seeds) > 1 else "one seed"
    text = (f"**tabletop** (training seeds {seeds}, {rows[0]['n_rollouts']} held-out rollouts each, "
            f"{spread}): `unildr` succeeds in {_ms([r['success'] for r in u.values()])}, `direct` in "
            f"{_ms([r['success'] for r in d.values()])}; on relay scenes of 2+ hops `unildr` − `direct` is "
            f"{_signed(gap)} points")
    if cost:
        text += f", and zeroing its chain costs `unildr` {_ms(cost, digits=0)} points"
    return text + f". So {verdict}: [docs/tabletop.md](docs/tabletop.md)."


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--unildr", nargs="+", default=["data/checkpoints/tabletop/unildr"])
    ap.add_argument("--direct", nargs="+", default=["data/checkpoints/tabletop/direct"])
    ap.add_argument("--n", type=int, default=300, help="rollouts per run and condition")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--rate-repeats", type=int, default=3)
    ap.add_argument("--rate-decisions", type=int, default=160)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    jobs = [("direct", f, "intact", args.n) for f in args.direct]
    jobs += [("unildr", f, iv, args.n) for f in args.unildr for iv in INTERVENTIONS]
    t0 = time.perf_counter()
    if args.jobs > 1:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            rows = list(pool.map(_run, jobs))
    else:
        rows = [_run(job) for job in jobs]
    rates = _rates([("unildr", args.unildr[0]), ("direct", args.direct[0])], args.rate_repeats,
                   args.rate_decisions) if args.rate_repeats else {}
    from unildr_lab.reproduce import commit  # short hash, -dirty for uncommitted changes

    stored = {"rows": rows, "decisions_per_second": rates, "n": args.n, "commit": commit(),
              "wall_seconds": time.perf_counter() - t0,
              "command": "python experiments/tabletop_table.py " + " ".join(argv or [])}
    print(markdown(stored))
    print(f"\nwall time {stored['wall_seconds']:.0f} s")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(stored, indent=1) + "\n")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
