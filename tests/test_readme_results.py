"""The generated tables of README.md and docs/ agree with the committed result files: each block
between ``<!-- NAME:start -->`` / ``<!-- NAME:end -->`` markers is what ``python -m
unildr_lab.docs_gen`` renders now from ``figures/results.json`` (and ``figures/benchmarks.json``).
Regenerated in memory; nothing is trained, evaluated or timed."""

from __future__ import annotations

import json

import pytest

from unildr_lab import docs_gen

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
    for name in results["meta"]["plan"]["analyses"]:
        spec = docs_gen.ANALYSES[name]
        for v in spec["variants"]:
            s = docs_gen.summarise(results["rows"], "pointer-chase", v)
            if v != spec["method"] and s is not None:
                assert f"`{v}` | {s['mean']:.3f} ± {s['std']:.3f}" in table, v


def test_a_changed_value_makes_the_check_fail(tmp_path):
    results = json.loads((ROOT / "figures" / "results.json").read_text())
    (tmp_path / "figures").mkdir()
    (tmp_path / "docs").mkdir()
    (tmp_path / "figures" / "results.json").write_text(json.dumps(results))
    readme = "# x\n\n<!-- results:start -->\n<!-- results:end -->\n"
    (tmp_path / "README.md").write_text(readme)
    (tmp_path / "docs" / "results.md").write_text(readme)
    assert docs_gen.write(tmp_path) and docs_gen.stale(tmp_path) == []
    row = next(r for r in results["rows"] if r["variant"] == "direct")
    row["value"] += 0.1                                   # the JSON changes, the README does not
    (tmp_path / "figures" / "results.json").write_text(json.dumps(results))
    assert docs_gen.stale(tmp_path) == ["README.md: results", "docs/results.md: results"]


def test_missing_markers_are_named():
    with pytest.raises(ValueError, match="results:start"):
        docs_gen.block("no markers here", "results")
