"""The kit's thread policy: one intra-op thread for its tiny models, unless told otherwise.

The kit's models are a few hundred thousand parameters; a training step is a few dozen small
matrix products, too small to split across cores. A second torch thread then mostly waits for
the first, and on a machine where other work keeps the cores busy the threads take turns
spinning on each other: ``benchmarks/threads.py`` times a training step at 1 and 2 threads,
alone and beside a CPU-bound process (its figures are in ``docs/notebooks.md``).

:func:`set_default` is called when :mod:`unildr_lab.notebook` is imported and when the
``unildr-lab`` command starts. It chooses, in this order:

1. ``UNILDR_THREADS=N`` (the kit's own setting);
2. ``OMP_NUM_THREADS=N`` (torch and OpenMP read it at start; kept as it is);
3. otherwise one thread.

Call ``set_default(n)`` (or ``torch.set_num_threads(n)``) yourself for a large backbone such as
real Janus-Pro weights, where more threads do pay off.
"""

from __future__ import annotations

import os

ENV = "UNILDR_THREADS"


def _env_int(name: str) -> int | None:
    value = os.environ.get(name, "").strip()
    if not value:
        return None
    try:
        n = int(value)
    except ValueError:
        raise ValueError(f"{name}={value!r} is not a whole number of threads") from None
    if n < 1:
        raise ValueError(f"{name}={value!r}: need at least one thread")
    return n


def chosen() -> tuple[int | None, str]:
    """``(threads, why)`` that :func:`set_default` would apply; ``threads`` is None when
    ``OMP_NUM_THREADS`` decides (torch has read it already)."""
    n = _env_int(ENV)
    if n is not None:
        return n, f"{ENV}={n}"
    omp = _env_int("OMP_NUM_THREADS")
    if omp is not None:
        return None, f"OMP_NUM_THREADS={omp}"
    return 1, f"the kit's default for its tiny models (set {ENV}=N to change)"


def set_default(threads: int | None = None) -> int:
    """Apply the policy (or ``threads`` when given); returns torch's intra-op thread count."""
    import torch

    n, _ = (threads, "argument") if threads is not None else chosen()
    if n is not None and n != torch.get_num_threads():
        torch.set_num_threads(int(n))
    return torch.get_num_threads()


def describe() -> str:
    """One line for a notebook's first cell: how many threads and why."""
    import torch

    _, why = chosen()
    return f"torch threads: {torch.get_num_threads()} ({why})"
