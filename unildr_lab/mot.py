"""The mixture of transformers (MoT): the paper's VLA backbone, a reasoning and an action expert.

What: with ``UniLaDiRConfig.mot`` every backbone layer holds two sets of weights (norms,
q/k/v/o projections, MLP, and a final norm per expert). Each token is routed to one expert by
its *expert id*: :data:`REASONING` (0) for x, the thought blocks and the continuation targets,
:data:`ACTION` (1) for the action stream (the output context and the H action queries of
:mod:`.action_head`). Attention is shared: the queries, keys and values of all tokens, each
computed by its own expert, go through one attention under the kit's mask, so a token reads
the other expert's tokens as in a single transformer.

Why: the action stream sees inputs (noisy action chunks at a flow time, robot states) that no
pretrained language model was trained on; giving it its own weights keeps the reasoning
expert's weights for the reasoning, while the shared attention lets the action tokens read
the whole chain ``[x; z_1; ...; z_K]`` (``docs/design.md#backbones``).

Where: this module says which expert a token belongs to; the backbones do the routing,
:class:`.backbones.tiny.Routing` / :class:`.backbones.tiny.Block` for ``tiny`` and
:mod:`.backbones.mot_janus` for Janus. The packed passes set expert ids with
:meth:`.packing.Canvas.put_spans` (``expert=ACTION``), the sampler with
:meth:`.sampler.Prefix.prepare`. Without ``mot`` the backbone has one expert and gets no ids.
"""

from __future__ import annotations

from torch import Tensor

REASONING = 0          # x, thought blocks, continuation targets, text answers
ACTION = 1             # the action stream: output context and action queries
EXPERTS = ("reasoning", "action")


def n_experts(cfg) -> int:
    """How many experts the backbone of ``cfg`` (a :class:`.UniLaDiRConfig`) holds."""
    return len(EXPERTS) if cfg.mot else 1


def expert_ids(cfg, experts: Tensor | None) -> Tensor | None:
    """The expert ids (B, L) to pass to the backbone: ``experts`` under MoT, else None."""
    return experts if cfg.mot else None
