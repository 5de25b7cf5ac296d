"""Pipeline configuration: one frozen dataclass per stage, loaded from TOML, overridable with key=value.

Every gap the papers leave open is a field here, with the paper's own behaviour named beside it,
so that a variant can restore the paper's literal reading (see README, "Gaps in the papers").

Every field declares its domain beside it (`setting(default, stage, domain)`), and a section is checked against its
domains and constraints whenever it is built: a --set, a TOML file, a recorded session's config or Python. A value
outside is refused before anything runs, in one line naming where it came from, the key, the value and the domain.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import tomllib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, TypeVar, get_type_hints

from carpe.errors import UsageError

# Every setting declares the stage whose output it changes (`setting`): a replay (replay/engine.py) starts at the
# earliest stage its variant changes and reads everything upstream of it from the recording.
PIPELINE_STAGES = ("detector", "tracker", "extractor", "decision")  # earliest first
FACE_FINDING = "faces"  # which faces are found: they are recomputed from the frames (then the decisions)
FACE_MATCHING = "face-matching"  # how the found faces are matched: the recorded face vectors are re-matched
NO_OUTPUT = "none"  # how the work is scheduled or a session is written: no output changes
SETTING_STAGES = (*PIPELINE_STAGES, FACE_FINDING, FACE_MATCHING, NO_OUTPUT)

_T = TypeVar("_T")


# --- domains: the values each setting may take, declared beside it and checked whenever a config is built ---------


class OutOfDomain(ValueError):
    """A value outside a domain (Domain.check); a config says which setting it was and where it came from."""


class Domain:
    """The values a setting may take: `contains` decides, `describe` says it in words ("a finite number > 0")."""

    def contains(self, value: Any) -> bool:
        raise NotImplementedError

    def describe(self) -> str:
        raise NotImplementedError

    def check(self, value: Any) -> None:
        if not self.contains(value):
            raise OutOfDomain(f"{value!r} is not {self.describe()}")


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)  # True is an int to Python, not to us


@dataclass(frozen=True)
class Number(Domain):
    """A finite number (NaN and infinities never: a threshold of NaN compares false with everything), optionally
    bounded below and above, each bound closed (>=, <=) or open (>, <)."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False

    def contains(self, value: Any) -> bool:
        if not _is_number(value) or not math.isfinite(value):
            return False
        above = self.low is None or (value > self.low if self.low_open else value >= self.low)
        below = self.high is None or (value < self.high if self.high_open else value <= self.high)
        return above and below

    def describe(self) -> str:
        if self.low is not None and self.high is not None:
            left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
            return f"a finite number in {left}{self.low:g}, {self.high:g}{right}"
        if self.low is not None:
            return f"a finite number {'>' if self.low_open else '>='} {self.low:g}"
        if self.high is not None:
            return f"a finite number {'<' if self.high_open else '<='} {self.high:g}"
        return "a finite number"


@dataclass(frozen=True)
class Integer(Domain):
    """An integer (not a bool, not a float), optionally bounded; both bounds closed."""

    low: int | None = None
    high: int | None = None

    def contains(self, value: Any) -> bool:
        if not isinstance(value, int) or isinstance(value, bool):
            return False
        return (self.low is None or value >= self.low) and (self.high is None or value <= self.high)

    def describe(self) -> str:
        if self.low is not None and self.high is not None:
            return f"an integer from {self.low} to {self.high}"
        if self.low is not None:
            return f"an integer >= {self.low}"
        if self.high is not None:
            return f"an integer <= {self.high}"
        return "an integer"


@dataclass(frozen=True, init=False)
class OneOf(Domain):
    """One of a few fixed words."""

    choices: tuple[str, ...]

    def __init__(self, *choices: str) -> None:
        object.__setattr__(self, "choices", choices)

    def contains(self, value: Any) -> bool:
        return isinstance(value, str) and value in self.choices

    def describe(self) -> str:
        return f"one of {', '.join(self.choices)}"


@dataclass(frozen=True)
class Flag(Domain):
    """True or false."""

    def contains(self, value: Any) -> bool:
        return isinstance(value, bool)

    def describe(self) -> str:
        return "true or false"


@dataclass(frozen=True)
class Text(Domain):
    """Free text: a path, a model's registry name (checked where it is resolved). `empty`: whether "" is allowed."""

    empty: bool = True

    def contains(self, value: Any) -> bool:
        return isinstance(value, str) and (self.empty or value != "")

    def describe(self) -> str:
        return "text" if self.empty else "non-empty text"


# The domains most settings share.
FLAG = Flag()
TEXT = Text()  # "" = the default it names
NAME = Text(empty=False)  # a model's registry name
FINITE = Number()
POSITIVE = Number(0.0, low_open=True)
NON_NEGATIVE = Number(0.0)  # 0 = off, for most gates
UNIT = Number(0.0, 1.0)  # a score, an IoU, a fraction, a probability
COSINE = Number(-1.0, 1.0)
COUNT = Integer(0)  # 0 = off, for most counts
AT_LEAST_ONE = Integer(1)


def setting(default: _T, stage: str, domain: Domain) -> _T:
    """A config field: its default, the stage whose output it changes (one of SETTING_STAGES) and its domain."""
    if stage not in SETTING_STAGES:
        raise ValueError(f"setting stage {stage!r}: expected one of {', '.join(SETTING_STAGES)}")
    if not domain.contains(default):
        raise ValueError(f"setting default {default!r} is not {domain.describe()}")
    return field(default=default, metadata={"stage": stage, "domain": domain})


