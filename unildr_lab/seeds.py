"""Seeds of the kit's data: held-out evaluation data never shares a seed with training data.

A run of seed ``s`` trains on batches drawn from ``s`` (each task's ``batch(step, batch_size,
s)``) and is evaluated on data drawn from ``held_out_seed(s) = HELD_OUT_SEED + s``. The offset
is far above any training seed the kit uses, so the two never meet
(``docs/design.md#toy-tasks``).
"""

from __future__ import annotations

HELD_OUT_SEED = 10_000        # data seed of the held-out evaluation data of training seed 0


def held_out_seed(train_seed: int = 0) -> int:
    """The data seed of the held-out evaluation data of a run trained with ``train_seed``."""
    return HELD_OUT_SEED + int(train_seed)
