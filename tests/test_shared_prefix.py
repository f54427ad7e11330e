"""Runs that share their first steps (unildr_lab/shared_prefix.py): which pairs do, and that a
member continued from the shared prefix ends with the weights it reaches trained from the start."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file

from unildr_lab import runs
from unildr_lab.checkpoint import CheckpointError, read_json
from unildr_lab.shared_prefix import fork, shared_steps
from unildr_lab.tasks import get_task

TINY = dict(hidden_size=32, num_layers=1, num_heads=2, d_latent=8, n_query=1)
STEPS = 9                                   # tabletop's warm-up of 1/3: the first 3 steps shared


@pytest.fixture(scope="module")
def tabletop():
    return get_task("tabletop", demos_per_family=4)


def test_the_pairs_that_share_steps_on_the_presets(tabletop):
    preset = get_task("tabletop")
    n = round(preset.model_preset()["diffusion_warmup"] * preset.train_preset()["steps"])
    assert n > 0
    for other in ("l2", "cosine", "separate-stage"):
        assert shared_steps(preset, "unildr", other) == n
        assert shared_steps(preset, other, "unildr") == n
    assert shared_steps(preset, "l2", "cosine") == n
    for other in ("unildr", "recon-unified", "direct", "separate", "frozen-separate"):
        assert shared_steps(preset, "unildr", other) == 0      # same run, or another loss from step 0
    pc = get_task("pointer-chase")                              # no warm-up: diffusion from step 0
    assert shared_steps(pc, "unildr", "l2") == 0
    assert shared_steps(pc, "unildr", "separate-stage") == 0
    assert shared_steps(tabletop, "unildr", "l2", steps=STEPS, model_overrides=TINY) == 3


def _weights(folder):
    return load_file(str(folder / "model.safetensors"))


@pytest.mark.parametrize("variant", ["unildr", "l2", "separate-stage"])
def test_a_member_continued_from_the_prefix_ends_as_trained_from_the_start(tabletop, tmp_path, variant):
    kw = dict(steps=STEPS, progress=False, task=tabletop, model_overrides=TINY, batch_size=2)
    runs.train("tabletop", variant, 1, tmp_path / "straight", **kw)
    runs.train("tabletop", "unildr", 1, tmp_path / "prefix", stop_at=3, **kw)
    assert read_json(tmp_path / "prefix" / "trainer.json")["step"] == 3
    fork("tabletop", tmp_path / "prefix", variant, 1, tmp_path / "forked", steps=STEPS,
         model_overrides=TINY, task=tabletop, batch_size=2)
    runs.train("tabletop", variant, 1, tmp_path / "forked", resume=True, **kw)
    straight, forked = _weights(tmp_path / "straight"), _weights(tmp_path / "forked")
    assert straight.keys() == forked.keys()
    assert all(torch.equal(straight[k], forked[k]) for k in straight), variant
    assert read_json(tmp_path / "forked" / "config.json")["variant"] == variant
    note = read_json(tmp_path / "forked" / "fork.json")
    assert (note["variant"], note["step"]) == ("unildr", 3)
    metrics = read_json(tmp_path / "forked" / "metrics.json")
    assert metrics["steps"] == STEPS and metrics["train_seconds"] >= note["seconds"] > 0
    assert metrics["history"][0] == read_json(tmp_path / "straight" / "metrics.json")["history"][0]


def test_a_fork_that_would_not_be_the_run_is_refused(tabletop, tmp_path):
    kw = dict(steps=STEPS, progress=False, task=tabletop, model_overrides=TINY, batch_size=2)
    runs.train("tabletop", "unildr", 0, tmp_path / "prefix", stop_at=3, **kw)
    args = dict(steps=STEPS, model_overrides=TINY, task=tabletop, batch_size=2)
    with pytest.raises(CheckpointError, match="shares 0 first steps"):
        fork("tabletop", tmp_path / "prefix", "recon-unified", 0, tmp_path / "a", **args)
    with pytest.raises(CheckpointError, match="seed 0; run 'l2' seed 1"):
        fork("tabletop", tmp_path / "prefix", "l2", 1, tmp_path / "b", **args)
    runs.train("tabletop", "unildr", 0, tmp_path / "late", stop_at=4, **kw)
    with pytest.raises(CheckpointError, match="holds step 4 .* shares 3 first steps"):
        fork("tabletop", tmp_path / "late", "l2", 0, tmp_path / "c", **args)
    other = r"a prefix of another configuration \(train.batch_size: 2 -> 3"
    with pytest.raises(CheckpointError, match=other):
        fork("tabletop", tmp_path / "prefix", "l2", 0, tmp_path / "d", **{**args, "batch_size": 3})
    assert not any((tmp_path / f).exists() for f in "abcd")


def test_reproduce_trains_a_groups_first_steps_once_and_forks_its_members(tmp_path):
    from unildr_lab.reproduce import Plan, reproduce

    plan = Plan(tasks=("tabletop",), seeds=(0,), analyses=("generator", "training"),
                steps={"tabletop": STEPS}, eval_n={"tabletop": 2}, intervene=(),
                model_overrides={"tabletop": TINY}, train_overrides={"tabletop": {"batch_size": 2}})
    res = reproduce(plan, tmp_path / "runs", tmp_path / "figures", jobs=2, progress=False)
    root = tmp_path / "runs" / "tabletop"
    assert read_json(root / "prefix-unildr" / "seed0" / "metrics.json")["steps"] == 3
    for run in ("unildr", "l2", "cosine", "separate-stage"):
        note = read_json(root / run / "seed0" / "fork.json")
        assert (note["variant"], note["step"]) == ("unildr", 3)
        assert read_json(root / run / "seed0" / "metrics.json")["steps"] == STEPS
    assert {r["variant"] for r in res["rows"]} == {"flow", "l2", "cosine", "joint", "separate-stage"}
    # a fork is the run trained from the start (test above), so the committed numbers are its
    straight = tmp_path / "straight"
    runs.train("tabletop", "l2", 0, straight, steps=STEPS, progress=False, model_overrides=TINY, batch_size=2)
    a, b = _weights(straight), _weights(root / "l2" / "seed0")
    assert all(torch.equal(a[k], b[k]) for k in a)
    again = reproduce(plan, tmp_path / "runs", tmp_path / "figures2", jobs=1, progress=False)
    assert again["meta"]["runs_trained"] == 0 and again["rows"] == res["rows"]
