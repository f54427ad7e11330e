"""Assembling packed batches: per-example layouts -> one padded ``(B, L, D)`` tensor.

Each example of a batch has its own layout (its own K and segment lengths). The model
computes the embeddings of every segment (batched by source), *puts* them on a
:class:`Canvas` at ``(example, start)``, and the canvas stacks them, together with the
per-example masks (padded by :func:`unildr_lab.masks.pad_masks`), the inference position
ids and the expert ids of a mixture-of-transformers.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .masks import Segment, inference_positions, pad_masks


@dataclass
class Packed:
    """One packed pass. embeds (B, L, D); mask (B, L, L); positions, experts (B, L); valid (B, L)."""

    embeds: Tensor
    mask: Tensor
    positions: Tensor
    experts: Tensor
    valid: Tensor
    segments: list[list[Segment]]

    @property
    def length(self) -> int:
        return int(self.embeds.shape[1])


class Canvas:
    def __init__(self, layouts: list[tuple[Tensor, list[Segment]]], hidden: int,
                 like: Tensor):
        self.masks = [m for m, _ in layouts]
        self.segments = [s for _, s in layouts]
        self.L = max(m.shape[0] for m in self.masks)
        self.B = len(layouts)
        self.D = hidden
        self.like = like
        self._rows: list[Tensor] = []
        self._parts: list[Tensor] = []
        self.experts = torch.zeros(self.B, self.L, dtype=torch.long)

    def flat(self, b: int, start: int, n: int) -> Tensor:
        """Flat indices ``b * L + start + arange(n)`` into a ``(B * L, ...)`` view."""
        return torch.arange(b * self.L + start, b * self.L + start + n)

    def put(self, b: int, seg: Segment, emb: Tensor, expert: int = 0) -> None:
        if emb.shape != (seg.length, self.D):
            raise ValueError(f"embedding of {seg.kind} segment has shape {tuple(emb.shape)}, "
                             f"expected ({seg.length}, {self.D})")
        self._rows.append(self.flat(b, seg.start, seg.length))
        self._parts.append(emb)
        if expert:
            self.experts[b, seg.slice] = expert

    def build(self) -> Packed:
        flat = self.like.new_zeros(self.B * self.L, self.D)
        flat = flat.index_copy(0, torch.cat(self._rows).to(flat.device),
                               torch.cat(self._parts).to(flat.dtype))
        mask, valid = pad_masks(self.masks)
        positions = torch.zeros(self.B, self.L, dtype=torch.long)
        for b, segs in enumerate(self.segments):
            positions[b, : segs[-1].stop] = inference_positions(segs)
        dev = self.like.device
        return Packed(flat.view(self.B, self.L, self.D), mask.to(dev), positions.to(dev),
                      self.experts.to(dev), valid.to(dev), self.segments)
