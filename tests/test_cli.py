"""The command line (unildr_lab.cli, docs/design.md#commands): ``train`` writes a checkpoint
folder, ``evaluate`` prints and writes JSON under every intervention, ``variants`` lists the
presets, and bad input exits non-zero with a message naming the problem
(docs/design.md#what-counts-as-working)."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from unildr_lab import runs
from unildr_lab.cli import main
from unildr_lab.seeds import HELD_OUT_SEED, held_out_seed
from unildr_lab.variants import INTERVENTIONS, VARIANTS

RESULT_KEYS = {"accuracy", "n", "by_hops", "n_by_hops", "at_least_hops", "mean_blocks", "stop_correct",
               "intervention", "unchanged", "data_seed", "checkpoint", "task", "variant", "train_seed"}
TINY = dict(hidden_size=32, num_layers=1, num_heads=2, d_latent=8, n_query=2)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, str]:
    """``train`` on pointer-chase with the task's model preset: 3 steps of 4 examples (~2 s)."""
    out = tmp_path_factory.mktemp("cli") / "run"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        rc = main(["train", "--task", "pointer-chase", "--variant", "unildr", "--seed", "0",
                   "--steps", "3", "--batch-size", "4", "--out", str(out), "--quiet"])
    assert rc == 0
    return out, stdout.getvalue()


@pytest.fixture(scope="module")
def direct(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "direct"
    runs.train("pointer-chase", "direct", 0, out, steps=2, progress=False, model_overrides=TINY,
               batch_size=4)
    return out


def evaluate(capsys, folder: Path, *args: str) -> tuple[int, dict | None, str]:
    """Run ``evaluate`` in-process: (exit code, the JSON it printed or None, stderr)."""
    rc = main(["evaluate", str(folder), "--n", "8", "--quiet", *args])
    out, err = capsys.readouterr()
    return rc, (json.loads(out) if rc == 0 else None), err


# --- train --------------------------------------------------------------------------------------

def test_train_writes_a_checkpoint_folder(trained):
    out, stdout = trained
    assert {"model.safetensors", "config.json", "metrics.json"} <= {p.name for p in out.iterdir()}
    cfg = json.loads((out / "config.json").read_text())
    assert (cfg["task"], cfg["variant"], cfg["seed"], cfg["step"]) == ("pointer-chase", "unildr", 0, 3)
    assert cfg["train"]["batch_size"] == 4
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["steps"] == 3
    assert stdout.startswith("trained pointer-chase/unildr seed 0: 3 steps in ")
    assert f"final loss {metrics['history'][-1]['total']:.4f} -> {out}" in stdout


# --- evaluate -----------------------------------------------------------------------------------

def test_evaluate_prints_and_writes_json(trained, capsys, tmp_path):
    path = tmp_path / "deep" / "res.json"
    rc, shown, _ = evaluate(capsys, trained[0], "--json", str(path))
    assert rc == 0
    written = json.loads(path.read_text())
    assert RESULT_KEYS <= shown.keys() and "correct" not in shown      # the print leaves the list out
    assert {k: written[k] for k in shown if k != "seconds"} == {k: v for k, v in shown.items()
                                                                  if k != "seconds"}
    assert len(written["correct"]) == 8 and written["accuracy"] == sum(written["correct"]) / 8
    assert (shown["n"], shown["intervention"], shown["task"]) == (8, "intact", "pointer-chase")
    assert (shown["variant"], shown["train_seed"], shown["data_seed"]) == ("unildr", 0, held_out_seed(0))
    assert sum(shown["n_by_hops"].values()) == 8 and shown["by_hops"].keys() == shown["n_by_hops"].keys()
    assert all(0 <= v <= 1 for v in shown["by_hops"].values())
    hops = sorted(shown["n_by_hops"], key=int)
    for h in hops:                                  # accuracy over the examples with >= h hops
        ks = [k for k in hops if int(k) >= int(h)]
        n = shown["n_by_hops"]
        want = sum(shown["by_hops"][k] * n[k] for k in ks) / sum(n[k] for k in ks)
        assert shown["at_least_hops"][h] == pytest.approx(want)
    assert shown["at_least_hops"][hops[0]] == pytest.approx(shown["accuracy"])
    assert 0 <= shown["stop_correct"] <= 1 and 0 <= shown["mean_blocks"] <= 8


def test_evaluate_data_seed(trained, capsys):
    _, a, _ = evaluate(capsys, trained[0], "--data-seed", "5")
    _, b, _ = evaluate(capsys, trained[0], "--data-seed", "5")
    _, c, _ = evaluate(capsys, trained[0], "--data-seed", "6")
    assert a["data_seed"] == 5
    assert {k: v for k, v in a.items() if k != "seconds"} == {k: v for k, v in b.items() if k != "seconds"}
    assert a["n_by_hops"] != c["n_by_hops"] or a["mean_blocks"] != c["mean_blocks"]


def test_evaluate_with_another_inference_setting(trained, capsys):
    """``--set`` evaluates the same weights sampled another way: the result is that of the model
    loaded with the setting, the JSON names it, and a field the weights depend on is refused."""
    from unildr_lab.evaluate import evaluate_answers

    rc, res, _ = evaluate(capsys, trained[0], "--set", "ode_steps=1", "--set", "ode_method=midpoint")
    assert rc == 0 and res["settings"] == {"ode_steps": 1, "ode_method": "midpoint"}
    model, task, _ = runs.load_run(trained[0], ode_steps=1, ode_method="midpoint")
    assert (model.cfg.ode_steps, model.cfg.ode_method) == (1, "midpoint")
    again = evaluate_answers(model, task, n=8, data_seed=held_out_seed(0))
    assert res["accuracy"] == again["accuracy"] and res["mean_blocks"] == again["mean_blocks"]
    rc, _, err = evaluate(capsys, trained[0], "--set", "hidden_size=16")
    assert rc == 2 and "'hidden_size' is not an inference setting: the weights were trained with it" in err
    with pytest.raises(SystemExit):
        evaluate(capsys, trained[0], "--set", "ode_steps")
    assert "expected FIELD=V, got 'ode_steps'" in capsys.readouterr().err


@pytest.mark.parametrize("intervention", INTERVENTIONS)
def test_every_intervention(trained, capsys, intervention):
    rc, res, _ = evaluate(capsys, trained[0], "--intervention", intervention)
    assert rc == 0 and res["intervention"] == intervention
    _, intact, _ = evaluate(capsys, trained[0])
    # paired: the same examples and the same generated chains, changed only afterwards
    for k in ("n_by_hops", "mean_blocks", "stop_correct", "data_seed"):
        assert res[k] == intact[k], k
    assert intact["unchanged"] == 0 and 0 <= res["unchanged"] <= 8


def test_evaluate_as_a_module_in_a_subprocess(trained, tmp_path):
    path = tmp_path / "res.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "unildr_lab", "evaluate", str(trained[0]), "--n", "4",
                           "--intervention", "zeroed", "--json", str(path), "--quiet"],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    shown, written = json.loads(proc.stdout), json.loads(path.read_text())
    assert shown["intervention"] == written["intervention"] == "zeroed" and written["n"] == 4


