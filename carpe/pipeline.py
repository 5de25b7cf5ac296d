"""The live pipeline: Frame -> Detections -> Tracks -> Embeddings (+ Faces) -> Decision.

Each stage is an object with one method; this module only wires them and keeps the re-identifier's
state. Stage timings are measured for reporting only; nothing in a decision reads a clock.
"""

from __future__ import annotations

import queue
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path

import numpy as np

from carpe import geometry
from carpe.config import PipelineConfig
from carpe.errors import InputError, UsageError
from carpe.fusion import face_evidence
from carpe.reid import compact
from carpe.reid.carpe_id import NO_FACES, CarpeId, FaceEvidence, ReidOutcome, ReidState
from carpe.swap import WeightSwap
from carpe.targets import TargetError, TargetResolver, TargetSpec, TargetSwitch
from carpe.types import Decision, Detections, Embeddings, Faces, Frame, Tracks


@dataclass(frozen=True)
class FrameResult:
    """Every stage's output for one frame (what the recorder writes)."""

    frame: Frame
    detections: Detections
    tracks: Tracks
    embeddings: Embeddings
    faces: Faces
    decision: Decision
    state: ReidState
    event: str
    selected: bool  # the target has been picked (part of the follower's state, with `state`)
    faces_ran: bool  # face recognition ran on this frame (faces.every_n_frames); else `faces` is empty
    baseline: Decision | None = None  # the "MOT only" decision of the same frame, when asked for
    swap: WeightSwap | None = None  # new extractor weights applied before this frame (online adaptation)
    switch: TargetSwitch | None = None  # the target changed before this frame (a live switch)


class Follower:
    """Target selection + CARPE-ID + the re-identifier state: turns one frame's stage outputs into a Decision."""

    def __init__(
        self, config: PipelineConfig, target: TargetSpec, frame_rate: float, reid_enabled: bool | None = None
    ) -> None:
        reid_config = config.reid
        if reid_enabled is False:
            # "MOT only": follow the first ID for as long as the tracker keeps it, nothing else
            reid_config = replace(config.reid, enabled=False, drop_gate=0.0)
        elif reid_enabled:
            reid_config = replace(config.reid, enabled=True)
        self.config = config
        self.frame_rate = frame_rate
        self.reid = CarpeId(reid_config)
        self.resolver = self._resolver(target)
        self.target = target
        self.state = ReidState()
        self.selected = False
        self.switched = False  # the target was switched mid-run: a pick that fails ends in "no target", not an error
        self.pick_failure = ""  # why the switched-to target could not be picked
        # (stamp, tracks) of the last frames: a live pick names the frame its operator saw, a few frames back
        self.recent: deque[tuple[int, Tracks]] = deque(maxlen=self.resolver.box_window)

    def _resolver(self, target: TargetSpec) -> TargetResolver:
        # a box target may wait up to 2 s for its person to stand clear; a track first seen on the box more than
        # 0.2 s after the pick's frame is never the person (see TargetResolver)
        rate = self.frame_rate
        return TargetResolver(target, box_window=max(10, int(round(2 * rate))), box_gap=max(2, int(round(0.2 * rate))))

    def retarget(self, target: TargetSpec) -> None:
        """Follow `target` from the next step on, from scratch: the followed identity, its model and the
        blacklist belong to the person followed until now. A box or point of a frame already decided (the one its
        operator saw) is resolved on that frame's tracks and those after it, which `recent` holds."""
        self.target = target
        self.resolver = self._resolver(target)
        self.state = ReidState()
        self.selected = False
        self.switched = True
        self.pick_failure = ""
        if target.placed and self.recent and target.frame <= self.recent[-1][1].frame_index:
            self._pick_in_recent(target)

    def _pick_in_recent(self, target: TargetSpec) -> None:
        held = [tracks for _, tracks in self.recent if tracks.frame_index >= target.frame]
        if not held or held[0].frame_index != target.frame:
            first = self.recent[0][1].frame_index
            self.pick_failure = (
                f"--target {target}: frame {target.frame} is not among the last frames held ({first} on)"
            )
            return
        for tracks in held:
            chosen = self._resolve(tracks)
            if chosen is not None:  # the person picked back then: followed now by their track
                self.resolver = TargetResolver(TargetSpec("id", track_id=chosen))
                return
            if self.pick_failure:
                return

    def frame_of_stamp(self, stamp_ns: int) -> int | None:
        """The index of a recent frame stamped `stamp_ns` (a clicked point names the image it was clicked on)."""
        return next((tracks.frame_index for stamp, tracks in self.recent if stamp == stamp_ns), None)

    def needs(self, tracks: Tracks, frame_index: int, faces: FaceEvidence) -> np.ndarray:
        """Which of this frame's tracks the next step needs an embedding of (a bool mask; CarpeId.needs). Before
        the pick, all: the pick may come this frame, and the target model starts from the picked track."""
        if not self.selected:
            return np.ones(len(tracks), dtype=bool)
        if not self.reid.config.enabled and self.state.tracked_id is not None:
            faces = NO_FACES  # as in step: "MOT only" listens to no face once it follows an ID
        return self.reid.needs(self.state, tracks.ids, frame_index, faces.target_track)

    def step(self, frame: Frame, tracks: Tracks, embeddings: Embeddings, faces: FaceEvidence) -> tuple[Decision, str]:
        """One frame. `embeddings` must hold (at least) the tracks `needs` names, asked before this step."""
        self.recent.append((frame.stamp_ns, tracks))
        wanted = self.needs(tracks, frame.index, faces)
        view = tracks.only(wanted)
        vectors = _rows_of(embeddings, view, frame.index)
        if not self.selected:
            if self.target.kind == "face":
                self.selected = faces.target_track is not None
            elif not self.pick_failure:
                chosen = self._resolve(tracks)
                if chosen is not None:
                    self.state = CarpeId.select(self.state, chosen)
                    self.selected = True
        if not self.reid.config.enabled and self.state.tracked_id is not None:
            faces = NO_FACES  # "MOT only": the first ID, whatever faces say later
        self.state, outcome = self.reid.step(self.state, view.ids, view.boxes, vectors, faces)
        return self._decision(frame, tracks, outcome), outcome.event

    def _resolve(self, tracks: Tracks) -> int | None:
        """The resolver's pick; after a live switch a pick that cannot be made is "no target" from then on (the run
        goes on, and says why in `pick_failure`), where the run's own --target is an error."""
        try:
            return self.resolver.resolve(tracks)
        except TargetError as error:
            if not self.switched:
                raise
            self.pick_failure = str(error)
            return None

    def _decision(self, frame: Frame, tracks: Tracks, outcome: ReidOutcome) -> Decision:
        box = None
        pose = None
        if outcome.target_id is not None:
            found = tracks.box_of(outcome.target_id)
            assert found is not None
            box = tuple(float(v) for v in found)
            pose = geometry.target_pose(box, self.config.camera, (frame.width, frame.height), frame.depth)
        return Decision(
            frame=frame.index,
            stamp_ns=frame.stamp_ns,
            target_id=outcome.target_id,
            box=box,
            source=outcome.source,
            distance=outcome.distance,
            threshold=outcome.threshold,
            candidates=outcome.candidates,
            pose=pose,
        )


