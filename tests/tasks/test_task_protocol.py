"""The Task protocol (unildr_lab.tasks.base): every task of the kit satisfies it structurally, the
optional parts are named protocols, and runs.train refuses an object that is not a task."""

from __future__ import annotations

import pytest

from unildr_lab import UniLaDiRConfig, runs
from unildr_lab.backbones import janus_run
from unildr_lab.tasks import get_task
from unildr_lab.tasks.base import ConfiguresForModel, TakesImageEncoder, Task


def test_the_toys_are_tasks_with_their_optional_parts():
    chase = get_task("pointer-chase")
    table = get_task("tabletop", demos_per_family=2, max_steps=(6, 6, 6))
    assert isinstance(chase, Task) and isinstance(table, Task)
    assert isinstance(chase, TakesImageEncoder) and not isinstance(chase, ConfiguresForModel)
    assert isinstance(table, ConfiguresForModel) and not isinstance(table, TakesImageEncoder)


def test_train_refuses_an_object_that_is_not_a_task():
    with pytest.raises(TypeError, match="is not a task"):
        runs.train("pointer-chase", "unildr", 0, None, steps=1, task=object(), progress=False)


def test_only_a_janus_backbone_turns_the_images_into_siglip_tokens():
    chase = get_task("pointer-chase")
    tiny = UniLaDiRConfig(hidden_size=32, feature_dims={"image": 6})
    assert janus_run.config_for_task(tiny, chase) is tiny
    janus = UniLaDiRConfig(backbone="janus-tiny", hidden_size=32, feature_dims={"image": 6})
    assert janus_run.config_for_task(janus, chase).feature_dims == {"image": 32}
    assert janus_run.config_for_task(janus, object()) is janus      # a task without images to swap
    assert janus_run.backbone_fields("tiny", None) == {} == janus_run.backbone_fields("janus-tiny", None)
    with pytest.raises(ValueError, match="needs --janus-path"):
        janus_run.backbone_fields("janus", None)