def test_a_direct_checkpoint_evaluates_intact(direct, capsys):
    rc, res, _ = evaluate(capsys, direct)
    assert rc == 0 and res["variant"] == "direct" and res["mean_blocks"] == 0


@pytest.mark.parametrize("intervention", [i for i in INTERVENTIONS if i != "intact"])
def test_a_direct_checkpoint_rejects_interventions(direct, capsys, intervention):
    rc, _, err = evaluate(capsys, direct, "--intervention", intervention)
    assert rc == 2
    assert f"--intervention {intervention} needs a latent chain" in err and "'direct'" in err


# --- variants -----------------------------------------------------------------------------------

def test_variants_lists_every_variant(capsys):
    assert main(["variants"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split()[0] for line in lines] == list(VARIANTS)
    assert "the full method" in lines[0]


def test_no_command_prints_help(capsys):
    assert main([]) == 0
    out = capsys.readouterr().out
    assert all(c in out for c in ("train", "evaluate", "variants"))


# --- bad input ----------------------------------------------------------------------------------

@pytest.mark.parametrize("argv,message", [
    (["train", "--task", "maze", "--out", "x"], "argument --task: invalid choice: 'maze'"),
    (["train", "--variant", "nope", "--out", "x"], "argument --variant: invalid choice: 'nope'"),
    (["train", "--steps", "0", "--out", "x"], "argument --steps: must be >= 1, got 0"),
    (["train", "--batch-size", "-2", "--out", "x"], "argument --batch-size: must be >= 1, got -2"),
    (["train", "--steps", "ten", "--out", "x"], "argument --steps: expected an integer, got 'ten'"),
    (["train"], "the following arguments are required: --out"),
    (["evaluate", "somewhere", "--n", "0"], "argument --n: must be >= 1, got 0"),
    (["evaluate", "somewhere", "--intervention", "scrambled"], "argument --intervention: invalid choice"),
    (["fly"], "invalid choice: 'fly'"),
])
def test_bad_arguments_exit_with_a_message(capsys, argv, message):
    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    assert message in capsys.readouterr().err


def test_a_missing_checkpoint_folder(capsys, tmp_path):
    rc = main(["evaluate", str(tmp_path / "nowhere"), "--n", "4", "--quiet"])
    out, err = capsys.readouterr()
    assert rc == 2 and out == ""
    assert err.startswith("unildr-lab evaluate: error: ")
    assert f"{tmp_path / 'nowhere' / 'config.json'} does not exist" in err


def test_a_checkpoint_of_another_configuration(trained, capsys, tmp_path):
    folder = tmp_path / "edited"
    folder.mkdir()
    for name in ("model.safetensors", "config.json"):
        (folder / name).write_bytes((trained[0] / name).read_bytes())
    cfg = json.loads((folder / "config.json").read_text())
    cfg["model"]["hidden_size"] *= 2
    (folder / "config.json").write_text(json.dumps(cfg))
    rc = main(["evaluate", str(folder), "--n", "4", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "was written for another configuration" in err and "shape mismatch" in err


def test_an_unknown_variant_for_the_task(capsys, tmp_path):
    rc = main(["train", "--task", "pointer-chase", "--variant", "unify-image-state", "--steps", "1",
               "--out", str(tmp_path / "x"), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "variant 'unify-image-state' applies to ('tabletop',), not 'pointer-chase'" in err
    assert not (tmp_path / "x").exists()


def test_diagnose_reports_teacher_and_generated_chains(tmp_path, capsys):
    from unildr_lab.diagnose import chain_diagnostics
    from unildr_lab.tasks import get_task

    out = tmp_path / "run"
    tiny = dict(hidden_size=32, num_layers=1, num_heads=2, d_latent=8, n_query=2)
    model = runs.train("pointer-chase", "unildr", 0, out, steps=2, progress=False, batch_size=4,
                       model_overrides=tiny)
    assert main(["diagnose", str(out), "--n", "6", "--json", str(tmp_path / "d.json")]) == 0
    res = json.loads((tmp_path / "d.json").read_text())
    for key in ("teacher_forced", "generated", "block_rel_err", "z_spread", "target_floor"):
        assert key in res
    assert 0 <= res["teacher_forced"] <= 1 and 0 <= res["generated"] <= 1
    assert res["target_floor"]["image"] > 0 and res["data_seed"] == held_out_seed(0)
    # the floor is the variance of the image teacher targets across examples
    task = get_task("pointer-chase")
    imgs = [s.gt for e in task.sample(6, seed=held_out_seed(0)) for s in e.steps if s.modality == "image"]
    import torch
    # against a float64 reference: the kit's float32 variance over the N = 7 images and mean over
    # F = 48 features are within (N + F) u = 3.3e-6 relative of it on any processor (1e-6 absolute,
    # 4.5e-6 relative, was not derived); a wrong floor (a std, a dropped image) is off by far more
    want = float(torch.stack(imgs).double().var(0).mean())
    assert res["target_floor"]["image"] == pytest.approx(want, rel=1e-5, abs=0)
    # one error per block position of the teacher chains, each a non-negative ratio
    d = chain_diagnostics(model, task, n=6)
    longest = max(e.n_steps for e in task.sample(6, seed=HELD_OUT_SEED))
    assert set(d["block_rel_err"]) == set(range(1, longest + 1))
    assert all(v >= 0 for v in d["block_rel_err"].values()) and d == chain_diagnostics(model, task, n=6)
    direct = runs.train("pointer-chase", "direct", 0, tmp_path / "direct", steps=1, progress=False,
                        batch_size=2, model_overrides=tiny)
    with pytest.raises(ValueError, match="latent chain"):
        chain_diagnostics(direct, task, n=2)
