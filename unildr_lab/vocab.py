"""A word-level vocabulary for the toy tasks, with the kit's special tokens.

Special ids are fixed so every task and checkpoint agrees on them:
``<pad>=0``, ``<sot>=1`` (start of a text target or answer stream),
``<bot>=2`` (another thought block follows), ``<eot>=3`` (the chain ends),
``<unk>=4``.
"""

from __future__ import annotations

import torch
from torch import Tensor

SPECIALS = ("<pad>", "<sot>", "<bot>", "<eot>", "<unk>")
PAD, SOT, BOT, EOT, UNK = range(len(SPECIALS))


class Vocab:
    """Maps words to ids and back; ``words`` are appended after the specials."""

    def __init__(self, words: list[str] | tuple[str, ...]):
        self.itos = list(SPECIALS) + [w for w in dict.fromkeys(words) if w not in SPECIALS]
        self.stoi = {w: i for i, w in enumerate(self.itos)}

    def __len__(self) -> int:
        return len(self.itos)

    def encode(self, text: str) -> Tensor:
        """'at cell 1 2' -> (T,) int64; unknown words map to <unk>."""
        return torch.tensor([self.stoi.get(w, UNK) for w in text.split()], dtype=torch.long)

    def decode(self, ids) -> str:
        return " ".join(self.itos[int(i)] for i in ids)
