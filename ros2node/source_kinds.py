"""The source kind this layer registers with `carpe.sources`: `ros2:/camera/image_raw`, a live ROS 2 image topic.
The claim is a look at the spec's prefix; DDS is loaded only when one is opened."""

from __future__ import annotations

from carpe.sources import SourceKind

PREFIX = "ros2:"


def _is_topic(spec: str) -> bool:
    return spec.startswith(PREFIX)


def _open_topic(
    spec: str,
    fps: float | None,
    ros2_reliable: bool = False,
    ros2_every_frame: bool = False,
    ros2_wait: float | None = None,
    ros2_link=None,
):
    from ros2node.camera import Ros2CameraSource

    source = Ros2CameraSource(
        spec[len(PREFIX) :],
        fps=fps,
        reliable=ros2_reliable,
        every_frame=ros2_every_frame,
        wait_s=10.0 if ros2_wait is None else ros2_wait,
        participant=None if ros2_link is None else ros2_link.participant,
    )
    if ros2_link is not None:
        ros2_link.camera_frame_id = source.frame_id
    return source


ROS2_TOPIC = SourceKind(
    "ROS 2 topic", _is_topic, _open_topic, options=("ros2_reliable", "ros2_every_frame", "ros2_wait", "ros2_link")
)
