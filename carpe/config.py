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
from typing import Any, get_type_hints

from carpe.errors import UsageError


@dataclass(frozen=True)
class DetectorConfig:
    model: str = "yolox_nano_416x416"
    input_size: int = 416
    score_threshold: float = 0.3  # obj * cls score a person box must reach
    nms_iou: float = 0.45
    min_box_height: float = 0.0  # pixels; smaller boxes are dropped
    threads: int = 1
    # Decode and detect the next frame in a background thread while the tracker, extractor and
    # re-identifier work on this one. Outputs are identical either way; only throughput changes.
    prefetch: bool = True


@dataclass(frozen=True)
class TrackerConfig:
    """ByteTrack (Zhang et al., ECCV 2022) with its published defaults."""

    high_threshold: float = 0.5  # first association uses detections above this
    low_threshold: float = 0.1  # second association uses the rest above this
    new_track_threshold: float = 0.6  # an unmatched detection starts a track above this
    match_iou: float = 0.8  # first association: maximum 1 - IoU cost
    second_match_iou: float = 0.5  # second association: maximum 1 - IoU cost
    unconfirmed_match_iou: float = 0.7
    track_buffer_frames: int = 30  # frames a lost track is kept for re-association
    fuse_score: bool = True  # weight IoU by detection score in the first association (ByteTrack MOT17)


@dataclass(frozen=True)
class ExtractorConfig:
    model: str = "osnet_x0_25_msmt17"
    # "int8" (the weights quantized with onnxruntime's tools: ~1.4x faster, README "Speed"), "torch" (the module
    # itself, trainable) or "onnx" (the registry's ONNX export of the model)
    backend: str = "int8"
    batch_size: int = 16
    # One intra-op thread: on 2 cores a batch of ~7 crops runs faster on one thread than on two (measured
    # in benchmarks/pipeline_speed.py), and the other core is left to the prefetching detector.
    threads: int = 1
    normalize: bool = True  # L2-normalise vectors (torchreid does this before matching)
    # A weights file to use instead of the registry's file for `model` (torch backend): an OSNet x0.25
    # checkpoint, e.g. one written by `carpe adapt`. Read with torch.load(weights_only=True), keys checked.
    weights: str = ""
    # int8: the MOT17 sequence folders (gt/gt.txt + img1/) whose person crops calibrate the quantization, comma-
    # separated; "" = MOT17-02 and MOT17-04 of the data folder (CARPE_DATA). Never a sequence figures are measured on.
    calibration: str = ""


