"""``unildr-lab reproduce``: every ablation (docs/design.md#variants) and the latent-intervention table,
at toy scale, three seeds (paper §4.3-4.4, App. B.3-B.4).

    runs    = task x variant x seed          (trained once each; aliases share a run)
    rows    = run x intervention             (one evaluation each, on held-out data)
    summary = mean over seeds of per-example correctness, spread = std over seeds

Variants that are the same configuration (``unildr`` = ``cont-unified`` = ``joint`` = ``flow``;
``separate`` = ``cont-separate``) are trained once and reported under every name. Finished
runs and evaluations are never redone: each run folder holds its checkpoint and
``metrics.json``, each evaluation an ``eval-<intervention>.json``, so an interrupted
``reproduce`` continues where it stopped. Outputs (``figures/`` by default):
``results.csv`` / ``results.json`` (one row per task x variant x seed x intervention),
``RESULTS.md`` (every number read from ``results.json``) and one figure per analysis.
"""

from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .checkpoint import atomic_write, write_json
from .seeds import HELD_OUT_SEED, held_out_seed
from .tasks import TOYS
from .variants import INTERVENTIONS, VARIANTS, get_variant

TASKS = TOYS                       # the generated toys: no data to fetch
SEEDS = (0, 1, 2)
EVAL_SEED_OFFSET = HELD_OUT_SEED   # held-out data of run seed s: data seed held_out_seed(s)

# analysis -> (the variants it compares, the one the paper's method is, what the paper reports)
ANALYSES: dict[str, dict] = {
    "baseline": dict(variants=("direct", "unildr"), method="unildr",
                     paper="latent reasoning beats answering directly"),
    "unify": dict(variants=("separate", "unify-image-pointcloud", "unify-image-state",
                            "unify-pointcloud-state", "unildr"), method="unildr",
                  paper="unifying text + image: +11.3% relative over separate encoders (VLM); "
                        "unifying a pair of VLA modalities +1.8-3.0%, all three +6.1%"),
    "encoding": dict(variants=("frozen-separate", "recon-separate", "cont-separate", "recon-unified",
                               "cont-unified"), method="cont-unified",
                     paper="continuation targets beat reconstruction, unified beats separate; "
                           "cont-unified is best"),
    "training": dict(variants=("separate-stage", "joint"), method="joint",
                     paper="joint training: +12.7% relative over separate stages"),
    "generator": dict(variants=("l2", "cosine", "flow"), method="flow",
                      paper="flow matching: +16.3% relative over L2, +21.0% over cosine"),
}
PAPER_INTERVENTIONS = "zeroed -33.7 / -32.0, shuffled -23.7 / -22.0, cross -38.7 / -36.0 points (V*, RLBench)"
METRIC = {"pointer-chase": "accuracy", "tabletop": "success"}
COUNT = {"pointer-chase": "n", "tabletop": "n_rollouts"}      # examples / rollouts evaluated
COUNT_WORD = {"pointer-chase": "held-out examples", "tabletop": "held-out rollouts"}
COLUMNS = ("task", "variant", "run", "seed", "intervention", "metric", "value", "n",
           "train_seed", "eval_seed", "train_seconds", "eval_seconds", "commit")


@dataclass(frozen=True)
class Plan:
    """What one ``reproduce`` call trains and evaluates."""

    tasks: tuple[str, ...] = TASKS
    seeds: tuple[int, ...] = SEEDS
    analyses: tuple[str, ...] = tuple(ANALYSES)
    steps: dict | None = None          # task -> training steps (None: the task's preset)
    eval_n: dict | None = None         # task -> held-out examples / rollouts per evaluation
    intervene: tuple[str, ...] = ("unildr",)   # variants evaluated under every intervention
    model_overrides: dict | None = None  # task -> UniLaDiRConfig fields (tests: a smaller model)
    train_overrides: dict | None = None  # task -> TrainConfig fields (tests: a smaller batch)

    def variants(self, task: str) -> list[str]:
        names: list[str] = []
        for a in self.analyses:
            for v in ANALYSES[a]["variants"]:
                if task in VARIANTS[v].tasks and v not in names:
                    names.append(v)
        return names


QUICK = Plan(seeds=(0,), steps={"pointer-chase": 60, "tabletop": 40},
             eval_n={"pointer-chase": 100, "tabletop": 8})
FULL = Plan(eval_n={"pointer-chase": 500, "tabletop": 50})


