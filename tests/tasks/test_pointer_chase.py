"""The ``pointer-chase`` toy (docs/design.md#toy-tasks): deterministic, training and held-out data never meet,
the teacher chain (start cell then one cell per hop, text and image alternating) says what the
puzzle says, and the frozen encoder's read-out of a rendered grid is exact."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from unildr_lab.seeds import HELD_OUT_SEED
from unildr_lab.tasks import get_task
from unildr_lab.tasks.pointer_chase import (
    DIM,
    HELD_OUT_EVERY,
    PALETTE,
    FrozenPatchEncoder,
    PointerChase,
    PointerChaseConfig,
    Puzzle,
    cell_word,
    held_out_grid,
    make_puzzle,
    render,
)


@pytest.fixture(scope="module")
def task() -> PointerChase:
    return PointerChase()


def key(ex) -> tuple:
    """A puzzle's identity: colours, pointers, start and hop count."""
    p = ex.meta["puzzle"]
    return (p.colours.tobytes(), p.pointers.tobytes(), tuple(p.start), p.hops)


def raw_features(cfg: PointerChaseConfig, puzzle: Puzzle, highlight=None) -> torch.Tensor:
    """What the encoder should read from ``render(cfg, puzzle, highlight)``, built from the puzzle:
    per cell [colour one-hot (C); target cell code (2G); own cell code (2G); lit], a cell code being
    the one-hot of its row then the one-hot of its column, the colour and target zero for a cell
    greyed out by the highlight of another. (G*G, raw)"""
    G, C = cfg.grid, cfg.n_colours

    def code(r, c):
        return np.concatenate([np.eye(G)[r], np.eye(G)[c]])

    rows = []
    for r in range(G):
        for c in range(G):
            seen = highlight is None or (r, c) == tuple(highlight)
            colour, target, own = np.zeros(C), np.zeros(2 * G), code(r, c)
            if seen:
                colour[puzzle.colours[r, c]] = 1
                target = code(*puzzle.pointers[r, c])
            lit = [float(highlight is not None and (r, c) == tuple(highlight))]
            rows.append(np.concatenate([colour, target, own, lit]))
    return torch.tensor(np.stack(rows), dtype=torch.float32)


def read_out(enc: FrozenPatchEncoder, feats: torch.Tensor) -> torch.Tensor:
    """Undo the rotation: its rows are orthogonal with squared norm F / raw."""
    raw, F = enc.rotation.shape
    return feats @ enc.rotation.T * (raw / F)


def read_out_bound(enc: FrozenPatchEncoder, *wants: torch.Tensor) -> torch.Tensor:
    """Elementwise bound on |read_out(enc, X) - sum(+-want)| for X the encoder's tokens of
    ``wants`` (their raw features), or their difference: float32 roundoff and the rotation's own
    defect, not one processor's numbers. The tokens are ``fl(w @ R)`` (a sum of raw terms) and
    their difference adds one rounding: |X - w R| <= g(raw + 1) |w| |R|, with g(n) = n u / (1 - n u)
    (u = 2^-24). ``read_out`` sums F terms and scales by s = raw / F (itself rounded): another
    g(F + 2) |X| |R^T| s. The rotation R (a float32 QR, which each LAPACK rounds its own way) is
    orthogonal only to E = |R R^T s - I|, measured here in float64 (its products are exact
    there): + |w| E. (|w| is sum |want|.) With ~6 ones per row this is ~1.5e-5."""
    R = enc.rotation.double()
    raw, F = R.shape
    s = raw / F
    u = 2.0 ** -24
    g = lambda n: n * u / (1 - n * u)           # noqa: E731
    w = sum(x.double().abs() for x in wants)
    E = (R @ R.T * s - torch.eye(raw, dtype=torch.float64)).abs()
    through = w @ R.abs() @ R.abs().T * s
    return (g(raw + 1) + g(F + 2) * (1 + g(raw + 1))) * through + w @ E


