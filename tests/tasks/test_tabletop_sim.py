"""Tests of the tabletop simulator, its scripted expert and its observations."""

import time

import numpy as np
import pytest

from unildr_lab.tasks.tabletop import (
    COLOURS,
    FAMILIES,
    STATE_DIM,
    WORDS,
    Scene,
    TabletopConfig,
    TabletopEnv,
    clip_action,
    instruction,
    make_demos,
    point_cloud,
    render,
    robot_state,
    success,
)
from unildr_lab.tasks.tabletop.expert import plan_keyframes
from unildr_lab.tasks.tabletop.scene import HALF

HOLD, OPEN = 0.0, 1.0


def act(dx=0.0, dy=0.0, dz=0.0, dyaw=0.0, grip=OPEN):
    return np.array([dx, dy, dz, 0.0, 0.0, dyaw, grip])


def two_block_env(gripper=(0.3, 0.3, 0.2), family="stack"):
    """Red block at (0.3, 0.3), green block at (0.6, 0.3), a blue pad at (0.5, 0.7)."""
    scene = Scene(
        block_pos=[[0.3, 0.3, HALF], [0.6, 0.3, HALF]],
        block_colour=[0, 1],
        pad_pos=[[0.5, 0.7]],
        pad_colour=[2],
        gripper_pos=gripper,
        family=family,
        subject=0,
        target=1 if family == "stack" else 0,
    )
    env = TabletopEnv()
    env.set_scene(scene)
    return env


def move_to(env, xyz, grip):
    """Step straight to xyz (within the per-step limit), keeping the grip value."""
    scene = env.scene
    for _ in range(200):
        d = np.asarray(xyz) - scene.gripper_pos
        if np.abs(d).max() < 1e-9:
            return scene
        scene = env.step(act(*np.clip(d, -0.05, 0.05), grip=grip))
    raise AssertionError("move_to did not arrive")


def pick(env, xy, z=HALF):
    move_to(env, (*xy, 0.2), OPEN)
    move_to(env, (*xy, z), OPEN)
    scene = env.step(act(grip=HOLD))
    return move_to(env, (*xy, 0.2), HOLD), scene


@pytest.fixture(scope="module")
def demos():
    return {f: make_demos(f, n=50, seed=0) for f in FAMILIES}


# ---- determinism and actions ------------------------------------------------------------------


def test_reset_is_deterministic_per_seed_and_family():
    a, b = TabletopEnv().reset(7, "sort"), TabletopEnv().reset(7, "sort")
    assert np.array_equal(a.block_pos, b.block_pos) and np.array_equal(a.pad_pos, b.pad_pos)
    assert np.array_equal(a.block_colour, b.block_colour) and a.gripper_yaw == b.gripper_yaw
    c = TabletopEnv().reset(8, "sort")
    assert not np.array_equal(a.block_pos, c.block_pos)
    assert TabletopEnv().reset(8).family == FAMILIES[8 % len(FAMILIES)]


def test_demos_are_deterministic_and_replay_exactly():
    d1, d2 = make_demos("pick_place", 3, seed=4), make_demos("pick_place", 3, seed=4)
    for a, b in zip(d1, d2, strict=True):
        assert np.array_equal(a.actions, b.actions)
    demo = d1[0]
    env = TabletopEnv()
    env.reset(demo.seed, demo.family)
    for a in demo.actions:
        scene = env.step(a)
    assert np.array_equal(scene.block_pos, demo.scenes[-1].block_pos)
    assert make_demos("pick_place", 1, seed=5)[0].seed != demo.seed


