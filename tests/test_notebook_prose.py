"""The notebooks' prose never contradicts the library: the claims it makes that can be checked
are checked against the shipped checkpoints, the task presets and docs/design.md.

* no notebook says a checkpoint is not shipped when one is (``data/checkpoints/<task>/``);
* a stated ``Q = n`` or ``d_latent = n`` is the ``n_query`` / ``d_latent`` of the task(s) the
  notebook uses (their presets and their shipped checkpoints);
* a stated grid size is the task's default grid; a stated ``lambda_y = n`` / ``lambda = n`` is the
  loss weight of the config (``UniLaDiRConfig`` defaults and every shipped checkpoint);
* "three seeds" for ``unildr-lab reproduce`` is the number of seeds of its default plan;
* teacher steps are printed from ``s_1`` (no notebook prints ``s_0``);
* the kit's design doc is linked by anchors that exist, never as "SPEC §n";
* figures go to ``figures/nb/`` (git-ignored): no notebook writes under ``../figures`` itself.

Each rule is a function of the notebook text, so ``test_checker_catches_contradictions`` shows
it failing on a notebook that states the contradictions issue 23 found.
"""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("[0-9][0-9]_*.ipynb"))
# the tasks each notebook works on (Q and d_latent claims are checked against these)
TASKS = {"00": ["pointer-chase"], "01": ["pointer-chase", "tabletop"], "02": [], "03": ["pointer-chase"],
         "04": ["pointer-chase"], "05": ["tabletop"], "06": ["pointer-chase", "tabletop"],
         "07": ["pointer-chase"]}


def cells(path: Path, kind: str) -> list[str]:
    nb = json.loads(path.read_text())
    return ["".join(c["source"]) for c in nb["cells"] if c["cell_type"] == kind]


def shipped() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for p in sorted((ROOT / "data" / "checkpoints").glob("*/*/model.safetensors")):
        out.setdefault(p.parent.parent.name, []).append(p.parent.name)
    return out


def model_fields(task_name: str) -> dict[str, set[int]]:
    """n_query and d_latent of the task's preset and of its shipped checkpoints."""
    from unildr_lab.tasks import get_task

    preset = get_task(task_name).model_preset()
    fields = {"n_query": set(), "d_latent": set()}
    for k in fields:
        if k in preset:
            fields[k].add(int(preset[k]))
    for cfg in (ROOT / "data" / "checkpoints" / task_name).glob("*/config.json"):
        model = json.loads(cfg.read_text())["model"]
        for k in fields:
            fields[k].add(int(model[k]))
    return fields


def design_anchors() -> set[str]:
    text = (ROOT / "docs" / "design.md").read_text()
    slugs = set()
    for line in text.splitlines():
        m = re.match(r"^#{1,6}\s+(.*)$", line)
        if m:
            s = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
            slugs.add(s)
    return slugs


NOT_SHIPPED = re.compile(r"no\s+([\w-]+)\s+checkpoints?\s+(?:is|are)\s+(?:yet\s+)?shipped", re.I)
Q_CLAIM = re.compile(r"\bQ\s*=\s*(\d+)")
D_CLAIM = re.compile(r"\bd_?(?:\\?_)?latent\s*=\s*(\d+)|\bd\s*=\s*(\d+)")
LAMBDA_CLAIM = re.compile(r"\\lambda(_y)?\s*=\s*(\d+(?:\.\d+)?)")
SEEDS_CLAIM = re.compile(r"reproduce`?[^.]*?\bwith\s+(\w+)\s+seeds", re.I)
NUMBERS = {"one": 1, "two": 2, "three": 3, "four": 4, "five": 5}
GRID_CLAIM = re.compile(r"(\d+)\s*[x×]\s*(\d+)(?:\s+\w+)?\s+by default", re.I)