def assert_within(got: torch.Tensor, want: torch.Tensor, bound: torch.Tensor) -> None:
    err = (got.double() - want.double()).abs()
    assert (err <= bound).all(), f"error {float(err.max()):.3g} above its bound at {int((err > bound).sum())}"


# --- determinism and data streams ---------------------------------------------------------------

def test_same_seed_same_examples_other_seed_other_examples(task):
    a, b, c = task.sample(20, seed=3), task.sample(20, seed=3), task.sample(20, seed=4)
    assert [key(e) for e in a] == [key(e) for e in b]
    for ea, eb in zip(a, b, strict=True):
        assert all(torch.equal(p.data, q.data) for p, q in zip(ea.inputs, eb.inputs, strict=True))
        assert all(torch.equal(s.features, t.features) for s, t in zip(ea.steps, eb.steps, strict=True))
        assert torch.equal(ea.output.data, eb.output.data)
    assert sum(key(x) == key(y) for x, y in zip(a, c, strict=True)) == 0
    assert [key(e) for e in task.batch(2, 8, seed=0)] == [key(e) for e in PointerChase().batch(2, 8, seed=0)]
    assert key(task.batch(2, 8, seed=0)[0]) != key(task.batch(3, 8, seed=0)[0])
    assert key(task.batch(2, 8, seed=0)[0]) != key(task.batch(2, 8, seed=1)[0])


def test_the_encoder_is_the_same_for_the_same_seed():
    a, b = FrozenPatchEncoder(PointerChaseConfig()), FrozenPatchEncoder(PointerChaseConfig())
    c = FrozenPatchEncoder(PointerChaseConfig(encoder_seed=7))
    assert torch.equal(a.rotation, b.rotation) and not torch.equal(a.rotation, c.rotation)


def grid_key(ex) -> tuple:
    p = ex.meta["puzzle"]
    return (p.colours.tobytes(), p.pointers.tobytes())


def test_held_out_grids_never_appear_in_training(task):
    held_out = [e for seed in (0, 1, HELD_OUT_SEED) for e in task.sample(100, seed=seed)]
    training = [e for seed in (0, 1) for step in range(10) for e in task.batch(step, 16, seed)]
    assert all(held_out_grid(e.meta["puzzle"]) for e in held_out)
    assert not any(held_out_grid(e.meta["puzzle"]) for e in training)
    assert {grid_key(e) for e in held_out}.isdisjoint({grid_key(e) for e in training})
    assert len({key(e) for e in held_out}) > 250 and len({key(e) for e in training}) > 300
    rng = np.random.default_rng(0)          # the split holds out about 1 in HELD_OUT_EVERY grids
    share = np.mean([held_out_grid(make_puzzle(task.cfg, rng)) for _ in range(2000)])
    # a fixed seed of numpy's PCG64 and a hash: the same share on every machine; 0.03 is 3.4
    # binomial standard deviations (sqrt(0.2 * 0.8 / 2000) = 0.009) around 1 / 5
    assert abs(share - 1 / HELD_OUT_EVERY) < 0.03


def test_hops_cover_the_configured_range(task):
    hops = [e.meta["hops"] for e in task.sample(200, seed=0)]
    assert set(hops) == set(range(task.cfg.min_hops, task.cfg.max_hops + 1))
    assert {e.meta["hops"] for e in task.sample(10, seed=0, hops=4)} == {4}


# --- the chain ----------------------------------------------------------------------------------

