"""experiments/curve.py: the learning-curve script the README cites runs, parses its fields and
prints one evaluation line per interval."""

import importlib.util
import json
import re
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def load_curve():
    spec = importlib.util.spec_from_file_location("curve", ROOT / "experiments" / "curve.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_curve_prints_an_evaluation_every_interval(capsys):
    curve = load_curve()
    curve.main(["--variant", "unildr", "--steps", "4", "--every", "2", "--n", "6",
                "t.max_hops=2", "m.hidden_size=32", "m.num_layers=1", "m.num_heads=2",
                "r.batch_size=4"])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("step")]
    assert [int(re.match(r"step\s+(\d+)", ln).group(1)) for ln in lines] == [2, 4]
    for ln in lines:
        acc = float(re.search(r"accuracy (\d\.\d+)", ln).group(1))
        assert 0 <= acc <= 1 and "by hops {" in ln and "'diff'" in ln


def test_curve_follows_a_tabletop_run_and_keeps_it(capsys, tmp_path):
    curve = load_curve()
    curve.main(["--task", "tabletop", "--steps", "2", "--every", "2", "--n", "3", "--out", str(tmp_path),
                "t.demos_per_family=2", "t.max_steps=[5, 5, 5]", "m.hidden_size=32", "m.num_layers=1",
                "m.num_heads=2", "m.action_steps=2", "r.batch_size=4"])
    lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("step")]
    assert len(lines) == 1 and lines[0].startswith("step     2")
    assert 0 <= float(re.search(r"success (\d\.\d+)", lines[0]).group(1)) <= 1
    assert "by family {'pick_place'" in lines[0] and "by hops {" in lines[0]
    assert (tmp_path / "model.safetensors").exists() and (tmp_path / "metrics.json").exists()


def test_curve_fields_are_typed_and_bad_ones_named():
    curve = load_curve()
    t, m, r = curve.parse_fields(["t.grid=3", "t.distinct_colours=false", "m.d_latent=8", "r.lr=0.003",
                                  "r.note=text"])
    assert t == {"grid": 3, "distinct_colours": False} and m == {"d_latent": 8}
    assert r == {"lr": 0.003, "note": "text"}
    with pytest.raises(SystemExit, match="expected t.FIELD=V, m.FIELD=V or r.FIELD=V, got 'x.grid=3'"):
        curve.parse_fields(["x.grid=3"])



def load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def tiny_tabletop_runs(tmp_path_factory):
    """A tiny latent and a tiny direct tabletop policy (3 steps each), as checkpoint folders."""
    from unildr_lab.runs import train
    from unildr_lab.tasks import get_task

    root = tmp_path_factory.mktemp("tabletop")
    tiny = dict(hidden_size=32, num_layers=1, num_heads=2, d_latent=8)
    for variant in ("unildr", "direct"):
        task = get_task("tabletop", demos_per_family=2, max_steps=(6, 6, 6))
        train("tabletop", variant, 0, root / variant, steps=3, task=task, progress=False, batch_size=4,
              model_overrides=tiny)
    return root


def test_tabletop_diagnosis_prints_every_measure(tiny_tabletop_runs, capsys):
    diagnose = load_script("tabletop_diagnose")
    diagnose.main([str(tiny_tabletop_runs / "unildr"), "--n", "8", "--hops", "3"])
    out = capsys.readouterr().out
    for key in ("target pose (generated chain)", "target pose (teacher chain)",
                "target pose (zeroed chain)", "block 1 (", "by the keyframe ahead",
                "relay hop blocks nearest the right pad's", "relay, block 1 (state): spread"):
        assert key in out
    shares = re.findall(r"block \d: (\d\.\d\d) / (\d\.\d\d) \(n=(\d+)\)", out)
    assert shares and all(0 <= float(a) <= 1 and 0 <= float(b) <= 1 for a, b, _ in shares)
    assert sum(int(n) for *_, n in shares) >= 3                 # every hop block of 3 demos
    diagnose.main([str(tiny_tabletop_runs / "direct"), "--n", "8"])
    out = capsys.readouterr().out
    assert "target pose (generated chain)" in out and "teacher chain" not in out


