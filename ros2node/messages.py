"""The ROS 2 messages carpe reads and writes, as cyclonedds IDL classes with the DDS names ROS 2 gives them.

- Each class has the fields of its .msg definition, in order, with ROS 2's defaults; `ROS_TYPES` / `ros_type_of` give
  its ROS type name. All are `@final` structs, which ROS 2 puts on the wire as XCDR1 (header 00 01 00 00 when
  little endian).
- `Image` and `CompressedImage` (de)serialise through rosbags instead of cyclonedds (see `_via_rosbags`).
- `typestore()`: rosbags' ROS 2 Humble types plus vision_msgs 4.x, which rosbags lacks; `to_rosbags(msg)` is a
  message as rosbags' object, so `cdr_bytes(msg)` can be checked against `typestore().serialize_cdr`.
"""

# No `from __future__ import annotations` here: cyclonedds resolves a string annotation by name in this module
# ("types.int32" would be looked up as the standard library's `types`), so the IDL fields need real annotations.

from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from functools import cache
from typing import Any, TypeVar, get_args, get_origin, get_type_hints

import cyclonedds.idl.annotations as annotate
import cyclonedds.idl.types as types
import numpy as np
from cyclonedds.idl import Buffer, Endianness, IdlStruct
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.base import Nodetype
from rosbags.typesys.store import Typestore

from ros2node.wire import ros_type

_Struct = TypeVar("_Struct", bound=IdlStruct)

_XCDR1_LITTLE_ENDIAN = b"\x00\x01"  # the first two bytes of the encapsulation header: plain CDR, little endian
_ENCAPSULATIONS = {  # the others a DDS peer may send (XTypes 1.3, 7.6.3.1.2), for the error message
    b"\x00\x00": "XCDR1 big endian",
    b"\x00\x02": "XCDR1 parameter list big endian",
    b"\x00\x03": "XCDR1 parameter list little endian",
    b"\x00\x06": "XCDR2 big endian",
    b"\x00\x07": "XCDR2 little endian",
    b"\x00\x08": "XCDR2 delimited big endian",
    b"\x00\x09": "XCDR2 delimited little endian",
    b"\x00\x0a": "XCDR2 parameter list big endian",
    b"\x00\x0b": "XCDR2 parameter list little endian",
}


def _rosbags_serialize(
    self: IdlStruct,
    buffer: Buffer | None = None,
    endianness: Endianness | None = None,
    use_version_2: bool | None = None,
) -> bytes:
    """IdlStruct.serialize through rosbags; bytes, since DataWriter.write pads them with bytes.ljust."""
    if buffer is not None:
        raise ValueError(f"{type(self).__name__} serialises into its own buffer, not into a cyclonedds Buffer")
    if endianness is Endianness.Big or use_version_2:
        raise ValueError(f"{type(self).__name__} is only written as XCDR1 little endian, as ROS 2 writes it")
    return bytes(typestore().serialize_cdr(to_rosbags(self), ros_type_of(type(self)), little_endian=True))


def _rosbags_deserialize(
    cls: type[_Struct], data: bytes, has_header: bool = True, use_version_2: bool | None = None
) -> _Struct:
    """IdlStruct.deserialize through rosbags: an instance of `cls` (DataReader sets its sample_info)."""
    view = memoryview(data)  # rosbags slices off the header: on a memoryview that copies no pixels
    if not has_header:
        if use_version_2:
            raise ValueError(f"{cls.__name__} is only read as XCDR1 little endian, as ROS 2 writes it")
        view = memoryview(_XCDR1_LITTLE_ENDIAN + b"\x00\x00" + bytes(view))  # rosbags needs one: a copy
    elif bytes(view[:2]) != _XCDR1_LITTLE_ENDIAN:
        found = _ENCAPSULATIONS.get(bytes(view[:2]), f"encapsulation {bytes(view[:4]).hex(' ')}")
        raise ValueError(f"{cls.__name__} is only read as XCDR1 little endian (00 01), not {found}")
    message = _from_rosbags(cls, typestore().deserialize_cdr(view, ros_type_of(cls)))
    for name in _uint8_sequences(cls):  # numpy's view of a writable buffer (a bytearray) would be writable
        getattr(message, name).flags.writeable = False
    return message


def _via_rosbags(cls: type[_Struct]) -> type[_Struct]:
    """Makes `cls` (de)serialise through rosbags, for messages that are mostly one uint8 sequence (images).

    cyclonedds serialises a uint8 sequence element by element (138 ms for a 768x576 BGR image) and deserialises it
    into a Python list; rosbags copies the bytes at once (~1 ms) and reads them as a numpy array over the received
    buffer (no copy). The wire bytes are the same. A decorator, not a base class: cyclonedds reads a struct's base
    class as IDL inheritance. XCDR1 little endian only: what ROS 2 writes."""
    cls.serialize = _rosbags_serialize
    cls.deserialize = classmethod(_rosbags_deserialize)
    return cls


