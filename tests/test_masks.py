"""Masks of the packed passes against an independent statement of
docs/design.md#the-three-packed-passes-and-their-masks.

The expected layouts are written here from the lengths alone: every position gets a label
``(kind, step, offset, text)`` and ``may_read(a, b)`` says, in the words of the design doc, whether
a position labelled ``a`` may read one labelled ``b``. Nothing of :mod:`unildr_lab.masks` is used
to build the expectation; the returned segments are then checked against the same labels.
"""

from __future__ import annotations

from typing import NamedTuple

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from unildr_lab import masks as M


class Label(NamedTuple):
    kind: str
    step: int | None   # 1-based reasoning step; None for input / output
    offset: int        # position inside its own segment
    text: bool         # causal inside its segment
    copy: int = 0      # which noisy draw of its block (diffusion samples); 0 elsewhere


# --- the expected layouts, position by position -------------------------------------------------

def run(kind, n, step=None, text=False, copy=0):
    return [Label(kind, step, o, text, copy) for o in range(n)]


def encoding_labels(step_lengths, Q):
    out = []
    for i, T in enumerate(step_lengths, start=1):
        out += run("teacher", T, i, True) + run("query", Q, i)
    return out


def continuation_labels(x_len, Q, K, target_lengths, target_is_text, y_len, y_text, targets=True):
    out = run("input", x_len, None, True)
    for i in range(1, K + 1):
        if i >= 2 and targets:
            out += run("target", target_lengths[i - 2], i, target_is_text[i - 2])
        out += run("clean", Q, i)
    return out + run("output", y_len, None, y_text)


def reconstruction_labels(x_len, Q, K, target_lengths, target_is_text, y_len, y_text):
    out = run("input", x_len, None, True)
    for i in range(1, K + 1):
        out += run("clean", Q, i) + run("target", target_lengths[i - 1], i, target_is_text[i - 1])
    return out + run("output", y_len, None, y_text)


def diffusion_labels(x_len, Q, K, samples=1):
    out = run("input", x_len, None, True)
    for i in range(1, K + 1):
        for m in range(samples):
            out += run("noisy", Q, i, copy=m)
        out += run("clean", Q, i)
    return out


def inside(a: Label, b: Label) -> bool:
    """a and b in the same segment: causal if text, else everything."""
    return b.offset <= a.offset if a.text else True


def may_read(a: Label, b: Label, pass_: str) -> bool:
    """docs/design.md#the-three-packed-passes-and-their-masks (and the reconstruction docstring),
    one rule per line."""
    same = a.kind == b.kind and a.step == b.step and a.copy == b.copy
    if same:
        return inside(a, b)
    if pass_ == "encoding":
        # teacher i: only itself (above); query i: all of teacher i. Nothing crosses steps.
        return a.kind == "query" and b.kind == "teacher" and a.step == b.step
    if pass_ == "recon" and a.kind == "target":
        return b.kind == "clean" and b.step == a.step  # recon: its own clean block only
    if a.kind == "input":
        return False                                   # x is causal inside itself, reads nothing else
    if b.kind == "input":
        return True                                    # every other stream reads x
    if a.kind == "clean":
        return b.kind == "clean" and b.step <= a.step  # block-causal; never a target, y or noisy
    if a.kind in ("target", "noisy"):
        return b.kind == "clean" and b.step < a.step   # clean prefix only; no other target / noisy
    if a.kind == "output":
        return b.kind == "clean"                       # all clean blocks, no target
    raise AssertionError(a)


def expected_mask(labels, pass_) -> torch.Tensor:
    L = len(labels)
    return torch.tensor([[may_read(labels[i], labels[j], pass_) for j in range(L)] for i in range(L)],
                        dtype=torch.bool)


def expected_segments(labels):
    """(kind, start, stop, step, text) of each maximal run of one segment's labels."""
    out, start = [], 0
    for p in range(1, len(labels) + 1):
        if p == len(labels) or labels[p].offset == 0:
            a = labels[start]
            out.append((a.kind, start, p, a.step, a.text))
            start = p
    return out


