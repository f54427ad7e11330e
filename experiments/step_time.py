"""Milliseconds per training step of a task preset, with fields changed: where the time of a run goes.

    python experiments/step_time.py --task tabletop m.n_query=2 m.diffusion_samples=1

``t.FIELD=V``, ``m.FIELD=V``, ``r.FIELD=V`` set a field of the task config, the model preset or
the train preset (only its ``batch_size`` matters here), as for ``curve.py``. Times
``--steps`` optimizer steps on pre-made batches (batch making excluded) after a warm-up of 5, and
prints the packed tokens of each pass for one batch and the positions of its packed rows (as long
as the pass's longest example: the rest is padding), so a cheaper preset can be sized before it
is trained. One process, the current thread count (set ``OMP_NUM_THREADS``).

``--padding`` times the step twice more, alternating windows of ``--steps`` on two models of the
same weights: as the trainer runs it (packed padding left out of the backbone's projections,
``valid``) and with the padding computed like any row (the backbone called without ``valid``),
and prints the median of each and their ratio.

``--data`` times the batch making alone instead (what the step timing leaves out, and a run
pays at every step): a task object's first batch, which builds its lazy data (tabletop: makes
the expert demos and reads the frame cache, inside a run's ``train_seconds``), then ``--steps``
training batches, then the same by a second task object of the same config, as a process's
later runs draw them (pointer-chase's examples are memoised per config in the process,
:meth:`.PointerChase.example`); wall and CPU seconds (the CPU time holds on a busy machine).

``--parts`` splits the same steps into the phases of the trainer's step, the median over the
steps of each: checking the batch (``validate``), pass 1 (``encode``), embedding x, passes 2
and 3 (their one backbone call with the losses, or a pass alone where the variant runs it
alone), the rest of the loss, the backward pass (every pass's) and the optimizer update.

``--passes`` does the same for passes 2 and 3: in one backbone call that holds x once, as the
trainer runs them (:meth:`UniLaDiR._continuation_and_diffusion`), or in two calls, one per pass,
each with its own copy of x (the same losses and gradients, ``tests/test_model.py``).
"""

from __future__ import annotations

import argparse
import collections
import statistics
import sys
import time
import types
from pathlib import Path

import torch

from unildr_lab import mot, packing, runs
from unildr_lab.model import UniLaDiR
from unildr_lab.tasks import get_task
from unildr_lab.train import adamw

sys.path.insert(0, str(Path(__file__).resolve().parent))
from curve import parse_fields  # noqa: E402  (the sibling script's t. / m. / r. fields)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="tabletop")
    ap.add_argument("--variant", default="unildr")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--padding", action="store_true",
                    help="also compare with the backbone computing the padding rows")
    ap.add_argument("--passes", action="store_true",
                    help="also compare with passes 2 and 3 in two backbone calls")
    ap.add_argument("--windows", type=int, default=5, help="alternating windows of --padding / --passes")
    ap.add_argument("--data", action="store_true", help="time the batch making alone (see above)")
    ap.add_argument("--parts", action="store_true", help="also split the step into its phases")
    ap.add_argument("fields", nargs="*", help="t.FIELD=V, m.FIELD=V, r.FIELD=V")
    args = ap.parse_args(argv)
    task_kw, over, train_kw = parse_fields(args.fields)
    task, cfg = configured(args.task, args.variant, task_kw, over)
    if args.data:
        batch_size = {**task.train_preset(), **train_kw}["batch_size"]
        for label in ("a task object", "a second task object of the same config"):
            task = configured(args.task, args.variant, task_kw, over)[0]
            t0, c0 = time.perf_counter(), time.process_time()
            task.batch(0, batch_size, 0)
            print(f"{args.task} batch 0 of {batch_size}, {label} (with its lazy data): "
                  f"{time.perf_counter() - t0:.1f} s, {time.process_time() - c0:.1f} s of CPU")
            t0, c0 = time.perf_counter(), time.process_time()
            for i in range(1, args.steps + 1):
                task.batch(i, batch_size, 0)
            ms = (time.perf_counter() - t0) / args.steps * 1e3
            cpu = (time.process_time() - c0) / args.steps * 1e3
            print(f"{args.task} batches 1..{args.steps} of {batch_size}, {label}: {ms:.1f} ms a batch "
                  f"({cpu:.1f} ms of CPU)")
        return
    torch.manual_seed(0)
    model = UniLaDiR(cfg)
    opt = adamw(model.parameters(), 1e-3)  # as the trainer
    batch_size = {**task.train_preset(), **train_kw}["batch_size"]
    batches = [task.batch(i, batch_size, 0) for i in range(args.steps + 5)]

    tokens: list[int] = []
    rows: list[int] = []                 # the packed rows' positions, padding included
    build = packing.Canvas.build

    def counting(self, *a, **k):
        tokens.append(sum(m.shape[0] for m in self.masks))
        rows.append(self.R * self.L)
        return build(self, *a, **k)

    packing.Canvas.build = counting
    model.loss(batches[0])
    packing.Canvas.build = build

    for b in batches[:5]:
        train_step(model, opt, b)
    t0 = time.perf_counter()
    for b in batches[5:]:
        train_step(model, opt, b)
    ms = (time.perf_counter() - t0) / args.steps * 1e3
    print(f"{args.task} {args.variant} {over or 'preset'}: {ms:.0f} ms/step, "
          f"tokens per pass {tokens} in packed rows of {rows} positions (batch {batch_size})")
    if args.parts:
        for name, ms in phases(model, opt, batches[5:]).items():
            print(f"  {name}: {ms:.1f} ms a step")
    if args.padding:
        compare(cfg, batches, args.windows, {"padding skipped": None, "padding computed": with_padding})
    if args.passes:
        compare(cfg, batches, args.windows, {"x shared": None, "one call per pass": two_calls})


