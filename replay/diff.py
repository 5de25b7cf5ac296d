"""`carpe diff A.mcap B.mcap`: how two sessions of the same recording decide differently.

Frames are matched by index. Two decisions agree when they follow the same person: both report no
target, or their boxes overlap at IoU >= 0.5 (track ids are the tracker's numbering, which a variant of
the tracker or detector renumbers). `identical` counts frames whose decision records are equal field
by field. Identity events (init, reid, face-switch, drop, reject) that are not the same in both are listed
with both sides' chosen IDs, distances and thresholds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from carpe.boxes import iou
from carpe.types import Decision
from recorder.session import Session
from replay.engine import config_changes

IDENTITY_EVENTS = frozenset({"init", "reid", "face-switch", "drop", "reject"})


def same_target(a: Sequence[float] | None, b: Sequence[float] | None) -> bool:
    """Two target boxes (or None) follow the same person: both None, or IoU >= 0.5."""
    if a is None or b is None:
        return a is None and b is None
    return iou(a, b) >= 0.5


@dataclass(frozen=True)
class EventDifference:
    frame: int
    a: dict  # {"event", "target_id", "distance", "threshold"} of session A at that frame
    b: dict


@dataclass(frozen=True)
class SessionDiff:
    a: str
    b: str
    frames: int  # frames present in both
    only_a: int
    only_b: int
    agree: int
    identical: int
    first_divergence: dict | None  # {"frame", "a": record, "b": record}: the first frame that does not agree
    events: tuple[EventDifference, ...]
    config_changes: dict = field(default_factory=dict)

    @property
    def agreement_pct(self) -> float:
        return 100.0 * self.agree / self.frames if self.frames else 100.0

    def to_dict(self) -> dict:
        return {
            "a": self.a,
            "b": self.b,
            "frames": self.frames,
            "only_a": self.only_a,
            "only_b": self.only_b,
            "agree": self.agree,
            "agreement_pct": round(self.agreement_pct, 3),
            "identical": self.identical,
            "first_divergence": self.first_divergence,
            "events": [{"frame": e.frame, "a": e.a, "b": e.b} for e in self.events],
            "config_changes": {k: list(v) for k, v in self.config_changes.items()},
        }

    def describe(self, max_events: int = 20) -> str:
        lines = [
            f"{self.a} vs {self.b}: {self.frames} frames in both"
            + (f" ({self.only_a} only in A, {self.only_b} only in B)" if self.only_a or self.only_b else ""),
            f"  same target in {self.agree} frames ({self.agreement_pct:.1f} %), identical decisions in {self.identical}",
        ]
        if self.config_changes:
            lines.append("  config: " + ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in self.config_changes.items()))
        if self.first_divergence is None:
            lines.append("  no divergence: both follow the same person in every frame")
        else:
            first = self.first_divergence
            lines.append(f"  first divergence at frame {first['frame']}:")
            lines.append(f"    A: {_brief(first['a'])}")
            lines.append(f"    B: {_brief(first['b'])}")
        if self.events:
            lines.append(f"  identity events that differ ({len(self.events)}):")
            for event in self.events[:max_events]:
                lines.append(f"    frame {event.frame}: A {_event_text(event.a)} | B {_event_text(event.b)}")
            if len(self.events) > max_events:
                lines.append(f"    ... {len(self.events) - max_events} more (--json lists all)")
        return "\n".join(lines)


def _brief(record: dict) -> str:
    if record["target_id"] is None:
        return f"no target (source none, lambda_d {_number(record['threshold'])})"
    return (
        f"target {record['target_id']} by {record['source']}, d {_number(record['distance'])}, "
        f"lambda_d {_number(record['threshold'])}, box {record['box']}"
    )


def _number(value) -> str:
    return "-" if value is None else f"{value:.3f}"


def _event_text(side: dict) -> str:
    if not side["event"] or side["event"] not in IDENTITY_EVENTS:
        return f"no identity event (target {side['target_id']})"
    return (
        f"{side['event']} -> {side['target_id']} (d {_number(side['distance'])}, lambda_d {_number(side['threshold'])})"
    )


def _side(decision: Decision, event: str) -> dict:
    return {
        "event": event,
        "target_id": decision.target_id,
        "distance": decision.distance,
        "threshold": decision.threshold,
    }


def diff_sessions(a: Session, b: Session) -> SessionDiff:
    decisions_a = {decision.frame: (decision, event) for decision, event in a.decisions()}
    decisions_b = {decision.frame: (decision, event) for decision, event in b.decisions()}
    common = sorted(set(decisions_a) & set(decisions_b))
    agree = identical = 0
    first = None
    events = []
    for frame in common:
        (da, ea), (db, eb) = decisions_a[frame], decisions_b[frame]
        if same_target(da.box, db.box):
            agree += 1
        elif first is None:
            first = {"frame": frame, "a": da.to_json_dict(), "b": db.to_json_dict()}
        identical += da.to_json_dict() == db.to_json_dict()
        identity_a, identity_b = ea in IDENTITY_EVENTS, eb in IDENTITY_EVENTS
        if (identity_a or identity_b) and (ea, da.target_id) != (eb, db.target_id):
            events.append(EventDifference(frame, _side(da, ea), _side(db, eb)))
    return SessionDiff(
        a=a.path.name,
        b=b.path.name,
        frames=len(common),
        only_a=len(decisions_a) - len(common),
        only_b=len(decisions_b) - len(common),
        agree=agree,
        identical=identical,
        first_divergence=first,
        events=tuple(events),
        config_changes=config_changes(a.config, b.config),
    )


# What says that two sessions are of one recording (their `carpe.session` metadata): the source as named, the
# image size and the source's frame count. A variant's replay copies all three from its input.
def _recording_facts(session: Session) -> dict[str, str]:
    info = session.session
    width, height = info.get("width", ""), info.get("height", "")
    return {
        "source": str(info.get("source", "")),
        "images": f"{width}x{height}" if width and height else "",
        "frames": str(info.get("num_frames", "")),
    }


def recording_mismatch(a: Session, b: Session) -> str | None:
    """How two sessions' sources differ (then their frames are not the same frames), or None. A value one side
    does not know (a camera's frame count) is not compared."""
    left, right = _recording_facts(a), _recording_facts(b)
    differences = [
        f"{key} {left[key]} vs {right[key]}" for key in left if left[key] and right[key] and left[key] != right[key]
    ]
    return ", ".join(differences) or None
