"""Replay a recorded session through a pipeline variant, from the earliest stage the variant changes.

Stages, earliest first: detector (from frames) -> tracker (from detections) -> extractor (from tracks)
-> decision (re-identifier and face fusion, from embeddings and faces). Everything upstream of the
start stage is read from the recording, everything from it on is computed, with the same `Pipeline`
code as a live run. Face recognition is a side branch: a variant that changes how faces are found
recomputes them from the frames; one that changes only how they are matched (tolerance, gallery)
re-matches the recorded face vectors.

A replay is a function of (session, variant): it reads no clock and no RNG, and its output session
(written to a temporary name, renamed at the end) is byte-identical for the same inputs.

A range (`start`, `end`: frame indices, END exclusive, as `max_frames` counts) gives the decisions a full
replay gives over it. When the recorded state snapshots are this replay's state (the recorded variant from the
decision or extractor stage), it restores the last snapshot of a frame before START (the follower's ReidState,
whether the target was picked, the weights in force) and replays the few frames between unreported; otherwise
(a variant, another target, --adapt, the tracker or detector stage, whose state is not recorded) it replays
from the session's first frame and reports only the range. A split session (`recorder.session.open_session`)
replays as one.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from carpe.config import (
    FACE_FINDING,
    FACE_MATCHING,
    NO_OUTPUT,
    PIPELINE_STAGES,
    PipelineConfig,
    ReidConfig,
    apply_overrides,
    load_config,
    stage_of_setting,
)
from carpe.cpu import cpu_features
from carpe.errors import UsageError
from carpe.files import OutputExistsError, atomic_output
from carpe.fusion import face_evidence
from carpe.pipeline import COMPUTE, FrameResult, Pipeline
from carpe.reid.carpe_id import NO_FACES, CarpeId
from carpe.reid.head import one_blas_thread
from carpe.swap import WeightSwap
from carpe.targets import TargetSwitch, parse_target
from carpe.types import Decision, Detections, Faces, Frame
from recorder import codec
from recorder.format import (
    TOPIC_BASELINE,
    TOPIC_DECISION,
    TOPIC_DETECTIONS,
    TOPIC_EMBEDDINGS,
    TOPIC_FACES,
    TOPIC_IMAGE,
    TOPIC_RAW_IMAGE,
    TOPIC_STATE,
    TOPIC_SWAP,
    TOPIC_SWITCH,
    TOPIC_TRACKS,
    TOPIC_VIDEO,
)
from recorder.session import Session, message_class, open_session

if TYPE_CHECKING:  # imported where used: a replay from the embeddings needs no decoder or encoder (PyAV, OpenCV)
    from recorder.video import ImageReader
    from recorder.writer import SessionWriter


class Adapter(Protocol):
    """Online adaptation inside a frame loop: `poll(frame)` before a frame (a swap to apply, or None),
    `observe(result)` after it (harvest its crops, start training rounds)."""

    def poll(self, frame: int) -> WeightSwap | None: ...

    def observe(self, result: FrameResult) -> None: ...


STAGES = PIPELINE_STAGES  # each setting declares the stage it changes, in carpe/config.py
# What each stage reads from the recording when the replay starts there.
_INPUT_OF = {"detector": "frames", "tracker": "detections", "extractor": "tracks", "decision": "embeddings"}


# What a replay from frames decodes, when it is not the camera's pixels
_LOSSY = {
    TOPIC_VIDEO: "; frames decoded from the recorded H.264 video (lossy: not the camera's pixels)",
    TOPIC_IMAGE: "; frames decoded from the recorded JPEG images (lossy: not the camera's pixels)",
}


class ReplayError(UsageError):
    """The replay cannot be done as asked (a stage the recording lacks, a bad variant)."""


def config_changes(recorded: PipelineConfig, variant: PipelineConfig) -> dict[str, tuple[Any, Any]]:
    """Dotted key -> (recorded value, variant value) for every value that differs, sorted by key."""
    changes: dict[str, tuple[Any, Any]] = {}

    def walk(a: dict, b: dict, prefix: str) -> None:
        for key in sorted(a):
            if isinstance(a[key], dict):
                walk(a[key], b[key], f"{prefix}{key}.")
            elif a[key] != b[key]:
                changes[f"{prefix}{key}"] = (a[key], b[key])

    walk(recorded.to_dict(), variant.to_dict(), "")
    return changes


def stage_of(key: str) -> str | None:
    """The stage whose output a config key changes, as the setting declares it (carpe.config.setting): one of
    STAGES, "faces" (which faces are found) or None (it changes no output). Face matching is the decision stage's."""
    stage = stage_of_setting(key)
    if stage == NO_OUTPUT:
        return None
    return "decision" if stage == FACE_MATCHING else stage


@dataclass(frozen=True)
class ReplayPlan:
    """Where a replay starts and why."""

    from_stage: str  # one of STAGES
    faces: str  # "recorded", "rematch" (new tolerance or gallery on recorded vectors) or "recompute"
    changes: dict[str, tuple[Any, Any]]
    forced: bool = False  # --from-stage asked for an earlier start than the changes need
    why: str = ""  # why it starts earlier than the changes alone would (the recording lacks what it needs)

    def describe(self) -> str:
        changed = ", ".join(f"{key}: {a!r} -> {b!r}" for key, (a, b) in self.changes.items())
        text = f"replaying from {_INPUT_OF[self.from_stage]} (stage {self.from_stage}"
        text += ", forced)" if self.forced else f": {self.why})" if self.why else ")"
        if self.faces != "recorded":
            text += f"; faces {'re-matched from the recorded vectors' if self.faces == 'rematch' else 'recomputed from frames'}"
        return text + (f"; changed: {changed}" if changed else "; no change: the recorded variant")


