"""The tabletop task object: frozen encoders, training examples, batches, rollouts, evaluation."""

import json
from collections import Counter
from dataclasses import asdict, replace

import numpy as np
import pytest
import torch

from unildr_lab.chain import validate_example
from unildr_lab.interventions import INTERVENTIONS
from unildr_lab.model import UniLaDiR
from unildr_lab.runs import load_run, model_config, train
from unildr_lab.seeds import HELD_OUT_SEED
from unildr_lab.tasks import get_task
from unildr_lab.tasks.tabletop import (
    FAMILIES,
    PALETTE,
    FrozenCloudEncoder,
    FrozenImageEncoder,
    PaletteCloudEncoder,
    Tabletop,
    TabletopConfig,
    TabletopEnv,
    TabletopTaskConfig,
    control_rate,
    instruction,
    make_demos,
    point_cloud,
    render,
    robot_state,
    rollout,
    success,
)
from unildr_lab.tasks.tabletop.config import (
    EVAL_SCENE_BASE,
    PRESET_FAMILY_WEIGHTS,
    PRESET_HOP_WEIGHTS,
    carry_hop_weights,
    eval_scene_seed,
)
from unildr_lab.tasks.tabletop.expert import imagined_hops, pose_targets
from unildr_lab.tasks.tabletop.scene import HALF, MARKER_SIZE, MARKER_Z, PAD_SIZE

FAMILIES_DEFAULT = TabletopTaskConfig().families          # the task's default families
TINY_MODEL = dict(hidden_size=32, num_layers=1, num_heads=2, d_latent=8, n_query=2, ode_steps=2,
                  action_steps=2)
TINY_TASK = dict(demos_per_family=2, max_steps=(6,) * len(FAMILIES_DEFAULT))


@pytest.fixture(scope="module")
def task():
    return Tabletop(**TINY_TASK)


def tiny_model(task, variant):
    torch.manual_seed(0)
    return UniLaDiR(model_config(task, variant, **TINY_MODEL))


def keyframe_step(ex, modality):
    """The teacher step of ``modality`` of the next real keyframe (the last steps of every
    chain, after a relay chain's hop steps)."""
    n = len(TabletopTaskConfig().step_order)
    return next(s for s in ex.steps[-n:] if s.modality == modality)


# ---- config and encoders ----------------------------------------------------------------------


def test_config_round_trips_and_rejects_bad_values(task):
    again = get_task("tabletop", **asdict(task.cfg))
    assert again.cfg == task.cfg and again.feature_dims == task.feature_dims
    listed = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(task.cfg).items()}
    assert Tabletop(**listed).cfg == task.cfg                    # JSON gives lists back
    assert task.cfg.families == ("pick_place", "stack", "relay") and "push" not in FAMILIES
    for bad in (dict(families=("fly",)), dict(families=("push",)), dict(observation="later"),
                dict(demo_seed=10**9), dict(ratios=(0,)), dict(max_steps=(5,)),
                dict(action_scale=(1.0,) * 6), dict(image_size=30), dict(hop_modalities=()),
                dict(hop_modalities=("smell",)), dict(hop_modalities=("state", "state")),
                dict(instruction_words="some")):
        with pytest.raises(ValueError):
            Tabletop(**bad)


def test_the_hop_count_is_a_task_knob():
    # relay_hops / relay_pads reach the simulator, so demos, held-out scenes and the chain's
    # room all follow them; a run's config.json rebuilds the same knob
    task = Tabletop(**{**TINY_TASK, "relay_hops": 1, "families": ("relay",), "max_steps": (6,),
                       "demos_per_family": 4})
    assert task.sim_config.relay_hops == 1 and task.sim_config.relay_pads == 5
    assert {d.scenes[0].hops for d in task.demos} == {1}
    env = TabletopEnv(task.sim_config)
    assert {env.reset(s, "relay").hops for s in task.eval_episodes(12, 0)[0]} == {1}
    hop, order = task.cfg.hop_modalities, task.cfg.step_order
    assert task.model_preset()["max_blocks"] == len(hop) + len(order)      # one hop block
    wide = Tabletop(**{**TINY_TASK, "relay_hops": 5, "relay_pads": 6})
    assert wide.model_preset()["max_blocks"] == 5 * len(hop) + len(order)
    assert get_task("tabletop", **asdict(wide.cfg)).sim_config == wide.sim_config
    for bad in (dict(relay_hops=0), dict(relay_hops=5), dict(relay_pads=7), dict(relay_hops=True)):
        with pytest.raises(ValueError, match="relay_hops"):
            TabletopTaskConfig(**bad)


def test_the_hop_mix_is_a_task_knob():
    # relay_hop_weights sets each hop count's share of the training relays (None: uniform);
    # held-out relays stay uniform whatever the mix
    env = TabletopEnv()
    hops = [env.reset(s, "relay").hops for s in range(600)]
    assert 150 < hops.count(1) < 250 and 150 < hops.count(3) < 250          # about a third each
    only_two = TabletopEnv(TabletopConfig(relay_hop_weights=(0, 1, 0)))
    assert {only_two.reset(s, "relay").hops for s in range(50)} == {2}
    skewed = TabletopEnv(TabletopConfig(relay_hop_weights=(6, 2, 1)))
    drawn = [skewed.reset(s, "relay").hops for s in range(900)]
    assert abs(drawn.count(1) / 900 - 6 / 9) < 0.06 and abs(drawn.count(3) / 900 - 1 / 9) < 0.04
    task = Tabletop(**{**TINY_TASK, "relay_hop_weights": [0, 0, 1], "families": ("relay",),
                       "max_steps": (6,), "demos_per_family": 3})
    assert task.cfg.relay_hop_weights == (0.0, 0.0, 1.0) and task.sim_config.relay_hop_weights == (0, 0, 1)
    assert {d.scenes[0].hops for d in task.demos} == {3}
    assert get_task("tabletop", **asdict(task.cfg)).sim_config == task.sim_config
    assert task.eval_sim_config == replace(task.sim_config, relay_hop_weights=None)
    held = TabletopEnv(task.eval_sim_config)
    assert {held.reset(eval_scene_seed(HELD_OUT_SEED, i), "relay").hops for i in range(60)} == {1, 2, 3}
    assert {e.meta["hops"] for e in task.sample(6, HELD_OUT_SEED)} != {3}    # losses' examples too
    episodes = task.evaluate(tiny_model(task, "direct"), n=9, data_seed=HELD_OUT_SEED, timing=False)
    assert sorted(episodes["n_by_hops"]) != ["3"]                          # rollouts too
    for bad in ((1, 1), (1, -1, 1), (0, 0, 0), (1, float("nan"), 1)):
        with pytest.raises(ValueError, match="relay_hop_weights"):
            TabletopTaskConfig(relay_hop_weights=bad)
    # the preset's mix, 5 : 2 : 2, is carried to other hop counts: the 1-hop relays keep 5/9
    assert TabletopTaskConfig().relay_hop_weights == PRESET_HOP_WEIGHTS == (5, 2, 2)
    assert TabletopTaskConfig(relay_hops=2).relay_hop_weights == pytest.approx((5 / 9, 4 / 9))
    assert TabletopTaskConfig(relay_hops=4, relay_pads=6).relay_hop_weights == pytest.approx(
        (5 / 9, 4 / 27, 4 / 27, 4 / 27))
    assert TabletopTaskConfig(relay_hops=1).relay_hop_weights is None
    assert TabletopTaskConfig(relay_hop_weights=None).relay_hop_weights is None       # uniform
    assert carry_hop_weights((6, 2), 4) == pytest.approx((0.75, 1 / 12, 1 / 12, 1 / 12))
    assert carry_hop_weights((0, 0, 1), 3) == (0, 0, 1) and carry_hop_weights(None, 2) is None
    with pytest.raises(ValueError, match="relay_hop_weights"):            # a mix passed in is not
        TabletopTaskConfig(relay_hops=2, relay_hop_weights=(5.0, 2.0, 2.0))   # carried silently


