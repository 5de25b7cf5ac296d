"""CARPE-ID re-identifier (Rollo et al., Algorithm 1, eqs. 1-6) with face evidence (Kuroiwa et al.).

A step is a pure function of (state, this frame's tracks + embeddings + face evidence, config):
no wall clock, no RNG, no hidden cache. The whole memory is one `ReidState` value, so it can be
snapshotted, logged, restored and compared; replaying the same inputs gives the same states.

Precedence of identity evidence, highest first (see README, "Face and appearance disagree"):
  1. a recognised target face inside a person box (eqs. 5-8 of Kuroiwa et al.),
  2. the stored MOT ID of the target (Algorithm 1, lines 9-11),
  3. CARPE-ID re-identification: the non-blacklisted track nearest to the target model, below lambda_d,
     passing over the tracks known to be someone else (reid.known_other_frames); or, blacklisted or known
     or not, the track both models have put first for reid.leader_frames frames in a row.

The learned head (`carpe.reid.head`, `ReidState.head`) has a say in 2 and 3: it lets go of a kept ID it
scores low, vetoes candidates it scores low, confirms at once what both models are sure of, and alone
re-identifies before the statistics' warm-up. It learns after the decision, so every frame is scored by a
head that has not seen it. A re-identified ID is on probation for its first frames (reid.probation_frames):
reported, never learnt from, and rejected (blacklisted) the moment the head's evidence for it does not hold.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from carpe.boxes import box_iou, iou_matrix
from carpe.config import ReidConfig
from carpe.errors import InputError
from carpe.reid import compact, maths
from carpe.reid import head as learned
from carpe.reid.head import EMPTY_HEAD, HeadState
from carpe.swap import Recalibration
from carpe.types import Candidate, DecisionSource


def _field(kind: str, default: Any, later: bool = False) -> Any:
    """A ReidState field and how it travels: `kind` is one of STATE_KINDS; `later` marks a field added after
    sessions were first recorded (absent from their snapshots)."""
    return field(default=default, metadata={"kind": kind, "later": later})


def _floats(value: Any) -> np.ndarray:
    return _readonly(np.asarray(value, dtype=np.float64))


# How each kind of ReidState field is written to and read from JSON (to_dict / from_dict); recorder.codec reads
# the same kinds for the session file, so a new field is written everywhere or the codec refuses it.
_TO_JSON: dict[str, Any] = {
    "int": lambda v: v,
    "float": lambda v: v,
    "optional_int": lambda v: v,
    "optional_float": lambda v: v,
    "vector": lambda v: None if v is None else v.tolist(),
    "blacklist": lambda v: [list(item) for item in v],
    "looks": lambda v: [look.tolist() for look in v],
    "unseen": list,
    "ids": list,
    "head": lambda v: v.to_dict(),
}
_FROM_JSON: dict[str, Any] = {
    "int": int,
    "float": float,
    "optional_int": lambda v: None if v is None else int(v),
    "optional_float": lambda v: None if v is None else float(v),
    "vector": lambda v: None if v is None else _floats(v),
    "blacklist": lambda v: tuple((int(a), int(b)) for a, b in v),
    "looks": lambda v: tuple(_floats(look) for look in v),
    "unseen": lambda v: tuple(int(n) for n in v),
    "ids": lambda v: tuple(int(n) for n in v),
    "head": HeadState.from_dict,
}
STATE_KINDS = tuple(_TO_JSON)


@dataclass(frozen=True, eq=False)
class ReidState:
    """Everything CARPE-ID remembers between frames.

    `var` is what Algorithm 1 calls sigma: line 22 computes a variance and line 24 smooths it, so we
    name it for what it holds; eq. (1) then divides by sqrt(var) (config `distance_scale`).
    Blacklist entries carry the "tenure" (the count of identity changes) in which they were added, so
    that the entries gathered while following a wrong person can be forgotten when that is found out.
    """

    tracked_id: int | None = _field("optional_int", None)
    mu: np.ndarray | None = _field("vector", None)  # D float64, target model mean
    var: np.ndarray | None = _field("vector", None)  # D float64, target model variance (the paper's sigma)
    mu_d: float = _field("float", 0.0)  # mean of the target's statistical distances
    var_d: float = _field("float", 0.0)  # variance of the target's statistical distances (the paper's sigma_d)
    lambda_d: float | None = _field("optional_float", None)  # adaptive threshold, None before the first update
    n_f: int = _field("int", 0)  # DEMA update counter for mu / var, capped at n_max
    n_d: int = _field("int", 0)  # DEMA update counter for mu_d / var_d, capped at n_max
    updates: int = _field("int", 0)  # target-model updates so far (for the warm-up gap)
    tenure: int = _field("int", 0)  # incremented whenever the followed identity is replaced or dropped
    blacklist: tuple[tuple[int, int], ...] = _field("blacklist", ())  # (track id, tenure it was added in), by id
    # unit appearance vector of each blacklisted ID as last seen beside the target (aligned with blacklist)
    blacklist_looks: tuple[np.ndarray, ...] = _field("looks", ())
    # frames since each blacklisted ID was last in view (aligned with blacklist; () or a shorter tuple in states
    # made before it: 0), so that an ID the tracker has dropped for good is forgotten (reid.blacklist_forget_frames)
    blacklist_unseen: tuple[int, ...] = _field("unseen", (), later=True)
    pending_id: int | None = _field("optional_int", None)  # candidate waiting for confirmation (confirm_frames > 1)
    pending_count: int = _field("int", 0)
    strikes: int = _field("int", 0)  # consecutive frames the kept target was above the drop gate
    head: HeadState = _field("head", EMPTY_HEAD, later=True)  # the learned target model (carpe/reid/head.py)
    head_strikes: int = _field("int", 0, later=True)  # consecutive frames the kept target scored below reid.head_drop
    # frames since the target was last followed (decided by face, kept ID or re-identification): how long it has
    # been away, which raises the evidence re-identification needs (`_frames_needed`)
    away: int = _field("int", 0, later=True)
    # consecutive frames the kept ID has been held in doubt, not reported (`_keep_verdict`)
    doubt: int = _field("int", 0, later=True)
    # frames the re-identified ID has left on probation (reid.probation_frames; 0: trusted), see `_keep_verdict`
    probation: int = _field("int", 0, later=True)
    # the last GATE_MEMORY IDs the drop gate let go, oldest first: the head alone takes one back only on a frame
    # that vouches for it (reid.gate_memory, `_propose`)
    gated: tuple[int, ...] = _field("ids", (), later=True)
    # those of `gated` it let go while they were on probation, oldest first: not taken back by the statistics'
    # clear winner either (reid.probation_gate_memory, `_statistical_choice`)
    probation_gated: tuple[int, ...] = _field("ids", (), later=True)
    # the track both models have put first in every frame since the target went missing, and for how many frames
    # in a row (reid.leader_frames, `_count_leader`)
    leader_id: int | None = _field("optional_int", None, later=True)
    leader_count: int = _field("int", 0, later=True)
    # the blacklisted IDs that were rejected on probation, by id: the head never un-blocks them
    # (reid.rejected_stay_blocked, `_blocked_candidates`); always a part of the blacklist
    rejected: tuple[int, ...] = _field("ids", (), later=True)
    # each track's record while it stays in view touching nobody's box (so that the tracker cannot have handed its
    # ID to someone else): the frames in a row the head has scored it below head_accept, by id (record_ids
    # ascending, record_frames aligned; a track with no such frame has no entry). At reid.known_other_frames the
    # count stops: the track is known to be someone else (`_known_others`, `_keep_records`)
    record_ids: tuple[int, ...] = _field("ids", (), later=True)
    record_frames: tuple[int, ...] = _field("ids", (), later=True)

    @property
    def blacklisted_ids(self) -> frozenset[int]:
        return frozenset(track_id for track_id, _ in self.blacklist)

    @property
    def warm(self) -> bool:
        return self.lambda_d is not None

    @property
    def unseen_counts(self) -> tuple[int, ...]:
        """`blacklist_unseen` aligned with the blacklist: a state made before the counts has each entry at 0."""
        if len(self.blacklist_unseen) == len(self.blacklist):
            return self.blacklist_unseen
        return (0,) * len(self.blacklist)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable snapshot; floats survive a JSON round trip exactly."""
        values = {name: _TO_JSON[kind](getattr(self, name)) for name, kind in STATE_FIELD_KINDS.items()}
        values["blacklist_unseen"] = list(self.unseen_counts)  # so equality ignores a state made before the counts
        return values

    @staticmethod
    def from_dict(values: dict[str, Any]) -> ReidState:
        """The state of a `to_dict()` snapshot; a field added after a snapshot was written takes its default."""
        changes = {}
        for item in dataclasses.fields(ReidState):
            if item.name in values or not item.metadata["later"]:
                changes[item.name] = _FROM_JSON[item.metadata["kind"]](values[item.name])
        return ReidState(**changes)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ReidState):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]


