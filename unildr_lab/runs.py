"""One training run = task x variant x seed: the glue between tasks, model, trainer, checkpoints.

Used by the ``train`` / ``evaluate`` commands, by ``reproduce`` and by the notebooks.
"""

from __future__ import annotations

import os
import socket
import time
from dataclasses import asdict
from pathlib import Path

from .backbones import janus_run
from .backbones.janus_run import backbone_fields
from .checkpoint import CheckpointError, load_model, read_json, write_json
from .config import UniLaDiRConfig
from .distributed import DistributedTrainer, init_distributed
from .model import UniLaDiR
from .seeds import held_out_seed
from .tasks import get_task
from .tasks.base import ConfiguresForModel, Task
from .train import INFERENCE_SETTINGS, TrainConfig, Trainer, run_config_diffs
from .variants import get_variant


def model_config(task, variant: str, backbone: str = "tiny", **overrides) -> UniLaDiRConfig:
    """The config of ``variant`` on ``task``: the task's preset (shared by all its variants),
    its vocabulary and feature widths, then the variant's fields, then the rule
    :func:`one_draw_without_noise`, then ``overrides``."""
    v = get_variant(variant, task.name)
    base = dict(task.model_preset())
    base.update(vocab_size=len(task.vocab), feature_dims=task.feature_dims, backbone=backbone)
    base.update(v.overrides)
    base = one_draw_without_noise(base)
    base.update(overrides)
    return UniLaDiRConfig(**base)


def one_draw_without_noise(fields: dict) -> dict:
    """The rule :func:`model_config` applies to a variant's fields: a generator that draws no
    noise keeps one diffusion draw per block.

    A task preset's ``diffusion_samples`` (M noisy draws of every block per diffusion pass) is
    chosen for the flow generator and shared by all the task's variants. The ``l2`` / ``cosine``
    generators draw no noise, so M copies would be M identical losses with the mean and gradient
    of one (and :class:`UniLaDiRConfig` refuses M > 1 for them): their configs get
    ``diffusion_samples = 1``. Explicit ``overrides`` of :func:`model_config` come after the
    rule. Returns a new dict; ``fields`` is left as it was."""
    if fields.get("generator", "flow") != "flow":
        return {**fields, "diffusion_samples": 1}
    return dict(fields)


def method_loss(model: UniLaDiR, batch, step: int, total_steps: int):
    """The joint objective; for separate-stage, stage 1 (first half) trains without diffusion,
    and so does the first ``diffusion_warmup`` share of the steps of any run (joint: the encoder
    learns what the continuation needs before the generator starts chasing it, and both train
    together after; docs/tabletop.md says why the tabletop preset sets it)."""
    stage1 = model.cfg.schedule == "separate-stage" and step < total_steps // 2
    warm = step < round(model.cfg.diffusion_warmup * total_steps)
    return model.loss(batch, diffusion=not (stage1 or warm))


def stage_switch(total_steps: int):
    """Before each step: separate-stage fixes its encoder at the half; ``target_refresh``
    copies the encoder into the generator's target snapshot every that many steps."""
    def on_step(model: UniLaDiR, step: int) -> None:
        if model.cfg.schedule == "separate-stage" and step == total_steps // 2:
            model.fix_encoder()
        elif model.cfg.target_refresh and step % model.cfg.target_refresh == 0:
            model.fix_encoder()
    return on_step


