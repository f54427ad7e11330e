"""``pointer-chase``: the VLM toy of docs/design.md#toy-tasks (text + image teacher steps).

An RGB image shows a ``G x G`` grid. Every cell has a colour and a *pointer* to another
cell, drawn inside the cell: in its top pixel row a white pixel at the column of the
target's row, in its second pixel row a white pixel at the column of the target's column.
The question gives a start cell and a hop count h; the answer is the colour of the cell
reached after following h pointers. ::

    x   = [image patches (G*G, F); "start r1c0 hops h"]
    s_0 = the start cell, s_i = the cell after i hops (h + 1 steps), alternately
          text  ("at r1c0 red to r0c1": the cell, its colour, where its pointer goes) and
          image (the grid with that cell highlighted and every other cell greyed out,
                 encoded as one pooled token: see FrozenPatchEncoder.pooled)
    y   = "X" (the colour after h hops)

Each step holds what the next one needs (where the pointer goes), so one step of the chain is
one look-up in the grid; a ``direct`` model must chain all h look-ups inside its layers.

The default design (2 x 2 grid, a colour of its own for every cell, 1-4 hops; hidden 64, 1200
training steps of 32 at 3e-3, 4 noisy draws of every block in the diffusion pass) is the one
where the claim holds. Every later block needs a look-up into the grid keyed by a *computed*
value (the previous thought), and such look-ups sit on a long plateau before they are learned.
The continuation pass learns its part early; what is slow is the *generator* learning to
produce the next thought from the previous one (the diffusion loss). Four noisy draws per block
(``diffusion_samples=4``) give four samples of the flow loss per block for a few more tokens,
which gets the generator past the plateau within the preset's steps while the learning rate is
still high; up to 4 hops (chains of 2-5 steps) keep the packed sequences short. The tuning that
led here, each try with its command, is in docs/lab-notes.md; the measured status of the shipped
checkpoints and of ``reproduce`` is in docs/results.md.
following the pointers; ``distinct_colours`` makes the answer name the cell reached. Cell codes
are factored (row one-hot, column one-hot) and step images are one pooled token, which keeps
the continuation targets informative and the packed sequences short. The 2 x 2 grid has only
1944 grids, so held-out grids (:func:`held_out_grid`) are split off and never trained on.

Images are encoded by :class:`FrozenPatchEncoder`, which is not trained (see its docstring);
the same ``encoder_seed`` gives the same encoder, bit for bit, at every thread count (its
rotation is computed on one thread: :func:`one_thread_qr`) on a given processor and torch build.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import Tensor

from ..chain import Example, Piece, Step
from ..memo import PixelMemo, latest
from ..vocab import Vocab

TRAIN_STREAM, EVAL_STREAM = 0x7A1, 0xE7A1   # seed namespaces: training and held-out data never meet
MEMO_LIMIT = 200_000                        # memoised encoder outputs kept at most
_EXAMPLES: dict[str, dict] = {}              # config -> puzzle -> example parts (PointerChase.example)
_EXAMPLES_KEEP = 2                           # configs kept per process (oldest dropped first)
HELD_OUT_EVERY = 5                          # 1 in 5 grids is held out for evaluation
DIM = 60                                    # grey level of a cell that is not highlighted

PALETTE = {
    "red": (220, 40, 40), "green": (40, 180, 60), "blue": (40, 80, 220),
    "yellow": (230, 210, 40), "purple": (150, 60, 190), "orange": (240, 140, 30),
    "cyan": (40, 200, 210), "pink": (240, 130, 180),
}


@dataclass
class PointerChaseConfig:
    grid: int = 2                 # G: the grid is G x G cells
    n_colours: int = 4
    distinct_colours: bool = True  # every cell has its own colour (needs n_colours >= G*G)
    cell_px: int = 5              # P: each cell is P x P pixels (P >= max(G, 5))
    min_hops: int = 1
    max_hops: int = 4
    feature_dim: int = 48         # F of an image patch token
    encoder_seed: int = 1234

    def __post_init__(self):
        if not 2 <= self.grid <= 9:
            raise ValueError(f"grid must be in 2..9, got {self.grid}")
        if not 2 <= self.n_colours <= len(PALETTE):
            raise ValueError(f"n_colours must be in 2..{len(PALETTE)}, got {self.n_colours}")
        if self.distinct_colours and self.n_colours < self.grid ** 2:
            raise ValueError(f"distinct_colours needs n_colours >= grid**2 = {self.grid ** 2}, "
                             f"got {self.n_colours}")
        if self.cell_px < max(self.grid, 5):   # 2 pointer rows, a background row, 2 highlight rows
            raise ValueError(f"cell_px={self.cell_px} must be >= max(grid, 5) to draw pointers")
        if not 1 <= self.min_hops <= self.max_hops:
            raise ValueError(f"need 1 <= min_hops <= max_hops, got {self.min_hops}, {self.max_hops}")

    @property
    def colours(self) -> list[str]:
        return list(PALETTE)[: self.n_colours]

    @property
    def words(self) -> list[str]:
        cells = [cell_word(r, c) for r in range(self.grid) for c in range(self.grid)]
        hops = [str(h) for h in range(1, self.max_hops + 1)]
        return ["start", "hops", "at", "to", *cells, *hops, *self.colours]


def cell_word(r: int, c: int) -> str:
    """One token per cell ('r1c2'), so a cell is named by a single word."""
    return f"r{r}c{c}"


@dataclass
class Puzzle:
    """colours (G, G) int; pointers (G, G, 2) int (row, col of the target cell)."""

    colours: np.ndarray
    pointers: np.ndarray
    start: tuple[int, int]
    hops: int

    def cells(self) -> list[tuple[int, int]]:
        """The start cell, then the cells after 1..h hops: the h + 1 teacher steps."""
        return [tuple(self.start), *self.path()]

    def path(self) -> list[tuple[int, int]]:
        """Cells after 1..h hops."""
        r, c = self.start
        out = []
        for _ in range(self.hops):
            r, c = (int(v) for v in self.pointers[r, c])
            out.append((r, c))
        return out


def held_out_grid(puzzle: Puzzle) -> bool:
    """Whether a grid (its colours and pointers, not the start or hop count) belongs to the
    held-out split: a fixed hash of the grid, so about 1 in ``HELD_OUT_EVERY`` grids is held out,
    the same on every machine. Training never draws these grids; evaluation draws only these.
    (The 2 x 2 default has only 4! * 3**4 = 1944 grids, so a seed stream alone would not keep
    test grids out of training.)"""
    h = hashlib.blake2b(puzzle.colours.astype(np.int64).tobytes()
                        + puzzle.pointers.astype(np.int64).tobytes(), digest_size=8)
    return int.from_bytes(h.digest(), "little") % HELD_OUT_EVERY == 0


def make_puzzle(cfg: PointerChaseConfig, rng: np.random.Generator, hops: int | None = None) -> Puzzle:
    G = cfg.grid
    if cfg.distinct_colours:
        colours = rng.permutation(cfg.n_colours)[: G * G].reshape(G, G)
    else:
        colours = rng.integers(cfg.n_colours, size=(G, G))
    flat = np.empty(G * G, dtype=np.int64)
    for k in range(G * G):              # a pointer never points at its own cell
        t = rng.integers(G * G - 1)
        flat[k] = t + (t >= k)
    pointers = np.stack((flat // G, flat % G), axis=-1).reshape(G, G, 2)
    start = (int(rng.integers(G)), int(rng.integers(G)))
    if hops is None:
        hops = int(rng.integers(cfg.min_hops, cfg.max_hops + 1))
    return Puzzle(colours, pointers, start, hops)


def render(cfg: PointerChaseConfig, puzzle: Puzzle, highlight: tuple[int, int] | None = None) -> np.ndarray:
    """The grid image, (G*P, G*P, 3) uint8; ``highlight`` whitens a cell's bottom two pixel rows."""
    G, P = cfg.grid, cfg.cell_px
    rgb = np.array([PALETTE[c] for c in cfg.colours], dtype=np.uint8)          # (C, 3)
    cells = np.broadcast_to(rgb[puzzle.colours][:, :, None, None, :], (G, G, P, P, 3)).copy()
    rows, cols = np.meshgrid(np.arange(G), np.arange(G), indexing="ij")
    cells[rows, cols, 0, puzzle.pointers[..., 0]] = 255                         # target row
    cells[rows, cols, 1, puzzle.pointers[..., 1]] = 255                         # target col
    if highlight is not None:
        keep = cells[highlight].copy()     # every other cell greyed out, its pointer hidden
        cells[:] = DIM
        cells[highlight] = keep
        cells[highlight[0], highlight[1], P - 2:, :] = 255
    return cells.transpose(0, 2, 1, 3, 4).reshape(G * P, G * P, 3)


