"""carpe's ROS 2 wire: topic, type and domain names as ROS 2 has them; every message class serialises to the bytes
rosbags writes for the same values (built independently with rosbags' own classes) and reads them back; a few bytes
by hand; images and detections through a real DDS participant in this process."""

from __future__ import annotations

import os
import re
import time
from dataclasses import fields, is_dataclass
from typing import Any

import cv2
import numpy as np
import pytest
from cyclonedds.domain import DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.qos import Policy
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from ros2node import messages
from ros2node.messages import cdr_bytes, ros_type_of, to_rosbags, typestore
from ros2node.wire import (
    DomainError,
    TopicNameError,
    TypeNameError,
    dds_topic,
    dds_type,
    domain_id,
    namespaced,
    reliable_qos,
    ros_topic,
    ros_type,
    sensor_qos,
)

# carpe's class name -> ROS type, written out here rather than taken from the module under test
ROS_TYPE_NAMES = {
    "Time": "builtin_interfaces/msg/Time",
    "Header": "std_msgs/msg/Header",
    "String": "std_msgs/msg/String",
    "Bool": "std_msgs/msg/Bool",
    "Point": "geometry_msgs/msg/Point",
    "Quaternion": "geometry_msgs/msg/Quaternion",
    "Pose": "geometry_msgs/msg/Pose",
    "PoseStamped": "geometry_msgs/msg/PoseStamped",
    "PointStamped": "geometry_msgs/msg/PointStamped",
    "PoseWithCovariance": "geometry_msgs/msg/PoseWithCovariance",
    "Image": "sensor_msgs/msg/Image",
    "CompressedImage": "sensor_msgs/msg/CompressedImage",
    "Point2D": "vision_msgs/msg/Point2D",
    "Pose2D": "vision_msgs/msg/Pose2D",
    "BoundingBox2D": "vision_msgs/msg/BoundingBox2D",
    "ObjectHypothesis": "vision_msgs/msg/ObjectHypothesis",
    "ObjectHypothesisWithPose": "vision_msgs/msg/ObjectHypothesisWithPose",
    "Detection2D": "vision_msgs/msg/Detection2D",
    "Detection2DArray": "vision_msgs/msg/Detection2DArray",
}


# ---------------------------------------------------------------------------------------------------------- wire


@pytest.mark.parametrize(
    ("ros", "dds"),
    [
        ("/camera/image_raw", "rt/camera/image_raw"),
        ("camera/image", "rt/camera/image"),  # relative is taken as absolute
        ("/x", "rt/x"),
        ("/_private/t2", "rt/_private/t2"),
    ],
)
def test_dds_topic(ros, dds):
    assert dds_topic(ros) == dds


@pytest.mark.parametrize(
    ("name", "says"),
    [
        ("", "is empty"),
        ("/", "ends with '/'"),
        ("/camera/", "ends with '/'"),
        ("/camera//image", "contains '//'"),
        ("/camera/2d", "starts with a digit ('2d')"),
        ("9lives", "starts with a digit ('9lives')"),
        ("~/image", "substitution"),
        ("/{node}/image", "substitution"),
        ("/camera image", "contains ' '"),
        ("/camera-image", "contains '-'"),
        ("/café", "contains 'é'"),
    ],
)
def test_bad_topic_names(name, says):
    with pytest.raises(TopicNameError, match=f"^topic name {re.escape(repr(name))} .*{re.escape(says)}") as error:
        dds_topic(name)
    assert "\n" not in str(error.value) and isinstance(error.value, ValueError)


def test_ros_topic():
    assert ros_topic("rt/a/b") == "/a/b"
    assert ros_topic("rt/camera/image_raw") == "/camera/image_raw"
    assert ros_topic(dds_topic("/carpe/target_pose")) == "/carpe/target_pose"
    assert ros_topic("DCPSParticipant") is None  # a DDS topic, no ROS one
    assert ros_topic("rq/add_two_intsRequest") is None  # a service's request topic
    assert ros_topic("rt") is None
    assert ros_topic("rt/") is None
    assert ros_topic("rt/a//b") is None