def train(task_name: str, variant: str, seed: int, out: Path | None, steps: int | None = None,
          backbone: str = "tiny", resume: bool = False, progress: bool = True,
          eval_n: int = 0, stop_at: int | None = None, task=None, janus_path: str | None = None,
          model_overrides: dict | None = None, on_eval=None, procs: int = 1, **train_overrides):
    """Train one run; writes ``out/{model.safetensors, config.json, metrics.json}``. Returns the model.

    ``model_overrides`` replaces fields of the task's model preset (e.g. a smaller width in
    tests); ``train_overrides`` fields of its :class:`TrainConfig` preset; ``on_eval(trainer)``
    is called after each periodic evaluation. On a Janus backbone the words' embedding and
    LM-head rows start from Janus's, and a task that takes an image encoder gets the backbone's
    SigLIP tower (:mod:`.backbones.janus_run`; this changes the ``task`` object passed in).

    ``procs > 1`` trains data parallel in that many local processes of one thread each
    (:mod:`.distributed`: gloo on 127.0.0.1, each process takes every ``procs``-th example of
    the global batch, the flow noise is drawn per example so the split does not change it);
    rank 0 writes ``out``, and the model returned is read back from it. Under ``torchrun``
    (``WORLD_SIZE`` set) this process is one rank of such a run.
    """
    import torch

    if procs > 1:
        return _spawn(procs, dict(task_name=task_name, variant=variant, seed=seed, out=out, steps=steps,
                                  backbone=backbone, resume=resume, progress=progress, eval_n=eval_n,
                                  stop_at=stop_at, task=task, janus_path=janus_path,
                                  model_overrides=model_overrides, on_eval=on_eval, **train_overrides))
    env = init_distributed()

    task = task or get_task(task_name)
    if not isinstance(task, Task):
        raise TypeError(f"{type(task).__name__} is not a task: see unildr_lab.tasks.base.Task")
    torch.manual_seed(seed)                          # the initial weights depend on the seed
    task, cfg, tcfg, extra = _plan(task, variant, seed, steps, backbone, janus_path, model_overrides,
                                   {"progress": progress, **train_overrides})
    model = UniLaDiR(cfg)
    janus_run.prepare(task, model, fresh=not resume)   # on Janus: SigLIP images, Janus's words
    eval_seed = held_out_seed(seed)                  # never a training seed
    eval_fn = (lambda m: _summary(task.evaluate(m, n=eval_n, data_seed=eval_seed))) if eval_n else None
    kw = dict(batch_fn=lambda step: task.batch(step, tcfg.batch_size, seed),
              loss_fn=lambda m, b, step: method_loss(m, b, step, tcfg.steps), out=out,
              eval_fn=eval_fn, on_step=stage_switch(tcfg.steps), on_eval=on_eval)
    if env.world_size > 1:
        trainer = DistributedTrainer(model, tcfg, env=env, **kw,
                                     extra_config={**extra, "procs": env.world_size})
    else:
        trainer = Trainer(model, tcfg, **kw, extra_config=extra)
    t0 = time.perf_counter()
    res = trainer.fit(resume=resume, stop_at=stop_at)
    if out is not None and env.is_main:
        write_json(Path(out) / "metrics.json", {"task": task.name, "variant": variant, "seed": seed,
                                                "steps": res.step, "train_seconds": res.seconds,
                                                "wall_seconds": time.perf_counter() - t0,
                                                "procs": env.world_size, "machine": machine(),
                                                "history": res.history, "evals": res.evals})
    return model


def machine() -> dict:
    """What the bits of a run depend on besides its config (docs/reproducibility.md): the intra-op
    thread count, the processor and the torch build (its BLAS and vector kernels)."""
    import platform

    import torch

    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"threads": torch.get_num_threads(), "cpu": cpu or platform.machine(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(), "torch": torch.__version__}


def _spawn(procs: int, kwargs: dict):
    """:func:`train` in ``procs`` local processes (see its ``procs``); returns rank 0's model."""
    import torch.multiprocessing as mp

    if kwargs["out"] is None:
        raise ValueError("train(procs > 1) needs an output folder: the processes hand the model back in it")
    for name in ("task", "on_eval"):
        if kwargs[name] is not None:
            raise ValueError(f"train(procs > 1) takes no {name!r} object: each process builds its own")
    if "WORLD_SIZE" in os.environ:
        raise ValueError("train(procs > 1) inside a distributed launch (WORLD_SIZE is set)")
    with socket.socket() as s:                       # a free port on the loopback interface
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.start_processes(_rank, args=(procs, port, kwargs), nprocs=procs, start_method="spawn")
    return load_model(Path(kwargs["out"]))[0]


