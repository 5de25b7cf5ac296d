"""The PETS session exported as a LeRobot dataset with a video camera: its size on disk, the export's peak memory,
and its frames read back through LeRobot's own loader and through carpe's source.

    python benchmarks/lerobot_export.py [SESSION] [--out DIR] [--vcodec libsvtav1|h264|hevc] [--check-frames 8]

SESSION defaults to out/follow/pets09-s2l1.mcap (benchmarks/follow_suite.py records it; or
`carpe run ../shared/data/pets09-s2l1/vtest.avi --target box:633,242,42,81@0 --record SESSION`). Steps:
  1. `carpe export lerobot SESSION --out DIR` (the real command, default video feature) in a child process: its
     wall time, its peak RSS (wait4's rusage of that child, ru_maxrss, which counts the interpreter's exit too) and
     the peak disk taken by the output while it is written (polled every 20 ms). The export writes the format itself
     (recorder/lerobot_writer.py) and imports no lerobot or torch; for scale, the peak RSS of a child that only
     imports lerobot.datasets.lerobot_dataset (torch, torchvision, datasets), which an export through lerobot's API
     would pay before it read a frame.
  2. The dataset's size on disk against the session file's.
  3. LeRobotDataset(repo_id, root=DIR) with its default video backend (torchcodec): the frames of --check-frames
     rows spread over the episode, compared with carpe's source's frames of the same rows (PyAV), pixel for pixel.
  4. carpe's source (`carpe run DIR` reads through it) decodes every frame: count, stamps (the session's), speed,
     and how far this process's RSS rises while it does; and how close the frames are to the recorded images (PSNR).
PASS/FAIL lines for: dataset no larger than the session, export peak RSS under 1 GB, LeRobotDataset frames equal to
carpe's, every frame decoded with the session's stamps. MB and GB are 10^6 and 10^9 bytes. Exit status 1 on a FAIL.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_SESSION = ROOT / "out" / "follow" / "pets09-s2l1.mcap"
MEMORY_BAR = 1e9  # bytes: the export's peak RSS must stay under it
POLL_S = 0.02


def folder_bytes(folder: Path) -> int:
    """Bytes of the files under `folder` (their sizes, as `du -b` counts them)."""
    total = 0
    for path in folder.rglob("*"):
        try:
            if path.is_file() and not path.is_symlink():
                total += path.stat().st_size
        except OSError:  # a temporary file renamed or removed while we look
            pass
    return total


def run_measured(command: list[str], watch: Path | None = None) -> tuple[int, float, int, int]:
    """Run `command` as a child: (exit status, wall seconds, its peak RSS in bytes, peak bytes under `watch`)."""
    started = time.perf_counter()
    child = subprocess.Popen(command, stdout=subprocess.DEVNULL)
    peak_disk = 0
    done = threading.Event()

    def poll_disk() -> None:
        nonlocal peak_disk
        while not done.is_set():
            if watch is not None:
                peak_disk = max(peak_disk, folder_bytes(watch))
            done.wait(POLL_S)

    poller = threading.Thread(target=poll_disk, daemon=True)
    poller.start()
    _, status, usage = os.wait4(child.pid, 0)  # this child's own rusage, not the maximum over all children
    child.returncode = os.waitstatus_to_exitcode(status)
    done.set()
    poller.join()
    return child.returncode, time.perf_counter() - started, usage.ru_maxrss * 1024, peak_disk  # ru_maxrss: KiB


def rss_bytes() -> int:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS in /proc/self/status (Linux only)")


def verdict(ok: bool, text: str, failures: list[str]) -> None:
    print(f"{'PASS' if ok else 'FAIL'}  {text}")
    if not ok:
        failures.append(text)


def to_bgr(tensor) -> np.ndarray:
    """LeRobotDataset's C x H x W float RGB in [0, 1] (from uint8 / 255) back to H x W x 3 uint8 BGR, exactly."""
    rgb = np.rint(tensor.numpy().transpose(1, 2, 0) * 255.0).astype(np.uint8)
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("session", nargs="?", type=Path, default=DEFAULT_SESSION)
    parser.add_argument("--out", type=Path, default=None, help="dataset folder to write and keep (default: temporary)")
    parser.add_argument("--vcodec", default="libsvtav1", help="the export's encoder (default libsvtav1)")
    parser.add_argument("--check-frames", type=int, default=8, help="rows read through LeRobotDataset (default 8)")
    args = parser.parse_args()
    if not args.session.is_file():
        print(f"{args.session} not found: record it with benchmarks/follow_suite.py or `carpe run VIDEO --record`")
        return 2
    from recorder.session import Session
    from recorder.video import ImageReader

    session = Session(args.session)
    image_topic = session.image_topic()
    session_bytes = args.session.stat().st_size
    frames_recorded = session.count(image_topic) if image_topic else 0
    print(f"session  {args.session.name}: {session_bytes / 1e6:.1f} MB, {frames_recorded} frames")

    scratch = Path(tempfile.mkdtemp(prefix="lerobot-export-"))
    out = args.out or scratch / "dataset"
    failures: list[str] = []
    try:
        # 1. the export, in a child process; the disk watched is the output's parent folder (the export writes a
        # hidden partial folder beside `out`), so only a fresh folder of the output's own is watched.
        watch = out.parent if args.out is None else None
        export = [sys.executable, "-m", "carpe", "export", "lerobot", str(args.session), "--out", str(out)]
        status, wall, peak_rss, peak_disk = run_measured([*export, "--vcodec", args.vcodec, "--quiet"], watch)
        if status != 0:
            print(f"FAIL  carpe export lerobot exited {status}")
            return 1
        _, _, import_rss, _ = run_measured([sys.executable, "-c", "import lerobot.datasets.lerobot_dataset"])
        disk = f", peak disk while writing {peak_disk / 1e6:.1f} MB" if watch is not None else ""
        print(
            f"export   {wall:.1f} s ({frames_recorded / wall:.1f} frames/s), peak RSS {peak_rss / 1e9:.2f} GB{disk}; "
            f"for scale, a process that only imports lerobot.datasets peaks at {import_rss / 1e9:.2f} GB"
        )

        # 2. size on disk
        dataset_bytes = folder_bytes(out)
        verdict(
            dataset_bytes <= session_bytes,
            f"dataset {dataset_bytes / 1e6:.1f} MB on disk <= session {session_bytes / 1e6:.1f} MB "
            f"({dataset_bytes / session_bytes:.2f} x)",
            failures,
        )
        verdict(peak_rss < MEMORY_BAR, f"export peak RSS {peak_rss / 1e9:.2f} GB < {MEMORY_BAR / 1e9:.0f} GB", failures)

        # 3. through LeRobotDataset (its default backend: torchcodec), against carpe's source
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from recorder.lerobot import CAMERA_KEY, LeRobotSource

        repo_id = f"carpe/{args.session.stem}"
        dataset = LeRobotDataset(repo_id, root=out)
        video_keys = dataset.meta.video_keys
        print(
            f"lerobot  LeRobotDataset: {len(dataset)} frames, {dataset.fps} fps, video keys {video_keys}, "
            f"codec {dataset.meta.features[CAMERA_KEY]['info']['video.codec']}, backend {dataset.video_backend}"
        )
        source = LeRobotSource(out)
        rows = sorted({round(i * (len(dataset) - 1) / max(1, args.check_frames - 1)) for i in range(args.check_frames)})
        ours = {}
        for index, frame in enumerate(source):
            if index in rows:
                ours[index] = frame.image
            if index >= rows[-1]:
                break
        differences = [int(np.abs(to_bgr(dataset[i][CAMERA_KEY]).astype(int) - ours[i]).max()) for i in rows]
        verdict(
            video_keys == [CAMERA_KEY] and max(differences) == 0,
            f"LeRobotDataset[i] == carpe's source frame i, pixel for pixel, rows {rows} (max |difference| "
            f"{max(differences)})",
            failures,
        )

        # 4. every frame through carpe's source, against the session's stamps and recorded images
        recorded = session.frames([image_topic])
        images = ImageReader(session, image_topic)  # every frame in order: video decodes sequentially
        before, peak, count, stamps_equal, psnr = rss_bytes(), 0, 0, True, []
        started = time.perf_counter()
        for frame, (index, stamp, bundle) in zip(LeRobotSource(out), recorded, strict=False):
            stamps_equal &= frame.stamp_ns == stamp
            image = images.image(index, stamp, bundle[image_topic])
            if count % 10 == 0:
                psnr.append(cv2.PSNR(image, frame.image))
                peak = max(peak, rss_bytes())
            count += 1
        decode_s = time.perf_counter() - started
        print(
            f"source   carpe's LeRobotSource (PyAV): {count} frames in {decode_s:.1f} s ({count / decode_s:.0f} "
            f"frames/s, PSNR against the recorded images, every 10th frame: min {min(psnr):.1f} dB, mean "
            f"{np.mean(psnr):.1f} dB); this process's RSS rose by {(peak - before) / 1e6:.0f} MB while decoding"
        )
        verdict(
            count == frames_recorded == len(dataset) and stamps_equal,
            f"carpe's source decoded {count} of {frames_recorded} frames, stamps equal to the session's",
            failures,
        )
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    print("ALL PASS" if not failures else f"{len(failures)} FAIL")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
