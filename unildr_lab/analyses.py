"""The paper's analyses and what their results say: which variants each compares, the mean and
spread over seeds, the verdict against the paper's direction, and the files ``reproduce`` writes
(``results.json`` / ``results.csv``, ``RESULTS.md``, one figure per analysis).

Everything here reads rows (one per task x variant x seed x intervention, see ``COLUMNS``), never
a model: ``RESULTS.md`` and the figures can be rewritten from a stored ``results.json``
(:func:`report`), and results files of separate invocations, each covering other tasks, can be
joined into one (:func:`merge`).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np

from .checkpoint import atomic_write, write_json
from .seeds import HELD_OUT_SEED
from .tasks import TOYS
from .variants import INTERVENTIONS, VARIANTS

# analysis -> (the variants it compares, the one the paper's method is, what the paper reports)
ANALYSES: dict[str, dict] = {
    "baseline": dict(variants=("direct", "unildr"), method="unildr",
                     paper="latent reasoning beats answering directly"),
    "unify": dict(variants=("separate", "unify-image-pointcloud", "unify-image-state",
                            "unify-pointcloud-state", "unildr"), method="unildr",
                  paper="unifying text + image: +11.3% relative over separate encoders (VLM); "
                        "unifying a pair of VLA modalities +1.8-3.0%, all three +6.1%"),
    "encoding": dict(variants=("frozen-separate", "recon-separate", "cont-separate", "recon-unified",
                               "cont-unified"), method="cont-unified",
                     paper="continuation targets beat reconstruction, unified beats separate; "
                           "cont-unified is best"),
    "training": dict(variants=("separate-stage", "joint"), method="joint",
                     paper="joint training: +12.7% relative over separate stages"),
    "generator": dict(variants=("l2", "cosine", "flow"), method="flow",
                      paper="flow matching: +16.3% relative over L2, +21.0% over cosine"),
}
PAPER_INTERVENTIONS = "zeroed -33.7 / -32.0, shuffled -23.7 / -22.0, cross -38.7 / -36.0 points (V*, RLBench)"
METRIC = {"pointer-chase": "accuracy", "tabletop": "success"}
COUNT = {"pointer-chase": "n", "tabletop": "n_rollouts"}      # examples / rollouts evaluated
COUNT_WORD = {"pointer-chase": "held-out examples", "tabletop": "held-out rollouts"}
COLUMNS = ("task", "variant", "run", "seed", "intervention", "metric", "value", "n",
           "train_seed", "eval_seed", "train_seconds", "eval_seconds", "commit")



# --- aggregation ------------------------------------------------------------------------------

def summarise(rows: list[dict], task: str, variant: str, intervention: str = "intact") -> dict | None:
    """Mean and std over seeds of the metric (each seed's value is a mean over its examples)."""
    key = (task, variant, intervention)
    vals = [r["value"] for r in rows if (r["task"], r["variant"], r["intervention"]) == key]
    if not vals:
        return None
    seeds = [r["seed"] for r in rows if (r["task"], r["variant"], r["intervention"]) == key]
    return {"mean": float(np.mean(vals)), "std": float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0,
            "seeds": len(vals), "values": [v for _, v in sorted(zip(seeds, vals, strict=True))]}


def _fmt(s: dict | None, per_seed: bool = False) -> str:
    if s is None:
        return "—"
    text = f"{s['mean']:.3f} ± {s['std']:.3f}"
    if per_seed and len(s.get("values", ())) > 1:
        text += " (" + " / ".join(f"{v:.2f}" for v in s["values"]) + ")"
    return text


def verdict(method: dict | None, other: dict | None) -> str:
    """How the toy's method compares with another variant: by the mean, and whether the gap
    exceeds the larger spread over seeds; with the gap relative to the variant's mean (the
    paper reports relative gains, e.g. +16.3 % for flow over L2). With one seed there is no
    spread to compare the gap with, so no gap is called agreement."""
    if method is None or other is None:
        return "—"
    gap = method["mean"] - other["mean"]
    spread = max(method["std"], other["std"])
    rel = f", {100 * gap / other['mean']:+.1f}% relative" if other["mean"] > 0 else ""
    if gap > 0 and min(method.get("seeds", 2), other.get("seeds", 2)) < 2:
        return f"same direction, one seed: no spread to judge it by ({gap:+.3f}{rel})"
    if gap > spread:
        return f"agrees ({gap:+.3f}{rel})"
    if gap > 0:
        return f"same direction, within the seed spread ({gap:+.3f}{rel})"
    return f"does not agree ({gap:+.3f}{rel})"


def parts(meta: dict) -> list[dict]:
    """The ``reproduce`` invocations a results file holds: itself, or each one :func:`merge` joined."""
    return meta.get("parts") or [meta]


def provenance(meta: dict) -> list[str]:
    """Markdown list items: each invocation's command, commit and wall time (a merged file names
    the merge command first, then every invocation with the tasks it covered)."""
    def one(m: dict, prefix: str) -> list[str]:
        trained = (f" (this invocation trained {m['runs_trained']} of {m['runs_total']} runs; the "
                   "others were read from its runs folder)" if m.get("runs_total") is not None
                   and m["runs_trained"] < m["runs_total"] else "")
        return [f"{prefix}command: `{m.get('command', 'unildr-lab reproduce')}`",
                f"{prefix}commit: `{m['commit']}`; wall time: {m['wall_seconds']:.0f} s{trained}"]
    if "parts" not in meta:
        return one(meta, "- ")
    lines = [f"- joined by `{meta['command']}` from {len(meta['parts'])} invocations:"]
    for m in meta["parts"]:
        lines.append(f"  - {', '.join(m['plan']['tasks'])}:")
        lines += one(m, "    - ")
    return lines


def merge(sources: list[Path], out_dir: Path, command: str = "unildr-lab reproduce --merge") -> dict:
    """Join the results files of ``reproduce`` invocations that covered different tasks (say the
    pointer-chase half run once and the tabletop half later) into ``out_dir``, then write its
    ``RESULTS.md`` and figures. Each row keeps the commit it was produced at and the meta keeps
    every invocation's command, commit and wall time. Two sources holding the same task, or
    sources with different seeds or analyses, are refused: the joined tables would mix plans."""
    stored, owner = [], {}
    for src in map(Path, sources):
        path = src / "results.json"
        if not path.exists():
            raise FileNotFoundError(f"{path} does not exist: run `unildr-lab reproduce --out {src}` first")
        res = json.loads(path.read_text())
        for t in res["meta"]["plan"]["tasks"]:
            if t in owner:
                raise ValueError(f"{t} is in both {owner[t]} and {src}: each task must come from one source")
            owner[t] = src
        stored.append(res)
    first = stored[0]["meta"]["plan"]
    for src, res in zip(sources, stored, strict=True):
        for key in ("seeds", "analyses"):
            if res["meta"]["plan"][key] != first[key]:
                raise ValueError(f"{src} has {key} {res['meta']['plan'][key]}, {sources[0]} has "
                                 f"{first[key]}: merge only results of the same plan")
    part_metas = [m for res in stored for m in parts(res["meta"])]
    plan = {"tasks": [t for t in TOYS if t in owner], "seeds": first["seeds"], "analyses": first["analyses"],
            "steps": {t: n for m in part_metas for t, n in (m["plan"].get("steps") or {}).items()} or None,
            "eval_n": {t: n for m in part_metas for t, n in (m["plan"].get("eval_n") or {}).items()} or None}
    meta = {"command": command, "commit": " + ".join(dict.fromkeys(m["commit"] for m in part_metas)),
            "wall_seconds": round(sum(m["wall_seconds"] for m in part_metas), 1),
            "runs_trained": sum(m.get("runs_trained", 0) for m in part_metas),
            "runs_total": sum(m.get("runs_total", 0) for m in part_metas),
            "plan": plan, "parts": part_metas}
    rows = [r for t in plan["tasks"] for res in stored for r in res["rows"] if r["task"] == t]
    write_results(rows, meta, Path(out_dir))
    return {"rows": rows, "meta": meta}


def results_markdown(rows: list[dict], meta: dict) -> str:
    tasks = meta["plan"]["tasks"]
    lines = ["# Toy-scale reproduction of the paper's analyses", "",
             "Written by `unildr-lab reproduce`; every number below is read from `results.json`.", "",
             *provenance(meta),
             "- training steps: " + ", ".join(
                 f"{t}: {(meta['plan'].get('steps') or {}).get(t) or 'the task preset'}" for t in tasks)
             + "; evaluated on " + ", ".join(
                 f"{(meta['plan'].get('eval_n') or {}).get(t, 100)} {COUNT_WORD[t]} ({t})" for t in tasks),
             f"- seeds: {meta['plan']['seeds']} (train seed s, held-out data seed {HELD_OUT_SEED} + s); "
             "mean ± std over seeds of per-example correctness (pointer-chase: answer accuracy; "
             "tabletop: rollout success)",
             "- table cells: mean ± std over seeds (each seed's value in seed order)",
             "- verdict: the method's mean minus the variant's; 'agrees' only when the gap exceeds the "
             "larger std over seeds (never with one seed)"]
    left = [t for t in TOYS if t not in tasks]
    if left:
        lines.append(f"- this run covers {', '.join(tasks)} only; not run: {', '.join(left)}")
    lines.append("")
    for name in meta["plan"]["analyses"]:
        spec = ANALYSES[name]
        lines += [f"## {name}", "", f"Paper: {spec['paper']}.", "",
                  "| variant | " + " | ".join(tasks) + " |", "|---|" + "---|" * len(tasks)]
        for v in spec["variants"]:
            cells = [(_fmt(summarise(rows, t, v), per_seed=True) if t in VARIANTS[v].tasks else "n/a")
                     for t in tasks]
            lines.append(f"| `{v}` | " + " | ".join(cells) + " |")
        lines.append("")
        for t in tasks:
            m = summarise(rows, t, spec["method"])
            for v in spec["variants"]:
                if v == spec["method"] or t not in VARIANTS[v].tasks:
                    continue
                lines.append(f"- {t}: `{spec['method']}` vs `{v}`: {verdict(m, summarise(rows, t, v))}")
        lines.append("")
    lines += ["## latent interventions", "", f"Paper: {PAPER_INTERVENTIONS}.", "",
              "| chain | " + " | ".join(f"{t} | Δ" for t in tasks) + " |", "|---|" + "---|---|" * len(tasks)]
    for iv in INTERVENTIONS:
        cells = []
        for t in tasks:
            s, base = summarise(rows, t, "unildr", iv), summarise(rows, t, "unildr")
            cells += [_fmt(s, per_seed=True), "—" if s is None or base is None or iv == "intact"
                      else f"{s['mean'] - base['mean']:+.3f}"]
        lines.append(f"| {iv} | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


# --- outputs ----------------------------------------------------------------------------------

def write_results(rows: list[dict], meta: dict, out_dir: Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    flat = [{**{k: r[k] for k in COLUMNS if k in r}, "commit": r.get("commit") or meta["commit"]}
            for r in rows]
    full = [{**f, "detail": r.get("detail", {})} for f, r in zip(flat, rows, strict=True)]
    write_json(out_dir / "results.json", {"meta": meta, "columns": list(COLUMNS), "rows": full})
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS)
    w.writeheader()
    w.writerows(flat)
    _write_text(out_dir / "results.csv", buf.getvalue())
    report(out_dir)                                                     # RESULTS.md reads the file


def report(out_dir: Path) -> dict:
    """Rewrite ``RESULTS.md`` and the figures from an existing ``out_dir/results.json`` (no
    training, no evaluation; the stored meta, wall time and commit are kept). The README's and
    ``docs/``'s generated tables are rewritten by the caller (``unildr-lab reproduce``, with
    :func:`unildr_lab.docs_gen.write`)."""
    path = Path(out_dir) / "results.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: run `unildr-lab reproduce` first")
    stored = json.loads(path.read_text())
    _write_text(Path(out_dir) / "RESULTS.md", results_markdown(stored["rows"], stored["meta"]))
    plot_results(stored["rows"], stored["meta"], Path(out_dir))
    return stored


def _write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


FIGURES = {"unify": "ablation_unify.png", "encoding": "ablation_encoding.png",
           "training": "ablation_training.png", "generator": "ablation_generator.png",
           "baseline": "baseline.png"}


def plot_results(rows: list[dict], meta: dict, out_dir: Path) -> list[Path]:
    """One bar chart per analysis (mean ± std over seeds, one panel per task) and the
    intervention chart."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks, written = meta["plan"]["tasks"], []
    panels = [(name, ANALYSES[name]["variants"], "intact") for name in meta["plan"]["analyses"]]
    panels.append(("interventions", INTERVENTIONS, None))
    for name, labels, iv in panels:
        fig, axes = plt.subplots(1, len(tasks), figsize=(4.2 * len(tasks), 3.4), squeeze=False)
        for ax, t in zip(axes[0], tasks, strict=True):
            shown = [v for v in labels if iv is None or t in VARIANTS[v].tasks]
            stats = [summarise(rows, t, "unildr", v) if iv is None else summarise(rows, t, v, iv)
                     for v in shown]
            means = [s["mean"] if s else np.nan for s in stats]
            stds = [s["std"] if s else 0 for s in stats]
            best = (ANALYSES.get(name, {}).get("method"), "intact")
            ax.bar(range(len(shown)), means, yerr=stds, capsize=3,
                   color=["C1" if v in best else "C0" for v in shown])
            ax.set_xticks(range(len(shown)), shown, rotation=30, ha="right", fontsize=8)
            ax.set_ylabel(METRIC[t])
            ax.set_ylim(0, 1)
            ax.set_title(t)
        fig.suptitle(f"{name} (mean ± std over {len(meta['plan']['seeds'])} seeds)")
        fig.tight_layout()
        path = out_dir / FIGURES.get(name, f"{name}.png")
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written
