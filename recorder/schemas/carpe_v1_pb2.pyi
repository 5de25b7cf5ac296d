from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Detections(_message.Message):
    __slots__ = ("frame", "stamp_ns", "boxes", "scores")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    BOXES_FIELD_NUMBER: _ClassVar[int]
    SCORES_FIELD_NUMBER: _ClassVar[int]
    frame: int
    stamp_ns: int
    boxes: _containers.RepeatedScalarFieldContainer[float]
    scores: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, frame: _Optional[int] = ..., stamp_ns: _Optional[int] = ..., boxes: _Optional[_Iterable[float]] = ..., scores: _Optional[_Iterable[float]] = ...) -> None: ...

class Tracks(_message.Message):
    __slots__ = ("frame", "stamp_ns", "ids", "boxes", "scores")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    IDS_FIELD_NUMBER: _ClassVar[int]
    BOXES_FIELD_NUMBER: _ClassVar[int]
    SCORES_FIELD_NUMBER: _ClassVar[int]
    frame: int
    stamp_ns: int
    ids: _containers.RepeatedScalarFieldContainer[int]
    boxes: _containers.RepeatedScalarFieldContainer[float]
    scores: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, frame: _Optional[int] = ..., stamp_ns: _Optional[int] = ..., ids: _Optional[_Iterable[int]] = ..., boxes: _Optional[_Iterable[float]] = ..., scores: _Optional[_Iterable[float]] = ...) -> None: ...

class Embeddings(_message.Message):
    __slots__ = ("frame", "stamp_ns", "ids", "dim", "vectors", "weights_sha256", "compact")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    IDS_FIELD_NUMBER: _ClassVar[int]
    DIM_FIELD_NUMBER: _ClassVar[int]
    VECTORS_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_SHA256_FIELD_NUMBER: _ClassVar[int]
    COMPACT_FIELD_NUMBER: _ClassVar[int]
    frame: int
    stamp_ns: int
    ids: _containers.RepeatedScalarFieldContainer[int]
    dim: int
    vectors: bytes
    weights_sha256: str
    compact: CompactRows
    def __init__(self, frame: _Optional[int] = ..., stamp_ns: _Optional[int] = ..., ids: _Optional[_Iterable[int]] = ..., dim: _Optional[int] = ..., vectors: _Optional[bytes] = ..., weights_sha256: _Optional[str] = ..., compact: _Optional[_Union[CompactRows, _Mapping]] = ...) -> None: ...

class CompactRows(_message.Message):
    __slots__ = ("codes", "exponents")
    CODES_FIELD_NUMBER: _ClassVar[int]
    EXPONENTS_FIELD_NUMBER: _ClassVar[int]
    codes: bytes
    exponents: bytes
    def __init__(self, codes: _Optional[bytes] = ..., exponents: _Optional[bytes] = ...) -> None: ...

class Faces(_message.Message):
    __slots__ = ("frame", "stamp_ns", "boxes", "scores", "names", "distances", "vector_dim", "vectors")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    BOXES_FIELD_NUMBER: _ClassVar[int]
    SCORES_FIELD_NUMBER: _ClassVar[int]
    NAMES_FIELD_NUMBER: _ClassVar[int]
    DISTANCES_FIELD_NUMBER: _ClassVar[int]
    VECTOR_DIM_FIELD_NUMBER: _ClassVar[int]
    VECTORS_FIELD_NUMBER: _ClassVar[int]
    frame: int
    stamp_ns: int
    boxes: _containers.RepeatedScalarFieldContainer[float]
    scores: _containers.RepeatedScalarFieldContainer[float]
    names: _containers.RepeatedScalarFieldContainer[str]
    distances: _containers.RepeatedScalarFieldContainer[float]
    vector_dim: int
    vectors: bytes
    def __init__(self, frame: _Optional[int] = ..., stamp_ns: _Optional[int] = ..., boxes: _Optional[_Iterable[float]] = ..., scores: _Optional[_Iterable[float]] = ..., names: _Optional[_Iterable[str]] = ..., distances: _Optional[_Iterable[float]] = ..., vector_dim: _Optional[int] = ..., vectors: _Optional[bytes] = ...) -> None: ...

class TargetPose(_message.Message):
    __slots__ = ("frame", "stamp_ns", "target_id", "bearing_rad", "distance_m", "method")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    TARGET_ID_FIELD_NUMBER: _ClassVar[int]
    BEARING_RAD_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_M_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    frame: int
    stamp_ns: int
    target_id: int
    bearing_rad: float
    distance_m: float
    method: str
    def __init__(self, frame: _Optional[int] = ..., stamp_ns: _Optional[int] = ..., target_id: _Optional[int] = ..., bearing_rad: _Optional[float] = ..., distance_m: _Optional[float] = ..., method: _Optional[str] = ...) -> None: ...

