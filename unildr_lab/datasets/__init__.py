"""Loaders for real data layouts; they read local paths only, never the network.

``zebra_cot``: Zebra-CoT Parquet rows -> chains of interleaved text and image steps
(docs/design.md#toy-tasks); ``zebra_cot_sample``: a writer for small files in the same layout,
for tests and notebooks.
"""

from unildr_lab.datasets.zebra_cot import (
    ReadStats,
    ZebraCoTError,
    ZebraRow,
    read_zebra_cot,
    row_to_example,
)
from unildr_lab.datasets.zebra_cot_sample import sample_rows, write_zebra_cot_sample

__all__ = [
    "ReadStats",
    "ZebraCoTError",
    "ZebraRow",
    "read_zebra_cot",
    "row_to_example",
    "sample_rows",
    "write_zebra_cot_sample",
]