def test_tabletop_table_measures_every_condition(tiny_tabletop_runs, tmp_path, capsys):
    import json

    table = load_script("tabletop_table")
    out_json = tmp_path / "t.json"
    table.main(["--n", "4", "--rate-repeats", "2", "--rate-decisions", "5",
                "--direct", str(tiny_tabletop_runs / "direct"),
                "--unildr", str(tiny_tabletop_runs / "unildr"),
                "--json", str(out_json)])
    out = capsys.readouterr().out
    assert "| unildr, cross chain |" in out and "ratio" in out and "2+ hops" in out
    res = json.loads(out_json.read_text())
    assert len(res["rows"]) == 1 + 4 and len(res["decisions_per_second"]["unildr"]) == 2
    assert {(r["policy"], r["intervention"]) for r in res["rows"]} == {
        ("direct", "intact"), *(("unildr", iv) for iv in table.INTERVENTIONS)}
    assert all(r["n_rollouts"] == 4 and 0 <= r["success"] <= 1 and r["train_seed"] == 0
               and r["data_seed"] == table.HELD_OUT_SEED for r in res["rows"])
    assert table.markdown(res) in out                          # the stored result renders the same
    row = {"by_hops": {"1": 1.0, "2": 0.5, "3": 0.0}, "n_by_hops": {"1": 5, "2": 2, "3": 2}}
    assert table.two_plus(row) == 0.25                         # 2+ hops, weighted by their counts


def test_step_time_prints_the_time_and_the_tokens_of_each_pass(capsys):
    step_time = load_script("step_time")
    step_time.main(["--task", "pointer-chase", "--steps", "2", "m.hidden_size=16", "m.num_layers=1"])
    out = capsys.readouterr().out
    # the time is printed (the regex needs it) but not judged: it is the machine's, and a fast one
    # rounds a step of this tiny model to "0 ms"; timings belong in benchmarks/
    _, tokens, rows = re.search(r"(\d+) ms/step, tokens per pass \[(.*)\] in packed rows of \[(.*)\]",
                                out).groups()
    assert len(tokens.split(",")) == 2                          # encoding; continuation + diffusion
    assert all(int(r) >= int(n) for n, r in zip(tokens.split(","), rows.split(","), strict=True))
    step_time.main(["--task", "pointer-chase", "--variant", "direct", "--steps", "1", "m.hidden_size=16"])
    assert len(re.search(r"tokens per pass \[(.*)\]", capsys.readouterr().out).group(1).split(",")) == 1
    step_time.main(["--task", "pointer-chase", "--steps", "1", "m.hidden_size=16", "r.batch_size=4"])
    assert "(batch 4)" in capsys.readouterr().out
    step_time.main(["--task", "pointer-chase", "--steps", "1", "--padding", "--passes", "--windows", "2",
                    "m.hidden_size=16"])
    out = capsys.readouterr().out
    for name in ("padding skipped", "padding computed", "x shared", "one call per pass"):
        assert len(re.search(rf"{name}: ms/step (.*), median", out).group(1).split(" / ")) == 2
    assert re.search(r"padding skipped / padding computed: \d+\.\d\d", out)   # two windows each,
    assert re.search(r"x shared / one call per pass: \d+\.\d\d", out)         # then the ratio
    step_time.main(["--task", "pointer-chase", "--steps", "3", "--data", "r.batch_size=4"])
    lines = capsys.readouterr().out.splitlines()
    labels = ["a task object", "a second task object of the same config"]
    assert [re.fullmatch(r"pointer-chase batch 0 of 4, (.*) \(with its lazy data\): "
                         r"\d+\.\d s, \d+\.\d s of CPU", x).group(1) for x in lines[::2]] == labels
    assert [re.fullmatch(r"pointer-chase batches 1..3 of 4, (.*): \d+\.\d ms a batch "
                         r"\(\d+\.\d ms of CPU\)", x).group(1) for x in lines[1::2]] == labels
    step_time.main(["--task", "pointer-chase", "--steps", "2", "--parts", "m.hidden_size=16"])
    parts = re.findall(r"^  (.*): \d+\.\d ms a step$", capsys.readouterr().out, flags=re.M)
    assert parts == ["checking the batch", "pass 1", "embedding x", "passes 2 and 3",
                     "the rest of the loss", "backward (every pass)", "optimizer"]
    task, cfg = step_time.configured("pointer-chase", "direct", {}, {"hidden_size": 16})
    model = step_time.UniLaDiR(cfg)
    opt = step_time.adamw(model.parameters(), 1e-3)
    ms = step_time.phases(model, opt, [task.batch(0, 4, 0)])
    assert "pass 2 alone" in ms and "passes 2 and 3" not in ms       # direct: no diffusion pass
    assert not set(step_time.PHASES) & set(vars(model))               # the timers are taken off
    with pytest.raises(SystemExit, match="expected t.FIELD=V, m.FIELD=V or r.FIELD=V"):
        step_time.main(["x.grid=3"])