@dataclass(frozen=True)
class Constraint:
    """A rule between settings of one section that each domain alone cannot say (a lower bound above an upper one)."""

    names: tuple[str, ...]  # the section's fields it relates
    holds: Callable[..., bool]  # of their values, in that order
    rule: str  # what must hold, naming the settings


class _Checked:
    """A config section: built only with every value in its setting's domain and every constraint holding, however it
    is built (a --set, a TOML file, a recording, Python)."""

    CONSTRAINTS: ClassVar[tuple[Constraint, ...]] = ()

    def __post_init__(self) -> None:
        check_section(self)


@dataclass(frozen=True)
class DetectorConfig(_Checked):
    model: str = setting("yolox_nano_416x416", "detector", NAME)
    input_size: int = setting(416, "detector", Integer(32))
    score_threshold: float = setting(0.3, "detector", UNIT)  # obj * cls score a person box must reach
    nms_iou: float = setting(0.45, "detector", UNIT)
    min_box_height: float = setting(0.0, "detector", NON_NEGATIVE)  # pixels; smaller boxes are dropped
    threads: int = setting(1, "detector", AT_LEAST_ONE)
    # Decode and detect the next frame in a background thread while the tracker, extractor and
    # re-identifier work on this one. Outputs are identical either way; only throughput changes.
    prefetch: bool = setting(True, "none", FLAG)


@dataclass(frozen=True)
class TrackerConfig(_Checked):
    """ByteTrack (Zhang et al., ECCV 2022) with its published defaults."""

    high_threshold: float = setting(0.5, "tracker", UNIT)  # first association uses detections above this
    low_threshold: float = setting(0.1, "tracker", UNIT)  # second association uses the rest above this
    new_track_threshold: float = setting(0.6, "tracker", UNIT)  # an unmatched detection starts a track above this
    match_iou: float = setting(0.8, "tracker", UNIT)  # first association: maximum 1 - IoU cost
    second_match_iou: float = setting(0.5, "tracker", UNIT)  # second association: maximum 1 - IoU cost
    unconfirmed_match_iou: float = setting(0.7, "tracker", UNIT)
    track_buffer_frames: int = setting(30, "tracker", COUNT)  # frames a lost track is kept for re-association
    # Weight IoU by detection score in the first association (ByteTrack MOT17)
    fuse_score: bool = setting(True, "tracker", FLAG)

    CONSTRAINTS = (
        Constraint(
            ("low_threshold", "high_threshold"),
            lambda low, high: low <= high,
            "tracker.low_threshold must be <= tracker.high_threshold (the second association takes the scores between)",
        ),
    )


@dataclass(frozen=True)
class ExtractorConfig(_Checked):
    model: str = setting("osnet_x0_25_msmt17", "extractor", NAME)
    # "int8" (the weights quantized with onnxruntime's tools: ~1.4x faster, README "Speed"), "torch" (the module
    # itself, trainable) or "onnx" (the registry's ONNX export of the model)
    backend: str = setting("int8", "extractor", OneOf("int8", "torch", "onnx"))
    batch_size: int = setting(16, "extractor", AT_LEAST_ONE)
    # One intra-op thread: on 2 cores a batch of ~7 crops runs faster on one thread than on two (measured
    # in benchmarks/pipeline_speed.py), and the other core is left to the prefetching detector.
    threads: int = setting(1, "extractor", AT_LEAST_ONE)
    normalize: bool = setting(True, "extractor", FLAG)  # L2-normalise vectors (torchreid does this before matching)
    # A weights file to use instead of the registry's file for `model` (torch backend): an OSNet x0.25
    # checkpoint, e.g. one written by `carpe adapt`. Read with torch.load(weights_only=True), keys checked.
    weights: str = setting("", "extractor", TEXT)
    # int8: the MOT17 sequence folders (gt/gt.txt + img1/) whose person crops calibrate the quantization, comma-
    # separated; "" = MOT17-02 and MOT17-04 of the data folder (CARPE_DATA). Never a sequence figures are measured on.
    calibration: str = setting("", "extractor", TEXT)
    # int8: how the weights are quantized (carpe.perception.quantize.RECIPES). "v4": 7-bit weights, which no x86-64
    # or ARM kernel can saturate, the same embeddings on every CPU; "v3" (sessions recorded before v4): 8-bit weights,
    # degraded on x86-64 CPUs without VNNI (the start-up check refuses it there).
    int8_recipe: str = setting("v4", "extractor", OneOf("v3", "v4"))


