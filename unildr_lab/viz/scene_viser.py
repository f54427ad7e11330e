"""Show a tabletop scene in viser: its point cloud, the gripper frame and a trajectory line.

Offline by construction (SPEC §8): :func:`start_server` binds 127.0.0.1 by default, on a
free port when none is given; :func:`serving` is the context manager that stops it again::

    with serving() as server:
        handles = add_scene(server, scene, point_cloud(scene), trajectory=path_xyz)
        print(f"open http://127.0.0.1:{server.get_port()}")
"""

from __future__ import annotations

import socket
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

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
