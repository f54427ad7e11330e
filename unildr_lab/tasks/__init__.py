"""Tasks of SPEC §4: the generated toys ``pointer-chase`` (VLM) and ``tabletop`` (VLA), and
``zebra-cot`` (chains read from a local Zebra-CoT file)."""

from __future__ import annotations

TASKS = ("pointer-chase", "tabletop", "zebra-cot")


def get_task(name: str, **kw):
    """The task object of ``name`` (its vocabulary, frozen encoders and example generator)."""
    if name == "pointer-chase":
        from .pointer_chase import PointerChase, PointerChaseConfig
        return PointerChase(PointerChaseConfig(**kw))
    if name == "tabletop":
        from .tabletop.task import Tabletop
        return Tabletop(**kw)
    if name == "zebra-cot":
        from .zebra_cot import ZebraCoT
        return ZebraCoT(**kw)
    raise ValueError(f"unknown task {name!r}; known: {', '.join(TASKS)}")
