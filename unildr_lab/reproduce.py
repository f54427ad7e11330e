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

Runs of a task that take their first steps alike (:mod:`unildr_lab.shared_prefix`) train them
once per seed, into ``RUNS/TASK/prefix-HOST/seedS``, and each continues from a copy of that
checkpoint; the pool starts a group's runs once its prefix is trained (:func:`_schedule`).
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from functools import partial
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
         interventions: tuple[str, ...], model_kw: dict, train_kw: dict, prefix: str | None,
         threads: int) -> list[dict]:
    """One job on ``threads`` threads; the caller's thread count is restored afterwards (with
    ``--jobs 1`` the job runs in the calling process, whose later runs must not inherit it)."""
    return _on_threads(threads, _run_job, task, run, seed, folder, steps, eval_n, interventions,
                       model_kw, train_kw, prefix)


def _on_threads(threads: int, fn, *args):
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return fn(*args)
    finally:
        torch.set_num_threads(before)


def _prefix_job(task: str, host: str, seed: int, folder: str, n: int, steps: int | None,
                model_kw: dict, train_kw: dict, threads: int) -> list[dict]:
    """The first ``n`` steps of a group of runs that share them, trained once as run ``host``
    stopped at ``n`` (:mod:`.shared_prefix`)."""
    from . import runs

    folder_p = Path(folder)
    if not (folder_p / "metrics.json").exists():
        _on_threads(threads, partial(runs.train, task, host, seed, folder_p, steps=steps, progress=False,
                                     resume=(folder_p / "trainer.json").exists(), stop_at=n,
                                     model_overrides=model_kw, **train_kw))
    return []


