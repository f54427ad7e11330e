"""Visualisation: rerun recordings of rollouts, viser scenes (and the notebooks' plots)."""

from .rollout_rerun import rollout_to_rrd
from .scene_viser import SceneHandles, add_scene, serving, start_server

__all__ = ["SceneHandles", "add_scene", "rollout_to_rrd", "serving", "start_server"]
