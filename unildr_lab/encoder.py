"""The latent encoder ``E_theta``: teacher steps ``s_i`` -> clean thought blocks ``z_i*`` (paper §3.2).

One packed pass per encoder path, order ``[s_1; q; s_2; q; ...]``, under
:func:`unildr_lab.masks.latent_encoding_mask`; the hidden states at the query positions,
projected to ``d_latent`` (and layer-normed, see ``UniLaDiRConfig.latent_norm``), are
``z_i*``. The ``unified`` path shares the reasoner's backbone, the learnable query block
``q`` and the output projection across every modality; a ``separate`` path (one per
modality not routed through the unified encoder, docs/design.md#variants) owns a backbone of the same
architecture, its own ``q``, output projection and feature embedding.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .chain import Example
from .config import UniLaDiRConfig
from .embed import FeatureEmbed
from .masks import latent_encoding_mask
from .packing import Canvas


class EncoderPath(nn.Module):
    def __init__(self, cfg: UniLaDiRConfig, backbone: nn.Module | None,
                 features: FeatureEmbed | None):
        super().__init__()
        self.cfg = cfg
        self.own_backbone = backbone      # None: use the reasoner's (shared) backbone
        self.own_features = features      # None: use the reasoner's feature embedding
        self.query = nn.Parameter(0.02 * torch.randn(cfg.n_query, cfg.hidden_size))  # q (Q, D)
        self.out = nn.Linear(cfg.hidden_size, cfg.d_latent)                          # W_out

    def project(self, h: Tensor) -> Tensor:
        """Hidden states at query positions (N, Q, D) -> z* (N, Q, d_latent)."""
        z = self.out(h)
        return F.layer_norm(z, z.shape[-1:]) if self.cfg.latent_norm else z

    def forward(self, jobs: list[tuple[int, list[int], list]], backbone: nn.Module,
                features: FeatureEmbed) -> tuple[list[tuple[int, int]], Tensor]:
        """Encode ``jobs = [(b, step_indices, steps)]``; returns ``(where, z)``: z (N, Q, d) holds
        z_i* of step i of example b at row n for ``where[n] = (b, i)``."""
        backbone = self.own_backbone if self.own_backbone is not None else backbone
        features = self.own_features if self.own_features is not None else features
        layouts = [latent_encoding_mask([s.features.shape[0] for s in steps], self.cfg.n_query)
                   for _, _, steps in jobs]
        canvas = Canvas(layouts, self.cfg.hidden_size, self.query)
        items = [(s.modality, s.features) for _, _, steps in jobs for s in steps]
        teacher_at, query_at = [], []
        for b, (_, segs) in enumerate(layouts):
            for seg in segs:
                (teacher_at if seg.kind == "teacher" else query_at).append((b, seg.start, seg.length))
        Q, D = self.cfg.n_query, self.cfg.hidden_size
        q = self.query + features.kind_vec("query")                                  # (Q, D)
        canvas.put_spans(teacher_at, torch.cat(features.embed_many(items, "teacher")))
        canvas.put_spans(query_at, q.expand(len(query_at), Q, D).reshape(-1, D))
        p = canvas.build()
        h = backbone(p.embeds, p.mask, p.positions)                                  # (B, L, D)
        hq = h.reshape(-1, D)[canvas.rows(query_at, h.device).view(-1, Q)]             # (N, Q, D)
        z = self.project(hq)                                                          # (N, Q, d)
        where = [(b, i) for b, idx, _ in jobs for i in idx]
        return where, z


class LatentEncoder(nn.Module):
    """Routes each teacher step to its encoder path (``cfg.encoder_group``) and runs each path once."""

    def __init__(self, cfg: UniLaDiRConfig, backbone: nn.Module, features: FeatureEmbed):
        super().__init__()
        self.cfg = cfg
        groups = sorted({cfg.encoder_group(m) for m in cfg.modalities})
        paths = {}
        for g in groups:
            if g == "unified":
                paths[g] = EncoderPath(cfg, None, None)
            else:  # same architecture and initial weights, its own copy from here on
                paths[g] = EncoderPath(cfg, copy.deepcopy(backbone), copy.deepcopy(features))
        self.paths = nn.ModuleDict(paths)
        if cfg.latent_target == "frozen":      # frozen-separate control: targets stay fixed
            self.requires_grad_(False)

    def forward(self, examples: list[Example], backbone: nn.Module,
                features: FeatureEmbed) -> list[Tensor]:
        """z* of every example: a list of (K_b, Q, d_latent) (K_b may be 0)."""
        cfg = self.cfg
        like = next(self.parameters())
        where: list[tuple[int, int]] = []      # (b, i) of each row of the blocks below
        blocks: list[Tensor] = []
        for g, path in self.paths.items():
            jobs = []
            for b, ex in enumerate(examples):
                idx = [i for i, s in enumerate(ex.steps) if cfg.encoder_group(s.modality) == g]
                if idx:
                    jobs.append((b, idx, [ex.steps[i] for i in idx]))
            if not jobs:
                continue
            with torch.set_grad_enabled(torch.is_grad_enabled() and cfg.latent_target != "frozen"):
                w, zg = path(jobs, backbone, features)
            where += w
            blocks.append(zg)
        Ks = [ex.n_steps for ex in examples]
        if not blocks:
            return [like.new_zeros(0, cfg.n_query, cfg.d_latent) for _ in examples]
        # rows in example-major, step order; then one split into per-example views
        rank = {bi: n for n, bi in enumerate(where)}
        order = [rank[(b, i)] for b, K in enumerate(Ks) for i in range(K)]
        z = torch.cat(blocks)[torch.tensor(order, device=like.device)]               # (sum K, Q, d)
        return list(z.split(Ks))

    def frozen_copy(self, backbone: nn.Module, features: FeatureEmbed) -> LatentEncoder:
        """A fixed snapshot in which every path owns copies of what it used (separate-stage)."""
        snap = copy.deepcopy(self)
        for path in snap.paths.values():
            if path.own_backbone is None:
                path.own_backbone = copy.deepcopy(backbone)
                path.own_features = copy.deepcopy(features)
        return snap.requires_grad_(False)
