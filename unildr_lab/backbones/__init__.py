"""Backbones under one protocol (``docs/design.md#backbones``): ``tiny`` here, ``janus`` in
:mod:`.janus`; the mixture of transformers they host is described in :mod:`unildr_lab.mot`."""

from ..mot import n_experts
from .base import Backbone, BackboneError, KVCache
from .tiny import TinyConfig, TinyTransformer

__all__ = ["Backbone", "BackboneError", "KVCache", "TinyConfig", "TinyTransformer", "build_backbone"]


def build_backbone(cfg):
    """The backbone a :class:`unildr_lab.UniLaDiRConfig` names."""
    if cfg.backbone == "tiny":
        return TinyTransformer(TinyConfig(hidden_size=cfg.hidden_size, num_layers=cfg.num_layers,
                                          num_heads=cfg.num_heads, max_positions=cfg.max_positions,
                                          n_experts=n_experts(cfg)))
    from .janus import build_janus_backbone  # transformers is imported only when asked for
    return build_janus_backbone(cfg)
