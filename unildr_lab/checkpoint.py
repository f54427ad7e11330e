"""Checkpoints: ``model.safetensors`` + ``config.json``, written atomically; never pickle.

A checkpoint folder holds

* ``config.json``       — ``{"model": UniLaDiRConfig, "task": ..., "train": ..., "step": ...}``
* ``model.safetensors`` — the model's state dict
* ``trainer.safetensors`` / ``trainer.json`` — optimizer moments, RNG state and step, so that
  ``--resume`` continues to the same result as an uninterrupted run
* ``metrics.json``      — the training log and the last evaluation

Every file is written to a temporary name in the same folder and moved into place with
``os.replace`` (atomic on POSIX), so a crash never leaves a half-written file behind.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from .config import UniLaDiRConfig


class CheckpointError(ValueError):
    """A checkpoint that cannot be loaded into the model asked for; the message says why."""


def atomic_write(path: Path, write) -> None:
    """Call ``write(tmp_path)`` then atomically move ``tmp_path`` to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_json(path: Path, obj) -> None:
    def w(tmp):
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=2, sort_keys=True)
            f.write("\n")
    atomic_write(path, w)


def read_json(path: Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path} does not exist")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{path} is not valid JSON: {err}") from None


def save_tensors(path: Path, tensors: dict[str, torch.Tensor], metadata: dict | None = None) -> None:
    flat = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    atomic_write(path, lambda tmp: save_file(flat, tmp, metadata=metadata))


def save_model(folder: Path, model, extra_config: dict | None = None) -> None:
    """Write ``model.safetensors`` and ``config.json`` (the model config plus ``extra_config``)."""
    folder = Path(folder)
    save_tensors(folder / "model.safetensors", model.state_dict())
    write_json(folder / "config.json", {"model": model.cfg.to_dict(), **(extra_config or {})})


def load_state(model, folder: Path) -> None:
    """Load ``model.safetensors`` into ``model``; any missing, unexpected or mis-shaped tensor
    raises :class:`CheckpointError` naming it (a checkpoint of another configuration)."""
    path = Path(folder) / "model.safetensors"
    if not path.exists():
        raise CheckpointError(f"{path} does not exist")
    try:
        state = load_file(str(path))
    except (SafetensorError, OSError) as err:      # e.g. a pickle or a truncated file; name the file
        raise CheckpointError(f"{path} is not a readable safetensors file ({err})") from None
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(v.shape)}"
              for k, v in own.items() if k in state and state[k].shape != v.shape]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing {missing[:5]}{' ...' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"unexpected {unexpected[:5]}{' ...' if len(unexpected) > 5 else ''}")
        if shapes:
            parts.append("shape mismatch " + "; ".join(shapes[:5]))
        raise CheckpointError(f"{path} was written for another configuration: " + ", ".join(parts))
    model.load_state_dict(state, strict=True)


def load_model(folder: Path, **overrides):
    """Build the model a checkpoint folder describes and load its weights.

    ``overrides`` replace config fields that do not change the weights (e.g. ``janus_path``).
    Returns ``(model, config_json)``.
    """
    from .model import UniLaDiR

    folder = Path(folder)
    cfg_json = read_json(folder / "config.json")
    if "model" not in cfg_json:
        raise CheckpointError(f"{folder / 'config.json'} has no 'model' section")
    try:
        cfg = UniLaDiRConfig.from_dict({**cfg_json["model"], **overrides})
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{folder / 'config.json'}: {err}") from None
    model = UniLaDiR(cfg)
    load_state(model, folder)
    model.eval()
    return model, cfg_json