STATE_FIELD_KINDS: dict[str, str] = {item.name: item.metadata["kind"] for item in dataclasses.fields(ReidState)}
_STATE_FIELDS = frozenset(STATE_FIELD_KINDS)


def replace(state: ReidState, **changes: Any) -> ReidState:
    """`dataclasses.replace` for ReidState, without its per-call field introspection (a replay calls it a
    few times a frame). ReidState has no __post_init__, so copying the fields is all replace does."""
    unknown = changes.keys() - _STATE_FIELDS
    if unknown:
        raise TypeError(f"ReidState has no field(s) {sorted(unknown)}")
    new = object.__new__(ReidState)
    new.__dict__.update(state.__dict__)
    new.__dict__.update(changes)
    return new


def _readonly(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


# A blacklist entry as the rules edit it: track id -> (tenure it was added in, look, frames unseen)
_Entries = dict[int, tuple[int, np.ndarray, int]]


def _entries(state: ReidState) -> _Entries:
    """The blacklist as one dict."""
    return {
        track_id: (tenure, look, unseen)
        for (track_id, tenure), look, unseen in zip(
            state.blacklist, state.blacklist_looks, state.unseen_counts, strict=True
        )
    }


def _with_entries(state: ReidState, entries: _Entries) -> ReidState:
    """`state` with this blacklist, by id (the order every snapshot and replay keeps); `rejected` keeps the IDs
    still on it."""
    ordered = sorted(entries.items())
    return replace(
        state,
        rejected=tuple(track_id for track_id in state.rejected if track_id in entries),
        blacklist=tuple((track_id, tenure) for track_id, (tenure, _, _) in ordered),
        blacklist_looks=tuple(look for _, (_, look, _) in ordered),
        blacklist_unseen=tuple(unseen for _, (_, _, unseen) in ordered),
    )


@dataclass(frozen=True)
class FaceEvidence:
    """What face recognition says about this frame's tracks (computed by `carpe.fusion`)."""

    target_track: int | None = None  # the track whose box holds the recognised target face
    other_tracks: tuple[int, ...] = ()  # tracks whose box holds another enrolled person's face
    face_names: dict[int, str] = field(default_factory=dict)  # track id -> recognised name


@dataclass(frozen=True)
class ReidOutcome:
    """The re-identifier's answer for one frame (the pipeline turns it into a `Decision`)."""

    target_id: int | None
    source: DecisionSource
    distance: float | None  # the target's eq. (1) distance to the model before this frame's update
    threshold: float | None  # lambda_d in force when the decision was taken
    candidates: tuple[Candidate, ...]
    event: str = ""  # "", "init", "kept", "reid", "face", "face-switch", "drop", "reject", "pending", "doubt"


@dataclass(frozen=True)
class HeadView:
    """The learned head's scores of one frame's tracks, or no say (`scores` None: the head is off or has not
    seen both labels yet). With no say every test below is False: the head neither vetoes, drops, doubts nor
    confirms."""

    ids: list[int]
    scores: np.ndarray | None

    @property
    def has_say(self) -> bool:
        return self.scores is not None

    def score(self, track_id: int) -> float:
        assert self.scores is not None, "the head has no say"
        return float(self.scores[self.ids.index(track_id)])

    def below(self, track_id: int, level: float) -> bool:
        """The head has a say and scores the track below `level` (a veto, a drop strike, a doubt)."""
        return self.scores is not None and self.score(track_id) < level

    def sure(self, track_id: int, strong: float, margin: float) -> bool:
        """The head scores the track >= `strong`, by `margin` over every other track in view (0 when alone)."""
        if self.scores is None:
            return False
        score = self.score(track_id)
        others = [float(v) for t, v in zip(self.ids, self.scores, strict=True) if t != track_id]
        return score >= strong and score - max(others, default=0.0) >= margin

    def leads(self, track_id: int, level: float, among: list[int], by: float = 0.0) -> bool:
        """The track scores >= `level` and more than `by` above every other track of `among`."""
        if self.scores is None:
            return False
        score = self.score(track_id)
        return score >= level and all(score > self.score(t) + by for t in among if t != track_id)


@dataclass(frozen=True)
class _FrameView:
    """One frame as the rules read it (built once per step by `CarpeId._view`)."""

    ids: list[int]  # ascending, the Tracks order
    row: dict[int, int]  # track id -> row of vectors, boxes and dists
    boxes: np.ndarray
    vectors: np.ndarray
    dists: np.ndarray  # eq. (1) distance of each track to the target model (inf before it exists)
    head: HeadView
    head_units: np.ndarray | None  # float32 unit rows the head scores and learns from (None: the head is off)
    units: _Units  # float64 unit rows for the blacklist's looks, made on demand


@dataclass(frozen=True)
class Identity:
    """Who a rule says the target is this frame (None: nobody), on what evidence, and the event it logs."""

    target: int | None
    source: DecisionSource
    event: str = ""
    holding: bool = False  # the kept ID is held but not reported (in doubt): no re-identification this frame


NOBODY = Identity(None, "none")
# Frames in a row a kept ID may be held in doubt before it is let go (the head's own drop, below head_drop for
# head_drop_frames, usually comes first).
DOUBT_LIMIT = 10
# The IDs the drop gate let go that ReidState.gated remembers (reid.gate_memory): a few a minute on a busy scene,
# each of them gone from view within seconds or taken back; a fixed bound keeps an hour's state flat.
GATE_MEMORY = 16


@dataclass(frozen=True)
class KeepVerdict:
    """Whether the kept MOT ID is let go (`drop`) or rejected (`reject`: let go and blacklisted, a re-identification
    that failed its probation), and the counts that carry over to the next frame: strikes, the frames in a row it
    has been held in doubt (0: it is reported) and the frames of probation left (0: trusted)."""

    drop: bool
    strikes: int
    head_strikes: int
    doubt: int
    reject: bool = False
    probation: int = 0


@dataclass(frozen=True)
class Blocking:
    """The blacklisted IDs of a frame that re-identification may not adopt (`blocked`), and those the head
    un-blocked (`unblocked`: both models call them the target, but they are known distractors)."""

    blocked: frozenset[int]
    unblocked: frozenset[int] = frozenset()


@dataclass(frozen=True)
class Proposal:
    """Re-identification's candidate of one frame (None: nobody), its eq. (1) distance (None: not finite) and
    whether it may be confirmed at once (both models agree on it with a margin)."""

    chosen: int | None
    distance: float | None
    instant: bool


NO_FACES = FaceEvidence()


class CarpeId:
    """Algorithm 1 as `step(state, ids, boxes, vectors, faces) -> (state, outcome)`."""

    def __init__(self, config: ReidConfig) -> None:
        self.config = config  # its values were checked against their domains when it was built (carpe.config)

    # -- public API ---------------------------------------------------------------------------------

    @staticmethod
    def select(state: ReidState, track_id: int) -> ReidState:
        """The user picks a MOT ID to follow (Algorithm 1's input `tracking_id`)."""
        return replace(
            state,
            tracked_id=int(track_id),
            pending_id=None,
            pending_count=0,
            strikes=0,
            head_strikes=0,
            probation=0,
            record_ids=(),  # the records were kept against the target picked before
            record_frames=(),
        )

    @staticmethod
    def recalibrate(state: ReidState, recalibration: Recalibration) -> ReidState:
        """The state under new extractor weights (a `WeightSwap`): the target model, the threshold statistics
        and the looks of the blacklisted IDs the trainer saw are replaced by their re-estimates in the new
        embedding space. Who is followed, the blacklist itself and the update counters are kept. Before the
        target model exists there is nothing to re-calibrate."""
        if state.mu is None:
            return state
        if recalibration.mu.shape != state.mu.shape:
            raise ValueError(f"recalibration: dimension {recalibration.mu.shape} != the model's {state.mu.shape}")
        new_looks = dict(recalibration.looks)
        looks = tuple(
            _readonly(np.array(new_looks[track_id])) if track_id in new_looks else look
            for (track_id, _), look in zip(state.blacklist, state.blacklist_looks, strict=True)
        )
        return replace(
            state,
            mu=_readonly(np.array(recalibration.mu)),
            var=_readonly(np.array(recalibration.var)),
            mu_d=float(recalibration.mu_d),
            var_d=float(recalibration.var_d),
            lambda_d=float(recalibration.lambda_d),
            blacklist_looks=looks,
            strikes=0,
            pending_id=None,
            pending_count=0,
            # the head's samples are embeddings of the old weights: it starts again in the new space
            head=EMPTY_HEAD,
            head_strikes=0,
        )

    def needs(self, state: ReidState, ids: np.ndarray, frame_index: int, face_target: int | None = None) -> np.ndarray:
        """Which of a frame's tracks (`ids`) the next step can use an embedding of, from the state before it: a
        bool mask (reid.embed_others_every = N). With compare_everyone, every track while a candidate waits (it is
        compared with everyone in view before it is adopted); with vouch_others, every track while the drop gate
        counts against the kept ID (strikes > 0), so that a frame may vouch for it (`_vouched`). While the target
        is kept in view with no candidate waiting and nothing against it: the
        target, the track a recognised target face is on, and each other track every N frames. While the target is
        missing, every track (with embed_blacklisted; without it, the blacklisted ones every N frames, which is
        when a blacklisted ID can show that it no longer holds its distractor). Otherwise every candidate (each
        track not blacklisted) every frame. "MOT only" (enabled = False) never re-identifies: it needs the kept
        track alone."""
        every = self.config.embed_others_every
        tracked = state.tracked_id
        if not self.config.enabled:
            return (ids == tracked) | (ids == face_target) if face_target is not None else ids == tracked
        if every <= 0:
            return np.ones(len(ids), dtype=bool)
        if (state.pending_id is not None or state.probation > 0) and self.config.compare_everyone:
            return np.ones(len(ids), dtype=bool)  # a waiting candidate or one on probation is compared with everyone
        kept_in_view = bool(np.any(ids == tracked))
        if state.strikes > 0 and self.config.vouch_others > 0 and kept_in_view:
            return np.ones(len(ids), dtype=bool)  # the drop gate counts against the kept ID: everyone may vouch
        if self.config.embed_blacklisted and (tracked is None or not kept_in_view):
            return np.ones(len(ids), dtype=bool)  # the target is missing: everyone may be it, blacklisted or not
        mask = (ids + frame_index) % every == 0
        if tracked is None or state.pending_id is not None or not kept_in_view:
            mask |= ~np.isin(ids, list(state.blacklisted_ids))
        for track_id in (tracked, state.pending_id, face_target):
            if track_id is not None:
                mask |= ids == track_id
        return mask

    def distances(self, state: ReidState, vectors: np.ndarray) -> np.ndarray:
        """Eq. (1) distance of each row of `vectors` to the target model (inf before the model exists)."""
        if state.mu is None or len(vectors) == 0:
            return np.full(len(vectors), np.inf)
        return maths.statistical_distances(vectors, state.mu, self._scale(state.var), self.config.sigma_floor)

    def step(
        self,
        state: ReidState,
        ids: np.ndarray,
        boxes: np.ndarray,
        vectors: np.ndarray,
        faces: FaceEvidence = NO_FACES,
    ) -> tuple[ReidState, ReidOutcome]:
        """One frame of Algorithm 1. `ids` ascending (Tracks order); `vectors[i]` belongs to `ids[i]`.

        The rules, in order: who is the target by face or by the kept ID (`_identify`), else the track that has
        led both models for leader_frames frames (`_count_leader`), else whom re-identification adopts
        (`_reacquire`, passing over the known others), then what this frame teaches (`_learn_from`) and each
        track's record (`_keep_records`)."""
        if self.config.compact_embeddings:  # idempotent: rows the pipeline rounded stay as they are
            vectors = compact.round_rows(vectors)
        view = self._view(state, ids, boxes, vectors)
        threshold_used = state.lambda_d
        state, found = self._identify(state, view, faces)
        blocking = self._blocked_candidates(state, view)
        blocked = blocking.blocked
        min_dist: float | None = None
        if found.target is None and not found.holding:
            state, leader = self._count_leader(state, view, faces.other_tracks)
            if leader is not None:
                state, found, min_dist = self._adopt_leader(state, view, leader)
            else:
                excluded = blocked | set(faces.other_tracks) | self._known_others(state)
                state, found, min_dist = self._reacquire(state, view, excluded, found, blocking.unblocked)
        elif state.leader_id is not None:  # the target is back: the count starts again at its next absence
            state = replace(state, leader_id=None, leader_count=0)
        distance = None
        if found.target is not None and state.mu is not None:
            distance = float(view.dists[view.row[found.target]])
        candidates = tuple(
            Candidate(
                track_id=track_id,
                distance=None if not math.isfinite(view.dists[i]) else float(view.dists[i]),
                blacklisted=track_id in blocked,
                face_name=faces.face_names.get(track_id),
            )
            for i, track_id in enumerate(view.ids)
            if track_id != found.target
        )
        if found.target is not None:
            state = self._learn_from(state, view, found, distance, threshold_used, min_dist)
        state = replace(state, away=0 if found.target is not None else state.away + 1)
        if self.config.known_other_frames > 0:
            state = self._keep_records(state, view, found.target)
        if self.config.blacklist_forget_frames > 0 and state.blacklist:
            state = self._forget_gone(state, view.ids)
        return state, ReidOutcome(found.target, found.source, distance, threshold_used, candidates, found.event)

    def _view(self, state: ReidState, ids: np.ndarray, boxes: np.ndarray, vectors: np.ndarray) -> _FrameView:
        """This frame as the rules read it: the tracks, their eq. (1) distances and the head's say."""
        cfg = self.config
        id_list = [int(i) for i in ids]
        if len(vectors) and not np.all(np.isfinite(vectors)):
            bad = [id_list[i] for i in range(len(id_list)) if not np.all(np.isfinite(vectors[i]))]
            raise InputError(f"re-identifier: non-finite embedding for track(s) {bad}")
        # the learned head's score of every track, from the head before this frame's learning
        head_on = cfg.enabled and cfg.head
        head_units = learned.unit_rows(vectors) if head_on and id_list else None
        if head_units is not None and cfg.compact_embeddings:  # what the head remembers is compact too
            head_units = compact.round_rows(head_units)
        scores = None  # no say: the head is off, or has not seen both labels yet
        if head_on and state.head.fitted:
            scores = learned.scores(state.head, head_units) if head_units is not None else np.zeros(0)
        return _FrameView(
            ids=id_list,
            row={track_id: index for index, track_id in enumerate(id_list)},
            boxes=boxes,
            vectors=vectors,
            dists=self.distances(state, vectors),
            head=HeadView(id_list, scores),
            head_units=head_units,
            # each track's unit vector, made when a blacklist check first needs it (compact: so are the looks kept)
            units=_Units(vectors, cfg.compact_embeddings),
        )

    # -- rule 1 and 2: the face, then the kept MOT ID ---------------------------------------------------

    def _identify(self, state: ReidState, view: _FrameView, faces: FaceEvidence) -> tuple[ReidState, Identity]:
        """A recognised target face decides (Kuroiwa et al., eqs. 5-8); else the stored MOT ID (lines 9-11),
        unless it now holds another enrolled person's face or `_keep_verdict` lets it go."""
        if faces.target_track is not None and faces.target_track in view.row:
            return self._follow_face(state, view, faces.target_track)
        tracked = state.tracked_id
        if tracked is None or tracked not in view.row:
            return state, NOBODY
        if tracked in faces.other_tracks:
            return self._drop(state), Identity(None, "none", "drop")
        if state.mu is None:
            return state, Identity(tracked, "mot", "init")
        verdict = self._keep_verdict(state, view, tracked)
        if verdict.reject:
            return self._reject(state, view, tracked), Identity(None, "none", "reject")
        if verdict.drop:
            if self.config.gate_memory and verdict.strikes >= self.config.drop_frames:  # the drop gate let it go
                state = self._remember_gated(state, tracked)
            return self._drop(state), Identity(None, "none", "drop")
        state = replace(
            state,
            strikes=verdict.strikes,
            head_strikes=verdict.head_strikes,
            doubt=verdict.doubt,
            probation=verdict.probation,
        )
        if verdict.doubt:  # held, not reported: the tracker may have handed the ID to someone else
            return state, Identity(None, "none", "doubt", holding=True)
        return state, Identity(tracked, "mot", "kept")

    @staticmethod
    def _remember_gated(state: ReidState, tracked: int) -> ReidState:
        """gate_memory: the drop gate lets `tracked` go; it joins the newest end of `gated`, and of
        `probation_gated` when it was on probation (else it leaves that memory: this time it had been trusted)."""
        gated = (*[t for t in state.gated if t != tracked], tracked)[-GATE_MEMORY:]
        on_probation = [t for t in state.probation_gated if t != tracked and t in gated]
        if state.probation > 0:
            on_probation.append(tracked)
        return replace(state, gated=gated, probation_gated=tuple(on_probation))

    def _follow_face(self, state: ReidState, view: _FrameView, target: int) -> tuple[ReidState, Identity]:
        """The face names the target. If it contradicts the followed ID, what was learnt under that ID (its
        blacklist) is suspect, and the old ID is someone else if it is still in view."""
        event = "face"
        if state.tracked_id is not None and state.tracked_id != target:
            old = view.row.get(state.tracked_id)
            state = self._new_tenure(state, None if old is None else view.vectors[old])
            event = "face-switch"
        state = replace(state, tracked_id=target, pending_id=None, pending_count=0, strikes=0, probation=0)
        return self._unblacklist(state, target), Identity(target, "face", event)

    def _keep_verdict(self, state: ReidState, view: _FrameView, tracked: int) -> KeepVerdict:
        """Whether the kept ID still holds the target, and whether it is reported. Documented additions let it go:
        - the statistics: its distance above drop_gate * lambda_d for drop_frames frames in a row (armed after
          the warm-up: a lambda_d from a few distances is too tight to drop on), a frame that vouches for it
          (`_vouched`: the head sure of it, the statistics' nearest of several) counting as no strike;
        - the head's hand-over test: it scores the kept ID below head_drop for head_drop_frames frames;
        - the head's switch test: the kept ID in doubt (below head_accept) while another track is the target
          to both models (`_sure_rival`);
        - doubt held too long: with hold_doubted, a kept ID the head scores below head_accept (the level
          re-identification asks of a candidate) is held without being reported, and let go after DOUBT_LIMIT
          such frames in a row. Reporting asks what adopting asks; letting go (head_drop, lower) asks more:
          hysteresis.
        And on probation (the first probation_frames frames after a re-identification, in which nothing is
        learnt from it) an ID that someone else in view outscores on the head by probation_head_band, or that
        the statistics' rival beats (`_probation_rival`), or that the head scores below
        head_drop, is rejected: the evidence that adopted it did not hold, and it is taken for someone else
        (`_reject`). A stranger adopted on a lucky frame is found out before the models learn him. After the first
        probation_head_frames frames the head's low score must last head_drop_frames frames, as for a kept ID:
        an ID the head has held for several frames is not blacklisted on one poor crop."""
        cfg = self.config
        armed = cfg.drop_gate > 0 and self._warm(state)
        gate = cfg.drop_gate * state.lambda_d if armed else math.inf
        far = view.dists[view.row[tracked]] > gate
        strikes = state.strikes + 1 if far and not self._vouched(view, tracked) else 0
        head_strikes = state.head_strikes + 1 if view.head.below(tracked, cfg.head_drop) else 0
        switch = (
            cfg.head_switch and view.head.below(tracked, cfg.head_accept) and self._sure_rival(state, view, tracked)
        )
        doubted = cfg.hold_doubted and view.head.below(tracked, cfg.head_accept)
        doubt = state.doubt + 1 if doubted else 0
        head_dropped = 0 < cfg.head_drop_frames <= head_strikes
        drop = strikes >= cfg.drop_frames or head_dropped or switch or doubt > DOUBT_LIMIT
        # on probation: rejected when a rival in view is as likely, or when the head scores it below head_drop (in
        # the first probation_head_frames frames at once, later as a kept ID is let go)
        first_frames = (
            cfg.probation_head_frames == 0 or state.probation > cfg.probation_frames - cfg.probation_head_frames
        )
        low = view.head.below(tracked, cfg.head_drop) and (first_frames or head_dropped)
        reject = state.probation > 0 and (self._probation_rival(view, tracked) or low)
        return KeepVerdict(drop, strikes, head_strikes, doubt, reject, max(state.probation - 1, 0))

    def _vouched(self, view: _FrameView, tracked: int) -> bool:
        """vouch_others: this frame speaks for the kept ID against the drop gate. The head is sure of it and the
        statistics put it nearer than each of at least vouch_others other tracks compared this frame (those
        embedded): its look has moved from the statistical model, but it is still everybody's best on both."""
        cfg = self.config
        if cfg.vouch_others <= 0 or not self._head_sure(view, tracked):
            return False
        nearest, own, second = _nearest(view, frozenset())
        compared = sum(1 for t, d in zip(view.ids, view.dists, strict=True) if t != tracked and math.isfinite(d))
        return nearest == tracked and own < second and compared >= cfg.vouch_others

    def _probation_rival(self, view: _FrameView, tracked: int) -> bool:
        """Someone else in this frame's view is at least as likely the target as the ID on probation: the head
        (with a say) scores them probation_head_band or more above it, or the statistics put them nearer, below
        probation_rival_ratio times the ID's own distance, while the head scores them no more than
        probation_rival_band below it (either model prefers them, and the other does not clearly disagree)."""
        cfg = self.config
        if view.head.has_say and not view.head.leads(tracked, -math.inf, view.ids, -cfg.probation_head_band):
            return True
        if cfg.probation_rival_ratio <= 0:
            return False
        near = cfg.probation_rival_ratio * float(view.dists[view.row[tracked]])
        band = view.head.score(tracked) - cfg.probation_rival_band if view.head.has_say else -math.inf
        return any(
            t != tracked and float(view.dists[i]) < near and not view.head.below(t, band)
            for i, t in enumerate(view.ids)
        )

    def _sure_rival(self, state: ReidState, view: _FrameView, tracked: int) -> bool:
        """Another track of this frame's view than `tracked` that both models call the target: below lambda_d
        (after the warm-up) and the head sure of it."""
        if not self._warm(state):
            return False
        assert state.lambda_d is not None
        return any(
            t != tracked and view.dists[i] < state.lambda_d and self._head_sure(view, t) for i, t in enumerate(view.ids)
        )

    # -- rule 3: re-identification (lines 12-19) ----------------------------------------------------------

    def _blocked_candidates(self, state: ReidState, view: _FrameView) -> Blocking:
        """The blacklisted IDs that may not be re-identified this frame (after rules 1-2, which may have changed
        the blacklist): those still showing their distractor's look (`_blocked`), except, with head_unblocks,
        one both models call the target (below lambda_d, the head sure): a tracker that hands a distractor's ID
        to the target between look-alikes can fool the look check. Those are returned apart (`unblocked`). With
        rejected_stay_blocked, an ID rejected on probation is not un-blocked so: the head's sure frames adopted
        it, and JPEG pets 17's look-alike was taken back that way 48 frames after his rejection."""
        cfg = self.config
        blocked = self._blocked(state, view.ids, view.units)
        if not (blocked and view.head.has_say and cfg.head_unblocks and self._warm(state)):
            return Blocking(blocked)
        assert state.lambda_d is not None
        rejected = frozenset(state.rejected) if cfg.rejected_stay_blocked else frozenset()
        still = frozenset(
            t
            for t in blocked
            if t not in view.row
            or t in rejected
            or not (view.dists[view.row[t]] < state.lambda_d and self._head_sure(view, t))
        )
        return Blocking(still, blocked - still)

    def _warm(self, state: ReidState) -> bool:
        """The statistical model has had its warm-up: it may re-identify."""
        return state.warm and state.updates >= self.config.warmup_updates

    def _reacquire(
        self,
        state: ReidState,
        view: _FrameView,
        blocked: frozenset[int] | set[int],
        found: Identity,
        unblocked: frozenset[int] = frozenset(),
    ) -> tuple[ReidState, Identity, float | None]:
        """Re-identification when the target is not in view under its ID: after the warm-up, or before it when
        the head may re-identify alone, or, while the head has no say yet, the statistics' clear winner
        (`_cold_choice`). Returns the state, who was adopted (or `found`, maybe with "pending"),
        and the statistics' min_dist (for the paper's threshold update). `unblocked`: the blacklisted IDs the
        head un-blocked this frame (`_blocked_candidates`)."""
        cfg = self.config
        warm = self._warm(state)
        early = view.head.has_say and cfg.head_alone  # the head may re-identify before the warm-up
        cold = cfg.cold_reid and not (warm or view.head.has_say) and state.mu is not None
        if not (cfg.enabled and (warm or early or cold)):
            return state, found, None
        proposal = self._cold_choice(view, blocked) if cold else self._propose(state, view, blocked, warm, unblocked)
        state, adopted = self._confirm(state, view, blocked, proposal)
        if adopted is not None:
            state = self._adopt(state, adopted)
            if self._held_unreported(state, proposal):
                return state, Identity(None, "none", "pending"), None
            return state, Identity(adopted, "reid", "reid"), proposal.distance
        if state.pending_id is not None and found.event != "reject":  # a rejection stays the frame's event
            found = Identity(None, found.source, "pending")
        return state, found, None

    def _adopt(self, state: ReidState, track_id: int) -> ReidState:
        """`track_id` re-identified: a new tenure, on probation (trusted only once the evidence has held,
        `_keep_verdict`)."""
        return replace(
            state, tracked_id=track_id, tenure=state.tenure + 1, strikes=0, probation=self.config.probation_frames
        )

    def _count_leader(
        self, state: ReidState, view: _FrameView, faced: Collection[int] = ()
    ) -> tuple[ReidState, int | None]:
        """leader_frames: the frames in a row the same track has led both models while the target is missing
        (`_leader`; a track another enrolled face is on never leads). Returns the state with the count, and the
        leader once it has led leader_frames frames (else None)."""
        cfg = self.config
        leader = self._leader(state, view) if cfg.enabled and cfg.leader_frames > 0 else None
        if leader is not None and leader in faced:
            leader = None
        if leader is None and state.leader_id is None:  # the usual frame: nobody leads, nobody did
            return state, None
        count = state.leader_count + 1 if leader is not None and leader == state.leader_id else int(leader is not None)
        state = replace(state, leader_id=leader, leader_count=count)
        return state, leader if leader is not None and count >= cfg.leader_frames else None

    def _leader(self, state: ReidState, view: _FrameView) -> int | None:
        """This frame's leader of both models, blacklisted or not (after the warm-up, with the head's say): the
        statistics' nearest of everyone in view (one other at least), below clear_winner_gate * lambda_d and nearer
        than leader_ratio times the runner-up, and the head's first choice, >= head_accept and leader_margin above
        everybody else."""
        cfg = self.config
        if not (self._warm(state) and view.head.has_say and len(view.ids) > 1):
            return None
        assert state.lambda_d is not None
        best_id, best, second = _nearest(view, frozenset())
        if best_id is None or not best < cfg.clear_winner_gate * state.lambda_d or best > cfg.leader_ratio * second:
            return None
        return best_id if view.head.sure(best_id, cfg.head_accept, cfg.leader_margin) else None

    def _known_others(self, state: ReidState) -> frozenset[int]:
        """known_other_frames: the tracks known to be someone else (`_keep_records`): re-identification passes them
        over; only the leader (both models, leader_frames frames) may adopt one."""
        frames = self.config.known_other_frames
        if frames <= 0 or not state.record_ids:
            return frozenset()
        return frozenset(t for t, n in zip(state.record_ids, state.record_frames, strict=True) if n >= frames)

    def _keep_records(self, state: ReidState, view: _FrameView, target: int | None) -> ReidState:
        """Each track's record after this frame (`ReidState.record_ids`): a track of this frame's view, neither the
        target nor the kept ID held in doubt, touching no other box, counts one more frame in a row if the head
        scores it below head_accept (else it has none); at known_other_frames the count stops and stays, whatever
        the head says later. A track that leaves the view (or is not embedded) or touches another box loses its
        record: from then on its ID may hold another person. retail-0288 pets 17: after the target had left for
        good, gt 9, alone on one track touching nobody, was scored 0.0-0.46 for 51 frames, then 0.56-0.69, and
        was adopted and followed."""
        if not (state.record_ids or view.head.has_say):  # nothing kept, and no score to begin one with
            return state
        limit = self.config.known_other_frames
        before = dict(zip(state.record_ids, state.record_frames, strict=True))
        records: list[tuple[int, int]] = []
        touching = _touching(view.boxes)
        for index, track_id in enumerate(view.ids):
            if track_id in (target, state.tracked_id) or touching[index]:
                continue
            count = before.get(track_id, 0)
            if count < limit:
                count = count + 1 if view.head.below(track_id, self.config.head_accept) else 0
            if count > 0:
                records.append((track_id, count))
        if not records and not state.record_ids:  # the usual frame: no record kept, none begun
            return state
        return replace(state, record_ids=tuple(t for t, _ in records), record_frames=tuple(n for _, n in records))

    def _adopt_leader(self, state: ReidState, view: _FrameView, leader: int) -> tuple[ReidState, Identity, float]:
        """The leader of leader_frames frames is re-identified: off the blacklist (and the rejected), on probation."""
        state = replace(
            self._adopt(self._unblacklist(state, leader), leader),
            pending_id=None,
            pending_count=0,
            leader_id=None,
            leader_count=0,
        )
        return state, Identity(leader, "reid", "reid"), float(view.dists[view.row[leader]])

    def _held_unreported(self, state: ReidState, proposal: Proposal) -> bool:
        """long_away_frames: an adoption confirmed at once after the target has been away longer is not reported
        on its first frame; probation's first frame decides. JPEG pets 17: after the target had left for good, gt 9
        and gt 5 scored sure on single frames (the head 0.67-0.73, otherwise 0.02-0.45), 104-422 frames later, were
        adopted at once and followed for that frame before probation rejected them on the next."""
        frames = self.config.long_away_frames
        return frames > 0 and proposal.instant and state.away > frames

    def _propose(
        self,
        state: ReidState,
        view: _FrameView,
        blocked: frozenset[int] | set[int],
        warm: bool,
        unblocked: frozenset[int] = frozenset(),
    ) -> Proposal:
        """This frame's candidate: the statistics' (`_statistical_choice`), else, with head_alone, the head's, else,
        before the warm-up, the one both agree on (`_early_choice`, never confirmed at once). With unblocked_waits,
        a candidate the head un-blocked (`unblocked`, a known distractor) is never confirmed at once: it waits
        confirm_frames."""
        chosen, instant = self._statistical_choice(state, view, blocked) if warm else (None, False)
        if instant and self.config.unblocked_waits and chosen in unblocked:
            instant = False
        if chosen is None and self.config.head_alone:
            chosen = self._head_choice(view, blocked | self._gated_now(state, view))
        if chosen is None and not warm:
            chosen = self._early_choice(state, view, blocked)
        if chosen is None:
            return Proposal(None, None, False)
        distance = float(view.dists[view.row[chosen]])
        return Proposal(chosen, distance if math.isfinite(distance) else None, instant)

    def _early_choice(self, state: ReidState, view: _FrameView, blocked: frozenset[int] | set[int]) -> int | None:
        """early_reid_updates: before the warm-up, from that many model updates on, the statistics' candidate (below
        lambda_d and the rest of `_statistical_choice`) when the head also leads it by head_agree_margin above
        head_accept: two cues agree on one person where neither may speak alone yet (the head is not sure of it, the
        statistics are not warm). Never confirmed at once: it waits confirm_frames, then probation."""
        cfg = self.config
        if not (0 < cfg.early_reid_updates <= state.updates and view.head.has_say and state.lambda_d is not None):
            return None
        chosen, _ = self._statistical_choice(state, view, blocked)
        if chosen is None or not view.head.leads(chosen, cfg.head_accept, view.ids, cfg.head_agree_margin):
            return None
        return chosen

    def _gated_now(self, state: ReidState, view: _FrameView) -> frozenset[int]:
        """gate_memory: the IDs the drop gate let go that the head may not take back alone this frame, all but
        those this frame vouches for (`_vouched`). The drop gate lets a stranger go whom the head alone adopted
        while the statistics were against him; taken back the same way, he was followed again three frames at a
        time until probation found him out."""
        if not self.config.gate_memory:
            return frozenset()
        return frozenset(t for t in state.gated if not (t in view.row and self._vouched(view, t)))

    def _statistical_choice(
        self, state: ReidState, view: _FrameView, blocked: frozenset[int] | set[int]
    ) -> tuple[int | None, bool]:
        """Lines 12-19: the nearest non-blocked track below lambda_d (ties: lowest id), with the documented
        additions: a ratio test against the runner-up, a clear winner above lambda_d, the head's veto (a
        candidate it scores below head_accept) and its instant confirmation (`_head_sure`). Returns the
        candidate (or None) and whether it may be confirmed at once."""
        cfg = self.config
        assert state.lambda_d is not None
        best_id, best, second = _nearest(view, blocked)
        accepted = best < state.lambda_d
        if accepted and cfg.ratio_test < 1.0 and math.isfinite(second) and best > cfg.ratio_test * second:
            accepted = False  # not clearly better than the runner-up (1.0 = the paper)
        clear = math.isfinite(second) and best <= cfg.clear_winner_ratio * second
        if not accepted and cfg.clear_winner_gate > 0 and best < cfg.clear_winner_gate * state.lambda_d and clear:
            # above lambda_d, but much nearer the model than everybody else (0 = the paper: never)
            accepted = best_id is not None and not self._failed_probation(state, view, best_id)
        if best_id is None or not accepted or view.head.below(best_id, cfg.head_accept):
            return None, False
        if cfg.compare_everyone and view.head.has_say and not view.head.leads(best_id, cfg.head_accept, view.ids):
            return None, False  # someone else in view, blacklisted or not, looks as much like the target to the head
        return best_id, self._head_sure(view, best_id)

    def _failed_probation(self, state: ReidState, view: _FrameView, track_id: int) -> bool:
        """probation_gate_memory: `track_id`, in view, is an ID the drop gate let go on probation (`probation_gated`,
        a part of `gated`), this frame does not vouch for it (`_vouched`), and lambda_d rests on its full memory
        (n_d = n_max). JPEG pets 3+11: a stranger adopted as the clear winner at 1.3-1.5 lambda_d, let go by the gate
        on probation and taken back the same way at once, three times; TUD's young models (n_d about 20) put their
        target there."""
        cfg = self.config
        if not (cfg.probation_gate_memory and track_id in state.probation_gated and state.n_d >= cfg.n_max):
            return False
        return not self._vouched(view, track_id)

    def _cold_choice(self, view: _FrameView, blocked: frozenset[int] | set[int]) -> Proposal:
        """cold_reid, before the warm-up and before the head has a say: the nearest free track (ties: the lowest
        id), if it is nearer the model than clear_winner_ratio times everybody else in view, blacklisted or not
        (alone in view, there is no contest to win). Never confirmed at once: it waits confirm_frames."""
        chosen, best, second = _nearest(view, blocked)
        if chosen is not None and math.isfinite(second) and best <= self.config.clear_winner_ratio * second:
            return Proposal(chosen, best, False)
        return Proposal(None, None, False)

    def _head_choice(self, view: _FrameView, blocked: frozenset[int] | set[int]) -> int | None:
        """head_alone: the head's highest-scoring free track (ties: the lowest id), when it is sure of it; when
        it is also the statistics' nearest (two cues agree, above lambda_d or before the warm-up), a smaller
        margin and head_accept will do."""
        cfg = self.config
        if not view.head.has_say:
            return None
        free = [(i, t) for i, t in enumerate(view.ids) if t not in blocked]
        if not free:
            return None
        top = -max((view.head.score(t), -t) for _, t in free)[1]
        finite = [(float(view.dists[i]), t) for i, t in free if math.isfinite(view.dists[i])]
        agree = bool(finite) and min(finite)[1] == top
        margin = cfg.head_agree_margin if agree else cfg.head_margin
        # head_agree_accept (sessions recorded before it was dropped): agreeing cues also lower the level to
        # head_accept, which let a stranger above lambda_d in at a score of 0.55 (README, "Following safely")
        strong = cfg.head_accept if agree and cfg.head_agree_accept else None
        return top if self._head_sure(view, top, margin, strong) else None

    def _confirm(
        self, state: ReidState, view: _FrameView, blocked: frozenset[int] | set[int], proposal: Proposal
    ) -> tuple[ReidState, int | None]:
        """Documented addition: the same candidate must win confirm_frames frames in a row (1 = the paper), or
        sure_confirm_frames when both models agree on it with a margin. With head_hold, a frame without a
        candidate keeps the waiting one's count while the head still leads with it (a frame of doubt)."""
        cfg = self.config
        chosen = proposal.chosen
        if chosen is None:
            if cfg.head_hold and self._still_leading(state.pending_id, view, blocked):
                return state, None
            return replace(state, pending_id=None, pending_count=0), None
        count = state.pending_count + 1 if state.pending_id == chosen else 1
        if count < self._frames_needed(state, proposal.instant):
            return replace(state, pending_id=chosen, pending_count=count), None
        return replace(state, pending_id=None, pending_count=0), chosen

    def _frames_needed(self, state: ReidState, instant: bool) -> int:
        """Frames in a row a candidate must win: confirm_frames (sure_confirm_frames when both models agree on
        it), plus one for every evidence_away_frames frames the target has been away (at most
        evidence_max_frames in all): the longer it is gone, the likelier someone else now looks like it."""
        cfg = self.config
        base = cfg.sure_confirm_frames if instant else cfg.confirm_frames
        if cfg.evidence_away_frames <= 0:
            return base
        return max(base, min(cfg.evidence_max_frames, base + state.away // cfg.evidence_away_frames))

    def _still_leading(self, pending: int | None, view: _FrameView, blocked: frozenset[int] | set[int]) -> bool:
        """The candidate waiting for confirmation is in view, not blocked (with hold_blocked, blocked again after
        the head un-blocked it will do), scores >= head_accept and is still the head's first choice among the free
        tracks (a frame of doubt, not a rival)."""
        if pending is None or pending not in view.row:
            return False
        if pending in blocked and not self.config.hold_blocked:
            return False
        return view.head.leads(pending, self.config.head_accept, [t for t in view.ids if t not in blocked])

    def _head_sure(
        self, view: _FrameView, track_id: int, margin: float | None = None, strong: float | None = None
    ) -> bool:
        """The head scores `track_id` >= `strong` (head_strong), by `margin` (head_margin) over everybody else in
        this frame's view (0 when alone)."""
        cfg = self.config
        return view.head.sure(
            track_id, cfg.head_strong if strong is None else strong, cfg.head_margin if margin is None else margin
        )

    # -- after the decision: what this frame teaches -------------------------------------------------------

    def _learn_from(
        self,
        state: ReidState,
        view: _FrameView,
        found: Identity,
        distance: float | None,
        threshold_used: float | None,
        min_dist: float | None,
    ) -> ReidState:
        """Target model update (lines 21-29), the blacklist manager (section III-B) and the head's learning.
        The head's doubt (a score below head_accept; no say is no doubt) stops both models learning: only with
        hold_doubted off can a doubted target be reported, and so reach here. Nothing is learnt from an ID on
        probation: a wrong adoption must not teach the models the stranger before it is found out."""
        cfg = self.config
        target = found.target
        assert target is not None
        if state.probation > 0 and state.mu is not None:
            return state
        x = np.asarray(view.vectors[view.row[target]], dtype=np.float64)
        doubted = view.head.below(target, cfg.head_accept)
        trusted = self._trusted(found.source, distance, threshold_used)
        if state.mu is None:
            state = self._initialise(state, x)
        elif self._may_update(state, found.source, distance, threshold_used) and not doubted:
            own = distance if distance is not None else 0.0
            # Gap: line 26 feeds min_dist, still MAX_FLOAT when the target kept its ID. "own" uses the
            # target's own distance; "paper" updates the threshold only on re-identification frames.
            threshold_input = own if cfg.target_distance == "own" else min_dist
            state = self._update(state, x, own, threshold_input)
        if cfg.blacklist and trusted:
            state = self._blacklist_others(state, target, view.ids, view.boxes, view.units, view.row)
        if view.head_units is not None and trusted and not doubted:
            state = self._learn(state, target, view.ids, view.boxes, view.head_units, view.row)
        return state

    # -- the pieces of Algorithm 1 ------------------------------------------------------------------

    def _scale(self, var: np.ndarray | None) -> np.ndarray:
        assert var is not None
        return np.sqrt(var) if self.config.distance_scale == "std" else var

    def _learn(
        self, state: ReidState, target: int, ids: list[int], boxes: np.ndarray, units: np.ndarray, row: dict[int, int]
    ) -> ReidState:
        """The head learns this trusted frame: the target's embedding as positive, the people beside it
        (boxes overlapping the target's by at most head_neg_max_iou) as negatives."""
        cfg = self.config
        overlaps = box_iou(boxes[row[target]], boxes)
        others = [row[t] for t in ids if t != target and overlaps[row[t]] <= cfg.head_neg_max_iou]
        head = learned.learn(
            state.head,
            units[[row[target]]],
            units[others] if others else units[:0],
            short=cfg.head_short,
            long=cfg.head_long,
            alpha=cfg.head_alpha,
            min_samples=cfg.head_min_samples,
        )
        return replace(state, head=head)

    def _initialise(self, state: ReidState, x: np.ndarray) -> ReidState:
        """initialize_variables(): mu is the first feature, sigma (our var) a zero vector."""
        return replace(
            state,
            mu=_readonly(x.copy()),
            var=_readonly(np.zeros_like(x)),
            n_f=1,  # the first feature is one DEMA step with alpha = 1
            updates=1,
            lambda_d=self.config.initial_lambda_d if self.config.initial_lambda_d > 0 else None,
        )

    def _trusted(self, source: DecisionSource, distance: float | None, threshold: float | None) -> bool:
        """Whether this frame's target is sure enough to call everyone else a distractor.

        The paper blacklists whenever the target keeps its MOT ID. Documented addition: with
        blacklist_gate > 0, only while the kept target's distance is at most blacklist_gate * lambda_d,
        so that a tracker ID swap (the kept ID now on somebody else) does not blacklist the real target.
        """
        if source == "face":
            return True
        if source != "mot":
            return False
        gate = self.config.blacklist_gate
        if gate <= 0 or threshold is None or distance is None:
            return True
        return distance <= gate * threshold

    def _may_update(
        self, state: ReidState, source: DecisionSource, distance: float | None, threshold: float | None
    ) -> bool:
        """Documented addition: skip the update when a kept target is far from the model (0 = the paper). With
        update_gate_warm, armed after the warm-up, as the drop gate is: a lambda_d from a few distances is too
        tight to refuse learning on, and a model refused its first updates never warms up."""
        gate = self.config.update_gate
        if gate <= 0 or source != "mot" or threshold is None or distance is None:
            return True
        if self.config.update_gate_warm and not self._warm(state):
            return True
        return distance <= gate * threshold

    def _update(self, state: ReidState, x: np.ndarray, distance: float, threshold_input: float | None) -> ReidState:
        cfg = self.config
        assert state.mu is not None and state.var is not None
        # Lines 22-24 with eq. (5): var from the deviation to the model mean before it moves.
        alpha_f = maths.alpha_damp(state.n_f, maths.delta_features(distance), cfg.alpha_max)
        sample_var = (x - state.mu) ** 2
        mu = maths.dema(state.mu, x, alpha_f)
        var = maths.dema(state.var, sample_var, alpha_f)
        state = replace(
            state,
            mu=_readonly(mu),
            var=_readonly(var),
            n_f=min(state.n_f + 1, cfg.n_max),
            updates=state.updates + 1,
        )
        if threshold_input is None or not math.isfinite(threshold_input):
            return state
        # Lines 25-28 with eq. (6).
        if state.n_d == 0:
            # Gap: mu_d has no previous value; the first distance seeds it (var_d keeps its initial value).
            mu_d, var_d = threshold_input, cfg.initial_var_d
        else:
            lam = state.lambda_d if state.lambda_d is not None else 0.0
            alpha_d = maths.alpha_damp(state.n_d, maths.delta_threshold(threshold_input, lam), cfg.alpha_max)
            sample_var_d = (threshold_input - state.mu_d) ** 2
            mu_d = maths.dema(state.mu_d, threshold_input, alpha_d)
            var_d = maths.dema(state.var_d, sample_var_d, alpha_d)
        spread = math.sqrt(var_d) if cfg.threshold_scale == "std" else var_d
        return replace(
            state,
            mu_d=float(mu_d),
            var_d=float(var_d),
            lambda_d=maths.threshold(float(mu_d), spread, cfg.threshold_k),
            n_d=min(state.n_d + 1, cfg.n_max),
        )

    def _blacklist_others(
        self,
        state: ReidState,
        target: int,
        ids: list[int],
        boxes: np.ndarray,
        units: _Units,
        row: dict[int, int],
    ) -> ReidState:
        """Section III-B: while the target keeps its ID, everyone else in view is a distractor.

        Each entry also keeps the distractor's look (a running mean of its unit vectors), refreshed each
        time it is seen beside the target, so that `_blocked` can tell when the tracker has handed the ID
        to somebody else.
        """
        # IoU of the target box with every box at once (elementwise, so each value is the one-box value)
        overlaps = box_iou(boxes[row[target]], boxes) if self.config.blacklist_max_iou < 1.0 else None
        entries = _entries(state)
        for track_id in ids:
            if track_id == target:
                continue
            if overlaps is not None and overlaps[row[track_id]] > self.config.blacklist_max_iou:
                continue  # a second track on the target itself, not a distractor
            seen = units[row[track_id]]
            if track_id in entries:
                tenure, look, unseen = entries[track_id]
                if float(np.dot(look, seen)) >= self.config.blacklist_min_cos:
                    seen = self._kept(_unit64(look + self.config.blacklist_look_alpha * (seen - look)))
                entries[track_id] = (tenure, _readonly(seen), unseen)
            else:
                entries[track_id] = (state.tenure, _readonly(seen), 0)
        return _with_entries(state, entries)

    def _blocked(self, state: ReidState, ids: list[int], units: _Units) -> frozenset[int]:
        """The blacklisted IDs of this frame that still show the distractor they were blacklisted for.

        Documented addition: a tracker can hand a distractor's ID to the target after a crossing. An ID
        whose current look has cosine < blacklist_min_cos to its blacklisted look is no longer blocked
        (blacklist_min_cos = -1 is the paper: an ID once blacklisted is blocked forever).
        """
        if self.config.blacklist_min_cos <= -1.0:
            return state.blacklisted_ids
        looks = {track_id: look for (track_id, _), look in zip(state.blacklist, state.blacklist_looks, strict=True)}
        blocked = set()
        for index, track_id in enumerate(ids):
            look = looks.get(track_id)
            if look is not None and float(np.dot(look, units[index])) >= self.config.blacklist_min_cos:
                blocked.add(track_id)
        return frozenset(blocked)

    def _kept(self, look: np.ndarray) -> np.ndarray:
        """A blacklist look as kept: rounded as the embeddings are (reid.compact_embeddings), so that a snapshot
        stores it exactly in a quarter of the bytes."""
        if not self.config.compact_embeddings:
            return look
        return compact.round_vector(look)

    def _new_tenure(self, state: ReidState, old_look: np.ndarray | None = None) -> ReidState:
        """Forget the blacklist entries gathered under the identity now known to be wrong; the old ID itself
        becomes a distractor, with the look it shows now (`old_look`), else the model's."""
        entries = {track_id: entry for track_id, entry in _entries(state).items() if entry[0] != state.tenure}
        look = old_look if old_look is not None else state.mu
        if state.tracked_id is not None and look is not None:
            entries[state.tracked_id] = (state.tenure + 1, _readonly(self._kept(_unit(look))), 0)
        return replace(_with_entries(state, entries), tenure=state.tenure + 1)

    def _reject(self, state: ReidState, view: _FrameView, tracked: int) -> ReidState:
        """A re-identified ID failed its probation: let go, and blacklisted with the look it shows now, so that
        only the head's un-blocking (both models sure of it) can take it again, or, with rejected_stay_blocked,
        only leading both models for leader_frames frames (`_count_leader`)."""
        state = self._new_tenure(state, view.vectors[view.row[tracked]])
        if self.config.rejected_stay_blocked:
            state = replace(state, rejected=tuple(sorted({*state.rejected, tracked})))
        return _let_go(state)

    def _drop(self, state: ReidState) -> ReidState:
        """The kept ID no longer looks like the target: let it go and re-identify.

        It is not blacklisted: a drop can be wrong (an occluded crop), and a dropped target that looks
        like itself again is re-adopted through the ordinary re-identification rule. The blacklist entries
        gathered under it are forgotten when `drop_forgets_blacklist` is set.
        """
        if self.config.drop_forgets_blacklist:
            state = self._new_tenure(replace(state, tracked_id=None))
        return _let_go(state)

    @staticmethod
    def _unblacklist(state: ReidState, track_id: int) -> ReidState:
        return _with_entries(state, {i: entry for i, entry in _entries(state).items() if i != track_id})

    def _forget_gone(self, state: ReidState, in_view: list[int]) -> ReidState:
        """Count the frames each blacklisted ID has been out of view, and forget those out of it for more than
        blacklist_forget_frames: the tracker drops a lost track within about a second and never gives its ID
        again, so such an entry can block nobody; kept, an hour's blacklist grows with everyone who ever
        walked past (and every snapshot with it). A blacklisted ID still tracked is in view at least every
        embed_others_every frames, far below the default."""
        seen = set(in_view)
        counts = tuple(
            0 if track_id in seen else unseen + 1
            for (track_id, _), unseen in zip(state.blacklist, state.unseen_counts, strict=True)
        )
        state = replace(state, blacklist_unseen=counts)
        limit = self.config.blacklist_forget_frames
        if max(counts) <= limit:  # the usual frame: nobody passes the limit, the blacklist itself is kept as it is
            return state
        return _with_entries(state, {i: entry for i, entry in _entries(state).items() if entry[2] <= limit})


def _nearest(view: _FrameView, blocked: frozenset[int] | set[int]) -> tuple[int | None, float, float]:
    """The free track nearest the statistical model (ties: the lowest id; None when no free track has a finite
    distance), its distance, and the runner-up's: the nearest of everyone else in view, blacklisted or not (how
    far the other people are; inf when nobody else is)."""
    best_id, best = None, math.inf
    for index, track_id in enumerate(view.ids):
        if track_id not in blocked and float(view.dists[index]) < best:
            best_id, best = track_id, float(view.dists[index])
    others = (float(d) for t, d in zip(view.ids, view.dists, strict=True) if t != best_id)
    return best_id, best, min(others, default=math.inf)


def _touching(boxes: np.ndarray) -> np.ndarray:
    """Which of `boxes` (x1 y1 x2 y2) overlap another of them by any area: the tracker could swap their IDs."""
    overlap = iou_matrix(boxes, boxes) > 0.0
    np.fill_diagonal(overlap, False)
    return overlap.any(axis=1)


def _let_go(state: ReidState) -> ReidState:
    """No ID followed: the counters of the kept ID and of a pending candidate start again."""
    return replace(
        state, tracked_id=None, strikes=0, head_strikes=0, doubt=0, pending_id=None, pending_count=0, probation=0
    )


class _Units:
    """Row i's unit vector (float64), computed once per frame and only for the rows asked for."""

    def __init__(self, vectors: np.ndarray, rounded: bool = False) -> None:
        self._vectors = vectors
        self._rounded = rounded  # reid.compact_embeddings: each unit vector rounded as the embeddings are
        self._as_float64: np.ndarray | None = None
        self._units: dict[int, np.ndarray] = {}

    def __getitem__(self, row: int) -> np.ndarray:
        unit = self._units.get(row)
        if unit is None:
            if self._as_float64 is None:  # one conversion for all rows; a row is what _unit would convert
                self._as_float64 = np.asarray(self._vectors, dtype=np.float64)
            unit = _unit64(self._as_float64[row])
            if self._rounded:  # a blacklist look kept from it is then stored exactly in a quarter of the bytes
                unit = compact.round_vector(unit)
            self._units[row] = unit
        return unit


def _unit(vector: np.ndarray) -> np.ndarray:
    return _unit64(np.asarray(vector, dtype=np.float64))


def _unit64(vector: np.ndarray) -> np.ndarray:
    # sqrt(x . x) is exactly what np.linalg.norm computes for a 1-D vector, without its Python overhead
    norm = math.sqrt(float(vector.dot(vector)))
    return vector / norm if norm > 0 else vector
