"""Runs that train their first steps alike, trained once: a run started from another's checkpoint.

Before a run's first diffusion step its loss is the continuation pass alone, which reads
neither the generator, nor the number of noisy draws, nor whether the encoder is later fixed
(separate-stage fixes it at the half, and trains without diffusion until then). So two runs of
one task and seed whose configurations differ only in :data:`PREFIX_FIELDS` take the same first
``N`` steps, bit for bit, where ``N`` is the earlier of their first diffusion steps
(:func:`shared_steps`). On tabletop, whose preset warms up without diffusion
(``diffusion_warmup``), ``unildr``, ``l2``, ``cosine`` and ``separate-stage`` are such runs.

``reproduce`` trains the first ``N`` steps once, into a *prefix* folder (a run of the first
member stopped at ``N``: a resumable checkpoint), and every member of the group, the first one
included, continues from a copy of it (:func:`fork`). :func:`fork` checks what the rule takes
for granted: the member's freshly initialised weights equal the prefix run's initial ones
wherever they share a tensor, and both train the same parameters in the same order
(``tests/test_shared_prefix.py`` trains members both ways and compares the weights).
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import torch
from safetensors.torch import load_file

from .checkpoint import CheckpointError, read_json, write_json

#: Model-config fields the loss does not read before the first diffusion step.
PREFIX_FIELDS = ("generator", "diffusion_samples", "schedule")


def first_diffusion_step(cfg, total_steps: int) -> int:
    """The first step whose loss has the diffusion pass (as :func:`.runs.method_loss`);
    ``total_steps`` when none has."""
    if not cfg.reasoning:
        return total_steps
    start = round(cfg.diffusion_warmup * total_steps)
    if cfg.schedule == "separate-stage":
        start = max(start, total_steps // 2)
    return min(start, total_steps)


def shared_steps(task, first: str, other: str, steps: int | None = None,
                 model_overrides: dict | None = None, **train_overrides) -> int:
    """N: how many first steps run ``other`` trains exactly as run ``first`` (same task and seed);
    0 when the two are not such a pair (or are the same configuration: one run, not two)."""
    from .runs import _plan

    _, a, ta, ea = _plan(task, first, 0, steps, "tiny", None, model_overrides, train_overrides)
    _, b, tb, eb = _plan(task, other, 0, steps, "tiny", None, model_overrides, train_overrides)
    if asdict(ta) != asdict(tb) or ea["task_config"] != eb["task_config"] or a.target_refresh:
        return 0
    da, db = a.to_dict(), b.to_dict()
    differ = {k for k in da.keys() | db.keys() if da.get(k) != db.get(k)}
    if not differ or not differ <= set(PREFIX_FIELDS):
        return 0
    n = min(first_diffusion_step(a, ta.steps), first_diffusion_step(b, tb.steps))
    return n if 0 < n < ta.steps else 0


def _trainable(model) -> list[str]:
    return [name for name, p in model.named_parameters() if p.requires_grad]


def fork(task_name: str, prefix: Path, variant: str, seed: int, out: Path, steps: int | None = None,
         model_overrides: dict | None = None, task=None, **train_overrides) -> None:
    """Write run ``variant``'s checkpoint at step N into ``out``, from the prefix folder's
    checkpoint at N (``runs.train(..., stop_at=N)`` of a run ``shared_steps`` pairs with
    ``variant``); ``runs.train(..., resume=True)`` then trains it on. The prefix's weights,
    optimizer moments, RNG state, history and seconds carry over; tensors only ``variant``
    has (separate-stage's encoder snapshot) keep their initial values, as in a run trained
    from the start. Raises :class:`CheckpointError` naming what does not fit."""
    from .model import UniLaDiR
    from .runs import _plan
    from .tasks import get_task
    from .train import Trainer, run_config_diffs

    prefix, out = Path(prefix), Path(out)
    saved = read_json(prefix / "config.json")
    meta = read_json(prefix / "trainer.json")
    task = task or get_task(task_name)
    n = shared_steps(task, saved["variant"], variant, steps, model_overrides, **train_overrides) \
        if saved["variant"] != variant else meta["step"]
    if saved.get("seed") != seed or meta["step"] != n or n == 0:
        raise CheckpointError(f"{prefix} holds step {meta['step']} of {saved.get('variant')!r} seed "
                              f"{saved.get('seed')}; run {variant!r} seed {seed} shares "
                              f"{n} first steps with it")
    plan = {"progress": False, **train_overrides}
    _, host_cfg, host_tcfg, host_extra = _plan(task, saved["variant"], seed, steps, "tiny", None,
                                               model_overrides, plan)
    diffs = run_config_diffs(saved, {"model": host_cfg.to_dict(), "train": asdict(host_tcfg), **host_extra})
    if diffs:                                                   # e.g. a prefix of another batch size
        raise CheckpointError(f"{prefix} holds a prefix of another configuration ({'; '.join(diffs)}): "
                              f"run {variant!r} cannot continue it")
    torch.manual_seed(seed)                                     # as runs.train builds a model
    _, cfg, tcfg, extra = _plan(task, variant, seed, steps, "tiny", None, model_overrides, plan)
    model = UniLaDiR(cfg)
    torch.manual_seed(seed)
    first = UniLaDiR(host_cfg)
    own, init = model.state_dict(), first.state_dict()          # init: the prefix run's first weights
    state = load_file(str(prefix / "model.safetensors"))
    bad = [k for k in state if k not in own or own[k].shape != state[k].shape
           or not torch.equal(own[k], init[k])]
    if bad or _trainable(model) != _trainable(first):
        raise CheckpointError(f"{prefix}: run {variant!r} does not start as the prefix run "
                              f"({bad[:3] or 'other trained parameters'}), so it cannot continue it")
    model.load_state_dict({**own, **state})
    trainer = Trainer(model, tcfg, batch_fn=None, loss_fn=None, out=out, extra_config=extra)
    out.mkdir(parents=True, exist_ok=True)
    rng = torch.get_rng_state()
    trainer.adopt(load_file(str(prefix / "trainer.safetensors")), meta)   # sets the prefix's RNG state,
    trainer.save()                                                         # which save() writes
    torch.set_rng_state(rng)
    write_json(out / "fork.json", {"prefix": str(prefix), "variant": saved["variant"], "step": n,
                                   "seconds": meta["seconds"]})