@dataclass(frozen=True)
class ReidConfig:
    """CARPE-ID, Algorithm 1 and eqs. (1)-(6) of Rollo et al.; each gap is a field."""

    enabled: bool = True  # False = "MOT only": follow the first ID, never re-identify
    n_max: int = 100  # upper bound N_max of the DEMA update counter (paper: "a fixed upper bound")
    threshold_k: float = 2.0  # lambda_d = mu_d + k * sigma_d, eq. (2): k = 2
    # Gap: sigma starts at zero and eq. (1) divides by it. Each sigma_i is floored at this value.
    sigma_floor: float = 0.01
    # Gap: Algorithm 1 stores a *variance* (compute_var) in sigma and divides by it in eq. (1).
    # "std" divides by sqrt(var) (a true statistical distance); "variance" is the pseudo-code literally.
    distance_scale: str = "std"
    # Gap: lambda_d = mu_d + 2 sigma_d with sigma_d updated from var_d; "std" adds 2 sqrt(var_d),
    # "variance" adds 2 var_d as the pseudo-code does.
    threshold_scale: str = "std"
    # Gap: alpha_damp = 2 / (N * Delta + 1) exceeds 1 when N * Delta < 1. Clamped to at most this.
    alpha_max: float = 1.0
    # Gap: line 26 updates mu_d with min_dist, which is still MAX_FLOAT when the target kept its MOT
    # ID. "own" uses the target's own distance to the model; "paper" skips the threshold update then
    # (feeding MAX_FLOAT would make lambda_d infinite).
    target_distance: str = "own"
    # Gap: before any update lambda_d is undefined. Re-identification is allowed only after this many
    # model updates; until then the target is followed by its MOT ID alone.
    warmup_updates: int = 10
    # Gap: mu_d has no value before the first distance; the first distance seeds it and var_d starts
    # here. lambda_d starts undefined (re-identification waits for it) unless initial_lambda_d > 0
    # (needed by target_distance = "paper", which updates the threshold only when re-identifying).
    initial_var_d: float = 0.0
    initial_lambda_d: float = 0.0
    blacklist: bool = True  # the blacklist manager of section III-B
    # --- documented additions (not in the paper); each can be switched off to get the paper ---
    # A candidate must be the best one below lambda_d in this many consecutive frames before it is
    # adopted (1 = the paper: adopt at once).
    confirm_frames: int = 3
    # Update the target model only while the kept target's distance is below this multiple of
    # lambda_d (0 = the paper: always update).
    update_gate: float = 1.5
    # Drop the kept MOT ID (treat the target as lost) after this many consecutive frames in which its
    # distance exceeds drop_gate * lambda_d (0 = the paper: trust the MOT ID unconditionally). Armed after
    # warmup_updates model updates, as re-identification is.
    drop_gate: float = 1.2
    drop_frames: int = 3
    # Adopt only if the best candidate's distance is at most this fraction of the second best's
    # (1.0 = the paper: no ratio test).
    ratio_test: float = 1.0
    # Accept a candidate above lambda_d but below clear_winner_gate * lambda_d when its distance is at
    # most clear_winner_ratio times that of everybody else in view (0 = the paper: never above lambda_d).
    clear_winner_gate: float = 2.0
    clear_winner_ratio: float = 0.7
    # Blacklist only IDs whose box overlaps the target's box by at most this IoU; an ID that sits on
    # the target (a duplicate track of the same person) is not blacklisted (1.0 = the paper).
    blacklist_max_iou: float = 1.0
    # A blacklisted ID blocks re-identification only while its look (unit appearance vector, a running
    # mean with weight blacklist_look_alpha) has cosine >= this to the look it was blacklisted with; a
    # tracker that hands the ID to someone else un-blocks it (-1 = the paper: blocked forever).
    blacklist_min_cos: float = 0.6
    # Blacklist others only while the kept target's distance is <= blacklist_gate * lambda_d (0 = the
    # paper: whenever the target keeps its MOT ID).
    blacklist_gate: float = 1.0
    # On a drop, forget the blacklist entries gathered since the last identity change.
    drop_forgets_blacklist: bool = False
    blacklist_look_alpha: float = 0.2
    # --- the learned target model (carpe/reid/head.py), beside the statistical one; head = False is CARPE-ID ---
    # A ridge-regression head over the embeddings, target (1) vs the people beside it (0), learnt from the
    # frames the re-identifier trusts and refitted in closed form (OCL-RPF's heads, Ye et al. 2024).
    head: bool = True
    head_short: int = 16  # short-term memory: the newest samples per label
    head_long: int = 64  # long-term memory: a reservoir per label of what the short-term one let go
    head_alpha: float = 0.1  # ridge penalty (OCL-RPF: 1.0; 0.1 fits the few samples of the first seconds tighter)
    head_min_samples: int = 3  # samples of each label before the head has a say
    # Negatives are the others in view whose box overlaps the target's by at most this IoU (a crop that
    # shows half the target is no distractor).
    head_neg_max_iou: float = 0.3
    # The kept target is learnt from (and the statistical model updated) only while it scores >= this.
    head_trust: float = 0.5
    # The kept ID is dropped after head_drop_frames frames in a row scoring below head_drop (an ID handed
    # to somebody else, or a target that left while the tracker put its ID on a stand-in).
    head_drop: float = 0.45
    head_drop_frames: int = 2  # 0 = the head never drops the kept ID
    # A re-identification candidate scoring below head_accept is refused, whatever its distance.
    head_accept: float = 0.5
    # Evidence that confirms at once: the statistical model accepts the candidate and the head scores it
    # >= head_strong, by head_margin over everybody else in view. Without the statistical model's yes (or
    # before its warm-up), such a candidate is adopted after confirm_frames frames (head_alone).
    head_strong: float = 0.6
    head_margin: float = 0.3
    head_alone: bool = True
    # ... with this smaller margin when the candidate is also the statistical model's nearest (two cues agree).
    head_agree_margin: float = 0.15
    # A candidate waiting for confirmation keeps its count through a frame in which it is not sure enough, as
    # long as it stays the head's first choice above head_accept (False: any such frame starts the count again).
    head_hold: bool = True
    # Frames a candidate both models are sure of must win in a row (confirm_frames = no faster confirmation).
    sure_confirm_frames: int = 1
    # The kept ID is let go at once when it is in doubt (below head_accept) while both models call another
    # track the target (below lambda_d, head sure): the tracker handed the ID over as the target walked on.
    head_switch: bool = True
    # A blacklisted ID is not blocked while both models call it the target (below lambda_d, head sure).
    head_unblocks: bool = True
    # --- what gets embedded (the extractor is most of a frame's time) ---
    # While the target is kept in view with no candidate waiting, the others in view are embedded only every N
    # frames (track id + frame index divisible by N: their blacklist looks and the head's negatives come at that
    # rate); whenever the target is missing or re-identification is under way, every track is. 0 = every track
    # every frame (the paper). Sessions record which tracks were embedded.
    embed_others_every: int = 5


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
    enabled: bool = False
    detector_model: str = "face_detection_yunet_2026may"
    score_threshold: float = 0.7
    nms_iou: float = 0.3
    tolerance: float = 0.6  # face_recognition's default: same person if L2 distance <= 0.6
    every_n_frames: int = 1  # run face detection + embedding every n-th frame (dlib is ~84 ms/face)
    min_face_size: int = 20  # pixels; smaller faces are ignored (dlib embeddings get unreliable)
    gallery: str = ""  # path of a gallery file written by `carpe faces enroll`
    # When a recognised target face lies in a person box the face decides (see README, precedence).
    # Faces of other enrolled people exclude their person box from re-identification.
    exclude_other_faces: bool = True


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole intrinsics and mounting, for the target's bearing and ground-plane distance."""

    fx: float = 0.0  # 0 = not configured: no pose in decisions
    fy: float = 0.0
    cx: float = 0.0
    cy: float = 0.0
    height_m: float = 1.0  # camera height above the ground plane
    pitch_rad: float = 0.0  # downward tilt of the optical axis


