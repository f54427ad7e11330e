"""Janus's vocabulary behind the kit's word-level one: embedding and LM-head rows from Janus.

The kit keeps each task's :class:`unildr_lab.vocab.Vocab` (one id per word), so every mask
layout, segment length and checkpoint stays what it is on the ``tiny`` backbone. On a Janus
backbone the rows of the kit's token embedding (``model.embed.features.token``) and of its LM
head (``model.heads.lm``) are *initialised from Janus's*: a word that Janus's tokenizer
splits into tokens ``t_1 .. t_n`` gets

    E_kit[word] = mean_j E_janus[t_j]          W_kit[word] = mean_j W_janus[t_j]

(``E`` = ``embed_tokens``, ``W`` = ``lm_head``), so the language model reads and writes the
words as it learned them. The kit's special tokens (``<pad> <sot> <bot> <eot> <unk>``) have no
Janus counterpart and keep their fresh rows. Both layers train from there (they are the
kit's own parameters, not Janus's frozen ones).

Token ids: with a local checkpoint, Janus's tokenizer (``AutoTokenizer.from_pretrained(path,
local_files_only=True)``) encodes ``" " + word`` without special tokens; a tiny random Janus
(``janus-tiny``) has no tokenizer, and word id i maps to Janus id i (``identity_token_ids``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence

import torch

from ..vocab import SPECIALS, Vocab
from .base import BackboneError

Tokenize = Callable[[str], Sequence[int]]


def identity_token_ids(vocab: Vocab, janus_vocab_size: int) -> list[list[int]]:
    """Word id i -> Janus id i (a tiny random Janus has no tokenizer); specials -> []."""
    if len(vocab) > janus_vocab_size:
        raise BackboneError(f"the task's vocabulary has {len(vocab)} words but the Janus model only "
                            f"{janus_vocab_size} token ids; raise its vocab_size")
    return [[] if w in SPECIALS else [i] for i, w in enumerate(vocab.itos)]


def tokenizer_token_ids(vocab: Vocab, tokenize: Tokenize, janus_vocab_size: int) -> list[list[int]]:
    """Janus token ids of every kit word (``tokenize(" " + word)``); specials -> []."""
    out = []
    for w in vocab.itos:
        if w in SPECIALS:
            out.append([])
            continue
        ids = [int(t) for t in tokenize(" " + w)]
        if not ids:
            raise BackboneError(f"the Janus tokenizer gives no token for the word {w!r}")
        bad = [t for t in ids if not 0 <= t < janus_vocab_size]
        if bad:
            raise BackboneError(f"the Janus tokenizer maps {w!r} to ids {bad} outside the model's "
                                f"vocabulary of {janus_vocab_size}")
        out.append(ids)
    return out


def load_tokenizer(path: str | os.PathLike) -> Tokenize:
    """Janus's tokenizer from a local checkpoint folder (offline), as ``text -> ids``."""
    from transformers import AutoTokenizer
    try:
        tok = AutoTokenizer.from_pretrained(str(path), local_files_only=True)
    except (OSError, ValueError) as err:
        raise BackboneError(f"no usable tokenizer in the Janus checkpoint {str(path)!r}: {err}") from None
    return lambda text: tok(text, add_special_tokens=False)["input_ids"]


@torch.no_grad()
def init_text_from_janus(model, vocab: Vocab, token_ids: list[list[int]]) -> int:
    """Set the kit's token-embedding and LM-head rows of every word to the mean of its Janus
    rows (see the module docstring); returns the number of words initialised."""
    backbone = model.backbone
    E = backbone.embed_tokens.weight                                   # (V_janus, D)
    W = backbone.lm_head.weight                                        # (V_janus, D)
    token = model.embed.features.token.weight                          # (V_kit, D)
    head = model.heads.lm.weight                                       # (V_kit, D)
    if len(token_ids) != len(vocab) or token.shape[0] != len(vocab):
        raise BackboneError(f"{len(token_ids)} token-id lists for a vocabulary of {len(vocab)} "
                            f"words and a model of vocab_size {token.shape[0]}")
    if token.shape[1] != E.shape[1]:
        raise BackboneError(f"the kit's width {token.shape[1]} differs from Janus's {E.shape[1]}")
    n = 0
    for i, ids in enumerate(token_ids):
        if ids:
            idx = torch.tensor(ids, device=E.device)
            token[i] = E[idx].float().mean(0).to(token.dtype)
            head[i] = W[idx].float().mean(0).to(head.dtype)
            n += 1
    return n


def janus_token_ids(model, vocab: Vocab, janus_path: str | None) -> list[list[int]]:
    """The token ids for :func:`init_text_from_janus`: the checkpoint's tokenizer, or identity."""
    V = model.backbone.vocab_size
    if janus_path:
        return tokenizer_token_ids(vocab, load_tokenizer(janus_path), V)
    return identity_token_ids(vocab, V)