class MissingEmbeddings(InputError):
    """A decision needs the embedding of a track that was not embedded (reid.embed_others_every)."""


def _rows_of(embeddings: Embeddings, view: Tracks, frame_index: int) -> np.ndarray:
    """The embedding rows of `view`'s tracks, in its order."""
    if np.array_equal(embeddings.ids, view.ids):
        return embeddings.vectors
    row = {int(track_id): index for index, track_id in enumerate(embeddings.ids)}
    missing = [int(track_id) for track_id in view.ids if int(track_id) not in row]
    if missing:
        raise MissingEmbeddings(
            f"frame {frame_index}: the decision needs the embeddings of track(s) {missing}, which were not computed "
            "(the recording embedded only what its own decisions needed: reid.embed_others_every); "
            "replay from the extractor stage (--from-stage extractor) to compute them"
        )
    return embeddings.vectors[[row[int(track_id)] for track_id in view.ids]]


COMPUTE = object()  # Pipeline.process(faces=COMPUTE): run face recognition as the live pipeline does


class Pipeline:
    """Builds the stages from a config and runs them on frames.

    With `lazy=True` (replays) a model is loaded only when its stage first runs, so a replay that
    reads detections, tracks and embeddings from a recording never loads the detector or the extractor.
    """

    def __init__(
        self,
        config: PipelineConfig,
        target: TargetSpec,
        frame_rate: float,
        with_baseline: bool = False,
        lazy: bool = False,
    ) -> None:
        self.config = config
        self.target = target
        self.frame_rate = frame_rate
        self.uses_faces = target.kind == "face" or config.faces.enabled
        self.target_name = target.name if target.kind == "face" else None
        self.follower = Follower(config, target, frame_rate)
        self.baseline = Follower(config, target, frame_rate, reid_enabled=False) if with_baseline else None
        self.timings: dict[str, list[float]] = defaultdict(list)
        if not lazy:  # the live pipeline fails at start, not at its first frame, on a missing model or gallery
            _ = self.tracker, self.detector, self.extractor, self.face_recognizer

    @cached_property
    def tracker(self):
        # Imported and built on first use, so that `carpe --help`, the maths and a replay that reads the recorded
        # tracks do not pay for scipy.optimize (nor onnxruntime / torch / dlib, see the stages below).
        from carpe.perception.tracker import ByteTracker

        return ByteTracker(self.config.tracker, frame_rate=self.frame_rate)

    @cached_property
    def detector(self):
        from carpe.perception.detector import YoloxDetector

        return YoloxDetector(self.config.detector)

    @cached_property
    def extractor(self):
        from carpe.perception.extractor import build_extractor

        return build_extractor(self.config.extractor)

    @cached_property
    def face_recognizer(self):
        return _build_face_recognizer(self.config, self.target) if self.uses_faces else None

    def model_files(self) -> dict[str, Path]:
        """The weights file of each model this pipeline loaded, by model-store name (for a recording's metadata)."""
        loaded = self.__dict__  # cached_property keeps what has been built here
        files = {}
        if "detector" in loaded:
            files[self.config.detector.model] = self.detector.model_path
        if "extractor" in loaded:
            files[self.config.extractor.model] = self.extractor.model_path
        if loaded.get("face_recognizer") is not None:
            files.update(self.face_recognizer.detector.model_files)
            files.update(self.face_recognizer.encoder.model_files)
        return files

    def frames_with_detections(
        self, frames: Iterable[Frame], stop_input: Callable[[], None] | None = None
    ) -> Iterator[tuple[Frame, Detections]]:
        """(frame, detections) pairs; with detector.prefetch the detector runs one frame ahead in a thread.
        `stop_input`: what makes `frames` return when it waits for a frame (a live source's stop), called when the
        consumer stops early (Ctrl-C), so that the thread ends."""
        if not self.config.detector.prefetch:
            for frame in frames:
                yield frame, self._timed_detect(frame)
            return
        yield from prefetched(frames, self._timed_detect, depth=2, stop_input=stop_input)

    def _timed_detect(self, frame: Frame) -> Detections:
        start = time.perf_counter()  # timing for the benchmark only; never read by a decision
        detections = self.detector.detect(frame)
        self.timings["detector"].append(time.perf_counter() - start)
        return detections

    def process(
        self,
        frame: Frame,
        detections: Detections | None = None,
        tracks: Tracks | None = None,
        embeddings: Embeddings | None = None,
        faces: Faces | None | object = COMPUTE,
        swap: WeightSwap | None = None,
        switch: TargetSwitch | None = None,
    ) -> FrameResult:
        """All stages on one frame.

        A stage output passed in is used instead of computing it (the detector's when it ran ahead, see
        frames_with_detections; a replay's read from a recording), and what follows it is computed.
        `faces`: COMPUTE runs face recognition as configured; None says it did not run on this frame.
        `swap`: new extractor weights and the re-calibration that goes with them, applied first.
        `switch`: follow another target from this frame on (its frame must be this one; see `check_target`).
        """
        if swap is not None:
            self.apply_swap(swap)
        if switch is not None:
            self.retarget(switch, frame.index)
        clock = time.perf_counter  # timing for the benchmark only; never read by a decision
        t0 = clock()
        if detections is None:
            detections = self._timed_detect(frame)
        t1 = clock()
        if tracks is None:
            tracks = self.tracker.update(detections)
        t2 = clock()
        # Faces before embeddings: a recognised target face names a track the re-identifier needs.
        if faces is COMPUTE:
            ran = self.uses_faces and frame.index % self.config.faces.every_n_frames == 0
            faces = self.face_recognizer.recognize(frame) if ran else None
        faces_ran = faces is not None
        evidence = face_evidence(faces, tracks, self.target_name) if faces is not None else NO_FACES
        if faces is None:
            faces = Faces.empty(frame.index)
        t3 = clock()
        if embeddings is None:
            embeddings = self.compacted(
                self.extractor.extract(frame, tracks.only(self.needs(tracks, frame.index, evidence)))
            )
        t4 = clock()
        decision, event = self.follower.step(frame, tracks, embeddings, evidence)
        baseline = None
        if self.baseline is not None:
            baseline, _ = self.baseline.step(frame, tracks, embeddings, evidence)
        t5 = clock()
        for stage, seconds in (
            ("tracker", t2 - t1),
            ("faces", t3 - t2),
            ("extractor", t4 - t3),
            ("reid", t5 - t4),
            ("total", t5 - t0),  # the main thread's time per frame (with prefetch, the detector's is hidden)
        ):
            self.timings[stage].append(seconds)
        return FrameResult(
            frame=frame,
            detections=detections,
            tracks=tracks,
            embeddings=embeddings,
            faces=faces,
            decision=decision,
            state=self.follower.state,
            event=event,
            selected=self.follower.selected,
            faces_ran=faces_ran,
            baseline=baseline,
            swap=swap,
            switch=switch,
        )

    def compacted(self, embeddings: Embeddings) -> Embeddings:
        """The embeddings as the decision reads them (reid.compact_embeddings: rounded, carpe.reid.compact), so
        that a recording stores exactly what was decided from."""
        if not self.config.reid.compact_embeddings or len(embeddings) == 0:
            return embeddings
        return replace(embeddings, vectors=compact.round_rows(embeddings.vectors))

    def needs(self, tracks: Tracks, frame_index: int, faces: FaceEvidence) -> np.ndarray:
        """The tracks to embed this frame (a bool mask): what the follower and the baseline need."""
        wanted = self.follower.needs(tracks, frame_index, faces)
        if self.baseline is not None:
            wanted = wanted | self.baseline.needs(tracks, frame_index, faces)
        return wanted

    def check_target(self, target: TargetSpec) -> None:
        """A TargetError when this pipeline cannot follow `target` (a face with no face recognition running, a
        name not in the gallery): a live switch to it is refused before it is made."""
        if target.kind != "face":
            return
        recognizer = self.face_recognizer
        if recognizer is None:
            raise TargetError(f"{target}: face recognition is off in this run (start it with --gallery)")
        if target.name not in recognizer.gallery.names:
            raise TargetError(
                f"{target}: {target.name!r} is not enrolled (enrolled: {', '.join(recognizer.gallery.names)})"
            )

    def retarget(self, switch: TargetSwitch, frame_index: int) -> None:
        """Both followers follow `switch.target` from frame `frame_index` on."""
        if switch.frame != frame_index:
            raise ValueError(f"a target switch for frame {switch.frame} applied at frame {frame_index}")
        self.target = switch.target
        self.target_name = switch.target.name if switch.target.kind == "face" else None
        for follower in (self.follower, self.baseline):
            if follower is not None:
                follower.retarget(switch.target)

    def apply_swap(self, swap: WeightSwap) -> None:
        """New extractor weights from now on, and both followers re-calibrated to them. A replay that reads
        the embeddings from its recording never loads the extractor: only the re-calibration applies."""
        if "extractor" in self.__dict__:  # loaded (cached_property): it computes this run's embeddings
            extractor = self.extractor
            if not hasattr(extractor, "swap_weights"):
                raise UsageError(f"extractor {self.config.extractor.model}: only the torch backend takes new weights")
            extractor.swap_weights(swap.checkpoint, swap.weights_sha256)
        for follower in (self.follower, self.baseline):
            if follower is not None and swap.recalibration is not None:
                follower.state = CarpeId.recalibrate(follower.state, swap.recalibration)

    def latency_summary(self) -> dict[str, float]:
        """Median milliseconds per frame of each stage."""
        return {stage: float(np.median(values) * 1000.0) for stage, values in self.timings.items() if values}


