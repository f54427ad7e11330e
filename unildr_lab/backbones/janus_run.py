"""What a run on a Janus backbone sets up besides the model (``docs/design.md#backbones``).

On ``janus`` (a local Janus-Pro checkpoint) and ``janus-tiny`` (a tiny random one):

* config fields: a local checkpoint fixes the widths and depth (:func:`backbone_fields`);
* images: a task that takes an image encoder (:class:`unildr_lab.tasks.base.TakesImageEncoder`)
  gets the backbone's SigLIP tower, so its image features are SigLIP tokens of width D
  (:func:`config_for_task` before the model is built, :func:`prepare` after; this changes the
  task object);
* words: a fresh model's word embeddings and LM-head rows start from Janus's
  (:mod:`.janus_text`); a resumed or loaded model keeps its own.

Other backbones need none of this: every function here leaves them as they are.
"""

from __future__ import annotations

from dataclasses import replace

from ..tasks.base import TakesImageEncoder

JANUS_BACKBONES = ("janus", "janus-tiny")


def is_janus(backbone: str) -> bool:
    return backbone in JANUS_BACKBONES


def backbone_fields(backbone: str, janus_path: str | None) -> dict:
    """Config fields a backbone fixes: for real Janus weights, the checkpoint's own sizes."""
    if backbone != "janus":
        return {}
    if not janus_path:
        raise ValueError("--backbone janus needs --janus-path: a local Janus-Pro checkpoint folder")
    from .janus import janus_checkpoint_fields
    return {"janus_path": str(janus_path), **janus_checkpoint_fields(janus_path)}


def config_for_task(cfg, task):
    """``cfg`` (a :class:`unildr_lab.UniLaDiRConfig`) for ``task`` on its backbone: on Janus, the
    images of a task that takes an image encoder are SigLIP tokens of width D."""
    if is_janus(cfg.backbone) and isinstance(task, TakesImageEncoder):
        return replace(cfg, feature_dims={**cfg.feature_dims, "image": cfg.hidden_size})
    return cfg


def prepare(task, model, fresh: bool) -> None:
    """On Janus: give ``task`` the backbone's SigLIP image encoder (if it takes one) and, for a
    ``fresh`` model (not resumed, not loaded), start its words from Janus's embedding."""
    if not is_janus(model.cfg.backbone):
        return
    from .janus_images import attach_janus_images
    attach_janus_images(task, model)               # note: changes the task object passed in
    if fresh:                                      # the words as Janus knows them
        from .janus_text import init_text_from_janus, janus_token_ids
        init_text_from_janus(model, task.vocab, janus_token_ids(model, task.vocab, model.cfg.janus_path))
