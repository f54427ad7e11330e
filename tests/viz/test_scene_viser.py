"""The viser scene of a tabletop: a server on 127.0.0.1, a point cloud, frames, a trajectory."""

import numpy as np
import pytest

from unildr_lab.tasks.tabletop import TabletopEnv, point_cloud
from unildr_lab.viz.scene_viser import add_scene, serving


def test_add_scene_on_a_loopback_server():
    scene = TabletopEnv().reset(3, "stack")
    cloud = point_cloud(scene, 128)
    traj = np.c_[np.linspace(0.2, 0.6, 5), np.full(5, 0.4), np.linspace(0.3, 0.1, 5), np.zeros(5)]
    with serving() as server:
        assert server.get_host() == "127.0.0.1" and server.get_port() > 0
        h = add_scene(server, scene, cloud, trajectory=traj, prefix="tt")
        assert h.names == ["/tt/cloud", "/tt/gripper", "/tt/trajectory", "/tt/waypoints"]
        assert h.cloud.points.shape == (128, 3)
        assert np.allclose(h.gripper.position, scene.gripper_pos)
        assert h.trajectory.points.shape == (4, 2, 3)
        assert h.waypoints.batched_positions.shape == (5, 3)
        h2 = add_scene(server.scene, scene, cloud)          # a SceneApi works too; no trajectory
        assert h2.trajectory is None and h2.names == ["/tabletop/cloud", "/tabletop/gripper"]


def test_bad_cloud_is_rejected():
    scene = TabletopEnv().reset(0, "push")
    with serving() as server, pytest.raises(ValueError, match="cloud must be"):
        add_scene(server, scene, np.zeros((10, 3)))