class Candidate(_message.Message):
    __slots__ = ("track_id", "distance", "blacklisted", "face_name")
    TRACK_ID_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    BLACKLISTED_FIELD_NUMBER: _ClassVar[int]
    FACE_NAME_FIELD_NUMBER: _ClassVar[int]
    track_id: int
    distance: float
    blacklisted: bool
    face_name: str
    def __init__(self, track_id: _Optional[int] = ..., distance: _Optional[float] = ..., blacklisted: _Optional[bool] = ..., face_name: _Optional[str] = ...) -> None: ...

class Decision(_message.Message):
    __slots__ = ("frame", "stamp_ns", "target_id", "box", "source", "distance", "threshold", "candidates", "event", "bearing_rad", "distance_m", "pose_method")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    TARGET_ID_FIELD_NUMBER: _ClassVar[int]
    BOX_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_FIELD_NUMBER: _ClassVar[int]
    THRESHOLD_FIELD_NUMBER: _ClassVar[int]
    CANDIDATES_FIELD_NUMBER: _ClassVar[int]
    EVENT_FIELD_NUMBER: _ClassVar[int]
    BEARING_RAD_FIELD_NUMBER: _ClassVar[int]
    DISTANCE_M_FIELD_NUMBER: _ClassVar[int]
    POSE_METHOD_FIELD_NUMBER: _ClassVar[int]
    frame: int
    stamp_ns: int
    target_id: int
    box: _containers.RepeatedScalarFieldContainer[float]
    source: str
    distance: float
    threshold: float
    candidates: _containers.RepeatedCompositeFieldContainer[Candidate]
    event: str
    bearing_rad: float
    distance_m: float
    pose_method: str
    def __init__(self, frame: _Optional[int] = ..., stamp_ns: _Optional[int] = ..., target_id: _Optional[int] = ..., box: _Optional[_Iterable[float]] = ..., source: _Optional[str] = ..., distance: _Optional[float] = ..., threshold: _Optional[float] = ..., candidates: _Optional[_Iterable[_Union[Candidate, _Mapping]]] = ..., event: _Optional[str] = ..., bearing_rad: _Optional[float] = ..., distance_m: _Optional[float] = ..., pose_method: _Optional[str] = ...) -> None: ...

class BlacklistEntry(_message.Message):
    __slots__ = ("track_id", "tenure", "look", "look_compact", "unseen")
    TRACK_ID_FIELD_NUMBER: _ClassVar[int]
    TENURE_FIELD_NUMBER: _ClassVar[int]
    LOOK_FIELD_NUMBER: _ClassVar[int]
    LOOK_COMPACT_FIELD_NUMBER: _ClassVar[int]
    UNSEEN_FIELD_NUMBER: _ClassVar[int]
    track_id: int
    tenure: int
    look: bytes
    look_compact: CompactRows
    unseen: int
    def __init__(self, track_id: _Optional[int] = ..., tenure: _Optional[int] = ..., look: _Optional[bytes] = ..., look_compact: _Optional[_Union[CompactRows, _Mapping]] = ..., unseen: _Optional[int] = ...) -> None: ...

