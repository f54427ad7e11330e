"""Pass 2, continuation prediction: ``[x; z_1*; s_2; z_2*; ...; z_K*; y] -> L_cont, L_out, stop CE``.

The sequence (``docs/design.md#the-three-packed-passes-and-their-masks``) holds x, the clean
thought blocks the encoder made, the *target streams* that predict the teacher steps from the
blocks before them (``latent_target``: ``cont`` predicts s_{i+1} from z_<=i, ``recon``
reconstructs s_i from z_<=i, ``frozen`` has none) and the output stream y (the answer, or the
action stream of :mod:`.action_head`). Every example's sequence is packed into rows of one
batch (:class:`.packing.Canvas`), so the pass is one backbone call (in training shared with
pass 3, :meth:`.model.UniLaDiR._continuation_and_diffusion`), in three steps:

* :func:`layout`: the mask and the segments of every example (:mod:`.masks`);
* :func:`fill`: the inputs of every segment put on the canvas, and the rows and labels of each
  loss noted (:class:`Gather`);
* :func:`losses`: the loss terms read at the noted rows of the backbone's hidden states.

:mod:`.reference` computes the same losses one sequence at a time, without packing.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from . import mot
from .chain import Example
from .masks import continuation_mask, prefix_mask, reconstruction_mask
from .numerics import at_least_f32
from .packing import Canvas
from .vocab import EOT


def output_length(cfg, ex: Example) -> int:
    """Length of the y stream: ``[<sot>; a_1..a_n]`` for text; for actions the output context
    (e.g. the current robot state) followed by H action queries."""
    if cfg.output == "text":
        return ex.output.length + 1
    return sum(p.length for p in ex.output_context) + cfg.action_horizon


def target_steps(latent_target: str, K: int) -> list[int]:
    """The teacher steps (0-based) whose target streams an example of K blocks holds."""
    if latent_target == "cont":
        return list(range(1, K))        # steps 2..K (0-based indices)
    if latent_target == "recon":
        return list(range(K))           # every step reconstructs itself
    return []                           # frozen: no intermediate objective


class Gather:
    """Flat row indices and labels of each loss, collected while the canvas is filled."""

    def __init__(self):
        self._idx: dict[str, list[range]] = {}
        self._lab: dict[str, list] = {}

    def add(self, key: str, rows: range, label) -> None:
        self._idx.setdefault(key, []).append(rows)
        self._lab.setdefault(key, []).append(label)

    def __contains__(self, key: str) -> bool:
        return key in self._idx

    def keys(self, prefix: str) -> list[str]:
        return sorted(k for k in self._idx if k.startswith(prefix))

    def get(self, key: str, device) -> tuple[Tensor, Tensor]:
        idx = torch.tensor([r for rows in self._idx[key] for r in rows], dtype=torch.long, device=device)
        labs = self._lab[key]
        if isinstance(labs[0], int):
            lab = torch.tensor(labs, dtype=torch.long)
        else:
            lab = torch.cat([torch.as_tensor(x) for x in labs])
        return idx, lab.to(device)


def continuation_losses(model, examples, z_star, xs) -> tuple[Tensor, Tensor, Tensor]:
    """Pass 2, ``[x; z_1*; s_2; z_2*; ...; z_K*; y]``: ``(L_cont, L_out, stop CE)``.

    Three steps: the layout of every example (:meth:`_continuation_layouts`), the canvas
    filled from it (:meth:`_fill_continuation`, which also notes where each loss reads), one
    backbone call, then the losses at the noted rows (:meth:`_continuation_losses`)."""
    layouts, tsteps = layout(model.cfg, examples, z_star, xs)
    canvas = Canvas(layouts, model.cfg.hidden_size, model.embed.latent_in.weight)
    g = fill(model, canvas, layouts, tsteps, examples, z_star, xs)
    h = model._run(canvas.build())
    return losses(model, h, g)


def layout(cfg, examples, z_star, xs) -> tuple[list, list[list[int]]]:
    """The mask and segments of every example (:mod:`.masks`, by ``latent_target``), and
    the teacher steps each example's target streams predict (0-based)."""
    layouts, tsteps = [], []
    for ex, z, x in zip(examples, z_star, xs, strict=True):
        K = z.shape[0]
        ts = target_steps(cfg.latent_target, K)
        tl = [ex.steps[i].gt.shape[0] for i in ts]
        tt = [ex.steps[i].modality == "text" for i in ts]
        y_len, y_text = output_length(cfg, ex), cfg.output == "text"
        if cfg.latent_target == "recon":
            layouts.append(reconstruction_mask(x.shape[0], cfg.n_query, K, tl, tt, y_len, y_text))
        elif cfg.latent_target == "cont":
            layouts.append(continuation_mask(x.shape[0], cfg.n_query, K, tl, tt, y_len, y_text))
        else:
            layouts.append(prefix_mask(x.shape[0], cfg.n_query, K, y_len, y_text))
        tsteps.append(ts)
    return layouts, tsteps


