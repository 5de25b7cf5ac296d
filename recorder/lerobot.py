"""LeRobot datasets: export a recorded carpe session as one (`export_session`), and read one's camera frames as a
`carpe run` source (`LeRobotSource`).

- Written in lerobot 0.4.4's v3.0 format by recorder.lerobot_writer: the files lerobot's own API
  (`LeRobotDataset.create`, `add_frame`, `save_episode`, `finalize`) writes, without importing lerobot, whose
  import alone takes 0.8-0.97 GB with torch's CUDA build. Read through lerobot's API (`LeRobotDataset(repo_id,
  root=...)`). meta/info.json, parquet data, no hub access.
- The camera is a `video` feature by default (one MP4, encoded with lerobot's encoder settings through PyAV; AV1
  with libsvtav1 as lerobot records, or h264 / hevc), fed frame by frame as the session is read, so neither memory
  nor disk holds more than a few frames; or, with camera_feature="image", an `image` feature (PNG frames inside the
  parquet files, written 100 frames at a time: lossless, about five times the session's size).
- One session is one episode, one frame per recorded frame with both an image and a decision. Per frame, besides
  the image: the target's box, presence, MOT id, re-ID distance and lambda_d, the decision source as an integer code
  (DECISION_SOURCE_CODES, also in meta/info.json under "carpe"), the session's frame index and source stamp.
  An absent box, distance or lambda_d is NaN (0 is a real value for each), an absent target id is -1.
- LeRobot's own clock is `timestamp` = frame_index / fps with an integer fps (the session's, rounded), as lerobot
  0.4.4 writes it (its add_frame refuses given timestamps). The exact source stamps are kept in `carpe.stamp_ns`.
- An export refuses a bad session and an existing non-empty output with an ExportError (a ValueError), and never
  leaves a half-written dataset: it writes a hidden folder beside `out` and gives it its name once complete.
- A source refuses what is not a readable local LeRobot dataset with a SourceError saying what was found. A video
  camera is decoded by recorder.lerobot_video (PyAV), one episode's frames in order, at the dataset's timestamps.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Iterator
from contextlib import closing, contextmanager
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from carpe import __version__
from carpe.errors import OutputError
from carpe.files import OutputExistsError, atomic_output, check_output
from carpe.progress import progress as progress_bar
from carpe.sources import SourceError, SourceInfo
from carpe.types import DECISION_SOURCES, Frame
from recorder import codec
from recorder.format import TOPIC_DECISION
from recorder.lerobot_video import DEFAULT_EXPORT_CODEC, EXPORT_CODECS, EpisodeVideo, check_encoder, decode_frames_at
from recorder.lerobot_writer import EpisodeWriter
from recorder.ros2_export import ExportError
from recorder.session import Session, SessionError
from recorder.video import ImageReader

CAMERA_KEY = "observation.images.camera"
BOX_KEY = "carpe.target.box"  # float32 x1 y1 x2 y2, pixels; NaN when there is no target
PRESENT_KEY = "carpe.target.present"  # bool
TARGET_ID_KEY = "carpe.target.id"  # int64 MOT track id; -1 when there is no target
DISTANCE_KEY = "carpe.reid.distance"  # float64 statistical distance (eq. 1); NaN when not compared
THRESHOLD_KEY = "carpe.reid.lambda_d"  # float64 threshold lambda_d; NaN before the re-identifier has one
SOURCE_KEY = "carpe.decision.source"  # int64 code, see DECISION_SOURCE_CODES
FRAME_KEY = "carpe.frame"  # int64 frame index in the session
STAMP_KEY = "carpe.stamp_ns"  # int64 source stamp, nanoseconds
DECISION_SOURCE_CODES: dict[str, int] = {name: code for code, name in enumerate(DECISION_SOURCES)}
TASK = "follow the target"

_SCALARS = {
    PRESENT_KEY: "bool",
    TARGET_ID_KEY: "int64",
    DISTANCE_KEY: "float64",
    THRESHOLD_KEY: "float64",
    SOURCE_KEY: "int64",
    FRAME_KEY: "int64",
    STAMP_KEY: "int64",
}
_CAMERA_DTYPES = ("image", "video")
CAMERA_FEATURES = ("video", "image")  # what an export's camera can be; the first is the default
# The encoder's own threads (SVT-AV1's lp, x264's threads), fixed rather than one per core: SVT-AV1's memory grows
# with them (about 0.1 GB more at 4 than at 2), and x264's output depends on them. SVT-AV1's does not (checked).
ENCODER_THREADS = 2
PNG_THREADS = max(1, min(4, os.cpu_count() or 1))  # PNG encoding (zlib) is most of an image export's time


def default_repo_id(session: str | Path) -> str:
    """carpe/<session file stem>, with what a hub repository name cannot hold replaced by '-'."""
    name = re.sub(r"[^A-Za-z0-9._-]+", "-", Path(session).stem).strip("-.") or "session"
    return f"carpe/{name}"


def dataset_features(height: int, width: int, camera_feature: str) -> dict[str, dict[str, Any]]:
    """An export's features, as lerobot describes them (LeRobotDataset.create's `features`)."""
    features: dict[str, dict[str, Any]] = {
        CAMERA_KEY: {"dtype": camera_feature, "shape": (height, width, 3), "names": ["height", "width", "channels"]},
        BOX_KEY: {"dtype": "float32", "shape": (4,), "names": ["x1", "y1", "x2", "y2"]},
    }
    features.update({key: {"dtype": dtype, "shape": (1,), "names": None} for key, dtype in _SCALARS.items()})
    return features


def frame_values(decision: Any) -> dict[str, np.ndarray]:
    """A Decision as a frame's values: arrays of the declared dtype and shape."""
    present = decision.box is not None
    box = decision.box if present else (np.nan,) * 4
    values = {
        PRESENT_KEY: present,
        TARGET_ID_KEY: -1 if decision.target_id is None else decision.target_id,
        DISTANCE_KEY: np.nan if decision.distance is None else decision.distance,
        THRESHOLD_KEY: np.nan if decision.threshold is None else decision.threshold,
        SOURCE_KEY: DECISION_SOURCE_CODES[decision.source],
        FRAME_KEY: decision.frame,
        STAMP_KEY: decision.stamp_ns,
    }
    frame = {key: np.array([value], dtype=_SCALARS[key]) for key, value in values.items()}
    frame[BOX_KEY] = np.asarray(box, dtype=np.float32)
    return frame


