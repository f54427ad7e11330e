"""Read the Zebra-CoT layout into the kit's chain ``(x, s_1..s_K, y)`` (the paper's interleaved
text-and-image reasoning chains).

A Zebra-CoT file is Parquet whose rows have the columns

    Question              str; may reference problem images inline
    Text Reasoning Trace  str; steps marked ``THOUGHT 1:``, ``THOUGHT 2:``, ...
    Final Answer          str
    problem_image_k       {bytes: binary, path: string} or null, k = 1..N
    reasoning_image_k     {bytes: binary, path: string} or null, k = 1..N

and the text references an image as ``<image_start>[reasoning_image_2]<image_end>``.

Parsing is strict, because the layout promises a one-to-one mapping between the non-null
``reasoning_image_k`` columns and their placeholders: a leftover ``<image_start>`` or
``<image_end>`` (unclosed, unopened, nested, or a pair around anything but one ``[column]``
placeholder), a placeholder naming a column the file lacks or a null image, and a non-null
``reasoning_image_k`` that no placeholder references are each a :class:`ZebraCoTError` that
names file, row and column, never text kept or an image dropped in silence. A non-null
``problem_image_k`` that the question does not reference still goes into ``x``.

:func:`read_zebra_cot` yields one :class:`ZebraRow` per record (markers cut out of
the text, images decoded with PIL); :func:`row_to_example` turns a row into an
:class:`~unildr_lab.chain.Example` whose teacher steps interleave text and images.
:mod:`.zebra_cot_sample` writes a small file in the same layout, so the loader is tested,
and demoed, without the real data. Real data is only
ever opened from a local path: nothing here touches the network.
"""

from __future__ import annotations

import io
import re
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image
from torch import Tensor

from unildr_lab.chain import Example, Piece, Step

REQUIRED = ("Question", "Text Reasoning Trace", "Final Answer")
IMAGE_STRUCT = pa.struct([("bytes", pa.binary()), ("path", pa.string())])

_IMAGE_COLUMN = re.compile(r"(problem|reasoning)_image_(\d+)")
_MARKER = re.compile(r"<image_start>|<image_end>")
_PLACEHOLDER = re.compile(r"\s*\[([^\[\]]*)\]\s*")
_THOUGHT = re.compile(r"THOUGHT\s*\d+\s*:")


class ZebraCoTError(ValueError):
    """A Zebra-CoT file or row the loader cannot use; the message names file, row and problem.

    problem: what is wrong, naming the column it is in (the text that follows "file, row n: ").
    source:  the Parquet file, or None; row: the 0-based row in it, or None for the whole file.
    column:  the column at fault (an image column, or the text column holding a bad marker).
    reason:  a short fixed key for the kind of problem ("nested_marker", "unreferenced_image",
             ...), so :attr:`ReadStats.by_reason` can count the rows skipped for each kind.
    """

    def __init__(self, problem: str, source: str | Path | None = None, row: int | None = None, *,
                 column: str | None = None, reason: str = "bad_row"):
        self.problem, self.source, self.row = problem, source, row
        self.column, self.reason = column, reason
        where = [str(source)] if source is not None else []
        if row is not None:
            where.append(f"row {row}")
        super().__init__(f"{', '.join(where)}: {problem}" if where else problem)


@dataclass
class ZebraRow:
    """One Zebra-CoT record, decoded.

    index:          row number in ``source`` (0-based).
    question:       the question with its image markers removed.
    problem_images: PIL images, in the order the question references them, then any
                    other non-null ``problem_image_k`` in column order.
    steps:          ``("text", str)`` / ``("image", PIL.Image)`` in trace order; each
                    THOUGHT's text is split at its image markers, empty fragments dropped.
    answer:         the final answer.
    source:         the Parquet file the row came from.
    """

    index: int
    question: str
    problem_images: list[Image.Image]
    steps: list[tuple[str, str | Image.Image]]
    answer: str
    source: Path