def one_thread_qr(a: Tensor) -> Tensor:
    """Q of the QR decomposition of ``a``, computed on one intra-op thread whatever the caller's
    thread count (restored afterwards). LAPACK's blocked QR (MKL in torch's CPU wheels) rounds
    differently on more threads, so a rotation made at the caller's count made every image
    feature of the task, hence training and evaluation, depend on the thread count in force when
    the task was built: a task object built at one count and used at another gave other weights
    than one built at the count it was used at (``tests/test_reproducible.py``). One thread is
    what the tests and most runs used, so their encoder is unchanged. (Restoring the count with
    ``torch.set_num_threads`` also turns MKL's dynamic choice of threads off for the process, as
    any call of it does in torch's OpenMP backend.)"""
    n = torch.get_num_threads()
    if n == 1:
        return torch.linalg.qr(a)[0]
    torch.set_num_threads(1)
    try:
        return torch.linalg.qr(a)[0]
    finally:
        torch.set_num_threads(n)


class FrozenPatchEncoder:
    """Frozen image encoder: image (G*P, G*P, 3) uint8 -> one token per cell (G*G, F) float32.

    Not trained: like a pretrained vision encoder it turns pixels into *semantic* patch
    features, here by a fixed read-out of each cell — its colour (one-hot over the
    palette, from the cell's background pixels), the cell its pointer names and the cell's
    own place (both as the same code: one-hot of the row, then of the column), and whether it is
    highlighted — followed by a fixed random rotation to width F drawn from
    ``encoder_seed``. The read-out is exact for images drawn by :func:`render`.
    """

    def __init__(self, cfg: PointerChaseConfig):
        self.cfg = cfg
        G, F = cfg.grid, cfg.feature_dim
        self.freqs = torch.arange(1, 3, dtype=torch.float32) * math.pi / G       # (2,)
        raw = cfg.n_colours + 2 * self._code_width + 1
        if raw > F:
            raise ValueError(f"feature_dim={F} is smaller than the {raw} features of a cell")
        g = torch.Generator().manual_seed(cfg.encoder_seed)
        q = one_thread_qr(torch.randn(F, F, generator=g))
        self.rotation = q[:raw] * math.sqrt(F / raw)                              # (raw, F)
        self.palette = torch.tensor([PALETTE[c] for c in cfg.colours], dtype=torch.float32)
        self._memo = PixelMemo(MEMO_LIMIT)                  # image bytes -> tokens (a pure function)

    @property
    def width(self) -> int:
        """F, the width of a token."""
        return self.cfg.feature_dim

    @property
    def _code_width(self) -> int:
        return 2 * self.cfg.grid

    def code(self, rc: Tensor) -> Tensor:
        """Code of cells rc (N, 2) -> (N, 2G): one-hot of the row, then one-hot of the column.
        Factored, so a cell in the same row (or column) as another shares half its code."""
        G = self.cfg.grid
        one_hot = torch.nn.functional.one_hot
        return torch.cat((one_hot(rc[:, 0], G), one_hot(rc[:, 1], G)), -1).float()

    def __call__(self, image: np.ndarray) -> Tensor:
        return self._memoised("tokens", image, self._encode)

    def _memoised(self, kind: str, image: np.ndarray, fn) -> Tensor:
        """The encoder is a pure function of the pixels, so its outputs are memoised by the image
        bytes (a 2 x 2 grid has fewer than 10^4 distinct images); a copy is returned."""
        G, P = self.cfg.grid, self.cfg.cell_px
        if image.shape != (G * P, G * P, 3):
            raise ValueError(f"image must be ({G * P}, {G * P}, 3), got {image.shape}")
        return self._memo(kind, image, fn)

    def _cells(self, image: np.ndarray) -> Tensor:
        """The image cut into its cells, (G*G, P, P, 3) float, row-major."""
        G, P = self.cfg.grid, self.cfg.cell_px
        cells = torch.from_numpy(np.ascontiguousarray(image)).float()
        return cells.reshape(G, P, G, P, 3).permute(0, 2, 1, 3, 4).reshape(G * G, P, P, 3)

    @staticmethod
    def _shown(cells: Tensor) -> Tensor:
        """Which cells are not greyed out, from a background pixel: (G*G,) bool."""
        return ~(cells[:, 2, -3] == DIM).all(-1)

    def _encode(self, image: np.ndarray) -> Tensor:
        G = self.cfg.grid
        cells = self._cells(image)                                                # (G*G, P, P, 3)
        bg = cells[:, 2, -3]                                                      # a background pixel
        colour = torch.cdist(bg, self.palette).argmin(-1)                         # (G*G,)
        white = (cells == 255).all(-1)                                            # (G*G, P, P)
        target = torch.stack((white[:, 0, :G].float().argmax(-1),
                              white[:, 1, :G].float().argmax(-1)), -1)                   # (G*G, 2)
        own = torch.stack(torch.meshgrid(torch.arange(G), torch.arange(G), indexing="ij"), -1).reshape(-1, 2)
        lit = white[:, -1, :].all(-1).float()[:, None]                            # highlighted?
        seen = self._shown(cells).float()[:, None]                # a dimmed cell shows nothing
        feats = torch.cat((torch.nn.functional.one_hot(colour, self.cfg.n_colours).float() * seen,
                           self.code(target) * seen, self.code(own), lit), dim=-1)  # (G*G, raw)
        return feats @ self.rotation

    def pooled(self, image: np.ndarray) -> Tensor:
        """One global token of an image, (1, F): the mean of the patch tokens of the cells that are
        not greyed out (saliency pooling). For a step image, where only the current cell is
        shown, it is that cell's token: its colour, pointer, place and highlight."""
        return self._memoised("pooled", image, self._pool)

    def _pool(self, image: np.ndarray) -> Tensor:
        tokens = self(image)                                                      # (G*G, F)
        seen = self._shown(self._cells(image))                                    # (G*G,)
        if not bool(seen.any()):
            raise ValueError("pooled(): every cell of the image is greyed out")
        return tokens[seen].mean(0, keepdim=True)


