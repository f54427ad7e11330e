"""The kit's tasks (``docs/design.md#toy-tasks``): the generated toys ``pointer-chase`` (VLM)
and ``tabletop`` (VLA), and ``zebra-cot`` (chains read from a local Zebra-CoT file).

What a task object provides is the :class:`.base.Task` protocol. :data:`TASKS` and
:data:`TOYS` are the one list of names the commands, variants and ``reproduce`` choose from.
"""

from __future__ import annotations

TOYS = ("pointer-chase", "tabletop")          # generated here, no data needed
TASKS = (*TOYS, "zebra-cot")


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
