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
        self._rows: list[int] = []
        self._parts: list[Tensor] = []
        self.experts = torch.zeros(self.B, self.L, dtype=torch.long)

    def flat(self, b: int, start: int, n: int) -> range:
        """Flat row indices ``b * L + start + arange(n)`` into a ``(B * L, ...)`` view."""
        return range(b * self.L + start, b * self.L + start + n)

    def rows(self, spans: list[tuple[int, int, int]], device=None) -> Tensor:
        """Flat row indices of ``spans = [(b, start, n)]``, back to back: (sum n,) int64."""
        return torch.tensor([r for b, start, n in spans for r in self.flat(b, start, n)],
                            dtype=torch.long, device=device)

    def put(self, b: int, seg: Segment, emb: Tensor, expert: int = 0) -> None:
        """Place ``emb`` (seg.length, D) on segment ``seg`` of example ``b``."""
        if emb.shape != (seg.length, self.D):
            raise ValueError(f"embedding of {seg.kind} segment has shape {tuple(emb.shape)}, "
                             f"expected ({seg.length}, {self.D})")
        self.put_spans([(b, seg.start, seg.length)], emb, expert)

    def put_spans(self, spans: list[tuple[int, int, int]], emb: Tensor, expert: int = 0) -> None:
        """Place many pieces at once: ``emb`` (sum n, D) holds the pieces of ``spans = [(b, start, n)]``
        back to back. One placement per source tensor keeps the backward graph to one node
        (slicing a piece out of a large tensor per segment costs a full-size zero gradient each)."""
        total = sum(n for _, _, n in spans)
        if emb.shape != (total, self.D):
            raise ValueError(f"embeddings of {len(spans)} pieces have shape {tuple(emb.shape)}, "
                             f"expected ({total}, {self.D})")
        for b, start, n in spans:
            self._rows.extend(self.flat(b, start, n))
            if expert:
                self.experts[b, start: start + n] = expert
        self._parts.append(emb)

    def build(self) -> Packed:
        flat = self.like.new_zeros(self.B * self.L, self.D)
        rows = torch.tensor(self._rows, dtype=torch.long, device=flat.device)
        flat = flat.index_copy(0, rows, torch.cat(self._parts).to(flat.dtype))
        mask, valid = pad_masks(self.masks)
        positions = torch.zeros(self.B, self.L, dtype=torch.long)
        for b, segs in enumerate(self.segments):
            positions[b, : segs[-1].stop] = inference_positions(segs)
        dev = self.like.device
        return Packed(flat.view(self.B, self.L, self.D), mask.to(dev), positions.to(dev),
                      self.experts.to(dev), valid.to(dev), self.segments)