def _run_job(task: str, run: str, seed: int, folder: str, steps: int | None, eval_n: int,
             interventions: tuple[str, ...], model_kw: dict, train_kw: dict,
             prefix: str | None = None) -> list[dict]:
    from . import runs
    from .shared_prefix import fork

    folder_p = Path(folder)
    if (folder_p / "metrics.json").exists():      # finished: reused, if it is this run
        runs.check_finished(folder_p, task, run, seed, steps=steps, model_overrides=model_kw, **train_kw)
    else:                                         # a checkpoint of another run is refused on resume
        started = (folder_p / "trainer.json").exists()
        if prefix is not None and not started:    # the first steps, from the group's shared prefix
            fork(task, Path(prefix), run, seed, folder_p, steps=steps, model_overrides=model_kw, **train_kw)
            started = True
        runs.train(task, run, seed, folder_p, steps=steps, progress=False,
                   resume=started, model_overrides=model_kw, **train_kw)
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
    todo, prefixes = [], []
    for task in plan.tasks:
        runs_needed = {canonical(v) for v in plan.variants(task)}
        wants_iv = {canonical(v) for v in plan.intervene}
        steps = (plan.steps or {}).get(task)
        model_kw = (plan.model_overrides or {}).get(task, {})
        train_kw = (plan.train_overrides or {}).get(task, {})
        host, n, members = prefix_group(task, [v for v in VARIANTS if v in runs_needed], steps,
                                        model_kw, train_kw)
        for seed in plan.seeds:
            shared = str(runs_dir / task / f"prefix-{host}" / f"seed{seed}") if members else None
            if shared is not None:
                prefixes.append((task, host, seed, shared, n, steps, model_kw, train_kw))
            for run in sorted(runs_needed):
                ivs = INTERVENTIONS if (run in wants_iv and run != "direct") else ("intact",)
                todo.append((task, run, seed, str(runs_dir / task / run / f"seed{seed}"), steps,
                             (plan.eval_n or {}).get(task, 100), ivs, model_kw, train_kw,
                             shared if run in members else None))
    todo = longest_first(todo)
    threads = max(1, (os.cpu_count() or 1) // jobs)
    trained = sum(not (Path(j[3]) / "metrics.json").exists() for j in todo)
    rows: list[dict] = []
    bar = tqdm(total=len(todo), desc="reproduce", disable=not progress)
    for out in _schedule(prefixes, todo, jobs, threads):
        rows += out
        bar.update()
    bar.close()
    results = _expand(plan, rows)
    meta = {"command": command, "commit": code, "wall_seconds": round(time.perf_counter() - t0, 1),
            "runs_trained": trained, "runs_total": len(todo),
            "plan": {"tasks": list(plan.tasks), "seeds": list(plan.seeds), "analyses": list(plan.analyses),
                     "steps": plan.steps, "eval_n": plan.eval_n}}
    write_results(results, meta, out_dir)
    return {"rows": results, "meta": meta}


def prefix_group(task: str, run_names: list[str], steps: int | None, model_kw: dict,
                 train_kw: dict) -> tuple[str | None, int, set[str]]:
    """``(host, N, members)``: the runs of a task that share their first N steps with ``host``
    (:func:`.shared_prefix.shared_steps`), host included; ``(None, 0, set())`` when none do."""
    from .shared_prefix import shared_steps
    from .tasks import get_task

    t = get_task(task)
    for host in run_names:
        pairs = {r: shared_steps(t, host, r, steps, model_kw, **train_kw) for r in run_names if r != host}
        n = max(pairs.values(), default=0)
        if n:
            return host, n, {host} | {r for r, k in pairs.items() if k == n}
    return None, 0, set()


ENTRY_POLL = 10.0      # seconds between looks at a frame cache entry another job is writing


def _cold_cache(task: str) -> str | None:
    """The frame cache entry ``task``'s runs train from, while it is not yet on disk; None for a
    task without one (pointer-chase), with the cache off, or once it is written."""
    if task != "tabletop":
        return None
    from .tasks import get_task
    from .tasks.tabletop.training_data import cache_entry

    path = cache_entry(get_task(task))
    return None if path is None or path.exists() else str(path)


def _schedule(prefixes: list[tuple], todo: list[tuple], jobs: int, threads: int):
    """Run the prefix jobs and the run jobs, ``jobs`` at a time, yielding each run job's rows as
    it ends. A job whose run starts from a shared prefix (its last field) waits for that prefix;
    while a running job encodes a frame cache entry, another job that would encode the same one
    waits until it is written (every job of a task trains from one entry: the first fills it
    early in its run, and two encoding it side by side would each spend the time); every other
    job may start at once. Free slots take the first ready job in the order given: the
    prefixes first (each unblocks its group), then ``todo``'s (:func:`longest_first`)."""
    def needs(j) -> str | None:
        shared, folder = j[-1], Path(j[3])
        if shared is None or (folder / "metrics.json").exists() or (folder / "trainer.json").exists():
            return None                           # no prefix, or the run has its own checkpoint
        return shared

    cold = {task: _cold_cache(task) for task in {j[0] for j in todo}}

    def encodes(w) -> str | None:              # the cold entry this job would encode, if any
        entry = cold.get(w[1][0])
        if entry is None or (Path(w[1][3]) / "metrics.json").exists() or Path(entry).exists():
            return None
        return entry
    waiting = [("prefix", p) for p in prefixes
               if any(needs(j) == p[3] for j in todo) and not (Path(p[3]) / "metrics.json").exists()]
    blocked = {p[3] for _, p in waiting}
    waiting += [("run", j) for j in todo]
    if jobs == 1:
        for kind, j in waiting:
            out = _prefix_job(*j, threads) if kind == "prefix" else _job(*j, threads)
            if kind == "run":
                yield out
        return
    with ProcessPoolExecutor(jobs) as pool:
        running: dict = {}
        entries: dict = {}                               # running job -> the entry it encodes
        while waiting or running:
            while len(running) < jobs:
                encoding = {e for e in entries.values() if not Path(e).exists()}
                ready = next_ready(waiting, blocked, encoding, needs, encodes)
                if ready is None:
                    break
                waiting.remove(ready)
                kind, j = ready
                fut = pool.submit(_prefix_job if kind == "prefix" else _job, *j, threads)
                running[fut] = ready
                if (entry := encodes(ready)) is not None:
                    entries[fut] = entry
            held = len(running) < jobs and waiting       # a slot idles: look again once in a while
            done, _ = wait(running, timeout=ENTRY_POLL if held else None, return_when=FIRST_COMPLETED)
            for fut in done:
                kind, j = running.pop(fut)
                entry = entries.pop(fut, None)
                if entry is not None and not Path(entry).exists():   # it could not write it (a
                    cold[j[0]] = None                   # read-only disk): no job waits for it
                out = fut.result()
                if kind == "prefix":
                    blocked.discard(j[3])
                else:
                    yield out


def next_ready(waiting: list, blocked: set, encoding: set, needs, encodes):
    """The first of ``waiting`` that may start now: not waiting for a prefix still in
    ``blocked``, and not about to encode a frame cache entry in ``encoding`` (one a running job
    encodes and has not yet written)."""
    return next((w for w in waiting if (w[0] == "prefix" or needs(w[1]) not in blocked)
                 and encodes(w) not in encoding), None)


def longest_first(todo: list[tuple]) -> list[tuple]:
    """The jobs in the order the pool starts them: the most training examples first (steps x
    batch size, of the plan or the task's preset), a run that reasons before one that does not
    (``direct`` trains one short pass a step), otherwise in plan order. The pool ends with one
    job running alone while the other slots are idle; started last, the shortest runs keep that
    tail short."""
    from .tasks import get_task

    presets = {}

    def examples_seen(job) -> int:
        task, run, _, _, steps, _, _, _, train_kw, _ = job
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
