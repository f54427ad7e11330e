"""Pass 3, the diffusion pass: ``[x; z_1^t; z_1*; ...; z_K^t; z_K*] -> L_diff`` (paper Eq. 4).

Every thought block appears clean (``sg(z_i*)``, which later blocks read) and, before it, as
``M = diffusion_samples`` noisy copies ``z_i^t`` whose velocity (or clean estimate) the
generator learns; the rules: ``docs/design.md#diffusion``. As :mod:`.continuation`, in three
steps, so that the pass can share a backbone call with pass 2 (:meth:`.model.UniLaDiR.loss`):

* :func:`layout`: the mask and the segments of every example (:func:`.masks.diffusion_mask`);
* :func:`fill`: the generator's noisy inputs drawn, every segment's inputs put on the canvas,
  and the rows of the noisy blocks noted (:class:`Draws`);
* :func:`loss`: the generator's loss read at those rows of the backbone's hidden states.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .generators import NoisyBlocks
from .masks import Segment, diffusion_mask
from .packing import Canvas


@dataclass
class Draws:
    """What :func:`fill` drew and where it put it: the generator's training inputs ``nb``
    (noisy blocks in copy-major order, ``m * N + n``), and the canvas spans of the noisy blocks
    in that same order."""

    nb: NoisyBlocks
    noisy_spans: list[tuple[int, int, int]]
    N: int


def layout(cfg, xs: list[Tensor], Ks: list[int]) -> list[tuple[Tensor, list[Segment]]]:
    """The diffusion mask and segments of every example: x, then M noisy copies and the clean
    block of each of its K_b blocks."""
    return [diffusion_mask(x.shape[0], cfg.n_query, K, cfg.diffusion_samples)
            for x, K in zip(xs, Ks, strict=True)]


def fill(model, canvas: Canvas, segments: list, z_star: list[Tensor], xs: list[Tensor]) -> Draws:
    """Draw the noisy blocks (the generator's noise: ``model.noise_seeds`` or torch's RNG) and
    put every segment's inputs on the canvas. ``segments[b]`` are example b's segments on this
    canvas; without an input segment (x held by another pass, :func:`.packing.share_input`)
    x is not put again."""
    cfg = model.cfg
    Ks = [z.shape[0] for z in z_star]
    z_all = torch.cat([z for z in z_star if z.shape[0]])                 # (N, Q, d)
    N = z_all.shape[0]
    nb = model.generator.training_inputs(z_all, cfg.diffusion_samples, model.noise_seeds)  # sg(z*)
    noisy = model.embed.block(nb.z_in, "noisy", nb.t)                    # (M * N, Q, D)
    clean = model.embed.block(z_all.detach(), "clean")                   # (N, Q, D)
    spans: dict[str, list] = {"input": [], "noisy": [], "clean": []}
    src: dict[str, list[int]] = {"noisy": [], "clean": []}     # rows of the noisy / clean blocks
    n0 = 0
    for b, segs in enumerate(segments):
        copy = 0                                               # draw m of a block: row m * N + n
        for seg in segs:
            spans[seg.kind].append((b, seg.start, seg.length))
            if seg.kind == "noisy":
                src["noisy"].append(copy * N + n0 + seg.step - 1)
                copy += 1
            elif seg.kind == "clean":
                src["clean"].append(n0 + seg.step - 1)
                copy = 0
        n0 += Ks[b]
    if spans["input"]:
        canvas.put_spans(spans["input"], torch.cat(xs))
    for kind, blocks in (("noisy", noisy), ("clean", clean)):
        canvas.put_spans(spans[kind], blocks[torch.tensor(src[kind])].reshape(-1, cfg.hidden_size))
    by_draw = [spans["noisy"][j] for j in sorted(range(len(src["noisy"])), key=src["noisy"].__getitem__)]
    return Draws(nb, by_draw, N)


def loss(model, h: Tensor, canvas: Canvas, draws: Draws, estimates: bool = False):
    """``L_diff`` from the hidden states h (R*L, D); with ``estimates`` also the generator's
    clean estimate of every block from its first draw, detached: ``(loss, z_hat (N, Q, d))``."""
    Q = model.cfg.n_query
    pred = model.heads.velocity(h[canvas.rows(draws.noisy_spans, h.device).view(-1, Q)])  # as nb
    out = model.generator.loss(pred, draws.nb)
    if not estimates:
        return out
    return out, model.generator.estimate(pred.detach(), draws.nb)[: draws.N]


def diffusion_loss(model, z_star: list[Tensor], xs: list[Tensor], estimates: bool = False):
    """Pass 3 on its own: layout, canvas, fill, one backbone call, :func:`loss`."""
    layouts = layout(model.cfg, xs, [z.shape[0] for z in z_star])
    canvas = Canvas(layouts, model.cfg.hidden_size, model.embed.latent_in.weight)
    draws = fill(model, canvas, [segs for _, segs in layouts], z_star, xs)
    return loss(model, model._run(canvas.build()), canvas, draws, estimates)