@dataclass
@annotate.final
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: types.int32 = 0
    nanosec: types.uint32 = 0


@dataclass
@annotate.final
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time = field(default_factory=Time)
    frame_id: str = ""


@dataclass
@annotate.final
class String(IdlStruct, typename="std_msgs::msg::dds_::String_"):
    data: str = ""


@dataclass
@annotate.final
class Bool(IdlStruct, typename="std_msgs::msg::dds_::Bool_"):
    data: bool = False


@dataclass
@annotate.final
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: types.float64 = 0.0
    y: types.float64 = 0.0
    z: types.float64 = 0.0


@dataclass
@annotate.final
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: types.float64 = 0.0
    y: types.float64 = 0.0
    z: types.float64 = 0.0
    w: types.float64 = 1.0  # ROS 2's default: the identity rotation


@dataclass
@annotate.final
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point = field(default_factory=Point)
    orientation: Quaternion = field(default_factory=Quaternion)


@dataclass
@annotate.final
class PoseStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PoseStamped_"):
    header: Header = field(default_factory=Header)
    pose: Pose = field(default_factory=Pose)


@dataclass
@annotate.final
class PointStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PointStamped_"):
    header: Header = field(default_factory=Header)
    point: Point = field(default_factory=Point)


@dataclass
@annotate.final
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose = field(default_factory=Pose)
    covariance: types.array[types.float64, 36] = field(default_factory=lambda: [0.0] * 36)  # row-major 6x6


@_via_rosbags
@dataclass
@annotate.final
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header = field(default_factory=Header)
    height: types.uint32 = 0
    width: types.uint32 = 0
    encoding: str = ""
    is_bigendian: types.uint8 = 0
    step: types.uint32 = 0  # bytes a row, padding included
    data: types.sequence[types.uint8] = b""  # after deserialize: a read-only numpy uint8 array


@_via_rosbags
@dataclass
@annotate.final
class CompressedImage(IdlStruct, typename="sensor_msgs::msg::dds_::CompressedImage_"):
    header: Header = field(default_factory=Header)
    format: str = ""
    data: types.sequence[types.uint8] = b""  # after deserialize: a read-only numpy uint8 array


@dataclass
@annotate.final
class Point2D(IdlStruct, typename="vision_msgs::msg::dds_::Point2D_"):
    x: types.float64 = 0.0
    y: types.float64 = 0.0


@dataclass
@annotate.final
class Pose2D(IdlStruct, typename="vision_msgs::msg::dds_::Pose2D_"):
    position: Point2D = field(default_factory=Point2D)
    theta: types.float64 = 0.0


@dataclass
@annotate.final
class BoundingBox2D(IdlStruct, typename="vision_msgs::msg::dds_::BoundingBox2D_"):
    center: Pose2D = field(default_factory=Pose2D)
    size_x: types.float64 = 0.0
    size_y: types.float64 = 0.0


@dataclass
@annotate.final
class ObjectHypothesis(IdlStruct, typename="vision_msgs::msg::dds_::ObjectHypothesis_"):
    class_id: str = ""
    score: types.float64 = 0.0


@dataclass
@annotate.final
class ObjectHypothesisWithPose(IdlStruct, typename="vision_msgs::msg::dds_::ObjectHypothesisWithPose_"):
    hypothesis: ObjectHypothesis = field(default_factory=ObjectHypothesis)
    pose: PoseWithCovariance = field(default_factory=PoseWithCovariance)


@dataclass
@annotate.final
class Detection2D(IdlStruct, typename="vision_msgs::msg::dds_::Detection2D_"):
    header: Header = field(default_factory=Header)
    results: types.sequence[ObjectHypothesisWithPose] = field(default_factory=list)
    bbox: BoundingBox2D = field(default_factory=BoundingBox2D)
    id: str = ""


@dataclass
@annotate.final
class Detection2DArray(IdlStruct, typename="vision_msgs::msg::dds_::Detection2DArray_"):
    header: Header = field(default_factory=Header)
    detections: types.sequence[Detection2D] = field(default_factory=list)


MESSAGES: tuple[type[IdlStruct], ...] = (
    Time,
    Header,
    String,
    Bool,
    Point,
    Quaternion,
    Pose,
    PoseStamped,
    PointStamped,
    PoseWithCovariance,
    Image,
    CompressedImage,
    Point2D,
    Pose2D,
    BoundingBox2D,
    ObjectHypothesis,
    ObjectHypothesisWithPose,
    Detection2D,
    Detection2DArray,
)
# class -> ROS type name, from the DDS type name each class declares (one name to keep right, not two)
ROS_TYPES: dict[type, str] = {cls: ros_type(cls.__idl_typename__.replace(".", "::")) for cls in MESSAGES}


