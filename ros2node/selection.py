"""The target chosen live: `<ns>/select_target` (std_msgs/String, a --target spec: `box:X,Y,W,H`, `point:X,Y`, an ID,
`face:NAME`, `auto`) and `<ns>/select_point` (geometry_msgs/PointStamped: x, y = an image pixel, e.g. a click; the
person under it). The follower switches at the next frame it decides, from scratch.

A box or point names a frame: the one its operator saw, which is a few frames old by the time the switch is made
(people move on). `box:...@FRAME` / `point:...@FRAME` name it by index, a PointStamped by its header.stamp (the
image's stamp); the pick is made on that frame's tracks (the follower holds the last 2 s of them) and followed by its
track to now. Without one, the frame the switch is made on. A spec that does not parse, or that this run cannot
follow (a face without --gallery), is logged and ignored: never the end of the run. When several arrive
between two frames, the last one is made. What was made is in `carpe.runner`'s summary and in the recording.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import Any

from carpe.pipeline import Pipeline
from carpe.targets import TargetError, TargetSpec, TargetSwitch, parse_target
from ros2node import wire
from ros2node.messages import PointStamped, String, nanoseconds_of


def _stderr(line: str) -> None:
    print(f"carpe: {line}", file=sys.stderr, flush=True)


class TargetSelection:
    """`poll(frame)` -> the switch to make before that frame, from what arrived on the two topics since."""

    def __init__(
        self, participant: Any, namespace: str, pipeline: Pipeline, log: Callable[[str], None] = _stderr
    ) -> None:
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        self.pipeline = pipeline
        self.log = log
        self.text_topic = wire.namespaced(namespace, "select_target")
        self.point_topic = wire.namespaced(namespace, "select_point")

        def reader(name: str, message_class: type) -> Any:
            topic = Topic(participant, wire.dds_topic(name), message_class)
            return DataReader(participant, topic, qos=wire.reliable_qos())

        self._text = reader(self.text_topic, String)
        self._point = reader(self.point_topic, PointStamped)
        self._failure_told = ""
        self.ignored = 0  # specs refused (logged)

    def poll(self, frame: int) -> TargetSwitch | None:
        self._tell_pick_failure()
        asked = [(self.text_topic, self._parse_text(m.data)) for m in self._valid(self._text.take(N=64))]
        asked += [(self.point_topic, self._parse_point(m)) for m in self._valid(self._point.take(N=64))]
        wanted = [(topic, spec) for topic, spec in asked if spec is not None]
        if not wanted:
            return None
        for topic, (spec, _) in wanted[:-1]:
            self.log(f"{topic}: {spec} not made: a later selection arrived before frame {frame}")
        topic, (spec, seen_on) = wanted[-1]
        target = spec.at_frame(frame if seen_on is None else seen_on)
        self.log(f"{topic}: following {target} from frame {frame}")
        return TargetSwitch(frame, target, f"ros2:{topic}")

    @staticmethod
    def _valid(samples: list) -> list:
        return [s for s in samples if getattr(getattr(s, "sample_info", None), "valid_data", True)]

    def _parse_text(self, text: str) -> tuple[TargetSpec, int | None] | None:
        """(spec, the frame it was seen on, None: the one it is made on), or None when it is refused (logged)."""
        try:
            spec = parse_target(str(text))
            self.pipeline.check_target(spec)
        except TargetError as error:
            self.ignored += 1
            self.log(f"{self.text_topic}: {str(text)!r} ignored: {error}")
            return None
        return spec, (spec.frame if spec.placed and "@" in str(text) else None)

    def _parse_point(self, message: PointStamped) -> tuple[TargetSpec, int | None] | None:
        try:
            spec = parse_target(f"point:{float(message.point.x)!r},{float(message.point.y)!r}")
        except TargetError as error:
            self.ignored += 1
            self.log(f"{self.point_topic}: ignored: {error}")
            return None
        stamp = message.header.stamp
        return spec, self.pipeline.follower.frame_of_stamp(nanoseconds_of(stamp))

    def _tell_pick_failure(self) -> None:
        """A switched-to target that could not be picked is said once (the run goes on with no target)."""
        failure = self.pipeline.follower.pick_failure
        if failure and failure != self._failure_told:
            self.log(f"no target until the next selection: {failure}")
        self._failure_told = failure

    def __enter__(self) -> TargetSelection:
        return self

    def __exit__(self, kind, error, traceback) -> None:
        return None
