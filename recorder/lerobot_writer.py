"""A one-episode LeRobot v3.0 dataset written without lerobot: the files that lerobot 0.4.4's
`LeRobotDataset.create(...)`, `add_frame` for each frame, `save_episode()` and `finalize()` write, with the same
schemas and values, written with pyarrow (parquet), PyAV (the MP4, through recorder.lerobot_video with lerobot's
encoder settings) and numpy (the statistics, recorder.lerobot_stats).

Why not lerobot's API: importing lerobot.datasets imports torch, torchvision and torch._dynamo, 0.8-0.97 GB of
memory with torch's CUDA build before a frame is written, and writing needs none of them. tests/test_lerobot.py
checks each file against what lerobot's own API writes for the same frames.

What `EpisodeWriter` writes in a new folder (paths as lerobot.datasets.utils names them, chunk 0, file 0):
- meta/info.json: lerobot's dataset info (fps, features with lerobot's default ones added, totals, paths, the
  video's codec info), with the caller's extra keys after lerobot's.
- meta/stats.json and the episode's `stats/<feature>/<statistic>` columns: lerobot's statistics.
- meta/tasks.parquet: the task and its index, written by pandas as lerobot writes it (the task is the index).
- meta/episodes/chunk-000/file-000.parquet: the episode's row (length, tasks, where its rows and video are).
- data/chunk-000/file-000.parquet: one row per frame, the features but a video one, typed as `datasets` types
  lerobot's features, its feature description in the schema's "huggingface" metadata.
- videos/<camera>/chunk-000/file-000.mp4 for a video camera, encoded as frames come; an image camera is PNG bytes
  in the data rows (PIL, lerobot's compression level 6).

Scope: one episode, one task, one camera (a `video` or `image` feature, H x W x 3), numeric features of shape (1,)
or (n,). Where the files differ from lerobot's, legitimately:
- the data parquet's "huggingface" metadata has no "fingerprint": that is `datasets`' cache key of lerobot's
  in-memory table (a hash of it), and `datasets` makes one of its own for a file it loads;
- with an image camera the data rows are written in row groups of IMAGE_ROWS_PER_GROUP frames (datasets' own size
  for image data) rather than one for the episode, so that no more than that many frames' PNG bytes are held.
Memory: the numeric columns are held until the end (tens of bytes a frame); an image camera's downsized frames, which
lerobot's statistics sample from once the number of frames is known, go to a temporary file (about 50 KB a frame
at 768 x 576), and at most PNG_BACKLOG frames wait for the PNG threads.
"""

from __future__ import annotations

import io
import json
import tempfile
from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from recorder.lerobot_stats import VideoStats, downsample, image_stats, numeric_stats, sample_indices
from recorder.lerobot_video import VideoEncoder, count_frames, lerobot_video_info, video_duration_s

# lerobot 0.4.4's format constants (lerobot.datasets.lerobot_dataset.CODEBASE_VERSION, lerobot.datasets.utils)
CODEBASE_VERSION = "v3.0"
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": (1,), "names": None},
    "frame_index": {"dtype": "int64", "shape": (1,), "names": None},
    "episode_index": {"dtype": "int64", "shape": (1,), "names": None},
    "index": {"dtype": "int64", "shape": (1,), "names": None},
    "task_index": {"dtype": "int64", "shape": (1,), "names": None},
}
DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
PNG_COMPRESS_LEVEL = 6  # LeRobotDataset.add_frame's for an image feature (1 is for a video's temporary PNG files)
IMAGE_ROWS_PER_GROUP = 100  # datasets.config.PARQUET_ROW_GROUP_SIZE_FOR_IMAGE_DATASETS
PNG_BACKLOG = 8  # an image camera's frames handed to the PNG threads and not yet encoded (H x W x 3 bytes each)

_ARROW_TYPES = {"bool": pa.bool_(), "int64": pa.int64(), "float32": pa.float32(), "float64": pa.float64()}
_CAMERA_DTYPES = ("video", "image")
_IMAGE_ARROW_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])  # datasets.Image's storage


