"""``UniLaDiR``: the encoder, the reasoner and the output heads on one shared backbone (paper §3).

Training (:meth:`UniLaDiR.loss`) runs the three packed passes
(``docs/design.md#the-three-packed-passes-and-their-masks``):

1. latent encoding ``[s_1; q; ...; s_K; q] -> z_i*``            (:mod:`.encoder`)
2. continuation ``[x; z_1*; s_2; z_2*; ...; z_K*; y]``         -> ``L_cont``, ``L_out``, stop CE
                                                                   (:mod:`.continuation`)
3. diffusion ``[x; z_1^t; z_1*; ...; z_K^t; z_K*]``            -> ``L_diff`` (:mod:`.diffusion`)

(passes 2 and 3 in one backbone call that holds x once, :meth:`UniLaDiR._continuation_and_diffusion`)
and returns :class:`LossTerms` with ``total = cont + lambda_y * out + lambda_stop * stop +
lambda * diff`` (paper Eq. 3 and 5). Token losses are means over tokens (and over feature
dimensions for continuous targets), so ``lambda`` weighs comparable quantities whatever K is;
the paper writes sums over blocks, which only rescales the terms. :mod:`.reference` computes
the same losses unpacked, one sequence at a time: read it next to this file.

Where the parts live: the thought-block generator in :mod:`.generators`, the action output in
:mod:`.action_head`, the reasoning / action experts in :mod:`.mot`; inference
(:meth:`UniLaDiR.generate`) in :mod:`.sampler`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from . import continuation, mot
from . import diffusion as pass3
from .action_head import ActionHead, context_embeds
from .backbones import build_backbone
from .chain import Example, validate_example, values_ok
from .config import UniLaDiRConfig
from .continuation import continuation_losses
from .embed import Embedder
from .encoder import LatentEncoder
from .generators import make_generator
from .heads import Heads
from .packing import Canvas, Packed, share_input


@dataclass
class LossTerms:
    """Scalar loss terms of one batch (paper Eq. 3-5)."""

    cont: Tensor    # sum_i l(s_hat_i, s_i^GT), token mean
    out: Tensor     # L_out (answer CE or action flow matching)
    stop: Tensor    # <bot>/<eot> CE at the end of x and of each clean block
    diff: Tensor    # L_diff (or the l2 / cosine regression loss)
    total: Tensor

    def floats(self) -> dict[str, float]:
        return {k: float(getattr(self, k).detach()) for k in ("cont", "out", "stop", "diff", "total")}


class UniLaDiR(nn.Module):
    def __init__(self, cfg: UniLaDiRConfig, backbone: nn.Module | None = None):
        super().__init__()
        self.cfg = cfg
        self.backbone = backbone if backbone is not None else build_backbone(cfg)
        if self.backbone.hidden_size != cfg.hidden_size:
            raise ValueError(f"backbone width {self.backbone.hidden_size} != "
                             f"cfg.hidden_size {cfg.hidden_size}")
        self.embed = Embedder(cfg)
        self.heads = Heads(cfg)
        self.generator = make_generator(cfg.generator, cfg.flow_prediction)
        # the diffusion pass's noise source: None = torch's global RNG; a list = one seed per
        # thought block of the batch (examples in order, blocks 1..K_b), which the data-parallel
        # trainer sets around each loss (:mod:`.distributed`, :func:`.generators.seeded_noise`)
        self.noise_seeds: list[int] | None = None
        self.action_flow = ActionHead(cfg.action_prediction)   # always flow matching (.action_head)
        self.encoder = (LatentEncoder(cfg, self.backbone, self.embed.features)
                        if cfg.reasoning else None)
        if cfg.reasoning and (cfg.schedule == "separate-stage" or cfg.target_refresh):
            # stage 2 (or, with target_refresh, the diffusion pass) reads z* from this snapshot;
            # kept in the state dict so resuming works
            self.fixed_encoder = self.encoder.frozen_copy(self.backbone, self.embed.features)
            self.register_buffer("encoder_fixed", torch.tensor(False))

    # --- input checks --------------------------------------------------------------------
    def validate(self, examples: list[Example]) -> None:
        """Raise naming the first unusable example. Structure and shapes are checked per
        example, the values (ids in range, finite features) once for the whole batch; only a
        batch with a bad value is walked again, value by value, to name the example."""
        if not examples:
            raise ValueError("empty batch: no examples")
        self._validate_each(examples, values=False)
        if not values_ok(examples, self.cfg.vocab_size):
            self._validate_each(examples, values=True)

    def _validate_each(self, examples: list[Example], values: bool) -> None:
        cfg = self.cfg
        for j, ex in enumerate(examples):
            try:
                validate_example(ex, cfg.feature_dims, cfg.vocab_size, cfg.max_blocks,
                                 cfg.action_dim, values)
            except ValueError as err:
                raise type(err)(f"example {j}: {err}") from None
            if ex.output.modality != cfg.output:
                raise ValueError(f"example {j}: output is {ex.output.modality}, "
                                 f"the model predicts {cfg.output}")
            if cfg.output == "action" and ex.output.length != cfg.action_horizon:
                raise ValueError(f"example {j}: action chunk of {ex.output.length} steps, "
                                 f"the model predicts {cfg.action_horizon}")

    def validate_inputs(self, examples: list[Example]) -> None:
        """Checks for inference: x must be usable; steps and output are not needed."""
        if not examples:
            raise ValueError("empty batch: no examples")
        for j, ex in enumerate(examples):
            probe = Example(ex.inputs, [], ex.output, ex.meta)
            try:
                validate_example(probe, self.cfg.feature_dims, self.cfg.vocab_size, None,
                                 self.cfg.action_dim)
            except ValueError as err:
                raise type(err)(f"example {j}: {err}") from None

    # --- pass 1: latent encoding ---------------------------------------------------------
    def encode(self, examples: list[Example]) -> list[Tensor]:
        """Clean thought blocks z* of every example: list of (K_b, Q, d_latent)."""
        if self.encoder is None:
            like = self.embed.latent_in.weight
            return [like.new_zeros(0, self.cfg.n_query, self.cfg.d_latent) for _ in examples]
        if self.cfg.schedule == "separate-stage" and bool(self.encoder_fixed):
            return self._snapshot_encode(examples)
        return self.encoder(examples, self.backbone, self.embed.features)

    def _snapshot_encode(self, examples: list[Example]) -> list[Tensor]:
        with torch.no_grad():
            return self.fixed_encoder(examples, self.backbone, self.embed.features)

    def diffusion_targets(self, examples: list[Example], z_star: list[Tensor]) -> list[Tensor]:
        """The blocks the generator learns: z* itself, or with ``target_refresh`` the encoder
        snapshot's blocks (a target that moves only at each refresh, while the continuation
        pass keeps shaping the live encoder; ``docs/tabletop.md`` says why)."""
        if self.cfg.target_refresh and bool(self.encoder_fixed):
            return self._snapshot_encode(examples)
        return z_star

    def fix_encoder(self) -> None:
        """Copy the encoder path into the snapshot: for separate-stage at the start of stage 2
        (it is then read everywhere), with ``target_refresh`` at every refresh."""
        if getattr(self, "encoder_fixed", None) is None:
            raise ValueError("fix_encoder() needs schedule='separate-stage' or target_refresh > 0")
        snap = self.encoder.frozen_copy(self.backbone, self.embed.features)
        self.fixed_encoder.load_state_dict(snap.state_dict())
        self.encoder_fixed.fill_(True)

    # --- shared helpers ------------------------------------------------------------------
    def _x_embeds(self, examples: list[Example]) -> list[Tensor]:
        """x of every example, embedded: list of (x_len_b, D)."""
        parts = self.embed.features.pieces([p for ex in examples for p in ex.inputs])
        out, n = [], 0
        for ex in examples:
            out.append(torch.cat(parts[n: n + len(ex.inputs)]))
            n += len(ex.inputs)
        return out

    def context_embeds(self, ex: Example) -> Tensor:
        """The output context of an example, embedded as part of the output stream: (C, D)."""
        return context_embeds(self.embed, self.cfg.hidden_size, ex)

    def _run(self, p: Packed) -> Tensor:
        h = self.backbone(p.embeds, p.mask, p.positions, mot.expert_ids(self.cfg, p.experts),
                          valid=p.valid)                                        # (B, L, D)
        return h.reshape(-1, h.shape[-1])                                       # (B*L, D)

    # --- pass 2: continuation prediction -------------------------------------------------
    def _continuation(self, examples, z_star, xs):
        """Pass 2: ``(L_cont, L_out, stop CE)``; see :func:`.continuation.continuation_losses`."""
        return continuation_losses(self, examples, z_star, xs)

    # --- pass 3: diffusion ---------------------------------------------------------------
    def _diffusion(self, examples, z_star, xs, estimates: bool = False):
        """Pass 3 alone: ``L_diff``; with ``estimates``, also the generator's clean estimate of
        every block, detached, one (K_b, Q, d) per example: ``(loss, [z_hat_b])``."""
        if sum(z.shape[0] for z in z_star) == 0:
            zero = self.embed.latent_in.weight.new_zeros(())
            return (zero, [z.detach() for z in z_star]) if estimates else zero
        out = pass3.diffusion_loss(self, z_star, xs, estimates)
        if not estimates:
            return out
        loss, z_hat = out
        return loss, list(z_hat.to(z_star[0].dtype).split([z.shape[0] for z in z_star]))

    # --- passes 2 and 3 in one backbone call ---------------------------------------------
    def _continuation_and_diffusion(self, examples, z_star, targets, xs):
        """``(L_cont, L_out, stop CE, L_diff)`` from one backbone call that holds both passes.

        x reads x alone, causally, in pass 2 and in pass 3, at the same positions and on the
        same expert, so its hidden states are the same in both: each example's row holds x once,
        then pass 2's other segments, then pass 3's (:func:`.packing.share_input`), and no token
        of one pass reads a token of the other. The losses are those of the two passes run one
        after the other, with the same random draws in the same order (``tests/test_model.py``);
        the backbone just sees x once instead of twice. ``targets``: pass 3's blocks
        (:meth:`diffusion_targets`), at least one."""
        cfg = self.cfg
        lay2, tsteps = continuation.layout(cfg, examples, z_star, xs)
        lay3 = pass3.layout(cfg, xs, [z.shape[0] for z in targets])
        shared = [share_input(a, b) for a, b in zip(lay2, lay3, strict=True)]
        canvas = Canvas([(m, s2 + s3) for m, s2, s3, _ in shared], cfg.hidden_size,
                        self.embed.latent_in.weight, positions=[pos for *_, pos in shared])
        g = continuation.fill(self, canvas, [(None, s2) for _, s2, _, _ in shared], tsteps,
                              examples, z_star, xs)
        draws = pass3.fill(self, canvas, [s3 for _, _, s3, _ in shared], targets, xs)
        h = self._run(canvas.build())
        return (*continuation.losses(self, h, g), pass3.loss(self, h, canvas, draws))

    # --- the joint objective -------------------------------------------------------------
    def loss(self, examples: list[Example], diffusion: bool = True,
             validate: bool = True) -> LossTerms:
        """``L = L_cont + lambda * L_diff`` on a batch (paper Eq. 5); see :class:`LossTerms`.

        ``diffusion=False`` drops the diffusion pass (stage 1 of separate-stage training).
        """
        if validate:
            self.validate(examples)
        cfg = self.cfg
        z_star = self.encode(examples)
        xs = self._x_embeds(examples)
        if self.training and cfg.predicted_chain and diffusion and cfg.reasoning:
            # pass 3 first: a random part of the batch reads its own predicted chain in pass 2,
            # so the action stream and the targets also learn from chains like generated ones
            diff, z_hat = self._diffusion(examples, self.diffusion_targets(examples, z_star), xs,
                                          estimates=True)
            pick = (torch.rand(len(examples)) < cfg.predicted_chain).tolist()
            z_read = [zh if p else z for z, zh, p in zip(z_star, z_hat, pick, strict=True)]
            cont, out, stop = self._continuation(examples, z_read, xs)
        else:
            targets = self.diffusion_targets(examples, z_star) if diffusion and cfg.reasoning else []
            if any(z.shape[0] for z in targets):
                cont, out, stop, diff = self._continuation_and_diffusion(examples, z_star, targets, xs)
            else:                                   # no diffusion pass, or no block to diffuse
                cont, out, stop = self._continuation(examples, z_star, xs)
                diff = self._diffusion(examples, targets, xs) if targets else cont * 0
        total = cont + cfg.lambda_y * out + cfg.lambda_stop * stop + cfg.lambda_diff * diff
        return LossTerms(cont, out, stop, diff, total)

    def generate(self, examples: list[Example], **kw):
        """Generate the latent chain and the output; see :func:`unildr_lab.sampler.generate`."""
        from .sampler import generate
        return generate(self, examples, **kw)

    def decode(self, examples: list[Example], latents: list[Tensor], **kw):
        """Decode the output from given chains (interventions); see :func:`unildr_lab.sampler.decode`."""
        from .sampler import decode
        return decode(self, examples, latents, **kw)
