"""The generated tables of README.md and docs/ agree with the committed result files: each block
between ``<!-- NAME:start -->`` / ``<!-- NAME:end -->`` markers is what ``python -m
unildr_lab.docs_gen`` renders now from ``figures/results.json`` (and ``figures/benchmarks.json``).
Regenerated in memory; nothing is trained, evaluated or timed."""

from __future__ import annotations

import json

import pytest

from unildr_lab import docs_gen
from unildr_lab.analyses import parts
from unildr_lab.tasks import TOYS

ROOT = docs_gen.ROOT


def test_readme_results_table_matches_results_json():
    expected = docs_gen.headline_table(json.loads((ROOT / "figures" / "results.json").read_text()))
    shown = docs_gen.block((ROOT / "README.md").read_text(), "results")
    assert shown == expected, "README results table is stale: run python -m unildr_lab.docs_gen"


def test_every_generated_block_is_current():
    assert docs_gen.stale() == [], "run python -m unildr_lab.docs_gen"


def test_the_table_names_every_compared_variant_with_its_mean():
    results = json.loads((ROOT / "figures" / "results.json").read_text())
    table = docs_gen.headline_table(results)
    for task in results["meta"]["plan"]["tasks"]:
        section = table.split(f"**{task}**")[1].split("**")[0]       # this task's rows only
        for name in results["meta"]["plan"]["analyses"]:
            spec = docs_gen.ANALYSES[name]
            for v in spec["variants"]:
                s = docs_gen.summarise(results["rows"], task, v)
                if v != spec["method"] and s is not None:
                    assert f"`{v}` | {s['mean']:.3f} ± {s['std']:.3f}" in section, (task, v)


def test_a_changed_value_makes_the_check_fail(tmp_path):
    results = json.loads((ROOT / "figures" / "results.json").read_text())
    (tmp_path / "figures").mkdir()
    (tmp_path / "docs").mkdir()
    (tmp_path / "figures" / "results.json").write_text(json.dumps(results))
    readme = "# x\n\n<!-- results:start -->\n<!-- results:end -->\n"
    (tmp_path / "README.md").write_text(readme)
    (tmp_path / "docs" / "results.md").write_text(readme + "\n<!-- timing:start -->\n<!-- timing:end -->\n")
    assert docs_gen.write(tmp_path) and docs_gen.stale(tmp_path) == []
    row = next(r for r in results["rows"] if r["variant"] == "direct")
    row["value"] += 0.1                                   # the JSON changes, the README does not
    (tmp_path / "figures" / "results.json").write_text(json.dumps(results))
    assert docs_gen.stale(tmp_path) == ["README.md: results", "docs/results.md: results"]
    parts(results["meta"])[0]["wall_seconds"] += 100      # and so does an invocation's time (a
                                                          # merged file times each part)
    (tmp_path / "figures" / "results.json").write_text(json.dumps(results))
    assert docs_gen.stale(tmp_path) == ["README.md: results", "docs/results.md: results",
                                        "docs/results.md: timing"]


def test_the_timing_block_counts_runs_not_rows_and_judges_the_two_hours():
    results = json.loads((ROOT / "figures" / "results.json").read_text())
    meta, rows = results["meta"], results["rows"]
    text = docs_gen.timing(results)
    assert all(f"took {m['wall_seconds']:.0f} s" in text for m in parts(meta))
    for task in meta["plan"]["tasks"]:                  # aliases of one run are rows, not runs
        runs = {(r["run"], r["seed"]): r["train_seconds"] for r in rows if r["task"] == task}
        assert len(runs) < sum(r["task"] == task for r in rows)
        assert f"of its {len(runs)} {task} runs sum to {sum(runs.values()):.0f} s" in text

    def one(tasks, wall, trained, total):
        plan = {**meta["plan"], "tasks": tasks}
        return {"command": "unildr-lab reproduce", "commit": "abc", "wall_seconds": wall,
                "runs_trained": trained, "runs_total": total, "plan": plan}

    whole = list(TOYS)
    for wall, side in ((docs_gen.TWO_HOURS - 1, "within"), (docs_gen.TWO_HOURS + 1, "over")):
        text = docs_gen.timing({"rows": rows, "meta": one(whole, wall, 63, 63)})
        assert f": {side} the two hours" in text
    # a part of the plan, or an invocation that read its runs, is never judged against the bar
    merged = {"rows": rows, "meta": {**one(whole, 3000.0, 36, 63),
                                     "parts": [one(whole[:1], 60.0, 0, 27), one(whole[1:], 2940.0, 36, 36)]}}
    text = docs_gen.timing(merged)
    assert "the two hours" in text and "within the two hours" not in text and "over the two" not in text
    assert f"It read {whole[0]} alone" in text and f"It covered {whole[1]} alone" in text
    assert "training 0 of its 27 runs (it read them all from its runs folder)" in text
    resumed = docs_gen.timing({"rows": rows, "meta": one(whole, 3000.0, 40, 63)})
    assert "training 40 of its 63 runs (it read the others from its runs folder)" in resumed
    assert "It read runs it did not train" in resumed and "within the two hours" not in resumed


