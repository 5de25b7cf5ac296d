"""carpe values <-> carpe.v1 protobuf messages, both ways and bit for bit.

Boxes and scores are float32 in the pipeline and travel as packed protobuf floats (exact); vectors
travel as raw little-endian bytes (exact, and far cheaper than repeated floats); the re-identifier's
float64 model as raw float64 bytes, so a restored state is equal to the recorded one.
"""

from __future__ import annotations

import numpy as np

from carpe.errors import InputError
from carpe.reid import compact
from carpe.reid.carpe_id import STATE_FIELD_KINDS, ReidState
from carpe.reid.head import EMPTY_HEAD, HeadState, as_rows
from carpe.swap import Recalibration, WeightSwap
from carpe.targets import TargetSwitch, parse_target
from carpe.types import Candidate, Decision, Detections, Embeddings, Faces, TargetPose, Tracks
from recorder.schemas import carpe_v1_pb2 as pb

_F32 = np.dtype("<f4")
_F64 = np.dtype("<f8")


def _boxes(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float32).reshape(-1, 4)


def _vectors(data: bytes, rows: int, dim: int, dtype: np.dtype = _F32) -> np.ndarray:
    return np.frombuffer(data, dtype=dtype).reshape(rows, dim) if rows else np.zeros((0, dim), np.float32)


# -- detections, tracks, embeddings, faces --------------------------------------------------------


def detections_to_pb(detections: Detections, stamp_ns: int) -> pb.Detections:
    return pb.Detections(
        frame=detections.frame_index,
        stamp_ns=stamp_ns,
        boxes=detections.boxes.ravel().tolist(),
        scores=detections.scores.tolist(),
    )


def detections_from_pb(msg: pb.Detections) -> Detections:
    return Detections(int(msg.frame), _boxes(msg.boxes), np.asarray(msg.scores, np.float32))


def tracks_to_pb(tracks: Tracks, stamp_ns: int) -> pb.Tracks:
    return pb.Tracks(
        frame=tracks.frame_index,
        stamp_ns=stamp_ns,
        ids=tracks.ids.tolist(),
        boxes=tracks.boxes.ravel().tolist(),
        scores=tracks.scores.tolist(),
    )


def tracks_from_pb(msg: pb.Tracks) -> Tracks:
    return Tracks(int(msg.frame), np.asarray(msg.ids, np.int64), _boxes(msg.boxes), np.asarray(msg.scores, np.float32))


def compact_to_pb(rows: np.ndarray) -> pb.CompactRows | None:
    """Rows the compact form holds bit for bit (carpe.reid.compact), as codes; None for any other rows."""
    found = compact.exact_codes(rows)
    if found is None:
        return None
    codes, exponents = found
    return pb.CompactRows(codes=codes.tobytes(), exponents=exponents.astype(np.int8).tobytes())


def compact_from_pb(msg: pb.CompactRows, dim: int) -> np.ndarray:
    exponents = np.frombuffer(msg.exponents, np.int8)
    codes = np.frombuffer(msg.codes, np.int8).reshape(len(exponents), dim)
    return compact.decode(codes, exponents)


def embeddings_to_pb(embeddings: Embeddings, stamp_ns: int) -> pb.Embeddings:
    msg = pb.Embeddings(
        frame=embeddings.frame_index,
        stamp_ns=stamp_ns,
        ids=embeddings.ids.tolist(),
        dim=embeddings.dim,
        weights_sha256=embeddings.weights_hash,
    )
    rows = compact_to_pb(embeddings.vectors)
    if rows is not None:
        msg.compact.CopyFrom(rows)
    else:
        msg.vectors = embeddings.vectors.astype(_F32, copy=False).tobytes()
    return msg


def embeddings_from_pb(msg: pb.Embeddings) -> Embeddings:
    ids = np.asarray(msg.ids, np.int64)
    if msg.HasField("compact"):
        vectors = compact_from_pb(msg.compact, msg.dim)
    else:
        vectors = _vectors(msg.vectors, len(ids), msg.dim)
    return Embeddings(int(msg.frame), ids, vectors, msg.weights_sha256)


def faces_to_pb(faces: Faces, stamp_ns: int) -> pb.Faces:
    vectors = faces.vectors
    return pb.Faces(
        frame=faces.frame_index,
        stamp_ns=stamp_ns,
        boxes=faces.boxes.ravel().tolist(),
        scores=faces.scores.tolist(),
        names=["" if name is None else name for name in faces.names],
        distances=faces.distances.tolist(),
        vector_dim=0 if vectors is None else vectors.shape[1],
        vectors=b"" if vectors is None else vectors.astype(_F32, copy=False).tobytes(),
    )


def faces_from_pb(msg: pb.Faces) -> Faces:
    boxes = _boxes(msg.boxes)
    vectors = _vectors(msg.vectors, len(boxes), msg.vector_dim) if msg.vector_dim else None
    return Faces(
        int(msg.frame),
        boxes,
        np.asarray(msg.scores, np.float32),
        tuple(name or None for name in msg.names),
        np.asarray(msg.distances, np.float32),
        vectors,
    )


# -- decisions and poses --------------------------------------------------------------------------