@dataclass
class ReadStats:
    """Filled in by :func:`read_zebra_cot`: rows yielded, and the errors of rows skipped."""

    read: int = 0
    errors: list[ZebraCoTError] = field(default_factory=list)

    @property
    def skipped(self) -> int:
        return len(self.errors)

    @property
    def by_reason(self) -> Counter[str]:
        """Rows skipped per :attr:`ZebraCoTError.reason`."""
        return Counter(e.reason for e in self.errors)

    def summary(self) -> str:
        """'read N rows, skipped M bad rows: K nested_marker (first: <its error>); ...'."""
        text = f"read {self.read} rows, skipped {self.skipped} bad rows"
        if not self.errors:
            return text
        first = {}
        for e in self.errors:
            first.setdefault(e.reason, e)
        return text + ": " + "; ".join(f"{n} {reason} (first: {first[reason]})"
                                       for reason, n in self.by_reason.most_common())


# --- parsing one record -----------------------------------------------------------------


def split_markers(text: str, column: str = "text",
                  bad: Callable[..., ZebraCoTError] | None = None) -> list[tuple[str, str]]:
    """'see <image_start>[problem_image_1]<image_end> here' ->
    [("text", "see"), ("ref", "problem_image_1"), ("text", "here")]; blank text dropped.

    Any ``<image_start>`` or ``<image_end>`` not part of one ``<image_start>[name]<image_end>``
    pair raises: unclosed, unopened, nested, or around anything but a single ``[name]``.
    ``column`` names the text in the message; ``bad(problem, column=, reason=)`` builds the
    error (default: a :class:`ZebraCoTError` without file or row).
    """
    if bad is None:
        def bad(problem: str, **kw) -> ZebraCoTError:
            return ZebraCoTError(problem, **kw)

    def fail(problem: str, reason: str) -> ZebraCoTError:
        return bad(f"{column}: {problem}", column=column, reason=reason)

    out: list[tuple[str, str]] = []
    done = 0            # text[:done] is in ``out``
    opened = None       # the <image_start> waiting for its <image_end>
    for m in _MARKER.finditer(text):
        if m[0] == "<image_start>":
            if opened is not None:
                raise fail(f"<image_start> at character {m.start()} is nested in the one at "
                           f"character {opened.start()}, which has no <image_end> before it",
                           "nested_marker")
            opened = m
            continue
        if opened is None:
            raise fail(f"<image_end> at character {m.start()} has no <image_start> before it",
                       "unbalanced_marker")
        content = text[opened.end():m.start()]
        if not (ph := _PLACEHOLDER.fullmatch(content)):
            shown = content if len(content) <= 60 else content[:57] + "..."
            raise fail(f"the image marker at character {opened.start()} holds {shown!r}, not one "
                       "[column] placeholder such as [reasoning_image_1]", "not_a_placeholder")
        if before := text[done:opened.start()].strip():
            out.append(("text", before))
        out.append(("ref", ph[1].strip()))
        done, opened = m.end(), None
    if opened is not None:
        raise fail(f"<image_start> at character {opened.start()} has no <image_end> after it",
                   "unbalanced_marker")
    if rest := text[done:].strip():
        out.append(("text", rest))
    return out


def _has_bytes(cell) -> bool:
    """Whether an image cell holds image bytes (a struct with only a path counts as null)."""
    return (cell.get("bytes") if isinstance(cell, dict) else cell) is not None


def _decode(cell, name: str, bad: Callable[..., ZebraCoTError]) -> Image.Image | None:
    """An image cell ({bytes, path} struct, raw bytes or null) -> PIL image, or None if null."""
    data = cell.get("bytes") if isinstance(cell, dict) else cell
    if data is None:  # a struct with a path but no bytes counts as null: we open no paths
        return None
    if not isinstance(data, bytes | bytearray):
        raise bad(f"{name} holds {type(data).__name__}, expected image bytes", column=name,
                  reason="undecodable_image")
    try:
        img = Image.open(io.BytesIO(data))
        img.load()  # Image.open is lazy; force the decode so bad bytes fail here
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        raise bad(f"{name} could not be decoded as an image ({type(e).__name__}: {e})",
                  column=name, reason="undecodable_image") from e
    return img


