"""The generated parts of the README and of ``docs/``, rendered from the committed result files.

    python -m unildr_lab.docs_gen            # rewrite every generated block
    python -m unildr_lab.docs_gen --check    # exit 1 (naming the files) when a block is stale

Each generated block sits between two marker comments, ``<!-- NAME:start -->`` and
``<!-- NAME:end -->``; everything outside the markers is written by hand and left as it is.

=================  ===================================  ========================================
file               block                                rendered from
=================  ===================================  ========================================
README.md          ``results``: the headline table      ``figures/results.json`` (``reproduce``)
docs/results.md    ``results``: the same table          ``figures/results.json``
docs/results.md    ``timing``: the invocation's time    ``figures/results.json``
docs/benchmarks.md ``benchmarks``: the benchmark tables ``figures/benchmarks.json`` (``benchmarks/run.py``)
README.md          ``tabletop``: its headline line      ``figures/tabletop.json``
docs/tabletop.md   ``tabletop``: the VLA toy's status    ``figures/tabletop.json``
                                                        (``experiments/tabletop_table.py``)
docs/tabletop.md   ``hops``: the gap across the knob    ``figures/hop_sweep.json``
                                                        (``experiments/hop_sweep.py``)
=================  ===================================  ========================================

The headline table compares the method with every other variant of each analysis of the
stored plan, and the intact chain with each latent intervention, by the same numbers and the
same verdict that ``figures/RESULTS.md`` gives (:func:`unildr_lab.analyses.summarise`,
:func:`unildr_lab.analyses.verdict`). The benchmark tables are ``benchmarks/run.py``'s own
``table()``. Nothing here trains, evaluates or times anything.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import re
import sys
from pathlib import Path

from .analyses import ANALYSES, COUNT_WORD, METRIC, parts, summarise, verdict
from .tasks import TOYS
from .variants import INTERVENTIONS, VARIANTS

ROOT = Path(__file__).resolve().parents[1]
RESULTS_JSON = Path("figures/results.json")
BENCHMARKS_JSON = Path("figures/benchmarks.json")
TABLETOP_JSON = Path("figures/tabletop.json")
HOP_SWEEP_JSON = Path("figures/hop_sweep.json")


# --- markers ----------------------------------------------------------------------------------

def _markers(name: str) -> tuple[str, str]:
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def block(text: str, name: str) -> str:
    """The text between the ``name`` markers of ``text`` (without the marker lines)."""
    start, end = _markers(name)
    m = re.search(re.escape(start) + r"\n(.*?)" + re.escape(end), text, flags=re.S)
    if m is None:
        raise ValueError(f"no block {name!r}: the text needs a line {start!r} and, later, {end!r}")
    return m.group(1)


def replace_block(text: str, name: str, body: str) -> str:
    """``text`` with the block ``name`` replaced by ``body`` (a trailing newline is added)."""
    block(text, name)                                   # raises naming the missing markers
    start, end = _markers(name)
    body = body if body.endswith("\n") else body + "\n"
    return re.sub(re.escape(start) + r"\n.*?" + re.escape(end),
                  lambda _: f"{start}\n{body}{end}", text, count=1, flags=re.S)


# --- the headline results table ---------------------------------------------------------------

def _cell(s: dict | None) -> str:
    return "—" if s is None else f"{s['mean']:.3f} ± {s['std']:.3f}"


def _short(v: str) -> str:
    return v.split(" (")[0]


def headline_table(results: dict) -> str:
    """The README's results table from a stored ``results.json`` (``{"meta", "rows"}``)."""
    rows, meta = results["rows"], results["meta"]
    out = []
    for task in meta["plan"]["tasks"]:
        base = summarise(rows, task, "unildr")
        metric = METRIC[task]
        n = sorted({r["n"] for r in rows if r["task"] == task})
        out += [f"**{task}**: the method (`unildr`) reaches {metric} {_cell(base)} "
                f"(mean ± std over {base['seeds'] if base else 0} training seeds, "
                f"n = {', '.join(map(str, n))} {COUNT_WORD[task]} each).", "",
                f"| analysis | compared with | its {metric} | method − it | toy vs the paper |",
                "|---|---|---|---|---|"]
        for name in meta["plan"]["analyses"]:
            spec = ANALYSES[name]
            method = summarise(rows, task, spec["method"])
            for v in spec["variants"]:
                if v == spec["method"] or task not in VARIANTS[v].tasks:
                    continue
                other = summarise(rows, task, v)
                gap = "—" if method is None or other is None else f"{method['mean'] - other['mean']:+.3f}"
                out.append(f"| {name} | `{v}` | {_cell(other)} | {gap} | {_short(verdict(method, other))} |")
        for iv in INTERVENTIONS[1:]:
            other = summarise(rows, task, "unildr", iv)
            if other is None:
                continue
            gap = "—" if base is None else f"{base['mean'] - other['mean']:+.3f}"
            out.append(f"| intervention | `{iv}` chain | {_cell(other)} | {gap} | "
                       f"{_short(verdict(base, other))} |")
        out.append("")
    left = [t for t in METRIC if t not in meta["plan"]["tasks"]]
    made = " and ".join(f"`{m.get('command', 'unildr-lab reproduce')}` at commit `{m['commit']}`"
                        for m in parts(meta))
    if "parts" in meta:
        made = f"joined by `{meta['command']}` from {made}"
    else:
        made = f"written by {made}"
    out.append(f"From `{RESULTS_JSON}`, {made}" + (f"; not run: {', '.join(left)}" if left else "")
               + ". 'agrees': the gap exceeds the larger std over seeds; per-seed values and the "
               "paper's numbers are in [`figures/RESULTS.md`](figures/RESULTS.md).")
    return "\n".join(out) + "\n"


