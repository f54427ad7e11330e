"""Mask heatmaps with segment labels (the Annotated Transformer's pictures, for the three passes).

:func:`layout` is the computation behind the notebook-02 widget: the mask of a pass for a
given K and block sizes, a pure function that the tests call too.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import ListedColormap

from ..masks import (
    Segment,
    continuation_mask,
    diffusion_mask,
    latent_encoding_mask,
    prefix_mask,
    reconstruction_mask,
)

PASSES = ("encoding", "continuation", "diffusion", "reconstruction", "inference")
SHORT = {"input": "x", "teacher": "s{}", "query": "q{}", "clean": "z{}*", "noisy": "z{}ᵗ",
         "target": "ŝ{}", "output": "y"}
SUB = str.maketrans("0123456789", "₀₁₂₃₄₅₆₇₈₉")
COLOURS = {"input": "#9e9e9e", "teacher": "#8d6e63", "query": "#ffb300", "clean": "#1e88e5",
           "noisy": "#e53935", "target": "#43a047", "output": "#8e24aa"}


def layout(kind: str, K: int = 3, x_len: int = 4, n_query: int = 2, step_len: int = 3,
           target_len: int = 2, target_text: bool = True, y_len: int = 2, y_text: bool = True,
           samples: int = 1):
    """The mask and segments of pass ``kind`` (one of PASSES) for a uniform layout
    (``samples``: noisy draws per block of the diffusion pass)."""
    if kind == "encoding":
        return latent_encoding_mask([step_len] * max(K, 1), n_query)
    if kind == "continuation":
        n = max(K - 1, 0)
        return continuation_mask(x_len, n_query, K, [target_len] * n, [target_text] * n, y_len, y_text)
    if kind == "reconstruction":
        return reconstruction_mask(x_len, n_query, K, [target_len] * K, [target_text] * K, y_len, y_text)
    if kind == "diffusion":
        return diffusion_mask(x_len, n_query, K, samples)
    if kind == "inference":
        return prefix_mask(x_len, n_query, K, y_len, y_text)
    raise ValueError(f"kind must be one of {PASSES}, got {kind!r}")


def label(seg: Segment) -> str:
    """'z₂*' for clean block 2, 'x' for the input, ..."""
    s = SHORT[seg.kind]
    return s if seg.step is None else s.format(str(seg.step).translate(SUB))


def plot_mask(mask, segments: list[Segment], ax=None, title: str | None = None, labels: bool = True):
    """Draw ``mask`` (rows read columns) with a coloured band and a label per segment."""
    m = np.asarray(mask, dtype=float)
    L = m.shape[0]
    if ax is None:
        _, ax = plt.subplots(figsize=(4.8, 4.8))
    ax.imshow(m, cmap=ListedColormap(["#f5f5f5", "#263238"]), vmin=0, vmax=1, interpolation="nearest")
    for seg in segments:
        for edge in (seg.start - 0.5,):
            ax.axhline(edge, color="white", lw=1)
            ax.axvline(edge, color="white", lw=1)
        c = COLOURS[seg.kind]
        ax.add_patch(plt.Rectangle((-2.5, seg.start - 0.5), 1.6, seg.length, color=c, clip_on=False))
        ax.add_patch(plt.Rectangle((seg.start - 0.5, -2.5), seg.length, 1.6, color=c, clip_on=False))
        if labels:
            mid = (seg.start + seg.stop - 1) / 2
            ax.text(-3, mid, label(seg), ha="right", va="center", fontsize=8)
            ax.text(mid, L + 0.2, label(seg), ha="center", va="top", fontsize=8)
    ax.set_xlim(-2.6, L - 0.5)
    ax.set_ylim(L - 0.5, -2.6)
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=10)
    return ax


def plot_passes(K: int = 3, **kw):
    """The three training masks side by side; returns the figure."""
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.8))
    for ax, kind, title in zip(axes, ("encoding", "continuation", "diffusion"),
                               ("latent encoding  [s₁; q; …; s_K; q]",
                                "continuation  [x; z₁*; s₂; z₂*; …; y]",
                                "diffusion  [x; z₁ᵗ; z₁*; …; z_Kᵗ; z_K*]"), strict=True):
        mask, segs = layout(kind, K=K, **kw)
        plot_mask(mask, segs, ax=ax, title=title)
    fig.tight_layout()
    return fig