def carpe_info(session: Session, session_path: Path, image_topic: str) -> dict[str, Any]:
    """What meta/info.json says of the session under "carpe"."""
    return {
        "carpe_version": __version__,
        "session": session_path.name,
        "source": session.session.get("source", ""),
        "target": session.session.get("target", ""),
        "fps": session.fps,
        "image_topic": image_topic,
        "decision_sources": DECISION_SOURCE_CODES,
        "absent": "box, distance and lambda_d are NaN, target id is -1",
    }


def check_dataset_folder(out: str | Path) -> None:
    """Before any work: the dataset folder `out` is new or empty (a folder that holds anything is never replaced), in
    a folder that exists and is writable (carpe.files.check_output's rule for folders)."""
    out = Path(out)
    if out.is_symlink() or (out.exists() and not out.is_dir()):
        raise ExportError(f"--out {out}: exists and is not a folder: choose another name (export never overwrites)")
    if out.is_dir() and any(out.iterdir()):
        raise ExportError(f"--out {out}: exists and is not empty: choose another name (export never overwrites)")
    try:
        check_output(out, "--out", overwrite=False, folder=True)
    except OutputError as error:
        raise ExportError(str(error)) from None


def export_session(
    session_path: str | Path,
    out_dir: str | Path,
    repo_id: str | None = None,
    progress: bool = True,
    max_frames: int | None = None,
    camera_feature: str = CAMERA_FEATURES[0],
    vcodec: str = DEFAULT_EXPORT_CODEC,
) -> dict[str, Any]:
    """Write a recorded carpe session as a new LeRobot dataset (one episode) in `out_dir`; see the module docstring
    for what each frame holds. `repo_id` defaults to `default_repo_id(session_path)`; `max_frames` stops early.
    `camera_feature`: "video" (encoded with `vcodec`, one of EXPORT_CODECS) or "image" (PNG).

    Returns {"frames": frames written, "episode_index": 0, "skipped_frames": recorded frames without an image or a
    decision, "repo_id", "fps": the dataset's (integer) fps, "camera_feature", "vcodec" (None for images)}. Raises
    ExportError (a ValueError) for a missing or unreadable session, one recorded without images or decisions, and an
    existing `out_dir` that is not empty; VideoCodecUnavailable when PyAV's FFmpeg cannot encode `vcodec`.
    """
    if camera_feature not in CAMERA_FEATURES:
        raise ExportError(f"camera feature {camera_feature!r}: choose one of {', '.join(CAMERA_FEATURES)}")
    video = camera_feature == "video"
    if video:
        if vcodec not in EXPORT_CODECS:
            raise ExportError(f"video codec {vcodec!r}: choose one of {', '.join(EXPORT_CODECS)}")
        check_encoder(vcodec)
    session_path, out = Path(session_path), Path(out_dir)
    try:
        session = Session(session_path)
    except SessionError as error:
        raise ExportError(str(error)) from None
    check_dataset_folder(out)
    image_topic = session.image_topic()
    if image_topic is None:
        raise ExportError(
            f"{session_path} was recorded without images (record.image_format = none): a LeRobot dataset needs them"
        )
    if not session.count(TOPIC_DECISION):
        raise ExportError(f"{session_path} has no {TOPIC_DECISION} messages: nothing to label the frames with")
    if max_frames is not None and max_frames < 1:
        raise ExportError(f"max_frames must be >= 1, got {max_frames}")
    fps = round(session.fps)
    if fps < 1:
        raise ExportError(f"{session_path}: {session.fps} fps; a LeRobot dataset needs an integer rate >= 1")
    repo_id = repo_id or default_repo_id(session_path)
    total = session.count(image_topic) if max_frames is None else min(max_frames, session.count(image_topic))

    try:
        with atomic_output(out, overwrite=False) as partial:
            frames, skipped = _write_dataset(
                session, session_path, partial, fps, image_topic, total, progress, vcodec if video else None
            )
    except OutputExistsError:
        raise ExportError(f"cannot write {out}: it was created during the export; not overwritten") from None
    return {
        "frames": frames,
        "episode_index": 0,
        "skipped_frames": skipped,
        "repo_id": repo_id,
        "fps": fps,
        "camera_feature": camera_feature,
        "vcodec": vcodec if video else None,
    }


