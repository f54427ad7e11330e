"""Named presets of the method and its ablations (docs/design.md#variants, paper §4.3-4.4, App. B.3).

A variant is a set of :class:`UniLaDiRConfig` field values; every variant of a task shares
data, training steps, loss weights and the number and width of thought tokens. ``unildr``
(= ``cont-unified``) is the full method.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .tasks import TASKS


@dataclass(frozen=True)
class Variant:
    name: str
    overrides: dict = field(default_factory=dict)
    tasks: tuple[str, ...] = TASKS
    analysis: str = ""          # which analysis of the paper it belongs to
    summary: str = ""


_V = [
    Variant("unildr", {}, analysis="method", summary="the full method (= cont-unified)"),
    Variant("direct", {"reasoning": False}, analysis="baseline",
            summary="no latent chain (K = 0), same network and budget"),
    # encoding path x latent target (Figure 5 of the paper)
    Variant("cont-unified", {}, analysis="encoding", summary="continuation targets, unified encoder"),
    Variant("recon-unified", {"latent_target": "recon"}, analysis="encoding",
            summary="each block reconstructs its own step, unified encoder"),
    Variant("cont-separate", {"encoding": "separate"}, analysis="encoding",
            summary="continuation targets, one encoder per modality"),
    Variant("recon-separate", {"encoding": "separate", "latent_target": "recon"}, analysis="encoding",
            summary="reconstruction targets, one encoder per modality"),
    Variant("frozen-separate", {"encoding": "separate", "latent_target": "frozen"},
            analysis="encoding", summary="frozen per-modality encoders, targets stay fixed"),
    # unifying more modalities (Figure 4): 'separate' is cont-separate
    Variant("separate", {"encoding": "separate"}, analysis="unify",
            summary="every modality through its own encoder (= cont-separate)"),
    Variant("unify-image-pointcloud", {"unified_modalities": ("image", "pointcloud")},
            tasks=("tabletop",), analysis="unify", summary="image + point cloud unified, state separate"),
    Variant("unify-image-state", {"unified_modalities": ("image", "state")},
            tasks=("tabletop",), analysis="unify", summary="image + state unified, point cloud separate"),
    Variant("unify-pointcloud-state", {"unified_modalities": ("pointcloud", "state")},
            tasks=("tabletop",), analysis="unify", summary="point cloud + state unified, image separate"),
    # training schedule (Figure 6)
    Variant("joint", {}, analysis="training", summary="encoder and reasoner trained together"),
    Variant("separate-stage", {"schedule": "separate-stage"}, analysis="training",
            summary="encoder first (half the steps), then fixed while the reasoner trains"),
    # latent generator (Figure 7)
    Variant("flow", {}, analysis="generator", summary="flow matching (the method)"),
    Variant("l2", {"generator": "l2"}, analysis="generator", summary="direct regression, squared L2"),
    Variant("cosine", {"generator": "cosine"}, analysis="generator",
            summary="direct regression, cosine similarity"),
]

VARIANTS: dict[str, Variant] = {v.name: v for v in _V}
INTERVENTIONS = ("intact", "zeroed", "shuffled", "cross")


def get_variant(name: str, task: str | None = None) -> Variant:
    if name not in VARIANTS:
        raise ValueError(f"unknown variant {name!r}; known: {', '.join(VARIANTS)}")
    v = VARIANTS[name]
    if task is not None and task not in v.tasks:
        raise ValueError(f"variant {name!r} applies to {v.tasks}, not {task!r}")
    return v
