"""Reading user files safely: every problem found is a FileProblem (where, what vs expected), and
all of a file's problems are raised together, so an import is all-or-nothing.

Shared by every reader: scenemark JSON/CSV anchors, the other tools' formats and trajectory CSV.
"""

from __future__ import annotations

import codecs
import csv
import io
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

from ..core.errors import UserError

MAX_LISTED_PROBLEMS = 10  # the error message lists this many; .problems holds all of them
# Number literals accepted in CSV cells: plain ASCII decimal, optionally with fraction/exponent.
# (int()/float() alone would also take "1_000", " ١٢ " or "nan".)
_INT_TEXT_RE = re.compile(r"^[+-]?[0-9]+$")
_FLOAT_TEXT_RE = re.compile(r"^[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?$")
_MAX_INT_DIGITS = 4000  # int() refuses more than 4300 digits; anything this long is out of range anyway


@dataclass(frozen=True)
class FileProblem:
    """One thing wrong with an imported file: where (``location``) and what was found vs expected."""

    source: str
    location: str  # "line 3", "anchors[3].frame", or "" for the whole file
    message: str

    def __str__(self) -> str:
        return f"{self.source}: {self.location}: {self.message}" if self.location else f"{self.source}: {self.message}"


class InterchangeFileError(UserError):
    """An imported file has problems; ``.problems`` lists all of them, the message the first few."""

    what = "file"

    def __init__(self, problems: Sequence[FileProblem]):
        if not problems:
            raise ValueError("InterchangeFileError needs at least one problem")
        self.problems: list[FileProblem] = list(problems)
        n = len(self.problems)
        lines = [f"{self.what} {self.problems[0].source!r} has {n} problem{'s' if n != 1 else ''}:"]
        lines += [f"  {p}" for p in self.problems[:MAX_LISTED_PROBLEMS]]
        if n > MAX_LISTED_PROBLEMS:
            lines.append(f"  ... and {n - MAX_LISTED_PROBLEMS} more")
        super().__init__("\n".join(lines))


class AnchorFileError(InterchangeFileError):
    """An anchor file (JSON or CSV) failed validation; nothing from it may be applied."""

    what = "anchor file"


@dataclass(frozen=True)
class CsvRow:
    """A non-blank CSV record: its first physical line (1-based) and its cells, stripped."""

    line: int
    cells: list[str]