def _write_dataset(
    session: Session,
    session_path: Path,
    partial: Path,
    fps: int,
    image_topic: str,
    total: int,
    progress: bool,
    vcodec: str | None,
) -> tuple[int, int]:
    """The episode written into the (new) folder `partial` by recorder.lerobot_writer: (frames written, frames
    skipped). The camera is a video feature encoded with `vcodec`, or an image feature when it is None."""
    writer: EpisodeWriter | None = None
    frames = skipped = 0
    try:
        bar = progress_bar(total=total, desc=f"exporting {session_path.name}", unit="frame", enabled=progress)
        with bar:
            images = ImageReader(session, image_topic)
            for index, stamp, bundle in session.frames([image_topic, TOPIC_DECISION]):
                if image_topic not in bundle or TOPIC_DECISION not in bundle:
                    skipped += 1
                    continue
                image = images.image(index, stamp, bundle[image_topic])
                if image is None:  # video after lost data (a recovered file), until the next keyframe
                    skipped += 1
                    continue
                rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
                if writer is None:
                    writer = EpisodeWriter(
                        partial,
                        fps,
                        dataset_features(*rgb.shape[:2], "image" if vcodec is None else "video"),
                        CAMERA_KEY,
                        TASK,
                        vcodec=vcodec,
                        encoder_threads=ENCODER_THREADS,
                        png_threads=PNG_THREADS,
                        extra_info={"carpe": carpe_info(session, session_path, image_topic)},
                    )
                elif rgb.shape != writer.features[CAMERA_KEY]["shape"]:
                    first = writer.features[CAMERA_KEY]["shape"]
                    raise ExportError(
                        f"{session_path}: frame {frames} is {rgb.shape[1]} x {rgb.shape[0]}, the first was "
                        f"{first[1]} x {first[0]}: a LeRobot camera feature has one size"
                    )
                decision, _ = codec.decision_from_pb(bundle[TOPIC_DECISION])
                writer.add_frame(rgb, frame_values(decision))
                frames += 1
                bar.update()
                if frames == total:
                    break
        if writer is None:
            raise ExportError(f"{session_path}: no frame has both an image and a decision")
        writer.finish()
    finally:
        if writer is not None:
            writer.close()  # after an error: stops the encoder before atomic_output removes the folder
    return frames, skipped


# -- a LeRobot dataset as a source ----------------------------------------------------------------------


