"""Generated toy tasks of SPEC §4: ``pointer-chase`` (VLM) and ``tabletop`` (VLA)."""

from __future__ import annotations

TASKS = ("pointer-chase", "tabletop")


def get_task(name: str, **kw):
    """The task object of ``name`` (its vocabulary, frozen encoders and example generator)."""
    if name == "pointer-chase":
        from .pointer_chase import PointerChase, PointerChaseConfig
        return PointerChase(PointerChaseConfig(**kw))
    if name == "tabletop":
        from .tabletop.task import Tabletop
        return Tabletop(**kw)
    raise ValueError(f"unknown task {name!r}; known: {', '.join(TASKS)}")
