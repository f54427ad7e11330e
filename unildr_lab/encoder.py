"""The latent encoder ``E_theta``: teacher steps ``s_i`` -> clean thought blocks ``z_i*`` (paper §3.2).

One packed pass per encoder path, order ``[s_1; q; s_2; q; ...]``, under
:func:`unildr_lab.masks.latent_encoding_mask`; the hidden states at the query positions,
projected to ``d_latent`` (and layer-normed, see ``UniLaDiRConfig.latent_norm``), are
``z_i*``. The ``unified`` path shares the reasoner's backbone, the learnable query block
``q`` and the output projection across every modality; a ``separate`` path (one per
modality not routed through the unified encoder, SPEC §3.4) owns a backbone of the same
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
                features: FeatureEmbed) -> list[tuple[int, int, Tensor]]:
        """Encode ``jobs = [(b, step_indices, steps)]``; returns ``[(b, i, z_i* (Q, d))]``."""
        backbone = self.own_backbone if self.own_backbone is not None else backbone
        features = self.own_features if self.own_features is not None else features
        layouts = [latent_encoding_mask([s.features.shape[0] for s in steps], self.cfg.n_query)
                   for _, _, steps in jobs]
        canvas = Canvas(layouts, self.cfg.hidden_size, self.query)
        items = [(s.modality, s.features) for _, _, steps in jobs for s in steps]
        teacher = iter(features.embed_many(items, "teacher"))
        q = self.query + features.kind_vec("query")                                  # (Q, D)
        gather = []
        for b, (_, segs) in enumerate(layouts):
            for seg in segs:
                if seg.kind == "teacher":
                    canvas.put(b, seg, next(teacher))
                else:
                    canvas.put(b, seg, q)
                    gather.append(canvas.flat(b, seg.start, seg.length))
        p = canvas.build()
        h = backbone(p.embeds, p.mask, p.positions)                                  # (B, L, D)
        hq = h.reshape(-1, h.shape[-1])[torch.stack(gather).to(h.device)]             # (N, Q, D)
        z = self.project(hq)                                                          # (N, Q, d)
        out, n = [], 0
        for b, idx, _ in jobs:
            for i in idx:
                out.append((b, i, z[n]))
                n += 1
        return out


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
        z: list[list[Tensor | None]] = [[None] * ex.n_steps for ex in examples]
        for g, path in self.paths.items():
            jobs = []
            for b, ex in enumerate(examples):
                idx = [i for i, s in enumerate(ex.steps) if cfg.encoder_group(s.modality) == g]
                if idx:
                    jobs.append((b, idx, [ex.steps[i] for i in idx]))
            if not jobs:
                continue
            if cfg.latent_target == "frozen":
                with torch.no_grad():
                    res = path(jobs, backbone, features)
            else:
                res = path(jobs, backbone, features)
            for b, i, zi in res:
                z[b][i] = zi
        empty = like.new_zeros(0, cfg.n_query, cfg.d_latent)
        return [torch.stack(zs) if zs else empty for zs in z]   # type: ignore[arg-type]

    def frozen_copy(self, backbone: nn.Module, features: FeatureEmbed) -> LatentEncoder:
        """A fixed snapshot in which every path owns copies of what it used (separate-stage)."""
        snap = copy.deepcopy(self)
        for path in snap.paths.values():
            if path.own_backbone is None:
                path.own_backbone = copy.deepcopy(backbone)
                path.own_features = copy.deepcopy(features)
        return snap.requires_grad_(False)
