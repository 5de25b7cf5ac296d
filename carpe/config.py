"""Pipeline configuration: one frozen dataclass per stage, loaded from TOML, overridable with key=value.

Every gap the papers leave open is a field here, with the paper's own behaviour named beside it,
so that a variant can restore the paper's literal reading (see README, "Gaps in the papers").
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar, get_type_hints

from carpe.errors import UsageError

# Every setting declares the stage whose output it changes (`setting`): a replay (replay/engine.py) starts at the
# earliest stage its variant changes and reads everything upstream of it from the recording.
PIPELINE_STAGES = ("detector", "tracker", "extractor", "decision")  # earliest first
FACE_FINDING = "faces"  # which faces are found: they are recomputed from the frames (then the decisions)
FACE_MATCHING = "face-matching"  # how the found faces are matched: the recorded face vectors are re-matched
NO_OUTPUT = "none"  # how the work is scheduled or a session is written: no output changes
SETTING_STAGES = (*PIPELINE_STAGES, FACE_FINDING, FACE_MATCHING, NO_OUTPUT)

_T = TypeVar("_T")


def setting(default: _T, stage: str) -> _T:
    """A config field: its default and the stage whose output it changes (one of SETTING_STAGES)."""
    if stage not in SETTING_STAGES:
        raise ValueError(f"setting stage {stage!r}: expected one of {', '.join(SETTING_STAGES)}")
    return field(default=default, metadata={"stage": stage})


@dataclass(frozen=True)
class DetectorConfig:
    model: str = setting("yolox_nano_416x416", "detector")
    input_size: int = setting(416, "detector")
    score_threshold: float = setting(0.3, "detector")  # obj * cls score a person box must reach
    nms_iou: float = setting(0.45, "detector")
    min_box_height: float = setting(0.0, "detector")  # pixels; smaller boxes are dropped
    threads: int = setting(1, "detector")
    # Decode and detect the next frame in a background thread while the tracker, extractor and
    # re-identifier work on this one. Outputs are identical either way; only throughput changes.
    prefetch: bool = setting(True, "none")


@dataclass(frozen=True)
class TrackerConfig:
    """ByteTrack (Zhang et al., ECCV 2022) with its published defaults."""

    high_threshold: float = setting(0.5, "tracker")  # first association uses detections above this
    low_threshold: float = setting(0.1, "tracker")  # second association uses the rest above this
    new_track_threshold: float = setting(0.6, "tracker")  # an unmatched detection starts a track above this
    match_iou: float = setting(0.8, "tracker")  # first association: maximum 1 - IoU cost
    second_match_iou: float = setting(0.5, "tracker")  # second association: maximum 1 - IoU cost
    unconfirmed_match_iou: float = setting(0.7, "tracker")
    track_buffer_frames: int = setting(30, "tracker")  # frames a lost track is kept for re-association
    # Weight IoU by detection score in the first association (ByteTrack MOT17)
    fuse_score: bool = setting(True, "tracker")


@dataclass(frozen=True)
class ExtractorConfig:
    model: str = setting("osnet_x0_25_msmt17", "extractor")
    # "int8" (the weights quantized with onnxruntime's tools: ~1.4x faster, README "Speed"), "torch" (the module
    # itself, trainable) or "onnx" (the registry's ONNX export of the model)
    backend: str = setting("int8", "extractor")
    batch_size: int = setting(16, "extractor")
    # One intra-op thread: on 2 cores a batch of ~7 crops runs faster on one thread than on two (measured
    # in benchmarks/pipeline_speed.py), and the other core is left to the prefetching detector.
    threads: int = setting(1, "extractor")
    normalize: bool = setting(True, "extractor")  # L2-normalise vectors (torchreid does this before matching)
    # A weights file to use instead of the registry's file for `model` (torch backend): an OSNet x0.25
    # checkpoint, e.g. one written by `carpe adapt`. Read with torch.load(weights_only=True), keys checked.
    weights: str = setting("", "extractor")
    # int8: the MOT17 sequence folders (gt/gt.txt + img1/) whose person crops calibrate the quantization, comma-
    # separated; "" = MOT17-02 and MOT17-04 of the data folder (CARPE_DATA). Never a sequence figures are measured on.
    calibration: str = setting("", "extractor")
    # int8: how the weights are quantized (carpe.perception.quantize.RECIPES). "v4": 7-bit weights, which no x86-64
    # or ARM kernel can saturate, the same embeddings on every CPU; "v3" (sessions recorded before v4): 8-bit weights,
    # degraded on x86-64 CPUs without VNNI (the start-up check refuses it there).
    int8_recipe: str = setting("v4", "extractor")


@dataclass(frozen=True)
class ReidConfig:
    """CARPE-ID, Algorithm 1 and eqs. (1)-(6) of Rollo et al.; each gap is a field."""

    enabled: bool = setting(True, "decision")  # False = "MOT only": follow the first ID, never re-identify
    n_max: int = setting(100, "decision")  # upper bound N_max of the DEMA update counter (paper: "a fixed upper bound")
    threshold_k: float = setting(2.0, "decision")  # lambda_d = mu_d + k * sigma_d, eq. (2): k = 2
    # Gap: sigma starts at zero and eq. (1) divides by it. Each sigma_i is floored at this value.
    sigma_floor: float = setting(0.01, "decision")
    # Gap: Algorithm 1 stores a *variance* (compute_var) in sigma and divides by it in eq. (1).
    # "std" divides by sqrt(var) (a true statistical distance); "variance" is the pseudo-code literally.
    distance_scale: str = setting("std", "decision")
    # Gap: lambda_d = mu_d + 2 sigma_d with sigma_d updated from var_d; "std" adds 2 sqrt(var_d),
    # "variance" adds 2 var_d as the pseudo-code does.
    threshold_scale: str = setting("std", "decision")
    # Gap: alpha_damp = 2 / (N * Delta + 1) exceeds 1 when N * Delta < 1. Clamped to at most this.
    alpha_max: float = setting(1.0, "decision")
    # Gap: line 26 updates mu_d with min_dist, which is still MAX_FLOAT when the target kept its MOT
    # ID. "own" uses the target's own distance to the model; "paper" skips the threshold update then
    # (feeding MAX_FLOAT would make lambda_d infinite).
    target_distance: str = setting("own", "decision")
    # Gap: before any update lambda_d is undefined. Re-identification is allowed only after this many
    # model updates; until then the target is followed by its MOT ID alone.
    warmup_updates: int = setting(10, "decision")
    # Gap: mu_d has no value before the first distance; the first distance seeds it and var_d starts
    # here. lambda_d starts undefined (re-identification waits for it) unless initial_lambda_d > 0
    # (needed by target_distance = "paper", which updates the threshold only when re-identifying).
    initial_var_d: float = setting(0.0, "decision")
    initial_lambda_d: float = setting(0.0, "decision")
    blacklist: bool = setting(True, "decision")  # the blacklist manager of section III-B
    # --- documented additions (not in the paper); each can be switched off to get the paper ---
    # A candidate must be the best one below lambda_d in this many consecutive frames before it is
    # adopted (1 = the paper: adopt at once).
    confirm_frames: int = setting(3, "decision")
    # Update the target model only while the kept target's distance is below this multiple of
    # lambda_d (0 = the paper: always update).
    update_gate: float = setting(1.5, "decision")
    # Drop the kept MOT ID (treat the target as lost) after this many consecutive frames in which its
    # distance exceeds drop_gate * lambda_d (0 = the paper: trust the MOT ID unconditionally). Armed after
    # warmup_updates model updates, as re-identification is.
    drop_gate: float = setting(1.2, "decision")
    drop_frames: int = setting(3, "decision")
    # Adopt only if the best candidate's distance is at most this fraction of the second best's
    # (1.0 = the paper: no ratio test).
    ratio_test: float = setting(1.0, "decision")
    # Accept a candidate above lambda_d but below clear_winner_gate * lambda_d when its distance is at
    # most clear_winner_ratio times that of everybody else in view (0 = the paper: never above lambda_d).
    clear_winner_gate: float = setting(2.0, "decision")
    clear_winner_ratio: float = setting(0.7, "decision")
    # Blacklist only IDs whose box overlaps the target's box by at most this IoU; an ID that sits on
    # the target (a duplicate track of the same person) is not blacklisted (1.0 = the paper).
    blacklist_max_iou: float = setting(1.0, "decision")
    # A blacklisted ID blocks re-identification only while its look (unit appearance vector, a running
    # mean with weight blacklist_look_alpha) has cosine >= this to the look it was blacklisted with; a
    # tracker that hands the ID to someone else un-blocks it (-1 = the paper: blocked forever).
    blacklist_min_cos: float = setting(0.6, "decision")
    # Blacklist others only while the kept target's distance is <= blacklist_gate * lambda_d (0 = the
    # paper: whenever the target keeps its MOT ID).
    blacklist_gate: float = setting(1.0, "decision")
    # On a drop, forget the blacklist entries gathered since the last identity change.
    drop_forgets_blacklist: bool = setting(False, "decision")
    blacklist_look_alpha: float = setting(0.2, "decision")
    # --- the learned target model (carpe/reid/head.py), beside the statistical one; head = False is CARPE-ID ---
    # A ridge-regression head over the embeddings, target (1) vs the people beside it (0), learnt from the
    # frames the re-identifier trusts and refitted in closed form (OCL-RPF's heads, Ye et al. 2024).
    head: bool = setting(True, "decision")
    head_short: int = setting(16, "decision")  # short-term memory: the newest samples per label
    # Long-term memory: a reservoir per label of what the short-term one let go
    head_long: int = setting(64, "decision")
    # Ridge penalty (OCL-RPF: 1.0; 0.1 fits the few samples of the first seconds tighter)
    head_alpha: float = setting(0.1, "decision")
    head_min_samples: int = setting(3, "decision")  # samples of each label before the head has a say
    # Negatives are the others in view whose box overlaps the target's by at most this IoU (a crop that
    # shows half the target is no distractor).
    head_neg_max_iou: float = setting(0.3, "decision")
    # The kept ID is dropped after head_drop_frames frames in a row scoring below head_drop (an ID handed
    # to somebody else, or a target that left while the tracker put its ID on a stand-in).
    head_drop: float = setting(0.45, "decision")
    head_drop_frames: int = setting(2, "decision")  # 0 = the head never drops the kept ID
    # A re-identification candidate scoring below head_accept is refused, whatever its distance.
    head_accept: float = setting(0.5, "decision")
    # Evidence that confirms at once: the statistical model accepts the candidate and the head scores it
    # >= head_strong, by head_margin over everybody else in view. Without the statistical model's yes (or
    # before its warm-up), such a candidate is adopted after confirm_frames frames (head_alone).
    head_strong: float = setting(0.6, "decision")
    head_margin: float = setting(0.3, "decision")
    head_alone: bool = setting(True, "decision")
    # ... with this smaller margin when the candidate is also the statistical model's nearest (two cues agree).
    head_agree_margin: float = setting(0.15, "decision")
    # A candidate waiting for confirmation keeps its count through a frame in which it is not sure enough, as
    # long as it stays the head's first choice above head_accept (False: any such frame starts the count again).
    head_hold: bool = setting(True, "decision")
    # Frames a candidate both models are sure of must win in a row (confirm_frames = no faster confirmation).
    sure_confirm_frames: int = setting(1, "decision")
    # Evidence that grows with absence: one more confirmation frame for every this many frames the target has been
    # away (0 = off), at most evidence_max_frames in all.
    evidence_away_frames: int = setting(0, "decision")
    evidence_max_frames: int = setting(10, "decision")
    # Reporting asks what adopting asks: a kept ID the head (when it has a say) scores below head_accept is held
    # but not reported ("no target"), and nobody else is re-identified meanwhile; below head_drop it is let go.
    hold_doubted: bool = setting(True, "decision")
    # An agreeing head choice (the head's first is also the statistics' nearest, above lambda_d or before the
    # warm-up) may be adopted at head_accept instead of head_strong (True: before this release).
    head_agree_accept: bool = setting(False, "decision")
    # A candidate is compared with everyone in view: while one waits for confirmation every track is embedded
    # (blacklisted ones too), and the statistics' candidate must lead the head's scores of all of them.
    compare_everyone: bool = setting(True, "decision")
    # The kept ID is let go at once when it is in doubt (below head_accept) while both models call another
    # track the target (below lambda_d, head sure): the tracker handed the ID over as the target walked on.
    head_switch: bool = setting(True, "decision")
    # A blacklisted ID is not blocked while both models call it the target (below lambda_d, head sure).
    head_unblocks: bool = setting(True, "decision")
    # --- what gets embedded (the extractor is most of a frame's time) ---
    # While the target is kept in view with no candidate waiting, the others in view are embedded only every N
    # frames (track id + frame index divisible by N: their blacklist looks and the head's negatives come at that
    # rate); whenever the target is missing or re-identification is under way, every track is. 0 = every track
    # every frame (the paper). Sessions record which tracks were embedded.
    embed_others_every: int = setting(5, "decision")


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
}


def paper_reid(**changes) -> ReidConfig:
    """The re-identifier exactly as the paper describes it (gaps closed as documented), plus `changes`."""
    return ReidConfig(**{**PAPER_REID, **changes})


@dataclass(frozen=True)
class FaceConfig:
    enabled: bool = setting(False, "faces")
    detector_model: str = setting("face_detection_yunet_2026may", "faces")
    score_threshold: float = setting(0.7, "faces")
    nms_iou: float = setting(0.3, "faces")
    tolerance: float = setting(0.6, "face-matching")  # face_recognition's default: same person if L2 distance <= 0.6
    every_n_frames: int = setting(1, "faces")  # run face detection + embedding every n-th frame (dlib is ~84 ms/face)
    min_face_size: int = setting(20, "faces")  # pixels; smaller faces are ignored (dlib embeddings get unreliable)
    gallery: str = setting("", "face-matching")  # path of a gallery file written by `carpe faces enroll`
    # When a recognised target face lies in a person box the face decides (see README, precedence).
    # Faces of other enrolled people exclude their person box from re-identification.
    exclude_other_faces: bool = setting(True, "decision")


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole intrinsics and mounting, for the target's bearing and ground-plane distance."""

    fx: float = setting(0.0, "decision")  # 0 = not configured: no pose in decisions
    fy: float = setting(0.0, "decision")
    cx: float = setting(0.0, "decision")
    cy: float = setting(0.0, "decision")
    height_m: float = setting(1.0, "decision")  # camera height above the ground plane
    pitch_rad: float = setting(0.0, "decision")  # downward tilt of the optical axis