def test_tabletop_diagnosis_on_training_scenes_uses_the_training_demos_scenes(tiny_tabletop_runs, capsys):
    from unildr_lab.runs import load_run

    diagnose = load_script("tabletop_diagnose")
    _, task, _ = load_run(tiny_tabletop_runs / "unildr")
    demos, _ = diagnose._first_frames(task, "relay", 2, 0, train=True)
    assert demos and {d.seed for d in demos} <= set(range(task.cfg.demos("relay")))  # demo_seed 0
    held_out, _ = diagnose._first_frames(task, "relay", 2, 0)
    assert not {d.seed for d in held_out} & {d.seed for d in task.demos}
    diagnose.main([str(tiny_tabletop_runs / "unildr"), "--n", "4", "--hops", "2", "--train-scenes"])
    assert "free / teacher-forced, training scenes:" in capsys.readouterr().out


def test_tabletop_failures_sorts_every_rollout(tiny_tabletop_runs, capsys):
    failures = load_script("tabletop_failures")
    failures.main([str(tiny_tabletop_runs / "unildr"), "--family", "stack", "--n", "3"])
    lines = capsys.readouterr().out.splitlines()[1:]
    counts = {ln.strip().rsplit(": ", 1)[0]: int(ln.rsplit(": ", 1)[1]) for ln in lines}
    assert list(counts) == list(failures.OUTCOMES) and sum(counts.values()) == 3
    with pytest.raises(SystemExit, match="--family must be one of"):
        failures.main([str(tiny_tabletop_runs / "unildr"), "--family", "sort", "--n", "1"])
    failures.main([str(tiny_tabletop_runs / "unildr"), "--family", "relay", "--n", "4"])
    rows = re.findall(r"(\d) hop\(s\): (.*)", capsys.readouterr().out)
    placed = [dict(p.rsplit(" ", 1) for p in row.split(", ")) for _, row in rows]
    assert all(list(p) == list(failures.PLACES) for p in placed)      # every place, in order
    assert sum(int(v) for p in placed for v in p.values()) == 4       # each rollout counted once


def test_compile_time_times_three_windows_and_names_a_failing_batch(capsys, monkeypatch):
    compile_time = load_script("compile_time")
    small = ["--batches", "12", "m.hidden_size=16", "m.num_layers=1", "r.batch_size=2"]
    compile_time.main(["eager", *small])
    out = capsys.readouterr().out
    assert "eager unildr, fused attention" in out and "first 12 steps" in out
    assert len(out.split("ms a step ")[1].split(" / ")) == 3
    fused = compile_time.tiny.F
    compile_time.main(["eager", "--attention", "explicit", *small])
    assert "eager unildr, explicit attention" in capsys.readouterr().out
    assert compile_time.tiny.F is fused                         # the backbone's attention restored
    q, k, v = torch.randn(3, 2, 5, 4, dtype=torch.float64).unbind(0)
    causal = torch.ones(5, 5, dtype=torch.bool).tril()
    mask = torch.zeros(5, 5, dtype=torch.float64).masked_fill_(~causal, float("-inf"))
    torch.testing.assert_close(compile_time.explicit_attention(q, k, v, mask),   # float64 roundoff
                               torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask))
    calls = []
    real = compile_time.UniLaDiR.loss

    def third_fails(self, batch):           # a compiled step that breaks on one batch's shapes
        calls.append(1)
        if len(calls) == 3:
            raise AssertionError("expected size 2==2, stride 1==2\nmore")
        return real(self, batch)
    monkeypatch.setattr(compile_time.UniLaDiR, "loss", third_fails)
    with pytest.raises(SystemExit, match="the step on batch 2 failed: AssertionError: expected size"):
        compile_time.main(["eager", *small])
    with pytest.raises(SystemExit):
        compile_time.main(["eager", "--batches", "5"])


