"""Inference: generate thought blocks one at a time, stop on ``<eot>``, decode y
(``docs/design.md#inference``).

    encode x  ->  while stop head says <bot> and K < max_blocks:
                      eps ~ N(0, I);  z_K+1 = integrate v(z, t | x, z_<=K) from t = 0 to 1
                      append z_K+1 as a clean block
              ->  greedy answer decoding (text) or the flow-matching action head
                  (:mod:`.action_head`)

The prefix ``[x; z_1; ...]`` lives in a KV cache, so each ODE step runs only the noisy
block's ``Q`` tokens; its mask, positions and expert ids are made once per block
(:class:`StepInputs`) and each flow time is embedded once (:class:`TimeEmbeddings`), so an
ODE step is the noisy block's embedding, one backbone call and the velocity head.
``use_cache=False`` recomputes the whole sequence at every call instead
(same result; kept for tests and the benchmark). Examples of a batch stop at different
times: an example that has stopped keeps running in the batch, but what it appends is
masked out of its keys and its positions do not advance, so its output is as if alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from .chain import Example
from .vocab import EOT, SOT


@dataclass
class Generation:
    """What :func:`generate` returns.

    latents:      per example the generated chain z_1..z_K, (K_b, Q, d_latent)
    n_blocks:     (B,) int64, K_b as decided by the stop prediction
    stop_probs:   per example (K_b + 1,) probability of <bot> at each decision
    answers:      text tasks: per example the greedy answer ids (without <eot>)
    actions:      action tasks: (B, H, action_dim)
    trajectories: with return_trajectory: per example (K_b, T, Q, d_latent), T = steps + 1
                  for flow (t = 0, 1/steps, ..., 1), T = 2 for the l2/cosine regressors
    """

    latents: list[Tensor]
    n_blocks: Tensor
    stop_probs: list[Tensor]
    answers: list[Tensor] | None = None
    actions: Tensor | None = None
    trajectories: list[Tensor] | None = None


@dataclass
class StepInputs:
    """Mask, positions and expert ids of ``n`` new tokens that read the current prefix.

    They depend only on the prefix, so every ODE step of a block (and every step of an action
    chunk) reuses one set, made by :meth:`Prefix.prepare`. Cached: mask (B, n, L_past + n) and
    positions, experts (B, n). Uncached: the same for the whole rerun sequence, mask
    (B, L_past + n, L_past + n) and positions, experts (B, L_past + n).
    """

    mask: Tensor
    positions: Tensor
    experts: Tensor | None


class TimeEmbeddings:
    """Flow-time embeddings by value: ``TimeEmbedding(t)`` for ``t`` (B,) -> (B, D).

    Every block integrates over the same time grid, and so does every action chunk, so each t
    is embedded once per prefix instead of once per ODE step. A prefix (like its KV cache) is
    only valid for the weights it was made with, and the sampler runs without gradients.
    """

    def __init__(self, time: torch.nn.Module):
        self.time = time
        self.memo: dict[tuple[float, ...], Tensor] = {}

    def __call__(self, t: Tensor) -> Tensor:
        key = tuple(t.tolist())
        if key not in self.memo:
            self.memo[key] = self.time(t)
        return self.memo[key]


class Prefix:
    """The sequence read so far, as a KV cache (or, uncached, as embeddings to recompute).

    key_valid (B, L_past) marks the keys each example may read; next_pos (B,) is the
    position id of each example's next token.
    """

    def __init__(self, model, batch: int, device, use_cache: bool = True):
        self.model = model
        self.backbone = model.backbone
        self.use_cache = use_cache
        self.cache = self.backbone.new_cache() if use_cache else None
        self.key_valid = torch.zeros(batch, 0, dtype=torch.bool, device=device)
        self.next_pos = torch.zeros(batch, dtype=torch.long, device=device)
        self.times = TimeEmbeddings(model.embed.time)
        # uncached mode keeps everything needed to rerun the prefix
        self.embeds = None
        self.mask = torch.zeros(batch, 0, 0, dtype=torch.bool, device=device)
        self.positions = torch.zeros(batch, 0, dtype=torch.long, device=device)
        self.experts = torch.zeros(batch, 0, dtype=torch.long, device=device) if model.cfg.mot else None

    def prepare(self, n: int, inner: Tensor, expert: int = 0) -> StepInputs:
        """Inputs of ``n`` new tokens that read the valid prefix and, among themselves, ``inner``
        ((n, n) or (B, n, n)), routed to ``expert``."""
        B, past = self.key_valid.shape
        dev = self.key_valid.device
        mask = torch.cat((self.key_valid[:, None, :].expand(B, n, past),
                          inner.to(dev).expand(B, n, n)), dim=-1)                   # (B, n, Lp+n)
        pos = self.next_pos[:, None] + torch.arange(n, device=dev)                  # (B, n)
        experts = (torch.full((B, n), expert, dtype=torch.long, device=dev)
                   if self.model.cfg.mot else None)
        if self.use_cache:
            return StepInputs(mask, pos, experts)
        # uncached: the whole sequence [prefix; new] reruns; the prefix rows keep their mask
        old = torch.cat((self.mask, self.mask.new_zeros(B, past, n)), dim=-1)       # (B, Lp, Lp+n)
        return StepInputs(torch.cat((old, mask), dim=1), torch.cat((self.positions, pos), dim=1),
                          None if experts is None else torch.cat((self.experts, experts), dim=1))

    def read(self, emb: Tensor, step: StepInputs) -> Tensor:
        """Hidden states (B, n, D) of new tokens emb (B, n, D) prepared as ``step``; the prefix
        is left as it was (an ODE step of a block, a step of an action chunk)."""
        return self._forward(emb, step, update=False)

    def run(self, emb: Tensor, inner: Tensor, update: bool, active: Tensor | None = None,
            expert: int = 0, valid: Tensor | None = None) -> Tensor:
        """Run new tokens emb (B, n, D) that read the valid prefix and, among themselves,
        ``inner`` ((n, n) or (B, n, n)).

        With ``update`` the tokens join the prefix: as readable keys where ``valid`` (B, n)
        (default: every token of the ``active`` examples), and each active example's next
        position advances by its number of valid tokens. Returns hidden states (B, n, D).
        """
        B, n, _ = emb.shape
        if active is None:
            active = torch.ones(B, dtype=torch.bool, device=emb.device)
        if valid is None:
            valid = active[:, None].expand(B, n)
        h = self._forward(emb, self.prepare(n, inner, expert), update)
        if update:
            self.key_valid = torch.cat((self.key_valid, valid), dim=1)
            self.next_pos = self.next_pos + valid.long().sum(1)
        return h

    def _forward(self, emb: Tensor, step: StepInputs, update: bool) -> Tensor:
        if self.use_cache:
            return self.backbone(emb, step.mask, step.positions, step.experts, cache=self.cache,
                                 update_cache=update)
        past = self.positions.shape[1]
        full = emb if self.embeds is None else torch.cat((self.embeds, emb), dim=1)  # (B, Lp+n, D)
        h = self.backbone(full, step.mask, step.positions, step.experts)[:, past:]
        if update:
            self.embeds, self.mask, self.positions, self.experts = (full, step.mask, step.positions,
                                                                    step.experts)
        return h


def _start(model, examples: list[Example], use_cache: bool) -> tuple[Prefix, Tensor]:
    """Run x (right-padded, causal) into a new prefix; returns it and the hidden state at
    each example's last x token (B, D), where the first stop decision is read."""
    xs = model._x_embeds(examples)
    lens = torch.tensor([x.shape[0] for x in xs])
    L = int(lens.max())
    emb = torch.stack([F.pad(x, (0, 0, 0, L - x.shape[0])) for x in xs])           # (B, L, D)
    dev = emb.device
    valid = (torch.arange(L)[None, :] < lens[:, None]).to(dev)                      # (B, L)
    causal = torch.tril(torch.ones(L, L, dtype=torch.bool, device=dev))
    inner = (causal[None] & valid[:, None, :]) | torch.eye(L, dtype=torch.bool, device=dev)
    prefix = Prefix(model, len(xs), dev, use_cache)
    h = prefix.run(emb, inner, update=True, valid=valid)                            # (B, L, D)
    return prefix, h[torch.arange(len(xs)), (lens - 1).to(dev)]


