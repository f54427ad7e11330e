"""Every relative link and anchor in README.md, docs/*.md and the notebooks' markdown cells
resolves, and so does every ``docs/design.md#anchor`` a docstring or comment under unildr_lab/
cites: the file exists and the anchor is the GitHub slug of one of its headings. Standard
library only; nothing is imported or run from the files it reads."""

from __future__ import annotations

import json
import re
import unicodedata
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

INLINE = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HTML = re.compile(r"""<(?:img|a)\b[^>]*?\b(?:src|href)\s*=\s*["']([^"']+)["']""", re.I)
FENCE = re.compile(r"^(```|~~~).*?^\1[^\n]*$", re.S | re.M)
CODE_SPAN = re.compile(r"`[^`\n]*`")
HEADING = re.compile(r"^(#{1,6})[ \t]+(.+?)[ \t]*#*[ \t]*$", re.M)
DESIGN_REF = re.compile(r"docs/design\.md#([A-Za-z0-9_-]+)")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: markup dropped, lower case, punctuation removed except
    ``-`` and ``_``, spaces to ``-``."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)      # [text](url) -> text
    text = re.sub(r"<[^>]+>", "", text).replace("`", "")
    text = unicodedata.normalize("NFC", text).strip().lower()
    text = "".join(c for c in text if c.isalnum() or c in " -_")
    return text.replace(" ", "-")


def anchors(markdown: str) -> set[str]:
    """Every anchor of a Markdown text, duplicates numbered as GitHub does (``a``, ``a-1``, ...)."""
    seen: dict[str, int] = {}
    out = set()
    for _, title in HEADING.findall(FENCE.sub("", markdown)):
        base = slug(title)
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(markdown: str) -> list[str]:
    """The link targets of a Markdown text (inline links, images, HTML src/href), outside code."""
    text = CODE_SPAN.sub("", FENCE.sub("", markdown))
    return INLINE.findall(text) + HTML.findall(text)


@cache
def _markdown_of(path: Path) -> str:
    if path.suffix == ".ipynb":
        cells = json.loads(path.read_text())["cells"]
        return "\n\n".join("".join(c["source"]) for c in cells if c["cell_type"] == "markdown")
    return path.read_text()


def broken(source: Path, markdown: str, root: Path = ROOT) -> list[str]:
    """One line per link of ``markdown`` (written in ``source``) that does not resolve."""
    found = []
    for target in links(markdown):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("//"):
            continue                                     # http:, https:, mailto:, ...: not checked
        path_part, _, anchor = target.partition("#")
        dest = (source.parent / path_part).resolve() if path_part else source
        where = f"{source.relative_to(root)}: {target}"
        if not dest.exists():
            found.append(f"{where}: no file {dest.relative_to(root) if dest.is_relative_to(root) else dest}")
        elif anchor and dest.suffix in (".md", ".ipynb") and anchor not in anchors(_markdown_of(dest)):
            found.append(f"{where}: no heading with anchor #{anchor} in {dest.name}")
    return found


def documents() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")),
            *sorted((ROOT / "notebooks").glob("*.ipynb"))]


def test_every_relative_link_and_anchor_resolves():
    problems = [p for doc in documents() for p in broken(doc, _markdown_of(doc))]
    assert not problems, "broken links:\n" + "\n".join(problems)


def _cited_in(path: Path) -> str:
    if path.suffix == ".ipynb":                 # markdown and code cells alike
        return "\n".join("".join(c["source"]) for c in json.loads(path.read_text())["cells"])
    return path.read_text()


def test_every_design_reference_in_the_code_names_a_section():
    """Plain-text citations (docstrings, comments, notebook cells), not only Markdown links."""
    known = anchors((ROOT / "docs" / "design.md").read_text())
    cited = [*sorted((ROOT / "unildr_lab").rglob("*.py")), *sorted((ROOT / "benchmarks").glob("*.py")),
             *sorted((ROOT / "notebooks").glob("*.ipynb"))]
    problems = [f"{path.relative_to(ROOT)}: docs/design.md#{a}"
                for path in cited for a in DESIGN_REF.findall(_cited_in(path)) if a not in known]
    assert not problems, "no such section in docs/design.md:\n" + "\n".join(problems)


def test_design_has_the_section_anchors_others_link_to():
    want = {"conventions", "the-reasoning-chain", "the-three-packed-passes-and-their-masks", "inference",
            "variants", "toy-tasks", "backbones", "notebooks", "commands", "what-counts-as-working"}
    assert want <= anchors((ROOT / "docs" / "design.md").read_text())


# --- the checker itself, on synthetic files -----------------------------------------------------

def test_slugs_follow_github():
    assert slug("The three packed passes and their masks") == "the-three-packed-passes-and-their-masks"
    assert slug("Janus-Pro-1.5B at full size on this CPU") == "janus-pro-15b-at-full-size-on-this-cpu"
    assert slug("pointer-chase: the default design") == "pointer-chase-the-default-design"
    assert slug("`reproduce --report` and [docs](x.md)") == "reproduce---report-and-docs"
    assert anchors("# A\n\n## A\n\n```\n# not a heading\n```\n") == {"a", "a-1"}


def test_the_checker_finds_a_broken_file_and_a_broken_anchor(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "other.md").write_text("# Other\n\n## Real section\n")
    (tmp_path / "img.png").write_bytes(b"")
    doc = tmp_path / "README.md"
    text = ("[ok](docs/other.md#real-section) ![ok](img.png) <img src=\"img.png\"> [ok](#top) "
            "[web](https://example.org/x.md) `[in code](missing.md)`\n\n# Top\n\n"
            "[gone](docs/missing.md) [bad anchor](docs/other.md#no-such-section) "
            "<img src=\"nope.png\"> [bad self](#nowhere)\n")
    doc.write_text(text)
    found = broken(doc, text, root=tmp_path)
    assert len(found) == 4, found
    assert any("docs/missing.md" in f and "no file" in f for f in found)
    assert any("#no-such-section" in f for f in found)
    assert any("nope.png" in f for f in found)
    assert any("#nowhere" in f for f in found)
