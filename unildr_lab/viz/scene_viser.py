"""Show a tabletop scene in viser: its point cloud, the gripper frame and a trajectory line;
and latent flow trajectories in 3-D as polylines.

Offline by construction (docs/design.md#what-counts-as-working): :func:`start_server` binds
127.0.0.1 by default, on a free port when none is given; :func:`serving` is the context manager
that stops it again::

    with serving() as server:
        handles = add_scene(server, scene, point_cloud(scene), trajectory=path_xyz)
        frame(server, point_cloud(scene))             # the camera on the table at load
        print(f"open http://127.0.0.1:{server.get_port()}")
        export_html(server, "figures/scene.html")     # self-contained, opens without a server
        show_inline(server)                           # in a notebook: the scene in an iframe

A scene is serialised by viser itself (``server.scene.as_html()``: the viewer's single-file
client with the scene's messages embedded), so the HTML needs no server and no network.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..tasks.tabletop.scene import Scene


@dataclass
class SceneHandles:
    """What :func:`add_scene` added: the cloud, the current gripper frame, the trajectory line
    (or None) and the frames along the trajectory (or None)."""

    cloud: object
    gripper: object
    trajectory: object | None = None
    waypoints: object | None = None

    @property
    def names(self) -> list[str]:
        return [h.name for h in (self.cloud, self.gripper, self.trajectory, self.waypoints)
                if h is not None]


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def start_server(port: int | None = None, host: str = "127.0.0.1"):
    """A ``viser.ViserServer`` on ``host`` (default loopback only) and ``port`` (default: free)."""
    import viser

    return viser.ViserServer(host=host, port=free_port(host) if port is None else int(port),
                             verbose=False)


@contextmanager
def serving(port: int | None = None, host: str = "127.0.0.1") -> Iterator:
    """``with serving() as server: ...``: start a server and always stop it afterwards."""
    server = start_server(port, host)
    try:
        yield server
    finally:
        server.stop()


def _yaw_wxyz(yaw) -> np.ndarray:
    """Quaternions (w, x, y, z) of rotations about +z by ``yaw`` (..,) -> (.., 4)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    return np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=-1)


def add_scene(server_or_scene, scene: Scene, cloud: np.ndarray, trajectory: np.ndarray | None = None,
              prefix: str = "/tabletop", point_size: float = 0.008,
              axes_length: float = 0.06) -> SceneHandles:
    """Add ``cloud`` (N, 6: xyz, rgb in [0, 1]), the gripper frame of ``scene`` and, if given,
    ``trajectory`` ((T, 3) grasp points, or (T, 4) with the yaw last) under ``prefix``.

    ``server_or_scene`` is a ``viser.ViserServer`` or its ``.scene`` (a ``SceneApi``).
    """
    api = getattr(server_or_scene, "scene", server_or_scene)
    cloud = np.asarray(cloud, dtype=np.float32)
    if cloud.ndim != 2 or cloud.shape[1] != 6:
        raise ValueError(f"cloud must be (N, 6) = (xyz, rgb), got {cloud.shape}")
    prefix = "/" + prefix.strip("/")
    handles = SceneHandles(
        cloud=api.add_point_cloud(f"{prefix}/cloud", cloud[:, :3], np.clip(cloud[:, 3:], 0, 1),
                                  point_size=point_size),
        gripper=api.add_frame(f"{prefix}/gripper", axes_length=axes_length, axes_radius=axes_length / 12,
                              position=scene.gripper_pos.astype(np.float64),
                              wxyz=_yaw_wxyz(scene.gripper_yaw)),
    )
    if trajectory is not None:
        traj = np.asarray(trajectory, dtype=np.float64)
        if traj.ndim != 2 or traj.shape[1] not in (3, 4) or len(traj) < 2:
            raise ValueError(f"trajectory must be (T >= 2, 3) or (T, 4) with yaw, got {traj.shape}")
        xyz = traj[:, :3]
        segments = np.stack([xyz[:-1], xyz[1:]], axis=1).astype(np.float32)           # (T-1, 2, 3)
        handles.trajectory = api.add_line_segments(f"{prefix}/trajectory", segments, (230, 60, 30),
                                                   thickness=0.004)
        yaw = traj[:, 3] if traj.shape[1] == 4 else np.zeros(len(traj))
        handles.waypoints = api.add_batched_axes(f"{prefix}/waypoints", _yaw_wxyz(yaw), xyz,
                                                 axes_length=axes_length / 2,
                                                 axes_radius=axes_length / 30)
    return handles


