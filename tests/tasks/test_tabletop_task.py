"""The tabletop task object: frozen encoders, training examples, batches, rollouts, evaluation."""

from dataclasses import asdict

import numpy as np
import pytest
import torch

from unildr_lab.chain import validate_example
from unildr_lab.interventions import INTERVENTIONS
from unildr_lab.model import UniLaDiR
from unildr_lab.runs import load_run, model_config, train
from unildr_lab.tasks import get_task
from unildr_lab.tasks.tabletop import (
    FAMILIES,
    FrozenCloudEncoder,
    FrozenImageEncoder,
    PaletteCloudEncoder,
    Tabletop,
    TabletopEnv,
    control_rate,
    point_cloud,
    render,
    rollout,
)
from unildr_lab.tasks.tabletop.task import EVAL_SCENE_BASE, eval_scene_seed

TINY_MODEL = dict(hidden_size=32, num_layers=1, num_heads=2, d_latent=8, n_query=2, ode_steps=2,
                  action_steps=2)
TINY_TASK = dict(demos_per_family=2, max_steps=(6, 6, 6, 6))


@pytest.fixture(scope="module")
def task():
    return Tabletop(**TINY_TASK)


def tiny_model(task, variant):
    torch.manual_seed(0)
    return UniLaDiR(model_config(task, variant, **TINY_MODEL))


# ---- config and encoders ----------------------------------------------------------------------


def test_config_round_trips_and_rejects_bad_values(task):
    again = get_task("tabletop", **asdict(task.cfg))
    assert again.cfg == task.cfg and again.feature_dims == task.feature_dims
    listed = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(task.cfg).items()}
    assert Tabletop(**listed).cfg == task.cfg                    # JSON gives lists back
    for bad in (dict(families=("fly",)), dict(observation="later"), dict(demo_seed=10**9),
                dict(ratios=(0,)), dict(max_steps=(5,)), dict(action_scale=(1.0,) * 6),
                dict(image_size=30)):
        with pytest.raises(ValueError):
            Tabletop(**bad)