def make_plan(recorded: PipelineConfig, variant: PipelineConfig, from_stage: str | None = None) -> ReplayPlan:
    changes = config_changes(recorded, variant)
    stages = {stage_of(key) for key in changes} - {None}
    earliest = min((STAGES.index(s) for s in stages if s in STAGES), default=len(STAGES) - 1)
    forced = False
    if from_stage is not None:
        if from_stage not in STAGES:
            raise ReplayError(f"--from-stage {from_stage!r}: expected one of {', '.join(STAGES)}")
        forced = STAGES.index(from_stage) < earliest
        earliest = min(earliest, STAGES.index(from_stage))
    # Faces depend on the frame alone: the recorded ones stand unless how faces are found has changed.
    faces = "recorded"
    if FACE_FINDING in stages:
        faces = "recompute"
    elif any(stage_of_setting(key) == FACE_MATCHING for key in changes):
        faces = "rematch"
    return ReplayPlan(STAGES[earliest], faces, changes, forced)


@dataclass
class ReplaySummary:
    plan: ReplayPlan
    frames: int = 0
    decisions: list[dict] = field(default_factory=list)  # decisions-file records
    events: dict[str, int] = field(default_factory=dict)  # re-identifier events ("reid", "drop", ...) by count
    out: Path | None = None
    first_difference: dict | None = None  # with verify: the first frame whose decision differs
    differing_frames: int = 0
    incomplete_frames: list[int] = field(default_factory=list)  # lacked a stage output (a recovered file's end)
    swaps: list[tuple[int, str]] = field(default_factory=list)  # weight swaps applied: (frame, weights sha256)
    other_cpu: str | None = None  # embeddings recomputed on a CPU whose kernels differ from the recording's (why)
    # embeddings recomputed from the recorded frames, which are lossy (JPEG, H.264): they cannot equal the recorded
    # ones, computed from the camera's pixels (what a verify from the extractor stage or earlier must expect)
    lossy_frames: str | None = None
    unpicked: str = ""  # why the target was never picked (then no frame reports one): nothing to trust

    @property
    def verified(self) -> bool:
        return self.first_difference is None

    def warning(self) -> str:
        """The line that says the replay has no result to trust (for stderr), or "" when it has one."""
        if self.frames == 0:
            return "WARNING: no frame was replayed" + (
                f" ({len(self.incomplete_frames)} frame(s) of the range lack a stage output)"
                if self.incomplete_frames
                else ""
            )
        if self.unpicked:
            return f"WARNING: the target was never picked, so no frame has one: {self.unpicked}"
        return ""

    def to_dict(self, verify: bool = False) -> dict[str, Any]:
        """The summary as plain values (`carpe replay --json`); with `verify`, the comparison's result."""
        values: dict[str, Any] = {
            "plan": self.plan.describe(),
            "replayed_from": self.plan.from_stage,
            "faces": self.plan.faces,
            "changes": {key: [a, b] for key, (a, b) in self.plan.changes.items()},
            "frames": self.frames,
            "target_frames": sum(record["target_id"] is not None for record in self.decisions),
            "events": {key: count for key, count in sorted(self.events.items()) if key},
            "swaps": [{"frame": frame, "weights_sha256": sha} for frame, sha in self.swaps],
            "incomplete_frames": list(self.incomplete_frames),
            "unpicked": self.unpicked or None,
            "other_cpu": self.other_cpu,
            "lossy_frames": self.lossy_frames,
            "out": None if self.out is None else str(self.out),
        }
        if verify:
            values["verify"] = {
                "verified": self.verified and self.frames > 0,
                "frames": self.frames,
                "differing_frames": self.differing_frames,
                "first_difference": self.first_difference,
            }
        return values


@dataclass
class _Snapshot:
    """A recorded /carpe/reid_state message: the follower's state after `frame`."""

    frame: int
    stamp_ns: int
    reason: str
    message: Any  # carpe.v1.ReidState; None until `Replay.snapshot_message` reads it (from the session's index)


def check_range(start: int | None, end: int | None) -> tuple[int | None, int | None]:
    """`start`, `end` (frame indices, END exclusive), or a ReplayError that says what is wrong."""
    if start is not None and start < 0:
        raise ReplayError(f"--start {start}: a frame index is >= 0")
    if end is not None and end <= (start or 0):
        raise ReplayError(
            f"--start {start or 0} --end {end}: an empty range (END is exclusive: --start {start or 0} "
            f"--end {(start or 0) + 1} is frame {start or 0} alone)"
        )
    return start, end


class _Placeholders:
    """One shared, read-only black image per size: the decision stage reads a frame's index, stamp and size,
    never its pixels, so a replay from embeddings decodes no image."""

    def __init__(self) -> None:
        self._images: dict[tuple[int, int], np.ndarray] = {}

    def frame(self, index: int, stamp_ns: int, width: int, height: int) -> Frame:
        image = self._images.get((width, height))
        if image is None:
            image = self._images[(width, height)] = np.zeros((height, width, 3), np.uint8)
            image.setflags(write=False)
        return Frame(index, stamp_ns, image)


