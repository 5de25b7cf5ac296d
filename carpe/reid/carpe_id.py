"""CARPE-ID re-identifier (Rollo et al., Algorithm 1, eqs. 1-6) with face evidence (Kuroiwa et al.).

A step is a pure function of (state, this frame's tracks + embeddings + face evidence, config):
no wall clock, no RNG, no hidden cache. The whole memory is one `ReidState` value, so it can be
snapshotted, logged, restored and compared; replaying the same inputs gives the same states.

Precedence of identity evidence, highest first (see README, "Face and appearance disagree"):
  1. a recognised target face inside a person box (eqs. 5-8 of Kuroiwa et al.),
  2. the stored MOT ID of the target (Algorithm 1, lines 9-11),
  3. CARPE-ID re-identification: the non-blacklisted track nearest to the target model, below lambda_d.

The learned head (`carpe.reid.head`, `ReidState.head`) has a say in 2 and 3: it lets go of a kept ID it
scores low, vetoes candidates it scores low, confirms at once what both models are sure of, and alone
re-identifies before the statistics' warm-up. It learns after the decision, so every frame is scored by a
head that has not seen it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from carpe.boxes import box_iou
from carpe.config import ReidConfig
from carpe.errors import InputError, UsageError
from carpe.reid import head as learned
from carpe.reid import maths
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
    pending_id: int | None = _field("optional_int", None)  # candidate waiting for confirmation (confirm_frames > 1)
    pending_count: int = _field("int", 0)
    strikes: int = _field("int", 0)  # consecutive frames the kept target was above the drop gate
    head: HeadState = _field("head", EMPTY_HEAD, later=True)  # the learned target model (carpe/reid/head.py)
    head_strikes: int = _field("int", 0, later=True)  # consecutive frames the kept target scored below reid.head_drop

    @property
    def blacklisted_ids(self) -> frozenset[int]:
        return frozenset(track_id for track_id, _ in self.blacklist)

    @property
    def warm(self) -> bool:
        return self.lambda_d is not None

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable snapshot; floats survive a JSON round trip exactly."""
        return {name: _TO_JSON[kind](getattr(self, name)) for name, kind in STATE_FIELD_KINDS.items()}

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
    event: str = ""  # "", "init", "kept", "reid", "face", "face-switch", "drop", "pending"


NO_FACES = FaceEvidence()


