"""Task images through Janus's frozen SigLIP tower and aligner (the image side of the backbone).

On a Janus backbone ``runs.train`` / ``runs.load_run`` hand a task that accepts it
(``task.use_image_encoder``, e.g. pointer-chase) a :class:`SiglipImageEncoder` built on the
model's own ``backbone.image_encoder``. The task's images (the grid in ``x``) and its image
teacher steps then become SigLIP tokens already in the language model's width D, instead of the
task's hand-made frozen features; the image adapter of the kit maps them D -> D. The tower's
weights are part of the model checkpoint (frozen), so a loaded run sees the same features.

Preprocessing is transformers' own Janus image processor, never a hand-written copy: uint8 RGB
(H, W, 3) -> the longer side resized to the tower's image size S (bicubic, the shorter side in
proportion, at least ``min_size``) -> padded to S x S with the background colour, centred ->
rescaled to [0, 1] and normalised with the processor's mean and std -> (1, 3, S, S). Which
processor (:func:`janus_image_processor`):

* a backbone loaded from a local checkpoint folder (``backbone='janus'``): the folder's
  ``preprocessor_config.json``, read offline (:func:`load_image_processor`); a Janus-Pro
  checkpoint ships one (mean = std = 0.5, background (127, 127, 127), S = 384);
* ``janus-tiny`` (random weights, no folder) or a backbone built in memory: Janus-Pro's settings
  (:func:`janus_pro_image_processor`) at the tower's image size.

The class is ``JanusImageProcessorPil``, the PIL backend of ``transformers.JanusImageProcessor``.
It is what ``transformers.JanusImageProcessor`` resolves to without torchvision (the kit's
environment.txt installs none); naming it keeps the pixels, and so the features of a saved run,
the same on a machine that has torchvision, whose backend resamples slightly differently.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from torch import Tensor

from ..memo import PixelMemo
from ..tasks.base import TakesImageEncoder
from .base import BackboneError

MEMO_LIMIT = 50_000            # memoised outputs kept at most (a pure function of the pixels)
PROCESSOR_FILE = "preprocessor_config.json"
JANUS_PROCESSOR_TYPES = ("JanusImageProcessor", "JanusImageProcessorPil")
JANUS_PRO_MEAN = JANUS_PRO_STD = (0.5, 0.5, 0.5)   # Janus-Pro's preprocessor_config.json


def _processor_class():
    from transformers import JanusImageProcessorPil
    return JanusImageProcessorPil


def janus_pro_image_processor(image_size: int):
    """Janus-Pro's image processor settings (mean = std = 0.5, hence background (127, 127, 127);
    bicubic; ``min_size`` the class default) at ``image_size`` x ``image_size``. The class's own
    defaults normalise with CLIP's mean and std, which Janus-Pro's checkpoint overrides."""
    size = int(image_size)
    return _processor_class()(size={"height": size, "width": size},
                              image_mean=list(JANUS_PRO_MEAN), image_std=list(JANUS_PRO_STD))


def load_image_processor(path: str | os.PathLike):
    """The image processor of a local Janus checkpoint folder, from its ``preprocessor_config.json``,
    offline (``local_files_only=True``). Errors name the folder and the file."""
    path = Path(path)
    file = path / PROCESSOR_FILE
    if not file.is_file():
        raise BackboneError(
            f"the Janus checkpoint at {str(path)!r} has no {PROCESSOR_FILE}: the kit preprocesses "
            "images as the checkpoint's own processor does and does not guess it (a Janus-Pro "
            "checkpoint ships one; write one with transformers.JanusImageProcessor(...)"
            f".save_pretrained({str(path)!r}))")
    try:
        fields = json.loads(file.read_text())
    except json.JSONDecodeError as err:
        raise BackboneError(f"{file} is not valid JSON: {err}") from None
    kind = fields.get("image_processor_type") if isinstance(fields, dict) else None
    if kind not in JANUS_PROCESSOR_TYPES:
        raise BackboneError(f"{file} describes a {kind!r} image processor, not a Janus one "
                            f"(image_processor_type one of {JANUS_PROCESSOR_TYPES})")
    try:
        return _processor_class().from_pretrained(str(path), local_files_only=True)
    except (OSError, TypeError, ValueError) as err:
        raise BackboneError(f"could not read the Janus image processor from {file}: {err}") from None


def janus_image_processor(image_size: int, path: str | os.PathLike | None = None):
    """The processor the kit uses for a Janus tower of ``image_size``: the checkpoint folder's
    (``path``, :func:`load_image_processor`) or Janus-Pro's settings (no folder)."""
    return load_image_processor(path) if path is not None else janus_pro_image_processor(image_size)