def expected_positions(labels, Q):
    """Hand-derived ``inference_positions``: where each token sits in ``[x; z_1; ...; z_K; y]``."""
    x_len = sum(lb.kind == "input" for lb in labels)
    K = sum(lb.kind == "clean" and lb.offset == 0 for lb in labels)
    recon = any(a.kind == "clean" and b.kind == "target" and a.step == b.step
                for a, b in zip(labels, labels[1:], strict=False))
    pos, run_start = [], 0
    for p, lb in enumerate(labels):
        if lb.kind == "teacher" and lb.offset == 0:
            run_start = p                       # each [s_i; q] restarts at 0
        if lb.kind in ("teacher", "query"):
            pos.append(p - run_start)
        elif lb.kind == "input":
            pos.append(lb.offset)
        elif lb.kind == "output":
            pos.append(x_len + Q * K + lb.offset)
        elif lb.kind == "target" and recon:
            pos.append(x_len + Q * lb.step + lb.offset)
        else:                                   # clean i, noisy i, cont target i: clean block i's place
            pos.append(x_len + Q * (lb.step - 1) + lb.offset)
    return torch.tensor(pos, dtype=torch.long)


def closure(mask: torch.Tensor) -> torch.Tensor:
    """Warshall's transitive closure, written out (independent of masks.reachable)."""
    R = mask.clone()
    for k in range(R.shape[0]):
        R = R | (R[:, k:k + 1] & R[k:k + 1, :])
    return R


# --- random layouts -----------------------------------------------------------------------------

lengths = st.integers(1, 4)
queries = st.integers(1, 3)
blocks = st.sampled_from([0, 1, 2, 3, 5])


@st.composite
def encoding_args(draw):
    return draw(st.lists(lengths, min_size=1, max_size=5)), draw(queries)


@st.composite
def stream_args(draw, n_targets):
    """(x_len, Q, K, target_lengths, target_is_text, y_len, y_is_text); n_targets(K) entries."""
    x_len, Q, K = draw(lengths), draw(queries), draw(blocks)
    n = n_targets(K)
    tl = draw(st.lists(lengths, min_size=n, max_size=n))
    tt = draw(st.lists(st.booleans(), min_size=n, max_size=n))
    return x_len, Q, K, tl, tt, draw(lengths), draw(st.booleans())


def as_tuples(segments):
    return [(s.kind, s.start, s.stop, s.step, s.text) for s in segments]


def check_common(mask, segs, labels, pass_, Q):
    L = len(labels)
    assert mask.dtype == torch.bool
    assert mask.shape == (L, L)
    assert bool(mask.diagonal().all())
    assert torch.equal(mask, expected_mask(labels, pass_))
    assert as_tuples(segs) == expected_segments(labels)
    assert segs[0].start == 0 and segs[-1].stop == L
    assert all(a.stop == b.start for a, b in zip(segs, segs[1:], strict=False))  # tiles [0, L)
    assert torch.equal(M.inference_positions(segs), expected_positions(labels, Q))
    if pass_ == "recon":   # a recon target reads x and earlier blocks through its own block
        assert torch.equal(M.reachable(mask), closure(mask))
    else:                  # the other layouts are transitively closed
        assert torch.equal(closure(mask), mask)
        assert torch.equal(M.reachable(mask), mask)


@settings(max_examples=150, deadline=None)
@given(encoding_args())
def test_latent_encoding_mask(args):
    steps, Q = args
    mask, segs = M.latent_encoding_mask(steps, Q)
    check_common(mask, segs, encoding_labels(steps, Q), "encoding", Q)
    assert mask.shape[0] == sum(steps) + len(steps) * Q


@settings(max_examples=150, deadline=None)
@given(stream_args(lambda K: max(K - 1, 0)))
def test_continuation_mask(args):
    mask, segs = M.continuation_mask(*args)
    check_common(mask, segs, continuation_labels(*args), "continuation", args[1])


@settings(max_examples=150, deadline=None)
@given(stream_args(lambda K: K))
def test_reconstruction_mask(args):
    mask, segs = M.reconstruction_mask(*args)
    check_common(mask, segs, reconstruction_labels(*args), "recon", args[1])


@settings(max_examples=100, deadline=None)
@given(stream_args(lambda K: 0))
def test_prefix_mask(args):
    x_len, Q, K, _, _, y_len, y_text = args
    mask, segs = M.prefix_mask(x_len, Q, K, y_len, y_text)
    check_common(mask, segs, continuation_labels(x_len, Q, K, [], [], y_len, y_text, targets=False),
                 "prefix", Q)
    assert [s.kind for s in segs] == ["input", *["clean"] * K, "output"]


@settings(max_examples=100, deadline=None)
@given(lengths, queries, blocks)
def test_diffusion_mask(x_len, Q, K):
    mask, segs = M.diffusion_mask(x_len, Q, K)
    check_common(mask, segs, diffusion_labels(x_len, Q, K), "diffusion", Q)


