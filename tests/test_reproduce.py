"""A miniature ``reproduce``: two variants of pointer-chase, tiny model, a few steps, two seeds."""

import csv
import json
from pathlib import Path

import pytest

from unildr_lab import cli
from unildr_lab.analyses import ANALYSES, COLUMNS, merge, results_markdown, summarise, verdict
from unildr_lab.reproduce import FULL, QUICK, Plan, canonical, reproduce
from unildr_lab.seeds import held_out_seed
from unildr_lab.variants import INTERVENTIONS, VARIANTS

TINY = dict(hidden_size=32, num_layers=1, num_heads=2, d_latent=8, n_query=2)
PLAN = Plan(tasks=("pointer-chase",), seeds=(0, 1), analyses=("baseline",), steps={"pointer-chase": 3},
            eval_n={"pointer-chase": 6}, model_overrides={"pointer-chase": TINY},
            train_overrides={"pointer-chase": {"batch_size": 4}})


@pytest.fixture(scope="module")
def done(tmp_path_factory):
    root = tmp_path_factory.mktemp("repro")
    res = reproduce(PLAN, root / "runs", root / "figures", progress=False)
    return root, res


def test_an_in_process_run_leaves_the_thread_count_as_it_was(tmp_path):
    # with one job the runs train in this process on cpu_count // jobs threads; a later run of the
    # same process (a notebook, a test) must not inherit that count (it changes the weights'
    # bits: docs/reproducibility.md)
    import torch
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        plan = Plan(tasks=("pointer-chase",), seeds=(0,), analyses=("baseline",), steps={"pointer-chase": 1},
                    eval_n={"pointer-chase": 2}, model_overrides={"pointer-chase": TINY},
                    train_overrides={"pointer-chase": {"batch_size": 2}})
        reproduce(plan, tmp_path / "runs", tmp_path / "figures", progress=False, jobs=1)
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_files_and_columns(done):
    root, res = done
    fig = root / "figures"
    for name in ("results.csv", "results.json", "RESULTS.md", "baseline.png", "interventions.png"):
        assert (fig / name).stat().st_size > 0, name
    with open(fig / "results.csv") as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == COLUMNS
    # direct: intact only; unildr: every intervention; two seeds each
    assert len(rows) == 2 * 1 + 2 * len(INTERVENTIONS)
    assert {(r["variant"], r["intervention"]) for r in rows} == (
        {("direct", "intact")} | {("unildr", iv) for iv in INTERVENTIONS})
    for r in rows:
        assert r["metric"] == "accuracy" and 0 <= float(r["value"]) <= 1 and r["n"] == "6"
        assert int(r["eval_seed"]) == held_out_seed(int(r["train_seed"]))
        assert r["commit"]
    stored = json.loads((fig / "results.json").read_text())
    assert stored["columns"] == list(COLUMNS) and len(stored["rows"]) == len(rows)
    assert stored["meta"]["plan"]["seeds"] == [0, 1] and stored["meta"]["wall_seconds"] > 0
    assert all("detail" in r for r in stored["rows"])


def test_results_md_numbers_come_from_results_json(done):
    root, _ = done
    fig = root / "figures"
    stored = json.loads((fig / "results.json").read_text())
    md = (fig / "RESULTS.md").read_text()
    s = summarise(stored["rows"], "pointer-chase", "unildr")
    assert f"{s['mean']:.3f} ± {s['std']:.3f}" in md
    assert stored["meta"]["commit"] in md and "unildr-lab reproduce" in md
    # edit results.json and re-render: RESULTS.md follows the file, not the run
    for r in stored["rows"]:
        if r["variant"] == "direct":
            r["value"] = 0.123
    assert "0.123 ± 0.000" in results_markdown(stored["rows"], stored["meta"])


def test_finished_runs_are_not_redone(done, monkeypatch):
    root, res = done
    import unildr_lab.runs as runs

    def boom(*a, **k):
        raise AssertionError("a finished run was trained again")
    monkeypatch.setattr(runs, "train", boom)
    again = reproduce(PLAN, root / "runs", root / "figures2", progress=False)
    assert [r["value"] for r in again["rows"]] == [r["value"] for r in res["rows"]]
    assert res["meta"]["runs_trained"] == res["meta"]["runs_total"] == 4
    assert again["meta"]["runs_trained"] == 0 and again["meta"]["runs_total"] == 4
    md = (root / "figures2" / "RESULTS.md").read_text()
    assert "this invocation trained 0 of 4 runs" in md
    assert "this invocation trained" not in (root / "figures" / "RESULTS.md").read_text()


