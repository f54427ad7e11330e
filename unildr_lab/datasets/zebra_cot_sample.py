"""A small synthetic file in the Zebra-CoT layout, so the loader (:mod:`.zebra_cot`) is tested,
and demoed, without the real data: :func:`sample_rows` makes rows ("which colour is the largest
square?", 2-4 thoughts, interleaved images), :func:`write_zebra_cot_sample` writes any rows
as a Zebra-CoT Parquet file (image columns as PNG ``{bytes, path}`` structs).
"""

from __future__ import annotations

import io
import random
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image, ImageDraw

from .zebra_cot import _IMAGE_COLUMN, IMAGE_STRUCT, REQUIRED


def _column_order(name: str) -> tuple:
    if name in REQUIRED:
        return (0, REQUIRED.index(name))
    if m := _IMAGE_COLUMN.fullmatch(name):
        return (1 if m[1] == "problem" else 2, int(m[2]))
    return (3, name)


def _image_cell(value, name: str) -> dict | None:
    if value is None or isinstance(value, dict):
        return value
    if isinstance(value, bytes | bytearray):  # raw bytes, written as given (tests: bad bytes)
        return {"bytes": bytes(value), "path": None}
    if isinstance(value, Image.Image):
        buf = io.BytesIO()
        value.save(buf, format="PNG")
        return {"bytes": buf.getvalue(), "path": f"{name}.png"}
    raise TypeError(f"{name}: expected a PIL image, bytes or None, got {type(value).__name__}")


def write_zebra_cot_sample(path: str | Path, rows: list[dict],
                           row_group_size: int | None = None) -> Path:
    """Write ``rows`` (column -> value) as a Zebra-CoT Parquet file; return its path.

    The columns are the union of the rows' keys (a key a row lacks is null there), so
    leaving a key out of every row writes a file without that column. Image columns
    take PIL images (stored as PNG ``{bytes, path}`` structs), raw bytes or None.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    names = sorted(dict.fromkeys(k for r in rows for k in r) or REQUIRED, key=_column_order)
    table = {}
    for name in names:
        values = [r.get(name) for r in rows]
        if _IMAGE_COLUMN.fullmatch(name):
            table[name] = pa.array([_image_cell(v, name) for v in values], type=IMAGE_STRUCT)
        else:
            table[name] = pa.array(values, type=pa.string() if name in REQUIRED else None)
    pq.write_table(pa.table(table), path, row_group_size=row_group_size)
    return path


COLOURS = {"red": (220, 40, 40), "green": (40, 170, 60), "blue": (50, 80, 220),
           "yellow": (230, 200, 40), "purple": (140, 60, 180)}


def sample_rows(n: int = 4, seed: int = 0) -> list[dict]:
    """``n`` synthetic rows, "which colour is the largest square?", with 2-4 thoughts.

    Each row has a 48x48 ``problem_image_1`` with three squares; rows with three or more
    thoughts outline the largest square (``reasoning_image_1``), rows with four also crop
    it (``reasoning_image_2``). Deterministic given ``seed``.
    """
    rng = random.Random(seed)
    rows = []
    for _ in range(n):
        names = rng.sample(sorted(COLOURS), 3)
        sizes = rng.sample([6, 8, 10, 12, 14], 3)
        boxes = []  # one square per 16-pixel column, so they never overlap
        for col, s in enumerate(sizes):
            x, y = col * 16 + 1, rng.randrange(0, 48 - s)
            boxes.append((x, y, x + s - 1, y + s - 1))
        scene = Image.new("RGB", (48, 48), (0, 0, 0))
        draw = ImageDraw.Draw(scene)
        for name, box in zip(names, boxes, strict=True):
            draw.rectangle(box, fill=COLOURS[name])
        big = max(range(3), key=lambda j: sizes[j])
        colour, box = names[big], boxes[big]
        outlined = scene.copy()
        x0, y0, x1, y1 = box
        ImageDraw.Draw(outlined).rectangle((x0 - 1, y0 - 1, x1 + 1, y1 + 1), outline="white")
        crop = scene.crop((x0, y0, x1 + 1, y1 + 1)).resize((16, 16), Image.NEAREST)

        k = rng.randint(2, 4)
        thoughts = [f"The image shows three squares: {', '.join(names)}."]
        row = {"Question": "Which colour is the largest square? "
                           "<image_start>[problem_image_1]<image_end>",
               "problem_image_1": scene, "reasoning_image_1": None, "reasoning_image_2": None}
        if k == 2:
            thoughts.append(f"The {colour} square is the largest, {sizes[big]} pixels wide.")
        else:
            thoughts.append("I outline the largest square. "
                            "<image_start>[reasoning_image_1]<image_end>")
            thoughts.append(f"Its side is {sizes[big]} pixels, more than the others.")
            row["reasoning_image_1"] = outlined
        if k == 4:
            thoughts.append("I crop it to read the colour. "
                            f"<image_start>[reasoning_image_2]<image_end> It is {colour}.")
            row["reasoning_image_2"] = crop
        row["Text Reasoning Trace"] = " ".join(f"THOUGHT {i}: {t}"
                                               for i, t in enumerate(thoughts, start=1))
        row["Final Answer"] = colour
        rows.append(row)
    return rows