@dataclass(frozen=True)
class ReidConfig(_Checked):
    """CARPE-ID, Algorithm 1 and eqs. (1)-(6) of Rollo et al.; each gap is a field."""

    enabled: bool = setting(True, "decision", FLAG)  # False = "MOT only": follow the first ID, never re-identify
    # upper bound N_max of the DEMA update counter (paper: "a fixed upper bound")
    n_max: int = setting(100, "decision", AT_LEAST_ONE)
    threshold_k: float = setting(2.0, "decision", POSITIVE)  # lambda_d = mu_d + k * sigma_d, eq. (2): k = 2
    # Gap: sigma starts at zero and eq. (1) divides by it. Each sigma_i is floored at this value.
    sigma_floor: float = setting(0.01, "decision", POSITIVE)
    # Gap: Algorithm 1 stores a *variance* (compute_var) in sigma and divides by it in eq. (1).
    # "std" divides by sqrt(var) (a true statistical distance); "variance" is the pseudo-code literally.
    distance_scale: str = setting("std", "decision", OneOf("std", "variance"))
    # Gap: lambda_d = mu_d + 2 sigma_d with sigma_d updated from var_d; "std" adds 2 sqrt(var_d),
    # "variance" adds 2 var_d as the pseudo-code does.
    threshold_scale: str = setting("std", "decision", OneOf("std", "variance"))
    # Gap: alpha_damp = 2 / (N * Delta + 1) exceeds 1 when N * Delta < 1. Clamped to at most this (2 = never clamped,
    # the pseudo-code literally: alpha_damp is never above 2).
    alpha_max: float = setting(1.0, "decision", Number(0.0, 2.0, low_open=True))
    # Gap: line 26 updates mu_d with min_dist, which is still MAX_FLOAT when the target kept its MOT
    # ID. "own" uses the target's own distance to the model; "paper" skips the threshold update then
    # (feeding MAX_FLOAT would make lambda_d infinite).
    target_distance: str = setting("own", "decision", OneOf("own", "paper"))
    # Gap: before any update lambda_d is undefined. Re-identification is allowed only after this many
    # model updates; until then the target is followed by its MOT ID alone.
    warmup_updates: int = setting(10, "decision", COUNT)
    # Gap: mu_d has no value before the first distance; the first distance seeds it and var_d starts
    # here. lambda_d starts undefined (re-identification waits for it) unless initial_lambda_d > 0
    # (needed by target_distance = "paper", which updates the threshold only when re-identifying).
    initial_var_d: float = setting(0.0, "decision", NON_NEGATIVE)
    initial_lambda_d: float = setting(0.0, "decision", NON_NEGATIVE)
    blacklist: bool = setting(True, "decision", FLAG)  # the blacklist manager of section III-B
    # --- documented additions (not in the paper); each can be switched off to get the paper ---
    # A candidate must be the best one below lambda_d in this many consecutive frames before it is
    # adopted (1 = the paper: adopt at once).
    confirm_frames: int = setting(3, "decision", AT_LEAST_ONE)
    # Update the target model only while the kept target's distance is below this multiple of
    # lambda_d (0 = the paper: always update).
    update_gate: float = setting(1.5, "decision", NON_NEGATIVE)
    # Drop the kept MOT ID (treat the target as lost) after this many consecutive frames in which its
    # distance exceeds drop_gate * lambda_d (0 = the paper: trust the MOT ID unconditionally). Armed after
    # warmup_updates model updates, as re-identification is.
    drop_gate: float = setting(1.2, "decision", NON_NEGATIVE)
    drop_frames: int = setting(3, "decision", AT_LEAST_ONE)
    # Adopt only if the best candidate's distance is at most this fraction of the second best's
    # (1.0 = the paper: no ratio test).
    ratio_test: float = setting(1.0, "decision", Number(0.0, 1.0, low_open=True))
    # Accept a candidate above lambda_d but below clear_winner_gate * lambda_d when its distance is at
    # most clear_winner_ratio times that of everybody else in view (0 = the paper: never above lambda_d).
    clear_winner_gate: float = setting(2.0, "decision", NON_NEGATIVE)
    clear_winner_ratio: float = setting(0.7, "decision", UNIT)
    # Blacklist only IDs whose box overlaps the target's box by at most this IoU; an ID that sits on
    # the target (a duplicate track of the same person) is not blacklisted (1.0 = the paper).
    blacklist_max_iou: float = setting(1.0, "decision", UNIT)
    # A blacklisted ID blocks re-identification only while its look (unit appearance vector, a running
    # mean with weight blacklist_look_alpha) has cosine >= this to the look it was blacklisted with; a
    # tracker that hands the ID to someone else un-blocks it (-1 = the paper: blocked forever).
    blacklist_min_cos: float = setting(0.6, "decision", COSINE)
    # Blacklist others only while the kept target's distance is <= blacklist_gate * lambda_d (0 = the
    # paper: whenever the target keeps its MOT ID).
    blacklist_gate: float = setting(1.0, "decision", NON_NEGATIVE)
    # On a drop, forget the blacklist entries gathered since the last identity change.
    drop_forgets_blacklist: bool = setting(False, "decision", FLAG)
    blacklist_look_alpha: float = setting(0.2, "decision", UNIT)
    # A blacklisted ID out of view for more than this many frames is forgotten: the tracker has dropped it for good
    # (ByteTrack keeps a lost track about a second, track_buffer_frames at 30 fps, and never reuses an ID), so the
    # entry can block nobody. It must exceed that buffer and embed_others_every (how often a blacklisted ID still
    # tracked is embedded, so in view). 0 = never (sessions recorded before it).
    blacklist_forget_frames: int = setting(600, "decision", COUNT)
    # --- the learned target model (carpe/reid/head.py), beside the statistical one; head = False is CARPE-ID ---
    # A ridge-regression head over the embeddings, target (1) vs the people beside it (0), learnt from the
    # frames the re-identifier trusts and refitted in closed form (OCL-RPF's heads, Ye et al. 2024).
    head: bool = setting(True, "decision", FLAG)
    head_short: int = setting(16, "decision", AT_LEAST_ONE)  # short-term memory: the newest samples per label
    # Long-term memory: a reservoir per label of what the short-term one let go
    head_long: int = setting(64, "decision", COUNT)
    # Ridge penalty (OCL-RPF: 1.0; 0.1 fits the few samples of the first seconds tighter)
    head_alpha: float = setting(0.1, "decision", POSITIVE)
    head_min_samples: int = setting(3, "decision", AT_LEAST_ONE)  # samples of each label before the head has a say
    # Negatives are the others in view whose box overlaps the target's by at most this IoU (a crop that
    # shows half the target is no distractor).
    head_neg_max_iou: float = setting(0.3, "decision", UNIT)
    # The kept ID is dropped after head_drop_frames frames in a row scoring below head_drop (an ID handed
    # to somebody else, or a target that left while the tracker put its ID on a stand-in). The head's levels are any
    # finite number: its scores are a regression's, unbounded (about 1 = target); a very low level switches a test off.
    head_drop: float = setting(0.45, "decision", FINITE)
    head_drop_frames: int = setting(2, "decision", COUNT)  # 0 = the head never drops the kept ID
    # A re-identification candidate scoring below head_accept is refused, whatever its distance.
    head_accept: float = setting(0.5, "decision", FINITE)
    # Evidence that confirms at once: the statistical model accepts the candidate and the head scores it
    # >= head_strong, by head_margin over everybody else in view. Without the statistical model's yes (or
    # before its warm-up), such a candidate is adopted after confirm_frames frames (head_alone).
    head_strong: float = setting(0.6, "decision", FINITE)
    head_margin: float = setting(0.3, "decision", NON_NEGATIVE)
    head_alone: bool = setting(True, "decision", FLAG)
    # ... with this smaller margin when the candidate is also the statistical model's nearest (two cues agree).
    head_agree_margin: float = setting(0.15, "decision", NON_NEGATIVE)
    # A candidate waiting for confirmation keeps its count through a frame in which it is not sure enough, as
    # long as it stays the head's first choice above head_accept (False: any such frame starts the count again).
    head_hold: bool = setting(True, "decision", FLAG)
    # Frames a candidate both models are sure of must win in a row (confirm_frames = no faster confirmation).
    sure_confirm_frames: int = setting(1, "decision", AT_LEAST_ONE)
    # Evidence that grows with absence: one more confirmation frame for every this many frames the target has been
    # away (0 = off), at most evidence_max_frames in all.
    evidence_away_frames: int = setting(0, "decision", COUNT)
    evidence_max_frames: int = setting(10, "decision", AT_LEAST_ONE)
    # Reporting asks what adopting asks: a kept ID the head (when it has a say) scores below head_accept is held
    # but not reported ("no target"), and nobody else is re-identified meanwhile; below head_drop it is let go.
    hold_doubted: bool = setting(True, "decision", FLAG)
    # An agreeing head choice (the head's first is also the statistics' nearest, above lambda_d or before the
    # warm-up) may be adopted at head_accept instead of head_strong (True: before this release).
    head_agree_accept: bool = setting(False, "decision", FLAG)
    # A candidate is compared with everyone in view: while one waits for confirmation every track is embedded
    # (blacklisted ones too), and the statistics' candidate must lead the head's scores of all of them.
    compare_everyone: bool = setting(True, "decision", FLAG)
    # The kept ID is let go at once when it is in doubt (below head_accept) while both models call another
    # track the target (below lambda_d, head sure): the tracker handed the ID over as the target walked on.
    head_switch: bool = setting(True, "decision", FLAG)
    # A blacklisted ID is not blocked while both models call it the target (below lambda_d, head sure).
    head_unblocks: bool = setting(True, "decision", FLAG)
    # Probation: for this many frames after a re-identification the adopted ID is reported but not trusted: neither
    # model learns from it and nobody is blacklisted beside it, and the moment the head (with a say) scores someone
    # else in view clearly higher (probation_head_band), or scores it below head_drop, it is rejected: let go and
    # blacklisted with the look it shows. A wrong adoption is undone before the models learn the stranger, instead
    # of being learnt for good (0 = off: sessions recorded before it).
    probation_frames: int = setting(10, "decision", COUNT)
    # On probation the statistics have a say too: a track of this frame's view whose eq. (1) distance is below
    # probation_rival_ratio times the ID's own, and that the head scores at most probation_rival_band below it, is
    # a rival both models find at least as likely, and the ID is rejected (0 = off: sessions recorded before it).
    probation_rival_ratio: float = setting(0.9, "decision", UNIT)
    probation_rival_band: float = setting(0.1, "decision", NON_NEGATIVE)
    # The head's rival on probation must score at least this much above the ID to reject it: adopting asked the ID
    # to lead everyone in view on the head, rejecting asks the rival to lead it by more (hysteresis), so that two
    # people the head scores alike do not throw the ID out in turn (0 = any higher score: sessions recorded before
    # it). market1501 pets 5+9: the target, re-identified, was rejected for a look-alike the head scored 0.04 higher.
    probation_head_band: float = setting(0.2, "decision", NON_NEGATIVE)
    # A blacklisted ID that the head un-blocks (head_unblocks) is a known distractor: it must win confirm_frames
    # frames in a row, never be confirmed at once (False: sessions recorded before it).
    unblocked_waits: bool = setting(True, "decision", FLAG)
    # Before the warm-up, while the head has no say yet (a picked track that dies in its first frames, as at a low
    # frame rate), the statistics may re-identify a clear winner: a track that is not blacklisted and is nearer
    # the model than clear_winner_ratio times everybody else in view, for confirm_frames frames in a row, then on
    # probation (False: sessions recorded before it; nobody is re-identified before the warm-up but by the head).
    cold_reid: bool = setting(True, "decision", FLAG)
    # The drop gate asks how far the kept ID is from the statistical model, which does not learn past update_gate:
    # a target whose look has moved away from it is struck however clearly it is everyone's best. A frame in which
    # the head is sure of the kept ID (head_strong, head_margin over everyone embedded) and the statistics put it
    # nearer than each of at least this many other tracks compared is no strike (0 = off: sessions recorded before
    # it). With fewer people to compare, being the nearest says little. While the gate counts against the kept ID,
    # every track is embedded, so that everyone can be compared.
    vouch_others: int = setting(4, "decision", COUNT)
    # An ID the drop gate let go is taken back by the head alone only on a frame that vouches for it (above): the
    # gate lets a stranger go whom the head alone adopted while the statistics were against him, and the head
    # took him back three frames at a time (False: sessions recorded before it).
    gate_memory: bool = setting(True, "decision", FLAG)
    # An ID the drop gate let go while it was on probation (the evidence that adopted it did not hold) is not taken
    # back by the statistics' clear winner above lambda_d either, but on a frame that vouches for it, once lambda_d
    # rests on its full memory (n_d = n_max; a lambda_d from a few distances is tight, and a young model's target
    # stands above it). False: sessions recorded before it.
    probation_gate_memory: bool = setting(True, "decision", FLAG)
    # The update gate is armed after the warm-up (warmup_updates), as the drop gate is: a lambda_d made from the
    # first few distances can be far tighter than the target's own spread (another embedding's scale), and a model
    # refused its first updates never warms up (False: sessions recorded before it; the gate from the first update).
    update_gate_warm: bool = setting(True, "decision", FLAG)
    # head_hold also keeps the count of a waiting candidate that the blacklist blocks again: a blacklisted ID the
    # head un-blocked on one frame (both models called it the target) and not on the next, while it stays the
    # head's first choice above head_accept. It must still be chosen on confirm_frames frames (False: sessions
    # recorded before it; a re-blocked candidate started again from nothing).
    hold_blocked: bool = setting(True, "decision", FLAG)
    # On probation the head rejects an ID on one frame below head_drop only in the first N frames (a stranger
    # adopted on a lucky frame scores low at once); later, as a kept ID is let go, after head_drop_frames frames in
    # a row (0 = one frame for the whole probation: sessions recorded before it).
    probation_head_frames: int = setting(3, "decision", COUNT)
    # Before the warm-up (warmup_updates), from this many model updates on, the statistics' candidate (below
    # lambda_d, as after it) is taken when the head also leads it by head_agree_margin above head_accept: two cues
    # agree where neither may speak alone yet. It waits confirm_frames, never confirmed at once, then probation
    # (0 = off: sessions recorded before it; nobody is re-identified before the warm-up but by a head that is sure).
    early_reid_updates: int = setting(6, "decision", COUNT)
    # After the target has been away more than this many frames (ReidState.away), a re-identification confirmed
    # at once is reported from its second frame: the adopted ID goes on probation unreported ("pending"), and is
    # followed only if probation's first frame keeps it. A look-alike scoring sure on one frame long after the
    # target left is undone before it is followed; a target back after so long waits one frame more (0 = off:
    # sessions recorded before it). Frames, not seconds: at half the frame rate it is twice as long.
    long_away_frames: int = setting(50, "decision", COUNT)
    # While the target is missing, a track that both models put first for this many frames in a row is adopted,
    # blacklisted or not, and above lambda_d up to clear_winner_gate times it: the statistics' nearest of everyone in
    # view (one other at least), nearer than leader_ratio times the runner-up, and the head's first choice by
    # leader_margin above head_accept. Evidence held over time where no single frame is clear enough: the target
    # under an ID that a tracker swap or a wrong rejection blacklisted, or with a look the statistical model has
    # not learnt (it learns nothing on probation). It goes on probation as any re-identification (0 = off: sessions
    # recorded before it). Chosen once, not swept; the README gives the suite with other values.
    leader_frames: int = setting(10, "decision", COUNT)
    leader_ratio: float = setting(0.9, "decision", Number(0.0, 1.0, low_open=True))
    leader_margin: float = setting(0.2, "decision", NON_NEGATIVE)
    # An ID rejected on probation is never un-blocked by the head (head_unblocks): it was tried and failed, and
    # the head's sure frames are what adopted it. Only leading both models for leader_frames frames takes it back
    # (False: sessions recorded before it).
    rejected_stay_blocked: bool = setting(True, "decision", FLAG)
    # A track the head has scored below head_accept in this many frames in a row, in view all along and touching
    # nobody's box (so that the tracker cannot have handed its ID to someone else), is known to be someone else for
    # as long as it stays in view untouched: re-identification passes it over, and only leading both models for
    # leader_frames frames adopts it. A look-alike the head has watched for seconds is not taken on the frames it
    # comes to resemble the target (0 = off: sessions recorded before it).
    known_other_frames: int = setting(30, "decision", COUNT)
    # --- what gets embedded (the extractor is most of a frame's time) ---
    # While the target is kept in view with no candidate waiting, the others in view are embedded only every N
    # frames (track id + frame index divisible by N: their blacklist looks and the head's negatives come at that
    # rate); whenever the target is missing or re-identification is under way, every track is. 0 = every track
    # every frame (the paper). Sessions record which tracks were embedded.
    embed_others_every: int = setting(5, "decision", COUNT)
    # While the target is missing, the blacklisted tracks are embedded every frame too: any of them may be the
    # target (a tracker swap hands a distractor's ID to it), and a candidate is compared with everyone in view
    # (False: every embed_others_every frames, which is when one could show it no longer holds its distractor:
    # sessions recorded before it).
    embed_blacklisted: bool = setting(True, "decision", FLAG)
    # Each embedding rounded to int8 codes times a power of two before anything decides on it
    # (carpe/perception/compact.py): what a recording stores exactly, in a quarter of float32's bytes. Rounding is
    # idempotent, so a replay of a session recorded without it rounds the recorded vectors and decides as a live
    # run with it (a decision-stage setting).
    compact_embeddings: bool = setting(True, "decision", FLAG)

    CONSTRAINTS = (
        Constraint(
            ("head_min_samples", "head_short", "head_long"),
            lambda least, short, long: least <= short + long,
            "reid.head_min_samples must be <= reid.head_short + reid.head_long (the head keeps no more samples of a "
            "label, so it would never be fitted)",
        ),
        Constraint(
            ("blacklist_forget_frames", "embed_others_every"),
            lambda forget, every: forget == 0 or forget > every,
            "reid.blacklist_forget_frames must be 0 (never) or more than reid.embed_others_every (a blacklisted ID "
            "still tracked is seen only when it is embedded, so it would be forgotten while in view)",
        ),
    )