def _hf_feature(feature: Mapping[str, Any]) -> dict[str, Any]:
    """How `datasets` 4 describes a lerobot feature in the parquet metadata (lerobot.datasets.utils.
    get_hf_features_from_features, then datasets.Features.to_dict)."""
    if feature["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": feature["dtype"], "_type": "Value"}
    shape = tuple(feature["shape"])
    return value if shape == (1,) else {"feature": value, "length": shape[0], "_type": "List"}


def _arrow_type(feature: Mapping[str, Any]) -> pa.DataType:
    if feature["dtype"] == "image":
        return _IMAGE_ARROW_TYPE
    value = _ARROW_TYPES[feature["dtype"]]
    shape = tuple(feature["shape"])
    return value if shape == (1,) else pa.list_(value, shape[0])


def _check_features(features: Mapping[str, Mapping[str, Any]], camera_key: str) -> None:
    """What this writer writes: one camera, the rest numeric of shape (1,) or (n,); names without '/' (lerobot)."""
    cameras = [key for key, feature in features.items() if feature["dtype"] in _CAMERA_DTYPES]
    if cameras != [camera_key]:
        raise ValueError(f"one camera feature, {camera_key!r}, is written; the features have {cameras}")
    shape = tuple(features[camera_key]["shape"])
    if len(shape) != 3 or shape[2] != 3:
        raise ValueError(f"camera {camera_key!r}: shape {shape}; H x W x 3 is written")
    for key, feature in features.items():
        if "/" in key:
            raise ValueError(f"feature {key!r}: LeRobot feature names have no '/'")
        if key in DEFAULT_FEATURES:
            raise ValueError(f"feature {key!r} is one of lerobot's own, which the writer adds")
        if key == camera_key:
            continue
        if feature["dtype"] not in _ARROW_TYPES or len(tuple(feature["shape"])) != 1:
            raise ValueError(f"feature {key!r}: {feature['dtype']} {tuple(feature['shape'])} is not written")


