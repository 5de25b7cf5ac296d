"""The source kinds this layer registers with `carpe.sources` (entry-point group `carpe.sources`).

Each claim is a cheap look at the spec; the module that reads the kind is imported only when one is opened.
"""

from __future__ import annotations

from pathlib import Path

from carpe.sources import SourceKind


def _is_ros_bag(spec: str) -> bool:
    """A ROS 2 bag folder (holding metadata.yaml), a ROS 2 storage file (.mcap, .db3) or a ROS 1 .bag (a session
    recorded by carpe is a .mcap too: a replay's input, not a source, which the bag reader says)."""
    if spec.lower().endswith((".mcap", ".db3", ".bag")):
        return True
    return Path(spec, "metadata.yaml").is_file()


def _open_ros_bag(spec: str, fps: float | None, topic: str | None = None):
    from recorder.ros2 import RosBagSource

    return RosBagSource(spec, topic=topic, fps=fps)


def _is_lerobot_dataset(spec: str) -> bool:
    """A folder holding meta/info.json."""
    return Path(spec, "meta", "info.json").is_file()


def _open_lerobot_dataset(spec: str, fps: float | None, camera_key: str | None = None, episode: int | None = None):
    from recorder.lerobot import LeRobotSource

    return LeRobotSource(spec, camera_key=camera_key, episode=episode, fps=fps)


ROS2_BAG = SourceKind("ROS bag", _is_ros_bag, _open_ros_bag, options=("topic",))  # ROS 1 and ROS 2
LEROBOT_DATASET = SourceKind(
    "LeRobot dataset",
    _is_lerobot_dataset,
    _open_lerobot_dataset,
    options=("camera_key", "episode"),
)