def processor_size(processor) -> int:
    """The square output size S of a Janus image processor; an error for anything else."""
    size = processor.size                         # a SizeDict (transformers 5) or a plain dict
    get = size.get if isinstance(size, dict) else lambda key: getattr(size, key, None)
    height, width = get("height"), get("width")
    if height is None or height != width:
        raise BackboneError(f"the Janus image processor must resize to a square (its size has "
                            f"height = width), got size={size!r}")
    if not (processor.do_resize and processor.do_pad):
        raise BackboneError("the Janus image processor must resize and pad to a square "
                            f"(do_resize={processor.do_resize}, do_pad={processor.do_pad})")
    return int(height)


def check_image(image) -> np.ndarray:
    """``image`` if it is a uint8 RGB array (H, W, 3) with H, W >= 1; else an error naming what is
    wrong (TypeError: not a numpy array; ValueError: its shape or dtype)."""
    if not isinstance(image, np.ndarray):
        hint = " (a PIL image: np.asarray(img.convert('RGB')))" if hasattr(image, "convert") else ""
        raise TypeError(f"image must be a numpy array (H, W, 3) uint8 RGB, got {type(image).__name__}{hint}")
    shape = image.shape
    if image.ndim != 3 or shape[-1] != 3:
        if image.ndim == 2:
            hint = " (greyscale: repeat it into 3 channels)"
        elif image.ndim == 3 and shape[0] == 3:
            hint = " (channels first? transpose it to (H, W, 3))"
        elif image.ndim == 3 and shape[-1] == 4:
            hint = " (RGBA: drop the alpha channel)"
        elif image.ndim == 4:
            hint = " (a batch: pass one image at a time)"
        else:
            hint = ""
        raise ValueError(f"image must be (H, W, 3) RGB, got shape {shape}{hint}")
    if min(shape[:2]) == 0:
        raise ValueError(f"image is empty: shape {shape}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8 RGB (0-255), got dtype {image.dtype}")
    return image


def preprocess_image(processor, image: np.ndarray) -> Tensor:
    """(H, W, 3) uint8 -> pixel_values (1, 3, S, S) float32: ``processor(images=image)``, the
    channel layout given explicitly (an image with H = 3 would otherwise be taken for
    channels-first)."""
    image = check_image(image)
    out = processor(images=np.ascontiguousarray(image), return_tensors="pt",
                    input_data_format="channels_last")
    return out["pixel_values"]


class SiglipImageEncoder:
    """uint8 image (H, W, 3) -> SigLIP tokens (N_img, D) float32; ``pooled`` -> (1, D), their mean.

    The same interface as the toy tasks' own frozen encoders (``__call__``, ``pooled``,
    ``width``), memoised by the image bytes and shape like them. ``processor``: the Janus image
    processor (default: the one the backbone was built with, ``image_encoder.image_processor``);
    it must resize to the tower's image size.
    """

    def __init__(self, image_encoder, width: int, processor=None):
        self.tower = image_encoder                      # JanusImageEncoder (frozen, eval mode)
        self.size = int(image_encoder.vision_model.config.image_size)
        self.processor = processor if processor is not None else image_encoder.image_processor
        got = processor_size(self.processor)
        if got != self.size:
            raise BackboneError(f"the Janus image processor resizes to {got} x {got}, but the vision "
                                f"tower takes {self.size} x {self.size} images")
        self.width = int(width)
        self._memo = PixelMemo(MEMO_LIMIT)

    def preprocess(self, image: np.ndarray) -> Tensor:
        """(H, W, 3) uint8 -> pixel_values (1, 3, S, S) float32, as the Janus image processor gives."""
        return preprocess_image(self.processor, image)

    def _encode(self, image: np.ndarray) -> Tensor:
        feats = self.tower(self.preprocess(image))[0].float()                    # (N_img, D)
        if feats.shape[-1] != self.width:
            raise ValueError(f"the SigLIP aligner gives width {feats.shape[-1]}, expected {self.width}")
        return feats

    def __call__(self, image: np.ndarray) -> Tensor:
        image = check_image(image)     # the memo keys on the raw bytes: the shape goes in the kind
        return self._memo(f"tokens{image.shape}", image, self._encode)

    def pooled(self, image: np.ndarray) -> Tensor:
        image = check_image(image)
        return self._memo(f"pooled{image.shape}", image, lambda im: self(im).mean(0, keepdim=True))


def attach_janus_images(task, model) -> bool:
    """Give ``task`` the SigLIP encoder of ``model``'s Janus backbone if the task takes one;
    returns whether it did."""
    if not isinstance(task, TakesImageEncoder) or not hasattr(model.backbone, "image_encoder"):
        return False
    task.use_image_encoder(SiglipImageEncoder(model.backbone.image_encoder, model.cfg.hidden_size))
    return True