def test_action_clipping_and_ignored_roll_pitch():
    cfg = TabletopConfig(max_step=0.05, max_yaw_step=0.3)
    a = clip_action([1.0, -1.0, 0.01, 2.0, -2.0, 5.0, 0.7], cfg)
    assert np.allclose(a, [0.05, -0.05, 0.01, 0.0, 0.0, 0.3, 0.7])
    env = two_block_env(gripper=(0.5, 0.5, 0.3))
    before = env.scene
    after = env.step([1.0, 1.0, -1.0, 3.0, 3.0, -9.0, 1.0])
    assert np.allclose(after.gripper_pos - before.gripper_pos, [0.05, 0.05, -0.05])
    assert np.isclose(after.gripper_yaw, before.gripper_yaw - 0.3)
    # the grasp point stays inside its box
    for _ in range(30):
        scene = env.step(act(dx=0.05, dz=-0.05))
    assert scene.gripper_pos[0] == 1.0 and scene.gripper_pos[2] >= 0.03


# ---- mechanics --------------------------------------------------------------------------------


def test_grasp_lift_and_release_onto_the_table():
    env = two_block_env()
    lifted, closed = pick(env, (0.3, 0.3))
    assert closed.held == 0 and not closed.gripper_open and closed.grasped[0]
    assert np.isclose(lifted.block_pos[0, 2], 0.2)  # the block rode up with the gripper
    moved = move_to(env, (0.3, 0.6, 0.2), HOLD)
    assert np.allclose(moved.block_pos[0, :2], [0.3, 0.6])
    dropped = env.step(act(grip=OPEN))
    assert dropped.held == -1 and np.isclose(dropped.block_pos[0, 2], HALF)


def test_closing_away_from_a_block_grasps_nothing():
    env = two_block_env()
    move_to(env, (0.3 + 0.05, 0.3, HALF), OPEN)  # beyond the grasp radius
    assert env.step(act(grip=HOLD)).held == -1
    env = two_block_env()
    move_to(env, (0.3, 0.3, 0.15), OPEN)  # above the block
    assert env.step(act(grip=HOLD)).held == -1


def test_stacking_and_covered_blocks_cannot_be_grasped():
    env = two_block_env()
    pick(env, (0.3, 0.3))
    move_to(env, (0.6, 0.3, 0.2), HOLD)
    move_to(env, (0.6, 0.3, 3 * HALF + 0.01), HOLD)
    scene = env.step(act(grip=OPEN))
    assert np.isclose(scene.block_pos[0, 2], 3 * HALF)  # resting on the green block
    assert success(scene)  # "stack the red block on the green block"
    move_to(env, (0.6, 0.3, 0.2), OPEN)
    move_to(env, (0.6, 0.3, HALF), OPEN)  # fingers around the bottom block
    assert env.step(act(grip=HOLD)).held == -1


def test_block_falls_when_its_support_is_pushed_away():
    env = two_block_env()
    pick(env, (0.3, 0.3))
    move_to(env, (0.6, 0.3, 3 * HALF + 0.01), HOLD)
    env.step(act(grip=OPEN))
    move_to(env, (0.6, 0.3, 0.3), OPEN)
    move_to(env, (0.45, 0.3, 0.3), OPEN)
    move_to(env, (0.45, 0.3, 0.035), OPEN)
    scene = move_to(env, (0.7, 0.3, 0.035), OPEN)  # pushes the bottom block out in +x
    assert scene.block_pos[1, 0] > 0.75
    assert np.isclose(scene.block_pos[0, 2], HALF)  # the top block dropped to the table


def test_push_moves_block_without_grasping_and_keeps_it_on_the_table():
    env = two_block_env(family="push")
    move_to(env, (0.2, 0.3, 0.035), HOLD)
    scene = move_to(env, (0.4, 0.3, 0.035), HOLD)
    contact = 0.4 + HALF + 0.02  # block centre one finger radius + half side ahead
    assert np.isclose(scene.block_pos[0, 0], contact) and np.isclose(scene.block_pos[0, 1], 0.3)
    assert not scene.grasped.any() and scene.held == -1
    # a push high above the block does nothing
    env2 = two_block_env(family="push")
    move_to(env2, (0.2, 0.3, 0.15), HOLD)
    assert np.allclose(move_to(env2, (0.4, 0.3, 0.15), HOLD).block_pos[0], [0.3, 0.3, HALF])
    # pushing the red block into the green one pushes both; the table edge stops them
    for _ in range(30):
        scene = env.step(act(dx=0.05, grip=HOLD))
    assert np.allclose(scene.block_pos[:, 0], [1 - 3 * HALF, 1 - HALF], atol=1e-4)
    assert np.isclose(scene.gripper_pos[0], 1 - 4 * HALF - 0.02, atol=1e-4)  # fingers stopped


