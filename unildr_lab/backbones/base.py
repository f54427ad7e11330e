"""The backbone protocol shared by every backbone of the kit (``docs/design.md#backbones``).

    forward(inputs_embeds (B, L, D), attn_mask bool (L, L) or (B, L, L),
            position_ids (B, L) or (L,) = None, expert_ids (B, L) or (L,) = None,
            cache: KVCache | None = None, update_cache: bool = True,
            valid (B, L) bool = None) -> hidden (B, L, D)

``attn_mask[b, i, j]`` is True iff position i may read position j (``docs/design.md#conventions``). With a
cache, the mask covers the keys ``[cached; new]``: shape ``(B, L_new, L_past + L_new)``.
``expert_ids`` route each token to an expert of a mixture-of-transformers (0 = reasoning,
1 = action); backbones with one expert ignore it. ``valid`` marks the rows whose outputs the
caller reads (a packed pass's padding is False): a backbone may skip the others, and their
outputs are then unspecified (``tiny`` leaves them out of every projection and returns zeros
there; Janus computes them as any row). No valid row may read a padding row: under ``tiny``
its keys and values are zeros (the packed passes' padding reads only itself and is read by none).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import torch
from torch import Tensor


class BackboneError(ValueError):
    """Input a backbone cannot take: the message names the problem."""


class Backbone(Protocol):
    hidden_size: int
    max_positions: int
    n_experts: int

    def forward(self, inputs_embeds: Tensor, attn_mask: Tensor, position_ids: Tensor | None = None,
                expert_ids: Tensor | None = None, cache: KVCache | None = None,
                update_cache: bool = True, valid: Tensor | None = None) -> Tensor: ...

    def new_cache(self) -> KVCache: ...


@dataclass
class KVCache:
    """Keys and values of the positions processed so far, one ``(k, v)`` per layer.

    k, v: (B, H, L_past, hd). ``length`` is L_past.
    """

    layers: list[tuple[Tensor, Tensor]] = field(default_factory=list)

    @property
    def length(self) -> int:
        return 0 if not self.layers else int(self.layers[0][0].shape[2])

    def reorder(self, index: Tensor) -> KVCache:
        return KVCache([(k[index], v[index]) for k, v in self.layers])


def check_expert_ids(expert_ids: Tensor | None, B: int, L: int, n_experts: int) -> Tensor | None:
    """``expert_ids`` as (B, L) int64 with values in [0, n_experts), or None."""
    if expert_ids is None:
        return None
    if expert_ids.dim() == 1:
        expert_ids = expert_ids.unsqueeze(0).expand(B, -1)
    if expert_ids.shape != (B, L):
        raise BackboneError(f"expert_ids must be ({L},) or ({B}, {L}), got {tuple(expert_ids.shape)}")
    if expert_ids.numel() and (int(expert_ids.min()) < 0 or int(expert_ids.max()) >= n_experts):
        raise BackboneError(f"expert_ids must lie in [0, {n_experts}) for a backbone with "
                            f"{n_experts} expert(s), got values in [{int(expert_ids.min())}, "
                            f"{int(expert_ids.max())}]")
    return expert_ids


def check_valid(valid: Tensor | None, B: int, L: int) -> Tensor | None:
    """``valid`` as (B, L) bool, or None when absent or all True (nothing to skip)."""
    if valid is None:
        return None
    if valid.dtype != torch.bool or valid.shape != (B, L):
        raise BackboneError(f"valid must be a ({B}, {L}) bool mask, got {valid.dtype} of shape "
                            f"{tuple(valid.shape)}")
    return None if bool(valid.all()) else valid


def check_inputs(inputs_embeds: Tensor, attn_mask: Tensor, hidden_size: int, max_positions: int,
                 position_ids: Tensor | None, past: int) -> tuple[Tensor, Tensor]:
    """Validate the protocol's arguments; return ``(mask (B, L, L_past + L), positions (B, L))``."""
    if inputs_embeds.dim() != 3:
        raise BackboneError(f"inputs_embeds must be (B, L, D), got shape {tuple(inputs_embeds.shape)}")
    B, L, D = inputs_embeds.shape
    if D != hidden_size:
        raise BackboneError(f"inputs_embeds has width {D}, the backbone expects {hidden_size}")
    if attn_mask.dtype != torch.bool:
        raise BackboneError(f"attn_mask must be torch.bool (True = may read), got {attn_mask.dtype}; "
                            "a 0/1 float mask added to the scores would mask nothing")
    if attn_mask.dim() == 2:
        attn_mask = attn_mask.unsqueeze(0).expand(B, -1, -1)
    if attn_mask.dim() != 3 or attn_mask.shape[1:] != (L, past + L) or attn_mask.shape[0] not in (1, B):
        raise BackboneError(f"attn_mask must be ({L}, {past + L}) or (B, {L}, {past + L}), "
                            f"got {tuple(attn_mask.shape)}")
    if position_ids is None:
        position_ids = torch.arange(past, past + L, device=inputs_embeds.device)
    if position_ids.dim() == 1:
        position_ids = position_ids.unsqueeze(0).expand(B, -1)
    if position_ids.shape != (B, L):
        raise BackboneError(f"position_ids must be ({L},) or ({B}, {L}), got {tuple(position_ids.shape)}")
    if L:
        lo, hi = (int(v) for v in torch.aminmax(position_ids))
        if lo < 0:
            raise BackboneError(f"position_ids must be >= 0, got {lo}")
        if hi >= max_positions:
            raise BackboneError(f"sequence reaches position {hi}, longer than the "
                                f"backbone allows (max_positions={max_positions})")
    return attn_mask.expand(B, -1, -1), position_ids
