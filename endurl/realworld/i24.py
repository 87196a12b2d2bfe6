"""Streaming reader of I-24 MOTION trajectory files (docs/method.md §2.3).

A file holds JSON documents, one per trajectory, either as one JSON array or one after the
other (one per line, as ``mongoexport`` writes them); ``.gz`` files are read through gzip.
Files of many GB exist, so documents are decoded one at a time with
``json.JSONDecoder.raw_decode`` over chunks of text: memory holds one document, never the file.

Each document becomes a :class:`Trajectory` in SI units (feet → metres). Malformed input raises
:class:`TrajectoryFormatError` naming the file, the trajectory and the field.
"""
from __future__ import annotations

import gzip
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

FEET_M = 0.3048
CHUNK_CHARS = 1 << 20
TRUNCATION_MARGIN = 64  # characters: a number or literal cut by a chunk boundary
REQUIRED_ARRAYS = ("timestamp", "x_position", "y_position")


class TrajectoryFormatError(ValueError):
    """A trajectory file that does not follow the I-24 MOTION format (file, trajectory, field)."""


@dataclass(frozen=True)
class Trajectory:
    """One vehicle's trajectory: times in s, positions in m (x along the road, y across it)."""

    id: str
    timestamp_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    direction: int
    length_m: float | None = None
    vehicle_class: int | None = None

    @property
    def s_m(self) -> np.ndarray:
        """Position along the direction of travel (``direction · x``), increasing as it drives."""
        return self.direction * self.x_m

    @property
    def n(self) -> int:
        return len(self.timestamp_s)


def _open_text(path: Path):
    if path.suffix == ".gz":
        return gzip.open(path, "rt", encoding="utf-8")
    return open(path, encoding="utf-8")


class _Chunks:
    """A growing text buffer over a file, with the line/column of any position for errors."""

    def __init__(self, f, path: Path, chunk_chars: int) -> None:
        self.f, self.path, self.chunk = f, path, chunk_chars
        self.buf, self.pos, self.eof = "", 0, False
        self.lines_before = 0  # newlines in text already dropped from the buffer
        self.col_base = 0  # characters of the current line already dropped

    def more(self, at_least: int = 0) -> bool:
        """Read another chunk (drop consumed text first); False at end of file."""
        if self.eof:
            return False
        if self.pos:
            dropped = self.buf[: self.pos]
            nl = dropped.count("\n")
            self.lines_before += nl
            self.col_base = len(dropped) - dropped.rfind("\n") - 1 if nl else self.col_base + len(dropped)
            self.buf, self.pos = self.buf[self.pos:], 0
        text = self.f.read(max(self.chunk, at_least))
        if not text:
            self.eof = True
            return False
        self.buf += text
        return True

    def skip_space(self) -> str:
        """Advance past whitespace; return the next character ('' at end of file)."""
        while True:
            n = len(self.buf)
            while self.pos < n and self.buf[self.pos] in " \t\r\n":
                self.pos += 1
            if self.pos < n:
                return self.buf[self.pos]
            if not self.more():
                return ""

    def where(self, pos: int | None = None) -> str:
        pos = self.pos if pos is None else pos
        head = self.buf[:pos]
        nl = head.count("\n")
        col = pos - head.rfind("\n") if nl else self.col_base + pos + 1
        return f"line {self.lines_before + nl + 1}, column {col}"

    def error(self, message: str, pos: int | None = None) -> TrajectoryFormatError:
        return TrajectoryFormatError(f"{self.path}: not valid JSON at {self.where(pos)}: {message}")


def iter_documents(path: str | Path, chunk_chars: int = CHUNK_CHARS) -> Iterator[object]:
    """Yield the JSON documents of ``path`` one at a time (a JSON array, or documents in a row)."""
    path = Path(path)
    decoder = json.JSONDecoder()
    try:
        f = _open_text(path)
    except OSError as e:
        raise TrajectoryFormatError(f"{path}: cannot read the file: {e.strerror}") from None
    with f:
        c = _Chunks(f, path, chunk_chars)
        try:
            first = c.skip_space()
        except UnicodeDecodeError as e:
            raise TrajectoryFormatError(f"{path}: not a text (UTF-8) file: {e.reason}") from None
        in_array = first == "["
        if in_array:
            c.pos += 1
            if c.skip_space() == "]":
                c.pos += 1
                _expect_end(c)
                return
        while True:
            if not c.skip_space():
                if in_array:
                    raise c.error("the array is not closed (missing ']')")
                return
            yield _decode_one(c, decoder)
            if in_array:
                sep = c.skip_space()
                if sep == ",":
                    c.pos += 1
                    continue
                if sep == "]":
                    c.pos += 1
                    _expect_end(c)
                    return
                raise c.error("expected ',' or ']' after a document" if sep else "the array is not closed (missing ']')")