def _optional(msg, name: str):
    return getattr(msg, name) if msg.HasField(name) else None


def decision_to_pb(decision: Decision, event: str) -> pb.Decision:
    msg = pb.Decision(
        frame=decision.frame,
        stamp_ns=decision.stamp_ns,
        box=[] if decision.box is None else list(decision.box),
        source=decision.source,
        event=event,
        candidates=[
            pb.Candidate(
                track_id=c.track_id, distance=c.distance, blacklisted=c.blacklisted, face_name=c.face_name or ""
            )
            for c in decision.candidates
        ],
    )
    # proto3 optional fields: absent (not zero) when the value is None
    for name, value in (
        ("target_id", decision.target_id),
        ("distance", decision.distance),
        ("threshold", decision.threshold),
    ):
        if value is not None:
            setattr(msg, name, value)
    if decision.pose is not None:
        msg.bearing_rad = decision.pose.bearing_rad
        msg.pose_method = decision.pose.method
        if decision.pose.distance_m is not None:
            msg.distance_m = decision.pose.distance_m
    return msg


def decision_from_pb(msg: pb.Decision) -> tuple[Decision, str]:
    """The Decision and the re-identifier's event of that frame."""
    pose = None
    if msg.HasField("bearing_rad"):
        pose = TargetPose(msg.bearing_rad, _optional(msg, "distance_m"), msg.pose_method)
    candidates = tuple(
        Candidate(c.track_id, _optional(c, "distance"), c.blacklisted, c.face_name or None) for c in msg.candidates
    )
    decision = Decision(
        frame=int(msg.frame),
        stamp_ns=int(msg.stamp_ns),
        target_id=_optional(msg, "target_id"),
        box=tuple(msg.box) if len(msg.box) else None,
        source=msg.source,
        distance=_optional(msg, "distance"),
        threshold=_optional(msg, "threshold"),
        candidates=candidates,
        pose=pose,
    )
    return decision, msg.event


def pose_to_pb(decision: Decision) -> pb.TargetPose:
    assert decision.pose is not None and decision.target_id is not None
    msg = pb.TargetPose(
        frame=decision.frame,
        stamp_ns=decision.stamp_ns,
        target_id=decision.target_id,
        bearing_rad=decision.pose.bearing_rad,
        method=decision.pose.method,
    )
    if decision.pose.distance_m is not None:
        msg.distance_m = decision.pose.distance_m
    return msg


# -- re-identifier state --------------------------------------------------------------------------


def _f64_bytes(array: np.ndarray | None) -> bytes:
    return b"" if array is None else np.asarray(array, _F64).tobytes()


def _f64_array(data: bytes) -> np.ndarray | None:
    if not data:
        return None
    array = np.frombuffer(data, dtype=_F64).astype(np.float64)  # a native, owned copy
    array.setflags(write=False)
    return array


def state_to_pb(state: ReidState, selected: bool, frame: int, stamp_ns: int, reason: str) -> pb.ReidState:
    msg = pb.ReidState(frame=frame, stamp_ns=stamp_ns, reason=reason, selected=selected)
    for name, kind in STATE_FIELD_KINDS.items():  # every field, by the kind it declares
        value = getattr(state, name)
        if kind in ("int", "float"):
            setattr(msg, name, value)
        elif kind in ("optional_int", "optional_float"):
            if value is not None:
                setattr(msg, name, value)
        elif kind == "vector":
            setattr(msg, name, _f64_bytes(value))
        elif kind == "blacklist":  # one entry per ID, with its look and frames unseen (the "looks", "unseen" fields)
            msg.blacklist.extend(
                _blacklist_entry(track_id, tenure, look, unseen)
                for (track_id, tenure), look, unseen in zip(
                    state.blacklist, state.blacklist_looks, state.unseen_counts, strict=True
                )
            )
        elif kind == "ids":
            getattr(msg, name).extend(value)
        elif kind == "head":
            msg.head.CopyFrom(_head_to_pb(value))
        elif kind not in ("looks", "unseen"):
            raise TypeError(f"ReidState.{name}: no carpe.v1 encoding for a field of kind {kind!r}")
    return msg


def state_from_pb(msg: pb.ReidState) -> tuple[ReidState, bool]:
    """The re-identifier state after `msg.frame` and whether the target had been selected."""
    values: dict[str, object] = {}
    for name, kind in STATE_FIELD_KINDS.items():
        if kind in ("int", "float"):
            values[name] = getattr(msg, name)
        elif kind in ("optional_int", "optional_float"):
            values[name] = _optional(msg, name)
        elif kind == "vector":
            values[name] = _f64_array(getattr(msg, name))
        elif kind == "blacklist":
            values[name] = tuple((entry.track_id, entry.tenure) for entry in msg.blacklist)
        elif kind == "looks":
            values[name] = tuple(_look(entry) for entry in msg.blacklist)
        elif kind == "unseen":  # 0 in sessions written before it
            values[name] = tuple(int(entry.unseen) for entry in msg.blacklist)
        elif kind == "ids":  # () in sessions written before it
            values[name] = tuple(int(v) for v in getattr(msg, name))
        elif kind == "head":
            values[name] = _head_from_pb(msg.head) if msg.HasField("head") else EMPTY_HEAD
        else:
            raise TypeError(f"ReidState.{name}: no carpe.v1 decoding for a field of kind {kind!r}")
    return ReidState(**values), msg.selected


