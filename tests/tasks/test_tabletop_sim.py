"""Tests of the tabletop simulator, its scripted expert and its observations."""

import numpy as np
import pytest

from unildr_lab.tasks.tabletop import (
    COLOURS,
    FAMILIES,
    PAD_SIZE,
    PALETTE,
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
from unildr_lab.tasks.tabletop.expert import Z_TRAVEL, imagined_hops, plan_keyframes
from unildr_lab.tasks.tabletop.families import (
    FUNCTION_WORDS,
    NUMBERS,
    TEMPLATES,
    content_words,
    relay_path,
    roles,
    sample_scene,
)
from unildr_lab.tasks.tabletop.observe import PAD_TINT, TABLE_RGB, _camera
from unildr_lab.tasks.tabletop.scene import GRIPPER_RADIUS, HALF, MARKER_SIZE, MARKER_Z, Z_MIN

HOLD, OPEN = 0.0, 1.0
CFG = TabletopConfig()           # the defaults: the step limits, the relay scenes' size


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
    step, yaw = env.config.max_step, env.config.max_yaw_step          # the defaults
    assert (step, yaw) == (CFG.max_step, CFG.max_yaw_step) and 0.3 - step > Z_MIN
    before = env.scene
    after = env.step([1.0, 1.0, -1.0, 3.0, 3.0, -9.0, 1.0])
    assert np.allclose(after.gripper_pos - before.gripper_pos, [step, step, -step])
    assert np.isclose(after.gripper_yaw, before.gripper_yaw - yaw)
    # the grasp point stays inside its box
    for _ in range(30):
        scene = env.step(act(dx=step, dz=-step))
    assert scene.gripper_pos[0] == 1.0 and scene.gripper_pos[2] == Z_MIN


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


def test_fingers_push_a_block_without_grasping_it_and_keep_it_on_the_table():
    """Pushing is simulator physics (no family asks for it any more): fingers moving into a
    block's side at its height slide it along, a pushed block pushes the next, the edge stops."""
    env = two_block_env(family="pick_place")
    move_to(env, (0.2, 0.3, 0.035), HOLD)
    scene = move_to(env, (0.4, 0.3, 0.035), HOLD)
    contact = 0.4 + HALF + GRIPPER_RADIUS  # block centre one finger radius + half side ahead
    assert np.isclose(scene.block_pos[0, 0], contact) and np.isclose(scene.block_pos[0, 1], 0.3)
    assert not scene.grasped.any() and scene.held == -1
    # a push high above the block does nothing
    env2 = two_block_env(family="pick_place")
    move_to(env2, (0.2, 0.3, 0.15), HOLD)
    assert np.allclose(move_to(env2, (0.4, 0.3, 0.15), HOLD).block_pos[0], [0.3, 0.3, HALF])
    # pushing the red block into the green one pushes both; the table edge stops them
    for _ in range(30):
        scene = env.step(act(dx=0.05, grip=HOLD))
    assert np.allclose(scene.block_pos[:, 0], [1 - 3 * HALF, 1 - HALF], atol=1e-4)
    assert np.isclose(scene.gripper_pos[0], 1 - 4 * HALF - GRIPPER_RADIUS, atol=1e-4)  # fingers stopped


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


def test_relay_instructions_name_the_start_pad_and_the_hop_count():
    env, forms = TabletopEnv(), set()
    for seed in range(40):
        scene = env.reset(seed, "relay")
        words = instruction(scene).split()
        block, start = COLOURS[scene.block_colour[scene.subject]], COLOURS[scene.pad_colour[scene.start]]
        hop = "hop" if scene.hops == 1 else "hops"
        assert words == ["put", "the", block, "block", "on", "the", "pad", NUMBERS[scene.hops - 1], hop,
                         "from", "the", start, "pad"]
        assert set(words) <= set(WORDS)
        forms.add(hop)
    assert forms == {"hop", "hops"}


def scene_roles(scene: Scene) -> tuple[int, int, int]:
    """What the instruction of ``scene`` should name, read off the scene: the colours of the
    subject block, of the goal (the pad of pick_place, the block of stack; relay names no goal,
    only its start pad) and of the relay start pad (-1: none)."""
    if scene.family == "sort":
        return -1, -1, -1
    subject = int(scene.block_colour[scene.subject])
    if scene.family == "relay":
        return subject, -1, int(scene.pad_colour[scene.start])
    goal = scene.block_colour if scene.family == "stack" else scene.pad_colour
    return subject, int(goal[scene.target]), -1


@pytest.mark.parametrize("config", [CFG, TabletopConfig(relay_hops=5, relay_pads=6)])
def test_roles_are_the_colours_the_instruction_names_in_every_family(config):
    env, seen = TabletopEnv(config), {f: set() for f in FAMILIES}
    for f in FAMILIES:
        for seed in range(80):
            scene = env.reset(seed, f)
            got = roles(instruction(scene))
            assert got == scene_roles(scene), (f, seed, instruction(scene))
            seen[f].add(got)
    assert seen["sort"] == {(-1, -1, -1)}
    for f in ("pick_place", "stack", "relay"):                 # many colour combinations, not one
        assert len(seen[f]) >= 10, f
        assert all(sum(c >= 0 for c in r) == 2 for r in seen[f]), f   # two roles named
    hops = {env.reset(seed, "relay").hops for seed in range(80)}
    assert hops == set(range(1, config.relay_hops + 1))       # every hop-count word is read


def test_content_words_keep_every_instruction_distinct_and_drop_only_function_words():
    env, content = TabletopEnv(TabletopConfig(relay_hops=5, relay_pads=6)), {}
    for f in FAMILIES:
        for seed in range(150):
            text = instruction(env.reset(seed, f))
            words = content_words(text)
            assert words.split() == [w for w in text.split() if w not in FUNCTION_WORDS]
            assert len(words.split()) == (4 if f == "relay" else 3), text
            content.setdefault(words, set()).add(text)
    assert all(len(texts) == 1 for texts in content.values())    # no two instructions collide
    assert len(content) > 100
    assert content_words("put the red block on the pad one hop from the blue pad") == "put red one blue"
    assert content_words("stack the red block on the green block") == "stack red green"
    with pytest.raises(ValueError, match="not a tabletop instruction"):
        content_words("put the red block on the big pad")


def test_roles_refuse_what_no_template_gives():
    assert roles(TEMPLATES["sort"]) == (-1, -1, -1)
    assert roles("put the red block on the pad one hop from the blue pad") == (0, -1, 2)
    for bad in ("", "fly", "red green", "put the red block", "put the red block on the pad",
                "put the red block on the big pad", "stack the red block on the green pad",
                "put the red block on the pad two hops from the pad",        # relay without a start
                "put the red block on the pad two hops from the big pad",
                "put the red block on the pad six hops from the blue pad",   # not a hop count
                "put the red block on the pad one hops from the blue pad",   # count and noun disagree
                "put the red block on the pad two hop from the blue pad",
                "put every block on the pad of its colour please"):
        with pytest.raises(ValueError, match="not a tabletop instruction"):
            roles(bad)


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
        assert np.abs(d.actions[:, :3]).max() <= CFG.max_step
        assert np.abs(d.actions[:, 5]).max() <= CFG.max_yaw_step
    if family == "sort":  # multi-stage: one pick-and-place per block
        d = demos[family][0]
        assert d.keyframe_names.count("grasp") == d.scenes[0].n_blocks >= 2


def _visit_order(marker: np.ndarray, start: int) -> list[int]:
    """The pads met following ``marker`` from ``start`` until a pad comes round again."""
    seen = [start]
    while int(marker[seen[-1]]) not in seen:
        seen.append(int(marker[seen[-1]]))
    return seen


@pytest.mark.parametrize("relay_hops, relay_pads", [(CFG.relay_hops, CFG.relay_pads), (4, 5)])
def test_relay_chain_visits_new_pads_and_the_target_is_hops_look_ups_away(relay_hops, relay_pads):
    cfg = TabletopConfig(relay_hops=relay_hops, relay_pads=relay_pads)
    env, n = TabletopEnv(cfg), 240
    hops, cycles, back = [], 0, 0
    for seed in range(n):
        s = env.reset(seed, "relay")
        assert s.n_pads == relay_pads and 1 <= s.n_blocks <= 2 and len(set(s.pad_colour)) == relay_pads
        m = s.pad_marker
        assert (m != np.arange(relay_pads)).all() and ((m >= 0) & (m < relay_pads)).all()
        cycles += int(sorted(m) == list(range(relay_pads)) and
                      len(_visit_order(m, 0)) == relay_pads)         # one cycle through all
        back += int(sum(m == s.start) == 1 and m[s.target] == s.start)   # "names the start"
        path = relay_path(s)
        assert path[0] == s.start and len(path) == s.hops + 1
        assert all(path[i + 1] == m[path[i]] for i in range(s.hops))      # each hop reads a marker
        assert len(set(path)) == len(path)                                 # a new pad at every hop
        assert s.target == path[-1] != s.start
        hops.append(s.hops)
    counts = np.bincount(hops)
    assert len(counts) == relay_hops + 1 and counts[0] == 0               # hops in 1..relay_hops
    # the markers off the chain are random: the goal is rarely "the only pad naming the start"
    assert cycles < n / 4 and back < n / 3, (cycles, back)
    assert counts[1:].min() > n / relay_hops / 2                          # each count well covered
    for f in FAMILIES:                          # no other family has markers or a hop chain
        if f != "relay":
            s = env.reset(1, f)
            assert (s.pad_marker == -1).all() and (s.start, s.hops) == (-1, 0)
            with pytest.raises(ValueError, match="relay"):
                relay_path(s)


def _pads_holding(scene: Scene, block: int) -> list[int]:
    xy = scene.block_pos[block, :2]
    return [m for m in range(scene.n_pads) if (np.abs(xy - scene.pad_pos[m]) <= PAD_SIZE / 2).all()]


@pytest.mark.parametrize("noise", [0.0, 0.3])
def test_expert_relay_puts_the_block_on_the_target_pad_and_no_other(demos, noise):
    ds = demos["relay"] if noise == 0.0 else make_demos("relay", 40, seed=2, noise=noise)
    ok = [d for d in ds if d.success]
    assert len(ok) >= (1.0 if noise == 0.0 else 0.9) * len(ds)
    for d in ok:
        first, last = d.scenes[0], d.scenes[-1]
        b = first.subject
        assert _pads_holding(last, b) == [first.target] != [first.start]
        assert last.held == -1 and np.isclose(last.block_pos[b, 2], HALF)
        for m in range(last.n_pads):            # success is "on the target pad", not "on a pad"
            moved = last.copy()
            moved.block_pos[b, :2] = last.pad_pos[m]
            assert success(moved) == (m == first.target)
    assert {d.scenes[0].hops for d in ok} == set(range(1, CFG.relay_hops + 1))


def test_imagined_hops_carry_the_block_over_each_pad_a_look_up_reads(demos):
    """One imagined keyframe per look-up, over the pad it reads: the start pad, then every
    pad reached but the last (which is the real carry keyframe's); the carry's yaw and grip."""
    for d in demos["relay"][:20]:
        scene = d.scenes[0]
        before = scene.copy()
        frames = imagined_hops(scene)
        assert len(frames) == scene.hops
        others = np.arange(scene.n_blocks) != scene.subject
        path = relay_path(scene)
        carry = d.scenes[int(d.keyframes[d.keyframe_names.index("carry")])]
        for s, pad, nxt in zip(frames, path[:-1], path[1:], strict=True):
            assert np.allclose(s.gripper_pos, [*scene.pad_pos[pad], Z_TRAVEL])
            assert scene.pad_marker[pad] == nxt                          # its marker: the next pad
            assert not s.gripper_open and s.held == scene.subject
            assert np.allclose(s.block_pos[scene.subject], s.gripper_pos)              # at the gripper
            assert np.array_equal(s.block_pos[others], scene.block_pos[others])
            assert np.array_equal(s.pad_marker, scene.pad_marker) and s.target == scene.target
            assert np.isclose(s.gripper_yaw, carry.gripper_yaw)
        assert np.allclose(frames[0].gripper_pos[:2], scene.pad_pos[scene.start])
        assert path[-1] == scene.target and np.allclose(carry.gripper_pos[:2], scene.pad_pos[scene.target])
        assert np.array_equal(scene.block_pos, before.block_pos) and scene.held == -1   # not changed
    with pytest.raises(ValueError, match="relay"):
        imagined_hops(TabletopEnv().reset(0, "pick_place"))


def test_demo_generation_simulates_each_recorded_step_once(monkeypatch):
    """What keeps demo generation cheap, counted instead of timed (a wall-clock bound, < 5 s
    here before, measures the machine and its load; timings belong in benchmarks/): one reset
    per demo and one simulator step per recorded action, no search, retries or look-ahead."""
    calls = {"reset": 0, "step": 0}
    reset, step = TabletopEnv.reset, TabletopEnv.step

    def counted(name, fn):
        def wrapper(self, *args, **kwargs):
            calls[name] += 1
            return fn(self, *args, **kwargs)
        return wrapper

    monkeypatch.setattr(TabletopEnv, "reset", counted("reset", reset))
    monkeypatch.setattr(TabletopEnv, "step", counted("step", step))
    demos = make_demos("sort", 100, seed=3)
    assert calls == {"reset": 100, "step": sum(d.T for d in demos)}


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


def _out_of_view(scene: Scene) -> Scene:
    """``scene`` with its blocks and gripper moved far off the table: nothing hides or shades a pad."""
    clear = scene.copy()
    clear.block_pos[:, 0] += 10.0
    clear.gripper_pos = np.array([10.0, 10.0, 0.3])
    return clear


def test_relay_markers_are_drawn_in_the_colour_of_the_pad_they_name():
    size = 128                                  # fine pixels: many fall inside every marker
    floor = _camera(size).floor_xy.T            # (P, 2) where each pixel's ray meets the table
    for seed in range(3):
        scene = _out_of_view(TabletopEnv().reset(seed, "relay"))
        img = render(scene, size).reshape(-1, 3).astype(float)
        plain = scene.copy()
        plain.pad_marker[:] = -1
        img_plain = render(plain, size).reshape(-1, 3).astype(float)
        for m in range(scene.n_pads):
            named = scene.pad_colour[scene.pad_marker[m]]
            assert named != scene.pad_colour[m]
            d = np.abs(floor - scene.pad_pos[m]).max(1)                   # (P,) from the pad centre
            centre, core = d.argmin(), d < MARKER_SIZE / 2 - 0.01
            ring = (d > MARKER_SIZE / 2 + 0.01) & (d < PAD_SIZE / 2 - 0.01)
            assert d[centre] < MARKER_SIZE / 4 and core.sum() >= 4 and ring.sum() >= 4
            pad_rgb = 255 * (PAD_TINT * PALETTE[scene.pad_colour[m]] + (1 - PAD_TINT) * TABLE_RGB)
            np.testing.assert_allclose(img[core], np.broadcast_to(255 * PALETTE[named], img[core].shape),
                                       atol=1)                              # the named pad's colour
            np.testing.assert_allclose(img[ring], np.broadcast_to(pad_rgb, img[ring].shape), atol=1)
            np.testing.assert_allclose(img_plain[centre], pad_rgb, atol=1)  # no marker: the pad's tint
    other = _out_of_view(TabletopEnv().reset(0, "pick_place"))     # other families: no markers
    img = render(other, size).reshape(-1, 3).astype(float)
    for m in range(other.n_pads):
        centre = np.abs(floor - other.pad_pos[m]).max(1).argmin()
        pad_rgb = 255 * (PAD_TINT * PALETTE[other.pad_colour[m]] + (1 - PAD_TINT) * TABLE_RGB)
        np.testing.assert_allclose(img[centre], pad_rgb, atol=1)


def test_point_cloud_senses_relay_markers_on_their_pads():
    env = TabletopEnv()
    for seed in range(10):
        scene = env.reset(seed, "relay")
        pc = point_cloud(scene, 256, seed=seed)
        marks = pc[pc[:, 2] == np.float32(MARKER_Z)]                      # (K, 6)
        d = np.abs(marks[:, None, :2] - scene.pad_pos[None]).max(-1)      # (K, M)
        pad = d.argmin(1)
        assert (d.min(1) <= MARKER_SIZE / 2 + 1e-6).all()                 # on a marker square
        np.testing.assert_allclose(marks[:, 3:], PALETTE[scene.pad_colour[scene.pad_marker[pad]]])
        # every pad's marker is sensed, with its share of the budget (weight 0.5 beside a pad's 1,
        # a block's 2, the gripper's 2 and the table's 3)
        weights = 1.5 * scene.n_pads + 2 * scene.n_blocks + 2 + 3
        assert (np.bincount(pad, minlength=scene.n_pads) == int(256 * 0.5 / weights)).all()
    for f in FAMILIES:
        if f != "relay":
            assert not (point_cloud(env.reset(3, f), 256, seed=0)[:, 2] == np.float32(MARKER_Z)).any()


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
    env.reset(0, "relay")
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="finite"):
        env.step(act(dx=np.nan))
    with pytest.raises(ValueError, match="finite"):
        env.step(act(dyaw=np.inf))
    with pytest.raises(ValueError, match="family"):
        env.reset(0, "juggle")
    with pytest.raises(ValueError, match="seed"):
        env.reset(-1, "relay")
    with pytest.raises(ValueError, match="max_step"):
        TabletopConfig(max_step=0.0)
    for hops, pads in ((0, 4), (4, 4), (3, 2), (3, 7), (6, 7)):    # need 1 <= hops < pads <= 6
        with pytest.raises(ValueError, match="relay_hops"):
            TabletopConfig(relay_hops=hops, relay_pads=pads)
        with pytest.raises(ValueError, match="max_hops"):
            sample_scene(np.random.default_rng(0), "relay", hops, pads)
    widest = TabletopEnv(TabletopConfig(relay_hops=5, relay_pads=6)).reset(0, "relay")
    assert widest.n_pads == 6 and set(instruction(widest).split()) <= set(WORDS)
    relay = dict(block_pos=[[0.2, 0.2, HALF]], block_colour=[0], pad_pos=[[0.5, 0.5], [0.8, 0.8]],
                 pad_colour=[1, 2], gripper_pos=[0.5, 0.5, 0.2], family="relay", target=0, start=1, hops=1)
    assert Scene(**relay, pad_marker=[1, 0]).copy().pad_marker.tolist() == [1, 0]
    for bad in ([1], [1, 0, 0], [1, 2], [-2, 0]):
        with pytest.raises(ValueError, match="pad_marker"):
            Scene(**relay, pad_marker=bad)
    with pytest.raises(ValueError, match="another pad"):
        Scene(**relay, pad_marker=[0, 0])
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
    for d in make_demos("pick_place", 2, seed=8, noise=0.3) + make_demos("relay", 2, seed=8, noise=0.3):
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
        make_demos("relay", 1, noise=1.5)