def _append_block(model, prefix: Prefix, z: Tensor, active: Tensor) -> Tensor:
    """Append clean blocks z (B, Q, d) for the active examples; returns the stop hidden (B, D)."""
    Q = z.shape[1]
    h = prefix.run(model.embed.block(z, "clean"), torch.ones(Q, Q, dtype=torch.bool),
                   update=True, active=active)
    return h[:, -1]


def _sample_block(model, prefix: Prefix, noise: Tensor, steps: int, method: str,
                  return_trajectory: bool) -> Tensor:
    """Denoise one block from noise (B, Q, d), reading the prefix, without changing it."""
    Q = noise.shape[1]
    step = prefix.prepare(Q, torch.ones(Q, Q, dtype=torch.bool))                   # every ODE step

    def predict(z: Tensor, t: Tensor) -> Tensor:
        h = prefix.read(model.embed.block(z, "noisy", time_emb=prefix.times(t)), step)  # (B, Q, D)
        return model.heads.velocity(h)                                              # (B, Q, d)

    return model.generator.sample(predict, noise, steps, method, return_trajectory)


def decode_output(model, prefix: Prefix, examples: list[Example],
                  generator: torch.Generator | None = None):
    """Decode y from a prefix ``[x; z_1..z_K]``; the prefix is left as it was for actions (so a
    policy can decode several decisions from one reasoning update). Returns (answers, actions)."""
    cfg = model.cfg
    B = prefix.next_pos.shape[0]
    dev = prefix.next_pos.device
    if cfg.output == "text":
        tok = torch.full((B,), SOT, dtype=torch.long, device=dev)
        done = torch.zeros(B, dtype=torch.bool, device=dev)
        out = []
        one = torch.ones(1, 1, dtype=torch.bool)
        for _ in range(cfg.max_answer_tokens):
            emb = model.embed.features.embed("text", tok) + model.embed.features.kind_vec("output")
            h = prefix.run(emb[:, None], one, update=True)[:, -1]                  # (B, D)
            tok = model.heads.lm(h).argmax(-1)                                      # greedy
            out.append(torch.where(done, torch.full_like(tok, EOT), tok))
            done = done | (tok == EOT)
            if bool(done.all()):
                break
        ids = torch.stack(out, dim=1)                                               # (B, T)
        answers = []
        for row in ids:
            end = (row == EOT).nonzero()
            answers.append(row[: int(end[0])] if len(end) else row)
        return answers, None
    return None, model.action_flow.decode(model, prefix, examples, generator)   # .action_head