def _rank(rank: int, procs: int, port: int, kwargs: dict) -> None:
    import torch

    os.environ.update(RANK=str(rank), WORLD_SIZE=str(procs), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    try:
        train(**{**kwargs, "progress": kwargs["progress"] and rank == 0})
    finally:
        import torch.distributed as dist
        if dist.is_initialized():
            dist.destroy_process_group()


def _plan(task, variant: str, seed: int, steps: int | None, backbone: str, janus_path: str | None,
          model_overrides: dict | None, train_overrides: dict):
    """``(task, model config, TrainConfig, config.json fields beside them)`` of one run; ``task``
    comes back configured for its model (e.g. tabletop's ``direct`` reads x at decision time)."""
    cfg = model_config(task, variant, backbone, **{**(model_overrides or {}),
                                                   **backbone_fields(backbone, janus_path)})
    if isinstance(task, ConfiguresForModel):
        task = task.for_config(cfg)
    cfg = janus_run.config_for_task(cfg, task)     # on Janus: images as SigLIP tokens of width D
    tcfg = TrainConfig(**{**task.train_preset(), "seed": seed, **({"steps": steps} if steps else {}),
                          **train_overrides})
    extra = {"task": task.name, "variant": variant, "seed": seed, "task_config": asdict(task.cfg)}
    return task, cfg, tcfg, extra


def check_finished(folder: Path, task_name: str, variant: str, seed: int, steps: int | None = None,
                   backbone: str = "tiny", model_overrides: dict | None = None, task=None,
                   **train_overrides) -> None:
    """Refuse a finished run folder that :func:`train` with these arguments would not have written.

    A resumable plan (``reproduce``) reuses what a folder holds instead of training it; a folder
    left by another preset, task configuration or seed would otherwise be reported as this run.
    ``task`` is the task object :func:`train` would be given (default: the task's own
    configuration). Raises :class:`CheckpointError` naming each differing field."""
    where = Path(folder) / "config.json"
    if not where.exists():
        raise CheckpointError(f"{folder} holds metrics.json but no config.json: not a finished run")
    saved = read_json(where)
    _, cfg, tcfg, extra = _plan(task or get_task(task_name), variant, seed, steps, backbone, None,
                                model_overrides, train_overrides)
    diffs = run_config_diffs(saved, {"model": cfg.to_dict(), "train": asdict(tcfg), **extra})
    if diffs:
        raise CheckpointError(f"{folder} holds a finished run of another configuration ({'; '.join(diffs)}): "
                              "its numbers are not this run's; remove the folder to train it afresh, "
                              "or point --runs at another folder")


def _summary(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k != "correct"}


#: Task-config fields added with a new default: the value a run saved before the field existed
#: was trained with, so an older config is read as it was trained, never with the new default.
SAVED_BEFORE = {"tabletop": {"instruction_words": "all"}}


def load_run(folder: Path, **settings):
    """``(model, task, config_json)`` of a checkpoint folder written by :func:`train`;
    ``settings`` replace inference settings of its config (:data:`INFERENCE_SETTINGS`, e.g.
    ``action_steps=5``: the same weights, integrated in fewer steps)."""
    bad = sorted(set(settings) - set(INFERENCE_SETTINGS))
    if bad:
        raise ValueError(f"{bad[0]!r} is not an inference setting: the weights were trained with it "
                         f"(settings: {', '.join(INFERENCE_SETTINGS)})")
    model, cfg_json = load_model(folder, **settings)
    where = Path(folder) / "config.json"
    if "task" not in cfg_json:
        raise CheckpointError(f"{where} names no 'task': not a run written by `unildr-lab train`")
    try:
        task = get_task(cfg_json["task"], **{**SAVED_BEFORE.get(cfg_json["task"], {}),
                                             **cfg_json.get("task_config", {})})
    except TypeError as err:            # a task_config field this version does not know
        raise CheckpointError(f"{where}: task_config does not fit task {cfg_json['task']!r}: {err}") from None
    janus_run.prepare(task, model, fresh=False)         # the images as the run saw them
    return model, task, cfg_json