PAPER_REID = {
    # Algorithm 1 read literally: every documented addition off, k = 2.
    "threshold_k": 2.0,
    "confirm_frames": 1,
    "update_gate": 0.0,
    "drop_gate": 0.0,
    "ratio_test": 1.0,
    "clear_winner_gate": 0.0,
    "blacklist_max_iou": 1.0,
    "blacklist_min_cos": -1.0,
    "blacklist_gate": 0.0,
    "drop_forgets_blacklist": False,
    "head": False,
    "compact_embeddings": False,  # the extractor's float vectors, as the paper uses them
    "probation_frames": 0,  # an adopted ID is trusted and learnt at once
    "cold_reid": False,  # nobody re-identified before the model's warm-up
}


def paper_reid(**changes) -> ReidConfig:
    """The re-identifier exactly as the paper describes it (gaps closed as documented), plus `changes`."""
    return ReidConfig(**{**PAPER_REID, **changes})


@dataclass(frozen=True)
class FaceConfig(_Checked):
    enabled: bool = setting(False, "faces", FLAG)
    detector_model: str = setting("face_detection_yunet_2026may", "faces", NAME)
    score_threshold: float = setting(0.7, "faces", UNIT)
    nms_iou: float = setting(0.3, "faces", UNIT)
    # face_recognition's default: same person if L2 distance <= 0.6
    tolerance: float = setting(0.6, "face-matching", POSITIVE)
    # run face detection + embedding every n-th frame (dlib is ~84 ms/face)
    every_n_frames: int = setting(1, "faces", AT_LEAST_ONE)
    # pixels; smaller faces are ignored (dlib embeddings get unreliable)
    min_face_size: int = setting(20, "faces", COUNT)
    gallery: str = setting("", "face-matching", TEXT)  # path of a gallery file written by `carpe faces enroll`
    # When a recognised target face lies in a person box the face decides (see README, precedence).
    # Faces of other enrolled people exclude their person box from re-identification.
    exclude_other_faces: bool = setting(True, "decision", FLAG)


