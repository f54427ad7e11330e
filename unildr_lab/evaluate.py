"""Evaluation of a trained model on a task's held-out examples (docs/design.md#commands).

Generation draws its noise from a ``torch.Generator`` seeded with the data seed, so the
``intact`` and intervened conditions are paired (same chains before the intervention),
as in the paper's protocol.
"""

from __future__ import annotations

import time

import torch
from tqdm.auto import tqdm

from .interventions import intervene
from .seeds import HELD_OUT_SEED


def evaluate_answers(model, task, n: int = 500, data_seed: int = HELD_OUT_SEED,
                     intervention: str = "intact", batch_size: int = 128,
                     progress: bool = False) -> dict:
    """Accuracy of a VLM-task model on ``n`` examples drawn with ``data_seed``.

    Returns ``accuracy``, ``n``, ``by_hops`` (accuracy per hop count), ``at_least_hops``
    (accuracy over the examples with at least h hops, for every h), ``mean_blocks``,
    ``stop_correct`` (fraction whose generated chain length equals the teacher's),
    ``unchanged`` (examples the intervention could not alter) and ``correct`` (per example).
    """
    if n < 1:
        raise ValueError(f"n must be >= 1 examples, got {n}")
    model.eval()
    examples = task.sample(n, seed=data_seed)
    gen_rng = torch.Generator().manual_seed(data_seed)
    correct, blocks, stop_ok, unchanged = [], [], [], 0
    t0 = time.perf_counter()
    for start in tqdm(range(0, n, batch_size), disable=not progress, desc="evaluate", leave=False):
        chunk = examples[start: start + batch_size]
        g = model.generate(chunk, generator=gen_rng)
        answers = g.answers
        if intervention != "intact":
            latents, u = intervene(g.latents, intervention, seed=data_seed + start)
            unchanged += u
            answers = model.decode(chunk, latents).answers
        for ex, ans, k in zip(chunk, answers, g.n_blocks.tolist(), strict=True):
            correct.append(bool(task.is_correct(ex, ans)))
            blocks.append(k)
            stop_ok.append(k == ex.n_steps)
    by_hops: dict[str, list[bool]] = {}
    for ex, c in zip(examples, correct, strict=True):
        by_hops.setdefault(str(ex.meta["hops"]), []).append(c)
    hops_of = [ex.meta["hops"] for ex in examples]
    at_least = {}
    for h in sorted(set(hops_of)):
        sel = [c for c, k in zip(correct, hops_of, strict=True) if k >= h]
        at_least[str(h)] = sum(sel) / len(sel)
    return {
        "accuracy": sum(correct) / n,
        "n": n,
        "at_least_hops": at_least,
        "by_hops": {h: sum(v) / len(v) for h, v in sorted(by_hops.items(), key=lambda kv: int(kv[0]))},
        "n_by_hops": {h: len(v) for h, v in sorted(by_hops.items(), key=lambda kv: int(kv[0]))},
        "mean_blocks": sum(blocks) / n,
        "stop_correct": sum(stop_ok) / n,
        "intervention": intervention,
        "unchanged": unchanged,
        "data_seed": data_seed,
        "seconds": time.perf_counter() - t0,
        "correct": correct,
    }