def configured(name: str, variant: str, task_kw: dict, over: dict):
    """``(task, model config)`` of ``variant``, the task configured for its model."""
    task = get_task(name, **task_kw)
    cfg = runs.model_config(task, variant, **over)
    if hasattr(task, "for_config"):
        task = task.for_config(cfg)
    return task, cfg


def train_step(model: UniLaDiR, opt: torch.optim.Optimizer, batch) -> None:
    loss = model.loss(batch)
    opt.zero_grad()
    loss.total.backward()
    opt.step()


#: The model's methods :func:`phases` times, in the order ``UniLaDiR.loss`` calls them.
PHASES = {"validate": "checking the batch", "encode": "pass 1", "_x_embeds": "embedding x",
          "_continuation_and_diffusion": "passes 2 and 3", "_continuation": "pass 2 alone",
          "_diffusion": "pass 3 alone"}


def phases(model: UniLaDiR, opt: torch.optim.Optimizer, batches) -> dict[str, float]:
    """Median milliseconds a step of each phase of :func:`train_step` over ``batches``: the
    methods of :data:`PHASES` the loss calls (wrapped in timers on this model only), the rest
    of the loss, the backward pass and the optimizer update."""
    spent: dict[str, float] = collections.defaultdict(float)

    def timed(method, label):
        def run(*a, **k):
            t0 = time.perf_counter()
            try:
                return method(*a, **k)
            finally:
                spent[label] += time.perf_counter() - t0
        return run

    for name, label in PHASES.items():
        setattr(model, name, timed(getattr(model, name), label))   # shadows the method
    steps = []
    for b in batches:
        spent.clear()
        t0 = time.perf_counter()
        loss = model.loss(b)
        t1 = time.perf_counter()
        opt.zero_grad()
        loss.total.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        steps.append({**spent, "the rest of the loss": t1 - t0 - sum(spent.values()),
                      "backward (every pass)": t2 - t1, "optimizer": t3 - t2})
    for name in PHASES:
        delattr(model, name)
    names = [n for n in [*PHASES.values(), "the rest of the loss", "backward (every pass)", "optimizer"]
             if any(n in s for s in steps)]
    return {n: statistics.median(s.get(n, 0.0) for s in steps) * 1e3 for n in names}


def with_padding(model: UniLaDiR) -> None:
    """The backbone called without ``valid``: the padding rows computed like any row."""
    def run(self, p):
        h = self.backbone(p.embeds, p.mask, p.positions, mot.expert_ids(self.cfg, p.experts))
        return h.reshape(-1, h.shape[-1])
    model._run = types.MethodType(run, model)


def two_calls(model: UniLaDiR) -> None:
    """Passes 2 and 3 in a backbone call each, each with its own copy of x."""
    def run(self, examples, z_star, targets, xs):
        return (*self._continuation(examples, z_star, xs), self._diffusion(examples, targets, xs))
    model._continuation_and_diffusion = types.MethodType(run, model)


def compare(cfg, batches, windows: int, setups: dict) -> None:
    """Alternate windows of the trainer's step on models of the same weights, each changed by
    its setup function (None: as the trainer runs); print each one's median and the ratio."""
    runs_ = {}
    for name, change in setups.items():
        torch.manual_seed(0)
        model = UniLaDiR(cfg)
        if change is not None:
            change(model)
        opt = adamw(model.parameters(), 1e-3)
        runs_[name] = (model, opt, [])
    for _ in range(windows):
        for model, opt, times in runs_.values():
            t0 = time.perf_counter()
            for b in batches[5:]:
                train_step(model, opt, b)
            times.append((time.perf_counter() - t0) / len(batches[5:]) * 1e3)
    med = {name: statistics.median(times) for name, (_, _, times) in runs_.items()}
    for name, (_, _, times) in runs_.items():
        print(f"  {name}: ms/step " + " / ".join(f"{t:.0f}" for t in times) + f", median {med[name]:.0f}")
    first, second = list(med)
    print(f"  {first} / {second}: {med[first] / med[second]:.2f}")


if __name__ == "__main__":
    main()
