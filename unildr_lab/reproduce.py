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
``RESULTS.md`` (every number read from ``results.json``) and one figure per analysis, all
written by :mod:`unildr_lab.analyses`.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from .analyses import ANALYSES, COUNT, METRIC, write_results
from .checkpoint import write_json
from .seeds import HELD_OUT_SEED, held_out_seed
from .tasks import TOYS
from .variants import INTERVENTIONS, VARIANTS, get_variant

TASKS = TOYS                       # the generated toys: no data to fetch
SEEDS = (0, 1, 2)
EVAL_SEED_OFFSET = HELD_OUT_SEED   # held-out data of run seed s: data seed held_out_seed(s)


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
    if (folder_p / "metrics.json").exists():      # finished: reused, if it is this run
        runs.check_finished(folder_p, task, run, seed, steps=steps, model_overrides=model_kw, **train_kw)
    else:                                         # a checkpoint of another run is refused on resume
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
    todo = longest_first(todo)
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


def longest_first(todo: list[tuple]) -> list[tuple]:
    """The jobs in the order the pool starts them: the most training examples first (steps x
    batch size, of the plan or the task's preset), a run that reasons before one that does not
    (``direct`` trains one short pass a step), otherwise in plan order. The pool ends with one
    job running alone while the other slots are idle; started last, the shortest runs keep that
    tail short."""
    from .tasks import get_task

    presets = {}

    def examples_seen(job) -> int:
        task, run, _, _, steps, _, _, _, train_kw = job
        if task not in presets:
            presets[task] = get_task(task).train_preset()
        preset = {**presets[task], **train_kw}
        return (steps or preset["steps"]) * preset["batch_size"]

    def reasons(job) -> bool:
        return get_variant(job[1]).overrides.get("reasoning", True)

    return sorted(todo, key=lambda j: (-examples_seen(j), not reasons(j)))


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