def _stop_prob(model, h: Tensor) -> Tensor:
    return model.heads.stop_logits(h).float().softmax(-1)[:, 1]                     # P(<bot>)


@torch.no_grad()
def generate(model, examples: list[Example], steps: int | None = None, method: str | None = None,
             max_blocks: int | None = None, return_trajectory: bool = False,
             generator: torch.Generator | None = None, use_cache: bool = True,
             force_blocks: list[int] | None = None, decode: bool = True) -> Generation:
    """Generate the latent chain with <bot> stopping, then the output
    (``docs/design.md#inference``)."""
    gen, prefix = generate_chain(model, examples, steps, method, max_blocks, return_trajectory,
                                 generator, use_cache, force_blocks)
    if decode:
        gen.answers, gen.actions = decode_output(model, prefix, examples, generator)
    return gen


@torch.no_grad()
def generate_chain(model, examples: list[Example], steps: int | None = None,
                   method: str | None = None, max_blocks: int | None = None,
                   return_trajectory: bool = False, generator: torch.Generator | None = None,
                   use_cache: bool = True,
                   force_blocks: list[int] | None = None) -> tuple[Generation, Prefix]:
    """The latent chain only: returns the :class:`Generation` (no output yet) and the prefix
    ``[x; z_1..z_K]`` to decode from (:func:`decode_output`).

    steps/method: ODE steps and solver of each block (default: the config's, Euler, 10).
    generator: a torch.Generator for the noise, so evaluations are paired across conditions.
    force_blocks: generate exactly this many blocks per example instead of asking the stop
    head (for analyses of the chain; the stop probabilities are still recorded).
    """
    model.validate_inputs(examples)
    cfg = model.cfg
    steps = cfg.ode_steps if steps is None else steps
    method = cfg.ode_method if method is None else method
    cap = cfg.max_blocks if max_blocks is None else max_blocks
    B = len(examples)
    prefix, h = _start(model, examples, use_cache)
    dev = h.device
    n_blocks = torch.zeros(B, dtype=torch.long, device=dev)
    probs = [[] for _ in range(B)]
    latents = [[] for _ in range(B)]
    trajs = [[] for _ in range(B)]
    if force_blocks is not None and len(force_blocks) != B:
        raise ValueError(f"force_blocks has {len(force_blocks)} entries for {B} examples")
    forced = None if force_blocks is None else torch.tensor(force_blocks, device=dev)

    def decide(h: Tensor) -> Tensor:
        p = _stop_prob(model, h)
        for b in range(B):
            if len(probs[b]) <= int(n_blocks[b]):
                probs[b].append(p[b].cpu())
        more = p > 0.5 if forced is None else n_blocks < forced
        return more & (n_blocks < cap)

    active = decide(h) if cfg.reasoning else torch.zeros(B, dtype=torch.bool, device=dev)
    like = model.embed.latent_in.weight
    while bool(active.any()):
        noise = torch.randn(B, cfg.n_query, cfg.d_latent, generator=generator,
                            dtype=like.dtype).to(dev) * cfg.latent_temperature
        out = _sample_block(model, prefix, noise, steps, method, return_trajectory)
        z = out[-1] if return_trajectory else out                                   # (B, Q, d)
        for b in active.nonzero().flatten().tolist():
            latents[b].append(z[b])
            if return_trajectory:
                trajs[b].append(out[:, b])
        h = _append_block(model, prefix, z, active)
        n_blocks = n_blocks + active.long()
        active = active & decide(h)
    empty = like.new_zeros(0, cfg.n_query, cfg.d_latent)
    gen = Generation(latents=[torch.stack(zs) if zs else empty for zs in latents],
                     n_blocks=n_blocks.cpu(), stop_probs=[torch.stack(p) for p in probs]
                     if cfg.reasoning else [torch.zeros(0) for _ in range(B)])
    if return_trajectory:
        T = model.generator.trajectory_length(steps)
        gen.trajectories = [torch.stack(t) if t else like.new_zeros(0, T, cfg.n_query, cfg.d_latent)
                            for t in trajs]
    return gen, prefix


