"""``tiny``: a small pre-norm transformer of the kit's own (``docs/design.md#backbones``),
read top-down.

RMSNorm -> attention with rotary positions (RoPE) over an explicit boolean mask ->
RMSNorm -> SwiGLU MLP, ``num_layers`` times, then a final RMSNorm. With
``n_experts = 2`` every layer holds two sets of weights (reasoning and action
expert) and tokens are routed by ``expert_ids``; attention is computed over all
tokens together: the mixture of transformers of the paper's VLA backbone (:mod:`unildr_lab.mot`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .base import KVCache, check_expert_ids, check_inputs, check_valid


@dataclass
class TinyConfig:
    hidden_size: int = 128
    num_layers: int = 4
    num_heads: int = 4
    mlp_ratio: float = 2.75
    max_positions: int = 1024
    rope_theta: float = 10000.0
    n_experts: int = 1          # 2 = mixture-of-transformers (reasoning, action)

    def __post_init__(self):
        for name in ("hidden_size", "num_layers", "num_heads", "max_positions", "n_experts"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ValueError(f"TinyConfig.{name} must be a positive integer, got {v!r}")
        if self.hidden_size % self.num_heads or (self.hidden_size // self.num_heads) % 2:
            raise ValueError(f"TinyConfig.hidden_size={self.hidden_size} must split into "
                             f"num_heads={self.num_heads} heads of even width")
        if self.n_experts > 2:
            raise ValueError("TinyConfig.n_experts must be 1 or 2 (reasoning, action)")


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x: Tensor) -> Tensor:
        return self.weight * x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps)


def rope_tables(max_positions: int, hd: int, theta: float) -> tuple[Tensor, Tensor]:
    """cos and *signed* sin of the rotary angles ``p * freq`` of every position p < max_positions,
    each (max_positions, hd), float32. Channel j pairs with channel j + hd/2; the sin of the
    first half carries the minus sign of the rotation, so :func:`rope` is one roll, two
    products and a sum. Made once per backbone: a forward only looks its positions up."""
    freq = theta ** (-torch.arange(0, hd, 2, dtype=torch.float32) / hd)
    ang = torch.arange(max_positions, dtype=torch.float32)[:, None] * freq               # (P, hd/2)
    ang = torch.cat((ang, ang), dim=-1)                                                 # (P, hd)
    sin = ang.sin()
    return ang.cos(), torch.cat((-sin[:, : hd // 2], sin[:, hd // 2:]), dim=-1)


def rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate channel pairs (j, j + hd/2) of ``x`` (..., B, H, L, hd) by angles (B, 1, L, hd):
    ``x * cos + (-x2, x1) * sin``, with ``(-x2, x1) * sin`` written as ``roll(x) * signed sin``
    (bit-identical to splitting, negating and concatenating, in one op instead of four)."""
    return x * cos.to(x.dtype) + x.roll(x.shape[-1] // 2, dims=-1) * sin.to(x.dtype)


def attention_bias(mask: Tensor, dtype: torch.dtype) -> Tensor | None:
    """The boolean mask (B, L, L_keys) as the additive mask SDPA adds to its scores, (B, 1, L, L_keys):
    0 where a row may read, -inf elsewhere (what SDPA itself makes of a boolean mask, here once
    for all layers instead of once per layer). None when every entry is True: adding 0 changes
    no score, so SDPA without a mask gives the same result."""
    if bool(mask.all()):
        return None
    bias = torch.zeros(mask.shape, dtype=dtype, device=mask.device)
    return bias.masked_fill_(~mask, float("-inf"))[:, None]


class Expert(nn.Module):
    """The per-expert weights of one layer: norms, qkv and output projection, MLP."""

    def __init__(self, cfg: TinyConfig):
        super().__init__()
        D, M = cfg.hidden_size, int(cfg.mlp_ratio * cfg.hidden_size)
        self.norm1, self.norm2 = RMSNorm(D), RMSNorm(D)
        self.qkv = nn.Linear(D, 3 * D, bias=False)
        self.proj = nn.Linear(D, D, bias=False)
        self.gate_up = nn.Linear(D, 2 * M, bias=False)
        self.down = nn.Linear(M, D, bias=False)

    def mlp(self, x: Tensor) -> Tensor:
        gate, up = self.gate_up(self.norm2(x)).chunk(2, dim=-1)              # each (B, L, M)
        return self.down(F.silu(gate) * up)


class _Permute(torch.autograd.Function):
    """``x[perm]`` for a permutation ``perm`` of the rows of x (N, C), with ``inv = argsort(perm)``.
    Its gradient is the inverse gather ``grad[inv]``: the same values as autograd's index
    backward (each row's gradient lands in exactly one row), without that backward's
    zero-filled (N, C) buffer and accumulating scatter (a sizeable part of a MoT step on CPU)."""

    @staticmethod
    def forward(ctx, x: Tensor, perm: Tensor, inv: Tensor) -> Tensor:
        ctx.save_for_backward(inv)
        return x[perm]

    @staticmethod
    def backward(ctx, grad: Tensor):
        (inv,) = ctx.saved_tensors
        return grad[inv], None, None


class _Take(torch.autograd.Function):
    """``x[rows]`` for distinct ``rows`` of x (N, C): (n, C). The gradient puts each row back
    where it came from, zeros elsewhere (``index_copy``: no accumulation, the rows are distinct)."""

    @staticmethod
    def forward(ctx, x: Tensor, rows: Tensor) -> Tensor:
        ctx.save_for_backward(rows)
        ctx.n = x.shape[0]
        return x[rows]

    @staticmethod
    def backward(ctx, grad: Tensor):
        (rows,) = ctx.saved_tensors
        return grad.new_zeros(ctx.n, grad.shape[1]).index_copy_(0, rows, grad), None


class _Place(torch.autograd.Function):
    """The inverse of :class:`_Take`: (n, C) rows put at distinct ``rows`` of a zero (N, C)."""

    @staticmethod
    def forward(ctx, x: Tensor, rows: Tensor, n: int) -> Tensor:
        ctx.save_for_backward(rows)
        return x.new_zeros(n, x.shape[1]).index_copy_(0, rows, x)

    @staticmethod
    def backward(ctx, grad: Tensor):
        (rows,) = ctx.saved_tensors
        return grad[rows], None, None


class Routing:
    """The tokens of a mixture of transformers grouped by expert, once per forward; padding
    (``valid`` False) left out.

    In grouped order the tokens of expert e are one contiguous run of rows, so each expert's
    weights apply to one ``split`` of the residual stream and the results are concatenated:
    the backward of split / cat is a cat / split, and the (un)grouping gather's backward is
    the inverse gather (:class:`_Permute`), never the full-size zero-filled gradient of a
    gather or a scatter. Only attention needs the sequence order: q, k, v are ungrouped
    before it and its output grouped after it.

    Padding rows (a packed pass's rows are as long as its longest example) are not grouped at
    all: no projection or MLP runs on them, and in sequence order their q, k, v and outputs are
    zeros. A padding row reads only itself, so it changes no other row's attention, and nobody
    reads its output. expert_ids (B, L) -> perm (N,) grouped row -> token, sizes per expert.
    """

    def __init__(self, expert_ids: Tensor, n: int, valid: Tensor | None = None):
        """``valid`` (B, L) bool with some False, or None (every row valid: see ``check_valid``)."""
        ids = expert_ids.reshape(-1)
        self.dense = valid is None                                   # None: no padding
        if self.dense:
            self.perm = torch.argsort(ids, stable=True)              # grouped row -> token
            self.inv = torch.argsort(self.perm)                      # token -> grouped row
            self.sizes = torch.bincount(ids, minlength=n).tolist()
        else:
            key = torch.where(valid.reshape(-1), ids, n)             # padding: group n, dropped
            counts = torch.bincount(key, minlength=n + 1).tolist()
            self.sizes = counts[:n]
            self.perm = torch.argsort(key, stable=True)[: sum(self.sizes)]
        self.rows = len(ids)

    def group(self, x: Tensor) -> Tensor:
        """(B, L, C) in sequence order -> (N, C) grouped by expert."""
        x = x.reshape(-1, x.shape[-1])
        if self.dense:
            return _Permute.apply(x, self.perm, self.inv)
        return _Take.apply(x, self.perm)

    def ungroup(self, x: Tensor, B: int, L: int) -> Tensor:
        """(N, C) grouped by expert -> (B, L, C) in sequence order (zeros at padding)."""
        if self.dense:
            return _Permute.apply(x, self.inv, self.perm).view(B, L, -1)
        return _Place.apply(x, self.perm, self.rows).view(B, L, -1)

    def apply(self, x: Tensor, fn) -> Tensor:
        """``fn(e, rows)`` on the grouped rows (N, C) of each expert e; (N, C')."""
        return torch.cat([fn(e, part) for e, part in enumerate(x.split(self.sizes))])


class Block(nn.Module):
    def __init__(self, cfg: TinyConfig):
        super().__init__()
        self.cfg = cfg
        self.experts = nn.ModuleList(Expert(cfg) for _ in range(cfg.n_experts))

    def forward(self, x: Tensor, bias: Tensor | None, angles: tuple[Tensor, Tensor],
                routing: Routing | None, past: tuple[Tensor, Tensor] | None,
                shape: tuple[int, int]) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """x (B, L, D), or (N, D) grouped by expert with ``routing`` (padding left out); shape = (B, L)."""
        (B, L), D = shape, x.shape[-1]
        H = self.cfg.num_heads
        E = self.experts
        if routing is None:
            qkv = E[0].qkv(E[0].norm1(x))                                    # (B, L, 3D)
        else:
            qkv = routing.ungroup(routing.apply(x, lambda e, t: E[e].qkv(E[e].norm1(t))), B, L)
        qkv = qkv.view(B, L, 3, H, D // H).permute(2, 0, 3, 1, 4)            # (3, B, H, L, hd)
        qk, v = qkv.split((2, 1))                                            # (2, B, H, L, hd), (1, ..)
        q, k = rope(qk, *angles).unbind(0)                                   # q and k together
        v = v[0]                                                             # each (B, H, L, hd)
        if past is not None:
            k, v = torch.cat((past[0], k), dim=2), torch.cat((past[1], v), dim=2)  # (B,H,Lp+L,hd)
        if bias is not None and bias.dtype != q.dtype:                       # autocast: q is bf16
            bias = bias.to(q.dtype)
        att = F.scaled_dot_product_attention(q, k, v, attn_mask=bias)        # (B, H, L, hd)
        att = att.transpose(1, 2).reshape(B, L, D)
        if routing is None:
            x = x + E[0].proj(att)
            return x + E[0].mlp(x), (k, v)
        x = x + routing.apply(routing.group(att), lambda e, t: E[e].proj(t))
        return x + routing.apply(x, lambda e, t: E[e].mlp(t)), (k, v)


class TinyTransformer(nn.Module):
    """The kit's own backbone; implements the protocol of :mod:`unildr_lab.backbones.base`."""

    def __init__(self, cfg: TinyConfig):
        super().__init__()
        self.cfg = cfg
        self.hidden_size = cfg.hidden_size
        self.max_positions = cfg.max_positions
        self.n_experts = cfg.n_experts
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.num_layers))
        self.norms = nn.ModuleList(RMSNorm(cfg.hidden_size) for _ in range(cfg.n_experts))
        self._rope: tuple[Tensor, Tensor] | None = None     # (cos, signed sin), made on first use
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """q/k/v at std D^-1/2, so attention logits start at O(1) and content look-ups are learned
        quickly (at std 0.02 they start near 0 and sit on a long plateau); the projections back
        into the residual stream at 0.02 / sqrt(2 L) (GPT-2), the MLP input at 0.02."""
        D, L = self.hidden_size, self.cfg.num_layers
        for block in self.blocks:
            for e in block.experts:
                nn.init.normal_(e.qkv.weight, std=D ** -0.5)
                nn.init.normal_(e.gate_up.weight, std=0.02)
                nn.init.normal_(e.proj.weight, std=0.02 / (2 * L) ** 0.5)
                nn.init.normal_(e.down.weight, std=0.02 / (2 * L) ** 0.5)

    def new_cache(self) -> KVCache:
        return KVCache()

    def rope_angles(self, positions: Tensor) -> tuple[Tensor, Tensor]:
        """cos and signed sin at ``positions`` (B, L), each (B, 1, L, hd), shared by every layer.
        The tables stay float32 (not buffers, so casting the model never rounds them), on the
        device of the positions."""
        if self._rope is None or self._rope[0].device != positions.device:
            tables = rope_tables(self.max_positions, self.hidden_size // self.cfg.num_heads,
                                 self.cfg.rope_theta)
            self._rope = (tables[0].to(positions.device), tables[1].to(positions.device))
        cos, sin = self._rope
        return cos[positions][:, None], sin[positions][:, None]

    def forward(self, inputs_embeds: Tensor, attn_mask: Tensor, position_ids: Tensor | None = None,
                expert_ids: Tensor | None = None, cache: KVCache | None = None,
                update_cache: bool = True, valid: Tensor | None = None) -> Tensor:
        past_len = cache.length if cache is not None else 0
        mask, positions = check_inputs(inputs_embeds, attn_mask, self.hidden_size,
                                       self.max_positions, position_ids, past_len)
        expert_ids = check_expert_ids(expert_ids, *inputs_embeds.shape[:2], self.n_experts)
        x = inputs_embeds
        angles = self.rope_angles(positions)
        bias = attention_bias(mask, x.dtype)
        B, L, _ = x.shape
        valid = check_valid(valid, B, L)
        grouped = (self.n_experts > 1 and expert_ids is not None) or valid is not None
        if grouped and (self.n_experts == 1 or expert_ids is None):
            expert_ids = torch.zeros(B, L, dtype=torch.long, device=x.device)    # all on expert 0
        routing = Routing(expert_ids, self.n_experts, valid) if grouped else None
        if routing is not None:
            x = routing.group(x)                                             # (N, D)
        new_layers = []
        for i, block in enumerate(self.blocks):
            past = cache.layers[i] if cache is not None and cache.layers else None
            x, kv = block(x, bias, angles, routing, past, (B, L))
            new_layers.append(kv)
        if cache is not None and update_cache:
            cache.layers = new_layers
        if routing is None:
            return self.norms[0](x)
        return routing.ungroup(routing.apply(x, lambda e, t: self.norms[e](t)), B, L)
