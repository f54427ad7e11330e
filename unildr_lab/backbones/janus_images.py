"""Task images through Janus's frozen SigLIP tower and aligner (the image side of SPEC §5).

On a Janus backbone ``runs.train`` / ``runs.load_run`` hand a task that accepts it
(``task.use_image_encoder``, e.g. pointer-chase) a :class:`SiglipImageEncoder` built on the
model's own ``backbone.image_encoder``. The task's images (the grid in ``x``) and its image
teacher steps then become SigLIP tokens already in the language model's width D, instead of the
task's hand-made frozen features; the image adapter of the kit maps them D -> D. The tower's
weights are part of the model checkpoint (frozen), so a loaded run sees the same features.

Preprocessing: uint8 RGB (H, W, 3) -> nearest-neighbour resize to the tower's image size ->
[-1, 1] (Janus's image processor normalises with mean = std = 0.5) -> (1, 3, S, S).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from ..memo import PixelMemo

MEMO_LIMIT = 50_000            # memoised outputs kept at most (a pure function of the pixels)


class SiglipImageEncoder:
    """uint8 image (H, W, 3) -> SigLIP tokens (N_img, D) float32; ``pooled`` -> (1, D), their mean.

    The same interface as the toy tasks' own frozen encoders (``__call__``, ``pooled``,
    ``width``), memoised by the image bytes like them.
    """

    def __init__(self, image_encoder, width: int):
        self.tower = image_encoder                      # JanusImageEncoder (frozen, eval mode)
        self.size = int(image_encoder.vision_model.config.image_size)
        self.width = int(width)
        self._memo = PixelMemo(MEMO_LIMIT)

    def preprocess(self, image: np.ndarray) -> Tensor:
        """(H, W, 3) uint8 -> pixel_values (1, 3, S, S) in [-1, 1]."""
        if image.ndim != 3 or image.shape[-1] != 3:
            raise ValueError(f"image must be (H, W, 3) RGB, got shape {image.shape}")
        if image.dtype != np.uint8:
            raise ValueError(f"image must be uint8 RGB, got dtype {image.dtype}")
        x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float()
        x = F.interpolate(x, size=(self.size, self.size), mode="nearest")
        return x / 127.5 - 1.0

    def _encode(self, image: np.ndarray) -> Tensor:
        feats = self.tower(self.preprocess(image))[0].float()                    # (N_img, D)
        if feats.shape[-1] != self.width:
            raise ValueError(f"the SigLIP aligner gives width {feats.shape[-1]}, expected {self.width}")
        return feats

    def __call__(self, image: np.ndarray) -> Tensor:
        return self._memo("tokens", image, self._encode)

    def pooled(self, image: np.ndarray) -> Tensor:
        return self._memo("pooled", image, lambda im: self(im).mean(0, keepdim=True))


def attach_janus_images(task, model) -> bool:
    """Give ``task`` the SigLIP encoder of ``model``'s Janus backbone if the task takes one;
    returns whether it did."""
    if not hasattr(task, "use_image_encoder") or not hasattr(model.backbone, "image_encoder"):
        return False
    task.use_image_encoder(SiglipImageEncoder(model.backbone.image_encoder, model.cfg.hidden_size))
    return True