def test_report_rewrites_results_md_from_results_json(done, tmp_path):
    root, _ = done
    import shutil
    shutil.copy(root / "figures" / "results.json", tmp_path / "results.json")
    stored = json.loads((tmp_path / "results.json").read_text())
    for r in stored["rows"]:
        if r["variant"] == "direct":
            r["value"] = 0.321
    (tmp_path / "results.json").write_text(json.dumps(stored))
    assert cli.main(["reproduce", "--report", "--out", str(tmp_path)]) == 0
    md = (tmp_path / "RESULTS.md").read_text()
    assert "0.321 ± 0.000" in md and stored["meta"]["commit"] in md
    assert (tmp_path / "baseline.png").stat().st_size > 0
    assert cli.main(["reproduce", "--report", "--out", str(tmp_path / "nothing")]) == 2


def _relabelled(stored: dict, task: str, commit: str, command: str) -> dict:
    """``stored`` as if another invocation, at another commit, had produced it for ``task``."""
    rows = [{**r, "task": task, "commit": commit, "value": round(1 - r["value"], 3)} for r in stored["rows"]]
    meta = {**stored["meta"], "commit": commit, "command": command, "wall_seconds": 7.0,
            "plan": {**stored["meta"]["plan"], "tasks": [task]}}
    return {**stored, "meta": meta, "rows": rows}


def test_merge_joins_invocations_of_different_tasks(done, tmp_path):
    root, _ = done
    from unildr_lab import docs_gen

    pc = json.loads((root / "figures" / "results.json").read_text())
    (tmp_path / "tt").mkdir()
    tt = _relabelled(pc, "tabletop", "abc1234", "unildr-lab reproduce --tasks tabletop")
    (tmp_path / "tt" / "results.json").write_text(json.dumps(tt))
    out = tmp_path / "joined"
    assert cli.main(["reproduce", "--merge", str(root / "figures"), str(tmp_path / "tt"),
                     "--out", str(out)]) == 0
    joined = json.loads((out / "results.json").read_text())
    meta = joined["meta"]
    assert meta["plan"]["tasks"] == ["pointer-chase", "tabletop"]
    assert [m["command"] for m in meta["parts"]] == [pc["meta"]["command"], tt["meta"]["command"]]
    assert meta["wall_seconds"] == round(pc["meta"]["wall_seconds"] + 7.0, 1)
    # every row keeps the commit it was produced at, in the json and the csv
    assert {(r["task"], r["commit"]) for r in joined["rows"]} == {
        ("pointer-chase", pc["meta"]["commit"]), ("tabletop", "abc1234")}
    with open(out / "results.csv") as f:
        assert {r["commit"] for r in csv.DictReader(f) if r["task"] == "tabletop"} == {"abc1234"}
    md = (out / "RESULTS.md").read_text()
    for task, src in (("pointer-chase", pc), ("tabletop", tt)):
        s = summarise(src["rows"], task, "unildr")
        assert f"{s['mean']:.3f} ± {s['std']:.3f}" in md
        assert src["meta"]["command"] in md and src["meta"]["commit"] in md
    table = docs_gen.headline_table(joined)
    assert "abc1234" in table and pc["meta"]["commit"] in table and "not run" not in table
    # a joined file joins again (its parts are kept, not nested)
    again = merge([out], tmp_path / "again")
    assert [m["commit"] for m in again["meta"]["parts"]] == [pc["meta"]["commit"], "abc1234"]