@dataclass(frozen=True)
class RecordConfig:
    """How `carpe run --record` writes a session (see recorder/). Nothing here changes a decision."""

    compression: str = "zstd"  # "zstd", "lz4" or "none", per chunk
    chunk_size: int = 1 << 20  # bytes of messages per chunk; a killed recorder loses at most one chunk
    image_format: str = "jpeg"  # "jpeg" (foxglove.CompressedImage), "raw" (foxglove.RawImage) or "none"
    jpeg_quality: int = 90
    queue_frames: int = 64  # frames waiting for the writer thread before back-pressure applies
    # "block": the frame loop waits for the writer (nothing lost); "drop": the frame is not recorded,
    # and a carpe.v1.DroppedFrame message says so.
    backpressure: str = "block"
    snapshot_every: int = 100  # re-identifier state every N frames (and at every identity event)
    split_size_mb: float = 0.0  # start a new numbered file past this size (0 = one file)
    split_duration_s: float = 0.0  # start a new numbered file past this much source time (0 = one file)
    # Faces blurred in the recorded images (recorder/privacy.py; never in what the pipeline decides from):
    # "none", "bystanders" (every face but the target's; every face while the target is not known) or "all".
    # "none" by default: a recording is the camera's pixels, which replays from frames verify against (README, "Privacy").
    blur_faces: str = "none"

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
LATER_ADDITIONS: dict[str, dict[str, Any]] = {"reid": {"head": False, "embed_others_every": 0}}


def recorded_config_from_dict(values: dict[str, Any]) -> PipelineConfig:
    """The config a session was recorded with (its `carpe.config` metadata), from any earlier version."""
    values = {key: dict(value) if isinstance(value, dict) else value for key, value in values.items()}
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
