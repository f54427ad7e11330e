"""All speed measurements of the kit, each a ratio against its alternative, in one process.

What is measured and why: docs/design.md#what-counts-as-working; the last results: docs/benchmarks.md.

    .venv/bin/python benchmarks/run.py            # full run (a few minutes), writes figures/benchmarks.json
    .venv/bin/python benchmarks/run.py --quick    # smoke run with tiny sizes (seconds)

1. packed training step vs a loop of one forward pass per stream   (training_step.py)
2. cached vs uncached block generation, 10 ODE steps               (generation_cache.py)
3. latent vs direct tabletop policy, decisions per second          (control_rate.py)
4. achieved FLOP/s of the training step vs the matmul peak         (throughput.py)
5. growth of the packed-step time as K and the input length double (training_step.py)

Every figure is a median over repetitions after warm-up; the two sides of a ratio are timed
in turns. Everything runs on ONE CPU thread (``OMP_NUM_THREADS=1``, ``torch.set_num_threads(1)``)
and is timed in CPU seconds of that thread (``timing.clock``; see ``timing.py`` for why).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")     # before torch is imported
sys.path.insert(0, str(Path(__file__).resolve().parent))

import control_rate  # noqa: E402
import generation_cache  # noqa: E402
import throughput  # noqa: E402
import torch  # noqa: E402
import training_step  # noqa: E402
from timing import single_thread  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FULL = dict(train_blocks=(2, 4, 8), train_batches=(1, 16), train_reps=7, train_x_lens=(48, 96, 192),
            gen_blocks={1: (1, 2, 3, 4, 5, 6, 7, 8), 32: (1, 2, 4, 8)}, gen_steps=10, gen_reps=7,
            policy_reps=5, policy_decisions=160, policy_warmup=20,
            flops_batch=16, flops_blocks=4, flops_reps=5, peak_sizes=(1024, 2048),
            scale_blocks=(2, 4, 8, 16), scale_x_lens=(24, 48, 96, 192), scale_batch=16, scale_reps=5)
QUICK = dict(train_blocks=(2, 4), train_batches=(2,), train_reps=1, train_x_lens=(12,),
             gen_blocks={1: (1, 2), 2: (2,)}, gen_steps=2, gen_reps=1,
             policy_reps=1, policy_decisions=4, policy_warmup=1,
             flops_batch=2, flops_blocks=2, flops_reps=1, peak_sizes=(128,),
             scale_blocks=(1, 2), scale_x_lens=(8, 16), scale_batch=2, scale_reps=1)


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run(quick: bool = False, log=print) -> dict:
    """Measure everything; returns the JSON-ready results (see the module docstring)."""
    single_thread()
    p = QUICK if quick else FULL
    t0 = time.perf_counter()
    res: dict = {"meta": {"threads": torch.get_num_threads(), "torch": torch.__version__,
                          "cpu": cpu_name(), "quick": quick,
                          "clock": "thread CPU time (time.thread_time)",
                          "date": time.strftime("%Y-%m-%d %H:%M")}}
    log("1/5 packed training step vs per-stream loop")
    res["training_step"] = [row for B in p["train_batches"]
                            for row in training_step.packed_vs_loop(p["train_blocks"], B, p["train_reps"])]
    res["training_step_input_length"] = [
        row for n in p["train_x_lens"]
        for row in training_step.packed_vs_loop((4,), max(p["train_batches"]), p["train_reps"], n)]
    log("2/5 cached vs uncached generation")
    res["generation_cache"] = [row for B, Ks in p["gen_blocks"].items()
                               for row in generation_cache.measure(Ks, p["gen_steps"], p["gen_reps"], B)]
    log("3/5 latent vs direct policy")
    res["control_rate"] = control_rate.measure(p["policy_reps"], p["policy_decisions"], p["policy_warmup"])
    log("4/5 achieved FLOP/s vs matmul peak")
    res["throughput"] = throughput.measure(p["flops_batch"], p["flops_blocks"], p["flops_reps"],
                                           p["peak_sizes"])
    log("5/5 scaling of the packed step")
    res["scaling"] = training_step.scaling(p["scale_blocks"], p["scale_x_lens"], p["scale_batch"],
                                           p["scale_reps"])
    res["checks"] = checks(res)
    res["meta"]["seconds"] = time.perf_counter() - t0
    return res


def _at(rows: list[dict], **kw) -> dict | None:
    return next((r for r in rows if all(r.get(k) == v for k, v in kw.items())), None)


def checks(res: dict) -> dict:
    """The targets of the issue: packed >= 3x the loop at K = 4 and growing with K (at the largest
    batch), cached >= 3x at K = 4 (batch 1), latent policy >= 0.8x direct (K = 3)."""
    B = max(r["batch"] for r in res["training_step"])
    train = [r["speedup"] for r in res["training_step"] if r["batch"] == B]
    packed4, cached4 = _at(res["training_step"], K=4, batch=B), _at(res["generation_cache"], K=4, batch=1)
    policy = _at(res["control_rate"]["rows"], K=3)
    return {"packed_vs_loop_K4_at_least_3x": None if packed4 is None else packed4["speedup"] >= 3,
            "packed_vs_loop_grows_with_K": all(a < b for a, b in zip(train, train[1:], strict=False)),
            "cached_vs_uncached_K4_batch1_at_least_3x": None if cached4 is None else cached4["speedup"] >= 3,
            "latent_vs_direct_policy_at_least_0.8x": None if policy is None else policy["ratio"] >= 0.8}


def table(res: dict) -> str:
    """The results as Markdown tables (``docs/benchmarks.md``, via ``python -m unildr_lab.docs_gen``)."""
    out = ["**1. Packed training step vs per-stream loop** (forward + backward of the joint loss)", "",
           "| batch | K | x tokens | packed s | loop s | speed-up | matmul FLOP ratio |",
           "|---|---|---|---|---|---|---|"]
    for r in res["training_step"] + res["training_step_input_length"]:
        out.append(f"| {r['batch']} | {r['K']} | {r['x_len']} | {r['packed_s']:.4f} | {r['loop_s']:.4f} "
                   f"| **{r['speedup']:.2f}x** | {r['flop_ratio']:.2f}x |")
    out += ["", "**2. Cached vs uncached block generation** (10 Euler steps per block, no decoding)", "",
            "| batch | K | cached s | uncached s | speed-up | matmul FLOP ratio |",
            "|---|---|---|---|---|---|"]
    for r in res["generation_cache"]:
        out.append(f"| {r['batch']} | {r['K']} | {r['cached_s']:.4f} | {r['uncached_s']:.4f} "
                   f"| **{r['speedup']:.2f}x** | {r['flop_ratio']:.2f}x |")
    cr = res["control_rate"]
    out += ["", f"**3. Latent vs direct tabletop policy** (batch 1, one chain every {cr['reason_every']} "
            f"decisions, {cr['decisions']} timed decisions per run)", "",
            "| blocks per chain | latent decisions/s | direct decisions/s | ratio |", "|---|---|---|---|"]
    for r in cr["rows"]:
        out.append(f"| {r['K']} | {r['latent_dps']:.1f} | {r['direct_dps']:.1f} | **{r['ratio']:.2f}x** |")
    tp = res["throughput"]
    out += ["", f"**4. Training throughput** (packed step, batch {tp['batch']}, K = {tp['K']})", "",
            "| dtype | GFLOP per step | step s | achieved GFLOP/s | matmul peak GFLOP/s | of peak |",
            "|---|---|---|---|---|---|"]
    for r in tp["rows"]:
        out.append(f"| {r['dtype']} | {r['step_gflop']:.2f} | {r['step_s']:.4f} | {r['achieved_gflops']:.1f} "
                   f"| {r['peak_gflops']:.1f} | **{100 * r['fraction_of_peak']:.1f}%** |")
    sc = res["scaling"]
    bk, xl = sc["blocks"], sc["input_length"]
    out += ["", f"**5. Scaling of the packed step** (batch {sc['batch']}; exponent = slope of log time "
            "vs log size)", "", "| series | sizes | seconds | exponent |", "|---|---|---|---|",
            f"| K doubles (x = {bk['x_len']} tokens) | {', '.join(map(str, bk['K']))} "
            f"| {', '.join(f'{s:.3f}' for s in bk['seconds'])} | **{bk['exponent']:.2f}** |",
            f"| x tokens double (K = {xl['K']}) | {', '.join(map(str, xl['x_len']))} "
            f"| {', '.join(f'{s:.3f}' for s in xl['seconds'])} | **{xl['exponent']:.2f}** |"]
    out += ["", "Targets: " + ", ".join(f"{k} = {v}" for k, v in res["checks"].items())]
    m = res["meta"]
    out += ["", f"torch {m['torch']}, {m['threads']} thread, {m['cpu']}, times in {m['clock']}, "
            f"{m['date']}, {m['seconds']:.0f} s wall{' (quick)' if m['quick'] else ''}"]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="tiny sizes, one repetition: a smoke run")
    ap.add_argument("--out", type=Path, default=None,
                    help="JSON path (default figures/benchmarks.json; with --quick a temporary file)")
    args = ap.parse_args(argv)
    out = args.out or (Path(tempfile.gettempdir()) / "unildr_benchmarks_quick.json" if args.quick
                       else ROOT / "figures" / "benchmarks.json")
    res = run(args.quick, log=lambda s: print(s, file=sys.stderr, flush=True))
    print(table(res))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"\nwrote {out}", file=sys.stderr)
    if out.resolve() == (ROOT / "figures" / "benchmarks.json").resolve():
        from unildr_lab import docs_gen

        for path in docs_gen.write():           # docs/benchmarks.md's generated tables
            print(f"updated {path}", file=sys.stderr)
    return res


if __name__ == "__main__":
    main()