def test_missing_markers_are_named():
    with pytest.raises(ValueError, match="results:start"):
        docs_gen.block("no markers here", "results")


def _tabletop_row(policy, seed, success, two_hop, iv="intact"):
    return {"policy": policy, "train_seed": seed, "intervention": iv, "success": success,
            "by_hops": {"1": 0.5, "2": two_hop, "3": two_hop}, "n_by_hops": {"1": 10, "2": 10, "3": 10},
            "n_rollouts": 300}


def test_the_tabletop_headline_states_the_gap_and_its_verdict_from_the_rows():
    """The README's tabletop line: both successes (mean ± std over the seeds), the 2+ hop gap and
    the zeroed chain's cost as the rows give them, and the claim called met only at +25 points
    on average and +10 at every seed."""
    rows = [_tabletop_row("unildr", s, 0.6 + 0.1 * s, 0.5) for s in (0, 1)]
    rows += [_tabletop_row("direct", s, 0.4, 0.2) for s in (0, 1)]
    rows += [_tabletop_row("unildr", s, 0.1, 0.0, "zeroed") for s in (0, 1)]
    text = docs_gen.tabletop_headline({"rows": rows})
    assert "`unildr` succeeds in 0.65 ± 0.05, `direct` in 0.40 ± 0.00" in text
    assert "`direct` is +30 ± 0 points" in text and "costs `unildr` 55 ± 5 points" in text
    assert "does the relay look-ups" in text and "does not hold" not in text
    for r in rows:
        if r["policy"] == "unildr" and r["intervention"] == "intact":
            r["by_hops"] = {"1": 0.5, "2": 0.3, "3": 0.3}                 # +10 points: not enough
    text = docs_gen.tabletop_headline({"rows": rows})
    assert "`direct` is +10 ± 0 points" in text and "does not hold yet" in text
    for r in rows:      # +50 and +5 points: the mean is enough, one seed is not
        if r["policy"] == "unildr" and r["intervention"] == "intact":
            two = 0.7 if r["train_seed"] == 0 else 0.25
            r["by_hops"] = {"1": 0.5, "2": two, "3": two}
    text = docs_gen.tabletop_headline({"rows": rows})
    assert "`direct` is +27 ± 22 points" in text and "does not hold yet" in text


def test_committed_results_are_the_whole_plan():
    """figures/results.json holds the full plan (every toy, analysis and seed, the full evaluation
    sizes): an intact row for each task x variant x seed, each from a commit its meta names, and
    at least one row per run the invocation(s) say they made, so no run is missing or extra."""
    from unildr_lab.reproduce import FULL

    committed = json.loads((ROOT / "figures" / "results.json").read_text())
    meta, rows = committed["meta"], committed["rows"]
    full = {"tasks": list(FULL.tasks), "seeds": list(FULL.seeds), "analyses": list(FULL.analyses),
            "steps": FULL.steps, "eval_n": FULL.eval_n}      # as reproduce writes a plan
    assert meta["plan"] == full, "the committed rows are not the full plan at the presets"
    intact = {(r["task"], r["variant"], r["seed"]) for r in rows if r["intervention"] == "intact"}
    want = {(t, v, s) for t in FULL.tasks for v in FULL.variants(t) for s in FULL.seeds}
    assert intact == want
    assert {r["commit"] for r in rows} <= {m["commit"] for m in parts(meta)}
    runs = {(r["task"], r["run"], r["seed"]) for r in rows}
    assert len(runs) == meta["runs_total"] == sum(m["runs_total"] for m in parts(meta))


def test_committed_results_files_are_rendered_from_results_json():
    """figures/RESULTS.md and results.csv are what the kit writes from figures/results.json
    (one invocation or a merge alike): no hand edit of either hides behind the JSON."""
    import csv

    from unildr_lab.analyses import COLUMNS, results_markdown

    committed = json.loads((ROOT / "figures" / "results.json").read_text())
    md = (ROOT / "figures" / "RESULTS.md").read_text()
    assert md == results_markdown(committed["rows"], committed["meta"])
    with open(ROOT / "figures" / "results.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(committed["rows"])
    for got, row in zip(table, committed["rows"], strict=True):
        assert got == {k: str(row[k]) for k in COLUMNS}
