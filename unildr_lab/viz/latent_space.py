"""The shared latent space, looked at: thought tokens of many chains, their 2-D maps, and how
well the source modality can be read off a token (notebooks 01 and 04).

The paper's claim (§3.1, Figure 4) is that one encoder puts the steps of every modality into
*one* space. Two pictures and one number test it here:

* :func:`collect_thoughts` gathers the tokens ``z_i*`` of many examples (and optionally the
  generated ``z_i``) into a tidy :class:`ThoughtTokens` record, one row per thought token;
* :func:`embed_2d` maps them to 2-D (PCA or t-SNE) and :func:`plot_thoughts` colours the map
  by source modality, step or example;
* :func:`separability` is the cross-validated k-NN accuracy of predicting the source modality
  from a token, next to the chance rate. A separate-encoder model gives each modality its own
  region (accuracy near 1); a unified one mixes them more. :func:`plot_comparison` shows two
  models side by side with their numbers in the titles.
"""

from __future__ import annotations

from dataclasses import dataclass

import matplotlib.pyplot as plt
import numpy as np
import torch

LABELS = ("modality", "step", "example", "token", "source")
MODALITY_COLOURS = {"text": "#1e88e5", "image": "#e53935", "pointcloud": "#43a047", "state": "#8e24aa"}


@dataclass
class ThoughtTokens:
    """One row per thought token; every array has length N.

    tokens:   (N, d_latent) float32, the token itself
    modality: (N,) str, modality of the teacher step s_i the block stands for
    step:     (N,) int, i (1-based block index)
    example:  (N,) int, index of the example in the list given
    token:    (N,) int, position inside the block, 0 .. Q-1
    source:   (N,) str, "encoded" (z_i* from the encoder) or "generated" (z_i from the sampler)
    """

    tokens: np.ndarray
    modality: np.ndarray
    step: np.ndarray
    example: np.ndarray
    token: np.ndarray
    source: np.ndarray

    def __len__(self) -> int:
        return int(self.tokens.shape[0])

    def labels(self, by: str) -> np.ndarray:
        """The label column ``by`` (one of LABELS): (N,)."""
        if by not in LABELS:
            raise ValueError(f"by must be one of {LABELS}, got {by!r}")
        return getattr(self, by)

    def select(self, keep) -> ThoughtTokens:
        """The rows where ``keep`` (N,) bool is true (or the given row indices)."""
        return ThoughtTokens(*(getattr(self, f)[keep] for f in ("tokens",) + LABELS))

    def separability(self, by: str = "modality", **kw) -> Separability:
        """:func:`separability` of this record's tokens against label ``by``, folds grouped by
        example (no fold holds tokens of an example that another fold trained on)."""
        return separability(self.tokens, self.labels(by), groups=self.example, **kw)


def _rows(blocks: torch.Tensor, ex, b: int, source: str) -> dict[str, np.ndarray]:
    """Rows of one example's chain blocks (K, Q, d); block i carries the modality of step i."""
    K, Q, d = blocks.shape
    mods = [ex.steps[i].modality for i in range(K)]
    return dict(tokens=blocks.detach().float().cpu().numpy().reshape(K * Q, d),
                modality=np.repeat(np.array(mods, dtype=object), Q),
                step=np.repeat(np.arange(1, K + 1), Q),
                example=np.full(K * Q, b),
                token=np.tile(np.arange(Q), K),
                source=np.full(K * Q, source, dtype=object))


