"""The decisions file: one JSON object per processed frame (JSON Lines), the pipeline's answer.

Byte-exact format, so that two runs can be compared with `cmp`:

* UTF-8 (in practice ASCII: `ensure_ascii`), `\\n` after every record, including the last, no BOM;
* each record is `Decision.to_json_dict()` in its own key order (frame, stamp_ns, target_id, box,
  source, distance, threshold[, bearing_rad, distance_m]), written with `separators=(",", ":")`;
* floats are written by Python's shortest round-trip repr of the values `to_json_dict()` already
  rounded; NaN and infinities are refused, because they are not JSON and would make the file
  unreadable to other tools.

Every record is validated on write and on read with the same rules, so a file the writer accepts is
always a file the reader accepts.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from types import TracebackType
from typing import IO, Any

from carpe.errors import InputError
from carpe.types import DECISION_SOURCES, Decision

REQUIRED_KEYS: tuple[str, ...] = ("frame", "stamp_ns", "target_id", "box", "source", "distance", "threshold")
POSE_KEYS: tuple[str, ...] = ("bearing_rad", "distance_m")


class DecisionsFormatError(InputError):
    """A decisions record is malformed; the message names the file and the 1-based line number."""


def _is_int(value: Any) -> bool:
    # bool is a subclass of int in Python, but `true` is never a valid frame number or id.
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return (_is_int(value) or isinstance(value, float)) and math.isfinite(value)


def validate_record(record: Any, previous_frame: int | None = None) -> None:
    """Raise ValueError (without location) if `record` is not a valid decisions record.

    `previous_frame` is the frame of the record before it; frames must increase strictly, because a
    decisions file has exactly one record per processed frame, in processing order.
    """
    if not isinstance(record, dict):
        raise ValueError(f"expected a JSON object, got {type(record).__name__}")
    missing = [key for key in REQUIRED_KEYS if key not in record]
    if missing:
        raise ValueError(f"missing key(s) {missing}")
    unknown = sorted(set(record) - set(REQUIRED_KEYS) - set(POSE_KEYS))
    if unknown:
        raise ValueError(f"unknown key(s) {unknown}")
    frame = record["frame"]
    if not _is_int(frame) or frame < 0:
        raise ValueError(f"'frame' must be a non-negative integer, got {frame!r}")
    if previous_frame is not None and frame <= previous_frame:
        raise ValueError(f"frames must increase strictly: frame {frame} follows frame {previous_frame}")
    if not _is_int(record["stamp_ns"]):
        raise ValueError(f"'stamp_ns' must be an integer, got {record['stamp_ns']!r}")
    target_id, box, source = record["target_id"], record["box"], record["source"]
    if target_id is not None and not _is_int(target_id):
        raise ValueError(f"'target_id' must be an integer or null, got {target_id!r}")
    if box is not None:
        if not isinstance(box, list) or len(box) != 4 or not all(_is_number(v) for v in box):
            raise ValueError(f"'box' must be null or [x1, y1, x2, y2] of finite numbers, got {box!r}")
        if box[2] < box[0] or box[3] < box[1]:
            raise ValueError(f"'box' must have x2 >= x1 and y2 >= y1, got {box!r}")
    if source not in DECISION_SOURCES:
        raise ValueError(f"'source' must be one of {list(DECISION_SOURCES)}, got {source!r}")
    # The same invariants as carpe.types.Decision, so that every record maps back to a Decision.
    if (target_id is None) != (box is None):
        raise ValueError("'target_id' and 'box' must be both null or both set")
    if target_id is None and source != "none":
        raise ValueError(f"a record without target must have source 'none', got {source!r}")
    for key in ("distance", "threshold"):
        if record[key] is not None and not _is_number(record[key]):
            raise ValueError(f"'{key}' must be a finite number or null, got {record[key]!r}")
    present = [key for key in POSE_KEYS if key in record]
    if present and len(present) != len(POSE_KEYS):
        raise ValueError(f"'bearing_rad' and 'distance_m' come together, got only {present}")
    if present:
        if not _is_number(record["bearing_rad"]):
            raise ValueError(f"'bearing_rad' must be a finite number, got {record['bearing_rad']!r}")
        if record["distance_m"] is not None and not _is_number(record["distance_m"]):
            raise ValueError(f"'distance_m' must be a finite number or null, got {record['distance_m']!r}")


def encode_record(record: dict[str, Any]) -> str:
    """One line of the decisions file, newline included."""
    return json.dumps(record, ensure_ascii=True, allow_nan=False, sort_keys=False, separators=(",", ":")) + "\n"


class DecisionsWriter:
    """Streaming writer: `with DecisionsWriter(path) as out: out.write(decision)`.

    Each line is flushed as it is written, so that a run that is killed leaves every decision it made
    (at most the last line can be cut, and the reader reports that line).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._handle: IO[str] | None = self.path.open("w", encoding="utf-8", newline="\n")
        self._previous_frame: int | None = None
        self.count = 0

    def write(self, decision: Decision) -> None:
        self.write_record(decision.to_json_dict())

    def write_record(self, record: dict) -> None:
        """Write one `Decision.to_json_dict()` record (for a caller that already has it)."""
        if self._handle is None:
            raise ValueError(f"{self.path}: writer is closed")
        try:
            validate_record(record, self._previous_frame)
        except ValueError as error:
            raise DecisionsFormatError(f"{self.path}: decision for frame {record.get('frame')}: {error}") from None
        self._handle.write(encode_record(record))
        self._handle.flush()
        self._previous_frame = record["frame"]
        self.count += 1

    def close(self) -> None:
        if self._handle is not None:
            self._handle.close()
            self._handle = None

    def __enter__(self) -> DecisionsWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def write_decisions(path: str | Path, decisions: Iterable[Decision]) -> int:
    """Write all `decisions` to `path` (replacing it); returns the number of records written."""
    with DecisionsWriter(path) as writer:
        for decision in decisions:
            writer.write(decision)
        return writer.count


def _refuse_constant(name: str) -> float:
    # json.loads accepts NaN / Infinity / -Infinity by default; they are not JSON.
    raise ValueError(f"{name} is not valid JSON")


def read_decisions(path: str | Path) -> list[dict[str, Any]]:
    """Read and validate a decisions file; raises DecisionsFormatError naming `path:line` on a bad record."""
    path = Path(path)
    records: list[dict[str, Any]] = []
    previous_frame: int | None = None
    with path.open("r", encoding="utf-8", newline="") as handle:
        for line_number, line in enumerate(handle, start=1):
            text = line.rstrip("\r\n")
            try:
                if not text.strip():
                    raise ValueError("empty line")
                try:
                    record = json.loads(text, parse_constant=_refuse_constant)
                except json.JSONDecodeError as error:
                    raise ValueError(f"not valid JSON ({error.msg} at column {error.colno})") from None
                validate_record(record, previous_frame)
            except ValueError as error:
                raise DecisionsFormatError(f"{path}:{line_number}: {error}") from None
            records.append(record)
            previous_frame = record["frame"]
    return records
