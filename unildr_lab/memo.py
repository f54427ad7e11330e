"""Memoising pure functions: frozen image encoders (their outputs depend on the pixels only) and
per-config data kept by a process for the runs it trains one after another."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from torch import Tensor


class PixelMemo:
    """Outputs of ``fn(image)`` kept by ``(kind, raw image bytes)``; at most ``limit`` of them
    (then the memo starts afresh). Only uint8 images are accepted, since the key is the raw
    bytes; a copy is returned, so a caller's change never reaches the memo."""

    def __init__(self, limit: int):
        self.limit = limit
        self._outputs: dict[tuple[str, bytes], Tensor] = {}

    def __call__(self, kind: str, image: np.ndarray, fn: Callable[[np.ndarray], Tensor]) -> Tensor:
        if image.dtype != np.uint8:
            raise ValueError(f"image must be uint8 RGB, got dtype {image.dtype}")
        key = (kind, np.ascontiguousarray(image).tobytes())
        out = self._outputs.get(key)
        if out is None:
            out = fn(image)
            if len(self._outputs) >= self.limit:
                self._outputs.clear()
            self._outputs[key] = out
        return out.clone()


def latest(store: dict, key, make: Callable[[], object], keep: int):
    """``store[key]``, made by ``make()`` if absent; ``store`` keeps the ``keep`` latest keys made
    (the oldest dropped first): per-config data a process shares among its tasks, bounded."""
    if key not in store:
        while len(store) >= keep:
            store.pop(next(iter(store)))
        store[key] = make()
    return store[key]
