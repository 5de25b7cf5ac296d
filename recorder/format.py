"""The session file format in one place: profile, schema version, topic names, the names of a split session's parts.

The writer (`recorder.writer`) and the reader (`recorder.session`) both take their names from here, and so does
every other module that reads a session.
"""

from __future__ import annotations

from pathlib import Path

from carpe.cpu import CpuFeatures

PROFILE = "carpe"

# The carpe.v1 protobuf package (recorder/schemas/carpe_v1.proto); a reader refuses another version.
SCHEMA_VERSION = 1
SCHEMA_PACKAGE = "carpe.v1"

# One topic per stage output; Foxglove's standard schemas for what a person looks at.
TOPIC_IMAGE = "/camera/image/compressed"
TOPIC_RAW_IMAGE = "/camera/image"
TOPIC_VIDEO = "/camera/image/h264"  # foxglove.CompressedVideo (record.image_format = "h264", the default)
TOPIC_ANNOTATIONS = "/camera/annotations"
TOPIC_DETECTIONS = "/carpe/detections"
TOPIC_TRACKS = "/carpe/tracks"
TOPIC_EMBEDDINGS = "/carpe/embeddings"
TOPIC_FACES = "/carpe/faces"
TOPIC_DECISION = "/carpe/decision"
TOPIC_BASELINE = "/carpe/baseline_decision"
TOPIC_STATE = "/carpe/reid_state"
TOPIC_POSE = "/carpe/target_pose"
TOPIC_DROPPED = "/carpe/dropped_frames"
TOPIC_SWAP = "/carpe/adapt/swap"
TOPIC_SWITCH = "/carpe/target_switch"
# Every camera channel, in the order a reader looks for them.
IMAGE_TOPICS = (TOPIC_VIDEO, TOPIC_IMAGE, TOPIC_RAW_IMAGE)
# Written for every recorded frame (with the default H.264 images).
PER_FRAME_TOPICS = (TOPIC_VIDEO, TOPIC_ANNOTATIONS, TOPIC_DETECTIONS, TOPIC_TRACKS, TOPIC_EMBEDDINGS, TOPIC_DECISION)


def part_path(path: Path, part: int, splitting: bool) -> Path:
    """SESSION.mcap, or SESSION_000.mcap, SESSION_001.mcap, ... when the session is split (as rosbag2 does): what
    the writer names and the reader looks for."""
    return path.with_name(f"{path.stem}_{part:03d}{path.suffix}") if splitting else path


def cpu_record(features: CpuFeatures) -> dict[str, str]:
    """The `carpe.cpu` metadata record of a session: the recording machine's kernel-selecting CPU features."""
    return {"machine": features.machine, "features": ",".join(features.features), "model": features.model}


def cpu_from_record(record: dict[str, str] | None) -> CpuFeatures | None:
    """The CPU a session was recorded on (None: a session recorded before carpe kept it)."""
    if not record or "machine" not in record:
        return None
    names = tuple(name for name in record.get("features", "").split(",") if name)
    return CpuFeatures(record["machine"], names, record.get("model", ""))