class PointerChase:
    """The task: vocabulary, frozen encoder, and deterministic example generation."""

    name = "pointer-chase"

    def __init__(self, cfg: PointerChaseConfig | None = None):
        self.cfg = cfg or PointerChaseConfig()
        self.vocab = Vocab(self.cfg.words)
        self.encoder = FrozenPatchEncoder(self.cfg)
        # puzzle -> (x, steps, y, answer), see example(); shared by the tasks of one config in a
        # process (reproduce's workers train one run after another)
        self._examples = latest(_EXAMPLES, repr(asdict(self.cfg)), dict, _EXAMPLES_KEEP)

    @property
    def feature_dims(self) -> dict[str, int]:
        return {"image": self.encoder.width}

    def use_image_encoder(self, encoder) -> None:
        """Encode every image (x and image steps) with ``encoder`` instead of the task's own
        :class:`FrozenPatchEncoder`: ``encoder(image) -> (N, F)``, ``encoder.pooled(image) ->
        (1, F)``, ``encoder.width = F`` (on a Janus backbone: its SigLIP tower, see
        :mod:`unildr_lab.backbones.janus_images`)."""
        for name in ("pooled", "width"):
            if not hasattr(encoder, name):
                raise TypeError(f"use_image_encoder: the encoder has no {name!r}")
        self.encoder = encoder
        self._examples = {}                         # this task's own: encoded by this encoder

    def example(self, puzzle: Puzzle) -> Example:
        """The example of a puzzle: a pure function of the puzzle and the encoder, so its parts
        are memoised by the puzzle (the 2 x 2 default has 1944 grids x 4 starts x 4 hop counts)
        and each draw gets fresh copies of their tensors: a grid's images are rendered and
        encoded once, not at every draw of it."""
        key = (puzzle.colours.astype(np.int64).tobytes(), puzzle.pointers.astype(np.int64).tobytes(),
               tuple(int(u) for u in puzzle.start), int(puzzle.hops))
        parts = self._examples.get(key)
        if parts is None:
            if len(self._examples) >= MEMO_LIMIT:
                self._examples.clear()
            parts = self._examples[key] = self._build(puzzle)
        x, steps, y, answer = parts
        return Example([Piece(p.modality, p.data.clone()) for p in x],
                       [Step(s.modality, s.features.clone(), None if s.target is None else s.target.clone())
                        for s in steps],
                       Piece(y.modality, y.data.clone()),
                       meta={"hops": puzzle.hops, "answer": answer, "start": puzzle.start, "puzzle": puzzle})

    def _build(self, puzzle: Puzzle) -> tuple[list[Piece], list[Step], Piece, str]:
        cfg, v = self.cfg, self.vocab
        r0, c0 = puzzle.start
        x = [Piece("image", self.encoder(render(cfg, puzzle))),
             Piece("text", v.encode(f"start {cell_word(r0, c0)} hops {puzzle.hops}"))]
        steps = []
        for i, (r, c) in enumerate(puzzle.cells()):
            if i % 2 == 0:    # "at r1c2 red to r0c1": where we are, its colour, where it points
                tr, tc = (int(u) for u in puzzle.pointers[r, c])
                colour = cfg.colours[puzzle.colours[r, c]]
                steps.append(Step("text", v.encode(f"at {cell_word(r, c)} {colour} to {cell_word(tr, tc)}")))
            else:             # the same, as the grid with that cell highlighted
                steps.append(Step("image", self.encoder.pooled(render(cfg, puzzle, highlight=(r, c)))))
        r, c = puzzle.path()[-1]
        answer = cfg.colours[puzzle.colours[r, c]]
        return x, steps, Piece("text", v.encode(answer)), answer

    def sample(self, n: int, seed: int, hops: int | None = None) -> list[Example]:
        """``n`` held-out examples, the same for the same seed: drawn from their own seed stream and
        only on held-out grids (:func:`held_out_grid`), which training never shows."""
        return self._draw(n, np.random.default_rng((EVAL_STREAM, seed)), hops, held_out=True)

    def batch(self, step: int, batch_size: int, seed: int) -> list[Example]:
        """Training batch number ``step``: a pure function of (seed, step), so resuming is exact."""
        return self._draw(batch_size, np.random.default_rng((TRAIN_STREAM, seed, step)), None,
                          held_out=False)

    def _draw(self, n: int, rng: np.random.Generator, hops: int | None, held_out: bool) -> list[Example]:
        out = []
        while len(out) < n:      # rejection: about 1 in HELD_OUT_EVERY grids is held out
            p = make_puzzle(self.cfg, rng, hops)
            if held_out_grid(p) == held_out:
                out.append(self.example(p))
        return out

    def is_correct(self, example: Example, answer_ids: Tensor) -> bool:
        return self.vocab.decode(answer_ids) == example.meta["answer"]

    def model_preset(self) -> dict:
        """UniLaDiRConfig fields of this toy, shared by every variant."""
        return dict(output="text", hidden_size=64, num_layers=4, num_heads=4, d_latent=8,
                    n_query=1, max_blocks=8, max_answer_tokens=4, max_target_tokens=32,
                    diffusion_samples=4)

    def train_preset(self) -> dict:
        """TrainConfig fields of this toy, shared by every variant."""
        return dict(steps=1200, batch_size=32, lr=3e-3)

    def evaluate(self, model, **kw) -> dict:
        from ..evaluate import evaluate_answers
        return evaluate_answers(model, self, **kw)