# ---- families and the expert ------------------------------------------------------------------


def test_instructions_use_only_words_and_name_the_task():
    env = TabletopEnv()
    for f in FAMILIES:
        for seed in range(20):
            scene = env.reset(seed, f)
            text = instruction(scene)
            assert set(text.split()) <= set(WORDS), text
            if f != "sort":
                assert COLOURS[scene.block_colour[scene.subject]] in text.split()
    scene = env.reset(0, "pick_place")
    colour = COLOURS[scene.block_colour[scene.subject]]
    pad = COLOURS[scene.pad_colour[scene.target]]
    assert instruction(scene) == f"put the {colour} block on the {pad} pad"


@pytest.mark.parametrize("family", FAMILIES)
def test_expert_succeeds_and_success_is_false_at_reset(demos, family):
    ds = demos[family]
    assert not any(success(d.scenes[0]) for d in ds)
    rate = np.mean([d.success for d in ds])
    assert rate >= 0.98, f"{family}: expert success {rate:.2f}"
    assert all(d.success == success(d.scenes[-1]) for d in ds)


@pytest.mark.parametrize("family", FAMILIES)
def test_keyframes_and_actions_are_well_formed(demos, family):
    for d in demos[family]:
        assert d.actions.shape == (d.T, 7) and d.actions.dtype == np.float32
        assert len(d.scenes) == d.T + 1 and len(d.keyframe_names) == len(d.keyframes)
        assert (np.diff(d.keyframes) > 0).all() and d.keyframes[0] >= 1
        assert d.keyframes[-1] == d.T
        assert np.abs(d.actions[:, :3]).max() <= 0.05 and np.abs(d.actions[:, 5]).max() <= 0.3
    if family == "sort":  # multi-stage: one pick-and-place per block
        d = demos[family][0]
        assert d.keyframe_names.count("grasp") == d.scenes[0].n_blocks >= 2


def test_push_fails_if_the_block_is_grasped():
    d = make_demos("push", 1, seed=1)[0]
    scene = d.scenes[-1]
    assert success(scene)
    scene.grasped[scene.subject] = True
    assert not success(scene)


def test_demo_generation_is_fast():
    start = time.perf_counter()
    make_demos("sort", 100, seed=3)
    assert time.perf_counter() - start < 5.0


# ---- observations -----------------------------------------------------------------------------


def test_render_shape_content_and_sensitivity():
    env = two_block_env(gripper=(0.5, 0.5, 0.2))
    scene = env.scene
    img = render(scene, 32)
    assert img.shape == (32, 32, 3) and img.dtype == np.uint8
    assert img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 5
    red = (img[..., 0] > 150) & (img[..., 1] < 80) & (img[..., 2] < 80)
    assert red.any()  # the red block is visible
    moved = env.step(act(dx=0.05, dy=0.05))
    assert not np.array_equal(render(moved, 32), img)
    closed = env.step(act(grip=HOLD))
    assert not np.array_equal(render(closed, 64), render(moved, 64))
    assert render(scene, 17).shape == (17, 17, 3)