def _blacklist_entry(track_id: int, tenure: int, look: np.ndarray, unseen: int) -> pb.BlacklistEntry:
    packed = compact_to_pb(np.asarray(look)[None, :]) if look is not None and len(look) else None
    if packed is not None:  # a compact look (reid.compact_embeddings): its codes, exactly
        return pb.BlacklistEntry(track_id=track_id, tenure=tenure, look_compact=packed, unseen=unseen)
    return pb.BlacklistEntry(track_id=track_id, tenure=tenure, look=_f64_bytes(look), unseen=unseen)


def _look(entry: pb.BlacklistEntry) -> np.ndarray:
    if entry.HasField("look_compact"):
        dim = len(entry.look_compact.codes)
        look = compact_from_pb(entry.look_compact, dim)[0].astype(np.float64)
        look.setflags(write=False)
        return look
    return _f64_array(entry.look)


def _head_to_pb(head: HeadState) -> pb.LearnedHead:
    memories = head.memories()
    dim = max((rows.shape[1] for rows in memories.values() if len(rows)), default=0)
    msg = pb.LearnedHead(
        dim=dim,
        **{name: getattr(head, name) for name in HeadState.COUNTERS},
        weights=_f64_bytes(head.weights),
    )
    for name, rows in memories.items():  # compact rows (reid.compact_embeddings) as codes: a quarter of the bytes
        packed = compact_to_pb(rows) if len(rows) else None
        if packed is not None:
            getattr(msg, f"{name}_compact").CopyFrom(packed)
        else:
            setattr(msg, name, np.asarray(rows, _F32).tobytes())
    return msg


def _head_from_pb(msg: pb.LearnedHead) -> HeadState:
    def rows(name: str) -> np.ndarray:
        if msg.HasField(f"{name}_compact"):
            return as_rows(compact_from_pb(getattr(msg, f"{name}_compact"), msg.dim))
        data = getattr(msg, name)
        return as_rows(_vectors(data, len(data) // (4 * msg.dim), msg.dim) if data else np.zeros((0, 0), _F32))

    return HeadState(
        **{name: rows(name) for name in HeadState.MEMORIES},
        **{name: getattr(msg, name) for name in HeadState.COUNTERS},
        weights=_f64_array(msg.weights),
    )


def swap_to_pb(swap: WeightSwap, stamp_ns: int) -> pb.WeightSwap:
    msg = pb.WeightSwap(
        frame=swap.frame,
        stamp_ns=stamp_ns,
        weights_sha256=swap.weights_sha256,
        attachment=swap.attachment_name,
        round=swap.round,
        steps=swap.steps,
        loss=swap.loss,
        targets=swap.targets,
        distractors=swap.distractors,
        trained_until=swap.trained_until,
    )
    calibration = swap.recalibration
    if calibration is not None:  # else mu stays empty: the swap does not re-calibrate
        msg.mu, msg.var = _f64_bytes(calibration.mu), _f64_bytes(calibration.var)
        msg.mu_d, msg.var_d, msg.lambda_d = calibration.mu_d, calibration.var_d, calibration.lambda_d
        msg.looks.extend(pb.DistractorLook(track_id=i, look=_f64_bytes(look)) for i, look in calibration.looks)
    return msg


def swap_from_pb(msg: pb.WeightSwap, checkpoint: bytes) -> WeightSwap:
    """The swap of `msg` with its weights (the bytes of its attachment, checked against the recorded hash)."""
    swap = WeightSwap(
        frame=msg.frame,
        checkpoint=checkpoint,
        recalibration=Recalibration(
            mu=_f64_array(msg.mu),
            var=_f64_array(msg.var),
            mu_d=msg.mu_d,
            var_d=msg.var_d,
            lambda_d=msg.lambda_d,
            looks=tuple((entry.track_id, _f64_array(entry.look)) for entry in msg.looks),
        )
        if msg.mu
        else None,
        round=msg.round,
        steps=msg.steps,
        loss=msg.loss,
        targets=msg.targets,
        distractors=msg.distractors,
        trained_until=msg.trained_until,
    )
    if swap.weights_sha256 != msg.weights_sha256:
        raise InputError(
            f"weight swap at frame {msg.frame}: attachment {msg.attachment} has sha256 {swap.weights_sha256[:12]}, "
            f"the swap names {msg.weights_sha256[:12]} (a damaged or substituted attachment)"
        )
    return swap


def switch_to_pb(switch: TargetSwitch, stamp_ns: int) -> pb.TargetSwitch:
    return pb.TargetSwitch(frame=switch.frame, stamp_ns=stamp_ns, target=str(switch.target), origin=switch.origin)


def switch_from_pb(msg: pb.TargetSwitch) -> TargetSwitch:
    return TargetSwitch(frame=int(msg.frame), target=parse_target(msg.target), origin=msg.origin)
