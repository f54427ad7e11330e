"""viz.explorers: the views are plain functions; the widgets build and redraw without a kernel."""

import numpy as np
import pytest
import torch

from unildr_lab.viz.explorers import (
    intervention_explorer,
    intervention_view,
    mask_explorer,
    mask_view,
    ode_explorer,
    ode_view,
)
from unildr_lab.viz.masks import PASSES, label, layout
from unildr_lab.viz.trajectories import flow_paths, project_paths


@pytest.mark.parametrize("kind", PASSES)
def test_mask_view_is_the_layout(kind):
    mask, labels = mask_view(kind, K=2, x_len=3, n_query=2, step_len=2, target_len=1, y_len=2)
    ref, segs = layout(kind, K=2, x_len=3, n_query=2, step_len=2, target_len=1, y_len=2)
    assert mask.dtype == bool and np.array_equal(mask, ref.numpy())
    assert len(labels) == mask.shape[0]
    for seg in segs:
        assert set(labels[seg.start: seg.stop]) == {label(seg)}


def test_mask_view_diffusion_reads():
    mask, labels = mask_view("diffusion", K=1, x_len=2, n_query=1)
    assert labels == ["x", "x", "z₁ᵗ", "z₁*"]
    assert mask[2, :2].all() and mask[3, :2].all() and not mask[3, 2]      # z* never reads z^t


def test_intervention_view_pairs_conditions(make_model, pc_task):
    def first_k(model):
        g = model.generate(pc_task.sample(4, seed=3), generator=torch.Generator().manual_seed(3))
        return int(g.n_blocks[0])
    # a random model whose untrained stop head does start a chain on example 0
    pc_model = next(m for m in (make_model(pc_task, seed=s) for s in range(20)) if first_k(m) > 0)
    intact = intervention_view(pc_model, pc_task, index=0, kind="intact", n=4, data_seed=3)
    zeroed = intervention_view(pc_model, pc_task, index=0, kind="zeroed", n=4, data_seed=3)
    ex = pc_task.sample(4, seed=3)[0]
    gen = pc_model.generate(pc_task.sample(4, seed=3), generator=torch.Generator().manual_seed(3))
    assert intact["answer_intact"] == intact["answer_intervened"] == pc_task.vocab.decode(gen.answers[0])
    assert intact["changed"] is False and intact["truth"] == ex.meta["answer"]
    assert zeroed["answer_intact"] == intact["answer_intact"] and zeroed["K"] == intact["K"]
    assert zeroed["norms_intact"] == intact["norms_intact"]
    assert zeroed["K"] == int(gen.n_blocks[0]) > 0
    assert zeroed["norms_intervened"] == [0.0] * zeroed["K"] and zeroed["changed"] is True
    assert zeroed["correct_intervened"] == (zeroed["answer_intervened"] == ex.meta["answer"])
    with pytest.raises(ValueError, match="kind"):
        intervention_view(pc_model, pc_task, kind="reversed")
    with pytest.raises(ValueError, match="index"):
        intervention_view(pc_model, pc_task, index=9, n=4)


def test_intervention_view_on_actions(make_model):
    from unildr_lab.tasks import get_task

    task = get_task("tabletop")
    model = make_model(task, seed=2)             # a random stop head that does start chains here
    for index in range(3):
        intact = intervention_view(model, task, index=index, kind="intact", n=3)
        zeroed = intervention_view(model, task, index=index, kind="zeroed", n=3)
        assert intact["actions_intact"].shape == (model.cfg.action_horizon, model.cfg.action_dim)
        np.testing.assert_array_equal(zeroed["actions_intact"], intact["actions_intact"])
        assert intact["action_change"] == 0.0                   # the same action noise both times
        assert (zeroed["action_change"] > 0.0) is zeroed["changed"] is (zeroed["K"] > 0)
    assert any(intervention_view(model, task, index=i, n=3)["K"] > 0 for i in range(3))


def test_ode_view_walks_the_path(pc_model, pc_examples):
    proj = project_paths(flow_paths(pc_model, pc_examples[:2], methods=("euler", "heun"), steps=(3,)), 2)
    assert np.array_equal(ode_view(proj, 0), proj.noise)
    assert np.array_equal(ode_view(proj, 2, ("heun", 3)), proj.runs[("heun", 3)][2])
    assert np.array_equal(ode_view(proj, 99), proj.runs[("euler", 3)][-1])          # clipped


def test_widgets_build_and_redraw(pc_model, pc_task, pc_examples):
    import ipywidgets as w

    ui = mask_explorer(K=2)
    assert isinstance(ui, w.VBox)
    sliders = {c.description: c for row in ui.children[:2] for c in row.children}
    sliders["K"].value = 4                                      # redraws through mask_view/layout
    sliders["pass"].value = "diffusion"

    ui = intervention_explorer(pc_model, pc_task, n=3)
    index, kind = ui.children[0].children
    assert "answer_intact" in ui.children[1].value and "zeroed" in ui.children[1].value
    kind.value = "shuffled"
    assert "shuffled" in ui.children[1].value

    proj = project_paths(flow_paths(pc_model, pc_examples[:2], methods=("euler",), steps=(2, 4)), 3)
    ui = ode_explorer(proj)
    run, step, ex = ui.children[0].children
    assert step.max == 4 and ex.max == 1
    step.value, run.value = 3, ("euler", 2)