def test_hop_sweep_trains_each_knob_setting_reuses_finished_runs_and_refuses_others(tmp_path, capsys):
    import json

    from unildr_lab.checkpoint import CheckpointError

    sweep = load_script("hop_sweep")
    tiny = ["--steps", "2", "--n", "6", "t.demos_per_family=2", "t.max_steps=[6,6,6]", "m.hidden_size=32",
            "m.num_layers=1", "m.num_heads=2", "m.d_latent=8", "r.batch_size=4"]
    runs, out_json = tmp_path / "runs", tmp_path / "sweep.json"
    sweep.main(["--hops", "1", "2", "--seeds", "0", "--runs", str(runs), "--json", str(out_json), *tiny])
    out = capsys.readouterr().out
    res = json.loads(out_json.read_text())
    assert res["trained"] == 4 and res["reused"] == 0
    assert {(r["policy"], r["relay_hops"]) for r in res["rows"]} == {
        (p, h) for p in ("unildr", "direct") for h in (1, 2)}
    for r in res["rows"]:                          # each run was trained and evaluated at its knob
        saved = json.loads((runs / f"{r['policy']}-h{r['relay_hops']}-s0" / "config.json").read_text())
        assert saved["task_config"]["relay_hops"] == r["relay_hops"]
        assert r["n_rollouts"] == 6 and set(r["by_hops"]) <= {str(k) for k in range(1, r["relay_hops"] + 1)}
    assert sweep.markdown(res) in out and "`relay_hops=2`" in out
    gap = sweep.gaps(res["rows"], 1)[0]
    u, d = (next(r for r in res["rows"] if r["policy"] == p and r["relay_hops"] == 1)
            for p in ("unildr", "direct"))
    assert gap == 100 * (u["by_task"]["relay"] - d["by_task"]["relay"])
    # a second call reuses the finished runs without training them again
    weights = runs / "unildr-h2-s0" / "model.safetensors"
    before = weights.stat().st_mtime_ns
    sweep.main(["--hops", "2", "--seeds", "0", "--runs", str(runs), "--json", str(out_json), *tiny])
    assert json.loads(out_json.read_text())["reused"] == 2 and weights.stat().st_mtime_ns == before
    # a folder trained at another hop count is not reported as this one
    (runs / "direct-h3-s0").mkdir()
    for name in ("config.json", "metrics.json"):
        (runs / "direct-h3-s0" / name).write_bytes((runs / "direct-h2-s0" / name).read_bytes())
    with pytest.raises(CheckpointError, match=r"task_config\.relay_hops: 2 -> 3"):
        sweep.main(["--hops", "3", "--seeds", "0", "--runs", str(runs), *tiny])
    assert not (runs / "unildr-h3-s0").exists()     # refused before anything was trained
    with pytest.raises(SystemExit, match="--hops"):
        sweep.main(["t.relay_hops=2"])
    # a training hop mix, the preset's or one passed in, keeps its 1-hop share at every knob setting
    assert sweep._task(2, {}).cfg.relay_hop_weights == pytest.approx((5 / 9, 4 / 9))
    carried = sweep._task(2, {"relay_hop_weights": [6, 2, 1]}).cfg.relay_hop_weights
    assert carried == pytest.approx((2 / 3, 1 / 3))
    assert sweep._task(1, {}).cfg.relay_hop_weights is None


def test_compare_runs_says_same_only_for_the_same_runs(tmp_path, capsys):
    from unildr_lab import runs

    compare = load_script("compare_runs")
    kw = dict(steps=3, progress=False, model_overrides={"hidden_size": 16, "num_layers": 1}, batch_size=2)
    for root in ("a", "b"):
        for folder in ("unildr/seed0", "prefix-unildr/seed0"):
            runs.train("pointer-chase", "unildr", 0, tmp_path / root / "pointer-chase" / folder, **kw)
    runs.train("pointer-chase", "unildr", 1, tmp_path / "a" / "pointer-chase" / "unildr" / "seed1", **kw)
    runs.train("pointer-chase", "unildr", 2, tmp_path / "b" / "pointer-chase" / "unildr" / "seed1", **kw)
    assert compare.main([str(tmp_path / "a"), str(tmp_path / "b")]) == 1
    out = capsys.readouterr().out.splitlines()
    assert out[0] == "pointer-chase/unildr/seed0: same"
    assert out[1].startswith("pointer-chase/unildr/seed1: ") and "weight tensors differ" in out[1]
    assert "logged losses differ" in out[1] and out[2] == "1 of 2 runs the same"
    assert compare.main([str(tmp_path / "a"), str(tmp_path / "nothing")]) == 2
    capsys.readouterr()
    compare.main([str(tmp_path / "a"), str(tmp_path / "b"), "--seconds"])
    out = capsys.readouterr().out.splitlines()
    metrics = [tmp_path / r / "pointer-chase/unildr/seed0/metrics.json" for r in ("a", "b")]
    secs = [json.loads(m.read_text())["train_seconds"] for m in metrics]
    assert out[0] == f"pointer-chase/unildr/seed0: same | train_seconds {secs[0]:.0f} -> {secs[1]:.0f} s " \
                     f"({secs[1] / secs[0]:.2f})"
    assert re.fullmatch(r"train_seconds ratio \(second / first\) over 2 runs: mean \d+\.\d\d, "
                        r"\d+\.\d\d-\d+\.\d\d", out[-1])