def _to_bgr(value: Any, where: str) -> np.ndarray:
    """A camera value as H x W x 3 uint8 BGR: lerobot gives C x H x W floats in [0, 1] (torch)."""
    array = value.numpy() if hasattr(value, "numpy") else np.asarray(value)
    if array.ndim == 3 and array.shape[0] in (1, 3, 4) and array.shape[2] not in (1, 3, 4):
        array = array.transpose(1, 2, 0)
    if array.ndim != 3 or array.shape[2] not in (1, 3, 4):
        raise SourceError(f"{where}: expected a C x H x W image, got shape {array.shape}")
    if np.issubdtype(array.dtype, np.floating):
        array = np.clip(np.rint(array * 255.0), 0, 255)
    array = np.ascontiguousarray(array, dtype=np.uint8)
    conversion = {1: cv2.COLOR_GRAY2BGR, 3: cv2.COLOR_RGB2BGR, 4: cv2.COLOR_RGBA2BGR}[array.shape[2]]
    return cv2.cvtColor(array, conversion)


class LeRobotSource:
    """The frames of one camera feature of a local LeRobot (v3.0) dataset, in dataset order.

    - camera_key: the image or video feature to read; default the dataset's only one (the error lists them).
    - episode: which episode; default the only one (a dataset with several needs one named).
    - stamps: carpe.stamp_ns where the dataset has it (a carpe export: the session's own stamps), else the
      dataset's `timestamp` in nanoseconds; fps: the one given, else the session's exact rate for a carpe export,
      else the dataset's.
    - An image feature is read from the parquet rows; a video feature is decoded with PyAV (recorder.lerobot_video),
      the frame of each row at the episode's `from_timestamp` plus the row's `timestamp`, as LeRobot's loader picks
      it, one frame at a time. Other cameras are not decoded.
    """

    def __init__(
        self,
        root: str | Path,
        repo_id: str | None = None,
        camera_key: str | None = None,
        episode: int | None = None,
        fps: float | None = None,
    ) -> None:
        self.root = Path(root)
        if fps is not None and fps <= 0:
            raise SourceError(f"fps must be > 0, got {fps}")
        info = _read_info(self.root)
        features = info["features"]
        self.camera_key = _choose_camera(self.root, features, camera_key)
        self.episode = _choose_episode(self.root, info, episode)
        carpe = info.get("carpe") if isinstance(info.get("carpe"), dict) else {}
        self.fps = float(fps or carpe.get("fps") or info.get("fps") or 0)
        if self.fps <= 0:
            raise SourceError(f"LeRobot dataset {self.root}: meta/info.json declares no frame rate; pass fps")
        repo_id = repo_id or f"local/{self.root.resolve().name}"
        try:
            from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
        except ImportError as error:
            raise SourceError(f"cannot read LeRobot datasets: {error} (scripts/setup installs lerobot)") from None
        self._where = f"LeRobot dataset {self.root} {self.camera_key}"
        with _dataset_errors(self.root):
            self._video = None
            if features[self.camera_key].get("dtype") == "video":
                # Before LeRobotDataset, which downloads from the hub the video files it does not find.
                meta = LeRobotDatasetMetadata(repo_id, root=self.root)
                self._video = _episode_video(self.root, meta, self.camera_key, self.episode or 0)
            self._dataset = LeRobotDataset(
                repo_id,
                root=self.root,
                episodes=None if self.episode is None else [self.episode],
                video_backend="pyav",  # never used: rows are read without their videos, which are decoded here
            )
            rows = self._dataset.hf_dataset.with_format(None)  # plain values: no image decoded, no tensors
            if len(rows) == 0:
                raise SourceError(f"LeRobot dataset {self.root}: no frames")
            self._timestamps = [float(seconds) for seconds in rows["timestamp"]]  # float32 from the episode start
            if STAMP_KEY in features:
                self._stamps = [int(stamp) for stamp in rows[STAMP_KEY]]
            else:
                self._stamps = [_stamp_ns(seconds) for seconds in self._timestamps]
            first = next(self._images(limit=1))
        description = f"lerobot:{self.root.resolve().name}:{self.camera_key}"
        if self.episode is not None:
            description += f":episode {self.episode}"
        num_frames = len(self._stamps)
        self.info = SourceInfo(description, self.fps, int(first.shape[1]), int(first.shape[0]), num_frames)

    def _images(self, limit: int | None = None) -> Iterator[np.ndarray]:
        """The camera's frames in row order (the first `limit`), BGR."""
        count = len(self._stamps) if limit is None else min(limit, len(self._stamps))
        if self._video is not None:
            frames = decode_frames_at(self._video, self._timestamps[:count], self._dataset.tolerance_s, self._where)
            with closing(frames):
                yield from frames
            return
        for index in range(count):
            value = self._dataset.hf_dataset[index][self.camera_key]
            yield _to_bgr(value, f"{self.root.name} frame {index}")

    def __iter__(self) -> Iterator[Frame]:
        with _dataset_errors(self.root):
            for index, (image, stamp) in enumerate(zip(self._images(), self._stamps, strict=True)):
                yield Frame(index=index, stamp_ns=stamp, image=image)


