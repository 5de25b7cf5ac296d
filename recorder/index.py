"""A session's own index (`carpe.index` metadata, written at close): what `carpe info` and a range replay need,
without reading the file's chunks.

An hour at 10 frames/s is 36,000 decisions in every chunk of half a gigabyte: counting them, or finding the state
snapshot before a frame, by reading the messages would take seconds. The writer counts as it writes and stores the
counts and the snapshots' frames and log times in one metadata record beside the summary. A file without it (one
`carpe recover` rebuilt, a split part cut off, an earlier carpe) is read the slow way, with the same result.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field

INDEX_RECORD = "carpe.index"


@dataclass
class SessionIndex:
    frames: int = 0  # frames with a decision (every recorded frame has one)
    first_frame: int | None = None
    last_frame: int | None = None
    with_target: int = 0
    sources: Counter = field(default_factory=Counter)  # decision source -> frames
    events: Counter = field(default_factory=Counter)  # re-identifier event -> frames
    snapshots: list[tuple[int, int, str]] = field(default_factory=list)  # (frame, log time, reason), file order

    def add_decision(self, frame: int, has_target: bool, source: str, event: str) -> None:
        self.frames += 1
        self.first_frame = frame if self.first_frame is None else self.first_frame
        self.last_frame = frame
        self.with_target += has_target
        self.sources[source] += 1
        if event:
            self.events[event] += 1

    def add_snapshot(self, frame: int, log_time: int, reason: str) -> None:
        self.snapshots.append((frame, log_time, reason))

    def to_metadata(self) -> dict[str, str]:
        return {
            "frames": str(self.frames),
            "first_frame": "" if self.first_frame is None else str(self.first_frame),
            "last_frame": "" if self.last_frame is None else str(self.last_frame),
            "with_target": str(self.with_target),
            "sources": json.dumps(dict(sorted(self.sources.items()))),
            "events": json.dumps(dict(sorted(self.events.items()))),
            "snapshots": json.dumps(self.snapshots, separators=(",", ":")),
        }

    @staticmethod
    def from_metadata(record: dict[str, str] | None) -> SessionIndex | None:
        """The index of a `carpe.index` record, or None (absent, or not one this carpe wrote: read the file)."""
        if not record:
            return None
        try:
            return SessionIndex(
                frames=int(record["frames"]),
                first_frame=int(record["first_frame"]) if record["first_frame"] else None,
                last_frame=int(record["last_frame"]) if record["last_frame"] else None,
                with_target=int(record["with_target"]),
                sources=Counter({str(k): int(v) for k, v in json.loads(record["sources"]).items()}),
                events=Counter({str(k): int(v) for k, v in json.loads(record["events"]).items()}),
                snapshots=[(int(f), int(t), str(r)) for f, t, r in json.loads(record["snapshots"])],
            )
        except (KeyError, ValueError, TypeError):
            return None
