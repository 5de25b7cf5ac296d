"""carpe values <-> carpe.v1 messages: exact round trips on hand-made values, and generated code up to date."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from carpe.reid.carpe_id import ReidState
from carpe.types import Candidate, Decision, Detections, Embeddings, Faces, TargetPose, Tracks
from recorder import codec
from recorder.format import SCHEMA_PACKAGE
from recorder.schemas import carpe_v1_pb2 as pb

SCHEMAS = Path(codec.__file__).parent / "schemas"


def _wire(message):
    """Through the wire format, as a reader sees it."""
    return type(message).FromString(message.SerializeToString())


def test_boxes_scores_and_ids_survive_exactly():
    boxes = np.array([[1.1, 2.2, 30.3, 40.4], [0.0, -3.5, 1e6, 7.0]], np.float32)
    detections = Detections(7, boxes, np.array([0.9, 1 / 3], np.float32))
    back = codec.detections_from_pb(_wire(codec.detections_to_pb(detections, 700)))
    assert back.frame_index == 7 and back.boxes.tobytes() == boxes.tobytes()
    assert back.scores.tobytes() == detections.scores.tobytes()
    tracks = Tracks(7, [3, 12], boxes, [0.5, 0.25])
    back = codec.tracks_from_pb(_wire(codec.tracks_to_pb(tracks, 700)))
    assert back.ids.tolist() == [3, 12] and back.boxes.tobytes() == boxes.tobytes()


def test_empty_frames_round_trip():
    empty = Detections(0, np.zeros((0, 4)), np.zeros(0))
    assert len(codec.detections_from_pb(_wire(codec.detections_to_pb(empty, 0)))) == 0
    none = Embeddings(0, np.zeros(0, np.int64), np.zeros((0, 512), np.float32), "abc")
    back = codec.embeddings_from_pb(_wire(codec.embeddings_to_pb(none, 0)))
    assert back.vectors.shape == (0, 512) and back.weights_hash == "abc"
    faces = codec.faces_from_pb(_wire(codec.faces_to_pb(Faces.empty(4), 0)))
    assert len(faces) == 0 and faces.vectors is None


def test_embeddings_are_raw_little_endian_float32():
    vectors = np.array([[1.0, -0.5, 2.0**-140], [np.float32(np.pi), 0.0, -0.0]], np.float32)
    message = codec.embeddings_to_pb(Embeddings(3, [5, 9], vectors, "sha"), 300)
    assert message.dim == 3 and message.vectors == vectors.astype("<f4").tobytes() and len(message.vectors) == 24
    back = codec.embeddings_from_pb(_wire(message))
    assert back.vectors.tobytes() == vectors.tobytes()  # denormals and -0.0 included


def test_faces_keep_unmatched_names_as_none():
    faces = Faces(2, [[1, 2, 3, 4], [5, 6, 7, 8]], [0.9, 0.8], ("ana", None), [0.31, np.inf], np.ones((2, 128)))
    back = codec.faces_from_pb(_wire(codec.faces_to_pb(faces, 0)))
    assert back.names == ("ana", None) and back.distances[0] == np.float32(0.31) and math.isinf(back.distances[1])
    assert back.vectors.shape == (2, 128)


@pytest.mark.parametrize(
    "decision",
    [
        Decision(5, 500, None, None, "none", None, None),
        Decision(
            6,
            600,
            4,
            (10.5, 20.25, 30.0, 80.125),
            "reid",
            1.25,
            2.5,
            (Candidate(4, 1.25), Candidate(8, None, blacklisted=True), Candidate(9, 3.0, face_name="bo")),
            TargetPose(-0.2, None, "ground_plane"),
        ),
        Decision(7, 700, 0, (0.0, 0.0, 1.0, 1.0), "mot", 0.0, None, (), TargetPose(0.0, 3.5, "depth")),
    ],
)
def test_decisions_round_trip_with_absent_values_kept_absent(decision):
    """None stays None (proto3 optional), and zero stays zero: target 0, distance 0.0, bearing 0.0."""
    message = _wire(codec.decision_to_pb(decision, "reid"))
    assert message.HasField("target_id") == (decision.target_id is not None)
    back, event = codec.decision_from_pb(message)
    assert back == decision and event == "reid"
    assert back.to_json_dict() == decision.to_json_dict()


def test_state_restores_exactly_with_blacklist_and_looks():
    state = ReidState(
        tracked_id=3,
        mu=np.array([0.1, 0.2, 1 / 3]),
        var=np.array([0.01, 0.02, 1e-300]),
        mu_d=1.5,
        var_d=0.25,
        lambda_d=2.5,
        n_f=7,
        n_d=6,
        updates=12,
        tenure=2,
        blacklist=((4, 1), (9, 2)),
        blacklist_looks=(np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.6, 0.8])),
        pending_id=11,
        pending_count=2,
        strikes=1,
        probation=4,
        gated=(8, 2),
        record_ids=(5, 12),
        record_frames=(30, 7),
    )
    message = _wire(codec.state_to_pb(state, True, 40, 4000, "event"))
    assert len(message.mu) == 24 and message.reason == "event"
    back, selected = codec.state_from_pb(message)
    assert back == state and selected
    assert back.mu.tobytes() == state.mu.tobytes() and back.var[2] == 1e-300
    assert back.gated == (8, 2) and back.to_dict()["gated"] == [8, 2]  # in the order the drop gate let them go
    assert (back.record_ids, back.record_frames) == ((5, 12), (30, 7))
    assert ReidState.from_dict(state.to_dict()) == state
    fresh, selected = codec.state_from_pb(_wire(codec.state_to_pb(ReidState(), False, 0, 0, "start")))
    assert fresh == ReidState() and fresh.lambda_d is None and fresh.mu is None and not selected


def test_schema_names_are_versioned():
    assert pb.Decision.DESCRIPTOR.full_name == "carpe.v1.Decision"
    assert SCHEMA_PACKAGE == pb.DESCRIPTOR.package


def test_generated_code_matches_the_proto_file(tmp_path):
    """recorder/schemas/*_pb2.py is generated: regenerate it and compare, so the two never drift apart."""
    pytest.importorskip("grpc_tools", reason="grpcio-tools (dev extra) provides protoc")
    command = [sys.executable, "-m", "grpc_tools.protoc", f"-I{SCHEMAS}", f"--python_out={tmp_path}"]
    command += [f"--pyi_out={tmp_path}", str(SCHEMAS / "carpe_v1.proto")]
    subprocess.run(command, check=True)
    for name in ("carpe_v1_pb2.py", "carpe_v1_pb2.pyi"):
        assert (tmp_path / name).read_text() == (SCHEMAS / name).read_text(), (
            f"{name} is stale: run `python -m grpc_tools.protoc -Irecorder/schemas --python_out=recorder/schemas "
            "--pyi_out=recorder/schemas recorder/schemas/carpe_v1.proto`"
        )