def _decode_one(c: _Chunks, decoder: json.JSONDecoder) -> object:
    """Decode the document at the cursor, reading more text until it is complete."""
    need = c.chunk
    while True:
        try:
            obj, end = decoder.raw_decode(c.buf, c.pos)
        except json.JSONDecodeError as e:
            # a document cut by the chunk's end fails near that end (or inside an unterminated
            # string): read more and retry; a failure well inside the text is a real error
            incomplete = e.pos >= len(c.buf) - TRUNCATION_MARGIN or e.msg.startswith("Unterminated string")
            err = c.error(e.msg, e.pos)  # located before more() moves the buffer
            if incomplete and c.more(need):
                need *= 2  # doubling keeps re-decoding of a long document linear overall
                continue
            raise err from None
        # a bare number may continue in the next chunk: make sure it is complete
        if end == len(c.buf) and not c.eof and not isinstance(obj, (dict, list, str)) and c.more(need):
            continue
        c.pos = end
        return obj


def _expect_end(c: _Chunks) -> None:
    if c.skip_space():
        raise c.error("unexpected text after the end of the array")


# -- documents → trajectories ----------------------------------------------------------------------
def _doc_id(doc: dict, index: int) -> str:
    raw = doc.get("_id")
    if isinstance(raw, dict) and "$oid" in raw:  # MongoDB extended JSON
        raw = raw["$oid"]
    return str(raw) if raw is not None else f"#{index}"


def _numbers(doc: dict, field: str, fail) -> np.ndarray:
    values = doc[field]
    if not isinstance(values, list):
        raise fail(field, f"must be an array of numbers, got {type(values).__name__}")
    if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in values):
        bad = next(v for v in values if isinstance(v, bool) or not isinstance(v, (int, float)))
        raise fail(field, f"must be an array of numbers, found {bad!r}")
    arr = np.asarray(values, dtype=float)
    if not np.isfinite(arr).all():
        raise fail(field, f"not finite at sample {int(np.flatnonzero(~np.isfinite(arr))[0])}")
    return arr


def parse_trajectory(doc: object, index: int, path: str | Path) -> Trajectory:
    """Validate one I-24 MOTION document (docs/method.md §2.3) and convert it to SI units.

    Required: ``timestamp``, ``x_position``, ``y_position`` (arrays of the same length, feet
    and seconds, timestamps strictly increasing) and ``direction`` (±1). Optional: ``_id``
    (else the document's position names it), ``length`` (feet), ``coarse_vehicle_class``.
    """
    if not isinstance(doc, dict):
        raise TrajectoryFormatError(f"{path}: document {index}: must be a JSON object, got {type(doc).__name__}")
    tid = _doc_id(doc, index)

    def fail(field: str, message: str) -> TrajectoryFormatError:
        return TrajectoryFormatError(f"{path}: trajectory {tid!r} (document {index}): {field}: {message}")

    for field in (*REQUIRED_ARRAYS, "direction"):
        if field not in doc:
            raise fail(field, "missing")
    t, x, y = (_numbers(doc, f, fail) for f in REQUIRED_ARRAYS)
    for field, arr in (("x_position", x), ("y_position", y)):
        if len(arr) != len(t):
            raise fail(field, f"has {len(arr)} samples but timestamp has {len(t)}")
    if len(t) and not (np.diff(t) > 0).all():
        raise fail("timestamp", f"not strictly increasing at sample {int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1}")
    direction = doc["direction"]
    if isinstance(direction, bool) or direction not in (1, -1):
        raise fail("direction", f"must be 1 or -1, got {direction!r}")
    length = doc.get("length")
    if length is not None:
        if isinstance(length, list):  # some releases store one length per sample
            length = float(np.median(length)) if length else None
        if length is not None and (isinstance(length, bool) or not isinstance(length, (int, float))
                                   or not math.isfinite(length) or length <= 0):
            raise fail("length", f"must be a positive number of feet, got {doc.get('length')!r}")
    cls = doc.get("coarse_vehicle_class")
    return Trajectory(
        id=tid, timestamp_s=t, x_m=x * FEET_M, y_m=y * FEET_M, direction=int(direction),
        length_m=None if length is None else float(length) * FEET_M,
        vehicle_class=int(cls) if isinstance(cls, (int, float)) and not isinstance(cls, bool) else None,
    )


def read_trajectories(path: str | Path, chunk_chars: int = CHUNK_CHARS) -> Iterator[Trajectory]:
    """Stream the trajectories of one I-24 MOTION file."""
    for i, doc in enumerate(iter_documents(path, chunk_chars)):
        yield parse_trajectory(doc, i, path)