def test_the_relay_curriculum_adds_one_hop_count_per_stage():
    # relays of 2 and 3 hops are drawn from their curriculum steps on; once every hop count is
    # in, the batches are those of the task without a curriculum, draw for draw
    kw = {**TINY_TASK, "families": ("relay",), "max_steps": (6,), "demos_per_family": 9}
    plain, staged = Tabletop(**kw), Tabletop(**kw, relay_curriculum=(5, 10))
    assert sorted({d.scenes[0].hops for d in plain.demos}) == [1, 2, 3]
    assert [staged.cfg.relay_hops_at(s) for s in (0, 4, 5, 9, 10, 10_000)] == [1, 1, 2, 2, 3, 3]
    assert plain.cfg.relay_hops_at(0) == 3
    for step in range(15):
        hops = {ex.meta["hops"] for ex in staged.batch(step, 16, seed=0)}
        assert max(hops) <= staged.cfg.relay_hops_at(step)
        if step < 5:
            assert hops == {1}
    assert {ex.meta["hops"] for s in range(10, 15) for ex in staged.batch(s, 16, seed=0)} == {1, 2, 3}
    for step in (10, 14):
        a, b = plain.batch(step, 8, seed=3), staged.batch(step, 8, seed=3)
        assert [(e.meta["seed"], e.meta["tau0"], e.meta["ratio"]) for e in a] == \
            [(e.meta["seed"], e.meta["tau0"], e.meta["ratio"]) for e in b]
        assert all(torch.equal(x.output.data, y.output.data) for x, y in zip(a, b, strict=True))
    held = TabletopEnv(staged.eval_sim_config)                   # held-out relays keep every count
    assert {held.reset(s, "relay").hops for s in staged.eval_episodes(30, 0)[0]} == {1, 2, 3}
    assert Tabletop(**kw, relay_curriculum=[4, 4]).cfg.relay_hops_at(4) == 3 == plain.cfg.relay_hops_at(0)
    for bad in ((5,), (5, 10, 15), (10, 5), (-1, 5), (1.5, 2), (True, 2)):
        with pytest.raises(ValueError, match="relay_curriculum"):
            TabletopTaskConfig(relay_curriculum=bad)


def test_demos_per_family_takes_one_count_per_family():
    task = Tabletop(**{**TINY_TASK, "demos_per_family": [1, 2, 3]})
    assert task.cfg.demos_per_family == (1, 2, 3) and task.cfg.demos("relay") == 3
    assert TabletopTaskConfig().demos_per_family == (1000, 1000, 1800)      # the preset's
    assert TabletopTaskConfig(families=("relay", "sort"), max_steps=(9, 9)).demos_per_family == (1800, 1000)
    made = [d.family for d in task.demos]          # failed (perturbed) demos are dropped
    assert made.count("pick_place") <= 1 and made.count("stack") <= 2 and 1 <= made.count("relay") <= 3
    assert {d.seed for d in task.demos if d.family == "relay"} <= {0, 1, 2}
    for bad in ((1, 2), (1, 0, 2), (1, 2, 2.5), (1, True, 2), 0, "3", 2_000_000):
        with pytest.raises(ValueError, match="demos_per_family"):
            Tabletop(**{**TINY_TASK, "demos_per_family": bad})


def test_default_step_limits_leave_room_for_the_expert():
    cfg = TabletopTaskConfig()
    assert len(cfg.max_steps) == len(cfg.families)
    for f, limit in zip(cfg.families, cfg.max_steps, strict=True):
        assert max(d.T for d in make_demos(f, 20, seed=1, noise=cfg.demo_noise)) <= limit, f