@settings(max_examples=60, deadline=None)
@given(lengths, queries, blocks, st.integers(2, 4))
def test_diffusion_mask_with_samples(x_len, Q, K, samples):
    """M noisy draws of a block: each reads what the single noisy block reads (x, the clean
    blocks before it, itself), no other draw, and sits at the same inference positions."""
    mask, segs = M.diffusion_mask(x_len, Q, K, samples)
    check_common(mask, segs, diffusion_labels(x_len, Q, K, samples), "diffusion", Q)
    assert mask.shape[0] == x_len + K * Q * (samples + 1)


@pytest.mark.parametrize("K", [0, 1, 4])
def test_zero_one_many_blocks(K):
    """n_blocks = 0 gives [x; y] (continuation) and [x] (diffusion); many blocks keep the order."""
    mask, segs = M.continuation_mask(2, 2, K, [1] * max(K - 1, 0), [True] * max(K - 1, 0), 3, True)
    expected = ["input", *(["clean"] if K else []), *["target", "clean"] * max(K - 1, 0), "output"]
    assert [s.kind for s in segs] == expected
    assert segs[0].step is None and segs[-1].step is None
    assert [s.step for s in segs if s.kind == "clean"] == list(range(1, K + 1))
    assert [s.step for s in segs if s.kind == "target"] == list(range(2, K + 1))
    assert mask.shape[0] == 2 + 2 * K + max(K - 1, 0) + 3
    _, dsegs = M.diffusion_mask(2, 2, K)
    assert [s.kind for s in dsegs] == ["input"] + ["noisy", "clean"] * K


# --- hand-written pictures, one per pass --------------------------------------------------------

def picture(rows: str) -> torch.Tensor:
    return torch.tensor([[c == "1" for c in r.split()] for r in rows.strip().splitlines()])


def test_encoding_picture():
    # [s_1 (2 tokens); q q; s_2 (1 token); q q]
    mask, _ = M.latent_encoding_mask([2, 1], 2)
    assert torch.equal(mask, picture("""
        1 0 0 0 0 0 0
        1 1 0 0 0 0 0
        1 1 1 1 0 0 0
        1 1 1 1 0 0 0
        0 0 0 0 1 0 0
        0 0 0 0 1 1 1
        0 0 0 0 1 1 1"""))


def test_continuation_picture():
    # [x; z_1* z_1*; s_2 (text, 2); z_2* z_2*; y (continuous, 2)]
    mask, _ = M.continuation_mask(1, 2, 2, [2], [True], 2, False)
    assert torch.equal(mask, picture("""
        1 0 0 0 0 0 0 0 0
        1 1 1 0 0 0 0 0 0
        1 1 1 0 0 0 0 0 0
        1 1 1 1 0 0 0 0 0
        1 1 1 1 1 0 0 0 0
        1 1 1 0 0 1 1 0 0
        1 1 1 0 0 1 1 0 0
        1 1 1 0 0 1 1 1 1
        1 1 1 0 0 1 1 1 1"""))
    # a continuous target stream is bidirectional inside: [x x; z_1*; s_2 (cont, 2); z_2*; y (text)]
    mask, _ = M.continuation_mask(2, 1, 2, [2], [False], 1, True)
    assert torch.equal(mask, picture("""
        1 0 0 0 0 0 0
        1 1 0 0 0 0 0
        1 1 1 0 0 0 0
        1 1 1 1 1 0 0
        1 1 1 1 1 0 0
        1 1 1 0 0 1 0
        1 1 1 0 0 1 1"""))


def test_reconstruction_picture():
    # [x; z_1*; s_1 (text, 1); z_2*; s_2 (cont, 2); y (text, 1)]
    mask, _ = M.reconstruction_mask(1, 1, 2, [1, 2], [True, False], 1, True)
    assert torch.equal(mask, picture("""
        1 0 0 0 0 0 0
        1 1 0 0 0 0 0
        0 1 1 0 0 0 0
        1 1 0 1 0 0 0
        0 0 0 1 1 1 0
        0 0 0 1 1 1 0
        1 1 0 1 0 0 1"""))


def test_prefix_picture():
    # [x x; z_1 z_1; y y (text)]
    mask, _ = M.prefix_mask(2, 2, 1, 2, True)
    assert torch.equal(mask, picture("""
        1 0 0 0 0 0
        1 1 0 0 0 0
        1 1 1 1 0 0
        1 1 1 1 0 0
        1 1 1 1 1 0
        1 1 1 1 1 1"""))


