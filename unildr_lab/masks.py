"""Packed layouts and attention masks of the three training passes (paper App. A.1).

The rules in the kit's words: docs/design.md#the-three-packed-passes-and-their-masks.

Convention (docs/design.md#conventions): a mask is a ``torch.bool`` tensor ``[L, L]`` and
``mask[i, j]`` is True iff position ``i`` may read position ``j`` (rows attend to
columns). The diagonal is always True, so no row is empty.

Each public function returns ``(mask, segments)``: the mask and the list of
:class:`Segment` that tile ``[0, L)`` in packed order. The layouts are pure
functions of the lengths; the model composes them. Every rule below is a
statement about *segments*: a row reads either all of another segment or none
of it, and inside its own segment it reads causally (text) or everything
(continuous blocks, learned placeholders, action queries).

Latent encoding   ``[s_1; q; s_2; q; ...; s_K; q]``
    teacher i: causal inside itself; query i: teacher i and query i. Nothing crosses steps.
Continuation      ``[x; z_1*; s_2; z_2*; ...; s_K; z_K*; y]``
    x causal; clean i: x, clean <= i; target i: x, clean < i;
    y: x, all clean. No clean block reads a target or y; targets never read each other.
Diffusion         ``[x; z_1^t; z_1*; ...; z_K^t; z_K*]``
    noisy i: x, clean < i, itself; clean i: x, clean <= i; nobody else reads a noisy block.
Reconstruction    ``[x; z_1*; s_1; ...; z_K*; s_K; y]`` (the ``recon`` ablation, App. B.3)
    like continuation, but target i reads only its own clean block i.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import torch
from torch import Tensor

KINDS = ("input", "teacher", "query", "clean", "noisy", "target", "output")


@dataclass(frozen=True)
class Segment:
    """A contiguous run of packed positions ``[start, stop)``.

    kind: one of KINDS. step: 1-based reasoning step, None for input/output.
    text: True if the segment is text (causal inside), False if bidirectional inside.
    """

    kind: str
    start: int
    stop: int
    step: int | None = None
    text: bool = False

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(f"Segment.kind must be one of {KINDS}, got {self.kind!r}")
        if not 0 <= self.start < self.stop:
            raise ValueError(f"Segment needs 0 <= start < stop, got [{self.start}, {self.stop})")

    @property
    def length(self) -> int:
        return self.stop - self.start

    @property
    def slice(self) -> slice:
        return slice(self.start, self.stop)


# --- argument checks -------------------------------------------------------------------------

def _positive(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")
    return value


def _non_negative(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    return value


def _lengths(name: str, values, expected: int) -> tuple[int, ...]:
    values = tuple(values)
    if len(values) != expected:
        raise ValueError(f"{name} must have {expected} entries, got {len(values)}")
    for j, v in enumerate(values):
        _positive(f"{name}[{j}]", v)
    return values


def _flags(name: str, values, expected: int) -> tuple[bool, ...]:
    values = tuple(bool(v) for v in values)
    if len(values) != expected:
        raise ValueError(f"{name} must have {expected} entries, got {len(values)}")
    return values


# --- the generic builder ---------------------------------------------------------------------

def _build(segments: list[Segment], reads: list[tuple[int, ...]]) -> Tensor:
    """Fill a mask from segment-level rules.

    reads[k] lists the indices of the segments that segment k reads in full;
    inside itself segment k reads causally if ``text`` else fully.
    """
    L = segments[-1].stop
    mask = torch.zeros(L, L, dtype=torch.bool)
    for k, seg in enumerate(segments):
        for r in reads[k]:
            mask[seg.slice, segments[r].slice] = True
        n = seg.length
        own = torch.ones(n, n, dtype=torch.bool)
        mask[seg.slice, seg.slice] = torch.tril(own) if seg.text else own
    return mask


class _Layout:
    """Appends segments left to right and records what each one reads."""

    def __init__(self):
        self.segments: list[Segment] = []
        self.reads: list[tuple[int, ...]] = []
        self.cursor = 0

    def add(self, kind: str, length: int, reads=(), step=None, text=False) -> int:
        self.segments.append(Segment(kind, self.cursor, self.cursor + length, step, text))
        self.reads.append(tuple(reads))
        self.cursor += length
        return len(self.segments) - 1

    def build(self) -> tuple[Tensor, tuple[Segment, ...]]:
        return _build(self.segments, self.reads), tuple(self.segments)


# --- the three passes ------------------------------------------------------------------------

@lru_cache(maxsize=4096)
def _encoding(step_lengths: tuple[int, ...], n_query: int):
    lay = _Layout()
    for i, n in enumerate(step_lengths, start=1):
        t = lay.add("teacher", n, step=i, text=True)
        lay.add("query", n_query, reads=(t,), step=i)
    return lay.build()


def latent_encoding_mask(step_lengths, n_query: int) -> tuple[Tensor, list[Segment]]:
    """Mask of the latent-encoding pass ``[s_1; q; ...; s_K; q]``; ``L = sum(T_i) + K * Q``."""
    _positive("n_query", n_query)
    steps = tuple(step_lengths)
    if not steps:
        raise ValueError("step_lengths must hold at least one step")
    steps = _lengths("step_lengths", steps, len(steps))
    mask, segs = _encoding(steps, n_query)
    return mask.clone(), list(segs)


@lru_cache(maxsize=4096)
def _continuation(x_len, n_query, n_blocks, target_lengths, target_is_text, y_len, y_is_text,
                  targets: str):
    lay = _Layout()
    x = lay.add("input", x_len, text=True)
    clean: list[int] = []
    for i in range(1, n_blocks + 1):
        if targets == "own":               # recon: target i follows clean i and reads only it
            c = lay.add("clean", n_query, reads=(x, *clean), step=i)
            clean.append(c)
            lay.add("target", target_lengths[i - 1], reads=(c,), step=i,
                    text=target_is_text[i - 1])
        else:                              # cont: target i precedes clean i and reads x, clean < i
            if i >= 2 and targets == "next":
                lay.add("target", target_lengths[i - 2], reads=(x, *clean), step=i,
                        text=target_is_text[i - 2])
            clean.append(lay.add("clean", n_query, reads=(x, *clean), step=i))
    lay.add("output", y_len, reads=(x, *clean), text=y_is_text)
    return lay.build()


def _check_continuation(x_len, n_query, n_blocks, target_lengths, target_is_text, y_len, n_targets):
    _positive("x_len", x_len)
    _positive("n_query", n_query)
    _non_negative("n_blocks", n_blocks)
    _positive("y_len", y_len)
    return (_lengths("target_lengths", target_lengths, n_targets),
            _flags("target_is_text", target_is_text, n_targets))


def continuation_mask(x_len: int, n_query: int, n_blocks: int, target_lengths, target_is_text,
                      y_len: int, y_is_text: bool) -> tuple[Tensor, list[Segment]]:
    """Mask of the continuation pass ``[x; z_1*; s_2; z_2*; ...; s_K; z_K*; y]``.

    ``target_lengths[j]`` / ``target_is_text[j]`` describe the target stream of step ``j + 2``;
    both have ``max(n_blocks - 1, 0)`` entries. ``n_blocks = 0`` gives ``[x; y]``.
    """
    tl, tt = _check_continuation(x_len, n_query, n_blocks, target_lengths, target_is_text, y_len,
                                 max(n_blocks - 1, 0))
    mask, segs = _continuation(x_len, n_query, n_blocks, tl, tt, y_len, bool(y_is_text), "next")
    return mask.clone(), list(segs)


def reconstruction_mask(x_len: int, n_query: int, n_blocks: int, target_lengths, target_is_text,
                        y_len: int, y_is_text: bool) -> tuple[Tensor, list[Segment]]:
    """Mask of the reconstruction pass ``[x; z_1*; s_1; ...; z_K*; s_K; y]`` (recon ablation).

    Target stream i reconstructs step i's own features from clean block i alone;
    ``target_lengths`` / ``target_is_text`` have ``n_blocks`` entries.
    """
    tl, tt = _check_continuation(x_len, n_query, n_blocks, target_lengths, target_is_text, y_len,
                                 n_blocks)
    mask, segs = _continuation(x_len, n_query, n_blocks, tl, tt, y_len, bool(y_is_text), "own")
    return mask.clone(), list(segs)


def prefix_mask(x_len: int, n_query: int, n_blocks: int, y_len: int,
                y_is_text: bool) -> tuple[Tensor, list[Segment]]:
    """Mask of the inference sequence ``[x; z_1; ...; z_K; y]``: the continuation layout with
    no target streams (used to decode an output from a given chain, and by ``frozen``)."""
    _check_continuation(x_len, n_query, n_blocks, (), (), y_len, 0)
    mask, segs = _continuation(x_len, n_query, n_blocks, (), (), y_len, bool(y_is_text), "none")
    return mask.clone(), list(segs)


@lru_cache(maxsize=4096)
def _diffusion(x_len, n_query, n_blocks, samples):
    lay = _Layout()
    x = lay.add("input", x_len, text=True)
    clean: list[int] = []
    for i in range(1, n_blocks + 1):
        for _ in range(samples):
            lay.add("noisy", n_query, reads=(x, *clean), step=i)
        clean.append(lay.add("clean", n_query, reads=(x, *clean), step=i))
    return lay.build()


def diffusion_mask(x_len: int, n_query: int, n_blocks: int,
                   samples: int = 1) -> tuple[Tensor, list[Segment]]:
    """Mask of the diffusion pass ``[x; z_1^t; z_1*; ...; z_K^t; z_K*]``.

    ``samples = M > 1`` puts M noisy copies of every block before its clean one,
    ``[x; z_1^t1; ..; z_1^tM; z_1*; ...]``: each copy reads exactly what the single noisy block
    reads (x, the clean blocks before it, itself) and no other copy, so each is one more
    independent draw of the flow loss for the price of Q tokens (``UniLaDiRConfig.diffusion_samples``).
    """
    _positive("x_len", x_len)
    _positive("n_query", n_query)
    _non_negative("n_blocks", n_blocks)
    _positive("samples", samples)
    mask, segs = _diffusion(x_len, n_query, n_blocks, samples)
    return mask.clone(), list(segs)


# --- positions and batching ------------------------------------------------------------------

def inference_positions(segments: list[Segment], x_len: int | None = None) -> Tensor:
    """Position id of every packed token: where it would sit in the inference sequence.

    At inference the sequence is ``[x; z_1; ...; z_K; y]``. A clean block keeps its place,
    a noisy block or target stream of step i takes the place clean block i will occupy
    (so it sees the same relative offsets to its prefix as at generation time), and y follows
    the last block. In the encoding pass every ``[s_i; q]`` pair starts again at 0, so a step
    is encoded the same way whatever else is packed beside it. Returns ``(L,)`` int64.
    """
    L = segments[-1].stop
    pos = torch.empty(L, dtype=torch.long)
    if segments[0].kind == "teacher":
        start = 0
        for seg in segments:
            if seg.kind == "teacher":
                start = 0
            pos[seg.slice] = torch.arange(start, start + seg.length)
            start += seg.length
        return pos
    xl = segments[0].length if x_len is None else x_len
    q = next((s.length for s in segments if s.kind in ("clean", "noisy")), 0)
    for seg in segments:
        if seg.kind == "input":
            base = 0
        elif seg.kind == "output":
            base = xl + q * sum(s.kind == "clean" for s in segments)
        elif seg.kind == "target" and _follows_own_clean(segments, seg):
            base = xl + q * seg.step      # recon: the stream sits right after its clean block
        else:
            base = xl + q * (seg.step - 1)
        pos[seg.slice] = torch.arange(base, base + seg.length)
    return pos


def _follows_own_clean(segments: list[Segment], seg: Segment) -> bool:
    prev = [s for s in segments if s.stop == seg.start]
    return bool(prev) and prev[0].kind == "clean" and prev[0].step == seg.step


def pad_masks(masks: list[Tensor]) -> tuple[Tensor, Tensor]:
    """Stack per-example masks ``[L_b, L_b]`` into ``(B, L, L)``, ``L = max L_b``.

    Padded rows read only themselves and no row reads a padded column, so padding
    never changes a real row. Returns ``(mask (B, L, L), valid (B, L))``.
    """
    L = max(m.shape[0] for m in masks)
    out = torch.eye(L, dtype=torch.bool).repeat(len(masks), 1, 1)  # (B, L, L)
    valid = torch.zeros(len(masks), L, dtype=torch.bool)              # (B, L)
    for b, m in enumerate(masks):
        n = m.shape[0]
        out[b, :n, :n] = m
        valid[b, :n] = True
    return out, valid


def reachable(mask: Tensor) -> Tensor:
    """Transitive closure of ``mask`` (what a row can reach through any number of layers)."""
    reach = mask.clone()
    while True:
        nxt = (reach.float() @ reach.float() > 0) | reach
        if torch.equal(nxt, reach):
            return reach
        reach = nxt