def prefetched(items: Iterable, work, depth: int = 2, stop_input: Callable[[], None] | None = None) -> Iterator[tuple]:
    """Yield (item, work(item)) in order, computing work() for the next items in a background thread.

    Order is preserved and every item is processed exactly once, so the results are those of a plain loop.
    An exception in the worker is re-raised in the consumer. When the consumer stops early, `stop_input()` is
    called before the worker is joined (an `items` that waits for its next item must then return).
    """
    results: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def worker() -> None:
        try:
            for item in items:
                if stop.is_set():
                    return
                results.put((item, work(item)))
            results.put(done)
        except BaseException as error:  # handed to the consumer, which re-raises it
            results.put(error)

    thread = threading.Thread(target=worker, name="carpe-prefetch", daemon=True)
    thread.start()
    try:
        while True:
            try:
                # in slices: a signal delivered to another thread (a DDS library's) does not wake a blocked wait, and
                # Python runs its handler (Ctrl-C) only when this thread runs
                entry = results.get(timeout=0.1)
            except queue.Empty:
                continue
            if entry is done:
                return
            if isinstance(entry, BaseException):
                raise entry
            yield entry
    finally:
        stop.set()
        if stop_input is not None and thread.is_alive():
            stop_input()
        while thread.is_alive():  # unblock a worker waiting on a full queue, then let it finish
            try:
                results.get(timeout=0.05)
            except queue.Empty:
                pass
        thread.join()


def _build_face_recognizer(config: PipelineConfig, target: TargetSpec):
    from carpe.perception.faces import FaceGallery, FaceRecognizer

    if not config.faces.gallery:
        raise UsageError("face recognition needs a gallery: pass --gallery FILE (made by `carpe faces enroll`)")
    gallery = FaceGallery.load(Path(config.faces.gallery))
    if target.kind == "face" and target.name not in gallery.names:
        raise UsageError(
            f"--target face:{target.name}: {target.name!r} is not enrolled in {config.faces.gallery} "
            f"(enrolled: {', '.join(gallery.names) or 'nobody'})"
        )
    return FaceRecognizer(config.faces, gallery)
