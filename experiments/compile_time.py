"""Does ``torch.compile`` cut a tabletop training step? Milliseconds per step, eager or compiled.

    OMP_NUM_THREADS=1 python experiments/compile_time.py eager
    OMP_NUM_THREADS=1 python experiments/compile_time.py parts     # MLPs, norms, rotary: compiled
    OMP_NUM_THREADS=1 python experiments/compile_time.py blocks    # whole backbone blocks

``t.FIELD=V``, ``m.FIELD=V``, ``r.FIELD=V`` change the task config, model preset or train
preset as for ``step_time.py``. ``--attention explicit`` replaces the backbone's fused
attention (``scaled_dot_product_attention``) by its formula, ``softmax(q k^T / sqrt(d) + mask) v``,
in every mode: the compiled backward of the fused kernel is where ``blocks`` fails.

The packed passes change their token counts from batch to batch, so everything is compiled with
``dynamic=True``. Times three windows of the same ``--batches`` - 10 pre-made batches (each
shape already seen once, so no window pays a compilation) after a pass over all of them, on the
current thread count. A step that fails is reported with its batch index.
"""

from __future__ import annotations

import argparse
import sys
import time
import types
from pathlib import Path

import torch

import unildr_lab.backbones.tiny as tiny
from unildr_lab import runs
from unildr_lab.model import UniLaDiR
from unildr_lab.tasks import get_task
from unildr_lab.train import adamw

sys.path.insert(0, str(Path(__file__).resolve().parent))
from curve import parse_fields  # noqa: E402  (the sibling script's t. / m. / r. fields)


def compiled(model: UniLaDiR, mode: str) -> None:
    """Swap the backbone's pieces for their compiled versions, in place."""
    if mode == "blocks":
        for b in model.backbone.blocks:
            b.forward = torch.compile(b.forward, dynamic=True)
    elif mode == "parts":
        tiny.rope = torch.compile(tiny.rope, dynamic=True)   # read by Block.forward at call time
        for b in model.backbone.blocks:
            for e in b.experts:
                e.mlp = torch.compile(e.mlp, dynamic=True)
                e.norm1.forward = torch.compile(e.norm1.forward, dynamic=True)


def explicit_attention(q, k, v, attn_mask=None):
    """``softmax(q k^T / sqrt(d) + attn_mask) v``: what the fused kernel computes (every row here
    reads at least itself, so no row's softmax is empty)."""
    scores = (q @ k.transpose(-1, -2)) * q.shape[-1] ** -0.5
    if attn_mask is not None:
        scores = scores + attn_mask
    return scores.softmax(-1) @ v


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("eager", "parts", "blocks"))
    ap.add_argument("--variant", default="unildr")
    ap.add_argument("--batches", type=int, default=30)
    ap.add_argument("--attention", choices=("fused", "explicit"), default="fused")
    ap.add_argument("fields", nargs="*", help="t.FIELD=V, m.FIELD=V, r.FIELD=V")
    args = ap.parse_intermixed_args(argv)
    if args.batches < 11:
        ap.error("--batches must be at least 11: the timed windows are the batches after the 10th")
    task_kw, over, train_kw = parse_fields(args.fields)
    fused = tiny.F
    if args.attention == "explicit":      # Block.forward reads tiny.F at call time
        tiny.F = types.SimpleNamespace(scaled_dot_product_attention=explicit_attention,
                                       silu=torch.nn.functional.silu)
    try:
        time_steps(args, task_kw, over, train_kw)
    finally:
        tiny.F = fused


def time_steps(args, task_kw: dict, over: dict, train_kw: dict) -> None:
    """Build the model, compile it as ``args.mode`` says, and print the warm-up and the windows."""
    task = get_task("tabletop", **task_kw)
    cfg = runs.model_config(task, args.variant, **over)
    task = task.for_config(cfg)
    torch.manual_seed(0)
    model = UniLaDiR(cfg)
    compiled(model, args.mode)
    opt = adamw(model.parameters(), 1e-3)  # as the trainer
    batch_size = {**task.train_preset(), **train_kw}["batch_size"]
    batches = [task.batch(i, batch_size, 0) for i in range(args.batches)]

    def step(b):
        loss = model.loss(b)
        opt.zero_grad()
        loss.total.backward()
        opt.step()

    t0 = time.perf_counter()
    for i, b in enumerate(batches):
        try:
            step(b)
        except Exception as err:        # a compiler failure on one shape: say where, then stop
            raise SystemExit(f"{args.mode}: the step on batch {i} failed: "
                             f"{type(err).__name__}: {str(err).splitlines()[0]}") from None
    warm = time.perf_counter() - t0
    windows = []
    for _ in range(3):
        t0 = time.perf_counter()
        for b in batches[10:]:
            step(b)
        windows.append((time.perf_counter() - t0) / len(batches[10:]) * 1e3)
    print(f"{args.mode} {args.variant}, {args.attention} attention, {torch.get_num_threads()} threads: "
          f"first {len(batches)} steps {warm:.1f} s, ms a step " + " / ".join(f"{t:.0f}" for t in windows))


if __name__ == "__main__":
    main()