def canonical(variant: str) -> str:
    """The first variant (in ``VARIANTS`` order) with the same configuration: the run it shares."""
    want = get_variant(variant).overrides
    return next(v.name for v in VARIANTS.values() if v.overrides == want)


def commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                             cwd=Path(__file__).resolve().parent, timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, cwd=Path(__file__).resolve().parent,
                               timeout=10).stdout.strip()
        return out.stdout.strip() + ("-dirty" if dirty else "") if out.returncode == 0 else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


# --- one job: train a run (if needed) and evaluate it under some interventions ------------------

def _job(task: str, run: str, seed: int, folder: str, steps: int | None, eval_n: int,
         interventions: tuple[str, ...], model_kw: dict, train_kw: dict, threads: int) -> list[dict]:
    """One job on ``threads`` threads; the caller's thread count is restored afterwards (with
    ``--jobs 1`` the job runs in the calling process, whose later runs must not inherit it)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return _run_job(task, run, seed, folder, steps, eval_n, interventions, model_kw, train_kw)
    finally:
        torch.set_num_threads(before)


def _run_job(task: str, run: str, seed: int, folder: str, steps: int | None, eval_n: int,
             interventions: tuple[str, ...], model_kw: dict, train_kw: dict) -> list[dict]:
    from . import runs

    folder_p = Path(folder)
    if not (folder_p / "metrics.json").exists():
        runs.train(task, run, seed, folder_p, steps=steps, progress=False,
                   resume=(folder_p / "trainer.json").exists(), model_overrides=model_kw, **train_kw)
    metrics = json.loads((folder_p / "metrics.json").read_text())
    model, task_obj, _ = runs.load_run(folder_p)
    out = []
    for iv in interventions:
        path = folder_p / f"eval-{iv}-n{eval_n}.json"
        if path.exists():
            res = json.loads(path.read_text())
        else:
            t0 = time.perf_counter()
            kw = {"timing": False} if task == "tabletop" else {}
            res = task_obj.evaluate(model, n=eval_n, data_seed=held_out_seed(seed), intervention=iv,
                                    **kw)
            res = {k: v for k, v in res.items() if k != "correct"}
            res["eval_seconds"] = time.perf_counter() - t0
            write_json(path, res)
        out.append({"task": task, "run": run, "seed": seed, "intervention": iv,
                    "metric": METRIC[task], "value": float(res[METRIC[task]]), "n": int(res[COUNT[task]]),
                    "train_seed": seed, "eval_seed": held_out_seed(seed),
                    "train_seconds": round(float(metrics["train_seconds"]), 2),
                    "eval_seconds": round(float(res["eval_seconds"]), 2),
                    "detail": res.get("by_hops") or res.get("by_task") or {}})
    return out


def reproduce(plan: Plan, runs_dir: Path, out_dir: Path, jobs: int = 1, progress: bool = True,
              command: str = "unildr-lab reproduce") -> dict:
    """Train and evaluate everything in ``plan``; write the results and figures; return the results."""
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    code = commit()          # the code this invocation runs (read now: later edits do not count)
    runs_dir, out_dir = Path(runs_dir), Path(out_dir)
    todo = []
    for task in plan.tasks:
        runs_needed = {canonical(v) for v in plan.variants(task)}
        wants_iv = {canonical(v) for v in plan.intervene}
        for run in sorted(runs_needed):
            ivs = INTERVENTIONS if (run in wants_iv and run != "direct") else ("intact",)
            for seed in plan.seeds:
                steps = (plan.steps or {}).get(task)
                n = (plan.eval_n or {}).get(task, 100)
                todo.append((task, run, seed, str(runs_dir / task / run / f"seed{seed}"), steps, n, ivs,
                             (plan.model_overrides or {}).get(task, {}),
                             (plan.train_overrides or {}).get(task, {})))
    threads = max(1, (os.cpu_count() or 1) // jobs)
    trained = sum(not (Path(j[3]) / "metrics.json").exists() for j in todo)
    rows: list[dict] = []
    bar = tqdm(total=len(todo), desc="reproduce", disable=not progress)
    if jobs == 1:
        for j in todo:
            rows += _job(*j, threads)
            bar.update()
    else:
        with ProcessPoolExecutor(jobs) as pool:
            for fut in as_completed([pool.submit(_job, *j, threads) for j in todo]):
                rows += fut.result()
                bar.update()
    bar.close()
    results = _expand(plan, rows)
    meta = {"command": command, "commit": code, "wall_seconds": round(time.perf_counter() - t0, 1),
            "runs_trained": trained, "runs_total": len(todo),
            "plan": {"tasks": list(plan.tasks), "seeds": list(plan.seeds), "analyses": list(plan.analyses),
                     "steps": plan.steps, "eval_n": plan.eval_n}}
    write_results(results, meta, out_dir)
    return {"rows": results, "meta": meta}


def _expand(plan: Plan, rows: list[dict]) -> list[dict]:
    """One row per requested variant name (aliases repeat the shared run's numbers)."""
    by_run: dict[tuple, list[dict]] = {}
    for r in rows:
        by_run.setdefault((r["task"], r["run"]), []).append(r)
    out = []
    for task in plan.tasks:
        for v in plan.variants(task):
            for r in sorted(by_run.get((task, canonical(v)), []),
                            key=lambda r: (r["seed"], INTERVENTIONS.index(r["intervention"]))):
                out.append({"variant": v, **r})
    return out


# --- aggregation ------------------------------------------------------------------------------

def summarise(rows: list[dict], task: str, variant: str, intervention: str = "intact") -> dict | None:
    """Mean and std over seeds of the metric (each seed's value is a mean over its examples)."""
    key = (task, variant, intervention)
    vals = [r["value"] for r in rows if (r["task"], r["variant"], r["intervention"]) == key]
    if not vals:
        return None
    seeds = [r["seed"] for r in rows if (r["task"], r["variant"], r["intervention"]) == key]
    return {"mean": float(np.mean(vals)), "std": float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0,
            "seeds": len(vals), "values": [v for _, v in sorted(zip(seeds, vals, strict=True))]}


def _fmt(s: dict | None, per_seed: bool = False) -> str:
    if s is None:
        return "—"
    text = f"{s['mean']:.3f} ± {s['std']:.3f}"
    if per_seed and len(s.get("values", ())) > 1:
        text += " (" + " / ".join(f"{v:.2f}" for v in s["values"]) + ")"
    return text


def verdict(method: dict | None, other: dict | None) -> str:
    """How the toy's method compares with another variant: by the mean, and whether the gap
    exceeds the larger spread over seeds; with the gap relative to the variant's mean (the
    paper reports relative gains, e.g. +16.3 % for flow over L2). With one seed there is no
    spread to compare the gap with, so no gap is called agreement."""
    if method is None or other is None:
        return "—"
    gap = method["mean"] - other["mean"]
    spread = max(method["std"], other["std"])
    rel = f", {100 * gap / other['mean']:+.1f}% relative" if other["mean"] > 0 else ""
    if gap > 0 and min(method.get("seeds", 2), other.get("seeds", 2)) < 2:
        return f"same direction, one seed: no spread to judge it by ({gap:+.3f}{rel})"
    if gap > spread:
        return f"agrees ({gap:+.3f}{rel})"
    if gap > 0:
        return f"same direction, within the seed spread ({gap:+.3f}{rel})"
    return f"does not agree ({gap:+.3f}{rel})"


def results_markdown(rows: list[dict], meta: dict) -> str:
    tasks = meta["plan"]["tasks"]
    lines = ["# Toy-scale reproduction of the paper's analyses", "",
             "Written by `unildr-lab reproduce`; every number below is read from `results.json`.", "",
             f"- command: `{meta.get('command', 'unildr-lab reproduce')}`",
             f"- commit: `{meta['commit']}`; wall time: {meta['wall_seconds']:.0f} s"
             + (f" (this invocation trained {meta['runs_trained']} of {meta['runs_total']} runs; the "
                "others were read from its runs folder)" if meta.get("runs_total") is not None
                and meta["runs_trained"] < meta["runs_total"] else ""),
             "- training steps: " + ", ".join(
                 f"{t}: {(meta['plan'].get('steps') or {}).get(t) or 'the task preset'}" for t in tasks)
             + "; evaluated on " + ", ".join(
                 f"{(meta['plan'].get('eval_n') or {}).get(t, 100)} {COUNT_WORD[t]} ({t})" for t in tasks),
             f"- seeds: {meta['plan']['seeds']} (train seed s, held-out data seed {HELD_OUT_SEED} + s); "
             "mean ± std over seeds of per-example correctness (pointer-chase: answer accuracy; "
             "tabletop: rollout success)",
             "- table cells: mean ± std over seeds (each seed's value in seed order)",
             "- verdict: the method's mean minus the variant's; 'agrees' only when the gap exceeds the "
             "larger std over seeds (never with one seed)"]
    left = [t for t in TASKS if t not in tasks]
    if left:
        lines.append(f"- this run covers {', '.join(tasks)} only; not run: {', '.join(left)}")
    lines.append("")
    for name in meta["plan"]["analyses"]:
        spec = ANALYSES[name]
        lines += [f"## {name}", "", f"Paper: {spec['paper']}.", "",
                  "| variant | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
        for v in spec["variants"]:
            cells = [(_fmt(summarise(rows, t, v), per_seed=True) if t in VARIANTS[v].tasks else "n/a")
                     for t in tasks]
            lines.append(f"| `{v}` | " + " | ".join(cells) + " |")
        lines.append("")
        for t in tasks:
            m = summarise(rows, t, spec["method"])
            for v in spec["variants"]:
                if v == spec["method"] or t not in VARIANTS[v].tasks:
                    continue
                lines.append(f"- {t}: `{spec['method']}` vs `{v}`: {verdict(m, summarise(rows, t, v))}")
        lines.append("")
    lines += ["## latent interventions", "", f"Paper: {PAPER_INTERVENTIONS}.", "",
              "| chain | " + " | ".join(f"{t} | Δ" for t in tasks) + " |", "|---|" + "---|---|" * len(tasks)]
    for iv in INTERVENTIONS:
        cells = []
        for t in tasks:
            s, base = summarise(rows, t, "unildr", iv), summarise(rows, t, "unildr")
            cells += [_fmt(s, per_seed=True), "—" if s is None or base is None or iv == "intact"
                      else f"{s['mean'] - base['mean']:+.3f}"]
        lines.append(f"| {iv} | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


# --- outputs ----------------------------------------------------------------------------------

def write_results(rows: list[dict], meta: dict, out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    flat = [{**{k: r[k] for k in COLUMNS if k in r}, "commit": meta["commit"]} for r in rows]
    full = [{**f, "detail": r.get("detail", {})} for f, r in zip(flat, rows, strict=True)]
    write_json(out_dir / "results.json", {"meta": meta, "columns": list(COLUMNS), "rows": full})
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS)
    w.writeheader()
    w.writerows(flat)
    _write_text(out_dir / "results.csv", buf.getvalue())
    report(out_dir)                                                     # RESULTS.md reads the file


def report(out_dir: Path) -> dict:
    """Rewrite ``RESULTS.md`` and the figures from an existing ``out_dir/results.json`` (no
    training, no evaluation; the stored meta, wall time and commit are kept). The README's and
    ``docs/``'s generated tables are rewritten by the caller (``unildr-lab reproduce``, with
    :func:`unildr_lab.docs_gen.write`)."""
    path = Path(out_dir) / "results.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: run `unildr-lab reproduce` first")
    stored = json.loads(path.read_text())
    _write_text(Path(out_dir) / "RESULTS.md", results_markdown(stored["rows"], stored["meta"]))
    plot_results(stored["rows"], stored["meta"], Path(out_dir))
    return stored


def _write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


FIGURES = {"unify": "ablation_unify.png", "encoding": "ablation_encoding.png",
           "training": "ablation_training.png", "generator": "ablation_generator.png",
           "baseline": "baseline.png"}


def plot_results(rows: list[dict], meta: dict, out_dir: Path) -> list[Path]:
    """One bar chart per analysis (mean ± std over seeds, one panel per task) and the
    intervention chart."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks, written = meta["plan"]["tasks"], []
    panels = [(name, ANALYSES[name]["variants"], "intact") for name in meta["plan"]["analyses"]]
    panels.append(("interventions", INTERVENTIONS, None))
    for name, labels, iv in panels:
        fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.4), squeeze=False)
        for ax, t in zip(axes[0], tasks, strict=True):
            shown = [v for v in labels if iv is None or t in VARIANTS[v].tasks]
            stats = [summarise(rows, t, "unildr", v) if iv is None else summarise(rows, t, v, iv)
                     for v in shown]
            means = [s["mean"] if s else np.nan for s in stats]
            stds = [s["std"] if s else 0 for s in stats]
            best = (ANALYSES.get(name, {}).get("method"), "intact")
            ax.bar(range(len(shown)), means, yerr=stds, capsize=3,
                   color=["C1" if v in best else "C0" for v in shown])
            ax.set_xticks(range(len(shown)), shown, rotation=30, ha="right", fontsize=8)
            ax.set_ylabel(METRIC[t])
            ax.set_ylim(0, 1)
            ax.set_title(t)
        fig.suptitle(f"{name} (mean ± std over {len(meta['plan']['seeds'])} seeds)")
        fig.tight_layout()
        path = out_dir / FIGURES.get(name, f"{name}.png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written