class EpisodeWriter:
    """Writes one episode, frame by frame, into `root` (a new folder, created here).

    features: lerobot's feature description (dtype, shape, names) of the camera `camera_key` (dtype "video" or
    "image", H x W x 3) and of numeric features; lerobot's own (timestamp, frame_index, ...) are added. fps: an
    integer, as lerobot's. task: every frame's. vcodec: a video camera's encoder (one of lerobot_video's
    EXPORT_CODECS), with `encoder_threads`. png_threads: the threads encoding an image camera's PNGs (PIL lets go
    of the GIL while it compresses; the bytes do not depend on the threads). extra_info: keys added to
    meta/info.json after lerobot's.

    `add_frame(image, values)` for each frame, then `finish()`; `close()` in any case (a `with` block does it),
    which after an error stops the encoder and leaves the folder incomplete for the caller to remove."""

    def __init__(
        self,
        root: str | Path,
        fps: int,
        features: Mapping[str, Mapping[str, Any]],
        camera_key: str,
        task: str,
        vcodec: str | None = None,
        encoder_threads: int | None = None,
        png_threads: int = 1,
        extra_info: Mapping[str, Any] | None = None,
    ) -> None:
        _check_features(features, camera_key)
        if int(fps) != fps or fps < 1:
            raise ValueError(f"fps {fps}: LeRobot datasets have an integer frame rate >= 1")
        self.root, self.fps, self.task = Path(root), int(fps), task
        self.camera_key = camera_key
        self.video = features[camera_key]["dtype"] == "video"
        if self.video and vcodec is None:
            raise ValueError(f"camera {camera_key!r} is a video feature: name its encoder (vcodec)")
        self.features = {key: dict(feature) for key, feature in {**features, **DEFAULT_FEATURES}.items()}
        self._extra_info = dict(extra_info or {})
        self._shape = tuple(features[camera_key]["shape"])
        self._values = [key for key in features if key != camera_key]  # the caller's numeric features
        self._columns: dict[str, list[Any]] = {key: [] for key in self._values}
        self.frames = 0
        self._finished = False
        self.root.mkdir()
        self._data_path = self.root / DATA_PATH.format(chunk_index=0, file_index=0)
        self._data_path.parent.mkdir(parents=True)
        self._data_writer: pq.ParquetWriter | None = None
        self._rows_written = 0
        self._images: list[Future[bytes]] = []  # an image camera's PNGs of the rows not yet written, in order
        self._png_pool: ThreadPoolExecutor | None = None
        self._encoder: VideoEncoder | None = None
        self._video_stats: VideoStats | None = None
        self._samples = None  # an image camera's downsized frames, for its statistics
        if self.video:
            self._video_path = self.root / VIDEO_PATH.format(video_key=camera_key, chunk_index=0, file_index=0)
            self._video_path.parent.mkdir(parents=True)
            height, width = self._shape[:2]
            self._encoder = VideoEncoder(self._video_path, self.fps, vcodec, width, height, encoder_threads)
            self._video_stats = VideoStats()
        else:
            self._samples = tempfile.TemporaryFile(dir=self.root, prefix=".samples-")
            self._png_pool = ThreadPoolExecutor(max(1, png_threads), thread_name_prefix="lerobot-png")

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def add_frame(self, image: np.ndarray, values: Mapping[str, Any]) -> None:
        """One frame: the camera's H x W x 3 uint8 RGB image, and a value of each numeric feature (of its shape:
        a scalar or a 1-element array for shape (1,)). An image camera's `image` is encoded by a thread after this
        returns: it must not be changed afterwards."""
        if self._finished:
            raise RuntimeError("the episode is finished")
        if image.shape != self._shape or image.dtype != np.uint8:
            raise ValueError(
                f"frame {self.frames}: image {image.dtype} {image.shape}, the camera is uint8 {self._shape}"
            )
        if set(values) != set(self._values):
            raise ValueError(
                f"frame {self.frames}: values for {sorted(values)}, the features are {sorted(self._values)}"
            )
        for key in self._values:
            feature = self.features[key]
            value = np.asarray(values[key], dtype=feature["dtype"])
            shape = tuple(feature["shape"])
            if value.shape not in ((shape, ()) if shape == (1,) else (shape,)):
                raise ValueError(f"frame {self.frames}: {key} has shape {value.shape}, the feature {shape}")
            # a shape-(1,) feature is a scalar column, as lerobot stores it
            self._columns[key].append(value.reshape(()) if shape == (1,) else value)
        if self.video:
            self._encoder.encode(image)
            self._video_stats.update(image)
        else:
            self._images.append(self._png_pool.submit(_png, image))
            if len(self._images) > PNG_BACKLOG:
                self._images[-PNG_BACKLOG - 1].result()  # at most PNG_BACKLOG frames wait for their thread
            self._samples.write(np.ascontiguousarray(downsample(image.transpose(2, 0, 1))).tobytes())
        self.frames += 1
        if len(self._images) == IMAGE_ROWS_PER_GROUP:
            self._write_rows()

    def finish(self) -> int:
        """Write the episode's files; the number of frames. At least one frame must have been added."""
        if self.frames == 0:
            raise ValueError("an episode needs at least one frame")
        self._finished = True
        episode: dict[str, Any] = {
            "episode_index": 0,
            "tasks": [self.task],
            "length": self.frames,
            "data/chunk_index": 0,
            "data/file_index": 0,
            "dataset_from_index": 0,
            "dataset_to_index": self.frames,
        }
        self._write_rows()
        self._data_writer.close()
        self._data_writer = None
        if self.video:
            self._encoder.close()
            self._encoder = None
            encoded = count_frames(self._video_path)
            if encoded != self.frames:
                raise RuntimeError(f"the video encoder wrote {encoded} of {self.frames} frames")
            self.features[self.camera_key]["info"] = lerobot_video_info(self._video_path)
            episode.update(
                {
                    f"videos/{self.camera_key}/chunk_index": 0,
                    f"videos/{self.camera_key}/file_index": 0,
                    f"videos/{self.camera_key}/from_timestamp": 0.0,
                    f"videos/{self.camera_key}/to_timestamp": 0.0 + video_duration_s(self._video_path),
                }
            )
        stats = self._stats()
        episode.update(
            {f"stats/{key}/{name}": value for key, values in stats.items() for name, value in values.items()}
        )
        episode["meta/episodes/chunk_index"] = 0
        episode["meta/episodes/file_index"] = 0
        self._write_tasks()
        self._write_episode(episode)
        _write_json(self.root / STATS_PATH, {key: _lists(values) for key, values in stats.items()})
        _write_json(self.root / INFO_PATH, self._info())
        return self.frames

    def close(self) -> None:
        """Release the encoder, the parquet writer and the temporary file (after `finish`, or instead of it)."""
        if self._encoder is not None:
            self._encoder.abort()
            self._encoder = None
        if self._data_writer is not None:
            self._data_writer.close()
            self._data_writer = None
        if self._png_pool is not None:
            self._png_pool.shutdown(cancel_futures=True)
            self._png_pool = None
        if self._samples is not None:
            self._samples.close()
            self._samples = None

    # -- the files ---------------------------------------------------------------------------------------

    def _row_features(self) -> list[str]:
        """The data parquet's columns: the features in order, a video camera's left out (it is in the MP4)."""
        return [key for key, feature in self.features.items() if feature["dtype"] != "video"]

    def _write_rows(self) -> None:
        """The rows added since the last call, as a row group of the data parquet (opened on the first call)."""
        start, stop = self._rows_written, self.frames
        if self._data_writer is None:
            hf_features = {key: _hf_feature(self.features[key]) for key in self._row_features()}
            self._schema = pa.schema(
                [pa.field(key, _arrow_type(self.features[key])) for key in self._row_features()],
                metadata={"huggingface": json.dumps({"info": {"features": hf_features}})},
            )
            self._data_writer = pq.ParquetWriter(
                self._data_path, self._schema, compression="snappy", use_dictionary=True
            )
        if stop == start:
            return
        columns = []
        for key in self._row_features():
            feature = self.features[key]
            if key == self.camera_key:
                # datasets keeps the file's name, not its folder, when it embeds an image file's bytes
                images = [
                    {"bytes": png.result(), "path": f"frame-{start + row:06d}.png"}
                    for row, png in enumerate(self._images)
                ]
                columns.append(pa.array(images, type=_IMAGE_ARROW_TYPE))
            elif key in self._columns:
                columns.append(_arrow_column(np.stack(self._columns[key][start:stop]), feature))
            else:
                columns.append(_arrow_column(self._default_column(key, start, stop), feature))
        self._data_writer.write_table(pa.Table.from_arrays(columns, schema=self._schema))
        self._rows_written = stop
        self._images.clear()

    def _default_column(self, key: str, start: int, stop: int) -> np.ndarray:
        """lerobot's own features of rows start..stop, as LeRobotDataset.add_frame and save_episode make them: the
        frame's index, its time index / fps (float64 here; float32 in the parquet), episode 0, task 0."""
        frames = np.arange(start, stop)
        return {
            "timestamp": frames / self.fps,
            "frame_index": frames,
            "episode_index": np.full(stop - start, 0),
            "index": frames,
            "task_index": np.full(stop - start, 0),
        }[key]

    def _stats(self) -> dict[str, dict[str, np.ndarray]]:
        """The episode's statistics per feature, in lerobot's order: the features in order, but a video camera's
        last (lerobot adds those when its encoder is done), and none for a video of fewer than 2 frames."""
        stats = {}
        for key in self.features:
            if key == self.camera_key:
                if not self.video:
                    stats[key] = image_stats(self._sampled_frames())
            elif key in self._columns:
                stats[key] = numeric_stats(np.stack(self._columns[key]))
            else:
                stats[key] = numeric_stats(self._default_column(key, 0, self.frames))
        if self.video:
            video = self._video_stats.result()
            if video is not None:
                stats[self.camera_key] = video
        return stats

    def _sampled_frames(self) -> np.ndarray:
        """The downsized frames lerobot reads back for an image camera's statistics, (samples, C, h, w) uint8."""
        height, width = self._shape[:2]
        small = downsample(np.zeros((3, height, width), np.uint8)).shape
        size = int(np.prod(small))
        indices = sample_indices(self.frames)
        sampled = np.empty((len(indices), *small), np.uint8)
        for row, index in enumerate(indices):
            self._samples.seek(index * size)
            sampled[row] = np.frombuffer(self._samples.read(size), np.uint8).reshape(small)
        return sampled

    def _write_tasks(self) -> None:
        import pandas  # lerobot writes the tasks with pandas: its metadata makes the task the index on reading

        path = self.root / TASKS_PATH
        path.parent.mkdir(parents=True, exist_ok=True)
        pandas.DataFrame({"task_index": range(1)}, index=[self.task]).to_parquet(path)

    def _write_episode(self, episode: dict[str, Any]) -> None:
        """The episode's row, typed as lerobot's pyarrow infers it from the same Python values."""
        path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True)
        table = pa.Table.from_pydict({key: [_plain(value)] for key, value in episode.items()})
        with pq.ParquetWriter(path, schema=table.schema, compression="snappy", use_dictionary=True) as writer:
            writer.write_table(table)

    def _info(self) -> dict[str, Any]:
        """meta/info.json as lerobot's create_empty_dataset_info and save_episode leave it, extra keys last."""
        features = {key: {**feature, "shape": list(feature["shape"])} for key, feature in self.features.items()}
        return {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": None,
            "total_episodes": 1,
            "total_frames": self.frames,
            "total_tasks": 1,
            "chunks_size": DEFAULT_CHUNK_SIZE,
            "data_files_size_in_mb": DEFAULT_DATA_FILE_SIZE_IN_MB,
            "video_files_size_in_mb": DEFAULT_VIDEO_FILE_SIZE_IN_MB,
            "fps": self.fps,
            "splits": {"train": "0:1"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video else None,
            "features": features,
            **self._extra_info,
        }


def _png(rgb: np.ndarray) -> bytes:
    """An image as lerobot's image writer saves it (PIL, compression level 6)."""
    png = io.BytesIO()
    Image.fromarray(rgb).save(png, format="PNG", compress_level=PNG_COMPRESS_LEVEL)
    return png.getvalue()


def _arrow_column(column: np.ndarray, feature: Mapping[str, Any]) -> pa.Array:
    """A column of the feature's dtype (cast by numpy: the float64 timestamps to float32, rounded to nearest as
    `datasets` casts them), a vector feature's as a fixed-size list."""
    value_type = _ARROW_TYPES[feature["dtype"]]
    column = column.astype(feature["dtype"], copy=False)
    if column.ndim == 1:
        return pa.array(column, type=value_type)
    return pa.FixedSizeListArray.from_arrays(pa.array(column.reshape(-1), type=value_type), column.shape[1])


def _plain(value: Any) -> Any:
    """A value as lerobot hands it to pyarrow: arrays as (nested) lists."""
    return value.tolist() if isinstance(value, np.ndarray) else value


def _lists(stats: Mapping[str, np.ndarray]) -> dict[str, Any]:
    return {name: value.tolist() for name, value in stats.items()}


def _write_json(path: Path, data: dict[str, Any]) -> None:
    """As lerobot.datasets.utils.write_json: 4 spaces, non-ASCII kept, NaN written as NaN."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as file:
        json.dump(data, file, indent=4, ensure_ascii=False)
