"""The rerun recording of a tabletop episode: written atomically, read back with rerun's reader."""

import numpy as np
import pytest
from rerun.chunk import RrdReader

from unildr_lab.tasks.tabletop import make_demos
from unildr_lab.viz.rollout_rerun import ACTION_NAMES, STATE_NAMES, rollout_to_rrd


def _timelines(path):
    """entity path -> sorted 'step' values, from the recording as rerun reads it."""
    out = {}
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        steps = batch.column("step").to_pylist() if "step" in batch.schema.names else []
        out.setdefault(chunk.entity_path, []).extend(steps)
    return {k: sorted(v) for k, v in out.items()}


def test_demo_recording_round_trip(tmp_path):
    demo = make_demos("push", n=1, seed=3)[0]
    path = rollout_to_rrd(demo, tmp_path / "sub" / "demo.rrd", image_size=32, cloud_points=64)
    assert path.exists() and not list(path.parent.glob(".*.tmp"))
    T = demo.T
    ents = _timelines(path)
    for name in ("/camera/image", "/world/cloud", "/world/gripper", "/world/trajectory"):
        assert ents[name] == list(range(T + 1)), name
    for name in STATE_NAMES:
        assert ents[f"/state/{name}"] == list(range(T + 1))
    for name in ACTION_NAMES:
        assert ents[f"/action/{name}"] == list(range(T))
    assert "/episode" in ents and ents["/episode"] == []          # static text


def test_cloud_has_colours_and_positions(tmp_path):
    demo = make_demos("pick_place", n=1, seed=4)[0]
    demo.scenes, demo.actions = demo.scenes[:3], demo.actions[:2]
    path = rollout_to_rrd(demo, tmp_path / "short.rrd", cloud_points=50)
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.entity_path == "/world/cloud":
            batch = chunk.to_record_batch()
            pos = batch.column("Points3D:positions").to_pylist()
            col = batch.column("Points3D:colors").to_pylist()
            assert [len(p) for p in pos] == [50, 50, 50] and [len(c) for c in col] == [50, 50, 50]
            assert np.isfinite(np.array(pos[0], dtype=float)).all()


def test_bad_records_are_rejected(tmp_path):
    demo = make_demos("push", n=1, seed=3)[0]
    demo.scenes = []
    with pytest.raises(ValueError, match="no scenes"):
        rollout_to_rrd(demo, tmp_path / "x.rrd")
