"""Decisions out, as ROS 2 messages a controller already understands (no carpe message package), every frame, stamped
with the camera's stamp, under a namespace (default /carpe):

- `<ns>/tracks` (vision_msgs/Detection2DArray): every track of the frame, `id` = the MOT ID, one hypothesis whose
  class_id is "target" for the followed person and "person" for the others, score = the tracker's.
- `<ns>/target_pose` (geometry_msgs/PoseStamped): where the target stands, only in frames where it is reported and
  has a position (see `target_point`). A frame without a target publishes no pose: a controller never mistakes an
  absence for a position, and one that keeps the last pose can tell its age from the stamp.
- `<ns>/target_present` (std_msgs/Bool): every frame, after the two above: True when the frame reports the target
  (with or without a position), False when it does not. "No target" is this False, never a pose.

Published from the frame loop (a sample is written in well under a millisecond), so a pose leaves as soon as its
frame is decided; this is a recorder in carpe.runner's sense (`record(result)`, `close(ended)`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from carpe.config import CameraConfig
from carpe.pipeline import FrameResult
from carpe.types import TargetPose
from ros2node import wire
from ros2node.messages import (
    Bool,
    BoundingBox2D,
    Detection2D,
    Detection2DArray,
    Header,
    ObjectHypothesis,
    ObjectHypothesisWithPose,
    Point,
    Point2D,
    Pose,
    Pose2D,
    PoseStamped,
    PoseWithCovariance,
    Quaternion,
    time_of,
)

DEFAULT_NAMESPACE = "/carpe"
TARGET_CLASS = "target"
OTHER_CLASS = "person"


def is_optical(frame_id: str) -> bool:
    """REP 103: a frame whose name ends in `_optical_frame` (or `_optical`) has z forward, x right, y down; any other
    has x forward, y left, z up."""
    return frame_id.endswith(("_optical_frame", "_optical"))


def target_point(pose: TargetPose, camera: CameraConfig, optical: bool) -> tuple[float, float, float] | None:
    """Where the target's feet are, in metres, in the camera's frame (None without a distance).

    carpe's pose is a bearing (right of the optical axis) and a forward distance along the floor (carpe.geometry). In
    a level frame at the camera (x forward, y left, z up) the feet are at (d, -d tan(bearing), -height). In the
    optical frame, tilted down by `pitch`: x = d tan(bearing), y = h cos(pitch) - d sin(pitch),
    z = d cos(pitch) + h sin(pitch)."""
    if pose.distance_m is None:
        return None
    d, h, pitch = float(pose.distance_m), float(camera.height_m), float(camera.pitch_rad)
    lateral = d * math.tan(pose.bearing_rad)  # to the right
    if not optical:
        return (d, -lateral, -h)
    return (lateral, h * math.cos(pitch) - d * math.sin(pitch), d * math.cos(pitch) + h * math.sin(pitch))


def facing(point: tuple[float, float, float], optical: bool) -> Quaternion:
    """The orientation that looks from the camera towards the target, about the frame's vertical axis (z up in a
    level frame, y down in an optical one)."""
    x, y, z = point
    if not optical:
        yaw = math.atan2(y, x)
        return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))
    yaw = math.atan2(x, z)  # about +y (down): turning right from +z towards +x
    return Quaternion(x=0.0, y=math.sin(yaw / 2), z=0.0, w=math.cos(yaw / 2))


def tracks_message(result: FrameResult, header: Header) -> Detection2DArray:
    target = result.decision.target_id
    detections = []
    for track_id, box, score in zip(result.tracks.ids, result.tracks.boxes, result.tracks.scores, strict=True):
        x1, y1, x2, y2 = (float(v) for v in box)
        hypothesis = ObjectHypothesisWithPose(
            hypothesis=ObjectHypothesis(
                class_id=TARGET_CLASS if int(track_id) == target else OTHER_CLASS, score=float(score)
            ),
            pose=PoseWithCovariance(pose=_identity_pose(), covariance=[0.0] * 36),
        )
        bbox = BoundingBox2D(
            center=Pose2D(position=Point2D(x=(x1 + x2) / 2, y=(y1 + y2) / 2), theta=0.0),
            size_x=x2 - x1,
            size_y=y2 - y1,
        )
        detections.append(Detection2D(header=header, results=[hypothesis], bbox=bbox, id=str(int(track_id))))
    return Detection2DArray(header=header, detections=detections)


def _identity_pose() -> Pose:
    return Pose(position=Point(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))


def pose_message(result: FrameResult, header: Header, camera: CameraConfig) -> PoseStamped | None:
    pose = result.decision.pose
    if pose is None:
        return None
    optical = is_optical(header.frame_id)
    point = target_point(pose, camera, optical)
    if point is None:
        return None
    position = Point(x=point[0], y=point[1], z=point[2])
    return PoseStamped(header=header, pose=Pose(position=position, orientation=facing(point, optical)))


@dataclass
class PublishedCounts:
    """What the publisher sent, for the run's summary."""

    namespace: str
    frames: int = 0
    poses: int = 0
    subscribers_seen: int = 0  # readers matched on <ns>/target_pose when the run ended

    def describe(self) -> str:
        return (
            f"ROS 2: published {self.frames} frames under {self.namespace} ({self.poses} with a target pose), "
            f"{self.subscribers_seen} reader(s) of {self.namespace}/target_pose at the end"
        )


class DecisionPublisher:
    """Publishes each frame's decision (see the module docstring) on a DDS participant."""

    def __init__(self, participant: Any, namespace: str, camera: CameraConfig, frame_id: str) -> None:
        from cyclonedds.pub import DataWriter
        from cyclonedds.topic import Topic

        self.camera = camera
        self.frame_id = frame_id
        self.counts = PublishedCounts(wire.namespaced(namespace, "target_pose").rpartition("/")[0] or "/")

        def writer(name: str, message_class: type) -> Any:
            topic = Topic(participant, wire.dds_topic(wire.namespaced(namespace, name)), message_class)
            return DataWriter(participant, topic, qos=wire.reliable_qos())

        self._tracks = writer("tracks", Detection2DArray)
        self._pose = writer("target_pose", PoseStamped)
        self._present = writer("target_present", Bool)

    def record(self, result: FrameResult) -> None:
        header = Header(stamp=time_of(result.frame.stamp_ns), frame_id=self.frame_id)
        self._tracks.write(tracks_message(result, header))
        pose = pose_message(result, header, self.camera)
        if pose is not None:
            self._pose.write(pose)
            self.counts.poses += 1
        self._present.write(Bool(data=result.decision.target_id is not None))
        self.counts.frames += 1

    def close(self, ended: str = "end of source") -> PublishedCounts:
        self.counts.subscribers_seen = len(self._pose.get_matched_subscriptions())
        return self.counts

    def __enter__(self) -> DecisionPublisher:
        return self

    def __exit__(self, kind, error, traceback) -> None:
        return None
