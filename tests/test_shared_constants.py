"""One definition each: the held-out seed offset, the task names, the ODE solvers, and the rule
that a generator without noise keeps one diffusion draw (unildr_lab.runs.one_draw_without_noise)."""

from __future__ import annotations

import pytest

from unildr_lab import config, flow, runs, seeds
from unildr_lab.tasks import TASKS, TOYS, get_task


def test_the_held_out_seed_offsets_the_training_seed():
    assert seeds.HELD_OUT_SEED == 10_000
    assert [seeds.held_out_seed(s) for s in (0, 1, 2)] == [10_000, 10_001, 10_002]
    assert seeds.held_out_seed() == seeds.HELD_OUT_SEED


def test_one_task_list_with_the_toys_first():
    assert TASKS[: len(TOYS)] == TOYS == ("pointer-chase", "tabletop") and "zebra-cot" in TASKS
    with pytest.raises(ValueError, match="known: " + ", ".join(TASKS)):
        get_task("maze")


def test_the_config_accepts_exactly_the_solvers_flow_integrates():
    assert config.ODE_METHODS is flow.METHODS
    for method in flow.METHODS:
        assert config.UniLaDiRConfig(ode_method=method).ode_method == method


@pytest.mark.parametrize("generator,draws", [("flow", 4), ("l2", 1), ("cosine", 1)])
def test_a_generator_without_noise_keeps_one_draw(generator, draws):
    fields = {"generator": generator, "diffusion_samples": 4, "hidden_size": 32}
    got = runs.one_draw_without_noise(fields)
    assert got == {**fields, "diffusion_samples": draws}
    assert fields["diffusion_samples"] == 4 and got is not fields          # the input is left as it was
    assert runs.one_draw_without_noise({"diffusion_samples": 4})["diffusion_samples"] == 4   # flow by default


def test_model_config_applies_the_rule_before_the_overrides():
    task = get_task("pointer-chase")
    assert task.model_preset()["diffusion_samples"] > 1
    assert runs.model_config(task, "unildr").diffusion_samples == task.model_preset()["diffusion_samples"]
    assert runs.model_config(task, "l2").diffusion_samples == 1
    with pytest.raises(ValueError, match="needs the flow generator"):       # overrides come after it
        runs.model_config(task, "l2", diffusion_samples=2)
