"""Log a tabletop rollout (or an expert demo) to a rerun recording (``.rrd``), step by step.

Entities, on the sequence time line ``"step"`` (t = 0 .. T; actions exist for t < T):

=========================  =====================================================
``camera/image``           the rendered front image (:func:`.observe.render`)
``world/cloud``            the coloured point cloud (``rr.Points3D``, rgb colours)
``world/gripper``          the grasp point (one point)
``world/trajectory``       the gripper path so far (``rr.LineStrips3D``)
``state/<name>``           the 8 robot-state scalars (x, y, z, sin_yaw, ...)
``action/<name>``          the 7 action scalars executed at t (dx, ..., grip)
``episode``                static text: family, instruction, seed, success
=========================  =====================================================

Open the file with ``rerun path.rrd``. Written atomically (temporary file + ``os.replace``),
so a reader never sees half a recording.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import rerun as rr

from ..tasks.tabletop.observe import point_cloud, render, robot_state

STATE_NAMES = ("x", "y", "z", "sin_yaw", "cos_yaw", "open", "holding", "clearance")
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "grip")
TIMELINE = "step"


def rollout_to_rrd(record, path, image_size: int = 64, cloud_points: int = 256,
                   application_id: str = "unildr_lab.tabletop") -> Path:
    """Write ``record`` to ``path`` and return the path.

    ``record`` is anything with ``scenes`` (T + 1 :class:`Scene`), ``actions`` ((T, 7) or
    None), ``family``, ``instruction``, ``seed`` and ``success``: a recorded
    :class:`~unildr_lab.tasks.tabletop.rollout.Episode` or an expert ``Demo``.
    """
    scenes = getattr(record, "scenes", None)
    if not scenes:
        raise ValueError("rollout_to_rrd: the record has no scenes (run the rollout with record=True)")
    actions = getattr(record, "actions", None)
    actions = np.zeros((0, len(ACTION_NAMES))) if actions is None else np.asarray(actions)
    if actions.ndim != 2 or actions.shape[1] != len(ACTION_NAMES) or len(actions) >= len(scenes) + 1:
        raise ValueError(f"rollout_to_rrd: actions must be (T <= {len(scenes) - 1}, 7), got {actions.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    rec = rr.RecordingStream(application_id, recording_id=f"{record.family}-{record.seed}")
    rec.save(str(tmp))
    try:
        text = (f"family: {record.family}\ninstruction: {record.instruction}\n"
                f"seed: {record.seed}\nsuccess: {bool(record.success)}\nsteps: {len(scenes) - 1}")
        rec.log("episode", rr.TextDocument(text), static=True)
        path_xyz = []
        for t, scene in enumerate(scenes):
            rec.set_time(TIMELINE, sequence=t)
            rec.log("camera/image", rr.Image(render(scene, image_size)))
            cloud = point_cloud(scene, cloud_points, seed=t)                       # (N, 6)
            rec.log("world/cloud", rr.Points3D(cloud[:, :3], colors=cloud[:, 3:], radii=0.006))
            path_xyz.append(scene.gripper_pos.astype(np.float32))
            rec.log("world/gripper", rr.Points3D(path_xyz[-1][None], radii=0.015, colors=[[20, 20, 20]]))
            rec.log("world/trajectory", rr.LineStrips3D([np.stack(path_xyz)], radii=0.004,
                                                        colors=[[230, 60, 30]]))
            for name, v in zip(STATE_NAMES, robot_state(scene), strict=True):
                rec.log(f"state/{name}", rr.Scalars(float(v)))
            if t < len(actions):
                for name, v in zip(ACTION_NAMES, actions[t], strict=True):
                    rec.log(f"action/{name}", rr.Scalars(float(v)))
        rec.flush()
    finally:
        rec.disconnect()
    os.replace(tmp, path)
    return path