def test_the_chain_is_the_start_then_one_cell_per_hop_text_and_image_alternating(task):
    cfg, v = task.cfg, task.vocab
    for ex in task.sample(30, seed=5):
        p: Puzzle = ex.meta["puzzle"]
        cells = p.cells()
        assert len(ex.steps) == ex.n_steps == p.hops + 1 == len(cells)
        assert cells[0] == tuple(p.start) and cells[1:] == p.path()
        for i, (step, (r, c)) in enumerate(zip(ex.steps, cells, strict=True)):
            if i % 2 == 0:
                assert step.modality == "text"
                tr, tc = p.pointers[r, c]
                colour = cfg.colours[p.colours[r, c]]
                assert v.decode(step.features) == f"at {cell_word(r, c)} {colour} to {cell_word(tr, tc)}"
            else:
                assert step.modality == "image"
                lit = task.encoder(render(cfg, p, highlight=(r, c)))          # (G*G, F)
                assert step.features.shape == (1, cfg.feature_dim)            # pooled: one token
                assert torch.equal(step.features, lit[r * cfg.grid + c][None])  # = the shown cell
            if i + 1 < len(cells):                      # each step points at the next
                assert tuple(int(u) for u in p.pointers[r, c]) == cells[i + 1]


def test_input_and_answer(task):
    cfg, v = task.cfg, task.vocab
    for ex in task.sample(30, seed=6):
        p: Puzzle = ex.meta["puzzle"]
        image, question = ex.inputs
        assert image.modality == "image" and torch.equal(image.data, task.encoder(render(cfg, p)))
        assert v.decode(question.data) == f"start {cell_word(*p.start)} hops {p.hops}"
        r, c = p.path()[-1]
        assert ex.meta["answer"] == cfg.colours[p.colours[r, c]] == v.decode(ex.output.data)
        assert ex.output.modality == "text" and ex.output.length == 1


def test_path_follows_the_pointers():
    G = 3
    pointers = np.zeros((G, G, 2), dtype=np.int64)
    pointers[0, 0], pointers[1, 2], pointers[2, 1] = (1, 2), (2, 1), (0, 0)
    p = Puzzle(np.zeros((G, G), dtype=np.int64), pointers, (0, 0), hops=4)
    assert p.path() == [(1, 2), (2, 1), (0, 0), (1, 2)]
    assert p.cells() == [(0, 0), (1, 2), (2, 1), (0, 0), (1, 2)]


def test_distinct_colours_give_every_cell_its_own_colour(task):
    for ex in task.sample(50, seed=1):
        colours = ex.meta["puzzle"].colours.ravel()
        assert len(set(colours.tolist())) == colours.size
    cfg = PointerChaseConfig(grid=3, n_colours=2, distinct_colours=False)
    assert len(set(make_puzzle(cfg, np.random.default_rng(0)).colours.ravel().tolist())) <= 2


def test_pooled_is_the_mean_of_the_cells_shown():
    cfg = PointerChaseConfig(grid=3, n_colours=8, distinct_colours=False)
    enc = FrozenPatchEncoder(cfg)
    p = make_puzzle(cfg, np.random.default_rng(3))
    full = render(cfg, p)
    torch.testing.assert_close(enc.pooled(full), enc(full).mean(0, keepdim=True))
    lit = render(cfg, p, highlight=(2, 1))
    torch.testing.assert_close(enc.pooled(lit), enc(lit)[7:8])
    with pytest.raises(ValueError, match="every cell of the image is greyed out"):
        enc.pooled(np.full_like(full, DIM))


def test_no_pointer_names_its_own_cell():
    cfg = PointerChaseConfig(grid=2, cell_px=6)
    rng = np.random.default_rng(0)
    for _ in range(200):
        p = make_puzzle(cfg, rng)
        own = np.stack(np.meshgrid(np.arange(2), np.arange(2), indexing="ij"), -1)
        assert not (p.pointers == own).all(-1).any()


def test_is_correct(task):
    ex = task.sample(1, seed=0)[0]
    other = next(c for c in task.cfg.colours if c != ex.meta["answer"])
    assert task.is_correct(ex, task.vocab.encode(ex.meta["answer"]))
    assert task.is_correct(ex, ex.output.data)
    assert not task.is_correct(ex, task.vocab.encode(other))
    assert not task.is_correct(ex, task.vocab.encode(f"{ex.meta['answer']} {ex.meta['answer']}"))
    assert not task.is_correct(ex, torch.tensor([], dtype=torch.long))


# --- render and the frozen encoder --------------------------------------------------------------