@dataclass(frozen=True)
class CameraConfig(_Checked):
    """Pinhole intrinsics and mounting, for the target's bearing and ground-plane distance."""

    fx: float = setting(0.0, "decision", NON_NEGATIVE)  # 0 = not configured: no pose in decisions
    fy: float = setting(0.0, "decision", NON_NEGATIVE)
    cx: float = setting(0.0, "decision", FINITE)
    cy: float = setting(0.0, "decision", FINITE)
    height_m: float = setting(1.0, "decision", POSITIVE)  # camera height above the ground plane
    # downward tilt of the optical axis, radians; at +-pi/2 or beyond the ground-plane distance changes sign
    pitch_rad: float = setting(0.0, "decision", Number(-math.pi / 2, math.pi / 2, low_open=True, high_open=True))

    CONSTRAINTS = (
        Constraint(
            ("fx", "fy"),
            lambda fx, fy: fx == 0 or fy > 0,
            "camera fx and fy must be positive once camera.fx is set (fx = 0 means not configured)",
        ),
    )


@dataclass(frozen=True)
class RecordConfig(_Checked):
    """How `carpe run --record` writes a session (see recorder/). Nothing here changes a decision."""

    compression: str = setting("zstd", "none", OneOf("zstd", "lz4", "none"))  # "zstd", "lz4" or "none", per chunk
    # bytes of messages per chunk; a killed recorder loses at most one chunk
    chunk_size: int = setting(1 << 20, "none", AT_LEAST_ONE)
    # "h264" (foxglove.CompressedVideo, recorder/video.py), "jpeg" (foxglove.CompressedImage), "raw"
    # (foxglove.RawImage) or "none"
    image_format: str = setting("h264", "none", OneOf("h264", "jpeg", "raw", "none"))
    jpeg_quality: int = setting(90, "none", Integer(1, 100))
    # h264: a keyframe at every frame index that is a multiple of this (a seek, a range or a lost chunk decodes from
    # the one before: 2 s at 10 fps); snapshot_every being a multiple of it puts the periodic snapshots on keyframes
    keyframe_every: int = setting(20, "none", Integer(1, 1000))
    # h264: libx264's constant rate factor (lower: larger and closer to the camera; 28 fits an hour of PETS in 0.3 GB)
    video_crf: int = setting(28, "none", Integer(0, 51))
    # frames waiting for the writer thread before back-pressure applies
    queue_frames: int = setting(64, "none", AT_LEAST_ONE)
    # "block": the frame loop waits for the writer (nothing lost); "drop": the frame is not recorded,
    # and a carpe.v1.DroppedFrame message says so.
    backpressure: str = setting("block", "none", OneOf("block", "drop"))
    # re-identifier state every N frames (and at every identity event)
    snapshot_every: int = setting(100, "none", AT_LEAST_ONE)
    split_size_mb: float = setting(0.0, "none", NON_NEGATIVE)  # start a new numbered file past this size (0 = one file)
    # Start a new numbered file past this much source time (0 = one file)
    split_duration_s: float = setting(0.0, "none", NON_NEGATIVE)
    # Faces blurred in the recorded images (recorder/privacy.py; never in what the pipeline decides from):
    # "none", "bystanders" (every face but the target's; every face while the target is not known) or "all".
    # "none" by default: a recording is the camera's pixels, which replays from frames verify against (README, "Privacy").
    blur_faces: str = setting("none", "none", OneOf("none", "bystanders", "all"))
    # The recorder embeds, on its own thread, the tracks the decisions did not need (reid.embed_others_every), so
    # that any reid.* variant replays from the decision stage, exactly (recorder/completion.py; int8 extractor only).
    embed_every_track: bool = setting(True, "none", FLAG)


