"""viz.masks: the widget's layout function and the heatmaps (drawn headless)."""

import matplotlib

matplotlib.use("Agg")

import pytest  # noqa: E402
import torch  # noqa: E402

from unildr_lab import masks  # noqa: E402
from unildr_lab.viz.masks import PASSES, label, layout, plot_mask, plot_passes  # noqa: E402


@pytest.mark.parametrize("kind", PASSES)
@pytest.mark.parametrize("K", [0, 1, 4])
def test_layout_matches_library(kind, K):
    mask, segs = layout(kind, K=K, x_len=3, n_query=2, step_len=2, target_len=3)
    if kind == "continuation":
        ref, _ = masks.continuation_mask(3, 2, K, [3] * max(K - 1, 0), [True] * max(K - 1, 0), 2, True)
    elif kind == "diffusion":
        ref, _ = masks.diffusion_mask(3, 2, K)
    elif kind == "encoding":
        ref, _ = masks.latent_encoding_mask([2] * max(K, 1), 2)
    elif kind == "reconstruction":
        ref, _ = masks.reconstruction_mask(3, 2, K, [3] * K, [True] * K, 2, True)
    else:
        ref, _ = masks.prefix_mask(3, 2, K, 2, True)
    assert torch.equal(mask, ref)
    assert segs[-1].stop == mask.shape[0]


def test_labels():
    _, segs = layout("diffusion", K=2, x_len=2, n_query=1)
    assert [label(s) for s in segs] == ["x", "z₁ᵗ", "z₁*", "z₂ᵗ", "z₂*"]


def test_plots_draw():
    fig = plot_passes(K=2)
    assert len(fig.axes) == 3
    mask, segs = layout("continuation", K=2)
    ax = plot_mask(mask, segs, title="t")
    assert ax.get_title() == "t"
    assert len(ax.texts) == 2 * len(segs)