@dataclass(frozen=True)
class RecordConfig:
    """How `carpe run --record` writes a session (see recorder/). Nothing here changes a decision."""

    compression: str = setting("zstd", "none")  # "zstd", "lz4" or "none", per chunk
    chunk_size: int = setting(1 << 20, "none")  # bytes of messages per chunk; a killed recorder loses at most one chunk
    # "jpeg" (foxglove.CompressedImage), "raw" (foxglove.RawImage) or "none"
    image_format: str = setting("jpeg", "none")
    jpeg_quality: int = setting(90, "none")
    queue_frames: int = setting(64, "none")  # frames waiting for the writer thread before back-pressure applies
    # "block": the frame loop waits for the writer (nothing lost); "drop": the frame is not recorded,
    # and a carpe.v1.DroppedFrame message says so.
    backpressure: str = setting("block", "none")
    snapshot_every: int = setting(100, "none")  # re-identifier state every N frames (and at every identity event)
    split_size_mb: float = setting(0.0, "none")  # start a new numbered file past this size (0 = one file)
    # Start a new numbered file past this much source time (0 = one file)
    split_duration_s: float = setting(0.0, "none")
    # Faces blurred in the recorded images (recorder/privacy.py; never in what the pipeline decides from):
    # "none", "bystanders" (every face but the target's; every face while the target is not known) or "all".
    # "none" by default: a recording is the camera's pixels, which replays from frames verify against (README, "Privacy").
    blur_faces: str = setting("none", "none")

    def __post_init__(self) -> None:
        choices = {
            "compression": ("zstd", "lz4", "none"),
            "image_format": ("jpeg", "raw", "none"),
            "backpressure": ("block", "drop"),
            "blur_faces": ("none", "bystanders", "all"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(f"record.{name}: expected one of {list(allowed)}, got {getattr(self, name)!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"record.jpeg_quality: expected 1..100, got {self.jpeg_quality}")
        for name in ("chunk_size", "queue_frames", "snapshot_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"record.{name}: must be >= 1, got {getattr(self, name)}")
        if self.split_size_mb < 0 or self.split_duration_s < 0:
            raise ConfigError("record.split_size_mb / split_duration_s: must be >= 0 (0 = no splitting)")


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
    """A config file or override names an unknown key or a value of the wrong type."""


def stage_of_setting(key: str) -> str:
    """The stage a dotted setting (`reid.threshold_k`) declares it changes: one of SETTING_STAGES."""
    section, _, name = key.partition(".")
    sections = {f.name: f.default_factory for f in dataclasses.fields(PipelineConfig)}
    if section not in sections:
        raise ConfigError(f"{key}: unknown section {section!r}; known: {sorted(sections)}")
    fields = {f.name: f for f in dataclasses.fields(sections[section])}
    if name not in fields:
        raise ConfigError(f"{key}: unknown key {name!r} in {section}; known: {sorted(fields)}")
    return fields[name].metadata["stage"]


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
    },
    "extractor": {"int8_recipe": "v3"},
}


# Settings removed because their leave-one-out row changed nothing in any cell of the follow suite's robustness
# matrix, each with the setting whose value it now takes: a session recorded with them replays exactly when the
# two agreed (the default), and is refused in one line otherwise.
REMOVED: dict[str, dict[str, str]] = {"reid": {"head_trust": "head_accept"}}


def recorded_config_from_dict(values: dict[str, Any]) -> PipelineConfig:
    """The config a session was recorded with (its `carpe.config` metadata), from any earlier version."""
    values = {key: dict(value) if isinstance(value, dict) else value for key, value in values.items()}
    for section, removed in REMOVED.items():
        recorded = values.get(section)
        for key, now in removed.items():
            if not isinstance(recorded, dict) or key not in recorded:
                continue
            value = recorded.pop(key)
            if value != recorded.get(now, getattr(getattr(PipelineConfig(), section), now)):
                raise ConfigError(
                    f"recorded with {section}.{key}={value!r}, which this carpe removed ({section}.{now} takes its "
                    f"place, recorded {recorded.get(now)!r}): replay it with the carpe release that recorded it"
                )
    for section, settings in LATER_ADDITIONS.items():
        if isinstance(values.get(section), dict):
            for key, value in settings.items():
                values[section].setdefault(key, value)
    return config_from_dict(values)


def section_overrides(config: PipelineConfig, section: str) -> list[str]:
    """`section.key=value` for every value of one section of `config`: applied to a recorded session's config, they
    replay that stage from `config` (e.g. this version's defaults) whatever version recorded the session."""
    return [f"{section}.{key}={value}" for key, value in config.to_dict()[section].items()]


def apply_overrides(config: PipelineConfig, overrides: list[str] | tuple[str, ...]) -> PipelineConfig:
    """Apply `section.key=value` strings, e.g. `reid.threshold_k=2.5`."""
    values = config.to_dict()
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
    return config_from_dict(values)


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> PipelineConfig:
    """Defaults, then the TOML file (if any), then the overrides."""
    config = PipelineConfig() if path is None else config_from_dict(read_toml(path))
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