def ros_type_of(cls: type) -> str:
    """The ROS type name of a message class: Image -> "sensor_msgs/msg/Image"."""
    try:
        return ROS_TYPES[cls]
    except KeyError:
        raise TypeError(f"{cls.__name__} is not one of carpe's ROS 2 messages") from None


# vision_msgs 4.x's definitions (ros-perception/vision_msgs, branch ros2, as in ROS 2 Humble, Jazzy and Kilted): their
# field lines, comments left out. 4.0 made BoundingBox2D.center a vision_msgs/Pose2D of a vision_msgs/Point2D.
VISION_MSGS = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": (
        "vision_msgs/ObjectHypothesis hypothesis\ngeometry_msgs/PoseWithCovariance pose\n"
    ),
    "vision_msgs/msg/Detection2D": (
        "std_msgs/Header header\nObjectHypothesisWithPose[] results\nBoundingBox2D bbox\nstring id\n"
    ),
    "vision_msgs/msg/Detection2DArray": "std_msgs/Header header\nDetection2D[] detections\n",
}


@cache
def typestore() -> Typestore:
    """rosbags' ROS 2 Humble message types with vision_msgs 4.x added (one store, built once)."""
    store = get_typestore(Stores.ROS2_HUMBLE)  # a new store each call: registering here changes no one else's
    definitions: dict[str, Any] = {}
    for name, text in VISION_MSGS.items():
        definitions.update(get_types_from_msg(text, name))
    store.register(definitions)
    return store


def cdr_bytes(msg: IdlStruct) -> bytes:
    """The CDR bytes of `msg` as they go on the wire (encapsulation header first)."""
    return msg.serialize()


def to_rosbags(msg: IdlStruct) -> Any:
    """`msg` as rosbags' message object of the same ROS type, nested messages included."""
    name = ros_type_of(type(msg))
    store = typestore()
    _, field_definitions = store.fielddefs[name]
    values = {field_name: _rosbags_value(getattr(msg, field_name), desc) for field_name, desc in field_definitions}
    return store.types[name](**values)


def _rosbags_value(value: Any, desc: tuple[Nodetype, Any]) -> Any:
    """One field's value as rosbags wants it: nested messages as its objects, numeric arrays as flat numpy arrays."""
    kind, detail = desc
    if kind == Nodetype.NAME:
        return to_rosbags(value)
    if kind == Nodetype.BASE:
        return value
    (element_kind, element), _ = detail  # an array or sequence: (element desc, length)
    if element_kind == Nodetype.NAME:
        return [to_rosbags(item) for item in value]
    if element[0] == "string":
        return list(value)
    dtype = np.dtype({"byte": "uint8", "char": "uint8"}.get(element[0], element[0]))
    if isinstance(value, np.ndarray):
        if value.dtype != dtype:  # casting would change the values (float pixels to uint8), so say so
            raise ValueError(f"a {element[0]} field got a numpy array of {value.dtype}")
        return np.ascontiguousarray(value).reshape(-1)  # rosbags counts len(): an HxWx3 image must be flat
    if isinstance(value, bytes | bytearray | memoryview):
        return np.frombuffer(value, dtype=dtype)
    return np.asarray(value, dtype=dtype)


def _from_rosbags(cls: type[_Struct], message: Any) -> _Struct:
    """rosbags' `message` as an instance of `cls`; numeric arrays stay rosbags' numpy arrays."""
    hints = _hints(cls)
    values = {}
    for item in fields(cls):
        value, hint = getattr(message, item.name), hints[item.name]
        if _is_struct(hint):
            value = _from_rosbags(hint, value)
        elif get_origin(hint) is Sequence and _is_struct(element := get_args(hint)[0]):
            value = [_from_rosbags(element, entry) for entry in value]
        values[item.name] = value
    return cls(**values)


@cache
def _hints(cls: type) -> dict[str, Any]:
    return get_type_hints(cls)  # without Annotated: a nested message is its class, a sequence Sequence[element]


def _is_struct(hint: Any) -> bool:
    return isinstance(hint, type) and issubclass(hint, IdlStruct)


@cache
def _uint8_sequences(cls: type) -> tuple[str, ...]:
    """The fields of `cls` that rosbags reads as numpy uint8 arrays."""
    _, field_definitions = typestore().fielddefs[ros_type_of(cls)]
    return tuple(
        name
        for name, (kind, detail) in field_definitions
        if kind in (Nodetype.SEQUENCE, Nodetype.ARRAY) and detail[0] == (Nodetype.BASE, ("uint8", 0))
    )


def time_of(stamp_ns: int) -> Time:
    """A stamp in nanoseconds as builtin_interfaces/Time."""
    seconds, nanoseconds = divmod(int(stamp_ns), 1_000_000_000)
    return Time(sec=seconds, nanosec=nanoseconds)


def nanoseconds_of(stamp: Time) -> int:
    """builtin_interfaces/Time in nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