class ReidState(_message.Message):
    __slots__ = ("frame", "stamp_ns", "reason", "selected", "tracked_id", "mu", "var", "mu_d", "var_d", "lambda_d", "n_f", "n_d", "updates", "tenure", "blacklist", "pending_id", "pending_count", "strikes", "head", "head_strikes", "away", "doubt", "probation", "gated", "probation_gated", "leader_id", "leader_count", "rejected", "record_ids", "record_frames")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    SELECTED_FIELD_NUMBER: _ClassVar[int]
    TRACKED_ID_FIELD_NUMBER: _ClassVar[int]
    MU_FIELD_NUMBER: _ClassVar[int]
    VAR_FIELD_NUMBER: _ClassVar[int]
    MU_D_FIELD_NUMBER: _ClassVar[int]
    VAR_D_FIELD_NUMBER: _ClassVar[int]
    LAMBDA_D_FIELD_NUMBER: _ClassVar[int]
    N_F_FIELD_NUMBER: _ClassVar[int]
    N_D_FIELD_NUMBER: _ClassVar[int]
    UPDATES_FIELD_NUMBER: _ClassVar[int]
    TENURE_FIELD_NUMBER: _ClassVar[int]
    BLACKLIST_FIELD_NUMBER: _ClassVar[int]
    PENDING_ID_FIELD_NUMBER: _ClassVar[int]
    PENDING_COUNT_FIELD_NUMBER: _ClassVar[int]
    STRIKES_FIELD_NUMBER: _ClassVar[int]
    HEAD_FIELD_NUMBER: _ClassVar[int]
    HEAD_STRIKES_FIELD_NUMBER: _ClassVar[int]
    AWAY_FIELD_NUMBER: _ClassVar[int]
    DOUBT_FIELD_NUMBER: _ClassVar[int]
    PROBATION_FIELD_NUMBER: _ClassVar[int]
    GATED_FIELD_NUMBER: _ClassVar[int]
    PROBATION_GATED_FIELD_NUMBER: _ClassVar[int]
    LEADER_ID_FIELD_NUMBER: _ClassVar[int]
    LEADER_COUNT_FIELD_NUMBER: _ClassVar[int]
    REJECTED_FIELD_NUMBER: _ClassVar[int]
    RECORD_IDS_FIELD_NUMBER: _ClassVar[int]
    RECORD_FRAMES_FIELD_NUMBER: _ClassVar[int]
    frame: int
    stamp_ns: int
    reason: str
    selected: bool
    tracked_id: int
    mu: bytes
    var: bytes
    mu_d: float
    var_d: float
    lambda_d: float
    n_f: int
    n_d: int
    updates: int
    tenure: int
    blacklist: _containers.RepeatedCompositeFieldContainer[BlacklistEntry]
    pending_id: int
    pending_count: int
    strikes: int
    head: LearnedHead
    head_strikes: int
    away: int
    doubt: int
    probation: int
    gated: _containers.RepeatedScalarFieldContainer[int]
    probation_gated: _containers.RepeatedScalarFieldContainer[int]
    leader_id: int
    leader_count: int
    rejected: _containers.RepeatedScalarFieldContainer[int]
    record_ids: _containers.RepeatedScalarFieldContainer[int]
    record_frames: _containers.RepeatedScalarFieldContainer[int]
    def __init__(self, frame: _Optional[int] = ..., stamp_ns: _Optional[int] = ..., reason: _Optional[str] = ..., selected: _Optional[bool] = ..., tracked_id: _Optional[int] = ..., mu: _Optional[bytes] = ..., var: _Optional[bytes] = ..., mu_d: _Optional[float] = ..., var_d: _Optional[float] = ..., lambda_d: _Optional[float] = ..., n_f: _Optional[int] = ..., n_d: _Optional[int] = ..., updates: _Optional[int] = ..., tenure: _Optional[int] = ..., blacklist: _Optional[_Iterable[_Union[BlacklistEntry, _Mapping]]] = ..., pending_id: _Optional[int] = ..., pending_count: _Optional[int] = ..., strikes: _Optional[int] = ..., head: _Optional[_Union[LearnedHead, _Mapping]] = ..., head_strikes: _Optional[int] = ..., away: _Optional[int] = ..., doubt: _Optional[int] = ..., probation: _Optional[int] = ..., gated: _Optional[_Iterable[int]] = ..., probation_gated: _Optional[_Iterable[int]] = ..., leader_id: _Optional[int] = ..., leader_count: _Optional[int] = ..., rejected: _Optional[_Iterable[int]] = ..., record_ids: _Optional[_Iterable[int]] = ..., record_frames: _Optional[_Iterable[int]] = ...) -> None: ...

class LearnedHead(_message.Message):
    __slots__ = ("dim", "pos_short", "neg_short", "pos_long", "neg_long", "pos_seen", "neg_seen", "weights", "pos_short_compact", "neg_short_compact", "pos_long_compact", "neg_long_compact")
    DIM_FIELD_NUMBER: _ClassVar[int]
    POS_SHORT_FIELD_NUMBER: _ClassVar[int]
    NEG_SHORT_FIELD_NUMBER: _ClassVar[int]
    POS_LONG_FIELD_NUMBER: _ClassVar[int]
    NEG_LONG_FIELD_NUMBER: _ClassVar[int]
    POS_SEEN_FIELD_NUMBER: _ClassVar[int]
    NEG_SEEN_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    POS_SHORT_COMPACT_FIELD_NUMBER: _ClassVar[int]
    NEG_SHORT_COMPACT_FIELD_NUMBER: _ClassVar[int]
    POS_LONG_COMPACT_FIELD_NUMBER: _ClassVar[int]
    NEG_LONG_COMPACT_FIELD_NUMBER: _ClassVar[int]
    dim: int
    pos_short: bytes
    neg_short: bytes
    pos_long: bytes
    neg_long: bytes
    pos_seen: int
    neg_seen: int
    weights: bytes
    pos_short_compact: CompactRows
    neg_short_compact: CompactRows
    pos_long_compact: CompactRows
    neg_long_compact: CompactRows
    def __init__(self, dim: _Optional[int] = ..., pos_short: _Optional[bytes] = ..., neg_short: _Optional[bytes] = ..., pos_long: _Optional[bytes] = ..., neg_long: _Optional[bytes] = ..., pos_seen: _Optional[int] = ..., neg_seen: _Optional[int] = ..., weights: _Optional[bytes] = ..., pos_short_compact: _Optional[_Union[CompactRows, _Mapping]] = ..., neg_short_compact: _Optional[_Union[CompactRows, _Mapping]] = ..., pos_long_compact: _Optional[_Union[CompactRows, _Mapping]] = ..., neg_long_compact: _Optional[_Union[CompactRows, _Mapping]] = ...) -> None: ...

