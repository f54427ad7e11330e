"""The joint loss of :meth:`UniLaDiR.loss` computed the naive way: one forward pass per stream.

``model.loss`` packs every stream of an example into three passes
(docs/design.md#the-three-packed-passes-and-their-masks). This module
computes the same :class:`LossTerms` without packing, as a user would who builds, for each
stream, its own sequence holding exactly the prefix that stream may read:

    encoding      step i          [s_i; q]                              -> z_i*
    continuation  target i (2..K) [x; z_1*; ...; z_{i-1}*; s_i]         -> cont
                  output          [x; z_1*; ...; z_K*; y]               -> out, stop
    diffusion     noisy block i   [x; sg(z_1*); ...; sg(z_{i-1}*); z_i^t] -> diff

Inside such a sequence ``x`` is causal, clean blocks are block-causal, and the last segment
reads everything before it and itself (causal if text): :func:`unildr_lab.masks.prefix_mask`.
Plain positions ``0..n-1`` are exactly the inference positions the packed passes give those
tokens, so each stream sees the same inputs, positions and visible prefix as when packed, and
the terms agree up to float rounding (``tests/test_reference.py``; the diffusion and action
noise are drawn in the same order, so the same seed gives the same draws).

Sequences of the same stream index are batched across the examples of the batch (right-
padded), so ``benchmarks/run.py`` compares packing *streams* against looping over them, not
batching examples against looping over those. Supports ``latent_target='cont'`` (the method).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from . import flow
from .chain import Example
from .masks import pad_masks, prefix_mask
from .model import LossTerms, UniLaDiR
from .numerics import at_least_f32
from .vocab import EOT


def reference_loss(model: UniLaDiR, examples: list[Example], diffusion: bool = True,
                   validate: bool = True) -> LossTerms:
    """Same terms as ``model.loss(examples, diffusion)``, from one forward pass per stream."""
    cfg = model.cfg
    if cfg.latent_target != "cont":
        raise ValueError(f"reference_loss supports latent_target='cont', got {cfg.latent_target!r}")
    if cfg.latent_noise and model.training:
        raise ValueError("reference_loss does not draw the training noise of latent_noise > 0")
    if validate:
        model.validate(examples)
    z_star = reference_encode(model, examples)
    xs = model._x_embeds(examples)                                              # list of (x_len_b, D)
    cont, out, stop = _continuation(model, examples, z_star, xs)
    diff = _diffusion(model, z_star, xs) if diffusion and cfg.reasoning else cont * 0
    total = cont + cfg.lambda_y * out + cfg.lambda_stop * stop + cfg.lambda_diff * diff
    return LossTerms(cont, out, stop, diff, total)


def reference_encode(model: UniLaDiR, examples: list[Example]) -> list[Tensor]:
    """z* of every example, one encoder pass ``[s_i; q]`` per step index i: list of (K_b, Q, d)."""
    cfg = model.cfg
    if model.encoder is None:
        return model.encode(examples)
    encoder, fixed = model.encoder, False
    if getattr(model, "encoder_fixed", None) is not None and bool(model.encoder_fixed):
        encoder, fixed = model.fixed_encoder, True
    z: list[list[Tensor | None]] = [[None] * ex.n_steps for ex in examples]
    for group, path in encoder.paths.items():
        for i in range(max(ex.n_steps for ex in examples)):
            jobs = [(b, [i], [ex.steps[i]]) for b, ex in enumerate(examples)
                    if ex.n_steps > i and cfg.encoder_group(ex.steps[i].modality) == group]
            if not jobs:
                continue
            with torch.set_grad_enabled(torch.is_grad_enabled() and not fixed):
                where, zs = path(jobs, model.backbone, model.embed.features)
                for (b, j), zi in zip(where, zs, strict=True):
                    z[b][j] = zi                                                  # (Q, d)
    empty = model.embed.latent_in.weight.new_zeros(0, cfg.n_query, cfg.d_latent)
    return [torch.stack(zs) if zs else empty for zs in z]                       # type: ignore[arg-type]


def _run(model: UniLaDiR, seqs: list[Tensor], masks: list[Tensor],
         experts: list[Tensor] | None = None) -> list[Tensor]:
    """One backbone pass over sequences (L_j, D) with masks (L_j, L_j), right-padded into one
    batch at positions ``0..L_j-1``; returns the hidden states (L_j, D) of each."""
    lens = [s.shape[0] for s in seqs]
    L = max(lens)
    emb = torch.stack([F.pad(s, (0, 0, 0, L - n)) for s, n in zip(seqs, lens, strict=True)])  # (B, L, D)
    mask, _ = pad_masks(masks)                                                  # (B, L, L)
    pos = torch.arange(L, device=emb.device).expand(len(seqs), L)               # (B, L)
    exp = None
    if model.cfg.mot:
        exp = torch.stack([F.pad(e, (0, L - n)) for e, n in zip(experts, lens, strict=True)])  # (B, L)
    h = model.backbone(emb, mask.to(emb.device), pos, exp)                      # (B, L, D)
    return [h[j, :n] for j, n in enumerate(lens)]


def _prefix(x: Tensor, clean: Tensor | None, m: int) -> Tensor:
    """``[x; z_1; ...; z_m]`` embedded: (x_len + m * Q, D); clean is (K, Q, D)."""
    if m == 0:
        return x
    return torch.cat((x, clean[:m].reshape(-1, x.shape[-1])))


def _continuation(model: UniLaDiR, examples, z_star, xs) -> tuple[Tensor, Tensor, Tensor]:
    cfg, emb, heads = model.cfg, model.embed, model.heads
    Q = cfg.n_query
    Ks = [z.shape[0] for z in z_star]
    clean = [emb.block(z, "clean") if K else None for z, K in zip(z_star, Ks, strict=True)]  # (K, Q, D)
    if cfg.output == "action":   # drawn exactly as in ActionHead.training_inputs
        a = torch.stack([ex.output.data for ex in examples]).to(emb.latent_in.weight)  # (B, H, A)
        eps, t = torch.randn_like(a), torch.rand(a.shape[0], dtype=a.dtype)
        act_in = emb.actions(flow.interpolate(eps, a, t), t)                   # (B, H, D)
        act_v = model.action_flow.head_target(eps, a)                          # (B, H, A)
    h0 = xs[0]
    text_sum, cont_sum, count = h0.new_zeros(()), h0.new_zeros(()), 0
    # target stream of step i (2..K) reads x and the clean blocks < i
    for i in range(2, max(Ks, default=0) + 1):
        members = [b for b, K in enumerate(Ks) if K >= i]
        seqs, masks = [], []
        for b in members:
            step = examples[b].steps[i - 1]
            T, text = step.gt.shape[0], step.modality == "text"
            tail = (emb.text_stream(step.gt, "target") if text
                    else emb.target_placeholders(step.modality, T))                # (T, D)
            seqs.append(torch.cat((_prefix(xs[b], clean[b], i - 1), tail)))
            masks.append(prefix_mask(xs[b].shape[0], Q, i - 1, T, text)[0])
        for b, h in zip(members, _run(model, seqs, masks, _zeros(seqs)), strict=True):
            step = examples[b].steps[i - 1]
            h_t = h[-step.gt.shape[0]:]                                           # (T, D)
            if step.modality == "text":
                text_sum = text_sum + F.cross_entropy(at_least_f32(heads.lm(h_t)), step.gt, reduction="sum")
            else:
                err = at_least_f32(heads.targets[step.modality](h_t)) - at_least_f32(step.gt)
                cont_sum = cont_sum + err.pow(2).mean(-1).sum()
            count += h_t.shape[0]
    cont = (text_sum + cont_sum) / max(count, 1)
    # the output stream reads x and every clean block; x's and the blocks' last rows decide <bot>
    seqs, masks, experts, tails = [], [], [], []
    for b, ex in enumerate(examples):
        if cfg.output == "text":
            labels = torch.cat((ex.output.data, ex.output.data.new_full((1,), EOT)))
            tail, n_ctx = emb.text_stream(labels, "output"), 0
        else:
            ctx = model.context_embeds(ex)                                       # (C, D)
            tail, n_ctx = torch.cat((ctx, act_in[b])), ctx.shape[0]
        pre = _prefix(xs[b], clean[b], Ks[b])
        seqs.append(torch.cat((pre, tail)))
        masks.append(prefix_mask(xs[b].shape[0], Q, Ks[b], tail.shape[0], cfg.output == "text")[0])
        experts.append(torch.cat((pre.new_zeros(pre.shape[0], dtype=torch.long),
                                  pre.new_ones(tail.shape[0], dtype=torch.long))))
        tails.append((tail.shape[0], n_ctx))
    hs = _run(model, seqs, masks, experts)
    y_rows = torch.cat([h[-n + c:] for h, (n, c) in zip(hs, tails, strict=True)])  # (sum y, D)
    if cfg.output == "text":
        labels = torch.cat([torch.cat((ex.output.data, ex.output.data.new_full((1,), EOT)))
                            for ex in examples])
        out = F.cross_entropy(at_least_f32(heads.lm(y_rows)), labels)
    else:
        out = F.mse_loss(at_least_f32(heads.action(y_rows)), at_least_f32(act_v.reshape(-1, act_v.shape[-1])))
    if not cfg.reasoning:
        return cont, out, h0.new_zeros(())
    stop_rows, more = [], []
    for b, h in enumerate(hs):
        ends = [xs[b].shape[0] - 1] + [xs[b].shape[0] + j * Q - 1 for j in range(1, Ks[b] + 1)]
        stop_rows.append(h[ends])                                                # (K_b + 1, D)
        more += [int(j < Ks[b]) for j in range(Ks[b] + 1)]
    stop = heads.stop_loss(torch.cat(stop_rows), torch.tensor(more, device=h0.device))
    return cont, out, stop


def _diffusion(model: UniLaDiR, z_star, xs) -> Tensor:
    cfg, emb = model.cfg, model.embed
    Q = cfg.n_query
    Ks = [z.shape[0] for z in z_star]
    if sum(Ks) == 0:
        return emb.latent_in.weight.new_zeros(())
    z_all = torch.cat([z for z in z_star if z.shape[0]])                        # (N, Q, d)
    N, M = z_all.shape[0], cfg.diffusion_samples
    nb = model.generator.training_inputs(z_all, M)                              # same draws as model.loss
    noisy = emb.block(nb.z_in, "noisy", nb.t)                                   # (M * N, Q, D), copy-major
    clean = emb.block(z_all.detach(), "clean")                                  # (N, Q, D)
    first = [sum(Ks[:b]) for b in range(len(Ks))]                               # row of each z_1 in z_all
    pred: list[Tensor | None] = [None] * (M * N)
    # every draw m of noisy block i reads x, the clean blocks < i and itself, one sequence each
    for m in range(M):
        for i in range(1, max(Ks) + 1):
            members = [b for b, K in enumerate(Ks) if K >= i]
            seqs = [torch.cat((_prefix(xs[b], clean[first[b]: first[b] + Ks[b]], i - 1),
                               noisy[m * N + first[b] + i - 1])) for b in members]
            masks = [prefix_mask(xs[b].shape[0], Q, i - 1, Q, False)[0] for b in members]
            for b, h in zip(members, _run(model, seqs, masks, _zeros(seqs)), strict=True):
                pred[m * N + first[b] + i - 1] = h[-Q:]                           # (Q, D)
    v_hat = model.heads.velocity(torch.stack(pred))                             # (M * N, Q, d)
    return model.generator.loss(v_hat, nb)


def _zeros(seqs: list[Tensor]) -> list[Tensor]:
    """Expert ids of sequences that hold only reasoning tokens: (L_j,) zeros each."""
    return [s.new_zeros(s.shape[0], dtype=torch.long) for s in seqs]
