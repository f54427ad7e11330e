"""``pointer-chase``: the VLM toy of SPEC §4 (text + image teacher steps).

An RGB image shows a ``G x G`` grid. Every cell has a colour and a *pointer* to another
cell, drawn inside the cell: in its top pixel row a white pixel at the column of the
target's row, in its second pixel row a white pixel at the column of the target's column.
The question gives a start cell and a hop count h; the answer is the colour of the cell
reached after following h pointers. ::

    x  = [image patches (G*G, F); "start r1c2 hops h"]
    s_i = the cell after i hops, alternately as text ("at r0c3") and as an image
          (the grid with that cell highlighted: its bottom two pixel rows white)
    y  = "X" (the colour after h hops)

A chain of h steps, one per hop, is what the latent reasoner generates; a ``direct`` model
must do all h hops inside its layers, which is what makes the chain *needed* at larger h.

Images are encoded by :class:`FrozenPatchEncoder`: not trained, a fixed seeded random
projection of each cell's pixels plus a fixed sinusoidal code of the cell's (row, col),
i.e. a frozen patch embedding; the same seed always gives the same encoder.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..chain import Example, Piece, Step
from ..vocab import Vocab

TRAIN_STREAM, EVAL_STREAM = 0x7A1, 0xE7A1   # seed namespaces: training and held-out data never meet

PALETTE = {
    "red": (220, 40, 40), "green": (40, 180, 60), "blue": (40, 80, 220),
    "yellow": (230, 210, 40), "purple": (150, 60, 190), "orange": (240, 140, 30),
    "cyan": (40, 200, 210), "pink": (240, 130, 180),
}


@dataclass
class PointerChaseConfig:
    grid: int = 3                 # G: the grid is G x G cells
    n_colours: int = 6
    cell_px: int = 6              # P: each cell is P x P pixels (P >= max(G, 3))
    min_hops: int = 1
    max_hops: int = 6
    feature_dim: int = 48         # F of an image patch token
    encoder_seed: int = 1234

    def __post_init__(self):
        if not 2 <= self.grid <= 9:
            raise ValueError(f"grid must be in 2..9, got {self.grid}")
        if not 2 <= self.n_colours <= len(PALETTE):
            raise ValueError(f"n_colours must be in 2..{len(PALETTE)}, got {self.n_colours}")
        if self.cell_px < max(self.grid, 3):
            raise ValueError(f"cell_px={self.cell_px} must be >= max(grid, 3) to draw pointers")
        if not 1 <= self.min_hops <= self.max_hops:
            raise ValueError(f"need 1 <= min_hops <= max_hops, got {self.min_hops}, {self.max_hops}")

    @property
    def colours(self) -> list[str]:
        return list(PALETTE)[: self.n_colours]

    @property
    def words(self) -> list[str]:
        cells = [cell_word(r, c) for r in range(self.grid) for c in range(self.grid)]
        hops = [str(h) for h in range(1, self.max_hops + 1)]
        return ["start", "hops", "at", *cells, *hops, *self.colours]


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

    def path(self) -> list[tuple[int, int]]:
        """Cells after 1..h hops."""
        r, c = self.start
        out = []
        for _ in range(self.hops):
            r, c = (int(v) for v in self.pointers[r, c])
            out.append((r, c))
        return out


def make_puzzle(cfg: PointerChaseConfig, rng: np.random.Generator, hops: int | None = None) -> Puzzle:
    G = cfg.grid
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
        cells[highlight[0], highlight[1], P - 2:, :] = 255
    return cells.transpose(0, 2, 1, 3, 4).reshape(G * P, G * P, 3)


class FrozenPatchEncoder:
    """Frozen image encoder: image (G*P, G*P, 3) uint8 -> patch tokens (G*G, F) float32.

    token(r, c) = W @ (pixels(r, c) / 127.5 - 1) / sqrt(3 P^2)  +  pos(r, c), where W (F, 3P^2)
    is a fixed Gaussian matrix drawn from ``encoder_seed`` and pos a fixed sinusoidal code.
    """

    def __init__(self, cfg: PointerChaseConfig):
        self.cfg = cfg
        G, P, F = cfg.grid, cfg.cell_px, cfg.feature_dim
        g = torch.Generator().manual_seed(cfg.encoder_seed)
        self.W = torch.randn(F, 3 * P * P, generator=g)                          # (F, 3P^2)
        r, c = torch.meshgrid(torch.arange(G), torch.arange(G), indexing="ij")
        freqs = torch.arange(1, F // 4 + 1, dtype=torch.float32) * math.pi / G
        pos = [f(v.reshape(-1, 1).float() * freqs) for v in (r, c) for f in (torch.sin, torch.cos)]
        self.pos = torch.cat(pos, dim=1)[:, :F]                                  # (G*G, F)
        if self.pos.shape[1] < F:
            self.pos = torch.nn.functional.pad(self.pos, (0, F - self.pos.shape[1]))

    def __call__(self, image: np.ndarray) -> Tensor:
        G, P = self.cfg.grid, self.cfg.cell_px
        if image.shape != (G * P, G * P, 3):
            raise ValueError(f"image must be ({G * P}, {G * P}, 3), got {image.shape}")
        x = torch.from_numpy(np.ascontiguousarray(image)).float() / 127.5 - 1
        patches = x.reshape(G, P, G, P, 3).permute(0, 2, 1, 3, 4).reshape(G * G, -1)  # (G*G, 3P^2)
        return patches @ self.W.T / math.sqrt(patches.shape[1]) + self.pos


class PointerChase:
    """The task: vocabulary, frozen encoder, and deterministic example generation."""

    name = "pointer-chase"

    def __init__(self, cfg: PointerChaseConfig | None = None):
        self.cfg = cfg or PointerChaseConfig()
        self.vocab = Vocab(self.cfg.words)
        self.encoder = FrozenPatchEncoder(self.cfg)

    @property
    def feature_dims(self) -> dict[str, int]:
        return {"image": self.cfg.feature_dim}

    def example(self, puzzle: Puzzle) -> Example:
        cfg, v = self.cfg, self.vocab
        r0, c0 = puzzle.start
        x = [Piece("image", self.encoder(render(cfg, puzzle))),
             Piece("text", v.encode(f"start {cell_word(r0, c0)} hops {puzzle.hops}"))]
        steps = []
        for i, (r, c) in enumerate(puzzle.path(), start=1):
            if i % 2 == 1:
                steps.append(Step("text", v.encode(f"at {cell_word(r, c)}")))
            else:
                steps.append(Step("image", self.encoder(render(cfg, puzzle, highlight=(r, c)))))
        r, c = puzzle.path()[-1]
        answer = cfg.colours[puzzle.colours[r, c]]
        return Example(x, steps, Piece("text", v.encode(answer)),
                       meta={"hops": puzzle.hops, "answer": answer, "start": puzzle.start})

    def sample(self, n: int, seed: int, hops: int | None = None) -> list[Example]:
        """``n`` held-out examples, the same for the same seed (a stream disjoint from training)."""
        return self._draw(n, np.random.default_rng((EVAL_STREAM, seed)), hops)

    def batch(self, step: int, batch_size: int, seed: int) -> list[Example]:
        """Training batch number ``step``: a pure function of (seed, step), so resuming is exact."""
        return self._draw(batch_size, np.random.default_rng((TRAIN_STREAM, seed, step)), None)

    def _draw(self, n: int, rng: np.random.Generator, hops: int | None) -> list[Example]:
        return [self.example(make_puzzle(self.cfg, rng, hops)) for _ in range(n)]

    def is_correct(self, example: Example, answer_ids: Tensor) -> bool:
        return self.vocab.decode(answer_ids) == example.meta["answer"]

    def model_fields(self) -> dict:
        """Config fields the task fixes: the output kind and the input widths."""
        return {"output": "text"}

    def evaluate(self, model, **kw) -> dict:
        from ..evaluate import evaluate_answers
        return evaluate_answers(model, self, **kw)