class DroppedFrame(_message.Message):
    __slots__ = ("frame", "stamp_ns", "queue_size", "cause")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    QUEUE_SIZE_FIELD_NUMBER: _ClassVar[int]
    CAUSE_FIELD_NUMBER: _ClassVar[int]
    frame: int
    stamp_ns: int
    queue_size: int
    cause: str
    def __init__(self, frame: _Optional[int] = ..., stamp_ns: _Optional[int] = ..., queue_size: _Optional[int] = ..., cause: _Optional[str] = ...) -> None: ...

class TargetSwitch(_message.Message):
    __slots__ = ("frame", "stamp_ns", "target", "origin")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    TARGET_FIELD_NUMBER: _ClassVar[int]
    ORIGIN_FIELD_NUMBER: _ClassVar[int]
    frame: int
    stamp_ns: int
    target: str
    origin: str
    def __init__(self, frame: _Optional[int] = ..., stamp_ns: _Optional[int] = ..., target: _Optional[str] = ..., origin: _Optional[str] = ...) -> None: ...

class WeightSwap(_message.Message):
    __slots__ = ("frame", "stamp_ns", "weights_sha256", "attachment", "round", "steps", "loss", "targets", "distractors", "trained_until", "mu", "var", "mu_d", "var_d", "lambda_d", "looks")
    FRAME_FIELD_NUMBER: _ClassVar[int]
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_SHA256_FIELD_NUMBER: _ClassVar[int]
    ATTACHMENT_FIELD_NUMBER: _ClassVar[int]
    ROUND_FIELD_NUMBER: _ClassVar[int]
    STEPS_FIELD_NUMBER: _ClassVar[int]
    LOSS_FIELD_NUMBER: _ClassVar[int]
    TARGETS_FIELD_NUMBER: _ClassVar[int]
    DISTRACTORS_FIELD_NUMBER: _ClassVar[int]
    TRAINED_UNTIL_FIELD_NUMBER: _ClassVar[int]
    MU_FIELD_NUMBER: _ClassVar[int]
    VAR_FIELD_NUMBER: _ClassVar[int]
    MU_D_FIELD_NUMBER: _ClassVar[int]
    VAR_D_FIELD_NUMBER: _ClassVar[int]
    LAMBDA_D_FIELD_NUMBER: _ClassVar[int]
    LOOKS_FIELD_NUMBER: _ClassVar[int]
    frame: int
    stamp_ns: int
    weights_sha256: str
    attachment: str
    round: int
    steps: int
    loss: float
    targets: int
    distractors: int
    trained_until: int
    mu: bytes
    var: bytes
    mu_d: float
    var_d: float
    lambda_d: float
    looks: _containers.RepeatedCompositeFieldContainer[DistractorLook]
    def __init__(self, frame: _Optional[int] = ..., stamp_ns: _Optional[int] = ..., weights_sha256: _Optional[str] = ..., attachment: _Optional[str] = ..., round: _Optional[int] = ..., steps: _Optional[int] = ..., loss: _Optional[float] = ..., targets: _Optional[int] = ..., distractors: _Optional[int] = ..., trained_until: _Optional[int] = ..., mu: _Optional[bytes] = ..., var: _Optional[bytes] = ..., mu_d: _Optional[float] = ..., var_d: _Optional[float] = ..., lambda_d: _Optional[float] = ..., looks: _Optional[_Iterable[_Union[DistractorLook, _Mapping]]] = ...) -> None: ...

class DistractorLook(_message.Message):
    __slots__ = ("track_id", "look")
    TRACK_ID_FIELD_NUMBER: _ClassVar[int]
    LOOK_FIELD_NUMBER: _ClassVar[int]
    track_id: int
    look: bytes
    def __init__(self, track_id: _Optional[int] = ..., look: _Optional[bytes] = ...) -> None: ...