def test_types():
    assert dds_type("sensor_msgs/msg/Image") == "sensor_msgs::msg::dds_::Image_"
    assert dds_type("vision_msgs/msg/Detection2DArray") == "vision_msgs::msg::dds_::Detection2DArray_"
    assert ros_type("sensor_msgs::msg::dds_::Image_") == "sensor_msgs/msg/Image"
    assert ros_type("builtin_interfaces::msg::dds_::Time_") == "builtin_interfaces/msg/Time"
    for not_ros in ("Image", "sensor_msgs::msg::Image_", "sensor_msgs::msg::dds_::Image", "a::b::dds_::_", ""):
        assert ros_type(not_ros) is None, not_ros
    for bad in ("sensor_msgs/Image", "Image", "sensor_msgs/msg/", "/sensor_msgs/msg/Image", "a/msg/B/C", ""):
        with pytest.raises(TypeNameError, match="is not package/msg/Name"):
            dds_type(bad)


def test_namespaced():
    assert namespaced("/carpe", "target_pose") == "/carpe/target_pose"
    assert namespaced("carpe/", "x") == "/carpe/x"
    assert namespaced("/", "x") == "/x"
    assert namespaced("", "x") == "/x"
    assert namespaced("/robot/carpe", "detections/raw") == "/robot/carpe/detections/raw"
    assert namespaced("/carpe", "/tf") == "/tf"  # an absolute name ignores the namespace, as ROS 2 resolves it
    for namespace, name in [("/carpe", ""), ("/carpe", "x/"), ("/2nd", "x"), ("/a//b", "x"), ("/~", "x"), ("/", "1")]:
        with pytest.raises(TopicNameError):
            namespaced(namespace, name)


@pytest.mark.parametrize(("value", "expected"), [(None, 0), ("", 0), ("  ", 0), ("0", 0), ("42", 42), ("232", 232)])
def test_domain_id(value, expected):
    assert domain_id({} if value is None else {"ROS_DOMAIN_ID": value}) == expected


@pytest.mark.parametrize("value", ["233", "-1", "x", "1.5", "0x10", "１"])
def test_bad_domain_id(value):
    with pytest.raises(DomainError, match=f"ROS_DOMAIN_ID='{value}' is not an integer from 0 to 232"):
        domain_id({"ROS_DOMAIN_ID": value})