class Replay:
    """One session through one variant."""

    def __init__(
        self,
        session: Session | str | Path,
        overrides: list[str] | tuple[str, ...] = (),
        config_path: str | Path | None = None,
        from_stage: str | None = None,
        adapter_factory: Callable[[Pipeline], Adapter] | None = None,
        target: str | None = None,
        start: int | None = None,
        end: int | None = None,
    ) -> None:
        """`adapter_factory(pipeline)`: re-run online adaptation during the replay (`carpe replay --adapt`,
        e.g. `adapt.online.SyncAdapter`) instead of applying the recorded weight swaps. Without one, the recorded
        swaps are applied at their frames, unless the variant changes the extractor (they were trained from
        the recorded extractor's weights). `target`: follow someone else than the recorded target (a --target
        spec); the decisions are recomputed from the recorded embeddings (a follow suite picks many people in
        one recording this way). `start`, `end`: replay only the frames START <= index < END (see the module's
        docstring); `session` may name a split session's first part or stem (`open_session`)."""
        self.start, self.end = check_range(start, end)
        self.session = session if isinstance(session, Session) else open_session(session)
        recorded_target = str(self.session.session["target"])
        # compared as specs, so that the recorded target written another way ("7" or "box:1,2,3.0,4@0") is no change
        self.target_changed = target is not None and parse_target(target) != parse_target(recorded_target)
        self.target_text = str(parse_target(target)) if self.target_changed else recorded_target
        self.recorded = self.session.config
        base = load_config(config_path) if config_path is not None else self.recorded
        # Another target: there is no recorded decision to reproduce, so the decision settings the session predates
        # take this carpe's defaults (they show in the plan as changes), not the values that reproduce it
        predated = self._predated_decision_settings() if self.target_changed and config_path is None else []
        if predated:
            today = PipelineConfig().reid
            base = apply_overrides(base, [f"reid.{key}={getattr(today, key)}" for key in predated])
        self.overrides = list(overrides)
        self.variant = apply_overrides(base, self.overrides) if self.overrides else base
        if any(item.split("=", 1)[0].strip() == "record.blur_faces" for item in self.overrides):
            if self.variant.record.blur_faces != self.recorded.record.blur_faces:
                raise ReplayError(
                    f"record.blur_faces: a replay writes the recorded images as they are (recorded with "
                    f"{self.recorded.record.blur_faces!r}); it cannot blur or un-blur them: record from the source"
                )
        if adapter_factory is not None:  # adapting changes the embeddings: they are recomputed
            if from_stage == "decision":
                raise ReplayError("--adapt recomputes the embeddings: replay from the extractor stage or earlier")
            from_stage = from_stage or "extractor"
        self.plan = self._embedded_enough(make_plan(self.recorded, self.variant, from_stage), from_stage)
        self.adapter_factory = adapter_factory
        self.applies_recorded_swaps = adapter_factory is None and not any(
            key.startswith("extractor.") for key in self.plan.changes
        )
        self._check_inputs()
        self._all_snapshots: list[_Snapshot] | None = None
        self.origin = self._range_origin()  # the snapshot a range restores (None: from the first frame)
        self._run_origin: _Snapshot | None = None  # the one the current replay started from

    def _predated_decision_settings(self) -> list[str]:
        """The reid.* settings of this carpe that the session's recorded config lacks (it predates them)."""
        recorded = json.loads(self.session.metadata["carpe.config"]["json"]).get("reid", {})
        return [item.name for item in dataclasses.fields(ReidConfig) if item.name not in recorded]

    def _embedded_enough(self, plan: ReplayPlan, asked: str | None) -> ReplayPlan:
        """A recording that embedded only what its own decisions needed (reid.embed_others_every > 0) serves the
        decision stage of its own variant and target: others may need a track it did not embed, so they re-embed
        from the recorded images (from the tracks). Without images, or with --from-stage decision, they start at
        the decision stage, and a frame that needs a missing embedding is an error naming it."""
        if plan.from_stage != "decision" or self.session.embeds_every_track:
            return plan
        decides_otherwise = self.target_changed or any(
            stage_of(key) == "decision" and not key.startswith("camera.") for key in plan.changes
        )
        if not decides_otherwise or asked == "decision" or self.session.image_topic() is None:
            return plan
        why = "the recording embedded only what its own decisions needed, reid.embed_others_every"
        return dataclasses.replace(plan, from_stage="extractor", why=why)

    # -- where a range starts ----------------------------------------------------------------------

    @property
    def restores_snapshots(self) -> bool:
        """Whether the recorded state snapshots are this replay's state: it makes the recorded decisions from the
        recorded inputs (no change with an output, the recorded target, the recorded faces, no new adaptation) and
        its stage carries nothing else between frames (the tracker's tracks are not recorded). From the extractor
        stage the snapshots are its state as far as re-embedding reproduces the recorded embeddings (raw
        images, the recording's machine and thread counts: what --verify from the extractor needs too)."""
        return (
            self.adapter_factory is None
            and not self.target_changed
            and self.plan.faces == "recorded"
            and self.plan.from_stage in ("decision", "extractor")
            and all(stage_of(key) is None for key in self.plan.changes)
        )

    def snapshots(self) -> list[_Snapshot]:
        """Every recorded state snapshot, in file order (parts in order)."""
        if self._all_snapshots is None:
            index = self.session.index
            if index is not None:  # the writer's list: the one snapshot a range restores is read, not the hour
                self._all_snapshots = [_Snapshot(frame, time, reason, None) for frame, time, reason in index.snapshots]
            else:
                self._all_snapshots = [
                    _Snapshot(int(m.frame), int(m.stamp_ns), m.reason, m)
                    for _, _, m in self.session.messages([TOPIC_STATE])
                ]
        return self._all_snapshots

    def snapshot_message(self, snapshot: _Snapshot):
        """The recorded carpe.v1.ReidState of `snapshot`, read from its own chunk when the index named it."""
        if snapshot.message is None:
            message = self.session.message_at(TOPIC_STATE, snapshot.stamp_ns, snapshot.frame)
            if message is None:
                raise ReplayError(
                    f"{self.session.path}: the state snapshot of frame {snapshot.frame} its index names is not in "
                    "the file (a damaged file: `carpe recover` rebuilds it)"
                )
            snapshot.message = message
        return snapshot.message

    def _first_snapshot(self) -> _Snapshot | None:
        for _, _, message in self.session.messages([TOPIC_STATE]):  # the first one only: one chunk read
            return _Snapshot(int(message.frame), int(message.stamp_ns), message.reason, message)
        return None

    def _range_origin(self) -> _Snapshot | None:
        """Check the range against the session's frames (as its snapshots know them) and find the snapshot a
        range replay restores: the last of a frame before START (a snapshot is the state after its frame)."""
        if self.start is None and self.end is None:
            return None
        snapshots = self.snapshots()
        starts = [s.frame for s in snapshots if s.reason == "start"]
        first = min(starts) if starts else None
        finals = [s.frame for s in snapshots if s.reason == "final"]  # a session closed properly ends with one
        last = max(finals) if finals else None
        span = f"{first if first is not None else '?'}..{last if last is not None else '?'}"
        if self.start is not None and first is not None and self.start < first:
            raise ReplayError(f"--start {self.start}: before the session, whose frames are {span}")
        if self.start is not None and last is not None and self.start > last:
            raise ReplayError(f"--start {self.start}: beyond the session, whose frames are {span}")
        if self.end is not None and last is not None and self.end > last + 1:
            raise ReplayError(
                f"--end {self.end}: beyond the session, whose frames are {span} "
                f"(END is exclusive: --end {last + 1} replays to the last frame)"
            )
        if self.start is None or not self.restores_snapshots:
            return None
        before = [s for s in snapshots if s.frame < self.start]
        return max(before, key=lambda s: s.frame) if before else None

    @property
    def other_cpu(self) -> str | None:
        """Why this replay's recomputed embeddings may differ from the recording's: it re-embeds (from the extractor
        stage or earlier) on a CPU with other kernel-selecting features than the recording machine's. None: it
        reads the recorded embeddings, or runs on a machine like the recording's."""
        if self.plan.from_stage == "decision":
            return None
        here = cpu_features()
        recorded = self.session.cpu
        if recorded is None:
            return f"the session does not name its CPU (an earlier carpe); this one is {here.describe()}"
        if recorded.kernel_key() == here.kernel_key():
            return None
        return f"recorded on {recorded.describe()}; replayed on {here.describe()}"

    @cached_property
    def switches(self) -> dict[int, TargetSwitch]:
        """The recorded live target switches this replay makes at their frames: none when --target names another
        target (it is followed throughout)."""
        return {} if self.target_changed else self.session.switches()

    def describe(self, with_warning: bool = True) -> str:
        """The plan, with a range how it starts, and (`with_warning`) re-embedding on another CPU, that the
        embeddings may differ (`cpu_warning`)."""
        text = self._describe_plan()
        if self.switches:
            text += f"; the {len(self.switches)} recorded target switch(es) made at their frames"
        elif self.target_changed and self.session.count(TOPIC_SWITCH):
            text += f"; the recording's {self.session.count(TOPIC_SWITCH)} target switch(es) not made (--target)"
        warning = self.cpu_warning() if with_warning else ""
        return text + (f"\n  {warning}" if warning else "")

    def cpu_warning(self) -> str:
        """That recomputed embeddings may differ from the recording's (another CPU), or ""."""
        if self.other_cpu is None:
            return ""
        return f"embeddings are recomputed on another CPU and may differ from the recording's: {self.other_cpu}"

    def _lossy_frames(self) -> str | None:
        """What lossy images this replay re-embeds ("JPEG", "H.264"), or None (it reads the recorded embeddings, or
        the recorded frames are raw)."""
        if STAGES.index(self.plan.from_stage) > STAGES.index("extractor") or not self._needs_images():
            return None
        return {TOPIC_IMAGE: "JPEG", TOPIC_VIDEO: "H.264"}.get(self.session.image_topic() or "")

    def _describe_plan(self) -> str:
        text = self.plan.describe()
        if self._needs_images():
            text += _LOSSY.get(self.session.image_topic() or "", "")
        if self.start is None and self.end is None:
            return text
        start = self.start or 0
        text += f"; frames {start} to {'the end' if self.end is None else self.end - 1}"
        if start == 0:
            return text
        if self.origin is not None:
            between = start - self.origin.frame - 1
            return text + (
                f", from the state snapshot of frame {self.origin.frame}"
                + (f" and {between} frame(s) replayed unreported" if between else "")
            )
        if self.restores_snapshots:
            return text + ", from the session's first frame (no state snapshot before it)"
        if self.plan.from_stage in ("detector", "tracker"):
            why = f"stage {self.plan.from_stage} cannot start mid-way (the tracker's state is not recorded)"
        elif self.adapter_factory is not None:
            why = "--adapt trains from the first frame"
        else:
            why = "the recorded state snapshots are not this variant's"
        return text + f": {why}, so the frames before {start} are replayed first, unreported"

    # -- what is read ------------------------------------------------------------------------------

    @cached_property
    def images(self) -> ImageReader:
        """The recorded images, decoded: one reader for the whole replay (video decodes in order)."""
        from recorder.video import ImageReader

        return ImageReader(self.session)

    def _needs_images(self) -> bool:
        return self.plan.from_stage != "decision" or self.plan.faces == "recompute"

    def _topics(self, with_output: bool) -> list[str]:
        """What this replay reads: the stage outputs upstream of its start, the faces when they are reused,
        and the images when a stage needs pixels or the output session copies them."""
        start = STAGES.index(self.plan.from_stage)
        topics = [TOPIC_DECISION]
        if start >= 1:
            topics.append(TOPIC_DETECTIONS)
        if start >= 2:
            topics.append(TOPIC_TRACKS)
        if start >= 3:
            topics.append(TOPIC_EMBEDDINGS)
        if self.plan.faces != "recompute" and self.session.count(TOPIC_FACES):
            topics.append(TOPIC_FACES)
        image = self.session.image_topic()
        if image is not None and (with_output or self._needs_images()):
            topics.append(image)
        return topics

    def _check_inputs(self) -> None:
        needed = {t for t in self._topics(False) if t not in (TOPIC_FACES, TOPIC_VIDEO, TOPIC_IMAGE, TOPIC_RAW_IMAGE)}
        missing = sorted(topic for topic in needed if not self.session.count(topic))
        if self._needs_images() and self.session.image_topic() is None:
            missing.append(f"images ({', '.join((TOPIC_VIDEO, TOPIC_IMAGE, TOPIC_RAW_IMAGE))})")
        if missing:
            stage = self.plan.from_stage
            raise ReplayError(
                f"{self.session.path} has no {', '.join(missing)}: it cannot be replayed from "
                f"{_INPUT_OF[stage]} (stage {stage}, needed by: {', '.join(self.plan.changes) or '--from-stage'}). "
                "Record with every stage (the default, with record.image_format=h264, jpeg or raw) to replay from frames."
            )

    # -- running ---------------------------------------------------------------------------------

    def _materialise_attachments(self, stack: ExitStack) -> PipelineConfig:
        """Attached weights become the first place models are looked for; an attached gallery replaces the
        recorded path (which belonged to the recording machine)."""
        # weight swaps (adapt/) are not files a stage looks for: Session.swaps reads them
        names = [a.name for a in self.session.attachments if not a.name.startswith("adapt/")]
        if not names:
            return self.variant
        folder = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="carpe-replay-")))
        variant = self.variant
        for name, data in sorted(self.session.attachment_data(names).items()):
            path = folder / Path(name).name
            path.write_bytes(data)
            if name.startswith("gallery/") and variant.faces.gallery == self.recorded.faces.gallery:
                variant = dataclasses.replace(variant, faces=dataclasses.replace(variant.faces, gallery=str(path)))
        from carpe import models

        stack.enter_context(models.preferring(folder))
        return variant

    def build_pipeline(self, stack: ExitStack) -> Pipeline:
        """The variant's pipeline with the models of the stages this replay computes loaded now (so that the
        output's metadata can name their files), the others never."""
        variant = self._materialise_attachments(stack)
        pipeline = Pipeline(
            variant,
            parse_target(self.target_text),
            frame_rate=self.session.fps,
            with_baseline=self.session.count(TOPIC_BASELINE) > 0,
            lazy=True,
        )
        start = STAGES.index(self.plan.from_stage)
        if start == 0:
            _ = pipeline.detector
        if start <= 2:
            _ = pipeline.extractor
        if self.plan.faces != "recorded":
            _ = pipeline.face_recognizer
        return pipeline

    def results(
        self,
        pipeline: Pipeline,
        with_output: bool = False,
        incomplete: list[int] | None = None,
        adapter: Adapter | None = None,
    ) -> Iterator[tuple[FrameResult, Any]]:
        """(replayed FrameResult, the recorded image message or None) per recorded frame of the range. A frame
        that lacks a stage output the replay reads (the last frame of a recovered file, cut mid-frame) is skipped
        and its index appended to `incomplete`."""
        for result, image_message, _, reported in self._replay(pipeline, with_output, incomplete, adapter):
            if reported:
                yield result, image_message

    def _replay(
        self,
        pipeline: Pipeline,
        with_output: bool,
        incomplete: list[int] | None,
        adapter: Adapter | None,
        detections_read: bool = True,
    ) -> Iterator[tuple[FrameResult, Any, Any, bool]]:
        """(result, recorded image message, recorded decision message (serialised: see `_recorded_decision`), in
        the range) per replayed frame: the frames before the range that must be replayed to reach its state too,
        flagged False. `detections_read=False`: a replay from the recorded tracks does not decode the recorded
        detections (its results carry `Detections.empty`, which nothing downstream of the tracks reads), for a run that
        neither writes nor trains on them."""
        info = self.session.session
        width, height = int(info["width"]), int(info["height"])
        start = STAGES.index(self.plan.from_stage)
        placeholders = _Placeholders()
        image_topic = self.session.image_topic()
        topics = self._topics(with_output)
        required = {t for t in topics if t != TOPIC_FACES}
        # read (a frame without them is incomplete) but decoded only when used: the recorded decision (by --verify)
        # and, from the tracks on, the recorded detections (by an output session or an adapter)
        undecoded = {TOPIC_DECISION} | ({TOPIC_DETECTIONS} if start >= 2 and not detections_read else set())
        needs_images = self._needs_images()
        swaps = self.session.swaps() if self.applies_recorded_swaps and adapter is None else {}
        origin = self._run_origin = self.origin
        if origin is not None:
            if pipeline.baseline is not None:
                self._warm_baseline(pipeline, origin.frame, swaps)
            self._restore(pipeline, origin, swaps)
        decided = origin is not None  # else: the session's own first snapshot, if it precedes its first frame
        first_frame = None if origin is None else origin.frame + 1
        since_ns = None if origin is None else origin.stamp_ns
        last_seen, reported_any, exhausted = None, False, True
        frames = self.session.frames(topics, since_ns=since_ns, first_frame=first_frame, undecoded=undecoded)
        for index, stamp, bundle in frames:
            if not decided:
                decided = True
                first = self._first_snapshot()
                if first is not None and first.frame < index:  # a range's output, or a session cut like one
                    self._run_origin = first
                    self._restore(pipeline, first, swaps)
            if self.end is not None and index >= self.end:
                exhausted = False
                break
            last_seen = index
            reported = self.start is None or index >= self.start
            reported_any = reported_any or reported  # a frame of the range is there, even one cut short
            if not required <= bundle.keys():
                if incomplete is not None and reported:
                    incomplete.append(index)
                continue
            image_message = bundle.get(image_topic) if image_topic else None
            if needs_images:
                image = self.images.image(index, stamp, image_message)
                if image is None:  # video whose references were lost (a recovered file), until its next keyframe
                    if incomplete is not None and reported:
                        incomplete.append(index)
                    continue
                frame = Frame(index, stamp, image)
            else:
                frame = placeholders.frame(index, stamp, width, height)
            if start < 1:
                detections = None
            elif TOPIC_DETECTIONS in undecoded:
                detections = Detections.empty(index)  # not decoded: nothing downstream of the tracks reads them
            else:
                detections = codec.detections_from_pb(bundle[TOPIC_DETECTIONS])
            tracks = codec.tracks_from_pb(bundle[TOPIC_TRACKS]) if start >= 2 else None
            embeddings = codec.embeddings_from_pb(bundle[TOPIC_EMBEDDINGS]) if start >= 3 else None
            faces = self._faces(bundle, pipeline)
            swap = adapter.poll(index) if adapter is not None else swaps.get(index)
            switch = self.switches.get(index)
            result = pipeline.process(frame, detections, tracks, embeddings, faces, swap=swap, switch=switch)
            if adapter is not None:
                adapter.observe(result)
            yield result, image_message, bundle[TOPIC_DECISION], reported
        if self.start is not None and not reported_any and exhausted:
            raise ReplayError(
                f"--start {self.start}: beyond the session, whose last frame is {last_seen}"
                if last_seen is not None
                else f"--start {self.start}: no recorded frame from there on"
            )
        if self.end is not None and exhausted and last_seen is not None and last_seen < self.end - 1:
            raise ReplayError(f"--end {self.end}: beyond the session, whose last frame is {last_seen}")

    def _restore(self, pipeline: Pipeline, origin: _Snapshot, swaps: dict[int, WeightSwap]) -> None:
        """The follower's state after `origin.frame`, and the weights in force then (the last recorded swap at or
        before it: its re-calibration is in the snapshot already, its weights go to an extractor that runs)."""
        made = [self.switches[frame] for frame in sorted(self.switches) if frame <= origin.frame]
        if made:  # the target in force then; the snapshot holds the state of following it
            pipeline.retarget(made[-1], made[-1].frame)
        pipeline.follower.state, pipeline.follower.selected = codec.state_from_pb(self.snapshot_message(origin))
        in_force = [swaps[frame] for frame in sorted(swaps) if frame <= origin.frame]
        if in_force and "extractor" in pipeline.__dict__:  # loaded: this replay computes the embeddings
            extractor = pipeline.extractor
            if not hasattr(extractor, "swap_weights"):
                raise ReplayError(
                    f"extractor {pipeline.config.extractor.model}: only the torch backend takes new weights"
                )
            extractor.swap_weights(in_force[-1].checkpoint, in_force[-1].weights_sha256)

    def _warm_baseline(self, pipeline: Pipeline, last: int, swaps: dict[int, WeightSwap]) -> None:
        """The MOT-only baseline's state after frame `last`: no snapshot holds it, so it is stepped over the recorded
        tracks, embeddings and faces from the session's first frame (a decision stage's work only)."""
        baseline = pipeline.baseline
        assert baseline is not None
        info = self.session.session
        width, height = int(info["width"]), int(info["height"])
        placeholders = _Placeholders()
        topics = [TOPIC_TRACKS, TOPIC_EMBEDDINGS] + ([TOPIC_FACES] if self.session.count(TOPIC_FACES) else [])
        for index, stamp, bundle in self.session.frames(topics):
            if index > last:
                break
            if TOPIC_TRACKS not in bundle or TOPIC_EMBEDDINGS not in bundle:
                continue
            swap = swaps.get(index)
            if swap is not None and swap.recalibration is not None:
                baseline.state = CarpeId.recalibrate(baseline.state, swap.recalibration)
            if index in self.switches:
                baseline.retarget(self.switches[index].target)
            tracks = codec.tracks_from_pb(bundle[TOPIC_TRACKS])
            faces = self._faces(bundle, pipeline)
            evidence = NO_FACES if faces is None else face_evidence(faces, tracks, pipeline.target_name)
            frame = placeholders.frame(index, stamp, width, height)
            baseline.step(frame, tracks, codec.embeddings_from_pb(bundle[TOPIC_EMBEDDINGS]), evidence)

    def _faces(self, bundle: dict[str, Any], pipeline: Pipeline) -> Faces | None | object:
        if self.plan.faces == "recompute":
            return COMPUTE
        recorded = bundle.get(TOPIC_FACES)
        if recorded is None:
            return None  # face recognition did not run on this frame
        faces = codec.faces_from_pb(recorded)
        if self.plan.faces == "rematch":
            if faces.vectors is None:
                raise ReplayError("the recording's faces have no vectors: a new tolerance or gallery needs them")
            gallery = pipeline.face_recognizer.gallery
            names, distances = gallery.match(faces.vectors, self.variant.faces.tolerance)
            faces = dataclasses.replace(faces, names=tuple(names), distances=distances)
        return faces

    def run(
        self,
        out: str | Path | None = None,
        verify: bool = False,
        progress: bool = False,
        max_frames: int | None = None,
        overwrite: bool = False,
    ) -> ReplaySummary:
        """Replay every frame of the range (or its first `max_frames`, >= 1); write the output session to `out`
        (renamed into place at the end; an existing `out` is refused unless `overwrite`), compare with the recorded
        decisions when `verify`. `summary.unpicked` says why, when the target was never picked."""
        from carpe.progress import progress as progress_bar

        if max_frames is not None and max_frames < 1:
            raise ReplayError(f"--max-frames {max_frames}: replay at least one frame")
        summary = ReplaySummary(self.plan, other_cpu=self.other_cpu, lossy_frames=self._lossy_frames())
        self._copy_video = None  # an output's video copier (`_output_image`), one per run
        try:
            with ExitStack() as stack:
                pipeline = self.build_pipeline(stack)
                writer = self._writer(Path(out), stack, pipeline, overwrite) if out is not None else None
                if writer is None and self.start is not None:
                    pipeline.baseline = None  # only an output shows it: a range without one need not rebuild it
                total = self.session.count(TOPIC_DECISION)
                if self.end is not None:
                    total = min(total, self.end)
                total = max(0, total - (self.start or 0))
                if max_frames is not None:
                    total = min(total, max_frames)
                bar = stack.enter_context(progress_bar(total, "carpe replay", "frame", enabled=progress))
                adapter = stack.enter_context(self.adapter_factory(pipeline)) if self.adapter_factory else None
                if self._decision_only() and adapter is None:
                    # nothing but the re-identifier runs, whose BLAS calls are on one thread anyway (the head's
                    # refits and scores; the rest are single-threaded vector products): one thread throughout,
                    # not switched to one and back twice a frame
                    stack.enter_context(one_blas_thread())
                with_output = writer is not None
                detections_read = with_output or adapter is not None
                replayed = self._replay(pipeline, with_output, summary.incomplete_frames, adapter, detections_read)
                decision_of = self._recorded_decision() if verify else None
                before = None  # (frame, stamp, state, selected) after the last frame before the range
                for result, image_message, recorded, reported in replayed:
                    if not reported:
                        frame = result.frame
                        before = (frame.index, frame.stamp_ns, result.state, result.selected)
                        continue
                    if max_frames is not None and summary.frames >= max_frames:
                        break
                    if writer is not None and summary.frames == 0:
                        origin = self._run_origin  # the snapshot the replay started from, if any
                        if before is None and origin is not None:
                            before = (
                                origin.frame,
                                origin.stamp_ns,
                                *codec.state_from_pb(self.snapshot_message(origin)),
                            )
                        self._write_start(writer, result.frame.index, before)
                    record = result.decision.to_json_dict()
                    summary.decisions.append(record)
                    summary.events[result.event] = summary.events.get(result.event, 0) + 1
                    summary.frames += 1
                    if result.swap is not None:
                        summary.swaps.append((result.frame.index, result.swap.weights_sha256))
                    if writer is not None:
                        writer.write_frame(result, image=self._output_image(result, image_message))
                    if decision_of is not None:
                        self._compare(summary, codec.decision_from_pb(decision_of(recorded)), result)
                    bar.update(1)
                replayed.close()
                summary.unpicked = _why_unpicked(pipeline, summary.decisions)
                if writer is not None:
                    writer.close("end of session")
        except OutputExistsError:
            raise ReplayError(
                f"{out} appeared during the replay: not replaced (pass --overwrite to replace it)"
            ) from None
        if writer is not None:
            summary.out = Path(out)
        return summary

    def _output_image(self, result: FrameResult, recorded: Any) -> Any:
        """The image message an output session gets for a frame: the recorded one; for video, copied while the
        output's messages chain from a keyframe, else re-encoded (`recorder.video.copier`)."""
        if recorded is None or self.session.image_topic() != TOPIC_VIDEO:
            return recorded
        if self._copy_video is None:
            from recorder.video import copier

            self._copy_video = copier(self.variant.record, self.session.fps)
        frame = result.frame
        needs_images = self._needs_images()

        def pixels():
            return frame.image if needs_images else self.images.image(frame.index, frame.stamp_ns, recorded)

        return self._copy_video(frame, recorded, pixels)

    def _decision_only(self) -> bool:
        """Whether this replay computes nothing but decisions (from the recorded embeddings and faces)."""
        return self.plan.from_stage == "decision" and self.plan.faces == "recorded"

    def _recorded_decision(self) -> Callable[[Any], Any]:
        """Serialised recorded decision (as `_replay` yields it) -> its carpe.v1.Decision."""
        schema = next(channel.schema for channel in self.session.channels if channel.topic == TOPIC_DECISION)
        return message_class(schema).FromString

    def _write_start(self, writer: SessionWriter, first: int, before: tuple | None) -> None:
        """Before a range's first frame in its output: the weights in force (the last recorded swap before it) and
        the state snapshot after the frame before it (reason "resume"), so that the output replays on its own."""
        if self.applies_recorded_swaps and self.adapter_factory is None:
            earlier = {frame: swap for frame, swap in self.session.swaps().items() if frame < first}
            if earlier:
                stamps = {int(m.frame): int(m.stamp_ns) for _, _, m in self.session.messages([TOPIC_SWAP])}
                frame = max(earlier)
                writer.write_swap(earlier[frame], stamps[frame])
        if before is not None:
            frame, stamp, state, selected = before
            message = codec.state_to_pb(state, selected, frame, stamp, "resume")
            writer.write_state(message, stamp)

    @staticmethod
    def _compare(summary: ReplaySummary, recorded: tuple[Decision, str], result: FrameResult) -> None:
        decision, event = recorded
        if decision == result.decision and event == result.event:
            return
        summary.differing_frames += 1
        if summary.first_difference is None:
            summary.first_difference = {
                "frame": decision.frame,
                "recorded": {**decision.to_json_dict(), "event": event},
                "replayed": {**result.decision.to_json_dict(), "event": result.event},
                "recorded_candidates": [dataclasses.asdict(c) for c in decision.candidates],
                "replayed_candidates": [dataclasses.asdict(c) for c in result.decision.candidates],
            }

    def lineage(self) -> dict[str, str]:
        from carpe import models

        paths = self.input_paths()
        return {
            "input": self.session.path.name,
            "input_sha256": models.sha256_of(self.session.path),
            **(
                {
                    "input_parts": json.dumps([p.name for p in paths]),
                    "input_parts_sha256": json.dumps([models.sha256_of(p) for p in paths]),
                }
                if len(paths) > 1
                else {}
            ),
            **(
                {
                    "start": "" if self.start is None else str(self.start),
                    "end": "" if self.end is None else str(self.end),
                }
                if self.start is not None or self.end is not None
                else {}
            ),
            "overrides": json.dumps(self.overrides),
            "changes": json.dumps({k: [a, b] for k, (a, b) in self.plan.changes.items()}, sort_keys=True),
            "replayed_from": self.plan.from_stage,
            "faces": self.plan.faces,
            **(
                {"target": self.target_text, "recorded_target": str(self.session.session["target"])}
                if self.target_changed
                else {}
            ),
        }

    def input_paths(self) -> tuple[Path, ...]:
        """The files this replay reads the session from (every part of a split session)."""
        return tuple(getattr(self.session, "paths", (self.session.path,)))

    def _writer(self, out: Path, stack: ExitStack, pipeline: Pipeline, overwrite: bool = False) -> SessionWriter:
        from recorder.writer import SessionInfo, SessionWriter

        if any(out.resolve() == path.resolve() for path in self.input_paths()):
            raise ReplayError(f"--out {out}: is the input session (a replay reads it while it writes)")
        if out.exists() and not overwrite:
            raise ReplayError(f"--out {out}: exists (pass --overwrite to replace it)")
        if not out.parent.is_dir():
            raise ReplayError(f"--out {out}: its folder {out.parent} does not exist")
        info = self.session.session
        temporary = stack.enter_context(atomic_output(out, overwrite=overwrite))  # named `out` when it is done
        session = SessionInfo(
            source=info["source"],
            fps=self.session.fps,
            width=int(info["width"]),
            height=int(info["height"]),
            num_frames=int(info["num_frames"]) if info.get("num_frames") else None,
            target=self.target_text,
            config=dataclasses.replace(
                self.variant,
                # the output is one file, and its images are the recorded ones, copied: blurred as they were recorded
                record=dataclasses.replace(
                    self.variant.record,
                    split_size_mb=0.0,
                    split_duration_s=0.0,
                    blur_faces=self.recorded.record.blur_faces,
                ),
            ),
            models=pipeline.model_files(),
            model_hashes=self._reused_model_hashes(),
            lineage=self.lineage(),
            embedded=self._output_embeds(),
        )
        return SessionWriter(temporary, session, started_at=info.get("started_at", ""))

    def _output_embeds(self) -> str:
        """Which tracks' embeddings this replay's output holds: every one when it copies them from a recording that
        holds every one, or when its variant embeds everybody (a replay does not embed what its decisions skip)."""
        from recorder.completion import EVERY_TRACK, NEEDED

        copied = self.plan.from_stage == "decision" and self.session.embeds_every_track
        return EVERY_TRACK if copied or self.variant.reid.embed_others_every == 0 else NEEDED

    def _reused_model_hashes(self) -> dict[str, str]:
        """The recorded models whose outputs this replay reads from the recording (by name: sha256)."""
        start = STAGES.index(self.plan.from_stage)
        reused = set()
        if start >= 1:
            reused.add(self.recorded.detector.model)
        if start >= 3:
            reused.add(self.recorded.extractor.model)
        if self.plan.faces != "recompute":
            stage_models = {self.recorded.detector.model, self.recorded.extractor.model}
            reused.update(name for name in self.session.models if name not in stage_models)  # the face models
        return {name: sha for name, sha in sorted(self.session.models.items()) if name in reused}


def _why_unpicked(pipeline: Pipeline, decisions: list[dict]) -> str:
    """Why the target was never picked in this replay ("" when it was): then no frame reports one."""
    follower = pipeline.follower
    if follower.selected or not decisions:
        return ""
    target, last = follower.target, decisions[-1]["frame"]
    if target.kind == "box" and last <= target.frame:
        why = (
            f"--target {target}: the replay ended at frame {last}, before a track could match the box of frame "
            f"{target.frame} (a new track is confirmed on its second frame)"
        )
    else:
        why = follower.pick_failure or follower.resolver.unresolved()
    return f"after a target switch: {why}" if follower.switched else why
