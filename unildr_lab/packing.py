"""Assembling packed batches: per-example layouts -> one ``(R, L, D)`` tensor of rows.

Each example of a batch has its own layout (its own K and segment lengths). The model
computes the embeddings of every segment (batched by source), *puts* them on a
:class:`Canvas` at ``(example, start)``, and the canvas lays them out in rows, together with
the masks, the inference position ids and the expert ids of a mixture-of-transformers.

Rows: with ``pack=True`` (training) several short examples share a row of length
``L = max L_b`` (first fit, longest first) and the row's mask is block-diagonal: each
example's own mask on its block, nothing across blocks, padding reads only itself. A token
sees exactly what it sees alone, at the same position ids, so the pass computes the same
function of each example; the backbone just processes fewer padding tokens (chains of different
lengths leave much of a one-example-per-row batch as padding). ``pack=False``: one example per row.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import torch
from torch import Tensor

from .masks import Segment, inference_positions


@dataclass
class Packed:
    """One packed pass. embeds (R, L, D); mask (R, L, L); positions, experts, valid (R, L).

    ``segments[b]`` is example b's layout; it starts at ``(row[b], offset[b])``."""

    embeds: Tensor
    mask: Tensor
    positions: Tensor
    experts: Tensor
    valid: Tensor
    segments: list[tuple[Segment, ...]]
    row: list[int]
    offset: list[int]

    @property
    def length(self) -> int:
        return int(self.embeds.shape[1])


def first_fit(lengths: list[int], capacity: int) -> tuple[list[int], list[int]]:
    """Place items of ``lengths`` in rows of ``capacity``: longest first, each in the first row
    with room. Returns ``(row, offset)`` of every item, in the order given."""
    if max(lengths) > capacity:
        raise ValueError(f"an example of {max(lengths)} tokens does not fit a row of {capacity}")
    row, offset = [0] * len(lengths), [0] * len(lengths)
    fill: list[int] = []
    for b in sorted(range(len(lengths)), key=lambda j: -lengths[j]):     # stable: ties keep order
        r = next((r for r, used in enumerate(fill) if used + lengths[b] <= capacity), len(fill))
        if r == len(fill):
            fill.append(0)
        row[b], offset[b] = r, fill[r]
        fill[r] += lengths[b]
    return row, offset


@lru_cache(maxsize=4096)
def _positions(segments: tuple[Segment, ...]) -> Tensor:
    return inference_positions(list(segments))


class Canvas:
    def __init__(self, layouts: list[tuple[Tensor, list[Segment]]], hidden: int,
                 like: Tensor, pack: bool = True, positions: list[Tensor] | None = None):
        """``positions[b]`` (L_b,): example b's position ids, where its segments alone do not
        say them (a :func:`share_input` layout); None: the inference positions of the segments."""
        self.masks = [m for m, _ in layouts]
        self.segments = [tuple(s) for _, s in layouts]
        self.positions = positions
        lengths = [m.shape[0] for m in self.masks]
        self.L = max(lengths)
        if pack:
            self.row, self.offset = first_fit(lengths, self.L)
        else:
            self.row, self.offset = list(range(len(lengths))), [0] * len(lengths)
        self.R = max(self.row) + 1
        self.B = len(layouts)
        self.D = hidden
        self.like = like
        self._rows: list[int] = []
        self._parts: list[Tensor] = []
        self.experts = torch.zeros(self.R, self.L, dtype=torch.long)

    def flat(self, b: int, start: int, n: int) -> range:
        """Flat row indices of positions ``start .. start + n - 1`` of example b in the
        ``(R * L, ...)`` view of the rows."""
        first = self.row[b] * self.L + self.offset[b] + start
        return range(first, first + n)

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
        experts = self.experts.view(-1)
        for b, start, n in spans:
            rows = self.flat(b, start, n)
            self._rows.extend(rows)
            if expert:
                experts[rows.start: rows.stop] = expert
        self._parts.append(emb)

    def build(self) -> Packed:
        R, L = self.R, self.L
        flat = self.like.new_zeros(R * L, self.D)
        rows = torch.tensor(self._rows, dtype=torch.long, device=flat.device)
        flat = flat.index_copy(0, rows, torch.cat(self._parts).to(flat.dtype))
        mask = torch.eye(L, dtype=torch.bool).repeat(R, 1, 1)       # padding reads only itself
        valid = torch.zeros(R, L, dtype=torch.bool)
        positions = torch.zeros(R, L, dtype=torch.long)
        for b, (m, segs, r, o) in enumerate(zip(self.masks, self.segments, self.row, self.offset,
                                                strict=True)):
            n = m.shape[0]
            mask[r, o: o + n, o: o + n] = m
            valid[r, o: o + n] = True
            positions[r, o: o + n] = _positions(segs) if self.positions is None else self.positions[b]
        dev = self.like.device
        return Packed(flat.view(R, L, self.D), mask.to(dev), positions.to(dev),
                      self.experts.to(dev), valid.to(dev), self.segments, self.row, self.offset)


def share_input(first: tuple[Tensor, list[Segment]], second: tuple[Tensor, list[Segment]]
                ) -> tuple[Tensor, tuple[Segment, ...], tuple[Segment, ...], Tensor]:
    """One layout for two passes of one example that start with the same input x, held once.

    ``first`` and ``second`` are ``(mask, segments)`` of two passes whose first segment is x and
    in which x reads x alone, the same way: then x's hidden states are the same in both passes,
    and one copy can serve both (``docs/design.md#positions-packing-and-the-joint-loss``). The
    layout is ``[first; second without x]``: the first pass's rows read what they read; the
    second's read x where they read their own x, and their own segments; no row of one pass
    reads the other's. Returns ``(mask (L, L), first's segments, second's segments without x
    and shifted past the first, positions (L,))``, ``L = L_1 + L_2 - len(x)``.
    """
    (m1, s1), (m2, s2) = first, second
    key = (tuple(s1), tuple(s2))
    hit = _shared.get(key)
    if hit is not None and torch.equal(hit[0], m1) and torch.equal(hit[1], m2):
        mask, segs1, moved, positions = hit[2]
        return mask.clone(), segs1, moved, positions.clone()
    out = _share_input(m1, s1, m2, s2)
    if len(_shared) < 4096:        # layouts are functions of a few lengths: few distinct ones
        _shared[key] = (m1.clone(), m2.clone(), out)
    return out[0].clone(), out[1], out[2], out[3].clone()


_shared: dict = {}     # (segments of both) -> (both masks, share_input's result)


def _share_input(m1: Tensor, s1, m2: Tensor, s2):
    x = s1[0].length
    if s1[0].kind != "input" or s2[0].kind != "input" or s2[0].length != x:
        raise ValueError("share_input needs two layouts that start with the same input segment")
    if m1[:x, x:].any() or m2[:x, x:].any() or not torch.equal(m1[:x, :x], m2[:x, :x]):
        raise ValueError("share_input needs x to read x alone, the same way, in both layouts")
    n1, n2 = m1.shape[0], m2.shape[0]
    L = n1 + n2 - x
    mask = torch.zeros(L, L, dtype=torch.bool)
    mask[:n1, :n1] = m1
    mask[n1:, :x] = m2[x:, :x]
    mask[n1:, n1:] = m2[x:, x:]
    shift = n1 - x
    moved = tuple(Segment(s.kind, s.start + shift, s.stop + shift, s.step, s.text) for s in s2[1:])
    positions = torch.cat((_positions(tuple(s1)), _positions(tuple(s2))[x:]))
    return mask, tuple(s1), moved, positions