def collect_thoughts(model, examples, sources: tuple[str, ...] = ("encoded",), seed: int = 0,
                     steps: int | None = None, method: str | None = None,
                     batch_size: int = 64) -> ThoughtTokens:
    """Thought tokens of ``examples`` as a :class:`ThoughtTokens` record.

    sources: "encoded" reads ``z_i* = model.encode(examples)``; "generated" runs the sampler
    for exactly the teacher's K blocks (``force_blocks``, noise from a torch.Generator seeded
    with ``seed``), so generated block i is comparable with z_i* and labelled with step i.
    steps / method: the ODE of the generated blocks (default: the config's).
    """
    bad = [s for s in sources if s not in ("encoded", "generated")]
    if bad or not sources:
        raise ValueError(f"sources must be a non-empty subset of ('encoded', 'generated'), got {sources!r}")
    if not examples:
        raise ValueError("collect_thoughts: no examples")
    was_training = model.training
    model.eval()
    parts = []
    try:
        gen_rng = torch.Generator().manual_seed(seed)
        for start in range(0, len(examples), batch_size):
            chunk = examples[start: start + batch_size]
            chains = {}
            if "encoded" in sources:
                with torch.no_grad():
                    chains["encoded"] = model.encode(chunk)                     # list of (K_b, Q, d)
            if "generated" in sources:
                g = model.generate(chunk, steps=steps, method=method, generator=gen_rng,
                                   force_blocks=[ex.n_steps for ex in chunk], decode=False)
                chains["generated"] = g.latents                                 # list of (K_b, Q, d)
            for source in sources:
                for j, (ex, z) in enumerate(zip(chunk, chains[source], strict=True)):
                    if z.shape[0]:
                        parts.append(_rows(z, ex, start + j, source))
    finally:
        model.train(was_training)
    if not parts:
        raise ValueError("collect_thoughts: the examples have no reasoning steps (K = 0 everywhere), "
                         "or the model has no latent chain (reasoning=False)")
    cols = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return ThoughtTokens(**cols)


# --- 2-D maps -----------------------------------------------------------------------------
def embed_2d(tokens: np.ndarray, method: str = "pca", seed: int = 0,
             perplexity: float | None = None) -> np.ndarray:
    """Map tokens (N, d) to (N, 2) by ``pca`` or ``tsne`` (perplexity default min(30, (N-1)/3))."""
    X = np.asarray(tokens, dtype=np.float64)
    if X.ndim != 2 or len(X) < 3:
        raise ValueError(f"embed_2d needs (N >= 3, d) tokens, got {X.shape}")
    if method == "pca":
        from sklearn.decomposition import PCA
        return PCA(n_components=2, random_state=seed).fit_transform(X)
    if method == "tsne":
        from sklearn.manifold import TSNE
        p = min(30.0, (len(X) - 1) / 3) if perplexity is None else perplexity
        return TSNE(n_components=2, perplexity=p, init="pca", random_state=seed).fit_transform(X)
    raise ValueError(f"method must be 'pca' or 'tsne', got {method!r}")


# --- the separability number ---------------------------------------------------------------
@dataclass(frozen=True)
class Separability:
    """Cross-validated k-NN accuracy of predicting a label from a token.

    accuracy: mean held-out accuracy over the folds
    chance:   share of the most frequent label (what always guessing it scores)
    k, folds, n: neighbours, folds actually used, tokens
    """

    accuracy: float
    chance: float
    k: int
    folds: int
    n: int

    def __float__(self) -> float:
        return self.accuracy

    def __str__(self) -> str:
        return f"k-NN acc {self.accuracy:.2f} (chance {self.chance:.2f})"