def parse_record(record: dict, index: int, source: str | Path) -> ZebraRow:
    """One Parquet record (column -> value) -> :class:`ZebraRow`; raises ZebraCoTError."""

    def bad(problem: str, *, column: str | None = None, reason: str = "bad_row") -> ZebraCoTError:
        return ZebraCoTError(problem, source, index, column=column, reason=reason)

    def text(column: str) -> str:
        value = record.get(column)
        if not isinstance(value, str):
            got = "null" if value is None else type(value).__name__
            raise bad(f"{column} is {got}, expected a string", column=column, reason="bad_text")
        return value

    decoded: dict[str, Image.Image | None] = {}

    def image(name: str, where: str) -> Image.Image:
        if not _IMAGE_COLUMN.fullmatch(name):
            raise bad(f"{where} references [{name}], which is not problem_image_k or "
                      "reasoning_image_k", column=name, reason="not_an_image_column")
        if name not in record:
            raise bad(f"{where} references {name}, but the file has no column {name}",
                      column=name, reason="missing_column")
        if name not in decoded:
            decoded[name] = _decode(record[name], name, bad)
        if decoded[name] is None:
            raise bad(f"{where} references {name}, which is null (no image bytes)", column=name,
                      reason="null_image")
        return decoded[name]

    question_text = text("Question")
    question = split_markers(question_text, "Question", bad)
    refs = list(dict.fromkeys(v for kind, v in question if kind == "ref"))
    for name in refs:
        if name.startswith("reasoning_image_"):
            raise bad(f"Question references {name}; only problem images belong in the question",
                      column=name, reason="misplaced_image")
    problem_images = [image(name, "Question") for name in refs]
    others = sorted((int(m[2]), m[0]) for c in record
                    if (m := _IMAGE_COLUMN.fullmatch(c)) and m[1] == "problem" and c not in refs)
    for _, name in others:
        if (img := _decode(record[name], name, bad)) is not None:
            problem_images.append(img)

    column = "Text Reasoning Trace"
    trace = text(column)
    if not trace.strip():
        raise bad(f"{column} is empty", column=column, reason="empty_trace")
    if not _THOUGHT.search(trace):
        raise bad(f"{column} has no 'THOUGHT n:' markers", column=column, reason="no_thoughts")
    steps: list[tuple[str, str | Image.Image]] = []
    used = set(refs)
    for kind, value in split_markers(trace, column, bad):
        if kind == "ref":
            steps.append(("image", image(value, column)))
            used.add(value)
            continue
        # text before the first THOUGHT is kept too, rather than lost
        steps.extend(("text", t.strip()) for t in _THOUGHT.split(value) if t.strip())

    for _, name in sorted((int(m[2]), m[0]) for c in record
                          if (m := _IMAGE_COLUMN.fullmatch(c)) and m[1] == "reasoning"):
        if name not in used and _has_bytes(record[name]):
            named = re.search(rf"\b{name}\b", trace)
            bare = f" ({column} names it without <image_start>...<image_end>)" if named else ""
            raise bad(f"{name} holds an image, but no <image_start>[{name}]<image_end> references "
                      f"it{bare}", column=name, reason="unreferenced_image")

    return ZebraRow(index=index, question=" ".join(v for kind, v in question if kind == "text"),
                    problem_images=problem_images, steps=steps,
                    answer=text("Final Answer").strip(), source=Path(source))


# --- reading files ----------------------------------------------------------------------