def test_diffusion_picture():
    # [x; z_1^t z_1^t; z_1* z_1*; z_2^t z_2^t; z_2* z_2*]
    mask, _ = M.diffusion_mask(1, 2, 2)
    assert torch.equal(mask, picture("""
        1 0 0 0 0 0 0 0 0
        1 1 1 0 0 0 0 0 0
        1 1 1 0 0 0 0 0 0
        1 0 0 1 1 0 0 0 0
        1 0 0 1 1 0 0 0 0
        1 0 0 1 1 1 1 0 0
        1 0 0 1 1 1 1 0 0
        1 0 0 1 1 0 0 1 1
        1 0 0 1 1 0 0 1 1"""))


def test_positions_picture():
    """inference_positions on small layouts, written out by hand."""
    _, segs = M.latent_encoding_mask([2, 1], 2)
    assert M.inference_positions(segs).tolist() == [0, 1, 2, 3, 0, 1, 2]
    # [x; z_1*(2); s_2 (3); z_2*(2); y (2)] with x_len 1: s_2 sits where z_2 will
    _, segs = M.continuation_mask(1, 2, 2, [3], [True], 2, True)
    assert M.inference_positions(segs).tolist() == [0, 1, 2, 3, 4, 5, 3, 4, 5, 6]
    _, segs = M.diffusion_mask(1, 2, 2)
    assert M.inference_positions(segs).tolist() == [0, 1, 2, 1, 2, 3, 4, 3, 4]
    _, segs = M.reconstruction_mask(1, 1, 2, [1, 2], [True, False], 1, True)
    assert M.inference_positions(segs).tolist() == [0, 1, 2, 2, 3, 4, 3]


# --- batching -----------------------------------------------------------------------------------

@settings(max_examples=50, deadline=None)
@given(st.lists(encoding_args(), min_size=1, max_size=4))
def test_pad_masks(batch):
    ms = [M.latent_encoding_mask(steps, Q)[0] for steps, Q in batch]
    out, valid = M.pad_masks(ms)
    L = max(m.shape[0] for m in ms)
    assert out.shape == (len(ms), L, L) and out.dtype == torch.bool
    assert valid.shape == (len(ms), L) and valid.dtype == torch.bool
    for b, m in enumerate(ms):
        n = m.shape[0]
        assert torch.equal(out[b, :n, :n], m)
        assert valid[b].tolist() == [True] * n + [False] * (L - n)
        assert not bool(out[b, :, n:][: n].any())                  # nobody real reads padding
        assert not bool(out[b, n:, :n].any())                      # padding reads no real row
        assert torch.equal(out[b, n:, n:], torch.eye(L - n, dtype=torch.bool))  # only itself


def test_masks_are_fresh_tensors():
    """Returned masks are copies: writing into one does not change the next call's."""
    a, _ = M.diffusion_mask(2, 2, 2)
    a.fill_(False)
    b, _ = M.diffusion_mask(2, 2, 2)
    assert bool(b.diagonal().all())


def test_segments_are_fresh_lists():
    # lengths outside the random strategies, and the cache repaired, so no other test is hit
    _, segs = M.diffusion_mask(7, 5, 1)
    last = segs.pop()
    try:
        _, again = M.diffusion_mask(7, 5, 1)
        assert len(again) == 3
    finally:
        if len(segs) == 2:
            segs.append(last)


# --- bad arguments ------------------------------------------------------------------------------

