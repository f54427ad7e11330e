"""What the notebooks share: the mode, the folders, the thread policy and ``load_or_train``.

Importing this module applies the kit's thread policy (:func:`unildr_lab.threads.set_default`:
one torch thread for the tiny models unless ``UNILDR_THREADS`` or ``OMP_NUM_THREADS`` says
otherwise).

* ``FAST``: ``UNILDR_FAST=1`` (CI, ``make test``): shipped checkpoints and committed result
  files wherever they exist, a few throwaway steps only where nothing is shipped;
* ``ROOT``: the repository; ``CKPT``: its shipped checkpoints; ``RUNS``: your own runs
  (git-ignored); ``FIG``: where the notebooks write figures, ``figures/nb/`` (git-ignored, so
  executing a notebook never changes a tracked file).

:func:`load_or_train` is the one "load the shipped checkpoint, or train" block of every
notebook: it loads ``data/checkpoints/<task>/<variant>`` when shipped, else a finished run of
yours under ``runs/<task>/<variant>``, else trains (in fast mode a short **smoke run**, said so;
otherwise the task's preset, after printing an estimated time, with a progress bar, resumable).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from . import threads

threads.set_default()

FAST = os.environ.get("UNILDR_FAST", "0") == "1"
ROOT = Path(__file__).resolve().parents[1]
CKPT = ROOT / "data" / "checkpoints"
RUNS = ROOT / "runs"
FIG = ROOT / "figures" / "nb"
FIG.mkdir(parents=True, exist_ok=True)


def shipped(task_name: str | None = None) -> list[tuple[str, str]]:
    """``(task, variant)`` of every checkpoint shipped under ``data/checkpoints/``."""
    found = sorted((p.parent.parent.name, p.parent.name) for p in CKPT.glob("*/*/model.safetensors"))
    return [tv for tv in found if task_name is None or tv[0] == task_name]


def read_json(path) -> dict:
    return json.loads(Path(path).read_text())


@dataclass
class Loaded:
    """What :func:`load_or_train` returns: the model, its task, where it came from."""

    model: object
    task: object
    source: str                 # "shipped", "your run", "smoke run" or "trained here"
    folder: Path | None
    steps: int
    seconds: float | None = None                 # training time of the run (its metrics.json)
    metrics: dict = field(default_factory=dict)  # the run's metrics.json (without history)

    @property
    def is_result(self) -> bool:
        """False for a smoke run: its numbers show the pipeline, not the method."""
        return self.source != "smoke run"

    @property
    def note(self) -> str:
        where = f" ({_rel(self.folder)})" if self.folder else ""
        if self.source == "smoke run":
            return f"smoke run: {self.steps} steps, trained here{where}; NOT a result"
        secs = f", {self.seconds:.0f} s of training" if self.seconds else ""
        return f"{self.source}{where}: {self.steps} steps{secs}"

    def __iter__(self):          # model, task = load_or_train(...)
        return iter((self.model, self.task))


def _rel(p: Path) -> str:
    try:
        return str(Path(p).resolve().relative_to(ROOT))
    except ValueError:
        return str(p)


def _finished(folder: Path) -> bool:
    """A run written by ``runs.train`` that reached its last step."""
    if not (folder / "model.safetensors").is_file() or not (folder / "metrics.json").is_file():
        return False
    cfg = read_json(folder / "config.json")
    return cfg.get("step") == cfg.get("train", {}).get("steps", cfg.get("step"))


def _from_folder(folder: Path, source: str) -> Loaded:
    from . import runs

    model, task, cfg_json = runs.load_run(folder)
    metrics = read_json(folder / "metrics.json") if (folder / "metrics.json").is_file() else {}
    metrics = {k: v for k, v in metrics.items() if k != "history"}
    return Loaded(model, task, source, folder, int(cfg_json.get("step", 0)),
                  metrics.get("train_seconds"), metrics)


def estimate_seconds(task_name: str, variant: str, steps: int) -> tuple[float | None, str]:
    """An estimate of training ``steps`` steps: from a shipped or finished run's metrics.json
    (its seconds per step, same task; the same variant, else ``unildr``) scaled to ``steps``;
    ``(None, why)`` without one."""
    # the same variant first, then the method (a reasoning variant costs about what unildr costs;
    # direct, without a chain, is far cheaper and only stands in for itself)
    others = [f for f in sorted((CKPT / task_name).glob("*"))
              if f.name not in (variant, "unildr", "direct")]
    candidates = [CKPT / task_name / variant, RUNS / task_name / variant, CKPT / task_name / "unildr",
                  *others]
    if variant == "direct":
        candidates.append(CKPT / task_name / "direct")
    for folder in candidates:
        m = folder / "metrics.json"
        if m.is_file():
            d = read_json(m)
            if d.get("steps") and d.get("train_seconds"):
                per = d["train_seconds"] / d["steps"]
                th = d.get("machine", {}).get("threads", "?")
                return per * steps, (f"{per:.2f} s/step measured by {_rel(folder)} "
                                     f"({th} thread(s)); a busy machine is slower")
    return None, "no measured run of this task to estimate from"


def load_or_train(task_name: str, variant: str, *, seed: int = 0, task=None,
                  smoke_steps: int = 30, smoke: dict | None = None, steps: int | None = None,
                  model_overrides: dict | None = None, shipped_only: bool = True,
                  **train_kw) -> Loaded:
    """The shipped checkpoint of ``task_name`` / ``variant`` if there is one; else a finished run
    under ``runs/<task>/<variant>``; else train one.

    Training in fast mode is a smoke run of ``smoke_steps`` steps (``smoke``: extra train
    fields such as a smaller batch; nothing written); otherwise ``steps`` (default: the task's
    preset) into ``runs/<task>/<variant>``, resuming a partial run there, with an estimated time
    printed first and a progress bar. ``shipped_only=False`` skips the shipped checkpoint
    (to train your own)."""
    from . import runs
    from .tasks import get_task

    for folder, source in ((CKPT / task_name / variant, "shipped"), (RUNS / task_name / variant, "your run")):
        if (source == "shipped" and not shipped_only) or not (folder / "model.safetensors").is_file():
            continue
        if source == "shipped" or _finished(folder):
            return _from_folder(folder, source)
    task = task or get_task(task_name)
    if FAST:
        t0 = time.perf_counter()
        model = runs.train(task_name, variant, seed, None, steps=smoke_steps, progress=False, task=task,
                           model_overrides=model_overrides, **{**(smoke or {}), **train_kw})
        loaded = Loaded(model, task, "smoke run", None, smoke_steps, time.perf_counter() - t0)
        print(f"{task_name}/{variant}: nothing shipped; {loaded.note}")
        return loaded
    out = RUNS / task_name / variant
    total = steps or task.train_preset()["steps"]
    eta, why = estimate_seconds(task_name, variant, total)
    print(f"{task_name}/{variant}: nothing shipped; training {total} steps into {_rel(out)} "
          + (f"(about {eta / 60:.1f} min: {why})" if eta else f"({why})"), flush=True)
    runs.train(task_name, variant, seed, out, steps=steps, resume=(out / "trainer.json").is_file(),
               progress=True, task=task, model_overrides=model_overrides, **train_kw)
    return _from_folder(out, "trained here")


def smoke_banner(loaded: list[Loaded] | Loaded) -> str:
    """A visible note for a figure drawn from smoke runs ('' when every model is a result)."""
    items = loaded if isinstance(loaded, list) else [loaded]
    smoke = [x for x in items if not x.is_result]
    return "" if not smoke else "SMOKE RUN (a few throwaway steps, not a result)"


def md(text: str) -> None:
    """Display ``text`` as Markdown (prose whose numbers a cell computed)."""
    from IPython.display import Markdown, display

    display(Markdown(text))


def header(title: str = "") -> None:
    """The first cell's line: mode and threads."""
    mode = "fast mode (UNILDR_FAST=1): shipped results, smoke runs only where nothing is shipped" if FAST \
        else "normal mode: shipped checkpoints where they exist, full training otherwise"
    print((title + " | " if title else "") + mode)
    print(threads.describe())


def plan(pairs, smoke_steps: int = 30) -> list[str]:
    """Say up front what a notebook will load and what it will train, with estimated times:
    one line per ``(task, variant)``; printed and returned."""
    from .tasks import get_task

    lines = []
    for task_name, variant in pairs:
        if (CKPT / task_name / variant / "model.safetensors").is_file():
            lines.append(f"{task_name}/{variant}: shipped checkpoint, loaded")
        elif _finished(RUNS / task_name / variant):
            lines.append(f"{task_name}/{variant}: your finished run under runs/, loaded")
        elif FAST:
            lines.append(f"{task_name}/{variant}: not shipped: a {smoke_steps}-step smoke run (not a result)")
        else:
            steps = get_task(task_name).train_preset()["steps"]
            eta, why = estimate_seconds(task_name, variant, steps)
            when = f"about {eta / 60:.0f} min ({why})" if eta else why
            lines.append(f"{task_name}/{variant}: not shipped: TRAINS {steps} steps here, {when}")
    for line in lines:
        print(line)
    return lines
