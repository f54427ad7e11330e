"""``benchmarks/run.py --quick``: every measurement runs end to end and the JSON has its keys."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

RUN = Path(__file__).resolve().parents[1] / "benchmarks" / "run.py"


def load_run():
    spec = importlib.util.spec_from_file_location("benchmarks_run", RUN)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_quick_run_writes_every_figure(tmp_path, capsys):
    out = tmp_path / "benchmarks.json"
    load_run().main(["--quick", "--out", str(out)])
    res = json.loads(out.read_text())
    assert set(res) == {"meta", "training_step", "training_step_input_length", "generation_cache",
                        "control_rate", "throughput", "scaling", "checks"}
    assert res["meta"]["quick"] and res["meta"]["threads"] == 1
    for row in res["training_step"]:
        assert {"K", "batch", "x_len", "packed_s", "loop_s", "speedup", "flop_ratio"} <= set(row)
        assert row["speedup"] > 0 and row["flop_ratio"] > 1      # the loop recomputes every prefix
    for row in res["generation_cache"]:
        assert {"K", "batch", "cached_s", "uncached_s", "speedup"} <= set(row)
    assert {"K", "latent_dps", "direct_dps", "ratio"} <= set(res["control_rate"]["rows"][0])
    assert [r["dtype"] for r in res["throughput"]["rows"]] == ["fp32", "bf16"]
    assert {"achieved_gflops", "peak_gflops", "fraction_of_peak"} <= set(res["throughput"]["rows"][0])
    for series in ("blocks", "input_length"):
        assert {"seconds", "exponent"} <= set(res["scaling"][series])
    assert set(res["checks"]) == {"packed_vs_loop_K4_at_least_3x", "packed_vs_loop_grows_with_K",
                                  "cached_vs_uncached_K4_batch1_at_least_3x",
                                  "latent_vs_direct_policy_at_least_0.8x"}
    assert "Packed training step" in capsys.readouterr().out