def problems(name: str, markdown: list[str], code: list[str], tasks: list[str],
             shipped_: dict[str, list[str]], fields: dict[str, dict[str, set[int]]],
             anchors: set[str], grids: dict[str, int], lambdas: dict[str, set[float]],
             seeds: int) -> list[str]:
    """Every contradiction found in one notebook's text."""
    out = []
    prose = "\n".join(markdown)
    for m in NOT_SHIPPED.finditer(prose):
        task = m.group(1).lower()
        if shipped_.get(task):
            out.append(f"{name}: says {m.group(0)!r}, but {task} ships {shipped_[task]}")
    for rx, key in ((Q_CLAIM, "n_query"), (D_CLAIM, "d_latent")):
        for m in rx.finditer(prose):
            n = int(next(g for g in m.groups() if g))
            allowed = set().union(*(fields[t][key] for t in tasks)) if tasks else set()
            if tasks and n not in allowed:
                out.append(f"{name}: states {m.group(0)!r}, but {key} is {sorted(allowed)} for {tasks}")
    for m in GRID_CLAIM.finditer(prose):
        if "pointer-chase" in tasks and (int(m.group(1)), int(m.group(2))) != (grids["pointer-chase"],) * 2:
            out.append(f"{name}: states a {m.group(1)} x {m.group(2)} default grid, "
                       f"the task's is {grids['pointer-chase']}")
    for m in LAMBDA_CLAIM.finditer(prose):
        key = "lambda_y" if m.group(1) else "lambda_diff"
        if float(m.group(2)) not in lambdas[key]:
            out.append(f"{name}: states {m.group(0)!r}, but {key} is {sorted(lambdas[key])}")
    for m in SEEDS_CLAIM.finditer(prose):
        n = NUMBERS.get(m.group(1).lower(), int(m.group(1)) if m.group(1).isdigit() else None)
        if n is not None and n != seeds:
            out.append(f"{name}: says reproduce runs {m.group(1)} seeds, its default plan has {seeds}")
    if "SPEC" in prose or any("SPEC" in c for c in code):
        out.append(f"{name}: cites 'SPEC'; link docs/design.md#<anchor> instead")
    for m in re.finditer(r"design\.md#([\w-]+)", prose):
        if m.group(1) not in anchors:
            out.append(f"{name}: links design.md#{m.group(1)}, which is no heading of docs/design.md")
    src = "\n".join(code)
    if re.search(r"enumerate\(\s*ex\.steps\s*\)", src) or "s_0" in src:
        out.append(f"{name}: numbers teacher steps from 0; the kit numbers them s_1 .. s_K")
    if re.search(r"""Path\(\s*["']\.\./figures["']\s*\)|ROOT\s*/\s*["']figures["']\s*;""", src):
        out.append(f"{name}: writes under figures/ (tracked); write figures to notebook.FIG (figures/nb/)")
    return out


@pytest.fixture(scope="module")
def context():
    from unildr_lab.tasks import get_task

    tasks = sorted({t for ts in TASKS.values() for t in ts})
    from unildr_lab.config import UniLaDiRConfig
    from unildr_lab.reproduce import Plan

    defaults = UniLaDiRConfig.__dataclass_fields__
    lambdas = {k: {float(defaults[k].default)} for k in ("lambda_y", "lambda_diff")}
    for cfg in (ROOT / "data" / "checkpoints").glob("*/*/config.json"):
        model = json.loads(cfg.read_text())["model"]
        for k in lambdas:
            lambdas[k].add(float(model[k]))
    return dict(shipped_=shipped(), fields={t: model_fields(t) for t in tasks}, anchors=design_anchors(),
                grids={"pointer-chase": get_task("pointer-chase").cfg.grid}, lambdas=lambdas,
                seeds=len(Plan().seeds))


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_prose_agrees_with_the_library(path, context):
    found = problems(path.name, cells(path, "markdown"), cells(path, "code"), TASKS[path.name[:2]], **context)
    assert not found, "\n".join(found)


def test_every_notebook_has_its_tasks_listed():
    assert {p.name[:2] for p in NOTEBOOKS} <= set(TASKS)


def test_checker_catches_contradictions(context):
    """The contradictions issue 23 found, stated in a notebook: each one is reported."""
    q = min(context["fields"]["pointer-chase"]["n_query"]) + 3
    md = [f"No tabletop checkpoint is shipped. Blocks of Q = {q} tokens, d_latent = 999;",
          "a 7 x 7 grid by default; see SPEC §3.2 and [x](../docs/design.md#no-such-section).",
          "With $\\lambda_y = 7$, $\\lambda = 0.5$;",
          "`unildr-lab reproduce` trains every variant with two seeds."]
    code = ['for i, s in enumerate(ex.steps):\n    print(f"s_{i}")', 'FIG = Path("../figures")']
    if not context["shipped_"].get("tabletop"):
        pytest.skip("no tabletop checkpoint shipped: the first claim would be true")
    found = problems("fake.ipynb", md, code, ["pointer-chase"], **context)
    expected = ("ships", "Q = ", "d_latent = 999", "7 x 7", "SPEC", "no-such-section", "from 0", "figures/nb",
                "lambda_y is", "lambda_diff is", "seeds")
    for what in expected:
        assert any(what in f for f in found), (what, found)


def test_notebook_figures_are_ignored():
    """What the notebooks write (unildr_lab.notebook.FIG) is git-ignored."""
    from unildr_lab.notebook import FIG

    res = subprocess.run(["git", "check-ignore", "-q", str(FIG / "any.png")], cwd=ROOT)
    assert res.returncode == 0, f"{FIG} is not git-ignored"
