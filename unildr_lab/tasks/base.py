"""What a task is to the rest of the kit: the :class:`Task` protocol and its two optional parts.

A task is any object with these members (``tasks/pointer_chase.py``, ``tasks/tabletop/``,
``tasks/zebra_cot.py``; ``docs/design.md#toy-tasks``); it need not inherit from anything.
:func:`unildr_lab.runs.train` and the commands use only these members. Two optional parts
are protocols of their own, checked with ``isinstance``:

* :class:`ConfiguresForModel` — a task whose examples depend on the model config (tabletop:
  the ``direct`` baseline reads x at decision time, the latent policy at the reasoning time);
* :class:`TakesImageEncoder` — a task whose images may go through another encoder (on a Janus
  backbone: its SigLIP tower, :mod:`unildr_lab.backbones.janus_run`).
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable


@runtime_checkable
class Task(Protocol):
    """A task: its examples, its vocabulary and frozen encoders, its presets and its evaluation."""

    name: str               # the name get_task knows it by
    cfg: Any                # a dataclass of the task's fields (saved as the run's task_config)
    vocab: Any              # the task's :class:`unildr_lab.vocab.Vocab`

    @property
    def feature_dims(self) -> dict[str, int]:
        """Width F_m of every continuous modality the task's examples hold."""
        ...

    def model_preset(self) -> dict:
        """:class:`unildr_lab.UniLaDiRConfig` fields shared by every variant on this task."""
        ...

    def train_preset(self) -> dict:
        """:class:`unildr_lab.train.TrainConfig` fields shared by every variant on this task."""
        ...

    def batch(self, step: int, batch_size: int, seed: int) -> list:
        """The training batch of ``step`` (a list of :class:`unildr_lab.chain.Example`)."""
        ...

    def sample(self, n: int, seed: int) -> list:
        """``n`` examples drawn with ``seed`` (held-out data: :data:`unildr_lab.seeds.HELD_OUT_SEED`)."""
        ...

    def evaluate(self, model, **kw) -> dict:
        """Metrics of ``model`` on held-out data (``n=``, ``data_seed=`` among ``kw``)."""
        ...


@runtime_checkable
class ConfiguresForModel(Protocol):
    """A task whose examples depend on the model config: :func:`unildr_lab.runs.train` trains on
    ``task.for_config(cfg)``."""

    def for_config(self, model_cfg) -> Task:
        ...


@runtime_checkable
class TakesImageEncoder(Protocol):
    """A task whose image encoder can be replaced (``encoder(image) -> (N, F)`` tokens, with
    ``pooled`` and ``width``); the task's image features then have the new encoder's width."""

    def use_image_encoder(self, encoder) -> None:
        ...