def test_point_cloud_shape_range_and_determinism():
    scene = TabletopEnv().reset(2, "sort")
    pc = point_cloud(scene, 256, seed=0)
    assert pc.shape == (256, 6) and pc.dtype == np.float32
    assert (pc[:, :3] >= -1e-6).all() and (pc[:, :2] <= 1 + 1e-6).all() and pc[:, 2].max() < 0.6
    assert (pc[:, 3:] >= 0).all() and (pc[:, 3:] <= 1).all()
    assert np.array_equal(pc, point_cloud(scene, 256, seed=0))
    assert not np.array_equal(pc, point_cloud(scene, 256, seed=1))
    assert (pc[:, 2] > HALF).sum() > 20  # block tops and the gripper are sampled
    assert point_cloud(scene, 17, seed=0).shape == (17, 6)


def test_robot_state():
    env = two_block_env(gripper=(0.3, 0.3, 0.2))
    s = robot_state(env.scene)
    assert s.shape == (STATE_DIM,) and s.dtype == np.float32
    assert np.allclose(s[:3], [0.3, 0.3, 0.2]) and s[5] == 1 and s[6] == 0
    assert np.isclose(s[7], 0.2 - 2 * HALF)  # clearance above the red block's top
    lifted, _ = pick(env, (0.3, 0.3))
    s = robot_state(lifted)
    assert s[5] == 0 and s[6] == 1 and np.isclose(s[7], 0.2)  # the held block is ignored


# ---- bad input --------------------------------------------------------------------------------


def test_bad_inputs_raise_clear_errors():
    env = TabletopEnv()
    with pytest.raises(RuntimeError, match="reset"):
        env.step(act())
    env.reset(0, "push")
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        env.step(act(dx=np.nan))
    with pytest.raises(ValueError, match="finite"):
        env.step(act(dyaw=np.inf))
    with pytest.raises(ValueError, match="family"):
        env.reset(0, "juggle")
    with pytest.raises(ValueError, match="seed"):
        env.reset(-1, "push")
    with pytest.raises(ValueError, match="max_step"):
        TabletopConfig(max_step=0.0)
    with pytest.raises(ValueError, match="block_colour"):
        Scene(block_pos=[[0.5, 0.5, HALF]], block_colour=[0, 1], pad_pos=[], pad_colour=[],
              gripper_pos=[0.5, 0.5, 0.2])
    scene = env.scene
    with pytest.raises(ValueError, match="size"):
        render(scene, 0)
    with pytest.raises(ValueError, match="n_points"):
        point_cloud(scene, 3)
    with pytest.raises(ValueError, match="Scene"):
        robot_state("not a scene")
    with pytest.raises(ValueError, match="family"):
        make_demos("juggle", 1)


def test_perturbed_demos_label_the_expert_from_where_the_gripper_is():
    """DART demos: executed actions replay the scenes, each label is the expert's next action
    from the scene it is taken in, keyframes are still reached exactly, noise 0 is the plain demo."""
    from unildr_lab.tasks.tabletop.expert import segment_actions

    clean = make_demos("pick_place", 2, seed=8)
    assert all(np.array_equal(d.actions, d.executed) for d in clean)
    for d in make_demos("pick_place", 2, seed=8, noise=0.3) + make_demos("push", 2, seed=8, noise=0.3):
        assert not np.array_equal(d.actions, d.executed) and d.success
        env = TabletopEnv()
        env.reset(d.seed, d.family)
        for t, a in enumerate(d.executed):
            scene = env.step(a)
            assert np.array_equal(scene.block_pos, d.scenes[t + 1].block_pos)
            assert np.array_equal(scene.gripper_pos, d.scenes[t + 1].gripper_pos)
        frames = plan_keyframes(d.scenes[0])
        starts = [0, *d.keyframes[:-1].tolist()]
        for frame, t0, k in zip(frames, starts, d.keyframes.tolist(), strict=True):
            assert np.allclose(d.scenes[k].gripper_pos, frame.pos, atol=1e-6)
            for t in range(t0, k):
                np.testing.assert_allclose(d.actions[t], segment_actions(d.scenes[t], frame, env.config)[0])
    with pytest.raises(ValueError, match="noise"):
        make_demos("push", 1, noise=1.5)
