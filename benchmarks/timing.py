"""Timing helpers shared by the benchmarks: one thread, medians after warm-up, log-log slopes.

Times are CPU seconds of the benchmark's thread (:data:`clock`, ``time.thread_time``), not wall
seconds. The work is single-threaded and compute-bound, so on an idle machine the two agree; on
a shared one (this kit's 2-core machine runs other people's jobs) the scheduler takes the core
away for stretches that wall time counts and CPU time does not, so wall-clock ratios of two
runs of the same code can differ widely while their CPU-time ratios agree.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Callable

import torch

clock = time.thread_time


def single_thread() -> None:
    """Every benchmark runs on one CPU thread (the numbers are single-thread figures)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    torch.set_num_threads(1)


def median_seconds(fn: Callable[[], object], reps: int, warmup: int = 1) -> float:
    """Median wall time of ``reps`` calls of ``fn`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = clock()
        fn()
        times.append(clock() - t0)
    return statistics.median(times)


def paired_medians(fns: dict[str, Callable[[], object]], reps: int, warmup: int = 1) -> dict[str, float]:
    """Median wall time of each function, the calls interleaved (a, b, a, b, ...) so that a slow
    patch of a shared machine hits every alternative alike and their ratio stays fair."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            t0 = clock()
            fn()
            times[name].append(clock() - t0)
    return {name: statistics.median(ts) for name, ts in times.items()}


def loglog_slope(sizes: list[float], seconds: list[float]) -> float:
    """Least-squares slope of ``log(seconds)`` against ``log(size)``: time ~ size ** slope."""
    xs, ys = [math.log(s) for s in sizes], [math.log(t) for t in seconds]
    mx, my = statistics.fmean(xs), statistics.fmean(ys)
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sum((x - mx) ** 2 for x in xs)