def parquet_files(path: str | Path) -> list[Path]:
    """A Parquet file -> [it]; a folder -> its ``*.parquet`` files (any depth), sorted."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"Zebra-CoT path does not exist: {path}")
    if not p.is_dir():
        return [p]
    files = sorted(f for f in p.rglob("*.parquet") if f.is_file())
    if not files:
        raise FileNotFoundError(f"no *.parquet files under {p}")
    return files


def _records(file: Path, batch_size: int) -> Iterator[tuple[int, dict]]:
    # A Python file object, never a path string: pyarrow would resolve 's3://...' itself.
    with open(file, "rb") as fh:
        try:
            pf = pq.ParquetFile(fh)
        except (pa.ArrowException, OSError) as e:
            raise ZebraCoTError(f"not a readable Parquet file ({e})", file) from e
        names = pf.schema_arrow.names
        missing = [c for c in REQUIRED if c not in names]
        if missing:
            raise ZebraCoTError(f"missing required column(s) {missing}; the file has {names}",
                                file)
        columns = [*REQUIRED, *(n for n in names if _IMAGE_COLUMN.fullmatch(n))]
        index = 0
        for batch in pf.iter_batches(batch_size=batch_size, columns=columns):
            for record in batch.to_pylist():
                yield index, record
                index += 1


def read_zebra_cot(path: str | Path, limit: int | None = None, *, skip_bad: bool = False,
                   stats: ReadStats | None = None, batch_size: int = 64) -> Iterator[ZebraRow]:
    """Yield the rows of a local Zebra-CoT Parquet file, or of every file in a folder.

    limit:      stop after this many rows (over all files); None reads everything.
    skip_bad:   skip rows that raise :class:`ZebraCoTError` and record them in ``stats``
                (counted per reason in ``stats.by_reason``); file-level problems, such as
                a missing required column, always raise.
    stats:      a :class:`ReadStats` to fill in; pass one to see what was skipped.
    batch_size: rows decoded per Parquet batch, so huge files are never loaded whole.

    A missing path raises FileNotFoundError now, not at the first ``next``.
    """
    if limit is not None and limit < 0:
        raise ValueError(f"limit must be None or >= 0, got {limit}")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    files = parquet_files(path)
    return _read(files, limit, skip_bad, stats if stats is not None else ReadStats(), batch_size)


def _read(files: list[Path], limit: int | None, skip_bad: bool, stats: ReadStats,
          batch_size: int) -> Iterator[ZebraRow]:
    n = 0
    for file in files:
        if limit is not None and n >= limit:
            return
        for index, record in _records(file, batch_size):
            try:
                row = parse_record(record, index, file)
            except ZebraCoTError as e:
                if not skip_bad:
                    raise
                stats.errors.append(e)
                continue
            n += 1
            stats.read += 1
            yield row
            if limit is not None and n >= limit:
                return


# --- a row as the kit's chain -----------------------------------------------------------


def row_to_example(row: ZebraRow, tokenize: Callable[[str], Tensor],
                   encode_image: Callable[[Image.Image], Tensor],
                   max_steps: int | None = None) -> Example:
    """A :class:`ZebraRow` -> the kit's chain ``Example(x, steps, y)`` (:mod:`unildr_lab.chain`).

    tokenize:     str -> (T,) int64 token ids.
    encode_image: PIL image -> (T, F) float32 features (a frozen image encoder).

    x     = [Piece("image", (T, F)) per problem image] + [Piece("text", question ids)]
    steps = [Step("text", (T,)) | Step("image", (T, F))] in trace order
    y     = Piece("text", answer ids);  meta = {"index", "source"}
    """

    def bad(problem: str) -> ZebraCoTError:
        return ZebraCoTError(problem, row.source, row.index)

    def encoded(t, modality: str, what: str) -> Tensor:
        dims = 1 if modality == "text" else 2
        if not isinstance(t, Tensor) or t.dim() != dims or t.shape[0] == 0:
            fn = "tokenize" if modality == "text" else "encode_image"
            got = tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__
            raise bad(f"{what}: {fn} returned {got}, expected a non-empty {dims}-D tensor")
        return t

    if not row.steps:
        raise bad("the reasoning chain is empty (no text or image in any THOUGHT)")
    if max_steps is not None and len(row.steps) > max_steps:
        raise bad(f"the chain has {len(row.steps)} steps, more than max_steps={max_steps}")
    inputs = [Piece("image", encoded(encode_image(img), "image", f"problem image {j + 1}"))
              for j, img in enumerate(row.problem_images)]
    if row.question:
        inputs.append(Piece("text", encoded(tokenize(row.question), "text", "question")))
    if not inputs:
        raise bad("the task input x is empty (no question text and no problem image)")
    steps = [Step(kind, encoded(tokenize(v) if kind == "text" else encode_image(v), kind,
                                f"step {i}"))
             for i, (kind, v) in enumerate(row.steps, start=1)]
    answer = encoded(tokenize(row.answer), "text", "answer")
    return Example(inputs, steps, Piece("text", answer),
                   meta={"index": row.index, "source": str(row.source)})


# --- writing files in the same layout ---------------------------------------------------