def test_frozen_encoders_are_deterministic_and_shaped(task):
    scene = TabletopEnv().reset(1, "sort")
    img, cloud = render(scene, 32), point_cloud(scene, 256, seed=2)
    enc = task.encode(task.observe(scene, 1))
    assert enc.image.shape == ((32 // task.cfg.patch) ** 2, task.cfg.image_width)
    assert enc.cloud.shape == (task.cloud_encoder.n_tokens, task.cloud_encoder.width)   # ungrounded
    assert task.grounded and task.feature_dims["pointcloud"] == task.cloud_encoder.width + 3
    assert enc.state.shape == (1, 8)
    assert torch.equal(FrozenImageEncoder(seed=5)(img), FrozenImageEncoder(seed=5)(img))
    assert not torch.equal(FrozenImageEncoder(seed=5)(img), FrozenImageEncoder(seed=6)(img))
    e = FrozenCloudEncoder()
    perm = np.random.default_rng(0).permutation(len(cloud))
    assert torch.allclose(e(cloud), e(cloud[perm]), atol=1e-5)   # a set encoder
    one_cell = cloud[(cloud[:, 0] < 0.25) & (cloud[:, 1] < 0.25)]
    tokens = e(one_cell)
    assert torch.allclose(tokens[1:], e.pos[1:])                 # empty cells carry only position
    random_task = Tabletop(**TINY_TASK, cloud_encoder="random", cloud_width=40)
    assert random_task.encode(task.observe(scene, 1)).cloud.shape == (random_task.cfg.cloud_grid ** 2, 40)
    with pytest.raises(ValueError, match="image must be"):
        FrozenImageEncoder()(img[:16])
    with pytest.raises(ValueError, match="cloud must be"):
        e(cloud[:, :3])


def test_standardised_features_have_unit_variance_and_stay_fixed(task):
    """The fixed standardisers: fitted once (the same for a rebuilt task), per-feature
    deviations of unit variance across scenes, constant codes kept, state context consistent."""
    again = Tabletop(**TINY_TASK)
    for m, n in task.standardisers.items():
        other = again.standardisers[m]
        assert torch.equal(n.mean, other.mean) and torch.equal(n.scale, other.scale)
    batch = task.batch(0, 64, seed=0)
    tokens = Tabletop(**TINY_TASK, step_cloud="objects").batch(0, 64, seed=0)   # the cloud's every token
    for m, lo in (("state", 0.5), ("pointcloud", 0.3), ("image", 0.5)):   # cloud: constant codes
        v = torch.stack([keyframe_step(ex, m).gt for ex in (tokens if m == "pointcloud" else batch)]
                        ).var(0).mean()
        assert lo < v < 2.5, m
    raw = Tabletop(**TINY_TASK, standardise=False, step_cloud="objects")
    v_raw = torch.stack([keyframe_step(ex, "pointcloud").gt for ex in raw.batch(0, 64, seed=0)]).var(0).mean()
    assert v_raw < 0.2
    scene = TabletopEnv().reset(2, "stack")
    obs = task.observe(scene, 2)
    enc, enc_raw = task.encode(obs), raw.encode(obs)
    pc = task.cloud_encoder
    if pc.objects:     # the one-hot colour, the relations (marker_on, occupied, points), the arrow x, y
        start = 3 * pc.LEVELS + 4
        code, rel = slice(start, start + pc.n_objects), slice(start + pc.n_objects, -2)
        assert enc_raw.cloud[:, rel].shape[1] == pc.n_objects + 2
        assert set(enc_raw.cloud[:, rel].unique().tolist()) <= {0.0, 1.0}      # raw relations: 0/1
        assert task.standardisers["cloud"].scale[rel].ne(1).any()             # varying: standardised
    else:
        code = slice(pc.LEVELS * 12 if pc.per_colour else 12, None)
    assert enc.cloud[:, code].shape[1] == len(PALETTE)                   # objects: one-hot colour
    assert torch.equal(enc.cloud[:, code], enc_raw.cloud[:, code])       # the palette identity codes
    assert torch.equal(task.encode_state(obs.state), enc.state)
    assert torch.equal(raw.encode_state(obs.state), enc_raw.state)


FLAT, MARKER, RAISED = range(PaletteCloudEncoder.LEVELS)          # the palette encoder's levels


def test_palette_encoder_finds_objects_relative_to_the_gripper():
    scene = TabletopEnv().reset(2, "stack")
    cloud = point_cloud(scene, 512, seed=0)
    enc = PaletteCloudEncoder()
    L, C = enc.LEVELS, len(enc.refs)
    tokens = enc(cloud, scene.gripper_pos)                             # (L C, 12 + C + L - 1)
    assert tokens.shape == (enc.n_tokens, enc.width) == (L * C, 12 + C + L - 1)
    for i, c in enumerate(scene.block_colour):                         # raised group of colour c
        tok = tokens[L * int(c) + RAISED]
        assert tok[0] == 1 and np.allclose(tok[2:4].numpy(), scene.block_pos[i, :2], atol=0.01)
        rel = (scene.block_pos[i, :2] - scene.gripper_pos[:2]) * 4
        assert np.allclose(tok[9:11].numpy(), rel, atol=0.05)
    for k in range(C):                                                 # the identity codes
        for level, flags in ((FLAT, [0, 0]), (MARKER, [1, 0]), (RAISED, [0, 1])):
            assert tokens[L * k + level, 12:].tolist() == torch.eye(C)[k].tolist() + flags
    absent = [k for k in range(len(PALETTE)) if k not in scene.block_colour and k not in scene.pad_colour]
    assert absent and all(tokens[L * k:L * k + L, :12].abs().sum() == 0 for k in absent)
    # no markers outside relay: every marker group is empty (a block's low side points included)
    assert tokens[MARKER::L, :12].abs().sum() == 0
    perm = np.random.default_rng(0).permutation(len(cloud))
    assert torch.allclose(tokens, enc(cloud[perm], scene.gripper_pos), atol=1e-5)


def test_per_colour_palette_tokens_hold_the_same_numbers_in_a_third_of_the_tokens():
    scene = TabletopEnv().reset(3, "relay")
    cloud = point_cloud(scene, 512, seed=1)
    full, merged = PaletteCloudEncoder(), PaletteCloudEncoder(per_colour=True)
    L = full.LEVELS
    a, b = full(cloud, scene.gripper_pos), merged(cloud, scene.gripper_pos)   # (LC, 12+C+L-1), (C, 12L+C)
    C = merged.n_tokens
    assert b.shape == (C, merged.width) == (full.n_tokens // L, L * 12 + C)
    for c in range(C):
        for level in range(L):
            assert torch.equal(b[c, 12 * level:12 * level + 12], a[L * c + level, :12])
        assert torch.equal(b[c, L * 12:], torch.eye(C)[c])
    assert TabletopTaskConfig().cloud_encoder == "palette-objects"            # the default
    task = Tabletop(**TINY_TASK, cloud_encoder="palette-colour")
    assert not task.grounded and task.feature_dims["pointcloud"] == merged.width
    assert task.encode(task.observe(scene, 3)).cloud.shape == (C, merged.width)
    grouped = Tabletop(**TINY_TASK, cloud_encoder="palette")
    assert grouped.encode(grouped.observe(scene, 3)).cloud.shape == (full.n_tokens, full.width)


@pytest.mark.parametrize("n_points", [256, 512])
def test_palette_encoder_puts_each_relay_marker_in_the_marker_group_of_its_colour(n_points):
    """A marker's points (and no block's) make the marker-level group of the colour it shows;
    the group's mean is the marker's pad centre up to sampling: uniform over the MARKER_SIZE
    square, each mean coordinate of n points has std MARKER_SIZE / sqrt(12 n)."""
    enc, merged = PaletteCloudEncoder(), PaletteCloudEncoder(per_colour=True)
    L, env = enc.LEVELS, TabletopEnv()
    for seed in range(40):
        scene = env.reset(seed, "relay")
        cloud = point_cloud(scene, n_points, seed=seed)
        tokens, per = enc(cloud, scene.gripper_pos), merged(cloud, scene.gripper_pos)
        on_marker = cloud[:, 2] == np.float32(MARKER_Z)
        shown = [int(scene.pad_colour[scene.pad_marker[m]]) for m in range(scene.n_pads)]
        for m in range(scene.n_pads):
            c = shown[m]
            if shown.count(c) > 1:          # two markers of one colour share its group (tested below)
                continue
            near = np.abs(cloud[:, :2] - scene.pad_pos[m]).max(1) <= MARKER_SIZE / 2 + 1e-6
            pts = cloud[on_marker & near]
            n, tok = len(pts), tokens[L * c + MARKER]
            assert n >= 4 and tok[0] == 1 and tok[1].item() == pytest.approx(n / 32)  # these points only
            np.testing.assert_allclose(tok[2:5].numpy(), pts[:, :3].mean(0), atol=1e-5)
            assert tok[5] == tok[6] == np.float32(MARKER_Z)                            # z min, z max
            err = np.abs(tok[2:4].numpy() - scene.pad_pos[m]).max()
            assert err <= 4.5 * MARKER_SIZE / np.sqrt(12 * n), (seed, m, err)
            np.testing.assert_allclose(tok[9:12].numpy(), 4 * (pts[:, :3].mean(0) - scene.gripper_pos),
                                       atol=1e-5)
            assert torch.equal(per[c, 12 * MARKER:12 * MARKER + 12], tok[:12])
        unshown = [k for k in range(len(enc.refs)) if k not in shown]       # no marker of that colour
        assert all(tokens[L * k + MARKER, 0] == 0 for k in unshown)
        for c in {c for c in shown if shown.count(c) > 1}:                   # all their points, one group
            n = int((on_marker & np.all(np.abs(cloud[:, 3:] - PALETTE[c]) < 1e-6, axis=1)).sum())
            group = tokens[L * c + MARKER]
            assert group[0] == 1 and group[1].item() == pytest.approx(n / 32)


def test_object_tokens_put_each_colours_pad_marker_and_block_where_they_are():
    """``objects=True`` (the task's default): one token per palette colour, ``[present, x, y]``
    of its flat (pad), marker and raised (block) groups, the raised z and rel xyz (the grouped
    encoder's numbers), then the one-hot colour, then the relations (marker_on, occupied: see
    ``test_object_tokens_carry_the_relay_pointer_and_the_occupied_pad``). Each position is a
    mean of the group's n points; the bounds are 5 standard deviations of such a mean per axis.
    A block's points lie on its top and four sides (equal areas), per axis within HALF of its
    centre with variance (1/5 * 1/3 + 2/5 + 2/5 * 1/3) HALF^2 = 3/5 HALF^2 (top; the two faces
    across the axis at +-HALF; the two along it); a pad's and a marker's are uniform over their
    square, variance side^2 / 12."""
    objects, full = PaletteCloudEncoder(objects=True), PaletteCloudEncoder()
    P, L = len(PALETTE), full.LEVELS
    assert (objects.n_tokens, objects.width) == (P, 3 * L + 4 + 2 * P + 4) == (6, 29)
    env, checked = TabletopEnv(), Counter()
    for family in FAMILIES:
        for seed in range(25):
            scene = env.reset(seed, family)
            cloud = point_cloud(scene, 256, seed=seed)
            tok, grp = objects(cloud, scene.gripper_pos), full(cloud, scene.gripper_pos)
            assert tok.shape == (P, objects.width)
            assert torch.equal(tok[:, 3 * L + 4:3 * L + 4 + P], torch.eye(P))         # the colour
            for c in range(P):                                       # the grouped encoder's numbers
                for level in range(L):
                    assert torch.equal(tok[c, 3 * level:3 * level + 3], grp[L * c + level, [0, 2, 3]])
                assert tok[c, 3 * L] == grp[L * c + RAISED, 4]                        # raised mean z
                assert torch.equal(tok[c, 3 * L + 1:3 * L + 4], grp[L * c + RAISED, 9:12])   # its rel xyz

            def where(c, level, centre, var, tok=tok, grp=grp, at=(family, seed)):
                n = round(float(grp[L * c + level, 1]) * 32)                          # mass = n / 32
                t = tok[c, 3 * level:3 * level + 3].numpy()
                assert t[0] == 1 and n >= 4, (*at, c, level)
                err = np.abs(t[1:] - centre).max()
                assert err <= 5 * np.sqrt(var / n), (*at, c, level, err)

            for i, c in enumerate(scene.block_colour.tolist()):     # every block, the subject first of all
                where(c, RAISED, scene.block_pos[i, :2], 3 / 5 * HALF ** 2)
                checked["subject" if i == scene.subject else "block"] += 1
            for m, c in enumerate(scene.pad_colour.tolist()):
                where(c, FLAT, scene.pad_pos[m], PAD_SIZE ** 2 / 12)
                checked["pad"] += 1
                shown = scene.pad_colour[scene.pad_marker[scene.pad_marker >= 0]].tolist()
                if scene.pad_marker[m] >= 0 and shown.count(scene.pad_colour[scene.pad_marker[m]]) == 1:
                    where(int(scene.pad_colour[scene.pad_marker[m]]), MARKER, scene.pad_pos[m],
                          MARKER_SIZE ** 2 / 12)               # relay: the only marker of its colour
                    checked["marker"] += 1
            named = set(scene.pad_colour[scene.pad_marker[scene.pad_marker >= 0]].tolist())
            assert tok[:, 3 * MARKER].tolist() == [float(c in named) for c in range(P)]
            for c in set(range(P)) - set(scene.block_colour.tolist()) - set(scene.pad_colour.tolist()):
                assert tok[c, :3 * L + 4].abs().sum() == 0                        # absent: all zero
    assert checked["subject"] == 3 * 25 and min(checked.values()) >= 50, checked


def test_object_tokens_carry_the_relay_pointer_and_the_occupied_pad(task):
    """The object tokens' relations, raw: ``marker_on`` (P columns after the one-hot colour)
    puts colour c's pad -> the colour of the pad its marker names (the relay pointer; all zero
    outside relay); ``occupied`` is 1 exactly at the hop's pad colour in every imagined hop
    keyframe (the subject block is over it; the other blocks rest off the pads at reset); and
    the last three columns say that c's pad carries a marker and where the pad it names lies
    (that pad's own x, y, whose accuracy the test above bounds)."""
    P, L = len(PALETTE), PaletteCloudEncoder.LEVELS
    on, occ = slice(3 * L + 4 + P, 3 * L + 4 + 2 * P), 3 * L + 4 + 2 * P
    points, at_xy = occ + 1, slice(occ + 2, occ + 4)
    assert task.cloud_encoder.width == occ + 4
    env, n_hops = TabletopEnv(task.sim_config), 0
    for seed in range(50):
        scene = env.reset(seed, "relay")
        tok = task._encode_raw(task.observe(scene, seed)).cloud
        want = torch.zeros(P, P)
        for m, c in enumerate(scene.pad_colour.tolist()):
            if scene.pad_marker[m] >= 0:
                want[c, int(scene.pad_colour[scene.pad_marker[m]])] = 1
        assert want.sum() > 0 and torch.equal(tok[:, on], want), seed
        for m, c in enumerate(scene.pad_colour.tolist()):     # the arrow: the named pad's own x, y
            assert tok[c, points] == float(scene.pad_marker[m] >= 0), seed
            if scene.pad_marker[m] >= 0:
                named = int(scene.pad_colour[scene.pad_marker[m]])
                assert torch.equal(tok[c, at_xy], tok[named, 1:3]), (seed, c)
        pads = sorted(int(c) for c in scene.pad_colour)
        hops = imagined_hops(scene)
        assert len(hops) == scene.hops
        for s in hops:
            at = np.abs(s.pad_pos - s.gripper_pos[:2]).max(1) < 1e-6               # the hop's pad
            assert at.sum() == 1, seed
            hop_colour = int(s.pad_colour[at.argmax()])
            h = task._encode_raw(task.observe(s, seed)).cloud
            assert h[pads, occ].tolist() == [float(c == hop_colour) for c in pads], seed
            assert torch.equal(h[:, on], want)                       # the markers stay where they are
            n_hops += 1
    assert n_hops >= 50
    for family in set(FAMILIES) - {"relay"}:
        for seed in range(10):
            tok = task._encode_raw(task.observe(env.reset(seed, family), seed)).cloud
            assert tok[:, on].abs().sum() == 0 and tok[:, points:].abs().sum() == 0, (family, seed)


def test_action_normalisation_round_trips(task):
    """Actions are target poses (x, y, z, roll, pitch, yaw, grip): the table is centred, the grip
    {0, 1} goes to {-1, 1}."""
    a = torch.tensor([[0.0, 1.0, 0.22, 0.0, 0.0, -0.3, 1.0], [1.0, 0.0, 0.04, 0.0, 0.0, 0.1, 0.0]])
    n = task.normalise(a)
    assert torch.allclose(n[0, :2], -n[1, :2]) and n[0, 6] == 1 and n[1, 6] == -1
    assert torch.allclose(task.unnormalise(n), a)


def test_pose_targets_execute_the_expert_actions(task):
    """Each step's target is its keyframe's pose; turned into a delta action from the current
    state (``to_sim_actions``, the policy's last stage) it is the expert's label."""
    for demo in (task.demos[0], make_demos("relay", 1, seed=0)[0]):
        targets = pose_targets(demo)                                            # (T, 7)
        assert targets.shape == (demo.T, 7)
        for j, k in enumerate(demo.keyframes.tolist()):
            start = 0 if j == 0 else int(demo.keyframes[j - 1])
            g = demo.scenes[k]
            pose = [*g.gripper_pos, 0.0, 0.0, g.gripper_yaw, float(g.gripper_open)]
            np.testing.assert_allclose(targets[start:k], np.tile(pose, (k - start, 1)), atol=1e-6)
        states = np.stack([robot_state(s) for s in demo.scenes[:-1]])
        np.testing.assert_allclose(task.to_sim_actions(targets, states), demo.actions, atol=1e-5)


def test_to_sim_actions_change_the_grip_in_place(task):
    """A pose whose grip differs from the gripper's (state[5], open) gives a step that only
    closes or opens it; with the grip unchanged it moves, the expert's straight line."""
    far = np.array([[0.8, 0.2, 0.1, 0.0, 0.0, 0.4, g] for g in (1.0, 0.0, 1.0, 0.0, 0.7, 0.3)])
    states = np.zeros((6, 8))
    states[:, :3], states[:, 4] = (0.2, 0.6, 0.2), 1.0                          # yaw 0
    states[:, 5] = [1, 1, 0, 0, 1, 0]                                            # open, open, closed, ...
    out = task.to_sim_actions(far, states)
    assert out.shape == (6, 7) and out[:, 6].tolist() == [1, 0, 1, 0, 1, 0]     # open iff grip > 0.5
    moved = [0, 3, 4, 5]                                                         # grip as it is
    assert not out[[1, 2], :6].any()                                             # a grip change: in place
    step = TabletopEnv().config.max_step
    for b in moved:
        d = far[b, :3] - states[b, :3]
        n = np.ceil(np.abs(d).max() / (step * 0.999))                            # the fewest steps
        np.testing.assert_allclose(out[b, :3], d / n, rtol=1e-12)
        assert out[b, 5] == pytest.approx(0.4 / n) and np.abs(out[b, :3]).max() <= step
    env = TabletopEnv()                                          # in the simulator: it stays put
    scene = env.reset(0, "pick_place")
    before = scene.gripper_pos.copy()
    after = env.step(task.to_sim_actions(far[1:2], robot_state(scene)[None])[0])
    assert not after.gripper_open and np.allclose(after.gripper_pos, before)


@pytest.mark.parametrize("family", FAMILIES_DEFAULT)
def test_expert_keyframe_poses_replay_a_noiseless_demo_to_success(task, family):
    """Closed loop: at every step the expert's keyframe pose (``pose_targets``) through
    ``to_sim_actions`` from the simulator's current state is the demo's own action, and the
    replay ends where the demo did, successful."""
    for demo in make_demos(family, 4, 5, task.sim_config):
        assert demo.success
        targets, env = pose_targets(demo), TabletopEnv(task.sim_config)
        scene = env.reset(demo.seed, family)
        for t in range(demo.T):
            a = task.to_sim_actions(targets[t:t + 1], robot_state(scene)[None])[0]
            np.testing.assert_allclose(a, demo.actions[t], atol=1e-5, err_msg=f"{family} step {t}")
            scene = env.step(a)
            if t + 1 in demo.keyframes:                               # each segment ends on its keyframe
                np.testing.assert_allclose(scene.gripper_pos, targets[t, :3], atol=1e-5)
        assert success(scene) and scene.t == demo.T
        np.testing.assert_allclose(scene.block_pos, demo.scenes[-1].block_pos, atol=1e-5)


# ---- examples and batches ---------------------------------------------------------------------


def test_examples_are_well_formed(task):
    H, order, hop = task.cfg.action_horizon, list(task.cfg.step_order), list(task.cfg.hop_modalities)
    assert order == ["state", "pointcloud", "image"] and hop == ["state"]               # the defaults
    max_blocks = model_config(task, "unildr").max_blocks
    assert max_blocks == task.sim_config.relay_hops * len(hop) + len(order)             # the longest chain
    families = set()
    for ex in task.batch(0, 48, seed=0):
        validate_example(ex, task.feature_dims, len(task.vocab), max_steps=max_blocks, action_dim=7)
        assert [p.modality for p in ex.inputs] == ["text", "image", "pointcloud", "state"]
        m = ex.meta
        thinking = m["family"] == "relay" and m["keyframe_name"] != "retreat"   # not yet released
        assert [s.modality for s in ex.steps] == hop * (m["hops"] if thinking else 0) + order
        assert (m["hops"] >= 1) == (m["family"] == "relay")
        assert ex.output.data.shape == (H, 7) and [p.modality for p in ex.output_context] == ["state"]
        assert m["ratio"] in task.cfg.ratios and 0 <= m["tau"] - m["tau0"] < m["ratio"]
        assert m["keyframe"] > m["tau0"] and m["family"] in task.cfg.families
        families.add(m["family"])
    assert families == set(task.cfg.families)


def role_flags(scene) -> torch.Tensor:
    """(P, 3): the flags ``Tabletop.ground`` should give, read off the scene: column 0 at the
    subject block's colour, 1 at the goal's (pick_place: the pad, stack: the block), 2 at the
    relay start pad's."""
    flags = torch.zeros(len(PALETTE), 3)
    if scene.family != "sort":
        flags[int(scene.block_colour[scene.subject]), 0] = 1
    if scene.family in ("pick_place", "stack"):
        goal = scene.block_colour if scene.family == "stack" else scene.pad_colour
        flags[int(goal[scene.target]), 1] = 1
    if scene.family == "relay":
        flags[int(scene.pad_colour[scene.start]), 2] = 1
    return flags


def test_ground_flags_the_tokens_the_instruction_names(task):
    assert task.grounded and task.cfg.cloud_encoder == "palette-objects"
    P = len(PALETTE)
    assert task.feature_dims["pointcloud"] == task.cloud_encoder.width + 3 == 3 * 3 + 4 + 2 * P + 4 + 3
    env, n_flags = TabletopEnv(task.sim_config), Counter()
    for family in FAMILIES:
        for seed in range(12):
            scene = env.reset(seed, family)
            text, enc = instruction(scene), task.encode(task.observe(scene, seed))
            grounded = task.ground(enc.cloud, text)
            assert grounded.shape == (len(PALETTE), task.feature_dims["pointcloud"])
            assert torch.equal(grounded[:, :-3], enc.cloud)                # the tokens, then the flags
            assert torch.equal(grounded[:, -3:], role_flags(scene)), (family, seed, text)
            n_flags[family] = max(n_flags[family], int(grounded[:, -3:].sum()))
            x = task.inputs(enc, text)                                      # x's cloud piece is grounded
            assert [p.modality for p in x] == ["text", "image", "pointcloud", "state"]
            assert torch.equal(x[2].data, grounded) and torch.equal(x[1].data, enc.image)
    assert n_flags == {"pick_place": 2, "stack": 2, "relay": 2, "sort": 0}
    with pytest.raises(ValueError, match="not a tabletop instruction"):
        task.ground(enc.cloud, "fly to the moon")


def test_x_reads_the_instructions_content_words_unless_told_all(task):
    whole = Tabletop(**{**TINY_TASK, "instruction_words": "all"})
    text = "put the red block on the pad two hops from the blue pad"
    for t, words in ((task, "put red two blue"), (whole, text)):
        assert torch.equal(t.instruction_ids(text), t.vocab.encode(words))
    assert len(task.instruction_ids(text)) == 4 and len(whole.instruction_ids(text)) == 13
    for ex in task.batch(0, 6, 0):                                  # a training x reads them too
        assert ex.inputs[0].data.shape[0] == (4 if ex.meta["family"] == "relay" else 3)


def test_pointcloud_teacher_steps_carry_the_instructions_flags(task):
    """Every point-cloud step (hop and keyframe) is the encoded frame grounded with the demo's
    instruction: the flags of x's cloud, after the frame's own tokens; widths are feature_dims'."""
    both = Tabletop(**TINY_TASK, hop_modalities=("state", "pointcloud"), step_cloud="objects")
    demos = make_demos("relay", 2, seed=0) + make_demos("pick_place", 1, seed=0)
    for demo in demos:
        flags = role_flags(demo.scenes[0])
        release = int(demo.keyframes[demo.keyframe_names.index("release")])
        for tau0 in (0, release - 1, release, demo.T - 1):
            ex = both.example_from_demo(demo, tau0, 1, 0)
            assert torch.equal(ex.inputs[2].data[:, -3:], flags)
            thinking = demo.family == "relay" and tau0 < release
            frames = both.hop_frames(demo) if thinking else []
            k = ex.meta["keyframe"]
            frames = frames + [both.encode(both.observe(demo.scenes[k], demo.seed))]
            clouds = [s.features for s in ex.steps if s.modality == "pointcloud"]
            assert len(clouds) == len(frames) == (demo.scenes[0].hops + 1 if thinking else 1)
            for c, f in zip(clouds, frames, strict=True):
                assert torch.equal(c[:, :-3], f.cloud) and torch.equal(c[:, -3:], flags)
            for piece in [*ex.inputs, *ex.output_context]:
                if piece.modality != "text":
                    assert piece.data.shape[1] == both.feature_dims[piece.modality]
            assert all(s.features.shape[1] == both.feature_dims[s.modality] for s in ex.steps)
    task = Tabletop(**TINY_TASK, step_cloud="objects")
    for ex in task.batch(0, 24, seed=3):                            # the memoised training path too
        demo = next(d for d in task.demos if d.seed == ex.meta["seed"] and d.family == ex.meta["family"])
        flags = role_flags(demo.scenes[0])
        clouds = [ex.inputs[2].data] + [s.features for s in ex.steps if s.modality == "pointcloud"]
        assert all(c.shape[1] == task.feature_dims["pointcloud"] and torch.equal(c[:, -3:], flags)
                   for c in clouds)


def test_pooled_cloud_steps_are_the_mean_of_the_grounded_tokens(task):
    """``step_cloud="pooled"`` (default): every point-cloud teacher step (keyframe and hop) is one
    token, the mean of the grounded tokens the ``"objects"`` setting keeps; x's cloud keeps every
    token; the other steps and x are the same either way, in fresh examples and training batches."""
    assert task.cfg.step_cloud == "pooled"
    hm = ("state", "pointcloud")
    pooled, objects = (Tabletop(**TINY_TASK, hop_modalities=hm, step_cloud=c) for c in ("pooled", "objects"))
    demos = make_demos("relay", 2, seed=0) + make_demos("stack", 1, seed=0)
    pairs = [(pooled.example_from_demo(d, 0, 1, 0), objects.example_from_demo(d, 0, 1, 0)) for d in demos]
    pairs += list(zip(pooled.batch(2, 16, seed=1), objects.batch(2, 16, seed=1), strict=True))
    for p, o in pairs:
        assert [s.modality for s in p.steps] == [s.modality for s in o.steps]
        assert all(torch.equal(a.data, b.data) for a, b in zip(p.inputs, o.inputs, strict=True))
        assert p.inputs[2].data.shape[0] == pooled.cloud_encoder.n_tokens
        for a, b in zip(p.steps, o.steps, strict=True):
            if a.modality == "pointcloud":
                assert a.features.shape == (1, pooled.feature_dims["pointcloud"])
                assert torch.equal(a.features, b.features.mean(0, keepdim=True))
            else:
                assert torch.equal(a.features, b.features)
    with pytest.raises(ValueError, match="step_cloud must be one of"):
        Tabletop(**TINY_TASK, step_cloud="mean")


def test_an_ungrounded_cloud_encoder_leaves_the_tokens_as_they_are():
    colour = Tabletop(**TINY_TASK, cloud_encoder="palette-colour", step_cloud="objects")
    assert not colour.grounded and colour.feature_dims["pointcloud"] == colour.cloud_encoder.width
    assert not Tabletop(**TINY_TASK, cloud_encoder="random", standardise=False).grounded
    demo = make_demos("relay", 1, seed=0)[0]
    enc = colour.encode(colour.observe(demo.scenes[0], demo.seed))
    assert colour.ground(enc.cloud, demo.instruction) is enc.cloud
    assert torch.equal(colour.inputs(enc, demo.instruction)[2].data, enc.cloud)
    ex = colour.example_from_demo(demo, 0, 1, 0)
    key = colour.encode(colour.observe(demo.scenes[ex.meta["keyframe"]], demo.seed))
    assert torch.equal(keyframe_step(ex, "pointcloud").features, key.cloud)
    assert ex.inputs[2].data.shape == (colour.cloud_encoder.n_tokens, colour.feature_dims["pointcloud"])


def test_local_hop_view_holds_the_hops_pad_its_marker_and_the_carried_block_only(task):
    """``hop_view="local"`` (default): a hop keyframe's cloud is the gripper's close-up, so its
    object tokens show exactly the hop's pad (flagged occupied), the marker on it (its pointer
    names the next pad) and the carried block; ``hop_view="table"`` keeps the whole table."""
    P, L = len(PALETTE), PaletteCloudEncoder.LEVELS
    on, occ = slice(3 * L + 4 + P, 3 * L + 4 + 2 * P), 3 * L + 4 + 2 * P
    pad_p, mark_p, block_p = 0, 3, 6                                   # the levels' present flags
    assert task.cfg.hop_view == "local"
    table = Tabletop(**TINY_TASK, hop_view="table")
    env, n = TabletopEnv(task.sim_config), 0
    for seed in range(30):
        scene = env.reset(seed, "relay")
        for s in imagined_hops(scene):
            here = int(np.abs(s.pad_pos - s.gripper_pos[:2]).max(1).argmin())
            c, nxt = int(s.pad_colour[here]), int(s.pad_colour[s.pad_marker[here]])
            tok = task._encode_raw(task.observe_hop(s, seed)).cloud
            assert tok[:, pad_p].nonzero().flatten().tolist() == [c], seed
            assert tok[:, mark_p].nonzero().flatten().tolist() == [nxt], seed
            assert tok[:, block_p].nonzero().flatten().tolist() == [int(s.block_colour[s.subject])]
            assert tok[:, on].nonzero().tolist() == [[c, nxt]] and tok[:, occ].tolist() == \
                [float(k == c) for k in range(P)], seed
            whole = table._encode_raw(table.observe_hop(s, seed)).cloud
            assert torch.equal(whole, table._encode_raw(table.observe(s, seed)).cloud)
            assert whole[:, pad_p].sum() == scene.n_pads
            n += 1
    assert n >= 30
    with pytest.raises(ValueError, match="hop_view"):
        TabletopTaskConfig(hop_view="wrist")


def test_relay_examples_think_through_every_hop_until_the_release(task):
    """Before the release, a relay chain starts with one step per hop (the imagined keyframe
    with the block over that hop's pad, ``hop_modalities``), then the next real keyframe's
    steps; from the release on, and in every other family, only the keyframe's."""
    order, hop = list(task.cfg.step_order), list(task.cfg.hop_modalities)
    both = Tabletop(**TINY_TASK, hop_modalities=("state", "pointcloud"), step_cloud="objects")
    demos = make_demos("relay", 3, seed=0)
    assert sorted(d.scenes[0].hops for d in demos) == list(range(1, task.sim_config.relay_hops + 1))
    for demo in demos:
        h, first = demo.scenes[0].hops, demo.scenes[0]
        frames = task.hop_frames(demo)
        assert len(frames) == h
        for f, s in zip(frames, imagined_hops(first), strict=True):
            assert torch.equal(f.state, task.encode(task.observe(s, demo.seed)).state)
        names = demo.keyframe_names
        release, carry = (int(demo.keyframes[names.index(n)]) for n in ("release", "carry"))
        start = task.encode(task.observe(imagined_hops(first)[0], demo.seed)).state
        assert torch.equal(frames[0].state, start) and carry > 0         # the first reads the start pad
        for tau0 in range(demo.T):
            ex = task.example_from_demo(demo, tau0, 1, 0, hops=frames)
            assert ex.meta["hops"] == h
            if tau0 < release:
                assert [s.modality for s in ex.steps] == hop * h + order
                assert len(ex.steps) == h * len(hop) + 3
                want = [{"state": f.state, "pointcloud": task.ground(f.cloud, demo.instruction),
                         "image": f.image}[m] for f in frames for m in hop]   # hop after hop, grounded
                assert all(torch.equal(s.features, w) for s, w in zip(ex.steps, want, strict=False))
            else:
                assert [s.modality for s in ex.steps] == order and len(ex.steps) == 3
        ex = both.example_from_demo(demo, 0, 1, 0)            # two modalities per hop, in that order
        assert [s.modality for s in ex.steps] == ["state", "pointcloud"] * h + order
        last_hop = both.ground(both.hop_frames(demo)[-1].cloud, demo.instruction)
        assert torch.equal(ex.steps[2 * h - 1].features, last_hop)
        if h == task.sim_config.relay_hops:                   # the longest chain fills max_blocks
            assert len(task.example_from_demo(demo, 0, 1, 0).steps) == task.model_preset()["max_blocks"]
    other = make_demos("stack", 1, seed=0)[0]
    assert task.hop_frames(other) == []
    ex = task.example_from_demo(other, 0, 1, 0)
    assert [s.modality for s in ex.steps] == order and ex.meta["hops"] == 0
    # training batches (the memoised hop frames) give the same chains as fresh examples
    relay = [ex for ex in task.batch(1, 32, seed=0) if ex.meta["family"] == "relay"]
    assert relay
    for ex in relay:
        m = ex.meta
        demo = next(d for d in task.demos if d.seed == m["seed"] and d.family == "relay")
        fresh = task.example_from_demo(demo, m["tau0"], m["ratio"], m["tau"] - m["tau0"])
        assert [s.modality for s in ex.steps] == [s.modality for s in fresh.steps]
        assert all(torch.equal(a.features, b.features) for a, b in zip(ex.steps, fresh.steps, strict=True))


def test_example_targets_are_the_next_keyframe_and_padding_stands_still(task):
    demo = task.demos[0]
    k0 = int(demo.keyframes[0])
    ex = task.example_from_demo(demo, 0, 4, 3)
    key = task.encode(task.observe(demo.scenes[k0], demo.seed))
    assert demo.family != "relay" and len(ex.steps) == len(task.cfg.step_order)
    assert torch.equal(keyframe_step(ex, "image").features, key.image)
    assert torch.equal(keyframe_step(ex, "state").features, key.state)
    now = task.encode(task.observe(demo.scenes[3], demo.seed))
    first = task.encode(task.observe(demo.scenes[0], demo.seed))
    assert torch.equal(ex.inputs[1].data, first.image)                  # x at tau0
    assert torch.equal(ex.output_context[0].data, now.state)             # the state at tau
    targets = torch.from_numpy(pose_targets(demo))
    assert torch.allclose(task.unnormalise(ex.output.data), targets[3:7], atol=1e-6)
    last = task.example_from_demo(demo, demo.T - 1, 1, 0)
    tail = task.unnormalise(last.output.data)                             # past the end: the last pose
    assert torch.allclose(tail, targets[-1:].expand(task.cfg.action_horizon, 7), atol=1e-6)
    direct = Tabletop(**TINY_TASK, observation="decision").example_from_demo(demo, 0, 4, 3)
    assert torch.equal(direct.inputs[1].data, now.image)                # x at tau for `direct`


def test_for_config_picks_the_observation_time_of_the_policy(task):
    assert task.for_config(model_config(task, "unildr")) is task
    direct = task.for_config(model_config(task, "direct"))
    assert direct.cfg.observation == "decision" and direct.cfg.demos_per_family == task.cfg.demos_per_family


def test_tasks_with_the_same_data_share_demos_and_encoded_frames(task):
    """The per-process memo: for_config's copy (x at the decision time) renders and encodes no
    frame twice; other data (a different demo seed) gets its own demos."""
    direct = task.for_config(model_config(task, "direct"))
    assert direct.demos is task.demos
    task.batch(0, 4, seed=0)
    assert direct.data is task.data and len(task.data.memo) > 0
    ex = direct.batch(0, 4, seed=0)[0]
    d, t = next((i, ex.meta["tau"]) for i, dm in enumerate(task.demos)
                if dm.seed == ex.meta["seed"] and dm.family == ex.meta["family"])  # seeds repeat per family
    x_cloud = task.ground(task._demo_encoded(d, t).cloud, task.demos[d].instruction)
    assert torch.equal(ex.inputs[2].data, x_cloud)                          # decision time x
    other = Tabletop(**{**TINY_TASK, "demo_seed": 3})
    assert other.demos is not task.demos and other.demos[0].seed != task.demos[0].seed


def test_batches_are_pure_functions_of_seed_and_step(task):
    a, b = task.batch(5, 6, seed=1), Tabletop(**TINY_TASK).batch(5, 6, seed=1)
    assert [x.meta for x in a] == [x.meta for x in b]
    assert all(torch.equal(x.output.data, y.output.data) and torch.equal(x.inputs[2].data, y.inputs[2].data)
               for x, y in zip(a, b, strict=True))
    assert [x.meta for x in task.batch(6, 6, seed=1)] != [x.meta for x in a]
    assert [x.meta for x in task.batch(5, 6, seed=2)] != [x.meta for x in a]


def test_batches_draw_families_by_their_weights(task):
    """``family_weights`` (default: relay 8, stack 2, the others 1) sets each family's share of a
    training batch; a zero weight leaves the family out."""
    assert task.cfg.family_weights == tuple(PRESET_FAMILY_WEIGHTS.get(f, 1.0) for f in task.cfg.families)
    assert TabletopTaskConfig().family_weights == (1.0, 2.0, 8.0)
    assert TabletopTaskConfig(families=("sort", "relay"), max_steps=(9, 9)).family_weights == (1.0, 8.0)
    counts = Counter(ex.meta["family"] for s in range(40) for ex in task.batch(s, 64, seed=0))
    n, w = sum(counts.values()), np.array(task.cfg.family_weights) / sum(task.cfg.family_weights)
    for f, share in zip(task.cfg.families, w, strict=True):     # 2560 draws: 4 sigma is under 0.04
        assert abs(counts[f] / n - share) < 4 * np.sqrt(share * (1 - share) / n), (f, counts)
    only = Tabletop(**{**TINY_TASK, "family_weights": [0.0, 0.0, 1.0]})
    assert {ex.meta["family"] for ex in only.batch(0, 32, seed=0)} == {"relay"}
    with pytest.raises(ValueError, match="family_weights"):
        TabletopTaskConfig(family_weights=(1.0, 1.0))


def test_held_out_scenes_never_meet_training_scenes(task):
    train_seeds = {d.seed for d in task.demos}
    seeds, fams = task.eval_episodes(8, data_seed=3)
    assert min(seeds) >= EVAL_SCENE_BASE and not train_seeds & set(seeds)
    families = list(task.cfg.families)
    assert fams == (families * 3)[:8] and seeds[0] == eval_scene_seed(3, 0)
    a, b = task.sample(4, seed=7), task.sample(4, seed=7)
    assert [x.meta for x in a] == [x.meta for x in b] and all(x.meta["seed"] >= EVAL_SCENE_BASE for x in a)


# ---- training, rollouts, evaluation -----------------------------------------------------------


@pytest.mark.parametrize("variant", ["unildr", "direct"])
def test_tiny_model_trains_and_reloads(task, variant, tmp_path, monkeypatch):
    monkeypatch.setattr(task, "model_preset", lambda: {**Tabletop.model_preset(task), **TINY_MODEL})
    model = train("tabletop", variant, 0, tmp_path, steps=3, task=task, progress=False, batch_size=4)
    again, task2, cfg = load_run(tmp_path)
    assert cfg["task"] == "tabletop" and task2.cfg == task.for_config(model.cfg).cfg   # direct: decision time
    assert again.cfg == model.cfg and again.cfg.reasoning == (variant == "unildr")
    if variant == "unildr":             # a run saved before instruction_words read whole sentences
        saved = json.loads((tmp_path / "config.json").read_text())
        assert saved["task_config"].pop("instruction_words") == "content"
        (tmp_path / "config.json").write_text(json.dumps(saved))
        assert load_run(tmp_path)[1].cfg.instruction_words == "all"


@pytest.mark.parametrize("variant", ["unildr", "direct"])
@pytest.mark.parametrize("intervention", INTERVENTIONS)
def test_rollouts_run_for_every_variant_and_intervention(task, variant, intervention):
    model = tiny_model(task, variant)
    seeds, fams = task.eval_episodes(4, data_seed=0)
    kw = dict(intervention=intervention, max_steps=5, record=True)
    r = rollout(model, task, seeds, fams, generator=torch.Generator().manual_seed(0), **kw)
    assert len(r.episodes) == 4 and r.success.shape == (4,) and set(r.by_family) == set(task.cfg.families)
    for e in r.episodes:
        assert e.steps == len(e.actions) == len(e.scenes) - 1 <= 5 and e.actions.shape[1] == 7
        assert e.hops == e.scenes[0].hops and (e.hops >= 1) == (e.family == "relay")
        expected_updates = -(-e.steps // 4) if variant == "unildr" else e.steps
        assert len(e.n_blocks) == expected_updates
    again = rollout(model, task, seeds, fams, generator=torch.Generator().manual_seed(0), **kw)
    assert all(np.array_equal(x.actions, y.actions) for x, y in zip(r.episodes, again.episodes, strict=True))


def test_forced_chain_is_changed_by_interventions(task, monkeypatch):
    """With a chain present (forced here, the tiny model is untrained), zeroing changes the
    decided target poses, and so the actions. (The first simulator action alone may not show
    it: an untrained grip below 0.5 closes the open gripper, in place, in both rollouts.)"""
    model = tiny_model(task, "unildr")
    torch.nn.init.constant_(model.heads.stop.bias, 0.0)
    with torch.no_grad():
        model.heads.stop.bias[1] = 10.0                         # always ask for another block
    poses = []
    to_sim = task.to_sim_actions
    monkeypatch.setattr(task, "to_sim_actions", lambda p, s: poses.append(p.copy()) or to_sim(p, s))
    seeds, fams = task.eval_episodes(2, data_seed=0)
    acts, decided = {}, {}
    for kind in ("intact", "zeroed"):
        poses.clear()
        r = rollout(model, task, seeds, fams, intervention=kind, max_steps=3, record=True,
                    generator=torch.Generator().manual_seed(0))
        assert all(k == model.cfg.max_blocks for e in r.episodes for k in e.n_blocks)
        acts[kind] = np.stack([e.actions for e in r.episodes])            # (B, 3, 7)
        decided[kind] = np.stack(poses)                                    # (3, B, 7)
        assert decided[kind].shape == (3, 2, 7)
    assert not np.allclose(decided["intact"][0], decided["zeroed"][0])     # the first decision
    assert not np.allclose(acts["intact"], acts["zeroed"])


def test_evaluate_returns_the_documented_keys(task):
    model = tiny_model(task, "unildr")
    n = 3 * len(task.cfg.families)                               # three relay rollouts
    res = task.evaluate(model, n=n, data_seed=1, timed_decisions=8)
    for key in ("success", "by_task", "n_by_task", "by_hops", "n_by_hops", "n_rollouts",
                "decisions_per_second", "mean_steps", "intervention", "data_seed", "correct",
                "mean_blocks"):
        assert key in res
    assert json.loads(json.dumps(res)) == res                    # JSON as it is (string keys)
    assert res["n_rollouts"] == n and len(res["correct"]) == n
    assert set(res["by_task"]) == set(task.cfg.families)
    assert res["decisions_per_second"] > 0 and 0.0 <= res["success"] <= 1.0
    # relay success by hop count: the held-out relay scenes' hop counts, their rollouts' results
    seeds, fams = task.eval_episodes(n, data_seed=1)
    env = TabletopEnv(task.eval_sim_config)
    relay = [(str(env.reset(s, f).hops), c) for s, f, c in zip(seeds, fams, res["correct"], strict=True)
             if f == "relay"]
    assert res["n_by_hops"] == dict(Counter(h for h, _ in relay))
    assert sorted(res["by_hops"]) == sorted(res["n_by_hops"])
    assert sum(res["n_by_hops"].values()) == res["n_by_task"]["relay"] == fams.count("relay") == 3
    for h, rate in res["by_hops"].items():
        assert rate == pytest.approx(np.mean([c for k, c in relay if k == h]))
    rate = control_rate(model, task, seed=0, warmup=4, decisions=8)
    assert rate.decisions == 8 and 2 <= rate.updates < 8 and rate.seconds > 0
    direct = control_rate(tiny_model(task, "direct"), task, seed=0, warmup=4, decisions=8)
    assert direct.updates == 8                                   # re-encodes at every decision