@dataclass(frozen=True)
class PipelineConfig:
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    extractor: ExtractorConfig = field(default_factory=ExtractorConfig)
    reid: ReidConfig = field(default_factory=ReidConfig)
    faces: FaceConfig = field(default_factory=FaceConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    record: RecordConfig = field(default_factory=RecordConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


class ConfigError(UsageError):
    """A config file or override names an unknown key, a value of the wrong type or one outside its domain."""


class DomainError(ConfigError):
    """Settings outside their domain, or settings that break a constraint, said with where their values came from
    (`where`: e.g. the --set that gave them; by default `key=value` of each)."""

    def __init__(self, values: dict[str, Any], rule: str, where: str | None = None) -> None:
        self.values = values  # dotted key -> value: the settings at fault
        self.rule = rule  # what they must be: "reid.threshold_k must be a finite number > 0"
        super().__init__(f"{where or _assignments(values)}: {rule}")


def _assignments(values: dict[str, Any], sign: str = "=") -> str:
    return ", ".join(f"{key}{sign}{value!r}" for key, value in values.items())


@contextmanager
def _values_from(where: Callable[[dict[str, Any]], str]) -> Iterator[None]:
    """Say where the values of a DomainError raised inside came from: an override, a file, a recording."""
    try:
        yield
    except DomainError as error:
        raise DomainError(error.values, error.rule, where(error.values)) from None


@functools.cache
def _section_names() -> dict[type, str]:
    return {f.default_factory: f.name for f in dataclasses.fields(PipelineConfig)}


def check_section(section: Any) -> None:
    """Every value of a config section in its setting's domain, and the section's constraints holding; else a
    DomainError naming the settings, their values and what they must be."""
    prefix = _section_names().get(type(section), type(section).__name__)
    for item in dataclasses.fields(section):
        value, domain = getattr(section, item.name), item.metadata["domain"]
        if not domain.contains(value):
            key = f"{prefix}.{item.name}"
            raise DomainError({key: value}, f"{key} must be {domain.describe()}")
    for constraint in type(section).CONSTRAINTS:
        values = [getattr(section, name) for name in constraint.names]
        if not constraint.holds(*values):
            raise DomainError(
                {f"{prefix}.{n}": v for n, v in zip(constraint.names, values, strict=True)}, constraint.rule
            )


def _field_of_setting(key: str) -> dataclasses.Field:
    section, _, name = key.partition(".")
    sections = {f.name: f.default_factory for f in dataclasses.fields(PipelineConfig)}
    if section not in sections:
        raise ConfigError(f"{key}: unknown section {section!r}; known: {sorted(sections)}")
    fields = {f.name: f for f in dataclasses.fields(sections[section])}
    if name not in fields:
        raise ConfigError(f"{key}: unknown key {name!r} in {section}; known: {sorted(fields)}")
    return fields[name]


def stage_of_setting(key: str) -> str:
    """The stage a dotted setting (`reid.threshold_k`) declares it changes: one of SETTING_STAGES."""
    return _field_of_setting(key).metadata["stage"]


def domain_of_setting(key: str) -> Domain:
    """The values a dotted setting (`reid.threshold_k`) may take."""
    return _field_of_setting(key).metadata["domain"]


def _build(cls, values: dict[str, Any], where: str):
    hints = get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known: {sorted(known)}")
    kwargs = {}
    for name, value in values.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}.{name}: expected a table, got {value!r}")
            kwargs[name] = _build(hint, value, f"{where}.{name}")
        else:
            kwargs[name] = _coerce(value, hint, f"{where}.{name}")
    return cls(**kwargs)


def _coerce(value: Any, hint: Any, where: str) -> Any:
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0"):
            return value.lower() in ("true", "1")
    elif hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                pass
    elif hint is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
    elif hint is str:
        if isinstance(value, str):
            return value
    raise ConfigError(f"{where}: expected {getattr(hint, '__name__', hint)}, got {value!r}")


def config_from_dict(values: dict[str, Any]) -> PipelineConfig:
    return _build(PipelineConfig, values, "config")


# Settings added after sessions were first recorded, with the value that reproduces what a session recorded
# without them decided. A recorded config holds every setting of its version, so it lacks one only when it
# predates it: replaying such a session's own variant must still give its recorded decisions.
LATER_ADDITIONS: dict[str, dict[str, Any]] = {
    "reid": {
        "head": False,
        "embed_others_every": 0,
        "hold_doubted": False,
        "head_agree_accept": True,
        "compare_everyone": False,
        "compact_embeddings": False,
        "probation_frames": 0,
        "blacklist_forget_frames": 0,
        "probation_rival_ratio": 0.0,
        "unblocked_waits": False,
        "cold_reid": False,
        "vouch_others": 0,
        "gate_memory": False,
        "probation_gate_memory": False,
        "update_gate_warm": False,
        "hold_blocked": False,
        "probation_head_frames": 0,
        "early_reid_updates": 0,
        "long_away_frames": 0,
        "leader_frames": 0,
        "rejected_stay_blocked": False,
        "known_other_frames": 0,
        "probation_head_band": 0.0,
        "embed_blacklisted": False,
    },
    "extractor": {"int8_recipe": "v3"},
    "record": {"embed_every_track": False},
}


@dataclass(frozen=True)
class Fixed:
    """What a removed setting is now: this value, built into the rule (not another setting's)."""

    value: Any


# Settings removed because their leave-one-out row changed nothing in any cell of the follow suite's robustness
# matrix, each with the setting whose value it now takes, or the value it now has (`Fixed`): a session recorded
# with them replays exactly when the two agree, and is refused in one line otherwise. head_trust agreed with
# head_accept in every session (its default); head_lead (0.05: a candidate must lead everyone on the head by more
# than that) is now 0, a lead of any size, as in every session recorded before it was added.
REMOVED: dict[str, dict[str, str | Fixed]] = {"reid": {"head_trust": "head_accept", "head_lead": Fixed(0.0)}}


def recorded_config_from_dict(values: dict[str, Any]) -> PipelineConfig:
    """The config a session was recorded with (its `carpe.config` metadata), from any earlier version."""
    values = {key: dict(value) if isinstance(value, dict) else value for key, value in values.items()}
    for section, removed in REMOVED.items():
        recorded = values.get(section)
        for key, now in removed.items():
            if not isinstance(recorded, dict) or key not in recorded:
                continue
            value = recorded.pop(key)
            if isinstance(now, Fixed):
                if value != now.value:
                    raise ConfigError(
                        f"recorded with {section}.{key}={value!r}, which this carpe removed (it now decides as "
                        f"{section}.{key}={now.value!r} did): replay it with the carpe release that recorded it"
                    )
            elif value != recorded.get(now, getattr(getattr(PipelineConfig(), section), now)):
                raise ConfigError(
                    f"recorded with {section}.{key}={value!r}, which this carpe removed ({section}.{now} takes its "
                    f"place, recorded {recorded.get(now)!r}): replay it with the carpe release that recorded it"
                )
    for section, settings in LATER_ADDITIONS.items():
        if isinstance(values.get(section), dict):
            for key, value in settings.items():
                values[section].setdefault(key, value)
    # A replay would decide on a recorded value that this carpe refuses: the session is refused instead.
    with _values_from(lambda bad: f"recorded with {_assignments(bad)}, which this carpe refuses"):
        return config_from_dict(values)


def section_overrides(config: PipelineConfig, section: str) -> list[str]:
    """`section.key=value` for every value of one section of `config`: applied to a recorded session's config, they
    replay that stage from `config` (e.g. this version's defaults) whatever version recorded the session."""
    return [f"{section}.{key}={value}" for key, value in config.to_dict()[section].items()]


def apply_overrides(config: PipelineConfig, overrides: list[str] | tuple[str, ...]) -> PipelineConfig:
    """Apply `section.key=value` strings, e.g. `reid.threshold_k=2.5`; a value outside its domain is refused naming
    the --set that gave it."""
    values = config.to_dict()
    given: dict[str, str] = {}  # dotted key -> the last override that set it
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected section.key=value")
        key, raw = item.split("=", 1)
        parts = key.strip().split(".")
        node = values
        for part in parts[:-1]:
            if part not in node or not isinstance(node[part], dict):
                raise ConfigError(f"override {item!r}: unknown section {part!r}")
            node = node[part]
        if parts[-1] not in node:
            raise ConfigError(f"override {item!r}: unknown key {parts[-1]!r} in {'.'.join(parts[:-1]) or 'config'}")
        node[parts[-1]] = raw.strip()
        given[".".join(parts)] = f"{'.'.join(parts)}={raw.strip()}"

    def where(bad: dict[str, Any]) -> str:
        return ", ".join(f"--set {given[key]}" if key in given else _assignments({key: bad[key]}) for key in bad)

    with _values_from(where):
        return config_from_dict(values)


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> PipelineConfig:
    """Defaults, then the TOML file (if any), then the overrides; every value checked against its domain."""
    config = PipelineConfig()
    if path is not None:
        with _values_from(lambda bad: f"{path}: {_assignments(bad, ' = ')}"):
            config = config_from_dict(read_toml(path))
    return apply_overrides(config, overrides) if overrides else config


def read_toml(path: str | Path, kind: str = "config") -> dict[str, Any]:
    """A TOML file's tables; a missing or malformed file is a ConfigError naming it."""
    path = Path(path)
    try:
        with path.open("rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise ConfigError(f"{kind} file not found: {path}") from None
    except tomllib.TOMLDecodeError as error:
        raise ConfigError(f"{kind} file {path} is not valid TOML: {error}") from None