def start_prefix(model, examples: list[Example], latents: list[Tensor],
                 use_cache: bool = True) -> Prefix:
    """A fresh prefix ``[x; z_1..z_K]`` from given chains (K_b, Q, d)."""
    if len(latents) != len(examples):
        raise ValueError(f"{len(latents)} chains for {len(examples)} examples")
    prefix, _ = _start(model, examples, use_cache)
    dev = prefix.next_pos.device
    Ks = torch.tensor([z.shape[0] for z in latents], device=dev)
    cfg = model.cfg
    like = model.embed.latent_in.weight
    for k in range(int(Ks.max()) if len(latents) else 0):
        z = torch.stack([zs[k] if zs.shape[0] > k else like.new_zeros(cfg.n_query, cfg.d_latent)
                         for zs in latents]).to(dev)
        _append_block(model, prefix, z, Ks > k)
    return prefix


@torch.no_grad()
def decode(model, examples: list[Example], latents: list[Tensor],
           generator: torch.Generator | None = None, use_cache: bool = True) -> Generation:
    """Decode the output from given chains (K_b, Q, d) with fresh hidden states.

    Used by the latent interventions (paper App. B.4): the chain is replaced (zeroed,
    shuffled, taken from another example) and the output recomputed, input unchanged.
    """
    model.validate_inputs(examples)
    prefix = start_prefix(model, examples, latents, use_cache)
    Ks = torch.tensor([z.shape[0] for z in latents])
    answers, actions = decode_output(model, prefix, examples, generator)
    return Generation(latents=list(latents), n_blocks=Ks,
                      stop_probs=[torch.zeros(0) for _ in latents], answers=answers,
                      actions=actions)