def test_domain_id_from_the_environment(monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", "17")
    assert domain_id() == 17
    monkeypatch.delenv("ROS_DOMAIN_ID")
    assert domain_id() == 0


def test_qos():
    sensor = sensor_qos()
    assert sensor[Policy.Reliability] == Policy.Reliability.BestEffort
    assert sensor[Policy.History] == Policy.History.KeepLast(5)
    assert sensor[Policy.Durability] == Policy.Durability.Volatile
    reliable = reliable_qos()
    assert isinstance(reliable[Policy.Reliability], Policy.Reliability.Reliable)
    assert reliable[Policy.History] == Policy.History.KeepLast(10)
    assert reliable[Policy.Durability] == Policy.Durability.Volatile
    assert reliable_qos(3)[Policy.History] == Policy.History.KeepLast(3)
    with pytest.raises(ValueError, match="at least 1"):
        reliable_qos(0)


# ------------------------------------------------------------------------------------------------------ messages


class CarpeBuilder:
    """carpe's classes, arrays given as callers give them (lists; numpy arrays of any shape)."""

    def __getattr__(self, name: str) -> Any:
        return getattr(messages, name)

    floats = staticmethod(list)
    pixels = staticmethod(lambda array: array)


class RosbagsBuilder:
    """rosbags' classes under carpe's names, arrays as rosbags wants them (flat numpy arrays)."""

    def __getattr__(self, name: str) -> Any:
        return typestore().types[ROS_TYPE_NAMES[name]]

    floats = staticmethod(lambda values: np.array(values, dtype=np.float64))
    pixels = staticmethod(lambda array: np.ascontiguousarray(array, dtype=np.uint8).reshape(-1))


def _image_pixels() -> np.ndarray:
    """A 3x2 bgr8 image with 3 bytes of padding a row (step 12), as rows of bytes."""
    rows = np.zeros((2, 12), np.uint8)
    rows[:, :9] = np.arange(18, dtype=np.uint8).reshape(2, 9) * 13 + 7
    rows[:, 9:] = 0xEE  # padding: not read as pixels, but carried
    return rows


def _jpeg() -> np.ndarray:
    """A real 8x6 JPEG from cv2 (cv2.imencode gives an Nx1 array)."""
    ok, encoded = cv2.imencode(".jpg", np.full((6, 8, 3), (20, 140, 230), np.uint8))
    assert ok
    return encoded


def samples(m: Any) -> dict[str, Any]:
    """One message of every class with the same values, built from carpe's (m = CarpeBuilder()) or rosbags' classes.

    Strings of odd lengths put the next field off its alignment, so padding is exercised."""
    stamp = m.Time(sec=1_700_000_123, nanosec=456_789_012)
    header = m.Header(stamp=stamp, frame_id="camera_optical")  # 14 + NUL bytes
    point = m.Point(x=1.5, y=-2.25, z=3.0e-3)
    pose = m.Pose(position=point, orientation=m.Quaternion(x=0.1, y=-0.2, z=0.3, w=0.927))
    with_covariance = m.PoseWithCovariance(pose=pose, covariance=m.floats([i * 0.5 - 3 for i in range(36)]))
    box = m.BoundingBox2D(
        center=m.Pose2D(position=m.Point2D(x=320.5, y=-17.25), theta=0.125), size_x=64.0, size_y=128.5
    )

    def result(index: int) -> Any:
        hypothesis = m.ObjectHypothesis(class_id="person"[: index + 1], score=1.0 / (index + 2))
        covariance = m.floats([float(index * 36 + i) for i in range(36)])
        return m.ObjectHypothesisWithPose(
            hypothesis=hypothesis, pose=m.PoseWithCovariance(pose=pose, covariance=covariance)
        )

    def detection(index: int) -> Any:  # 0, 1, 2 results; frame ids and ids of 1, 2, 3 characters
        frame = m.Header(stamp=m.Time(sec=index, nanosec=index * 1000 + 1), frame_id="c" * (index + 1))
        return m.Detection2D(header=frame, results=[result(i) for i in range(index)], bbox=box, id="t" * (index + 1))

    detections = [detection(i) for i in range(3)]
    return {
        "Time": stamp,
        "Header": header,
        "String": m.String(data="carpe: follow me"),
        "Bool": m.Bool(data=True),
        "Point": point,
        "Quaternion": m.Quaternion(x=0.0, y=0.0, z=-0.7071, w=0.7071),
        "Pose": pose,
        "PoseStamped": m.PoseStamped(header=header, pose=pose),
        "PointStamped": m.PointStamped(header=m.Header(stamp=stamp, frame_id="odd"), point=point),
        "PoseWithCovariance": with_covariance,
        "Image": m.Image(
            header=header,
            height=2,
            width=3,
            encoding="bgr8",
            is_bigendian=0,
            step=12,
            data=m.pixels(_image_pixels()),
        ),
        "CompressedImage": m.CompressedImage(header=header, format="jpeg", data=m.pixels(_jpeg())),
        "Point2D": m.Point2D(x=-1.0e9, y=2.5),
        "Pose2D": m.Pose2D(position=m.Point2D(x=3.0, y=4.0), theta=-3.14159),
        "BoundingBox2D": box,
        "ObjectHypothesis": m.ObjectHypothesis(class_id="person", score=0.875),
        "ObjectHypothesisWithPose": result(2),
        "Detection2D": detections[2],
        "Detection2DArray": m.Detection2DArray(header=header, detections=detections),
    }


def _plain(value: Any) -> Any:
    """A message as nested dicts and lists, numeric arrays as lists, to compare carpe's with rosbags' (whose
    dataclasses also have a __msgtype__ field)."""
    if is_dataclass(value):
        return {item.name: _plain(getattr(value, item.name)) for item in fields(value) if item.name != "__msgtype__"}
    if isinstance(value, np.ndarray):
        return value.reshape(-1).tolist()
    if isinstance(value, list | tuple):
        return [_plain(item) for item in value]
    return value


CARPE = samples(CarpeBuilder())


@pytest.fixture(scope="module")
def rosbags_samples() -> dict[str, Any]:
    return samples(RosbagsBuilder())


def test_every_class_is_sampled():
    assert set(CARPE) == set(ROS_TYPE_NAMES) == {cls.__name__ for cls in messages.MESSAGES}
    for name, ros in ROS_TYPE_NAMES.items():
        cls = getattr(messages, name)
        assert ros_type_of(cls) == messages.ROS_TYPES[cls] == ros
        assert cls.__idl_typename__ == dds_type(ros)
    with pytest.raises(TypeError, match="int is not one of carpe's ROS 2 messages"):
        ros_type_of(int)


@pytest.mark.parametrize("name", ROS_TYPE_NAMES)
def test_bytes_are_rosbags_bytes(name, rosbags_samples):
    ours, ros = CARPE[name], ROS_TYPE_NAMES[name]
    expected = bytes(typestore().serialize_cdr(rosbags_samples[name], ros, little_endian=True))
    assert expected[:4] == b"\x00\x01\x00\x00"
    assert cdr_bytes(ours) == ours.serialize() == expected
    assert bytes(typestore().serialize_cdr(to_rosbags(ours), ros)) == expected


@pytest.mark.parametrize("name", ROS_TYPE_NAMES)
def test_reads_rosbags_bytes(name, rosbags_samples):
    cls, ros = getattr(messages, name), ROS_TYPE_NAMES[name]
    back = cls.deserialize(bytes(typestore().serialize_cdr(rosbags_samples[name], ros)))
    assert type(back) is cls
    assert _plain(back) == _plain(CARPE[name]) == _plain(rosbags_samples[name])


def test_point_stamped_bytes_by_hand():
    """Encapsulation, Time, the frame id with its length (NUL included), then XCDR1's 8-byte alignment of float64."""
    message = messages.PointStamped(
        header=messages.Header(stamp=messages.Time(sec=0x01020304, nanosec=500_000_000), frame_id="camera"),
        point=messages.Point(x=1.5, y=-2.0, z=0.0),
    )
    expected = bytes.fromhex(
        "00 01 00 00"  # plain CDR (XCDR1), little endian
        "04 03 02 01"  # sec
        "00 65 cd 1d"  # nanosec 500000000 = 0x1dcd6500
        "07 00 00 00 63 61 6d 65 72 61 00"  # "camera" + NUL: 7 bytes, ending at body offset 19
        "00 00 00 00 00"  # to 24, a multiple of 8 (XCDR2 would align to 4: one byte)
        "00 00 00 00 00 00 f8 3f"  # x = 1.5
        "00 00 00 00 00 00 00 c0"  # y = -2.0
        "00 00 00 00 00 00 00 00"  # z = 0.0
    )
    assert cdr_bytes(message) == expected


def test_header_bytes_by_hand():
    header = messages.Header(stamp=messages.Time(sec=1_700_000_123, nanosec=7), frame_id="cam")
    assert cdr_bytes(header) == bytes.fromhex("00 01 00 00 7b f1 53 65 07 00 00 00 04 00 00 00 63 61 6d 00")


def test_image_data_is_a_read_only_view():
    wire_bytes = cdr_bytes(CARPE["Image"])
    image = messages.Image.deserialize(wire_bytes)
    assert isinstance(image.data, np.ndarray) and image.data.dtype == np.uint8
    assert image.data.tobytes() == _image_pixels().tobytes()
    assert not image.data.flags.writeable
    assert np.shares_memory(image.data, np.frombuffer(wire_bytes, np.uint8))  # no copy of the pixels
    writable = messages.Image.deserialize(bytearray(wire_bytes))
    assert not writable.data.flags.writeable
    pixels = image.data.reshape(image.height, image.step)[:, : image.width * 3].reshape(image.height, image.width, 3)
    assert pixels[1, 2].tolist() == [(15 * 13 + 7) % 256, (16 * 13 + 7) % 256, (17 * 13 + 7) % 256]


def test_image_data_as_bytes_or_list():
    expected = cdr_bytes(CARPE["Image"])
    for data in (_image_pixels().tobytes(), bytearray(_image_pixels().tobytes()), _image_pixels().reshape(-1).tolist()):
        image = messages.Image(**{**vars(CARPE["Image"]), "data": data})
        assert cdr_bytes(image) == expected


def test_image_refuses_what_it_cannot_write_or_read():
    image = CARPE["Image"]
    with pytest.raises(ValueError, match="XCDR1 little endian"):
        image.serialize(use_version_2=True)
    with pytest.raises(ValueError, match="numpy array of float32"):
        messages.Image(data=np.zeros(4, np.float32)).serialize()
    body = cdr_bytes(image)[4:]
    with pytest.raises(ValueError, match="not XCDR1 big endian"):
        messages.Image.deserialize(b"\x00\x00\x00\x00" + body)
    with pytest.raises(ValueError, match="not XCDR2 little endian"):
        messages.Image.deserialize(b"\x00\x07\x00\x00" + body)
    assert _plain(messages.Image.deserialize(body, has_header=False)) == _plain(image)


def test_compressed_image_is_the_jpeg():
    jpeg = messages.CompressedImage.deserialize(cdr_bytes(CARPE["CompressedImage"]))
    assert jpeg.format == "jpeg" and jpeg.data.tobytes() == _jpeg().tobytes()
    decoded = cv2.imdecode(jpeg.data, cv2.IMREAD_COLOR)
    assert decoded.shape == (6, 8, 3)
    assert np.abs(decoded.astype(int) - (20, 140, 230)).max() <= 3  # JPEG is lossy, a flat colour nearly not


def test_vision_msgs_definitions():
    """vision_msgs 4.x's layout: BoundingBox2D.center is a vision_msgs Pose2D of a Point2D."""
    fielddefs = typestore().fielddefs
    assert [name for name, _ in fielddefs["vision_msgs/msg/Detection2D"][1]] == ["header", "results", "bbox", "id"]
    assert fielddefs["vision_msgs/msg/BoundingBox2D"][1][0] == ("center", (2, "vision_msgs/msg/Pose2D"))
    assert fielddefs["vision_msgs/msg/Pose2D"][1][0] == ("position", (2, "vision_msgs/msg/Point2D"))
    assert typestore() is typestore()


# ----------------------------------------------------------------------------------------------------------- DDS


@pytest.fixture(scope="module")
def participant() -> DomainParticipant:
    """A participant on a domain of its own (100..230, from the pid), so parallel test runs do not hear each other."""
    return DomainParticipant(100 + os.getpid() % 131)


def _take(reader: DataReader, count: int, seconds: float = 5.0) -> list[Any]:
    received: list[Any] = []
    deadline = time.monotonic() + seconds
    while len(received) < count and time.monotonic() < deadline:
        received += reader.take(N=10)
        time.sleep(0.01)
    return received


def test_images_over_dds(participant):
    assert dds_topic("/test/image") == "rt/test/image"
    topic = Topic(participant, dds_topic("/test/image"), messages.Image, qos=reliable_qos())
    reader = DataReader(participant, topic, qos=reliable_qos())
    writer = DataWriter(participant, topic, qos=reliable_qos())
    rng = np.random.default_rng(7)
    height, width, step = 47, 64, 64 * 3 + 5  # odd: the CDR ends off a 4-byte boundary, which the writer pads
    sent = [rng.integers(0, 256, (height, step), dtype=np.uint8) for _ in range(3)]
    for index, pixels in enumerate(sent):
        stamp = messages.Time(sec=1_700_000_000 + index, nanosec=index * 33_000_000)
        header = messages.Header(stamp=stamp, frame_id="camera")
        image = messages.Image(header, height, width, "bgr8", 0, step, pixels)
        assert len(cdr_bytes(image)) % 4 == 3
        writer.write(image)

    received = _take(reader, 3)
    assert len(received) == 3
    received.sort(key=lambda image: (image.header.stamp.sec, image.header.stamp.nanosec))
    for index, (image, pixels) in enumerate(zip(received, sent, strict=True)):
        assert isinstance(image, messages.Image) and image.sample_info.valid_data
        assert (image.header.stamp.sec, image.header.stamp.nanosec) == (1_700_000_000 + index, index * 33_000_000)
        assert (image.height, image.width, image.step, image.encoding) == (height, width, step, "bgr8")
        assert np.array_equal(image.data.reshape(height, step), pixels)


def test_detections_over_dds(participant):
    topic = Topic(participant, dds_topic("/test/detections"), messages.Detection2DArray, qos=reliable_qos())
    reader = DataReader(participant, topic, qos=reliable_qos())
    writer = DataWriter(participant, topic, qos=reliable_qos())
    writer.write(CARPE["Detection2DArray"])
    received = _take(reader, 1)
    assert len(received) == 1
    assert _plain(received[0]) == _plain(CARPE["Detection2DArray"])
    assert [d.id for d in received[0].detections] == ["t", "tt", "ttt"]
    assert [len(d.results) for d in received[0].detections] == [0, 1, 2]
