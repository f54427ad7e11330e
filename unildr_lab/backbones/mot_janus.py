"""Mixture of transformers over Llama decoder layers (the paper's VLA backbone,
:mod:`unildr_lab.mot`; ``docs/design.md#backbones``).

Two experts, 0 = reasoning and 1 = action, each with its own weights in every layer (input
norm, q/k/v/o projections, post-attention norm, MLP) and its own final norm. Attention is
shared: the queries, keys and values of *all* tokens, each computed by its own expert, go
through one attention under the kit's mask, so a token reads the other expert's tokens
exactly as in a single transformer. Per layer, for a token of expert e::

    h = x + o_e(Attn(q_e(n1_e(x)), K, V; mask))      K, V: every token's k/v from its expert
    x = h + mlp_e(n2_e(h))

The layers of each expert are ``transformers``' ``LlamaDecoderLayer`` modules; this file
runs them itself (as ``LlamaDecoderLayer.forward`` does, with routing), instead of patching
their forward. With one expert's ids everywhere it computes what ``LlamaModel`` computes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor, nn
from transformers.modeling_utils import ALL_ATTENTION_FUNCTIONS
from transformers.models.llama.modeling_llama import apply_rotary_pos_emb, eager_attention_forward


def route(x: Tensor, expert_ids: Tensor | None, fns: Sequence[Callable[[Tensor], Tensor]]) -> Tensor:
    """Apply ``fns[e]`` to the tokens of expert e: x (B, L, *) -> (B, L, *').

    ``expert_ids`` (B, L) or None (every token on expert 0). Tokens of one expert are gathered
    into one matrix, so each expert runs one matmul per call.
    """
    if expert_ids is None:
        return fns[0](x)
    lo, hi = int(expert_ids.min()), int(expert_ids.max())
    if lo == hi:                                            # one expert: no gather/scatter
        return fns[lo](x)
    flat = x.reshape(-1, x.shape[-1])                       # (B*L, D)
    ids = expert_ids.reshape(-1)
    out = None
    for e, fn in enumerate(fns):
        sel = (ids == e).nonzero(as_tuple=True)[0]
        if sel.numel() == 0:
            continue
        y = fn(flat[sel])                                   # (n_e, D')
        if out is None:
            out = y.new_zeros(flat.shape[0], y.shape[-1])
        out[sel] = y
    return out.view(*x.shape[:-1], -1)


def _qkv(layer: nn.Module) -> Callable[[Tensor], Tensor]:
    attn = layer.self_attn

    def fn(t: Tensor) -> Tensor:
        n = layer.input_layernorm(t)
        return torch.cat((attn.q_proj(n), attn.k_proj(n), attn.v_proj(n)), dim=-1)
    return fn


def _mlp(layer: nn.Module) -> Callable[[Tensor], Tensor]:
    return lambda t: layer.mlp(layer.post_attention_layernorm(t))


def mot_layer(layers: Sequence[nn.Module], x: Tensor, bias: Tensor, angles: tuple[Tensor, Tensor],
              expert_ids: Tensor | None, past: tuple[Tensor, Tensor] | None,
              attn_implementation: str) -> tuple[Tensor, tuple[Tensor, Tensor]]:
    """One decoder layer; ``layers[e]`` is expert e's ``LlamaDecoderLayer``.

    x (B, L, D); bias: the 4-D mask (B, 1, L, L_past + L) in the form ``attn_implementation``
    expects; angles: RoPE (cos, sin), each (B, L, hd); past: (k, v), each (B, H_kv, L_past, hd).
    Returns the new x and this layer's (k, v) over [past; new].
    """
    B, L, _ = x.shape
    attn0 = layers[0].self_attn                             # shape/scale metadata, shared by experts
    hd = attn0.head_dim
    nq = attn0.q_proj.out_features
    nkv = attn0.k_proj.out_features
    qkv = route(x, expert_ids, [_qkv(m) for m in layers])                        # (B, L, nq+2nkv)
    q, k, v = qkv.split((nq, nkv, nkv), dim=-1)
    q = q.reshape(B, L, -1, hd).transpose(1, 2)                                   # (B, H, L, hd)
    k = k.reshape(B, L, -1, hd).transpose(1, 2)                                   # (B, H_kv, L, hd)
    v = v.reshape(B, L, -1, hd).transpose(1, 2)
    q, k = apply_rotary_pos_emb(q, k, *angles)
    if past is not None:
        k, v = torch.cat((past[0], k), dim=2), torch.cat((past[1], v), dim=2)    # (B, H_kv, Lp+L, hd)
    attention = ALL_ATTENTION_FUNCTIONS.get_interface(attn_implementation, eager_attention_forward)
    a, _ = attention(attn0, q, k, v, bias, scaling=attn0.scaling,
                     dropout=attn0.attention_dropout if attn0.training else 0.0)  # (B, L, H, hd)
    a = a.reshape(B, L, -1)
    x = x + route(a, expert_ids, [m.self_attn.o_proj for m in layers])
    x = x + route(x, expert_ids, [_mlp(m) for m in layers])
    return x, (k, v)


def mot_forward(experts: Sequence[tuple[nn.ModuleList, nn.Module]], rotary: nn.Module, x: Tensor,
                bias: Tensor, positions: Tensor, expert_ids: Tensor | None,
                past: list[tuple[Tensor, Tensor]], attn_implementation: str
                ) -> tuple[Tensor, list[tuple[Tensor, Tensor]]]:
    """All layers and the final norms. ``experts[e] = (decoder layers, final norm)`` of expert e;
    ``rotary``: the language model's ``LlamaRotaryEmbedding``; positions (B, L).
    Returns final-normed hidden states (B, L, D) and the per-layer (k, v) over [past; new]."""
    angles = rotary(x, positions)                                                 # (B, L, hd) x 2
    new = []
    for i in range(len(experts[0][0])):
        x, kv = mot_layer([layers[i] for layers, _ in experts], x, bias, angles, expert_ids,
                          past[i] if past else None, attn_implementation)
        new.append(kv)
    return route(x, expert_ids, [norm for _, norm in experts]), new
