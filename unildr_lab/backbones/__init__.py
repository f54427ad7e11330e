"""Backbones under one protocol (SPEC §5): ``tiny`` here, ``janus`` in :mod:`.janus`."""

from .base import Backbone, BackboneError, KVCache
from .tiny import TinyConfig, TinyTransformer

__all__ = ["Backbone", "BackboneError", "KVCache", "TinyConfig", "TinyTransformer", "build_backbone"]


def build_backbone(cfg):
    """The backbone a :class:`unildr_lab.UniLaDiRConfig` names."""
    if cfg.backbone == "tiny":
        return TinyTransformer(TinyConfig(hidden_size=cfg.hidden_size, num_layers=cfg.num_layers,
                                          num_heads=cfg.num_heads, max_positions=cfg.max_positions,
                                          n_experts=2 if cfg.mot else 1))
    from .janus import build_janus_backbone  # transformers is imported only when asked for
    return build_janus_backbone(cfg)