TWO_HOURS = 7200.0      # the bar for the whole plan on the kit's 2-core machine


def timing(results: dict) -> str:
    """What the stored invocation(s) took: wall time, judged against the two-hour bar only for an
    invocation that trained the whole plan (every toy, every run); then per task the runs'
    ``train_seconds`` (their range and sum), from a stored ``results.json``."""
    rows, meta = results["rows"], results["meta"]
    out = []
    for m in parts(meta):
        wall, tasks = m["wall_seconds"], m["plan"]["tasks"]
        trained, read = "", False
        if m.get("runs_total") is not None:
            read = m["runs_trained"] < m["runs_total"]
            others = "them all" if not m["runs_trained"] else "the others"
            trained = f", training {m['runs_trained']} of its {m['runs_total']} runs" + (
                f" (it read {others} from its runs folder)" if read else "")
        head = (f"`{m.get('command', 'unildr-lab reproduce')}` at commit `{m['commit']}` took "
                f"{wall:.0f} s ({wall / 3600:.2f} hours, `meta.wall_seconds`){trained}")
        whole = set(tasks) >= set(TOYS)
        if whole and not read:
            side = "within" if wall <= TWO_HOURS else "over"
            out.append(f"{head}: {side} the two hours ({TWO_HOURS:.0f} s).")
            continue
        verb = "read" if read and not m["runs_trained"] else "covered"
        why = f"It {verb} {' and '.join(tasks)} alone" if not whole else "It read runs it did not train"
        out.append(f"{head}. {why}, so its time is not the whole plan's, which the two hours "
                   f"({TWO_HOURS:.0f} s) are for.")
    for task in meta["plan"]["tasks"]:
        secs = {(r["run"], r["seed"]): r["train_seconds"] for r in rows      # a run: many rows
                if r["task"] == task and r.get("train_seconds") is not None}
        if secs:
            lo, hi = min(secs.values()), max(secs.values())
            out.append(f"The `train_seconds` of its {len(secs)} {task} runs sum to "
                       f"{sum(secs.values()):.0f} s ({lo:.0f}-{hi:.0f} s each).")
    return " ".join(out) + "\n"


