"""ROS 2 naming and QoS on DDS: what a ROS 2 node's topics, types and domain look like to a plain DDS participant.

- Topics: ROS `/ns/name` is DDS `rt/ns/name` (`dds_topic`, `ros_topic`); names follow ROS 2's rules for fully
  qualified topic names, else `TopicNameError`.
- Types: ROS `pkg/msg/Name` is DDS `pkg::msg::dds_::Name_` (`dds_type`, `ros_type`).
- Domain: `ROS_DOMAIN_ID` (default 0) is the DDS domain id (`domain_id`).
- QoS: rclcpp's default profile (`reliable_qos`) and its sensor data profile (`sensor_qos`).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping

from cyclonedds.qos import Policy, Qos
from cyclonedds.util import duration

ROS_TOPIC_PREFIX = "rt"  # rmw's prefix for topics; services use "rq" / "rr", which are no topics to carpe
MAX_DOMAIN_ID = 232  # the largest id whose RTPS ports (7400 + 250 * id + ...) stay below 65536

_TOKEN = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_BAD_CHARACTER = re.compile(r"[^A-Za-z0-9_/]")
_IDENTIFIER = r"[A-Za-z][A-Za-z0-9_]*"
_ROS_TYPE = re.compile(rf"({_IDENTIFIER})/({_IDENTIFIER})/({_IDENTIFIER})")
_DDS_TYPE = re.compile(rf"({_IDENTIFIER})::({_IDENTIFIER})::dds_::({_IDENTIFIER})_")


class TopicNameError(ValueError):
    """A topic name that ROS 2 would refuse."""


class TypeNameError(ValueError):
    """A message type name that is not `package/msg/Name`."""


class DomainError(ValueError):
    """A ROS_DOMAIN_ID that is no DDS domain id."""


def _problem(name: str) -> str | None:
    """What makes `name` (absolute or not) an invalid ROS 2 topic name, None when it is valid."""
    if not name:
        return "is empty"
    if any(character in name for character in "~{}"):
        return "uses a substitution (~ or {}), which needs a ROS node to resolve"
    if bad := _BAD_CHARACTER.search(name):
        return f"contains {bad.group()!r} (only letters, digits, _ and /)"
    if "//" in name:
        return "contains '//'"
    if name.endswith("/"):
        return "ends with '/'"
    for token in name.lstrip("/").split("/"):
        if not _TOKEN.fullmatch(token):
            return f"has a part that starts with a digit ({token!r})"
    return None


def _absolute(name: str) -> str:
    """`name` made absolute ("a/b" -> "/a/b"), or TopicNameError saying what is wrong with it."""
    if problem := _problem(name):
        raise TopicNameError(f"topic name {name!r} {problem}")
    return name if name.startswith("/") else "/" + name


def dds_topic(ros_topic: str) -> str:
    """The DDS topic of a ROS 2 topic: "/camera/image_raw" -> "rt/camera/image_raw" (a relative name is absolute)."""
    return ROS_TOPIC_PREFIX + _absolute(ros_topic)


def ros_topic(dds_name: str) -> str | None:
    """The ROS 2 topic of a DDS topic ("rt/a/b" -> "/a/b"), None when it is no ROS topic."""
    prefix = ROS_TOPIC_PREFIX + "/"
    if not dds_name.startswith(prefix):
        return None
    name = dds_name[len(prefix) - 1 :]
    return None if _problem(name) else name


def namespaced(namespace: str, name: str) -> str:
    """`name` in `namespace`: ("/carpe", "target_pose") -> "/carpe/target_pose"; ("/", "x") -> "/x".

    An absolute name ("/x") stays as it is, whatever the namespace: ROS 2 resolves names so."""
    if name.startswith("/"):
        return _absolute(name)
    if problem := _problem(name):
        raise TopicNameError(f"topic name {name!r} {problem}")
    namespace = namespace.strip("/")
    return _absolute(f"/{namespace}/{name}" if namespace else f"/{name}")


def dds_type(ros_type: str) -> str:
    """The DDS type name of a ROS 2 message type: "sensor_msgs/msg/Image" -> "sensor_msgs::msg::dds_::Image_"."""
    match = _ROS_TYPE.fullmatch(ros_type)
    if match is None:
        raise TypeNameError(f"message type {ros_type!r} is not package/msg/Name")
    package, kind, name = match.groups()
    return f"{package}::{kind}::dds_::{name}_"


def ros_type(dds_name: str) -> str | None:
    """The ROS 2 message type of a DDS type name ("pkg::msg::dds_::Name_" -> "pkg/msg/Name"), None for other names."""
    match = _DDS_TYPE.fullmatch(dds_name)
    return "/".join(match.groups()) if match else None


def domain_id(environ: Mapping[str, str] | None = None) -> int:
    """The DDS domain id from ROS_DOMAIN_ID (unset or blank: 0), as ROS 2 reads it; DomainError for any other value."""
    value = (os.environ if environ is None else environ).get("ROS_DOMAIN_ID", "").strip()
    if not value:
        return 0
    if not value.isascii() or not value.isdigit() or int(value) > MAX_DOMAIN_ID:
        raise DomainError(f"ROS_DOMAIN_ID={value!r} is not an integer from 0 to {MAX_DOMAIN_ID}")
    return int(value)


def sensor_qos() -> Qos:
    """rclcpp's SensorDataQoS: best effort, keep last 5, volatile (a late frame is worth less than the next one)."""
    return Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(5), Policy.Durability.Volatile)


def reliable_qos(depth: int = 10) -> Qos:
    """rclcpp's default QoS: reliable, keep last `depth`, volatile; the blocking time is DDS's default, as in rmw."""
    if depth < 1:
        raise ValueError(f"a keep-last depth must be at least 1, not {depth}")
    return Qos(
        Policy.Reliability.Reliable(max_blocking_time=duration(milliseconds=100)),
        Policy.History.KeepLast(depth),
        Policy.Durability.Volatile,
    )


def keep_all_reliable_qos() -> Qos:
    """Reliable, keep all: a reader that must see every sample in order (`--ros2-every-frame`). A writer that
    outruns it is held back by DDS flow control instead of having its samples replaced."""
    return Qos(
        Policy.Reliability.Reliable(max_blocking_time=duration(seconds=1)),
        Policy.History.KeepAll,
        Policy.Durability.Volatile,
    )