BAD = [
    (lambda: M.latent_encoding_mask([2, 3], 0), "n_query"),
    (lambda: M.latent_encoding_mask([], 2), "step_lengths"),
    (lambda: M.latent_encoding_mask([2, 0], 2), "step_lengths[1]"),
    (lambda: M.latent_encoding_mask([-1], 2), "step_lengths[0]"),
    (lambda: M.continuation_mask(0, 2, 1, [], [], 1, True), "x_len"),
    (lambda: M.continuation_mask(-2, 2, 1, [], [], 1, True), "x_len"),
    (lambda: M.continuation_mask(2, 0, 1, [], [], 1, True), "n_query"),
    (lambda: M.continuation_mask(2, 2, -1, [], [], 1, True), "n_blocks"),
    (lambda: M.continuation_mask(2, 2, 1, [], [], 0, True), "y_len"),
    (lambda: M.continuation_mask(2, 2, 3, [1], [True], 1, True), "target_lengths"),
    (lambda: M.continuation_mask(2, 2, 3, [1, 1], [True], 1, True), "target_is_text"),
    (lambda: M.continuation_mask(2, 2, 2, [0], [True], 1, True), "target_lengths[0]"),
    (lambda: M.reconstruction_mask(2, 2, 2, [1], [True], 1, True), "target_lengths"),
    (lambda: M.reconstruction_mask(2, 2, 2, [1, 1], [True, True, False], 1, True), "target_is_text"),
    (lambda: M.prefix_mask(2, 0, 1, 1, True), "n_query"),
    (lambda: M.prefix_mask(2, 1, 1, -3, True), "y_len"),
    (lambda: M.diffusion_mask(0, 2, 1), "x_len"),
    (lambda: M.diffusion_mask(2, -1, 1), "n_query"),
    (lambda: M.diffusion_mask(2, 2, -1), "n_blocks"),
    (lambda: M.diffusion_mask(2, 2, 1.5), "n_blocks"),
    (lambda: M.diffusion_mask(2, 2, 1, 0), "samples"),
]


@pytest.mark.parametrize("call,name", BAD, ids=[f"{i}-{n}" for i, (_, n) in enumerate(BAD)])
def test_bad_arguments(call, name):
    with pytest.raises(ValueError) as info:
        call()
    assert str(info.value).startswith(name)


def test_segment_validation():
    with pytest.raises(ValueError, match="kind"):
        M.Segment("thought", 0, 2)
    with pytest.raises(ValueError, match="start < stop"):
        M.Segment("input", 2, 2)


@settings(max_examples=100, deadline=None)
@given(stream_args(lambda K: max(K - 1, 0)), st.integers(1, 3), st.booleans())
def test_two_passes_share_one_input(args, samples, recon):
    """``packing.share_input``: one layout ``[first; second without x]`` in which each pass's
    tokens read exactly what they read in their own layout (the second's read the first's x
    where they read their own), no token reads the other pass, and positions are kept."""
    from unildr_lab.packing import share_input

    x_len, Q, K, tl, tt, y_len, y_text = args
    first = (M.reconstruction_mask(x_len, Q, K, [*tl, 1][:K], [*tt, False][:K], y_len, y_text) if recon
             else M.continuation_mask(*args))
    second = M.diffusion_mask(x_len, Q, K, samples)
    mask, segs1, segs2, pos = share_input(first, second)
    n1, n2 = first[0].shape[0], second[0].shape[0]
    L = n1 + n2 - x_len
    assert mask.shape == (L, L)
    assert torch.equal(mask[:n1, :n1], first[0])
    of_second = [*range(x_len), *range(n1, L)]               # the second pass's tokens, in order
    assert torch.equal(mask[of_second][:, of_second], second[0])
    assert not mask[:n1, n1:].any() and not mask[n1:, x_len:n1].any()
    assert as_tuples(segs1) == as_tuples(first[1])
    assert as_tuples(segs2) == [(k, a + n1 - x_len, b + n1 - x_len, s, t)
                                for k, a, b, s, t in as_tuples(second[1])[1:]]
    assert segs2 == () or (segs2[0].start == n1 and segs2[-1].stop == L)
    assert torch.equal(pos, torch.cat((M.inference_positions(first[1]),
                                       M.inference_positions(second[1])[x_len:])))


def test_sharing_an_input_needs_the_same_x_read_alone():
    from unildr_lab.packing import share_input

    cont = M.continuation_mask(3, 1, 2, [2], [False], 2, False)
    with pytest.raises(ValueError, match="same input segment"):
        share_input(cont, M.diffusion_mask(4, 1, 2))
    with pytest.raises(ValueError, match="same input segment"):
        share_input(M.latent_encoding_mask([3], 1), M.diffusion_mask(3, 1, 2))
    reads_on = (cont[0].clone(), cont[1])
    reads_on[0][1, 4] = True                                  # x row 1 reads a later token
    with pytest.raises(ValueError, match="x to read x alone"):
        share_input(reads_on, M.diffusion_mask(3, 1, 2))
    bidirectional = (cont[0].clone(), cont[1])
    bidirectional[0][0, 2] = True                             # x no longer causal here only
    with pytest.raises(ValueError, match="the same way"):
        share_input(bidirectional, M.diffusion_mask(3, 1, 2))