def test_frozen_encoders_are_deterministic_and_shaped(task):
    scene = TabletopEnv().reset(1, "sort")
    img, cloud = render(scene, 32), point_cloud(scene, 256, seed=2)
    enc = task.encode(task.observe(scene, 1))
    assert enc.image.shape == ((32 // task.cfg.patch) ** 2, task.cfg.image_width)
    assert enc.cloud.shape == (16, task.feature_dims["pointcloud"]) and enc.state.shape == (1, 8)
    assert torch.equal(FrozenImageEncoder(seed=5)(img), FrozenImageEncoder(seed=5)(img))
    assert not torch.equal(FrozenImageEncoder(seed=5)(img), FrozenImageEncoder(seed=6)(img))
    e = FrozenCloudEncoder()
    perm = np.random.default_rng(0).permutation(len(cloud))
    assert torch.allclose(e(cloud), e(cloud[perm]), atol=1e-5)   # a set encoder
    one_cell = cloud[(cloud[:, 0] < 0.25) & (cloud[:, 1] < 0.25)]
    tokens = e(one_cell)
    assert torch.allclose(tokens[1:], e.pos[1:])                 # empty cells carry only position
    random_task = Tabletop(**TINY_TASK, cloud_encoder="random", cloud_width=40)
    assert random_task.encode(task.observe(scene, 1)).cloud.shape == (16, 40)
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
    for i, lo in ((0, 0.5), (1, 0.3), (2, 0.5)):            # state, cloud (constant codes), image
        v = torch.stack([ex.steps[i].gt for ex in batch]).var(0).mean()
        assert lo < v < 2.5
    raw = Tabletop(**TINY_TASK, standardise=False)
    v_raw = torch.stack([ex.steps[1].gt for ex in raw.batch(0, 64, seed=0)]).var(0).mean()
    assert v_raw < 0.2
    scene = TabletopEnv().reset(2, "stack")
    obs = task.observe(scene, 2)
    enc, enc_raw = task.encode(obs), raw.encode(obs)
    code = slice(12, None)                                  # the palette identity codes
    assert torch.equal(enc.cloud[:, code], enc_raw.cloud[:, code])
    assert torch.equal(task.encode_state(obs.state), enc.state)
    assert torch.equal(raw.encode_state(obs.state), enc_raw.state)


def test_palette_encoder_finds_objects_relative_to_the_gripper():
    scene = TabletopEnv().reset(2, "stack")
    cloud = point_cloud(scene, 512, seed=0)
    enc = PaletteCloudEncoder()
    tokens = enc(cloud, scene.gripper_pos)                             # (16, 21)
    assert tokens.shape == (enc.n_tokens, enc.width)
    for i, c in enumerate(scene.block_colour):                         # raised group of colour c
        tok = tokens[2 * int(c) + 1]
        assert tok[0] == 1 and np.allclose(tok[2:4].numpy(), scene.block_pos[i, :2], atol=0.01)
        rel = (scene.block_pos[i, :2] - scene.gripper_pos[:2]) * 4
        assert np.allclose(tok[9:11].numpy(), rel, atol=0.05)
    absent = [k for k in range(6) if k not in scene.block_colour and k not in scene.pad_colour]
    assert all(tokens[2 * k, :12].abs().sum() == 0 and tokens[2 * k, 12 + k] == 1 for k in absent)
    perm = np.random.default_rng(0).permutation(len(cloud))
    assert torch.allclose(tokens, enc(cloud[perm], scene.gripper_pos), atol=1e-5)


def test_per_colour_palette_tokens_hold_the_same_numbers_in_half_the_tokens():
    scene = TabletopEnv().reset(3, "sort")
    cloud = point_cloud(scene, 512, seed=1)
    full, merged = PaletteCloudEncoder(), PaletteCloudEncoder(per_colour=True)
    a, b = full(cloud, scene.gripper_pos), merged(cloud, scene.gripper_pos)   # (16, 21), (8, 32)
    C = merged.n_tokens
    assert b.shape == (C, merged.width) == (full.n_tokens // 2, 2 * 12 + C)
    for c in range(C):
        assert torch.equal(b[c, :12], a[2 * c, :12]) and torch.equal(b[c, 12:24], a[2 * c + 1, :12])
        assert torch.equal(b[c, 24:], torch.eye(C)[c])
    task = Tabletop(**TINY_TASK, cloud_encoder="palette-colour")
    assert task.feature_dims["pointcloud"] == merged.width
    assert task.encode(task.observe(scene, 3)).cloud.shape == (C, merged.width)


def test_action_normalisation_round_trips(task):
    a = torch.tensor([[0.05, -0.02, 0.0, 0.0, 0.0, -0.3, 1.0], [0.0, 0.0, -0.05, 0.0, 0.0, 0.1, 0.0]])
    n = task.normalise(a)
    assert n.abs().max() <= 1.0 + 1e-6 and n[0, 6] == 1 and n[1, 6] == -1
    assert torch.allclose(task.unnormalise(n), a)


# ---- examples and batches ---------------------------------------------------------------------


def test_examples_are_well_formed(task):
    H = task.cfg.action_horizon
    for ex in task.batch(0, 24, seed=0):
        validate_example(ex, task.feature_dims, len(task.vocab), max_steps=4, action_dim=7)
        assert [p.modality for p in ex.inputs] == ["text", "image", "pointcloud", "state"]
        assert [s.modality for s in ex.steps] == ["state", "pointcloud", "image"]
        assert ex.output.data.shape == (H, 7) and [p.modality for p in ex.output_context] == ["state"]
        m = ex.meta
        assert m["ratio"] in task.cfg.ratios and 0 <= m["tau"] - m["tau0"] < m["ratio"]
        assert m["keyframe"] > m["tau0"] and m["family"] in FAMILIES


def test_example_targets_are_the_next_keyframe_and_padding_stands_still(task):
    demo = task.demos[0]
    k0 = int(demo.keyframes[0])
    ex = task.example_from_demo(demo, 0, 4, 3)
    key = task.encode(task.observe(demo.scenes[k0], demo.seed))
    assert torch.equal(ex.steps[2].features, key.image) and torch.equal(ex.steps[0].features, key.state)
    now = task.encode(task.observe(demo.scenes[3], demo.seed))
    first = task.encode(task.observe(demo.scenes[0], demo.seed))
    assert torch.equal(ex.inputs[1].data, first.image)                  # x at tau0
    assert torch.equal(ex.output_context[0].data, now.state)             # the state at tau
    assert torch.allclose(task.unnormalise(ex.output.data), torch.from_numpy(demo.actions[3:7]))
    last = task.example_from_demo(demo, demo.T - 1, 1, 0)
    tail = task.unnormalise(last.output.data)
    assert torch.allclose(tail[1:, :6], torch.zeros(3, 6), atol=1e-6)
    assert torch.all(tail[1:, 6] == float(demo.actions[-1, 6]))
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
    assert direct._encoded is task._encoded and len(task._encoded) > 0
    ex = direct.batch(0, 4, seed=0)[0]
    d, t = next((i, ex.meta["tau"]) for i, dm in enumerate(task.demos) if dm.seed == ex.meta["seed"])
    assert torch.equal(ex.inputs[2].data, task._demo_encoded(d, t).cloud)   # decision time x
    other = Tabletop(**{**TINY_TASK, "demo_seed": 3})
    assert other.demos is not task.demos and other.demos[0].seed != task.demos[0].seed


def test_batches_are_pure_functions_of_seed_and_step(task):
    a, b = task.batch(5, 6, seed=1), Tabletop(**TINY_TASK).batch(5, 6, seed=1)
    assert [x.meta for x in a] == [x.meta for x in b]
    assert all(torch.equal(x.output.data, y.output.data) and torch.equal(x.inputs[2].data, y.inputs[2].data)
               for x, y in zip(a, b, strict=True))
    assert [x.meta for x in task.batch(6, 6, seed=1)] != [x.meta for x in a]
    assert [x.meta for x in task.batch(5, 6, seed=2)] != [x.meta for x in a]


def test_held_out_scenes_never_meet_training_scenes(task):
    train_seeds = {d.seed for d in task.demos}
    seeds, fams = task.eval_episodes(8, data_seed=3)
    assert min(seeds) >= EVAL_SCENE_BASE and not train_seeds & set(seeds)
    assert fams[:4] == list(FAMILIES) and seeds[0] == eval_scene_seed(3, 0)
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


@pytest.mark.parametrize("variant", ["unildr", "direct"])
@pytest.mark.parametrize("intervention", INTERVENTIONS)
def test_rollouts_run_for_every_variant_and_intervention(task, variant, intervention):
    model = tiny_model(task, variant)
    seeds, fams = task.eval_episodes(4, data_seed=0)
    kw = dict(intervention=intervention, max_steps=5, record=True)
    r = rollout(model, task, seeds, fams, generator=torch.Generator().manual_seed(0), **kw)
    assert len(r.episodes) == 4 and r.success.shape == (4,) and set(r.by_family) == set(FAMILIES)
    for e in r.episodes:
        assert e.steps == len(e.actions) == len(e.scenes) - 1 <= 5 and e.actions.shape[1] == 7
        expected_updates = -(-e.steps // 4) if variant == "unildr" else e.steps
        assert len(e.n_blocks) == expected_updates
    again = rollout(model, task, seeds, fams, generator=torch.Generator().manual_seed(0), **kw)
    assert all(np.array_equal(x.actions, y.actions) for x, y in zip(r.episodes, again.episodes, strict=True))


def test_forced_chain_is_changed_by_interventions(task):
    """With a chain present (forced here, the tiny model is untrained), zeroing changes actions."""
    model = tiny_model(task, "unildr")
    torch.nn.init.constant_(model.heads.stop.bias, 0.0)
    with torch.no_grad():
        model.heads.stop.bias[1] = 10.0                         # always ask for another block
    seeds, fams = task.eval_episodes(2, data_seed=0)
    acts = {}
    for kind in ("intact", "zeroed"):
        r = rollout(model, task, seeds, fams, intervention=kind, max_steps=3, record=True,
                    generator=torch.Generator().manual_seed(0))
        assert all(k == model.cfg.max_blocks for e in r.episodes for k in e.n_blocks)
        acts[kind] = np.stack([e.actions[0] for e in r.episodes])
    assert not np.allclose(acts["intact"], acts["zeroed"])


def test_evaluate_returns_the_documented_keys(task):
    model = tiny_model(task, "unildr")
    res = task.evaluate(model, n=4, data_seed=1, timed_decisions=8)
    for key in ("success", "by_task", "n_rollouts", "decisions_per_second", "mean_steps",
                "intervention", "data_seed", "correct", "mean_blocks"):
        assert key in res
    assert res["n_rollouts"] == 4 and len(res["correct"]) == 4 and set(res["by_task"]) == set(FAMILIES)
    assert res["decisions_per_second"] > 0 and 0.0 <= res["success"] <= 1.0
    rate = control_rate(model, task, seed=0, warmup=4, decisions=8)
    assert rate.decisions == 8 and 2 <= rate.updates < 8 and rate.seconds > 0
    direct = control_rate(tiny_model(task, "direct"), task, seed=0, warmup=4, decisions=8)
    assert direct.updates == 8                                   # re-encodes at every decision