def test_merge_refuses_mixed_plans(done, tmp_path, capsys):
    root, _ = done
    pc = json.loads((root / "figures" / "results.json").read_text())
    with pytest.raises(ValueError, match="pointer-chase is in both"):
        merge([root / "figures", root / "figures"], tmp_path / "o")
    other = _relabelled(pc, "tabletop", "abc1234", "x")
    other["meta"]["plan"]["seeds"] = [0]
    (tmp_path / "tt").mkdir()
    (tmp_path / "tt" / "results.json").write_text(json.dumps(other))
    with pytest.raises(ValueError, match="seeds"):
        merge([root / "figures", tmp_path / "tt"], tmp_path / "o")
    assert cli.main(["reproduce", "--merge", str(tmp_path / "none"), "--out", str(tmp_path / "o")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_aliases_share_one_run():
    assert canonical("cont-unified") == canonical("joint") == canonical("flow") == "unildr"
    assert canonical("separate") == "cont-separate"
    assert canonical("l2") == "l2"


def test_the_pool_starts_the_longest_runs_first():
    """Most examples seen first (steps x batch, of the plan or the preset), then reasoning runs
    before ``direct``, then plan order: the short runs finish the pool."""
    from unildr_lab.reproduce import longest_first
    from unildr_lab.tasks import get_task

    def job(task, run, seed, steps=None, batch=None):
        return (task, run, seed, f"{task}/{run}/{seed}", steps, 4, ("intact",), {},
                {"batch_size": batch} if batch else {}, None)

    todo = [job("pointer-chase", "direct", 0), job("pointer-chase", "unildr", 0),
            job("tabletop", "direct", 0), job("tabletop", "l2", 0), job("tabletop", "l2", 1),
            job("pointer-chase", "unildr", 1, steps=10**6)]
    pc, tt = (get_task(t).train_preset() for t in ("pointer-chase", "tabletop"))
    assert tt["steps"] * tt["batch_size"] > pc["steps"] * pc["batch_size"]
    order = [(t, r, s) for t, r, s, *_ in longest_first(todo)]
    assert order == [("pointer-chase", "unildr", 1), ("tabletop", "l2", 0), ("tabletop", "l2", 1),
                     ("tabletop", "direct", 0), ("pointer-chase", "unildr", 0),
                     ("pointer-chase", "direct", 0)]
    small = [job("tabletop", "unildr", 0, batch=2), job("tabletop", "direct", 0)]
    assert [r for _, r, *_ in longest_first(small)] == ["direct", "unildr"]


def test_one_job_encodes_a_cold_frame_cache_entry_the_others_wait_or_run_elsewhere(tmp_path, monkeypatch):
    """On a cold cache the pool's second slot takes a job that reads no entry (pointer-chase)
    instead of a second job encoding the same frames; once the entry is written, or its
    encoder is done, tabletop jobs start side by side again."""
    from unildr_lab.reproduce import _cold_cache, next_ready
    from unildr_lab.tasks.tabletop import training_data as td

    monkeypatch.setenv(td.CACHE_ENV, str(tmp_path))
    entry = _cold_cache("tabletop")
    assert entry is not None and entry.startswith(str(tmp_path)) and _cold_cache("pointer-chase") is None

    def job(task, run, seed):
        return (task, run, seed, str(tmp_path / task / run / str(seed)), None, 4, ("intact",), {}, {}, None)

    waiting = [("prefix", ("tabletop", "unildr", 0, "p0")), ("prefix", ("tabletop", "unildr", 1, "p1")),
               ("run", job("tabletop", "direct", 0)), ("run", job("pointer-chase", "unildr", 0))]
    encodes = lambda w: entry if w[1][0] == "tabletop" and not Path(entry).exists() else None  # noqa: E731
    needs = lambda j: j[-1]                                                                     # noqa: E731
    assert next_ready(waiting, set(), set(), needs, encodes) == waiting[0]
    assert next_ready(waiting, set(), {entry}, needs, encodes) == waiting[3]        # not a 2nd encoder
    assert next_ready(waiting[:3], set(), {entry}, needs, encodes) is None          # the slot waits
    Path(entry).parent.mkdir(parents=True)
    Path(entry).write_bytes(b"")                                                    # written
    assert next_ready(waiting, set(), {entry}, needs, encodes) == waiting[0]
    assert _cold_cache("tabletop") is None
    monkeypatch.setenv(td.CACHE_ENV, "off")
    assert _cold_cache("tabletop") is None


def test_every_variant_is_in_an_analysis_and_plans_cover_both_toys():
    used = {v for a in ANALYSES.values() for v in a["variants"]}
    assert used | {"unildr"} >= set(VARIANTS) - {"unildr"}
    assert FULL.seeds == (0, 1, 2) and set(FULL.tasks) == set(QUICK.tasks) == {"pointer-chase", "tabletop"}
    assert "unify-image-state" in FULL.variants("tabletop")
    assert "unify-image-state" not in FULL.variants("pointer-chase")


def test_verdict():
    a, b = {"mean": 0.8, "std": 0.05}, {"mean": 0.6, "std": 0.05}
    assert verdict(a, b).startswith("agrees") and "+33.3% relative" in verdict(a, b)
    assert verdict(b, a).startswith("does not agree")
    assert verdict({"mean": 0.62, "std": 0.05}, b).startswith("same direction")
    assert verdict(None, b) == "—"
    one, other = {"mean": 0.8, "std": 0.0, "seeds": 1}, {"mean": 0.6, "std": 0.0, "seeds": 1}
    assert verdict(one, other).startswith("same direction, one seed")    # std 0 is no spread
    assert verdict(other, one).startswith("does not agree")


def test_cli_reproduce_rejects_unknown_analysis(capsys):
    with pytest.raises(SystemExit):
        cli.main(["reproduce", "--analyses", "nope"])
    assert "invalid choice" in capsys.readouterr().err


def test_tabletop_rows_report_success_over_rollouts(tmp_path):
    plan = Plan(tasks=("tabletop",), seeds=(0,), analyses=("baseline",), steps={"tabletop": 2},
                eval_n={"tabletop": 2}, model_overrides={"tabletop": TINY},
                train_overrides={"tabletop": {"batch_size": 2}})
    res = reproduce(plan, tmp_path / "runs", tmp_path / "figures", progress=False)
    assert {(r["variant"], r["intervention"]) for r in res["rows"]} == (
        {("direct", "intact")} | {("unildr", iv) for iv in INTERVENTIONS})
    assert all(r["metric"] == "success" and r["n"] == 2 and 0 <= r["value"] <= 1 for r in res["rows"])
    assert (tmp_path / "figures" / "RESULTS.md").read_text().count("tabletop") >= 1


def test_regression_generators_keep_one_diffusion_draw_of_a_flow_preset():
    """A preset's diffusion_samples is for flow; l2 / cosine draw no noise and keep one copy,
    every other field of the preset is shared."""
    from unildr_lab.runs import model_config
    from unildr_lab.tasks import get_task

    class Preset:
        def __init__(self, task):
            self.task = task
            self.name = task.name
            self.vocab, self.feature_dims = task.vocab, task.feature_dims

        def model_preset(self):
            return {**self.task.model_preset(), "diffusion_samples": 4}

    task = Preset(get_task("pointer-chase"))
    assert model_config(task, "unildr").diffusion_samples == 4
    for variant in ("l2", "cosine"):
        cfg = model_config(task, variant)
        assert (cfg.generator, cfg.diffusion_samples) == (variant, 1)
        assert cfg.hidden_size == model_config(task, "unildr").hidden_size


def test_a_finished_run_of_another_configuration_is_refused(done, tmp_path):
    # the runs folder is resumable: a finished run is reused, not retrained. One trained with
    # another preset (here its saved batch size and width differ) must not be reported as this run
    import shutil

    from unildr_lab.checkpoint import CheckpointError
    root, _ = done
    shutil.copytree(root / "runs", tmp_path / "runs")
    cfg_path = tmp_path / "runs" / "pointer-chase" / "unildr" / "seed1" / "config.json"
    saved = json.loads(cfg_path.read_text())
    saved["train"]["batch_size"] = 8
    saved["model"]["hidden_size"] = 48
    cfg_path.write_text(json.dumps(saved))
    with pytest.raises(CheckpointError, match=r"seed1 holds a finished run of another configuration "
                       r"\(model\.hidden_size: 48 -> 32; train\.batch_size: 8 -> 4\)"):
        reproduce(PLAN, tmp_path / "runs", tmp_path / "figures", progress=False)
    # fields that leave the weights as they are (how often it logged) are not a difference
    saved["train"]["batch_size"], saved["model"]["hidden_size"] = 4, 32
    saved["train"]["log_every"] = 1
    cfg_path.write_text(json.dumps(saved))
    reproduce(PLAN, tmp_path / "runs", tmp_path / "figures", progress=False)