def fill(model, canvas: Canvas, layouts, tsteps, examples, z_star, xs) -> Gather:
    """Put every segment's inputs on the canvas; returns the rows and labels of each loss.

    The layouts are walked once, collecting where each source goes; then each source is
    embedded in one call and placed in one piece (per-segment slices would cost a node each).
    Random draws, in this order: the action head's noisy chunks, then ``latent_noise``."""
    cfg = model.cfg
    g = Gather()
    if cfg.output == "action":   # flow-matching action head: noisy chunk at t ~ U[0, 1]
        a = torch.stack([ex.output.data for ex in examples]).to(canvas.like)   # (B, H, A)
        chunks = model.action_flow.training_inputs(model.embed, a)   # queries, v* or clean chunk
    x_at, clean_at, clean_src, text_at, text_ids, out_at, out_ids = [], [], [], [], [], [], []
    holders: dict[str, tuple[list, list[int]]] = {}       # modality -> (spans, lengths)
    ctx_at, ctx_pieces, act_at = [], [], []
    n0 = 0
    for b, (ex, z) in enumerate(zip(examples, z_star, strict=True)):
        K = z.shape[0]
        ts = iter(tsteps[b])
        for seg in layouts[b][1]:
            span = (b, seg.start, seg.length)
            if seg.kind == "input":
                x_at.append(span)
                if cfg.reasoning:
                    g.add("stop", canvas.flat(b, seg.stop - 1, 1), int(K > 0))
            elif seg.kind == "clean":
                clean_at.append(span)
                clean_src.append(n0 + seg.step - 1)
                g.add("stop", canvas.flat(b, seg.stop - 1, 1), int(seg.step < K))
            elif seg.kind == "target":
                step = ex.steps[next(ts)]
                if seg.text:
                    text_at.append(span)
                    text_ids.append(step.gt)
                    g.add("text_target", canvas.flat(*span), step.gt)
                else:
                    spans, lengths = holders.setdefault(step.modality, ([], []))
                    spans.append(span)
                    lengths.append(seg.length)
                    g.add("target:" + step.modality, canvas.flat(*span), step.gt)
            elif cfg.output == "text":       # output y: the answer, then <eot>
                labels = torch.cat((ex.output.data, ex.output.data.new_full((1,), EOT)))
                out_at.append(span)
                out_ids.append(labels)
                g.add("answer", canvas.flat(*span), labels)
            else:                            # output y: context, then the noisy action chunk
                C = sum(p.data.shape[0] for p in ex.output_context)
                if C:
                    ctx_at.append((b, seg.start, C))
                    ctx_pieces.extend(ex.output_context)
                act_at.append((b, seg.start + C, cfg.action_horizon))
                g.add("action", canvas.flat(*act_at[-1]), chunks.target[b])
        n0 += K
    if len(x_at) != len(examples):
        raise AssertionError("every continuation layout has exactly one input segment")
    canvas.put_spans(x_at, torch.cat(xs))
    if clean_at:
        z = torch.cat(z_star)                                                    # (N, Q, d)
        if model.training and cfg.latent_noise:   # decoders that tolerate generated chains
            z = z + cfg.latent_noise * torch.randn_like(z)
        clean = model.embed.block(z, "clean")                                     # (N, Q, D)
        canvas.put_spans(clean_at, clean[torch.tensor(clean_src)].reshape(-1, cfg.hidden_size))
    if text_at:
        canvas.put_spans(text_at, model.embed.text_streams(text_ids, "target"))
    for modality, (spans, lengths) in holders.items():
        canvas.put_spans(spans, model.embed.target_placeholders_many(modality, lengths))
    if out_at:
        canvas.put_spans(out_at, model.embed.text_streams(out_ids, "output"))
    if ctx_at:                                   # the action stream runs on the action expert
        ctx = torch.cat(model.embed.features.pieces(ctx_pieces, kind="output"))
        canvas.put_spans(ctx_at, ctx, expert=mot.ACTION)
    if act_at:
        canvas.put_spans(act_at, chunks.queries.reshape(-1, cfg.hidden_size), expert=mot.ACTION)
    return g


def losses(model, h: Tensor, g: Gather) -> tuple[Tensor, Tensor, Tensor]:
    """``L_cont`` (token mean over the target streams), ``L_out`` and the stop CE from the
    hidden states h (B*L, D) at the rows the fill noted."""
    heads = model.heads
    total, count = h.new_zeros(()), 0
    if "text_target" in g:
        idx, lab = g.get("text_target", h.device)
        total = total + F.cross_entropy(at_least_f32(heads.lm(h[idx])), lab, reduction="sum")
        count += idx.numel()
    for key in g.keys("target:"):
        idx, lab = g.get(key, h.device)
        per_tok = (at_least_f32(heads.targets[key.split(":")[1]](h[idx])) - at_least_f32(lab)).pow(2)
        total = total + per_tok.mean(-1).sum()        # squared L2 per feature, token sum
        count += idx.numel()
    cont = total / max(count, 1)
    if model.cfg.output == "text":
        idx, lab = g.get("answer", h.device)
        out = F.cross_entropy(at_least_f32(heads.lm(h[idx])), lab)
    else:
        idx, lab = g.get("action", h.device)
        out = model.action_flow.loss(heads, h[idx], lab)
    if "stop" in g:
        idx, lab = g.get("stop", h.device)
        stop = heads.stop_loss(h[idx], lab)
    else:
        stop = h.new_zeros(())
    return cont, out, stop