def _stamp_ns(seconds: float) -> int:
    """A float32 `timestamp` in nanoseconds, read as the shortest decimal that is that float32 (0.1, not
    0.100000001490116): the float32 holds no more than that, and index / fps gives round stamps."""
    return int(round(float(np.format_float_positional(np.float32(seconds), unique=True)) * 1e9))


def _episode_video(root: Path, meta: Any, camera_key: str, episode: int) -> EpisodeVideo:
    """Where an episode's frames of a video camera are, the file checked to be there."""
    path = root / meta.get_video_file_path(episode, camera_key)
    if not path.is_file():
        raise SourceError(
            f"LeRobot dataset {root}: {camera_key}'s video for episode {episode} is missing "
            f"({path.relative_to(root)}): copied in part?"
        )
    start = float(meta.episodes[episode][f"videos/{camera_key}/from_timestamp"])
    codec = meta.features[camera_key].get("info", {}).get("video.codec")
    return EpisodeVideo(path, start, codec)


@contextmanager
def _dataset_errors(root: Path):
    """What lerobot, datasets and pyarrow raise on a broken dataset, as one SourceError naming the folder."""
    import datasets.exceptions
    import pyarrow

    try:
        yield
    except SourceError:
        raise
    except (
        OSError,
        ValueError,
        KeyError,
        IndexError,
        pyarrow.ArrowException,
        datasets.exceptions.DatasetsError,
    ) as error:
        raise SourceError(
            f"cannot read LeRobot dataset {root}: corrupt or unreadable ({type(error).__name__}: {error})"
        ) from error


def _read_info(root: Path) -> dict[str, Any]:
    """meta/info.json, checked for what lerobot needs to load the dataset from disk: it would otherwise try to
    download what is missing from the hub."""
    if not root.is_dir():
        raise SourceError(f"LeRobot dataset not found: {root}")
    path = root / "meta" / "info.json"
    if not path.is_file():
        raise SourceError(f"{root} is not a LeRobot dataset: no meta/info.json")
    try:
        info = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as error:
        raise SourceError(f"{path}: not readable JSON ({error})") from None
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise SourceError(f"{path}: no 'features' table; not a LeRobot dataset's info.json")
    version = str(info.get("codebase_version", "?"))
    if not version.startswith("v3."):
        raise SourceError(
            f"LeRobot dataset {root} is format {version}; this lerobot reads v3.0 "
            "(convert it with lerobot.datasets.v30.convert_dataset_v21_to_v30)"
        )
    missing = [
        name
        for name, present in (
            ("meta/tasks.parquet", (root / "meta" / "tasks.parquet").is_file()),
            ("meta/episodes/*/*.parquet", any((root / "meta" / "episodes").glob("*/*.parquet"))),
            ("data/*/*.parquet", any((root / "data").glob("*/*.parquet"))),
        )
        if not present
    ]
    if missing or not info.get("total_frames"):
        what = f"missing {', '.join(missing)}" if missing else "total_frames is 0"
        raise SourceError(f"LeRobot dataset {root} is incomplete ({what}): not finalized, or copied in part?")
    return info


def _choose_camera(root: Path, features: dict[str, Any], camera_key: str | None) -> str:
    cameras = [key for key, ft in features.items() if isinstance(ft, dict) and ft.get("dtype") in _CAMERA_DTYPES]
    listed = ", ".join(f"{key} ({features[key]['dtype']})" for key in cameras) or "none"
    if not cameras:
        raise SourceError(f"LeRobot dataset {root}: no image or video feature; features: {', '.join(features)}")
    if camera_key is None and len(cameras) == 1:
        return cameras[0]
    if camera_key is None:
        raise SourceError(f"LeRobot dataset {root}: {len(cameras)} camera features, pass one; found: {listed}")
    if camera_key not in cameras:
        raise SourceError(f"LeRobot dataset {root}: no camera feature {camera_key!r}; found: {listed}")
    return camera_key


def _choose_episode(root: Path, info: dict[str, Any], episode: int | None) -> int | None:
    """None (all, when there is one episode) or a checked episode index."""
    total = int(info.get("total_episodes") or 0)
    if episode is None:
        if total > 1:
            raise SourceError(f"LeRobot dataset {root}: {total} episodes, pass one (0..{total - 1})")
        return None
    if not 0 <= episode < total:
        raise SourceError(f"LeRobot dataset {root}: no episode {episode}; it has {total} (0..{total - 1})")
    return episode
