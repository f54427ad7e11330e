"""Training throughput of the tiny model as achieved FLOP/s, against this machine's matmul peak.

    python benchmarks/throughput.py [--batch 16] [--blocks 4] [--reps 5]

The matmul FLOPs of one packed training step (forward + backward; linear layers and attention,
counted by ``torch.utils.flop_counter``) divided by its median time give the achieved rate; the
peak is the median rate of large square ``torch.matmul`` products in fp32 and in bf16, measured
in the same process. The step runs in fp32 (how the kit trains) and under bf16 autocast.
The same measurement is part of ``benchmarks/run.py``.
"""

from __future__ import annotations

import argparse

import torch
from timing import median_seconds, single_thread
from training_step import chain_batch, make_model, packed_loss, step_flops, training_step


def matmul_peak(dtype: torch.dtype, sizes=(1024, 2048), reps: int = 5) -> float:
    """FLOP/s of ``(n, n) @ (n, n)``: the best over ``sizes`` of the median over ``reps``."""
    best = 0.0
    for n in sizes:
        a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
        best = max(best, 2 * n ** 3 / median_seconds(lambda a=a, b=b: torch.matmul(a, b), reps))
    return best


def bf16_loss(model, examples):
    with torch.autocast("cpu", dtype=torch.bfloat16):
        return packed_loss(model, examples)


def measure(batch: int = 16, K: int = 4, reps: int = 5, peak_sizes=(1024, 2048)) -> dict:
    peaks = {"fp32": matmul_peak(torch.float32, peak_sizes, reps),
             "bf16": matmul_peak(torch.bfloat16, peak_sizes, reps)}
    model, exs = make_model(), chain_batch(batch, K)
    rows = []
    for name, loss_fn in (("fp32", packed_loss), ("bf16", bf16_loss)):
        flops = step_flops(model, exs, loss_fn)
        seconds = median_seconds(lambda f=loss_fn: training_step(model, exs, f), reps)
        rows.append({"dtype": name, "step_gflop": flops / 1e9, "step_s": seconds,
                     "achieved_gflops": flops / seconds / 1e9, "peak_gflops": peaks[name] / 1e9,
                     "fraction_of_peak": flops / seconds / peaks[name]})
    return {"batch": batch, "K": K, "rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--blocks", type=int, default=4)
    ap.add_argument("--reps", type=int, default=5)
    args = ap.parse_args()
    single_thread()
    res = measure(args.batch, args.blocks, args.reps)
    print(f"{'dtype':>5} {'GFLOP/step':>11} {'step s':>8} {'GFLOP/s':>8} {'peak GFLOP/s':>13} {'of peak':>8}")
    for r in res["rows"]:
        print(f"{r['dtype']:>5} {r['step_gflop']:>11.2f} {r['step_s']:>8.4f} {r['achieved_gflops']:>8.1f} "
              f"{r['peak_gflops']:>13.1f} {100 * r['fraction_of_peak']:>7.1f}%")


if __name__ == "__main__":
    main()