def test_render_draws_colours_pointers_and_the_highlight(task):
    cfg = task.cfg
    G, P = cfg.grid, cfg.cell_px
    p = task.sample(1, seed=2)[0].meta["puzzle"]
    img = render(cfg, p)
    assert img.shape == (G * P, G * P, 3) and img.dtype == np.uint8
    r, c = p.start
    cell = img[r * P: (r + 1) * P, c * P: (c + 1) * P]
    assert tuple(cell[P - 1, P - 1]) == PALETTE[cfg.colours[p.colours[r, c]]]
    tr, tc = p.pointers[r, c]
    assert (cell[0] == 255).all(-1).nonzero()[0].tolist() == [tr]     # row 0: the target's row
    assert (cell[1] == 255).all(-1).nonzero()[0].tolist() == [tc]     # row 1: the target's column
    lit = render(cfg, p, highlight=(r, c))
    hl = lit[r * P: (r + 1) * P, c * P: (c + 1) * P]
    assert (hl[P - 2:] == 255).all() and (hl[: P - 2] == cell[: P - 2]).all()
    others = np.ones((G, G), bool)
    others[r, c] = False
    blocks = lit.reshape(G, P, G, P, 3).transpose(0, 2, 1, 3, 4)[others]
    assert (blocks == DIM).all()                                        # every other cell greyed out


@pytest.mark.parametrize("seed", range(5))
def test_the_encoder_reads_the_image_exactly(task, seed):
    cfg, enc = task.cfg, task.encoder
    p = task.sample(1, seed=seed)[0].meta["puzzle"]
    for hl in [None, *p.cells()]:
        feats = enc(render(cfg, p, highlight=hl))
        want = raw_features(cfg, p, hl)
        assert_within(read_out(enc, feats), want, read_out_bound(enc, want))
        # two roundings of the same raw-term sum at most: g(raw) |w| |R| each (read_out_bound)
        raw, u = want.shape[-1], 2.0 ** -24
        bound = 2 * raw * u / (1 - raw * u) * (want.double().abs() @ enc.rotation.double().abs())
        assert_within(feats, want @ enc.rotation, bound)


def test_one_cells_colour_changes_only_that_cells_token(task):
    cfg, enc = task.cfg, task.encoder
    p = task.sample(1, seed=9)[0].meta["puzzle"]
    q = Puzzle(p.colours.copy(), p.pointers.copy(), p.start, p.hops)
    q.colours[1, 0] = (p.colours[1, 0] + 1) % cfg.n_colours
    a, b = enc(render(cfg, p)), enc(render(cfg, q))
    changed = (a != b).any(-1).nonzero().flatten().tolist()
    assert changed == [1 * cfg.grid + 0]
    row, C = changed[0], cfg.n_colours
    want = raw_features(cfg, q)[row, :C] - raw_features(cfg, p)[row, :C]
    assert want[q.colours[1, 0]] == 1 and want[p.colours[1, 0]] == -1 and want.abs().sum() == 2
    bound = read_out_bound(enc, raw_features(cfg, q), raw_features(cfg, p))[row, :C]
    assert_within(read_out(enc, b - a)[row, :C], want, bound)


def test_a_highlight_lights_its_cell_and_blanks_the_others(task):
    cfg, enc = task.cfg, task.encoder
    G, C = cfg.grid, cfg.n_colours
    p = task.sample(1, seed=11)[0].meta["puzzle"]
    plain = read_out(enc, enc(render(cfg, p)))
    cell = (1, 0)
    lit = read_out(enc, enc(render(cfg, p, highlight=cell)))
    k = cell[0] * G + cell[1]
    delta = lit - plain
    # each read-out within read_out_bound of its raw features; the subtraction adds u |delta|
    b_lit = read_out_bound(enc, raw_features(cfg, p, cell))
    b_both = b_lit + read_out_bound(enc, raw_features(cfg, p)) + 2.0 ** -24 * delta.abs()
    assert_within(delta[k, -1:], torch.ones(1), b_both[k, -1:])                 # lit
    assert_within(delta[k, :-1], torch.zeros(1), b_both[k, :-1])                # colour, pointer, place kept
    others = [i for i in range(G * G) if i != k]
    assert_within(lit[others, : C + 2 * G], torch.zeros(1), b_lit[others, : C + 2 * G])  # colour, pointer 0
    assert_within(lit[others, C + 2 * G:], plain[others, C + 2 * G:], b_both[others, C + 2 * G:])


