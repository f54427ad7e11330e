"""The flow-matching action head (unildr_lab.action_head) and the MoT expert ids (unildr_lab.mot)."""

from __future__ import annotations

import torch

from unildr_lab import UniLaDiR, UniLaDiRConfig, flow, mot
from unildr_lab.action_head import ActionHead, action_queries

CFG = dict(hidden_size=32, num_layers=1, num_heads=4, d_latent=8, vocab_size=24, max_positions=64,
           output="action", action_horizon=3, mot=True)


def test_the_head_target_is_the_velocity_or_the_clean_chunk():
    noise, data = torch.randn(2, 3, 7), torch.randn(2, 3, 7)
    assert torch.equal(ActionHead("velocity").head_target(noise, data), flow.velocity_target(noise, data))
    assert torch.equal(ActionHead("clean").head_target(noise, data), data)


def test_training_inputs_draw_eps_then_t_from_the_global_rng():
    torch.manual_seed(0)
    model = UniLaDiR(UniLaDiRConfig(**CFG))
    a = torch.randn(2, 3, 7)
    torch.manual_seed(5)
    got = model.action_flow.training_inputs(model.embed, a)
    torch.manual_seed(5)
    eps, t = torch.randn_like(a), torch.rand(2)
    assert torch.equal(got.target, a - eps)
    assert torch.equal(got.queries, action_queries(model.embed, flow.interpolate(eps, a, t), t))
    assert torch.equal(got.queries, model.embed.actions(flow.interpolate(eps, a, t), t))


def test_mot_names_two_experts_and_only_a_mot_model_passes_ids():
    assert (mot.REASONING, mot.ACTION) == (0, 1) and mot.EXPERTS == ("reasoning", "action")
    ids = torch.ones(1, 2, dtype=torch.long)
    on, off = UniLaDiRConfig(**CFG), UniLaDiRConfig(**{**CFG, "mot": False})
    assert mot.n_experts(on) == 2 and mot.n_experts(off) == 1
    assert mot.expert_ids(on, ids) is ids and mot.expert_ids(off, ids) is None
    assert UniLaDiR(on).backbone.n_experts == 2