def separability(tokens: np.ndarray, labels, k: int = 5, folds: int = 5, groups=None,
                 seed: int = 0) -> Separability:
    """How well ``labels`` (N,) can be predicted from ``tokens`` (N, d) by k-NN (Euclidean).

    Stratified k-fold; with ``groups`` (N,) (e.g. the example index) no group is split across
    folds, so the Q tokens of one block cannot vouch for each other. Folds are capped by the
    smallest class (or the number of groups) and k by the smallest training fold.
    """
    from sklearn.model_selection import StratifiedGroupKFold, StratifiedKFold, cross_val_score
    from sklearn.neighbors import KNeighborsClassifier

    X = np.asarray(tokens, dtype=np.float64)
    y = np.asarray(labels).astype(str)
    if X.ndim != 2 or len(X) != len(y):
        raise ValueError(f"tokens (N, d) and labels (N,) must match, got {X.shape} and {y.shape}")
    classes, counts = np.unique(y, return_counts=True)
    if len(classes) < 2:
        raise ValueError(f"separability needs at least 2 labels, got {list(classes)}")
    if groups is None:
        n_folds = int(min(folds, counts.min()))
        cv = StratifiedKFold(n_splits=n_folds, shuffle=True, random_state=seed) if n_folds >= 2 else None
    else:
        groups = np.asarray(groups)
        n_folds = int(min(folds, len(np.unique(groups))))
        cv = (StratifiedGroupKFold(n_splits=n_folds, shuffle=True, random_state=seed)
              if n_folds >= 2 else None)
    if cv is None:
        raise ValueError("separability needs at least 2 tokens of each label (2 groups with groups=)")
    k_used = int(max(1, min(k, len(X) - len(X) // n_folds - 1)))
    scores = cross_val_score(KNeighborsClassifier(n_neighbors=k_used), X, y, cv=cv, groups=groups)
    return Separability(float(scores.mean()), float(counts.max() / counts.sum()), k_used, n_folds, len(X))


# --- plots ---------------------------------------------------------------------------------
def _colours(values: np.ndarray) -> dict:
    cats = sorted(set(values.tolist()), key=lambda v: (isinstance(v, str), v))
    if all(c in MODALITY_COLOURS for c in cats):
        return {c: MODALITY_COLOURS[c] for c in cats}
    cmap = plt.get_cmap("tab10" if len(cats) <= 10 else "tab20" if len(cats) <= 20 else "viridis")
    n = max(len(cats) - 1, 1)
    return {c: cmap(i if len(cats) <= 20 else i / n) for i, c in enumerate(cats)}


def plot_embedding(xy: np.ndarray, labels, ax=None, title: str | None = None, legend: bool = True,
                   size: float = 10.0):
    """Scatter xy (N, 2) with one colour per label value (N,); returns the axes."""
    xy = np.asarray(xy)
    labels = np.asarray(labels, dtype=object)
    if ax is None:
        _, ax = plt.subplots(figsize=(4.5, 4.2))
    colours = _colours(labels)
    for value, c in colours.items():
        m = labels == value
        ax.scatter(xy[m, 0], xy[m, 1], s=size, color=c, alpha=0.75, lw=0, label=str(value))
    if legend and len(colours) <= 20:
        ax.legend(fontsize=7, markerscale=1.5, frameon=False, loc="best")
    ax.set_xticks([])
    ax.set_yticks([])
    if title:
        ax.set_title(title, fontsize=10)
    return ax


def plot_thoughts(record: ThoughtTokens, by=("modality", "step", "example"), method: str = "pca",
                  xy: np.ndarray | None = None, seed: int = 0):
    """One map of the record per colouring in ``by``; returns the figure."""
    by = (by,) if isinstance(by, str) else tuple(by)
    xy = embed_2d(record.tokens, method, seed) if xy is None else xy
    fig, axes = plt.subplots(1, len(by), figsize=(4.4 * len(by), 4.2), squeeze=False)
    for ax, name in zip(axes[0], by, strict=True):
        title = f"{method.upper()}, coloured by {name}"
        if name == "modality" and len(set(record.modality.tolist())) > 1:
            title += f"\n{record.separability('modality', seed=seed)}"
        plot_embedding(xy, record.labels(name), ax=ax, title=title)
    fig.tight_layout()
    return fig


def plot_comparison(records: dict[str, ThoughtTokens], by: str = "modality", method: str = "pca",
                    seed: int = 0, k: int = 5):
    """Models side by side (e.g. ``{"unified": r1, "separate": r2}``), each map coloured by
    ``by`` with its separability of the source modality in the title; returns the figure."""
    fig, axes = plt.subplots(1, len(records), figsize=(4.6 * len(records), 4.3), squeeze=False)
    for ax, (name, rec) in zip(axes[0], records.items(), strict=True):
        sep = rec.separability("modality", k=k, seed=seed)
        plot_embedding(embed_2d(rec.tokens, method, seed), rec.labels(by), ax=ax,
                       title=f"{name} ({method.upper()})\n{sep}")
    fig.tight_layout()
    return fig