@pytest.mark.parametrize("grid,cell_px", [(2, 5), (3, 5), (4, 6), (5, 5), (9, 9)])
def test_the_read_out_is_exact_on_other_grids(grid, cell_px):
    cfg = PointerChaseConfig(grid=grid, cell_px=cell_px, n_colours=8, distinct_colours=False,
                             feature_dim=8 + 4 * grid + 1)
    enc = FrozenPatchEncoder(cfg)
    rng = np.random.default_rng(grid)
    for _ in range(5):
        p = make_puzzle(cfg, rng)
        for hl in (None, tuple(p.start)):
            want = raw_features(cfg, p, hl)
            assert_within(read_out(enc, enc(render(cfg, p, highlight=hl))), want, read_out_bound(enc, want))


@pytest.mark.parametrize("cell_px", [3, 4])
def test_cell_sizes_too_small_for_the_highlight_are_refused(cell_px):
    # at 3-4 pixels the highlight's two white rows would overwrite rows the encoder reads
    with pytest.raises(ValueError, match=rf"cell_px={cell_px} must be >= max\(grid, 5\)"):
        PointerChaseConfig(grid=3, cell_px=cell_px, distinct_colours=False)


def test_the_encoder_rejects_an_image_of_another_size(task):
    with pytest.raises(ValueError, match=r"image must be \(10, 10, 3\), got \(12, 10, 3\)"):
        task.encoder(np.zeros((12, 10, 3), dtype=np.uint8))


# --- configuration ------------------------------------------------------------------------------

@pytest.mark.parametrize("kw,match", [
    (dict(grid=1), "grid must be in 2..9, got 1"),
    (dict(grid=10, cell_px=10), "grid must be in 2..9, got 10"),
    (dict(n_colours=1), "n_colours must be in 2..8, got 1"),
    (dict(n_colours=9), "n_colours must be in 2..8, got 9"),
    (dict(grid=6, cell_px=5, distinct_colours=False), r"cell_px=5 must be >= max\(grid, 5\)"),
    (dict(grid=3), r"distinct_colours needs n_colours >= grid\*\*2 = 9, got 4"),
    (dict(cell_px=2), r"cell_px=2 must be >= max\(grid, 5\)"),
    (dict(min_hops=4, max_hops=3), "need 1 <= min_hops <= max_hops, got 4, 3"),
    (dict(min_hops=0), "need 1 <= min_hops <= max_hops, got 0"),
])
def test_config_validation(kw, match):
    with pytest.raises(ValueError, match=match):
        PointerChaseConfig(**kw)


def test_feature_dim_must_hold_a_cells_features():
    with pytest.raises(ValueError, match="feature_dim=12 is smaller than the 13 features of a cell"):
        PointerChase(PointerChaseConfig(feature_dim=12))     # 4 colours + 2 * (2 + 2) code + lit


def test_get_task_passes_the_config_and_names_unknown_tasks():
    t = get_task("pointer-chase", grid=4, max_hops=3, distinct_colours=False)
    assert (t.cfg.grid, t.cfg.max_hops, t.name) == (4, 3, "pointer-chase")
    assert t.feature_dims == {"image": t.cfg.feature_dim}
    assert all(w in t.vocab.stoi for w in t.cfg.words)
    with pytest.raises(ValueError, match="unknown task 'maze'; known: pointer-chase, tabletop"):
        get_task("maze")


