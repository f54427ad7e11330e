"""The flow-matching action head: how an action task's output chunk is trained and sampled.

An action task's output y is a chunk of H actions (H, A). The reasoner reads it as an *action
stream* at the end of the continuation pass: the output context (e.g. the current robot
state), then H action queries, each the embedding of one noisy action at a flow time
(:func:`action_queries`); the head :attr:`.heads.Heads.action` (``D -> A``) reads the queries'
hidden states. The head is always flow matching, whatever generator the thought blocks use,
with the kit's time convention (:mod:`.flow`: ``t = 0`` noise, ``t = 1`` data)::

    training (pass 2)   eps ~ N(0, I), t ~ U[0, 1] per example
                        queries = embed(a_t = (1 - t) eps + t a, t);  loss = ||head(h) - target||^2
                        target = v* = a - eps ("velocity") or the clean chunk a ("clean")
    inference           a(0) = T * eps;  integrate da/dt = v(a, t | x, z_1..z_K, context)
                        with ``action_steps`` Euler steps to a(1)

Under a mixture of transformers the action stream runs on the action expert (:data:`.mot.ACTION`).
Why flow matching: an action chunk can be multimodal (two ways around an obstacle), and a
regression to the mean would average the modes; the flow samples one of them
(``docs/design.md#the-three-packed-passes-and-their-masks``, ``docs/design.md#inference``).

The head's parameters (``action_in``: ``A -> D``, ``action_pos``: (H, D)) are kept on the
:class:`.embed.Embedder` and :class:`.heads.Heads`, where checkpoints name them; this module
holds what is done with them.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from . import flow
from .chain import Example
from .generators import FlowGenerator, Predict
from .mot import ACTION
from .numerics import at_least_f32


def action_queries(embed, a_t: Tensor, t: Tensor, time_emb: Tensor | None = None) -> Tensor:
    """Noisy action chunk a_t (N, H, A) at flow time t (N,) -> action-query inputs (N, H, D) of
    the :class:`.embed.Embedder` ``embed``; ``time_emb`` (N, D) replaces ``embed.time(t)`` when
    it is already known (the sampler's memo)."""
    time_emb = embed.time(t) if time_emb is None else time_emb
    return (embed.action_in(a_t) + embed.action_pos[: a_t.shape[1]] + time_emb[:, None, :]
            + embed.features.kind_vec("output"))


def context_embeds(embed, hidden_size: int, ex: Example) -> Tensor:
    """The output context of an example, embedded as part of the output stream: (C, D)."""
    if not ex.output_context:
        return embed.latent_in.weight.new_zeros(0, hidden_size)
    return torch.cat(embed.features.pieces(ex.output_context, kind="output"))


@dataclass
class NoisyChunks:
    """Training inputs of the action queries (B, H, D) and the head's targets (B, H, A)."""

    queries: Tensor
    target: Tensor


class ActionHead:
    """The flow-matching action head of one model (``prediction``: ``"velocity"`` or ``"clean"``,
    as :class:`.generators.FlowGenerator`, which integrates the chunk's ODE)."""

    def __init__(self, prediction: str = "velocity"):
        self.flow = FlowGenerator(prediction)

    @property
    def prediction(self) -> str:
        return self.flow.prediction

    def head_target(self, noise: Tensor, data: Tensor) -> Tensor:
        """What the head is trained to output for a path from ``noise`` to ``data``: v* or the
        clean chunk."""
        return flow.velocity_target(noise, data) if self.prediction == "velocity" else data

    def training_inputs(self, embed, chunks: Tensor) -> NoisyChunks:
        """Noisy chunks of the ground-truth chunks (B, H, A) at t ~ U[0, 1], from the global RNG."""
        eps, t = torch.randn_like(chunks), torch.rand(chunks.shape[0], dtype=chunks.dtype)
        queries = action_queries(embed, flow.interpolate(eps, chunks, t), t)          # (B, H, D)
        return NoisyChunks(queries, self.head_target(eps, chunks))

    def loss(self, heads, h: Tensor, target: Tensor) -> Tensor:
        """Squared error of the head on the query hidden states h (N, D) against target (N, A)."""
        return F.mse_loss(at_least_f32(heads.action(h)), at_least_f32(target))

    def sample(self, predict: Predict, noise: Tensor, steps: int, method: str = "euler") -> Tensor:
        """Integrate the chunk from ``noise`` (B, H, A); ``predict(a, t)`` is the head's output."""
        return self.flow.sample(predict, noise, steps, method)

    def decode(self, model, prefix, examples: list[Example],
               generator: torch.Generator | None = None) -> Tensor:
        """The action chunks (B, H, A) read from a :class:`.sampler.Prefix` ``[x; z_1..z_K]``,
        which is left as it was (a policy can decode several decisions from one chain)."""
        cfg = model.cfg
        B = prefix.next_pos.shape[0]
        dev = prefix.next_pos.device
        H, A = cfg.action_horizon, cfg.action_dim
        like = model.embed.latent_in.weight
        ctx = [model.context_embeds(ex) for ex in examples]
        if len({c.shape[0] for c in ctx}) > 1:
            raise ValueError("examples of one batch must have output contexts of the same length")
        ctx = torch.stack(ctx).to(dev)                                              # (B, C, D)
        C = ctx.shape[1]
        noise = torch.randn(B, H, A, generator=generator, dtype=like.dtype).to(dev) * cfg.action_temperature
        step = prefix.prepare(C + H, torch.ones(C + H, C + H, dtype=torch.bool), expert=ACTION)

        def predict(a: Tensor, t: Tensor) -> Tensor:
            emb = torch.cat((ctx, action_queries(model.embed, a, t, time_emb=prefix.times(t))), dim=1)
            h = prefix.read(emb, step)                                              # (B, C+H, D)
            return model.heads.action(h[:, C:])

        return self.sample(predict, noise, cfg.action_steps, "euler")