def _script(path: Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# --- the benchmark tables ---------------------------------------------------------------------

def benchmark_tables(bench: dict) -> str:
    """``benchmarks/run.py``'s ``table()`` of a stored ``benchmarks.json``."""
    text = _script(ROOT / "benchmarks" / "run.py", "_unildr_benchmarks_run").table(bench)
    src = f"From `{BENCHMARKS_JSON}`, written by `.venv/bin/python benchmarks/run.py`"
    commit = bench.get("meta", {}).get("commit")
    return text + "\n\n" + src + (f" at commit `{commit}`" if commit else "") + ".\n"


# --- the tabletop status ----------------------------------------------------------------------

def tabletop_tables(stored: dict) -> str:
    """``experiments/tabletop_table.py``'s ``markdown()`` of a stored ``tabletop.json``."""
    text = _script(ROOT / "experiments" / "tabletop_table.py", "_unildr_tabletop_table").markdown(stored)
    return (text + f"\n\nFrom `{TABLETOP_JSON}`, written by `{stored['command']}` at commit "
            f"`{stored['commit']}`.\n")


def tabletop_headline(stored: dict) -> str:
    """``experiments/tabletop_table.py``'s ``headline()`` of a stored ``tabletop.json``."""
    script = _script(ROOT / "experiments" / "tabletop_table.py", "_unildr_tabletop_table")
    return script.headline(stored) + "\n"


def hop_sweep_table(stored: dict) -> str:
    """``experiments/hop_sweep.py``'s ``markdown()`` of a stored ``hop_sweep.json``."""
    text = _script(ROOT / "experiments" / "hop_sweep.py", "_unildr_hop_sweep").markdown(stored)
    return (text + f"\n\nFrom `{HOP_SWEEP_JSON}`, written by `{stored['command']}` at commit "
            f"`{stored['commit']}`.\n")


# --- the files --------------------------------------------------------------------------------

def _rel_links(body: str, depth: int) -> str:
    """Rewrite the README-relative links of ``body`` for a file ``depth`` folders down."""
    return body.replace("](figures/", "](" + "../" * depth + "figures/") if depth else body


def targets(root: Path = ROOT) -> dict[Path, dict[str, str]]:
    """Every generated file -> {block name: its expected body}, from the result files in ``root``."""
    out: dict[Path, dict[str, str]] = {}
    results = root / RESULTS_JSON
    if results.exists():
        stored = json.loads(results.read_text())
        table = headline_table(stored)
        out[root / "README.md"] = {"results": table}
        out[root / "docs" / "results.md"] = {"results": _rel_links(table, 1), "timing": timing(stored)}
    tabletop = root / TABLETOP_JSON
    if tabletop.exists():
        stored = json.loads(tabletop.read_text())
        out[root / "docs" / "tabletop.md"] = {"tabletop": tabletop_tables(stored)}
        out.setdefault(root / "README.md", {})["tabletop"] = tabletop_headline(stored)
    sweep = root / HOP_SWEEP_JSON
    if sweep.exists():
        table = hop_sweep_table(json.loads(sweep.read_text()))
        out.setdefault(root / "docs" / "tabletop.md", {})["hops"] = table
    bench = root / BENCHMARKS_JSON
    if bench.exists():
        out[root / "docs" / "benchmarks.md"] = {"benchmarks": benchmark_tables(json.loads(bench.read_text()))}
    return out


def stale(root: Path = ROOT) -> list[str]:
    """The ``file: block`` pairs whose text differs from what the result files give."""
    found = []
    for path, blocks in targets(root).items():
        text = path.read_text()
        for name, body in blocks.items():
            if block(text, name) != body:
                found.append(f"{path.relative_to(root)}: {name}")
    return found


def write(root: Path = ROOT) -> list[Path]:
    """Rewrite every generated block; returns the files that changed."""
    changed = []
    for path, blocks in targets(root).items():
        text = new = path.read_text()
        for name, body in blocks.items():
            new = replace_block(new, name, body)
        if new != text:
            path.write_text(new)
            changed.append(path)
    return changed


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="only report stale blocks (exit 1 if any)")
    args = ap.parse_args(argv)
    if args.check:
        bad = stale()
        for line in bad:
            print(f"stale: {line} (run python -m unildr_lab.docs_gen)", file=sys.stderr)
        return 1 if bad else 0
    for path in write():
        print(f"wrote {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
