"""A subscriber of carpe's ROS 2 outputs that keeps the bytes as they came off the wire: `python
tests/ros2_listener.py NAMESPACE OUT.jsonl [SELECT...]` writes one JSON line per message (topic, arrival time, CDR
bytes in hex) until SIGTERM. A SELECT argument `FRAME=SPEC` publishes SPEC on NAMESPACE/select_target once carpe has
decided frame FRAME (its tracks' stamp / 0.1 s: the tests play at 10 fps with the source's stamps); `FRAME=click:X,Y`
publishes the image point (X, Y) on NAMESPACE/select_point.

The readers are cyclonedds readers of carpe's message classes (for DDS discovery and type matching) whose topic hands
over the raw CDR instead of decoding it: the test decodes it with rosbags, not with carpe's code."""

from __future__ import annotations

import json
import signal
import sys
import time

from cyclonedds.domain import DomainParticipant
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic

from ros2node import wire
from ros2node.messages import Bool, Detection2DArray, Header, Point, PointStamped, PoseStamped, String, Time

OUTPUTS = {"tracks": Detection2DArray, "target_pose": PoseStamped, "target_present": Bool}


class _Raw:
    """Stands in for a message class when a reader decodes a sample: the sample stays its bytes."""

    @staticmethod
    def deserialize(data: bytes, **_):
        return _Bytes(data)

    deserialize_key = deserialize


class _Bytes(bytes):
    pass  # a bytes the reader can set `sample_info` on


def main(namespace: str, out_path: str, selections: list[str]) -> None:
    participant = DomainParticipant(wire.domain_id())
    readers = {}
    for name, message_class in OUTPUTS.items():
        topic = Topic(participant, wire.dds_topic(wire.namespaced(namespace, name)), message_class)
        topic.data_type = _Raw  # after the type is registered: samples come back undecoded
        readers[name] = DataReader(participant, topic, qos=wire.reliable_qos(1000))
    select_topic = Topic(participant, wire.dds_topic(wire.namespaced(namespace, "select_target")), String)
    select = DataWriter(participant, select_topic, qos=wire.reliable_qos())
    point_topic = Topic(participant, wire.dds_topic(wire.namespaced(namespace, "select_point")), PointStamped)
    click = DataWriter(participant, point_topic, qos=wire.reliable_qos())

    def send(spec: str) -> None:
        if spec.startswith("click:"):  # click:X,Y@FRAME: on the image of FRAME (its stamp, at 10 fps)
            point, _, frame = spec[len("click:") :].partition("@")
            x, y = (float(v) for v in point.split(","))
            seconds, tenths = divmod(int(frame or 0), 10)
            header = Header(stamp=Time(sec=seconds, nanosec=tenths * 100_000_000), frame_id="camera_optical_frame")
            click.write(PointStamped(header=header, point=Point(x=x, y=y, z=0.0)))
        else:
            select.write(String(data=spec))

    pending = sorted((int(frame), spec) for frame, _, spec in (s.partition("=") for s in selections))
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    print("listening", flush=True)
    with open(out_path, "w", encoding="utf-8") as out:
        while not stopping:
            got = False
            for name, reader in readers.items():
                for sample in reader.take(N=100):
                    if not isinstance(sample, bytes):
                        continue  # a writer went away (an invalid sample), not a message
                    got = True
                    arrival = time.time_ns()
                    out.write(json.dumps({"topic": name, "arrival_ns": arrival, "cdr": bytes(sample).hex()}) + "\n")
                    if name == "tracks" and pending:
                        stamp_ns = int.from_bytes(bytes(sample)[4:8], "little") * 10**9 + int.from_bytes(
                            bytes(sample)[8:12], "little"
                        )
                        while pending and round(stamp_ns / 1e8) >= pending[0][0]:
                            send(pending.pop(0)[1])
            out.flush()
            if not got:
                time.sleep(0.002)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