def frame(server, points: np.ndarray, direction=(0.5, -1.0, 1.1), margin: float = 0.8,
          fov_deg: float = 50.0) -> tuple[np.ndarray, np.ndarray]:
    """Set the initial camera so that ``points`` (N, >= 3; e.g. the table's cloud) fill the view:
    look at the centre of their bounding box from ``direction`` (z up), at the distance where
    the bounding sphere fits the field of view, times ``margin`` (below 1: a flat table needs
    less than its bounding sphere). Exported HTML keeps it (the
    camera messages are part of viser's scene serialisation). Returns (position, look_at)."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    lo, hi = xyz.min(0), xyz.max(0)
    centre = (lo + hi) / 2
    radius = max(float(np.linalg.norm(hi - lo)) / 2, 1e-3)
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    dist = margin * radius / np.sin(np.radians(fov_deg) / 2)
    position = centre + dist * d
    cam = server.initial_camera
    cam.fov = float(np.radians(fov_deg))
    cam.up = (0.0, 0.0, 1.0)
    cam.look_at = tuple(centre)
    cam.position = tuple(position)
    return position, centre


# --- latent trajectories as polylines -------------------------------------------------------
@dataclass
class PathHandles:
    """What :func:`add_latent_paths` added: the polylines, the start points and the end points
    (and the clean targets, or None)."""

    lines: object
    starts: object
    ends: object
    targets: object | None = None

    @property
    def names(self) -> list[str]:
        return [h.name for h in (self.lines, self.starts, self.ends, self.targets) if h is not None]


def _rgb(colors, P: int) -> np.ndarray:
    """(P, 3) float colours in [0, 1] from None (tab10 cycle), one colour (3,) or (P, 3)."""
    if colors is None:
        import matplotlib.pyplot as plt

        return np.array([plt.get_cmap("tab10")(i % 10)[:3] for i in range(P)])
    c = np.asarray(colors, dtype=np.float64)
    c = c / 255.0 if c.max() > 1.0 else c
    c = np.broadcast_to(c, (P, 3)) if c.shape == (3,) else c
    if c.shape != (P, 3):
        raise ValueError(f"colors must be (3,) or (P, 3) = ({P}, 3), got {c.shape}")
    return c


def add_latent_paths(server_or_scene, paths: np.ndarray, colors=None, targets: np.ndarray | None = None,
                     prefix: str = "/latents", thickness: float = 0.01,
                     point_size: float = 0.04) -> PathHandles:
    """Add P polylines ``paths`` (P, T, 3) (e.g. :meth:`ProjectedPaths.polylines` of a 3-D
    projection: one flow path per thought token) under ``prefix``: the lines, the starts
    (noise, grey) and the ends (path colour); ``targets`` (P, 3) adds the clean tokens z*."""
    api = getattr(server_or_scene, "scene", server_or_scene)
    p = np.asarray(paths, dtype=np.float32)
    if p.ndim != 3 or p.shape[2] != 3 or p.shape[1] < 2:
        raise ValueError(f"paths must be (P, T >= 2, 3), got {p.shape}")
    P, T, _ = p.shape
    rgb = _rgb(colors, P)
    segments = np.stack([p[:, :-1], p[:, 1:]], axis=2).reshape(P * (T - 1), 2, 3)   # (P*(T-1), 2, 3)
    seg_rgb = np.repeat(rgb, T - 1, axis=0)[:, None, :].repeat(2, axis=1)             # (P*(T-1), 2, 3)
    prefix = "/" + prefix.strip("/")
    handles = PathHandles(
        lines=api.add_line_segments(f"{prefix}/paths", segments, (seg_rgb * 255).astype(np.uint8),
                                    thickness=thickness),
        starts=api.add_point_cloud(f"{prefix}/noise", p[:, 0], np.full((P, 3), 0.55),
                                   point_size=point_size),
        ends=api.add_point_cloud(f"{prefix}/ends", p[:, -1], rgb, point_size=point_size * 1.2),
    )
    if targets is not None:
        tg = np.asarray(targets, dtype=np.float32)
        if tg.shape != (P, 3):
            raise ValueError(f"targets must be (P, 3) = ({P}, 3), got {tg.shape}")
        handles.targets = api.add_point_cloud(f"{prefix}/targets", tg, np.zeros((P, 3)),
                                              point_size=point_size * 1.5, point_shape="diamond")
    return handles


# --- a scene without a server: self-contained HTML, inline notebook display ----------------
def scene_html(server, dark_mode: bool = False) -> str:
    """The current scene of ``server`` as one self-contained HTML document (viser's client
    with the serialised scene embedded)."""
    return server.scene.as_html(dark_mode=dark_mode)


def export_html(server, path, dark_mode: bool = False) -> Path:
    """Write :func:`scene_html` to ``path`` atomically; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(scene_html(server, dark_mode), encoding="utf-8")
    os.replace(tmp, path)
    return path


def show_inline(server, height: int = 420, dark_mode: bool = False) -> bool:
    """Show the scene inline when running under IPython (an iframe of :func:`scene_html`);
    returns whether it did. Outside IPython it does nothing: viser's own fallback would open a
    web browser, which a script or a test must not do."""
    try:
        from IPython import get_ipython
    except ImportError:
        return False
    if get_ipython() is None:
        return False
    server.scene.show(height=height, dark_mode=dark_mode)
    return True
