"""A labelled sequence as another camera would have given it: a MOT-style sequence folder (img1/, seqinfo.ini,
gt/gt.txt) of its frames, every frame re-encoded as a low-quality JPEG, or every n-th frame only.

The folder is what `carpe.sources.ImageSequenceSource` reads: its stamps are index / frameRate, so keeping every
n-th frame with frameRate divided by n keeps each kept frame's stamp; the gt is renumbered to the kept frames.
Used by benchmarks/follow_suite.py --matrix.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
from tqdm import tqdm

from carpe.sources import open_source


@dataclass(frozen=True)
class Camera:
    """What the frames go through before the detector."""

    jpeg_quality: int | None = None  # each frame stored as JPEG of this OpenCV quality (None: lossless PNG)
    keep_every: int = 1  # keep frames 0, n, 2n, ...

    @property
    def folder(self) -> str:
        """The copy's folder name, from every setting: a changed setting writes (and records) a new copy."""
        name = f"jpeg{self.jpeg_quality}" if self.jpeg_quality is not None else "png"
        return name + (f"-every{self.keep_every}" if self.keep_every > 1 else "")

    def describe(self) -> str:
        what = [f"JPEG quality {self.jpeg_quality} (OpenCV)"] if self.jpeg_quality is not None else []
        if self.keep_every > 1:
            what.append(f"one frame in {self.keep_every}, frame rate / {self.keep_every}, stamps kept")
        return ", ".join(what) or "as recorded"


def ensure_copy(video: Path, gt: Path, folder: Path, camera: Camera) -> Path:
    """The sequence folder of `video` through `camera` at `folder` (written unless complete): its gt path."""
    if not (folder / "seqinfo.ini").is_file():  # a copy is renamed into place only once complete
        write_copy(video, gt, folder, camera)
    return folder / "gt" / "gt.txt"


def write_copy(video: Path, gt: Path, folder: Path, camera: Camera) -> None:
    source = open_source(str(video))
    info = source.info
    temporary = folder.with_name(f".{folder.name}.writing")  # renamed at the end: a killed run leaves no copy
    shutil.rmtree(temporary, ignore_errors=True)
    (temporary / "img1").mkdir(parents=True)
    (temporary / "gt").mkdir()
    extension = ".jpg" if camera.jpeg_quality is not None else ".png"
    params = [cv2.IMWRITE_JPEG_QUALITY, camera.jpeg_quality] if camera.jpeg_quality is not None else []
    kept = 0
    for frame in tqdm(source, total=info.num_frames, unit="frame", desc=f"{folder.parent.name}/{folder.name}"):
        if frame.index % camera.keep_every:
            continue
        kept += 1  # MOT image names are 1-based
        if not cv2.imwrite(str(temporary / "img1" / f"{kept:06d}{extension}"), frame.image, params):
            raise OSError(f"cannot write {temporary / 'img1'}")
    (temporary / "gt" / "gt.txt").write_text(renumbered_gt(gt, camera.keep_every), encoding="utf-8")
    (temporary / "seqinfo.ini").write_text(
        f"[Sequence]\nname={folder.name}\nimDir=img1\nframeRate={info.fps / camera.keep_every!r}\n"
        f"seqLength={kept}\nimWidth={info.width}\nimHeight={info.height}\nimExt={extension}\n",
        encoding="utf-8",
    )
    shutil.rmtree(folder, ignore_errors=True)
    folder.parent.mkdir(parents=True, exist_ok=True)
    temporary.rename(folder)


def renumbered_gt(gt: Path, keep_every: int) -> str:
    """The gt rows of the kept frames (0-based index divisible by `keep_every`), renumbered to the copy's frames."""
    rows = []
    for line in gt.read_text(encoding="utf-8").splitlines():
        if not line.strip():
            continue
        frame, rest = line.split(",", 1)
        index = int(float(frame)) - 1  # MOT frames are 1-based
        if index % keep_every == 0:
            rows.append(f"{index // keep_every + 1},{rest}")
    return "\n".join(rows) + "\n"
