"""Everything that turns data into backbone inputs ``(.., D)``.

* :class:`FeatureEmbed` — modality-specific encoding of x pieces and teacher steps
  ``s_i``: token embedding for text, a linear adapter ``F_m -> D`` per continuous
  modality, plus a learned modality and stream-kind embedding. A separate encoder path
  (``docs/design.md#variants``) owns its own copy.
* :class:`Embedder` — adds what only the reasoner reads: thought blocks
  (``W_in z``, width ``d_latent -> D``), the flow-time embedding of noisy blocks, the
  learned placeholders of continuous target streams, and the parameters of the action-query
  inputs (what is done with them: :mod:`.action_head`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .action_head import action_queries
from .chain import MODALITIES, Piece
from .config import UniLaDiRConfig
from .masks import KINDS
from .numerics import at_least_f32
from .vocab import SOT


class FeatureEmbed(nn.Module):
    def __init__(self, cfg: UniLaDiRConfig):
        super().__init__()
        D = cfg.hidden_size
        self.token = nn.Embedding(cfg.vocab_size, D)
        self.adapters = nn.ModuleDict({m: nn.Linear(F, D) for m, F in cfg.feature_dims.items()})
        self.modality = nn.Embedding(len(MODALITIES), D)
        self.kind = nn.Embedding(len(KINDS), D)
        for emb in (self.token, self.modality, self.kind):
            nn.init.normal_(emb.weight, std=0.02)

    def kind_vec(self, kind: str) -> Tensor:
        return self.kind.weight[KINDS.index(kind)]                     # (D,)

    def embed(self, modality: str, data: Tensor) -> Tensor:
        """text ids (T,) or features (T, F_m) -> (T, D), with the modality embedding added."""
        if modality == "text":
            h = self.token(data)
        else:
            h = self.adapters[modality](data)
        return h + self.modality.weight[MODALITIES.index(modality)]

    def embed_many(self, items: list[tuple[str, Tensor]], kind: str) -> list[Tensor]:
        """Embed many pieces with one call per modality; returns one (T_j, D) per item."""
        out: list[Tensor | None] = [None] * len(items)
        by_mod: dict[str, list[int]] = {}
        for j, (m, _) in enumerate(items):
            by_mod.setdefault(m, []).append(j)
        k = self.kind_vec(kind)
        for m, idx in by_mod.items():
            flat = self.embed(m, torch.cat([items[j][1] for j in idx])) + k
            for j, part in zip(idx, flat.split([items[j][1].shape[0] for j in idx]), strict=True):
                out[j] = part
        return out  # type: ignore[return-value]

    def pieces(self, pieces: list[Piece], kind: str = "input") -> list[Tensor]:
        return self.embed_many([(p.modality, p.data) for p in pieces], kind)


class TimeEmbedding(nn.Module):
    """Sinusoidal features of ``t in [0, 1]`` followed by a small MLP: (N,) -> (N, D)."""

    def __init__(self, D: int, n_freq: int = 64):
        super().__init__()
        self.n_freq = n_freq
        self.mlp = nn.Sequential(nn.Linear(2 * n_freq, D), nn.SiLU(), nn.Linear(D, D))

    def forward(self, t: Tensor) -> Tensor:
        freqs = torch.exp(-math.log(1000.0) * torch.arange(self.n_freq, device=t.device) / self.n_freq)
        ang = 1000.0 * at_least_f32(t)[:, None] * freqs                       # (N, n_freq)
        return self.mlp(torch.cat((ang.sin(), ang.cos()), dim=-1).to(self.mlp[0].weight.dtype))


class Embedder(nn.Module):
    def __init__(self, cfg: UniLaDiRConfig):
        super().__init__()
        D = cfg.hidden_size
        self.cfg = cfg
        self.features = FeatureEmbed(cfg)
        self.latent_in = nn.Linear(cfg.d_latent, D)                   # W_in: d_latent -> D
        self.time = TimeEmbedding(D)
        self.target_queries = nn.ParameterDict({
            m: nn.Parameter(0.02 * torch.randn(cfg.max_target_tokens, D))
            for m in cfg.feature_dims})
        if cfg.output == "action":
            self.action_in = nn.Linear(cfg.action_dim, D)
            self.action_pos = nn.Parameter(0.02 * torch.randn(cfg.action_horizon, D))

    def block(self, z: Tensor, kind: str, t: Tensor | None = None,
              time_emb: Tensor | None = None) -> Tensor:
        """Thought block(s) z (N, Q, d_latent) -> (N, Q, D); noisy blocks add the time embedding of
        t (N,), or ``time_emb`` (N, D) when it is already known (the sampler's memo)."""
        h = self.latent_in(z) + self.features.kind_vec(kind)
        if time_emb is None and t is not None:
            time_emb = self.time(t)
        if time_emb is not None:
            h = h + time_emb[:, None, :]
        return h

    def target_placeholders(self, modality: str, length: int) -> Tensor:
        """Inputs of a continuous target stream: learned placeholders, never the GT features. (T, D)"""
        if length > self.cfg.max_target_tokens:
            raise ValueError(f"a {modality} target of {length} tokens is longer than "
                             f"max_target_tokens={self.cfg.max_target_tokens}")
        f = self.features
        return (self.target_queries[modality][:length] + f.kind_vec("target")
                + f.modality.weight[MODALITIES.index(modality)])

    def target_placeholders_many(self, modality: str, lengths: list[int]) -> Tensor:
        """The placeholders of many target streams of ``modality``, back to back: (sum lengths, D)."""
        if max(lengths) > self.cfg.max_target_tokens:
            raise ValueError(f"a {modality} target of {max(lengths)} tokens is longer than "
                             f"max_target_tokens={self.cfg.max_target_tokens}")
        table = self.target_placeholders(modality, self.cfg.max_target_tokens)   # (T_max, D)
        idx = torch.cat([torch.arange(n) for n in lengths]).to(table.device)
        return table[idx]

    def text_streams(self, ids: list[Tensor], kind: str) -> Tensor:
        """:meth:`text_stream` of many label sequences in one embedding call: (sum T_j, D)."""
        shifted = torch.cat([torch.cat((u.new_full((1,), SOT), u[:-1])) for u in ids])
        return self.features.embed("text", shifted) + self.features.kind_vec(kind)

    def text_stream(self, ids: Tensor, kind: str) -> Tensor:
        """Teacher-forced text stream: inputs ``[<sot>, u_1 .. u_{T-1}]`` for labels ``u_1..u_T``. (T, D)"""
        return self.text_streams([ids], kind)

    def actions(self, a_t: Tensor, t: Tensor, time_emb: Tensor | None = None) -> Tensor:
        """Action-query inputs (N, H, D) of a noisy chunk a_t (N, H, A) at flow time t (N,):
        :func:`.action_head.action_queries`."""
        return action_queries(self, a_t, t, time_emb)
