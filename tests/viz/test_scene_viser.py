"""The viser scene of a tabletop: a server on 127.0.0.1, a point cloud, frames, a trajectory;
latent polylines; the scene exported to one self-contained HTML file."""

import re
import socket

import numpy as np
import pytest

from unildr_lab.tasks.tabletop import TabletopEnv, point_cloud
from unildr_lab.viz.scene_viser import (
    add_latent_paths,
    add_scene,
    export_html,
    scene_html,
    serving,
    show_inline,
)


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
    scene = TabletopEnv().reset(0, "relay")
    with serving() as server, pytest.raises(ValueError, match="cloud must be"):
        add_scene(server, scene, np.zeros((10, 3)))


def _scene_messages(html: str) -> list[tuple[str, str]]:
    """(message type, node name) of the scene embedded in viser's HTML, decoded as its client
    does: base64 -> [8-byte size | zstd] -> [8-byte length | msgpack | buffers]."""
    import base64

    import msgspec
    import zstandard

    raw = base64.b64decode(re.search(r'__VISER_EMBED_DATA__="([^"]+)"', html).group(1))
    size = int.from_bytes(raw[:8], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[8:], max_output_size=size)
    n = int.from_bytes(inner[:8], "little")
    meta = msgspec.msgpack.decode(inner[8: 8 + n])
    return [(m[1].get("type"), m[1].get("name")) for m in meta["messages"]]


def test_latent_paths_as_polylines():
    rng = np.random.default_rng(0)
    paths = rng.normal(size=(3, 5, 3))
    with serving() as server:
        h = add_latent_paths(server, paths, colors=[[1, 0, 0], [0, 1, 0], [0, 0, 1]],
                             targets=np.zeros((3, 3)), prefix="flow")
        assert h.names == ["/flow/paths", "/flow/noise", "/flow/ends", "/flow/targets"]
        seg = h.lines.points                                                   # (P*(T-1), 2, 3)
        assert seg.shape == (12, 2, 3)
        np.testing.assert_allclose(seg[:4, 0], paths[0, :-1], atol=1e-6)       # path 0, in order
        np.testing.assert_allclose(seg[:4, 1], paths[0, 1:], atol=1e-6)
        assert (h.lines.colors[4:8] == [0, 255, 0]).all()                      # path 1 is green
        np.testing.assert_allclose(h.starts.points, paths[:, 0], atol=1e-2)    # float16 on the wire
        np.testing.assert_allclose(h.ends.points, paths[:, -1], atol=1e-2)
        h2 = add_latent_paths(server.scene, paths[:, :2])
        assert h2.targets is None and h2.lines.points.shape == (3, 2, 3)
        with pytest.raises(ValueError, match="paths must be"):
            add_latent_paths(server, paths[:, :1])
        with pytest.raises(ValueError, match="colors must be"):
            add_latent_paths(server, paths, colors=np.zeros((2, 3)))


def test_scene_exports_to_self_contained_html(tmp_path):
    scene = TabletopEnv().reset(1, "relay")
    with serving() as server:
        port = server.get_port()
        add_scene(server, scene, point_cloud(scene, 64), prefix="tt")
        add_latent_paths(server, np.random.default_rng(1).normal(size=(2, 4, 3)))
        path = export_html(server, tmp_path / "out" / "scene.html")
        again = scene_html(server)                                # a second export works too
        assert show_inline(server) is False                       # no IPython: no browser opened
    html = path.read_text()
    assert html.lower().startswith("<!doctype html>") and "__VISER_EMBED_DATA__" in html
    assert not list(path.parent.glob(".*.tmp"))
    refs = re.findall(r'(?:src|href)="([^"]*)"', html)
    assert refs and all(r.startswith("data:") for r in refs)     # self-contained: nothing to fetch
    nodes = _scene_messages(html)
    assert ("PointCloudMessage", "/tt/cloud") in nodes and ("FrameMessage", "/tt/gripper") in nodes
    assert ("LineSegmentsMessage", "/latents/paths") in nodes
    assert _scene_messages(again) == nodes
    # the server is gone: its port is free again
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


def test_frame_looks_at_the_cloud_from_a_fitting_distance():
    from unildr_lab.viz.scene_viser import frame, serving

    scene = TabletopEnv().reset(1, "relay")
    cloud = point_cloud(scene, 256)
    with serving() as server:
        position, look_at = frame(server, cloud, margin=1.0, fov_deg=50.0)
        cam = server.initial_camera
        assert np.allclose(cam.look_at, look_at) and np.allclose(cam.position, position)
    xyz = cloud[:, :3]
    assert np.allclose(look_at, (xyz.min(0) + xyz.max(0)) / 2)
    radius = np.linalg.norm(xyz.max(0) - xyz.min(0)) / 2
    # the bounding sphere just fits the field of view: dist * sin(fov / 2) = radius
    assert np.isclose(np.linalg.norm(position - look_at) * np.sin(np.radians(25.0)), radius)
    assert position[2] > look_at[2]                      # from above the table
