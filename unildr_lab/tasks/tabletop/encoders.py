"""Frozen encoders of the tabletop observations: image, point cloud and robot state -> tokens.

None of them is trained; each is a fixed function drawn once from a seed (the same seed always
gives the same encoder), so teacher targets ``s_i^GT`` built with them never move (frozen
continuous features, ``docs/design.md``). They play the role of the frozen vision / point-cloud
encoders of the paper's VLA (App. B.2) at toy scale.

- :class:`FrozenImageEncoder`  image (S, S, 3) uint8 -> (S/p)^2 patch tokens (N_img, F_img):
  a fixed random patch projection plus a fixed sinusoidal code of the patch's (row, col);
- :class:`PaletteCloudEncoder`  cloud (N, 6) float -> group tokens (N_pc, F_pc): points are
  grouped by fixed anchors in (colour, height) space and summarised by pooled statistics
  (the stand-in for a *pretrained* semantic point encoder; the task's default is its
  ``objects`` form, one token per palette colour);
- :class:`FrozenCloudEncoder`  cloud (N, 6) float -> G*G group tokens: points are grouped by a
  fixed G x G grid over the table, each point gets fixed random ReLU features of its
  (local xyz, rgb), pooled per group by mean and max (a random, untrained PointNet), plus a
  fixed sinusoidal code of the cell;
- :func:`encode_state`  robot state (8,) -> one token (1, 8), the identity.

:class:`Standardiser` is the fixed affine map the task puts after each of them (the targets
stay frozen: it is fitted once, from a fixed seeded sample of expert scenes,
when the task is built, see :meth:`.task.Tabletop.encode`). Raw, the encoders' outputs vary
very little across scenes, and a continuation target of so little variance was never learned
(the loss sat at the targets' variance: the model predicted the mean). Standardised, each
feature's deviation from its per-token mean has unit variance across scenes.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from .observe import STATE_DIM
from .scene import MARKER_Z, PAD_SIZE


def sinusoid_2d(rows: int, cols: int, width: int) -> Tensor:
    """A fixed 2-D position code (rows * cols, width): sin/cos of row and column at
    ``width // 4`` frequencies each, zero-padded to ``width``; row-major cell order."""
    r, c = torch.meshgrid(torch.arange(rows), torch.arange(cols), indexing="ij")
    n = max(rows, cols)
    freqs = torch.arange(1, width // 4 + 1, dtype=torch.float32) * math.pi / n      # (width/4,)
    parts = [f(v.reshape(-1, 1).float() * freqs) for v in (r, c) for f in (torch.sin, torch.cos)]
    pos = torch.cat(parts, dim=1)[:, :width]                                         # (R*C, <=width)
    return torch.nn.functional.pad(pos, (0, width - pos.shape[1]))


class FrozenImageEncoder:
    """Frozen patch embedding: image (S, S, 3) uint8 -> tokens ((S/p)^2, F) float32.

    token(r, c) = W @ (pixels(r, c) / 127.5 - 1) / sqrt(3 p^2)  +  pos(r, c), where W (F, 3p^2)
    is a fixed Gaussian matrix drawn from ``seed`` and pos the code of :func:`sinusoid_2d`.
    """

    def __init__(self, image_size: int = 32, patch: int = 8, width: int = 48, seed: int = 0):
        if image_size % patch:
            raise ValueError(f"image_size={image_size} must be a multiple of patch={patch}")
        self.image_size, self.patch, self.width = image_size, patch, width
        self.grid = image_size // patch
        g = torch.Generator().manual_seed(seed)
        self.W = torch.randn(width, 3 * patch * patch, generator=g)                 # (F, 3p^2)
        self.pos = sinusoid_2d(self.grid, self.grid, width)                          # (N_img, F)

    @property
    def n_tokens(self) -> int:
        return self.grid * self.grid

    def __call__(self, image: np.ndarray) -> Tensor:
        S, p, G = self.image_size, self.patch, self.grid
        if image.shape != (S, S, 3):
            raise ValueError(f"image must be ({S}, {S}, 3), got {image.shape}")
        x = torch.from_numpy(np.ascontiguousarray(image)).float() / 127.5 - 1        # (S, S, 3)
        patches = x.reshape(G, p, G, p, 3).permute(0, 2, 1, 3, 4).reshape(G * G, -1)  # (N, 3p^2)
        return patches @ self.W.T / math.sqrt(patches.shape[1]) + self.pos


class FrozenCloudEncoder:
    """Frozen grouped point encoder: cloud (N, 6) = (xyz, rgb) -> tokens (G*G, F) float32.

    Cell ``(i, j)`` of a fixed ``G x G`` grid over the table ``[0, 1]^2`` (row i along y,
    column j along x; points outside are clipped into the border cells) collects its points.
    Each point's input is ``u = (G (x - c_x), G (y - c_y), 4 z, 2 rgb - 1)`` (c the cell
    centre), its features ``f = ReLU(W u + b) / sqrt(F/2)`` with fixed Gaussian W (F/2, 6), b;
    the token is ``[mean_cell f ; max_cell f] + pos(i, j)`` (zeros for an empty cell).
    """

    def __init__(self, grid: int = 4, width: int = 48, seed: int = 1):
        if width % 2:
            raise ValueError(f"point-cloud token width must be even (mean and max halves), got {width}")
        self.grid, self.width = grid, width
        g = torch.Generator().manual_seed(seed)
        self.W = torch.randn(width // 2, 6, generator=g)                               # (F/2, 6)
        self.b = 0.5 * torch.randn(width // 2, generator=g)                            # (F/2,)
        self.pos = sinusoid_2d(grid, grid, width)                                      # (G*G, F)

    @property
    def n_tokens(self) -> int:
        return self.grid * self.grid

    def __call__(self, cloud: np.ndarray) -> Tensor:
        if cloud.ndim != 2 or cloud.shape[1] != 6:
            raise ValueError(f"cloud must be (N, 6) = (xyz, rgb), got {cloud.shape}")
        G, half = self.grid, self.width // 2
        pts = torch.as_tensor(np.asarray(cloud, dtype=np.float32))                     # (N, 6)
        ij = (pts[:, [1, 0]] * G).floor().clamp(0, G - 1)                              # (N, 2) row, col
        cell = (ij[:, 0] * G + ij[:, 1]).long()                                        # (N,)
        centre = (ij[:, [1, 0]] + 0.5) / G                                             # (N, 2) x, y
        u = torch.cat((G * (pts[:, :2] - centre), 4 * pts[:, 2:3], 2 * pts[:, 3:] - 1), dim=1)
        f = torch.relu(u @ self.W.T + self.b) / math.sqrt(half)                         # (N, F/2)
        count = torch.zeros(G * G).index_add_(0, cell, torch.ones(len(cell)))          # (G*G,)
        mean = torch.zeros(G * G, half).index_add_(0, cell, f) / count.clamp(min=1)[:, None]
        mx = torch.zeros(G * G, half).scatter_reduce_(0, cell[:, None].expand(-1, half), f, "amax",
                                                      include_self=False)
        return torch.cat((mean, mx), dim=1) + self.pos                                 # (G*G, F)


class PaletteCloudEncoder:
    """Frozen *semantic* point encoder: cloud (N, 6) -> one token per fixed anchor (3C, 12 + C + 2).

    The stand-in for a pretrained point-cloud encoder whose features already separate
    materials. Points are grouped by fixed anchors in (colour, height) space: the C reference
    colours (the block/pad palette, the table, the dark gripper; a point joins the nearest
    one) times three levels, *flat* (z < FLAT_Z: the table and pads, which lie at z = 0),
    *marker* (z within MARKER_TOL of MARKER_Z: the top faces of the thin relay markers lying on
    pads) and *raised* (every other point: blocks, gripper), so the red pad, the red marker and
    the red block land in different groups. (A block's side faces reach down to the table:
    with height *bands* for the flat and marker levels, a block's lowest side points joined
    the pad or marker group of its colour and dragged its mean off the pad or marker.) Token g
    holds
    ``[present, mass, mean x, mean y, mean z, min z, max z, std x, std y, rel x, rel y, rel z]``
    of its points (table units; mass = count / 32; rel = 4 * (mean - grasp point); zeros when
    empty) followed by the anchor's fixed identity code (one-hot colour, level flags marker
    and raised). Every group is always emitted, in a fixed order.

    ``per_colour=True``: one token per colour (C, 3 * 12 + C) holding the same statistics of
    its three groups side by side and the one-hot colour: the same numbers in a third of the
    tokens (every token is paid for in all three packed passes and the target stream). Such
    a token puts a pad's position beside the position of the marker *of its colour*, i.e. of
    the pad that names it: one relay hop is one attention from a position to the token whose
    marker lies there.

    ``objects=True`` (the task's default): one token per palette colour c (P, 3 * 3 + 4 + 2P + 4):
    ``[present, x, y]`` of its pad, its marker and its block, the block's mean z and rel xyz,
    the one-hot colour, then the relations read off the scene: which colours' markers lie on
    c's pad (one-hot, the relay pointer; read off the marker points, so markers of one colour
    on two pads are each seen on their own pad), whether a block is over c's pad, and
    ``[points, x, y]``: whether c's pad carries a marker and where the pad it names lies (the
    marker read as an arrow to that pad). The first hop from a pad is then a feature of the
    pad's own token; every further hop is one pointer step (find the token of the pad reached,
    read its arrow), as in pointer-chase, and an imagined hop keyframe names its pad.
    """

    FLAT_Z = 1e-7  # the table and pads are at z = 0 exactly; a block side point lands this low ~1e-6 of times
    MARKER_TOL = 1e-7  # float32 rounds MARKER_Z by ~2e-10; a block side point lands this close ~2e-6 of times
    LEVELS = 3

    def __init__(self, per_colour: bool = False, objects: bool = False):
        from .observe import GRIPPER_RGB, TABLE_RGB
        from .scene import PALETTE

        self.refs = np.concatenate([PALETTE, TABLE_RGB[None], GRIPPER_RGB[None]]).astype(np.float32)  # (C, 3)
        C, L = len(self.refs), self.LEVELS
        colour = np.repeat(np.eye(C, dtype=np.float32), L, axis=0)                        # (LC, C)
        level = np.tile(np.eye(L, dtype=np.float32)[:, 1:], (C, 1))                       # (LC, L-1)
        self.identity = np.concatenate((colour, level), axis=1)                           # (LC, C+L-1)
        self.per_colour, self.objects = per_colour or objects, objects
        self.n_objects = len(PALETTE)
        if objects:
            self.width = 3 * L + 4 + 2 * self.n_objects + 4
        else:
            self.width = L * 12 + C if per_colour else 12 + C + L - 1

    @property
    def n_tokens(self) -> int:
        if self.objects:
            return self.n_objects
        return len(self.refs) if self.per_colour else self.LEVELS * len(self.refs)

    def __call__(self, cloud: np.ndarray, grasp_point: np.ndarray | None = None) -> Tensor:
        if cloud.ndim != 2 or cloud.shape[1] != 6:
            raise ValueError(f"cloud must be (N, 6) = (xyz, rgb), got {cloud.shape}")
        C, L = len(self.refs), self.LEVELS
        n_groups = L * C
        pts = np.asarray(cloud, dtype=np.float32)                                        # (N, 6)
        xyz = pts[:, :3]
        colour = ((pts[:, None, 3:] - self.refs[None]) ** 2).sum(-1).argmin(1)               # (N,)
        marker = np.abs(xyz[:, 2] - np.float32(MARKER_Z)) <= self.MARKER_TOL             # (N,)
        level = np.where(xyz[:, 2] < self.FLAT_Z, 0, np.where(marker, 1, 2))             # (N,) 0/1/2
        group = L * colour + level                                                       # (N,)
        count = np.bincount(group, minlength=n_groups).astype(np.float64)                # (LC,)
        n = np.maximum(count, 1)[:, None]
        sums = np.stack([np.bincount(group, w, n_groups) for w in
                         (xyz[:, 0], xyz[:, 1], xyz[:, 2], xyz[:, 0] ** 2, xyz[:, 1] ** 2)], 1) / n  # (LC, 5)
        mean = sums[:, :3]                                                               # (LC, 3)
        std = np.sqrt(np.maximum(sums[:, 3:] - mean[:, :2] ** 2, 0))                     # (LC, 2)
        order = np.lexsort((xyz[:, 2], group))                          # by group, then z
        g_sorted = group[order]
        first = np.searchsorted(g_sorted, np.arange(n_groups))                           # (LC,)
        last = np.searchsorted(g_sorted, np.arange(n_groups), side="right") - 1
        z_sorted = xyz[order, 2]
        present = count > 0
        zmin = np.where(present, z_sorted[np.minimum(first, len(z_sorted) - 1)], 0)[:, None]
        zmax = np.where(present, z_sorted[np.maximum(last, 0)], 0)[:, None]
        g = np.zeros(3) if grasp_point is None else np.asarray(grasp_point, np.float64)
        rel = 4 * (mean - g)                                                             # (LC, 3)
        feats = np.concatenate((present[:, None], count[:, None] / 32, mean, zmin, zmax, std, rel), 1)
        feats = (feats * present[:, None]).astype(np.float32)                            # (LC, 12)
        if not self.per_colour:
            return torch.from_numpy(np.concatenate((feats, self.identity), 1))             # (LC, 12+C+L-1)
        if self.objects:     # the palette colours only: [present, x, y] per level, the raised z and rel
            P = self.n_objects
            f = feats.reshape(C, L, 12)[:P]                                              # (P, L, 12)
            xy = f[:, :, [0, 2, 3]].reshape(P, 3 * L)                                    # (P, 3L)
            # relations a semantic encoder reads off the scene: which colour's marker lies on
            # each pad (the relay pointer), and whether a block is over the pad
            pad, block = f[:, 0, 2:4], f[:, 2, 2:4]                                      # (P, 2) each
            has_pad, has_block = f[:, 0, 0] > 0, f[:, 2, 0] > 0                          # (P,) each

            def inside(q):  # (P pads, len q): q lies on the pad
                return np.abs(q[None] - pad[:, None]).max(-1) <= PAD_SIZE / 2

            # read off the marker *points* (not the marker groups' means: two pads may carry
            # markers of one colour, whose points then share a group)
            mk = (level == 1) & (colour < P)                                             # (N,)
            on = inside(xyz[mk, :2]) & has_pad[:, None]                                  # (P pads, N_m)
            marker_on = (on.astype(np.float32) @ np.eye(P, dtype=np.float32)[colour[mk]] > 0)  # (P, P)
            occupied = (inside(block) & has_block[None]).any(1) & has_pad               # (P,)
            # where each pad's marker points: the pad of the named colour (the mean, should two
            # markers lie on one pad)
            named = (marker_on & has_pad[None]).astype(np.float32)                      # (P, P)
            n_named = named.sum(1, keepdims=True)                                        # (P, 1)
            points_at = (named @ pad / np.maximum(n_named, 1)).astype(np.float32)        # (P, 2)
            return torch.from_numpy(np.concatenate(
                (xy, f[:, 2, 4:5], f[:, 2, 9:12], np.eye(P, dtype=np.float32), marker_on.astype(np.float32),
                 occupied.astype(np.float32)[:, None], (n_named > 0).astype(np.float32), points_at),
                1))                                                                      # (P, 3L+4+2P+4)
        # colour c's three groups side by side, one identity
        return torch.from_numpy(np.concatenate((feats.reshape(C, L * 12), self.identity[0::L, :C]), 1))


class Standardiser:
    """Fixed per-feature rescaling of token deviations: ``x -> mu + (x - mu) / s``.

    Fitted on ``samples`` (M, N, F) (M observations of N tokens of width F): ``mu`` (N, F) is
    the mean token, ``s_f`` (F,) the root of the across-example variance of feature f averaged
    over the N tokens, 1 for a feature that never varies (identity / position codes, which
    are therefore kept as they are). The per-token mean is kept, so the tokens stay as
    distinguishable as before; each varying feature's deviation gets unit variance across
    examples, pooled over tokens (rarely changing tokens stay rarely changing, no blow-up).
    """

    def __init__(self, samples: Tensor, eps: float = 1e-6):
        if samples.ndim != 3 or len(samples) < 2:
            raise ValueError(f"samples must be (M >= 2, N, F), got {tuple(samples.shape)}")
        x = samples.double()
        self.mean = x.mean(0).float()                                               # (N, F)
        var = x.var(0).mean(0)                                                      # (F,)
        self.scale = torch.where(var > eps, var.sqrt(), torch.ones_like(var)).float()  # (F,)

    def __call__(self, tokens: Tensor) -> Tensor:
        return self.mean + (tokens - self.mean) / self.scale


def encode_state(state: np.ndarray) -> Tensor:
    """Robot state (8,) -> one token (1, 8) float32 (identity; the values are already O(1))."""
    s = torch.as_tensor(np.asarray(state, dtype=np.float32))
    if s.shape != (STATE_DIM,):
        raise ValueError(f"robot state must have shape ({STATE_DIM},), got {tuple(s.shape)}")
    return s[None].clone()
