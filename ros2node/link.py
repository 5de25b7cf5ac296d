"""One run's connection to ROS 2: a DDS participant shared by the camera reader, the decision publisher and the
target selection (one participant per process, as a ROS 2 node has), the namespace, and the frame id the outputs
carry (the option's, else the camera's, learnt when the source opens)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ros2node import wire

FALLBACK_FRAME_ID = "camera"  # the outputs' frame id when the source is not a ROS 2 topic and none is given


@dataclass
class Ros2Link:
    namespace: str = "/carpe"
    frame_id: str | None = None  # --ros2-frame-id
    camera_frame_id: str = ""  # the camera's header.frame_id (a ros2: source sets it)
    _participant: Any = field(default=None, repr=False)

    def __post_init__(self) -> None:
        try:
            wire.namespaced(self.namespace, "target_pose")
        except ValueError as error:
            from carpe.errors import UsageError

            raise UsageError(f"--ros2-ns {self.namespace!r}: {error}") from None

    @property
    def participant(self) -> Any:
        if self._participant is None:
            from cyclonedds.domain import DomainParticipant

            self._participant = DomainParticipant(wire.domain_id())
        return self._participant

    def output_frame_id(self) -> str:
        return self.frame_id or self.camera_frame_id or FALLBACK_FRAME_ID

    def publisher_factory(self):
        """A carpe.runner recorder factory: the decision publisher, built when the run starts."""

        def build(pipeline, info, config):
            from ros2node.outputs import DecisionPublisher

            return DecisionPublisher(self.participant, self.namespace, config.camera, self.output_frame_id())

        return build

    def selection_factory(self):
        """A carpe.runner switches factory: the live target selection topics."""

        def build(pipeline):
            from ros2node.selection import TargetSelection

            return TargetSelection(self.participant, self.namespace, pipeline)

        return build
