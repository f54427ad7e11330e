"""A model-agnostic trainer (minGPT style: it knows nothing of the model).

It takes a model, ``batch_fn(step) -> batch`` (a pure function of the step, so a resumed
run sees the same data), and ``loss_fn(model, batch, step) -> LossTerms``. AdamW, linear
warm-up then cosine decay, gradient clipping at 1.0 (paper Table 9), optional bf16
autocast, a progress bar, periodic evaluation and atomic checkpoints. ``resume=True``
restores weights, optimizer moments, RNG state and step from the output folder and
continues to the same result as an uninterrupted run.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from safetensors.torch import load_file
from tqdm.auto import tqdm

from .checkpoint import CheckpointError, load_state, read_json, save_model, save_tensors, write_json


@dataclass
class TrainConfig:
    steps: int = 600
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 0.0
    warmup_frac: float = 0.05
    min_lr_frac: float = 0.0          # cosine decay to zero (paper, VLA)
    clip: float = 1.0
    bf16: bool = False
    seed: int = 0
    eval_every: int = 0               # 0: only at the end
    ckpt_every: int = 200
    log_every: int = 10
    progress: bool = True

    def __post_init__(self):
        if self.steps < 1 or self.batch_size < 1:
            raise ValueError("TrainConfig.steps and batch_size must be >= 1")
        if not 0 <= self.warmup_frac < 1:
            raise ValueError("TrainConfig.warmup_frac must be in [0, 1)")


# TrainConfig fields that do not change the weights a run reaches (how often it logs, saves and
# evaluates, whether a bar is shown; evaluation draws from its own generator), so a resumed run
# may change them; and model-config fields read only at inference (or a path to the same weights).
NOT_TRAJECTORY = {"eval_every", "ckpt_every", "log_every", "progress"}
NOT_TRAINED = {"janus_path", "ode_steps", "ode_method", "latent_temperature", "action_steps",
               "action_temperature"}
#: Fields a run's ``config.json`` records only since they were added, with the value that every run
#: written before them trained with: a folder without one is that value, not "unrecorded".
ADDED_FIELDS = {"task_config": {"relay_curriculum": []}}
#: What a trained run may be evaluated with instead (``evaluate --set``, :func:`.runs.load_run`):
#: the inference settings among those fields (the same weights, sampled another way).
INFERENCE_SETTINGS = tuple(sorted(NOT_TRAINED - {"janus_path"}))


def adamw(params, lr: float, weight_decay: float = 0.0) -> torch.optim.AdamW:
    """The trainer's optimizer (the step-time scripts time the same one).

    ``fused``: one kernel per parameter does the whole update in one pass over its elements,
    instead of one kernel per update term (``foreach``) or per term and parameter (the CPU
    default); a tiny model's step is mostly such overhead. The same formula rounded in another
    order: float32 rounding away from the float64 update (``tests/test_train.py`` bounds it)."""
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, betas=(0.9, 0.95), fused=True)


def run_config_diffs(saved: dict, current: dict) -> list[str]:
    """``"field: old -> new"`` for each way a run's saved ``config.json`` differs from the run
    ``current`` describes. Another seed, schedule, batch size, task, variant or trained model
    field would continue (or have given) a different trajectory; fields that do not change the
    weights (``NOT_TRAJECTORY``, ``NOT_TRAINED``) are not compared, and only what both record is
    (a field added since the checkpoint was written is not a difference, unless ``ADDED_FIELDS``
    gives the value it had before and the run differs from it)."""
    current = json.loads(json.dumps(current))
    skip = {"train": NOT_TRAJECTORY, "model": NOT_TRAINED}
    diffs = []
    for key in sorted(saved.keys() & current.keys() - {"step"}):
        old, new = saved[key], current[key]
        if isinstance(old, dict) and isinstance(new, dict):
            old = {**ADDED_FIELDS.get(key, {}), **old}
            diffs += [f"{key}.{k}: {old[k]!r} -> {new[k]!r}" for k in sorted(old.keys() & new.keys())
                      if k not in skip.get(key, ()) and old[k] != new[k]]
        elif old != new:
            diffs.append(f"{key}: {old!r} -> {new!r}")
    return diffs


def lr_at(cfg: TrainConfig, step: int) -> float:
    """Linear warm-up to ``lr`` over ``warmup_frac`` of the steps, then cosine to ``min_lr_frac * lr``."""
    warm = int(cfg.warmup_frac * cfg.steps)
    if step < warm:
        return cfg.lr * (step + 1) / warm
    progress = (step - warm) / max(1, cfg.steps - warm)
    floor = cfg.min_lr_frac * cfg.lr
    return floor + 0.5 * (cfg.lr - floor) * (1 + math.cos(math.pi * progress))


@dataclass
class TrainResult:
    step: int
    history: list[dict] = field(default_factory=list)
    evals: list[dict] = field(default_factory=list)
    seconds: float = 0.0


def _optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict, dict]:
    state = opt.state_dict()
    tensors, meta = {}, {"param_groups": state["param_groups"], "keys": {}}
    for pid, st in state["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"opt.{pid}.{k}"] = v
            else:
                meta["keys"][f"{pid}.{k}"] = v
    return tensors, meta


def _load_optimizer(opt: torch.optim.Optimizer, tensors: dict, meta: dict) -> None:
    state: dict = {}
    for name, v in tensors.items():
        if name.startswith("opt."):
            _, pid, k = name.split(".", 2)
            state.setdefault(int(pid), {})[k] = v
    for key, v in meta["keys"].items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})


class Trainer:
    def __init__(self, model: torch.nn.Module, cfg: TrainConfig, batch_fn: Callable,
                 loss_fn: Callable, out: Path | None = None, eval_fn: Callable | None = None,
                 extra_config: dict | None = None, on_step: Callable | None = None,
                 on_eval: Callable | None = None):
        self.model, self.cfg = model, cfg
        self.batch_fn, self.loss_fn, self.eval_fn = batch_fn, loss_fn, eval_fn
        self.out = Path(out) if out is not None else None
        self.extra_config = {"train": asdict(cfg), **(extra_config or {})}
        self.on_step = on_step
        self.on_eval = on_eval          # on_eval(trainer) after each evaluation (e.g. to print it)
        params = [p for p in model.parameters() if p.requires_grad]
        self.opt = adamw(params, cfg.lr, cfg.weight_decay)
        self.result = TrainResult(step=0)

    # --- checkpoints ---------------------------------------------------------------------
    def save(self) -> None:
        if self.out is None:
            return
        tensors, meta = _optimizer_tensors(self.opt)
        tensors["rng.torch"] = torch.get_rng_state()
        meta.update(step=self.result.step, history=self.result.history, evals=self.result.evals,
                    seconds=self.result.seconds)
        save_tensors(self.out / "trainer.safetensors", tensors)
        write_json(self.out / "trainer.json", meta)
        save_model(self.out, self.model, {**self.extra_config, "step": self.result.step})

    def restore(self) -> bool:
        """Resume from ``out`` if it holds a trainer state; returns whether it did."""
        if self.out is None or not (self.out / "trainer.json").exists():
            return False
        meta = read_json(self.out / "trainer.json")
        self._check_same_run(read_json(self.out / "config.json"))
        tensors = load_file(str(self.out / "trainer.safetensors"))
        load_state(self.model, self.out)
        self.adopt(tensors, meta)
        return True

    def adopt(self, tensors: dict, meta: dict) -> None:
        """Take over a saved trainer state (``trainer.safetensors`` tensors, ``trainer.json``):
        optimizer moments, the global RNG state, step, history, evaluations and seconds."""
        _load_optimizer(self.opt, tensors, meta)
        torch.set_rng_state(tensors["rng.torch"])
        self.result = TrainResult(step=meta["step"], history=meta["history"], evals=meta["evals"],
                                  seconds=meta["seconds"])

    def _check_same_run(self, saved: dict) -> None:
        """Refuse to resume a checkpoint written by another run (see :func:`run_config_diffs`)."""
        model_cfg = self.model.cfg.to_dict() if hasattr(self.model, "cfg") else {}
        diffs = run_config_diffs(saved, {"model": model_cfg, **self.extra_config})
        if diffs:
            raise CheckpointError(f"{self.out} holds a checkpoint of another run ({'; '.join(diffs)}): "
                                  "resuming it would not give this run's result; train into another "
                                  "folder, or remove this one to start afresh")

    # --- the loop ------------------------------------------------------------------------
    def fit(self, resume: bool = False, stop_at: int | None = None) -> TrainResult:
        """Train to ``cfg.steps`` (or stop early at ``stop_at``, leaving a resumable checkpoint)."""
        cfg = self.cfg
        if not (resume and self.restore()):     # nothing to resume from: start as a fresh run
            torch.manual_seed(cfg.seed)
        model = self.model
        model.train()
        end = cfg.steps if stop_at is None else min(stop_at, cfg.steps)
        bar = tqdm(range(self.result.step, end), initial=self.result.step, total=cfg.steps,
                   disable=not cfg.progress, desc="train", leave=False)
        t0 = time.perf_counter()
        for step in bar:
            for g in self.opt.param_groups:
                g["lr"] = lr_at(cfg, step)
            if self.on_step is not None:
                self.on_step(model, step)
            batch = self.batch_fn(step)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                terms = self.loss_fn(model, batch, step)
            self.opt.zero_grad(set_to_none=True)
            terms.total.backward()
            gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.clip)
            self.opt.step()
            self.result.step = step + 1
            if step % cfg.log_every == 0 or step + 1 == cfg.steps:
                row = {"step": step, "lr": lr_at(cfg, step), "grad_norm": float(gnorm),
                       **terms.floats()}
                self.result.history.append(row)
                bar.set_postfix(loss=f"{row['total']:.3f}")
            if self.eval_fn is not None and cfg.eval_every and (step + 1) % cfg.eval_every == 0:
                self._evaluate()
            if self.out is not None and cfg.ckpt_every and (step + 1) % cfg.ckpt_every == 0:
                self.result.seconds += time.perf_counter() - t0
                t0 = time.perf_counter()
                self.save()
        self.result.seconds += time.perf_counter() - t0
        evaluated = bool(self.result.evals) and self.result.evals[-1]["step"] == self.result.step
        if self.result.step >= cfg.steps and self.eval_fn is not None and not evaluated:
            self._evaluate()             # once at the end, unless a periodic one just ran
        self.save()
        model.eval()
        return self.result

    def _evaluate(self) -> None:
        """Evaluate, leaving the global RNG as it was: a run with periodic evaluations
        trains exactly as one without (its noise draws come from that RNG)."""
        self.model.eval()
        with torch.random.fork_rng(devices=[]):
            rec = {"step": self.result.step, **self.eval_fn(self.model)}
        self.result.evals.append(rec)
        if self.on_eval is not None:
            self.on_eval(self)
        self.model.train()
