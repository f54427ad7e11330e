"""The reasoning chain: task input ``x``, teacher steps ``s_i``, output ``y``.

In the kit's words: docs/design.md#the-reasoning-chain.

A training example is ``(x, steps, y)``:

* ``x`` is a list of :class:`Piece` (image patches, question tokens, point-cloud
  tokens, robot state), concatenated in order;
* ``steps`` is the teacher chain ``s_1 .. s_K`` (``K >= 0``), each a :class:`Step`
  with a modality, the features the encoder reads (``s_i``) and the fixed
  supervision target (``s_i^GT``);
* ``y`` is a :class:`Piece` of modality ``"text"`` (answer tokens) or ``"action"``
  (a chunk of 7-D actions).

Text data are int64 token ids of shape ``(T,)``; continuous data are float32
features of shape ``(T, F_m)`` where ``F_m`` is the modality's feature width.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

MODALITIES = ("text", "image", "pointcloud", "state")
CONTINUOUS = ("image", "pointcloud", "state")
OUTPUTS = ("text", "action")


class ChainError(ValueError):
    """A chain, step or piece that the model cannot consume; the message names the problem."""


@dataclass(frozen=True)
class Piece:
    """One contiguous segment of the task input or the output.

    modality: one of MODALITIES (inputs) or OUTPUTS (outputs).
    data:     text/answer -> (T,) int64 token ids; continuous -> (T, F_m) float32.
    """

    modality: str
    data: Tensor

    @property
    def length(self) -> int:
        return int(self.data.shape[0])


@dataclass(frozen=True)
class Step:
    """One teacher reasoning step s_i with its supervision target s_i^GT.

    features: what the latent encoder reads; (T,) ids for text, (T, F_m) otherwise.
    target:   s_i^GT; defaults to ``features`` (text: the same tokens, teacher
              forced; continuous: the frozen teacher features).
    """

    modality: str
    features: Tensor
    target: Tensor | None = None

    @property
    def gt(self) -> Tensor:
        return self.features if self.target is None else self.target


@dataclass
class Example:
    """``(x, steps, y)`` (docs/design.md#the-reasoning-chain); ``meta``: task facts (hops, family, ...)."""

    inputs: list[Piece]
    steps: list[Step]
    output: Piece
    meta: dict = field(default_factory=dict)
    # pieces the action stream reads before its queries: e.g. the robot state at the
    # decision time, when a chain made at an earlier reasoning update is reused (docs/design.md#toy-tasks)
    output_context: list[Piece] = field(default_factory=list)

    @property
    def n_steps(self) -> int:
        return len(self.steps)


def _check_tensor(where: str, modality: str, t: Tensor, feature_dims: dict[str, int],
                  vocab_size: int | None, values: bool = True) -> None:
    if not isinstance(t, Tensor):
        raise ChainError(f"{where}: data must be a torch.Tensor, got {type(t).__name__}")
    if t.shape[0] == 0:
        raise ChainError(f"{where}: empty {modality} segment (length 0)")
    if modality == "text":
        if t.dim() != 1 or t.dtype not in (torch.int64, torch.int32):
            raise ChainError(f"{where}: text must be a 1-D integer tensor of token ids, "
                             f"got shape {tuple(t.shape)} dtype {t.dtype}")
        if values and vocab_size is not None and (int(t.min()) < 0 or int(t.max()) >= vocab_size):
            raise ChainError(f"{where}: token id out of range [0, {vocab_size})")
        return
    if t.dim() != 2:
        raise ChainError(f"{where}: {modality} features must be 2-D (T, F), got shape {tuple(t.shape)}")
    want = feature_dims.get(modality)
    if want is None:
        raise ChainError(f"{where}: the model has no feature width for modality '{modality}' "
                         f"(configured: {sorted(feature_dims)})")
    if t.shape[1] != want:
        raise ChainError(f"{where}: {modality} features have width {t.shape[1]}, "
                         f"the model expects {want}")
    if values and not torch.isfinite(t).all():
        raise ChainError(f"{where}: {modality} features contain NaN or inf")


def validate_example(ex: Example, feature_dims: dict[str, int], vocab_size: int | None = None,
                     max_steps: int | None = None, action_dim: int | None = None,
                     values: bool = True) -> None:
    """Raise :class:`ChainError` naming the first problem of ``ex``; return None if it is usable.

    ``values=False`` checks only structure, types and shapes, not the values (token ids in
    range, features finite): for callers that check the values of a whole batch at once
    (:func:`values_ok`) and come back with ``values=True`` only to name a bad example."""
    if not ex.inputs:
        raise ChainError("example has an empty task input x")
    for j, p in enumerate(ex.inputs):
        if p.modality not in MODALITIES:
            raise ChainError(f"input piece {j}: unknown modality '{p.modality}' "
                             f"(allowed: {', '.join(MODALITIES)})")
        _check_tensor(f"input piece {j}", p.modality, p.data, feature_dims, vocab_size, values)
    if max_steps is not None and ex.n_steps > max_steps:
        raise ChainError(f"chain has {ex.n_steps} steps, more than max_blocks={max_steps}")
    for i, s in enumerate(ex.steps, start=1):
        if s.modality not in MODALITIES:
            raise ChainError(f"step {i}: unknown modality '{s.modality}' "
                             f"(allowed: {', '.join(MODALITIES)})")
        _check_tensor(f"step {i} features", s.modality, s.features, feature_dims, vocab_size, values)
        _check_tensor(f"step {i} target", s.modality, s.gt, feature_dims, vocab_size, values)
    for j, p in enumerate(ex.output_context):
        if p.modality not in MODALITIES:
            raise ChainError(f"output context piece {j}: unknown modality '{p.modality}'")
        _check_tensor(f"output context piece {j}", p.modality, p.data, feature_dims, vocab_size, values)
    y = ex.output
    if ex.output_context and y.modality != "action":
        raise ChainError("output_context is only read by an action output")
    if y.modality not in OUTPUTS:
        raise ChainError(f"output: unknown modality '{y.modality}' (allowed: {', '.join(OUTPUTS)})")
    if y.modality == "text":
        _check_tensor("output", "text", y.data, feature_dims, vocab_size, values)
    else:
        a = y.data
        if a.dim() != 2 or (action_dim is not None and a.shape[1] != action_dim):
            raise ChainError(f"output: actions must have shape (H, {action_dim}), got {tuple(a.shape)}")
        if values and not torch.isfinite(a).all():
            raise ChainError("output: actions contain NaN or inf")


def values_ok(examples: list[Example], vocab_size: int | None) -> bool:
    """Whether every token id of ``examples`` is in ``[0, vocab_size)`` and every feature and
    action is finite, checked with one reduction per kind instead of one per tensor."""
    ids, feats = [], []
    for ex in examples:
        pieces = [*ex.inputs, *ex.output_context, ex.output]
        for t in [p.data for p in pieces] + [u for s in ex.steps for u in (s.features, s.gt)]:
            (ids if not t.is_floating_point() else feats).append(t.reshape(-1))
    if ids and vocab_size is not None:
        lo, hi = torch.aminmax(torch.cat(ids))
        if int(lo) < 0 or int(hi) >= vocab_size:
            return False
    return not feats or bool(torch.isfinite(torch.cat(feats)).all())


def finite_or_raise(name: str, x: Tensor) -> Tensor:
    """Return ``x`` if every entry is finite, else raise naming ``name``."""
    if not torch.isfinite(x).all():
        bad = int((~torch.isfinite(x)).sum())
        raise ChainError(f"{name}: {bad} NaN/inf value(s)")
    return x


def ceil_div(a: int, b: int) -> int:
    return int(math.ceil(a / b))