class CarpeId:
    """Algorithm 1 as `step(state, ids, boxes, vectors, faces) -> (state, outcome)`."""

    def __init__(self, config: ReidConfig) -> None:
        if config.distance_scale not in ("std", "variance"):
            raise UsageError(f"reid.distance_scale must be 'std' or 'variance', got {config.distance_scale!r}")
        if config.threshold_scale not in ("std", "variance"):
            raise UsageError(f"reid.threshold_scale must be 'std' or 'variance', got {config.threshold_scale!r}")
        if config.target_distance not in ("own", "paper"):
            raise UsageError(f"reid.target_distance must be 'own' or 'paper', got {config.target_distance!r}")
        if config.sigma_floor <= 0:
            raise UsageError("reid.sigma_floor must be > 0 (eq. 1 divides by sigma)")
        if config.head_short < 1 or config.head_long < 0 or config.head_min_samples < 1:
            raise UsageError("reid.head_short and reid.head_min_samples must be >= 1, reid.head_long >= 0")
        if config.head_alpha <= 0:
            raise UsageError("reid.head_alpha must be > 0 (the ridge system is singular without it)")
        if config.head_drop_frames < 0 or config.sure_confirm_frames < 1:
            raise UsageError("reid.head_drop_frames must be >= 0 (0 = off), reid.sure_confirm_frames >= 1")
        if config.embed_others_every < 0:
            raise UsageError("reid.embed_others_every must be >= 0 (0 = every track every frame)")
        self.config = config

    # -- public API ---------------------------------------------------------------------------------

    @staticmethod
    def select(state: ReidState, track_id: int) -> ReidState:
        """The user picks a MOT ID to follow (Algorithm 1's input `tracking_id`)."""
        return replace(state, tracked_id=int(track_id), pending_id=None, pending_count=0, strikes=0, head_strikes=0)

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
        bool mask (reid.embed_others_every = N). While the target is kept in view with no candidate waiting: the
        target, the track a recognised target face is on, and each other track every N frames. Otherwise every
        candidate (each track not blacklisted) every frame, and the blacklisted ones every N frames, which is
        when a blacklisted ID can show that it no longer holds its distractor. "MOT only" (enabled = False)
        never re-identifies: it needs the kept track alone."""
        every = self.config.embed_others_every
        tracked = state.tracked_id
        if not self.config.enabled:
            return (ids == tracked) | (ids == face_target) if face_target is not None else ids == tracked
        if every <= 0:
            return np.ones(len(ids), dtype=bool)
        mask = (ids + frame_index) % every == 0
        if tracked is None or state.pending_id is not None or not np.any(ids == tracked):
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
        """One frame of Algorithm 1. `ids` ascending (Tracks order); `vectors[i]` belongs to `ids[i]`."""
        cfg = self.config
        ids = [int(i) for i in ids]
        if len(vectors) and not np.all(np.isfinite(vectors)):
            bad = [ids[i] for i in range(len(ids)) if not np.all(np.isfinite(vectors[i]))]
            raise InputError(f"re-identifier: non-finite embedding for track(s) {bad}")
        row = {track_id: index for index, track_id in enumerate(ids)}
        dists = self.distances(state, vectors)
        threshold_used = state.lambda_d
        excluded = set(faces.other_tracks)
        # the learned head's score of every track, from the head before this frame's learning (NaN: no say)
        head_on = cfg.enabled and cfg.head
        head_units = learned.unit_rows(vectors) if head_on and ids else None
        head_scores = learned.scores(state.head, head_units) if head_units is not None else np.full(len(ids), np.nan)

        target: int | None = None
        source: DecisionSource = "none"
        event = ""

        # 1. A recognised target face decides (Kuroiwa et al., eqs. 5-8).
        if faces.target_track is not None and faces.target_track in row:
            target = faces.target_track
            source = "face"
            if state.tracked_id is not None and state.tracked_id != target:
                # The face contradicts the followed ID: what was learnt under it (its blacklist) is
                # suspect, and the old ID is someone else if it is still in view.
                old = row.get(state.tracked_id)
                state = self._new_tenure(state, None if old is None else vectors[old])
                event = "face-switch"
            else:
                event = "face"
            state = replace(state, tracked_id=target, pending_id=None, pending_count=0, strikes=0)
            state = self._unblacklist(state, target)
        # 2. The stored MOT ID (lines 9-11), unless it now holds another enrolled person's face or it has
        #    drifted far from the model for drop_frames frames (a documented addition).
        elif state.tracked_id is not None and state.tracked_id in row:
            tracked = state.tracked_id
            if tracked in excluded:
                state = self._drop(state)
                event = "drop"
            elif state.mu is None:
                target, source, event = tracked, "mot", "init"
            else:
                strikes = state.strikes
                # like re-identification, the gate waits for the warm-up: a lambda_d from a few distances is too
                # tight to drop on (adapted extractors, whose first distances are alike, tripped it at frame 3)
                armed = cfg.drop_gate > 0 and state.warm and state.updates >= cfg.warmup_updates
                gate = cfg.drop_gate * state.lambda_d if armed else math.inf
                strikes = strikes + 1 if dists[row[tracked]] > gate else 0
                # the head catches what the statistics absorb: the ID handed to a person it learnt as a distractor
                score = head_scores[row[tracked]]
                head_strikes = state.head_strikes + 1 if score < cfg.head_drop else 0  # NaN (no say) compares False
                # ... and the ID handed over while the target shows up elsewhere: the kept ID in doubt (below
                # head_accept) and another track that both models are sure of (below lambda_d, head sure)
                switch = (
                    cfg.head_switch
                    and score < cfg.head_accept
                    and self._sure_rival(state, ids, dists, head_scores, tracked)
                )
                if strikes >= cfg.drop_frames or 0 < cfg.head_drop_frames <= head_strikes or switch:
                    state = self._drop(state)
                    event = "drop"
                else:
                    state = replace(state, strikes=strikes, head_strikes=head_strikes)
                    target, source, event = tracked, "mot", "kept"

        # 3. Re-identification (lines 12-19) when the target is not in view under its ID.
        units = _Units(vectors)  # each track's unit vector, made when a blacklist check first needs it
        blacklisted = self._blocked(state, ids, units)  # after 1-2, which may have changed the blacklist
        min_dist: float | None = None
        warm = state.warm and state.updates >= cfg.warmup_updates
        if blacklisted and head_on and cfg.head_unblocks and warm:
            # a tracker that hands a distractor's ID to the target: when both models say "target" (below lambda_d,
            # and the head sure of it), the look-bound blacklist, which can miss a hand-over between look-alikes, yields
            assert state.lambda_d is not None
            blacklisted = frozenset(
                t
                for t in blacklisted
                if t not in row or not (dists[row[t]] < state.lambda_d and self._head_sure(ids, head_scores, t))
            )
        early = head_on and cfg.head_alone and state.head.fitted  # the head may re-identify before the warm-up
        if target is None and cfg.enabled and (warm or early):
            chosen, min_dist, state = self._reidentify(state, ids, dists, blacklisted | excluded, head_scores, warm)
            if chosen is not None:
                target, source, event = chosen, "reid", "reid"
                state = replace(state, tracked_id=chosen, tenure=state.tenure + 1, strikes=0)
            elif state.pending_id is not None:
                event = "pending"

        distance = None
        if target is not None and state.mu is not None:
            distance = float(dists[row[target]])

        candidates = tuple(
            Candidate(
                track_id=track_id,
                distance=None if not math.isfinite(dists[i]) else float(dists[i]),
                blacklisted=track_id in blacklisted,
                face_name=faces.face_names.get(track_id),
            )
            for i, track_id in enumerate(ids)
            if track_id != target
        )

        # Target model update (lines 21-29) and the blacklist manager (section III-B).
        if target is not None:
            x = np.asarray(vectors[row[target]], dtype=np.float64)
            # the head's doubt (a score below head_trust; NaN, no say, is no doubt) stops both models learning
            doubted = float(head_scores[row[target]]) < cfg.head_trust
            trusted = self._trusted(source, distance, threshold_used)
            if state.mu is None:
                state = self._initialise(state, x)
            elif self._may_update(source, distance, threshold_used) and not doubted:
                own = distance if distance is not None else 0.0
                # Gap: line 26 feeds min_dist, still MAX_FLOAT when the target kept its ID. "own" uses the
                # target's own distance; "paper" updates the threshold only on re-identification frames.
                threshold_input = own if cfg.target_distance == "own" else min_dist
                state = self._update(state, x, own, threshold_input)
            if cfg.blacklist and trusted:
                state = self._blacklist_others(state, target, ids, boxes, units, row)
            if head_units is not None and trusted and not doubted:
                state = self._learn(state, target, ids, boxes, head_units, row)

        outcome = ReidOutcome(
            target_id=target,
            source=source,
            distance=distance,
            threshold=threshold_used,
            candidates=candidates,
            event=event,
        )
        return state, outcome

    # -- the pieces of Algorithm 1 ------------------------------------------------------------------

    def _scale(self, var: np.ndarray | None) -> np.ndarray:
        assert var is not None
        return np.sqrt(var) if self.config.distance_scale == "std" else var

    def _reidentify(
        self,
        state: ReidState,
        ids: list[int],
        dists: np.ndarray,
        blocked: frozenset[int] | set[int],
        head_scores: np.ndarray,
        warm: bool,
    ) -> tuple[int | None, float | None, ReidState]:
        """Lines 12-19 (the nearest non-blacklisted track below lambda_d, ties: lowest id), with the learned
        head's word: it vetoes a candidate it scores below head_accept, confirms at once one that both models
        pick by a margin, and alone (head_alone) proposes one it is sure of, to be confirmed over confirm_frames.
        `warm`: the statistical model has had its warm-up (else only the head may propose)."""
        cfg = self.config
        chosen: int | None = None
        chosen_dist: float | None = None
        instant = False
        if warm:
            assert state.lambda_d is not None
            best_id, best = None, math.inf
            for index, track_id in enumerate(ids):
                if track_id not in blocked and float(dists[index]) < best:
                    best_id, best = track_id, float(dists[index])
            # the runner-up is anyone else in view, blacklisted or not: it is how far the other people are
            second = min((float(d) for t, d in zip(ids, dists, strict=True) if t != best_id), default=math.inf)
            clear = math.isfinite(second) and best <= cfg.clear_winner_ratio * second
            accepted = best < state.lambda_d
            # Documented addition: the best must be clearly better than the runner-up (1.0 = the paper).
            if accepted and cfg.ratio_test < 1.0 and math.isfinite(second) and best > cfg.ratio_test * second:
                accepted = False
            # Documented addition: above lambda_d but below clear_winner_gate * lambda_d, a candidate is still
            # accepted when it is much nearer the model than everybody else in view (0 = the paper: never).
            if not accepted and cfg.clear_winner_gate > 0 and best < cfg.clear_winner_gate * state.lambda_d and clear:
                accepted = True
            if best_id is not None and accepted:
                score = float(head_scores[ids.index(best_id)])
                if score < cfg.head_accept:  # NaN (no head yet) compares False: no veto
                    accepted = False
                else:
                    instant = self._head_sure(ids, head_scores, best_id)
            if accepted:
                chosen, chosen_dist = best_id, best
        if chosen is None and cfg.head_alone:
            ranked = [(float(head_scores[i]), -t) for i, t in enumerate(ids) if t not in blocked]
            ranked = [item for item in ranked if math.isfinite(item[0])]
            if ranked:
                top = -max(ranked)[1]  # the highest score; ties: the lowest id
                # the statistics' nearest too (two cues agree, above lambda_d or before the warm-up): a smaller margin will do
                free = [(float(dists[i]), t) for i, t in enumerate(ids) if t not in blocked and math.isfinite(dists[i])]
                nearest = min(free)[1] if free else None
                agree = nearest == top
                margin = cfg.head_agree_margin if agree else cfg.head_margin
                if self._head_sure(ids, head_scores, top, margin, cfg.head_accept if agree else None):
                    chosen = top
                    distance = float(dists[ids.index(top)])
                    chosen_dist = distance if math.isfinite(distance) else None
        if chosen is None:
            if cfg.head_hold and self._still_leading(state.pending_id, ids, head_scores, blocked):
                return None, None, state  # a wavering frame of the waiting candidate: it keeps its count
            return None, None, replace(state, pending_id=None, pending_count=0)
        # Documented addition: the same candidate must win confirm_frames frames in a row (1 = the paper),
        # unless both models agree on it with a margin (the head's `_head_sure` on a candidate the statistics took).
        count = state.pending_count + 1 if state.pending_id == chosen else 1
        if count < (cfg.sure_confirm_frames if instant else cfg.confirm_frames):
            return None, None, replace(state, pending_id=chosen, pending_count=count)
        return chosen, chosen_dist, replace(state, pending_id=None, pending_count=0)

    def _still_leading(
        self, pending: int | None, ids: list[int], head_scores: np.ndarray, blocked: frozenset[int] | set[int]
    ) -> bool:
        """The candidate waiting for confirmation is in view, not blocked, scores >= head_accept and is still the
        head's first choice (a frame of doubt, not a rival)."""
        if pending is None or pending not in ids or pending in blocked:
            return False
        score = float(head_scores[ids.index(pending)])
        others = [float(v) for t, v in zip(ids, head_scores, strict=True) if t != pending and t not in blocked]
        return score >= self.config.head_accept and all(score > v for v in others)

    def _sure_rival(
        self, state: ReidState, ids: list[int], dists: np.ndarray, head_scores: np.ndarray, tracked: int
    ) -> bool:
        """Another track than `tracked` that both models call the target: below lambda_d (after the warm-up) and
        the head sure of it."""
        if state.lambda_d is None or state.updates < self.config.warmup_updates:
            return False
        return any(
            t != tracked and dists[i] < state.lambda_d and self._head_sure(ids, head_scores, t)
            for i, t in enumerate(ids)
        )

    def _head_sure(
        self,
        ids: list[int],
        head_scores: np.ndarray,
        track_id: int,
        margin: float | None = None,
        strong: float | None = None,
    ) -> bool:
        """The head scores `track_id` >= `strong` (head_strong), by `margin` (head_margin) over everybody else in
        view (0 when alone)."""
        cfg = self.config
        score = float(head_scores[ids.index(track_id)])
        if not score >= (cfg.head_strong if strong is None else strong):
            return False
        others = [float(v) for t, v in zip(ids, head_scores, strict=True) if t != track_id]
        return score - max(others, default=0.0) >= (cfg.head_margin if margin is None else margin)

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

    def _may_update(self, source: DecisionSource, distance: float | None, threshold: float | None) -> bool:
        """Documented addition: skip the update when a kept target is far from the model (0 = the paper)."""
        gate = self.config.update_gate
        if gate <= 0 or source != "mot" or threshold is None or distance is None:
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
        entries = {
            track_id: (tenure, look)
            for (track_id, tenure), look in zip(state.blacklist, state.blacklist_looks, strict=True)
        }
        for track_id in ids:
            if track_id == target:
                continue
            if overlaps is not None and overlaps[row[track_id]] > self.config.blacklist_max_iou:
                continue  # a second track on the target itself, not a distractor
            seen = units[row[track_id]]
            if track_id in entries:
                tenure, look = entries[track_id]
                if float(np.dot(look, seen)) >= self.config.blacklist_min_cos:
                    seen = _unit64(look + self.config.blacklist_look_alpha * (seen - look))
                entries[track_id] = (tenure, _readonly(seen))
            else:
                entries[track_id] = (state.tenure, _readonly(seen))
        ordered = sorted(entries.items())
        return replace(
            state,
            blacklist=tuple((track_id, tenure) for track_id, (tenure, _) in ordered),
            blacklist_looks=tuple(look for _, (_, look) in ordered),
        )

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

    def _new_tenure(self, state: ReidState, old_look: np.ndarray | None = None) -> ReidState:
        """Forget the blacklist entries gathered under the identity now known to be wrong; the old ID itself
        becomes a distractor, with the look it shows now (`old_look`), else the model's."""
        keep = [i for i, (_, tenure) in enumerate(state.blacklist) if tenure != state.tenure]
        entries = {state.blacklist[i][0]: (state.blacklist[i][1], state.blacklist_looks[i]) for i in keep}
        look = old_look if old_look is not None else state.mu
        if state.tracked_id is not None and look is not None:
            entries[state.tracked_id] = (state.tenure + 1, _readonly(_unit(look)))
        ordered = sorted(entries.items())
        return replace(
            state,
            blacklist=tuple((track_id, tenure) for track_id, (tenure, _) in ordered),
            blacklist_looks=tuple(look for _, (_, look) in ordered),
            tenure=state.tenure + 1,
        )

    def _drop(self, state: ReidState) -> ReidState:
        """The kept ID no longer looks like the target: let it go and re-identify.

        It is not blacklisted: a drop can be wrong (an occluded crop), and a dropped target that looks
        like itself again is re-adopted through the ordinary re-identification rule. The blacklist entries
        gathered under it are forgotten when `drop_forgets_blacklist` is set.
        """
        if self.config.drop_forgets_blacklist:
            state = self._new_tenure(replace(state, tracked_id=None))
        return replace(state, tracked_id=None, strikes=0, head_strikes=0, pending_id=None, pending_count=0)

    @staticmethod
    def _unblacklist(state: ReidState, track_id: int) -> ReidState:
        keep = [i for i, (entry_id, _) in enumerate(state.blacklist) if entry_id != track_id]
        return replace(
            state,
            blacklist=tuple(state.blacklist[i] for i in keep),
            blacklist_looks=tuple(state.blacklist_looks[i] for i in keep),
        )


class _Units:
    """Row i's unit vector (float64), computed once per frame and only for the rows asked for."""

    def __init__(self, vectors: np.ndarray) -> None:
        self._vectors = vectors
        self._as_float64: np.ndarray | None = None
        self._units: dict[int, np.ndarray] = {}

    def __getitem__(self, row: int) -> np.ndarray:
        unit = self._units.get(row)
        if unit is None:
            if self._as_float64 is None:  # one conversion for all rows; a row is what _unit would convert
                self._as_float64 = np.asarray(self._vectors, dtype=np.float64)
            unit = self._units[row] = _unit64(self._as_float64[row])
        return unit


def _unit(vector: np.ndarray) -> np.ndarray:
    return _unit64(np.asarray(vector, dtype=np.float64))


def _unit64(vector: np.ndarray) -> np.ndarray:
    # sqrt(x . x) is exactly what np.linalg.norm computes for a 1-D vector, without its Python overhead
    norm = math.sqrt(float(vector.dot(vector)))
    return vector / norm if norm > 0 else vector
