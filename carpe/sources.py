"""Frame sources: video file, MOT-style image sequence (img1/ + seqinfo.ini), camera index, and the kinds that
other layers register (a ROS 2 bag, a LeRobot dataset) under the `carpe.sources` entry-point group.

Time stamps come from the source: frame index / fps, never from the wall clock, so that a run is a function of its
input. The fps is the one given (`carpe run --fps`), which overrides what the source declares (a container's rate,
seqinfo.ini's frameRate, a camera's nominal rate), else the declared one; every kind here honours it the same way.
"""

from __future__ import annotations

import configparser
import math
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, Any

from carpe.errors import InputError, UsageError
from carpe.types import Frame

if TYPE_CHECKING:  # OpenCV is imported where a source is opened: what only names SourceInfo (the recorder,
    import cv2  # a replay) does not pay for it


class SourceError(InputError):
    """The source cannot be opened or read."""


@dataclass(frozen=True)
class SourceInfo:
    description: str
    fps: float
    width: int
    height: int
    num_frames: int | None  # None for a live camera


class VideoSource:
    """A video file read with OpenCV (FFmpeg backend)."""

    def __init__(self, path: str | Path, fps: float | None = None) -> None:
        import cv2

        self.path = Path(path)
        if not self.path.is_file():
            raise SourceError(f"video file not found: {self.path}")
        capture = cv2.VideoCapture(str(self.path))
        ok, first = capture.read() if capture.isOpened() else (False, None)
        if not ok or first is None:
            capture.release()
            raise SourceError(f"cannot read video {self.path}: not a video OpenCV can decode, or it has no frames")
        container_fps = capture.get(cv2.CAP_PROP_FPS)
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        capture.release()
        self.fps = float(fps if fps is not None else (container_fps if container_fps and container_fps > 0 else 0))
        if self.fps <= 0:
            raise SourceError(f"video {self.path} declares no frame rate; pass one with --fps")
        self.info = SourceInfo(f"video:{self.path.name}", self.fps, first.shape[1], first.shape[0], count or None)

    def __iter__(self) -> Iterator[Frame]:
        import cv2

        return _read_capture(cv2.VideoCapture(str(self.path)), self.fps)


class ImageSequenceSource:
    """A MOTChallenge sequence folder: seqinfo.ini and an image folder (imDir, default img1/)."""

    def __init__(self, folder: str | Path, fps: float | None = None) -> None:
        self.folder = Path(folder)
        ini = self.folder / "seqinfo.ini"
        parser = configparser.ConfigParser()
        if not parser.read(ini):
            raise SourceError(f"{self.folder} is not an image sequence: no readable seqinfo.ini")
        try:
            section = parser["Sequence"]
            self.fps = float(section.get("frameRate", "0"))
            image_dir = self.folder / section.get("imDir", "img1")
            extension = section.get("imExt", ".jpg")
        except (KeyError, ValueError) as error:
            raise SourceError(f"{ini}: malformed [Sequence] section: {error}") from None
        self.images = sorted(image_dir.glob(f"*{extension}"))
        if not self.images:
            raise SourceError(f"{image_dir}: no {extension} images")
        if fps is not None:
            self.fps = fps
        elif self.fps <= 0:
            raise SourceError(f"{ini}: frameRate must be > 0 (or pass one with --fps)")
        first = _read_image(self.images[0])
        self.info = SourceInfo(f"images:{self.folder.name}", self.fps, first.shape[1], first.shape[0], len(self.images))

    def __iter__(self) -> Iterator[Frame]:
        for index, path in enumerate(self.images):
            yield Frame(index=index, stamp_ns=stamp_ns(index, self.fps), image=_read_image(path))


class CameraSource:
    """A live camera by index. Stamps are index / fps (the nominal rate), not capture wall time."""

    def __init__(self, index: int, fps: float | None = None) -> None:
        import cv2

        self.index = index
        capture = cv2.VideoCapture(index)
        if not capture.isOpened():
            raise SourceError(f"cannot open camera {index}")
        ok, first = capture.read()
        nominal = capture.get(cv2.CAP_PROP_FPS)
        capture.release()
        if not ok:
            raise SourceError(f"camera {index} gives no frames")
        self.fps = float(fps if fps is not None else (nominal if nominal and nominal > 0 else 30.0))
        self.info = SourceInfo(f"camera:{index}", self.fps, first.shape[1], first.shape[0], None)

    def __iter__(self) -> Iterator[Frame]:
        import cv2

        return _read_capture(cv2.VideoCapture(self.index), self.fps)


Source = VideoSource | ImageSequenceSource | CameraSource


def stamp_ns(index: int, fps: float) -> int:
    """Source time of frame `index` in nanoseconds; computed from the index (not by adding a rounded
    period each frame) so that long sessions do not drift."""
    return int(round(index * 1e9 / fps))


def _read_capture(capture: cv2.VideoCapture, fps: float) -> Iterator[Frame]:
    """Frames of an OpenCV capture until it ends, stamped from their index."""
    try:
        index = 0
        while True:
            ok, image = capture.read()
            if not ok:
                break
            yield Frame(index=index, stamp_ns=stamp_ns(index, fps), image=image)
            index += 1
    finally:
        capture.release()


def _read_image(path: Path):
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise SourceError(f"cannot read image {path}")
    return image


SOURCE_GROUP = "carpe.sources"


@dataclass(frozen=True)
class SourceKind:
    """A kind of source that a layer above the core registers (entry-point group `carpe.sources`).

    `claims(spec)` says, cheaply and without opening anything, whether a spec is of this kind; `open(spec, fps,
    **options)` opens it with the options it names in `options` (e.g. `topic` for a ROS 2 bag)."""

    name: str
    claims: Callable[[str], bool]
    open: Callable[..., Any]
    options: tuple[str, ...] = ()


def registered_kinds() -> list[SourceKind]:
    """The registered source kinds, in entry-point name order (checked before the built-in ones)."""
    return [point.load() for point in sorted(entry_points(group=SOURCE_GROUP), key=lambda p: p.name)]


def open_source(spec: str, fps: float | None = None, **options: Any) -> Any:
    """A source from a command-line spec: a registered kind that claims it (a ROS 2 bag, a LeRobot dataset),
    else a camera index (`0`), a sequence folder, or a video file. `options` (None = not given) go to the kind
    that opens the spec; one it does not take is refused, naming the kinds that do."""
    check_fps(fps)
    given = {name: value for name, value in options.items() if value is not None}
    kinds = registered_kinds()
    kind = next((kind for kind in kinds if kind.claims(spec)), None)
    _check_options(given, kind, kinds)
    if kind is not None:
        return kind.open(spec, fps, **given)
    if spec.isdigit():
        return CameraSource(int(spec), fps)
    path = Path(spec)
    if path.is_dir():
        return ImageSequenceSource(path, fps)
    if not path.exists():
        raise SourceError(f"source not found: {spec}")
    return VideoSource(path, fps)


def check_fps(fps: float | None) -> None:
    """A frame rate given for a source is a finite number > 0 (None: the source's own)."""
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise UsageError(f"--fps {fps:g}: expected a finite number of frames a second > 0")


def _check_options(given: Mapping[str, Any], kind: SourceKind | None, kinds: list[SourceKind]) -> None:
    for name in given:
        if kind is None or name not in kind.options:
            takers = [k.name for k in kinds if name in k.options] or ["no kind of source"]
            flag = "--" + name.replace("_", "-")
            raise UsageError(f"{flag} is for {' and '.join(takers)} sources")