def describe_value(value: object) -> str:
    """A short description of a parsed JSON value for error messages, in JSON's own words."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        digits = str(abs(value))
        if len(digits) > 20:  # keep a 4000-digit number from flooding the message
            return f"{'-' if value < 0 else ''}{digits[:12]}... ({len(digits)} digits)"
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        text = value if len(value) <= 40 else value[:37] + "..."
        # ensure_ascii keeps control characters and lone surrogates printable
        return json.dumps(text, ensure_ascii=False).encode("utf-8", "backslashreplace").decode("utf-8") + " (a string)"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, dict):
        return "an object"
    return type(value).__name__


def frame_range_text(n_frames: int) -> str:
    """'an integer frame 0..99' (or the no-frames case): the 'expected' half of frame errors."""
    if n_frames <= 0:
        return "no frame at all (the video has no frames)"
    return f"an integer frame 0..{n_frames - 1} (the video has {n_frames} frames, numbered from 0)"


def check_frame(value: object, n_frames: int) -> int:
    """``value`` as a frame number in [0, n_frames-1], or ValueError saying what was found and expected.

    Accepts ints and integral floats (12.0); rejects bools, strings, null, fractions, NaN/inf.
    """
    expected = frame_range_text(n_frames)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"found {describe_value(value)}; expected {expected}")
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"found {describe_value(value)}; expected {expected}")
        if not value.is_integer():
            raise ValueError(f"found {value!r}, not a whole number; expected {expected}")
        value = int(value)
    if value < 0:
        raise ValueError(f"found {describe_value(value)}, a negative frame; expected {expected}")
    if value >= n_frames:
        raise ValueError(f"found {describe_value(value)}, past the end of the video; expected {expected}")
    return value


def parse_number_cell(cell: str) -> int | float:
    """A CSV cell as a number (int when written as an integer), or ValueError naming what was found."""
    if _INT_TEXT_RE.match(cell):
        if len(cell) > _MAX_INT_DIGITS:
            return math.inf if not cell.startswith("-") else -math.inf
        return int(cell)
    if _FLOAT_TEXT_RE.match(cell):
        return float(cell)  # may be inf for 1e999: callers check finiteness
    shown = cell if len(cell) <= 40 else cell[:37] + "..."
    raise ValueError(f"found {shown!r}, not a number")


def frame_from_cell(cell: str, n_frames: int) -> int:
    """A CSV cell as a frame number in [0, n_frames-1], or ValueError saying what was found and expected."""
    try:
        value = parse_number_cell(cell)
    except ValueError as e:
        raise ValueError(f"{e}; expected {frame_range_text(n_frames)}") from None
    return check_frame(value, n_frames)


def decode_text(data: bytes | str, *, source: str) -> tuple[str, list[FileProblem]]:
    """UTF-8 text of ``data`` without a leading BOM, or ("", problems) when it is not UTF-8 text."""
    if isinstance(data, str):
        text = data
    elif isinstance(data, (bytes, bytearray, memoryview)):
        raw = bytes(data)
        for bom, name in (
            (codecs.BOM_UTF32_LE, "UTF-32"),
            (codecs.BOM_UTF32_BE, "UTF-32"),
            (codecs.BOM_UTF16_LE, "UTF-16"),
            (codecs.BOM_UTF16_BE, "UTF-16"),
        ):
            if raw.startswith(bom):
                message = f"found a {name} byte-order mark; expected UTF-8 text (re-save the file as UTF-8)"
                return "", [FileProblem(source, "", message)]
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            line = raw.count(b"\n", 0, e.start) + 1
            return "", [
                FileProblem(
                    source,
                    f"line {line}",
                    f"the byte at offset {e.start} (0x{raw[e.start]:02x}) is not valid UTF-8; "
                    "expected UTF-8 text (re-save the file as UTF-8)",
                )
            ]
    else:
        raise TypeError(f"data must be bytes or str, got {type(data).__name__}")
    text = text.removeprefix("\ufeff")
    nul = text.find("\x00")
    if nul >= 0:
        line = text.count("\n", 0, nul) + 1
        return "", [FileProblem(source, f"line {line}", "found a NUL character; expected a text file, not a binary one")]
    return text, []


def read_csv_rows(text: str, *, source: str) -> tuple[list[CsvRow], list[FileProblem]]:
    """Non-blank records of comma-separated ``text`` with their line numbers, cells stripped.

    Malformed quoting stops reading at that line (a problem says so): the csv module cannot
    resynchronise reliably after it.
    """
    rows: list[CsvRow] = []
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    next_line = 1
    while True:
        try:
            cells = next(reader)
        except StopIteration:
            return rows, []
        except csv.Error as e:
            message = f"malformed CSV ({e}); the rest of the file was not read"
            return rows, [FileProblem(source, f"line {reader.line_num}", message)]
        stripped = [c.strip() for c in cells]
        if stripped and stripped != [""]:  # [] is an empty line, [""] a line of spaces
            rows.append(CsvRow(next_line, stripped))
        next_line = reader.line_num + 1


def read_annotation_file(path: Path, max_bytes: int, what: str) -> bytes:
    """The bytes of ``path``; AnchorFileError naming it when it is unreadable or over ``max_bytes``
    (a video passed by mistake is refused before it is read)."""
    source = str(path)
    try:
        size = path.stat().st_size
        if size > max_bytes:
            message = f"the file is {size} bytes; expected {what} of at most {max_bytes} bytes (is it the video?)"
            raise AnchorFileError([FileProblem(source, "", message)])
        return path.read_bytes()
    except OSError as e:
        raise AnchorFileError([FileProblem(source, "", f"cannot read the file: {e.strerror or e}")]) from None


