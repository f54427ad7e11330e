"""The library's shape: every module imports, unildr_lab's modules import one another without a
circle, no module outgrows a reader's sitting, and each paper concept has a module named after it."""

from __future__ import annotations

import ast
import importlib
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "unildr_lab"
MAX_LINES = 400
# modules over MAX_LINES, each with why it may be for now (owners: split when next touched)
LONG_OK: dict[str, str] = {}
# import circles still to remove, each with where it comes from (owners: remove, then delete here)
KNOWN_CIRCLES: dict[frozenset[str], str] = {}
# paper concept -> the module named after it, and a phrase its docstring must hold
CONCEPTS = {
    "flow matching": ("unildr_lab.flow", "flow matching"),
    "latent generators (flow, l2, cosine)": ("unildr_lab.generators", "generator"),
    "pass 1, latent encoding": ("unildr_lab.encoder", "encod"),
    "pass 2, continuation prediction": ("unildr_lab.continuation", "continuation"),
    "the attention masks": ("unildr_lab.masks", "mask"),
    "inference": ("unildr_lab.sampler", "inference"),
    "the flow-matching action head": ("unildr_lab.action_head", "action head"),
    "the mixture of transformers": ("unildr_lab.mot", "mixture of transformers"),
    "the task protocol": ("unildr_lab.tasks.base", "task"),
    "held-out seeds": ("unildr_lab.seeds", "held-out"),
}


def module_name(path: Path) -> str:
    parts = path.relative_to(PKG.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PKG.rglob("*.py"))}
LIBRARY = sorted(n for n in MODULES if not n.endswith(".__main__"))   # __main__ runs the CLI


def _skipped(node: ast.AST) -> bool:
    """``if __name__ == "__main__":`` (a script's own imports: run so, the module is ``__main__``,
    not the library module) and ``if TYPE_CHECKING:`` (never run)."""
    if not isinstance(node, ast.If):
        return False
    test = ast.unparse(node.test)
    return test in ("__name__ == '__main__'", 'TYPE_CHECKING', 'typing.TYPE_CHECKING')


def imports_of(name: str) -> set[str]:
    """unildr_lab modules that ``name`` imports anywhere in its code (lazy imports included)."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if _skipped(node):
            return
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            found.add(mod)
            found.update(f"{mod}.{a.name}" for a in node.names)      # from pkg import submodule
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(), str(path)))
    return {m for m in found if m in MODULES and m != name}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def strong(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                strong(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strong(v)
    return out


def test_the_cycle_finder_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circle_among_unildr_lab_modules():
    graph = {}
    for name in MODULES:
        # importing a.b.c runs a and a.b first: a package's own submodules are not a circle
        graph[name] = {m for m in imports_of(name) if not name.startswith(m + ".")}
    found = {frozenset(c) for c in cycles(graph)}
    assert found <= set(KNOWN_CIRCLES), [sorted(c) for c in found - set(KNOWN_CIRCLES)]
    assert set(KNOWN_CIRCLES) <= found, "a known circle is gone: delete it from KNOWN_CIRCLES"


def test_runs_and_distributed_import_one_way():
    assert "unildr_lab.distributed" in imports_of("unildr_lab.runs")
    assert "unildr_lab.runs" not in imports_of("unildr_lab.distributed")


@pytest.mark.parametrize("name", LIBRARY)
def test_every_module_imports(name):
    try:
        importlib.import_module(name)
    except ModuleNotFoundError as err:          # an optional third-party extra, not the kit
        if err.name and not err.name.startswith("unildr_lab"):
            pytest.skip(f"{name} needs {err.name}")
        raise


def test_no_module_is_over_the_line_limit():
    long = {name: len(p.read_text().splitlines()) for name, p in MODULES.items()}
    long = {name: n for name, n in long.items() if n > MAX_LINES}
    assert set(long) <= set(LONG_OK), {n: k for n, k in long.items() if n not in LONG_OK}


@pytest.mark.parametrize("concept", sorted(CONCEPTS))
def test_each_paper_concept_has_a_module_named_after_it(concept):
    name, phrase = CONCEPTS[concept]
    doc = ast.get_docstring(ast.parse(MODULES[name].read_text())) or ""
    assert phrase in doc.lower(), f"{name}'s docstring does not say it holds {concept}"
