"""Log a tabletop rollout (or an expert demo), or a run's training curves, to a rerun
recording (``.rrd``).

:func:`rollout_to_rrd`: one episode, step by step.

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


:func:`metrics_to_rrd`: the ``history`` of a ``metrics.json`` (one dict per logged step:
``step``, ``total``, ``cont``, ``diff``, ``lr``, ...) as scalars ``train/<key>`` on the time
line ``"step"``, and its ``evals`` as ``eval/<key>`` (nested dicts flattened:
``eval/by_hops/3``); the run's other top-level fields go to the static text ``run``.

Open a file with ``.venv/bin/rerun path.rrd`` (:func:`viewer_command` prints the exact
command), or inline in JupyterLab with :func:`show_rrd` (rerun's own ``rerun-notebook`` viewer,
its assets served by the kernel on localhost: ``RERUN_NOTEBOOK_ASSET=serve-local``).
Both files are written atomically (temporary file + ``os.replace``), so a reader never sees
half a recording.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

# rerun-notebook loads its viewer (widget.js + wasm) from app.rerun.io unless told otherwise;
# the kit reaches no network, so the kernel serves the installed copy on localhost instead.
os.environ.setdefault("RERUN_NOTEBOOK_ASSET", "serve-local")

import rerun as rr  # noqa: E402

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
    with _recording(path, application_id, f"{record.family}-{record.seed}") as rec:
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
    return Path(path)


@contextmanager
def _recording(path, application_id: str, recording_id: str) -> Iterator[rr.RecordingStream]:
    """A recording stream saved to a temporary file that replaces ``path`` on success only."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rec.save(str(tmp))
    try:
        yield rec
        rec.flush()
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise
    rec.disconnect()
    os.replace(tmp, path)


def _scalars(row: dict, prefix: str = "") -> Iterator[tuple[str, float]]:
    """(name, value) of the finite numbers in ``row``, nested dicts as ``a/b``; skips ``step``,
    booleans, strings and lists (e.g. an evaluation's per-example ``correct``)."""
    for key, v in row.items():
        name = f"{prefix}{key}"
        if isinstance(v, dict):
            yield from _scalars(v, f"{name}/")
        elif isinstance(v, int | float) and not isinstance(v, bool) and name != "step":
            if math.isfinite(v):
                yield name, float(v)


def metrics_to_rrd(metrics, path, application_id: str = "unildr_lab.training",
                   recording_id: str | None = None) -> Path:
    """Write training curves to ``path`` and return the path.

    ``metrics`` is a ``metrics.json`` path, its parsed dict (``history``, optional ``evals``,
    other fields) or a bare history: a list of dicts that each carry ``step``.
    """
    if isinstance(metrics, str | os.PathLike):
        metrics = json.loads(Path(metrics).read_text())
    data = {"history": list(metrics)} if isinstance(metrics, list | tuple) else dict(metrics)
    history, evals = list(data.get("history") or []), list(data.get("evals") or [])
    if not history and not evals:
        raise ValueError("metrics_to_rrd: no history and no evals to record")
    for i, row in enumerate(history + evals):
        if not isinstance(row, dict) or "step" not in row:
            raise ValueError(f"metrics_to_rrd: row {i} has no 'step': {row!r}")
    if recording_id is None:
        recording_id = "-".join(str(data[k]) for k in ("task", "variant", "seed") if k in data) or "run"
    with _recording(path, application_id, recording_id) as rec:
        info = {k: v for k, v in data.items() if k not in ("history", "evals")}
        if info:
            rec.log("run", rr.TextDocument("\n".join(f"{k}: {v}" for k, v in info.items())), static=True)
        for group, rows in (("train", history), ("eval", evals)):
            for row in rows:
                rec.set_time(TIMELINE, sequence=int(row["step"]))
                for name, v in _scalars(row):
                    rec.log(f"{group}/{name}", rr.Scalars(v))
    return Path(path)


# --- the recording in the notebook ----------------------------------------------------------
def viewer_command(path) -> str:
    """The shell command that opens ``path`` in the standalone viewer: the ``rerun`` executable
    installed beside this Python (``.venv/bin/rerun``; often not on PATH) and an absolute path."""
    import shutil
    import sys

    exe = Path(sys.executable).parent / "rerun"
    exe = str(exe) if exe.exists() else (shutil.which("rerun") or f"{sys.executable} -m rerun")
    return f"{exe} {Path(path).resolve()}"


def show_rrd(path, width: int | str = "auto", height: int | str = 480, fallback=None):
    """Show the recording at ``path`` inline with rerun's own notebook viewer (the
    ``rerun-notebook`` widget, the same version as ``rerun-sdk``), with ``fallback`` (a
    matplotlib figure or PNG bytes) as the static image of exported pages. Prints the command
    for the standalone viewer. Returns the viewer (None outside IPython or without
    ``rerun-notebook``)."""
    print("standalone viewer:", viewer_command(path))
    try:
        from IPython import get_ipython
    except ImportError:
        return None
    if get_ipython() is None:
        return None
    try:
        from rerun.notebook import Viewer
        viewer = Viewer(width=width, height=height, use_global_recording=False)
    except Exception as err:     # rerun-notebook missing or incompatible: say so, keep going
        print(f"(no inline viewer: {err})")
        return None
    widget = viewer._viewer                            # the rerun_notebook anywidget
    if fallback is not None:
        from .inline import display_with_fallback
        display_with_fallback(widget, fallback, text=f"rerun viewer: {Path(path).name}")
    else:
        from IPython.display import display
        display(widget)
    widget.send_rrd(Path(path).read_bytes())           # queued until the viewer says it is ready
    return viewer