def test_memoised_encoder_outputs_are_exact_copies(task):
    enc = FrozenPatchEncoder(task.cfg)
    p = task.sample(1, seed=4)[0].meta["puzzle"]
    img = render(task.cfg, p, highlight=tuple(p.start))
    first, again = enc(img), enc(img)
    assert torch.equal(first, again) and first.data_ptr() != again.data_ptr()
    again.add_(1.0)                                   # a caller's change never reaches the memo
    assert torch.equal(enc(img), first) and torch.equal(enc.pooled(img), enc.pooled(img))
    fresh = FrozenPatchEncoder(task.cfg)
    assert torch.equal(fresh._encode(img), first) and torch.equal(fresh._pool(img), enc.pooled(img))


def test_the_encoder_refuses_images_that_are_not_uint8(task):
    img = render(task.cfg, task.sample(1, seed=4)[0].meta["puzzle"])
    with pytest.raises(ValueError, match="image must be uint8 RGB, got dtype float32"):
        task.encoder(img.astype(np.float32))


def _tensors(ex) -> list[torch.Tensor]:
    return ([p.data for p in ex.inputs] + [s.features for s in ex.steps]
            + [s.gt for s in ex.steps] + [ex.output.data])


def test_memoised_examples_are_the_examples_built_afresh_and_copies():
    """Examples are memoised by puzzle across the tasks of one config in a process (a worker of
    ``reproduce`` trains one run after another): a batch drawn again, by another task object, is
    the one built from the puzzle without the memo, tensor for tensor, and in fresh tensors,
    so a caller's change never reaches the memo."""
    cfg = PointerChaseConfig(feature_dim=40)          # a config no other test builds
    first = PointerChase(cfg).batch(7, 16, seed=3)
    again = PointerChase(cfg).batch(7, 16, seed=3)    # every example from the memo
    built = [PointerChase(cfg)._build(ex.meta["puzzle"]) for ex in first]
    for a, b, (x, steps, y, answer) in zip(first, again, built, strict=True):
        assert a.meta["answer"] == b.meta["answer"] == answer and a.meta["hops"] == b.meta["hops"]
        fresh = [p.data for p in x] + [s.features for s in steps] + [s.gt for s in steps] + [y.data]
        for ta, tb, tf in zip(_tensors(a), _tensors(b), fresh, strict=True):
            assert torch.equal(ta, tf) and torch.equal(tb, tf) and ta.dtype == tf.dtype
            assert ta.data_ptr() != tb.data_ptr()
        b.inputs[0].data.add_(1.0)
    third = PointerChase(cfg).batch(7, 16, seed=3)
    assert all(torch.equal(p.data, q.data) for a, c in zip(first, third, strict=True)
               for p, q in zip(a.inputs, c.inputs, strict=True))


def test_another_image_encoder_gets_examples_of_its_own(task):
    """After ``use_image_encoder`` the task's examples are encoded by the new encoder, not read
    from the memo its config shares with other tasks."""
    class Doubled:
        def __init__(self, enc):
            self.enc, self.width = enc, enc.width

        def __call__(self, image):
            return 2 * self.enc(image)

        def pooled(self, image):
            return 2 * self.enc.pooled(image)

    own = PointerChase()
    own.use_image_encoder(Doubled(own.encoder))
    plain, doubled = task.batch(2, 4, seed=0), own.batch(2, 4, seed=0)
    for a, b in zip(plain, doubled, strict=True):
        assert torch.equal(2 * a.inputs[0].data, b.inputs[0].data)
    assert torch.equal(task.batch(2, 4, seed=0)[0].inputs[0].data, plain[0].inputs[0].data)


def test_the_example_memo_keeps_the_latest_two_configs():
    from unildr_lab.tasks import pointer_chase

    tasks = [PointerChase(PointerChaseConfig(feature_dim=w)) for w in (41, 42, 43)]
    assert len(pointer_chase._EXAMPLES) <= 2
    assert tasks[-1]._examples is pointer_chase._EXAMPLES[repr(pointer_chase.asdict(tasks[-1].cfg))]
    assert all(repr(pointer_chase.asdict(t.cfg)) not in pointer_chase._EXAMPLES for t in tasks[:1])
