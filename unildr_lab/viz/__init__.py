"""Visualisation: the notebooks' plots and explorers, rerun recordings, viser scenes.

Imports are lazy (module ``__getattr__``): ``import unildr_lab.viz`` loads neither rerun nor
viser (nor matplotlib); each name loads its module on first use.

=======================  =====================================================================
module                   holds
=======================  =====================================================================
``masks``                mask heatmaps of the three passes (notebook 02)
``latent_space``         thought tokens, PCA / t-SNE maps, k-NN modality separability (01, 04)
``trajectories``         flow ODE paths of a block's tokens per solver and step count (03)
``explorers``            ipywidgets explorers over plain view functions (02, 03, 00/04)
``scene_viser``          viser scenes: tabletop, latent polylines, self-contained HTML (05)
``rollout_rerun``        rerun recordings (rollouts, training curves); inline viewer (04, 05)
``inline``               widgets with a static PNG for exported pages
=======================  =====================================================================
"""

from __future__ import annotations

import importlib

_WHERE = {
    # masks
    "layout": "masks", "plot_mask": "masks", "plot_passes": "masks",
    # latent_space
    "ThoughtTokens": "latent_space", "Separability": "latent_space",
    "collect_thoughts": "latent_space", "embed_2d": "latent_space", "separability": "latent_space",
    "plot_embedding": "latent_space", "plot_thoughts": "latent_space", "plot_comparison": "latent_space",
    # trajectories
    "FlowPaths": "trajectories", "ProjectedPaths": "trajectories", "flow_paths": "trajectories",
    "project_paths": "trajectories", "endpoint_distances": "trajectories",
    "plot_paths": "trajectories", "plot_step_effect": "trajectories",
    # explorers
    "mask_view": "explorers", "intervention_view": "explorers", "ode_view": "explorers",
    "mask_explorer": "explorers", "intervention_explorer": "explorers", "ode_explorer": "explorers",
    # scene_viser
    "SceneHandles": "scene_viser", "PathHandles": "scene_viser", "add_scene": "scene_viser",
    "frame": "scene_viser", "add_latent_paths": "scene_viser", "serving": "scene_viser",
    "start_server": "scene_viser",
    "scene_html": "scene_viser", "export_html": "scene_viser", "show_inline": "scene_viser",
    # rollout_rerun
    "rollout_to_rrd": "rollout_rerun", "metrics_to_rrd": "rollout_rerun",
    "show_rrd": "rollout_rerun", "viewer_command": "rollout_rerun",
    # inline: widgets with a static image for exported pages
    "display_with_fallback": "inline", "figure_png": "inline", "fallback_bundle": "inline",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    globals()[name] = value            # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
