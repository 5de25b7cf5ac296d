"""What `carpe run --live` costs the camera loop: frames/s on PETS09 with the live view and a client, over without.

    python benchmarks/live_overhead.py [--frames 100] [--runs 12] [--jpeg-quality 80] [--image-hz 10] [--record]

One process runs the pipeline (`run_pipeline`, default config) over the first --frames frames of PETS09-S2L1:
once as a warm-up (live, reading client; not counted), then --runs rounds of three runs, in an order that rotates
from round to round so that every side sees the same machine noise:
  without  no live view;
  reading  the live view of `carpe run --live` (`recorder.live.LiveViewFactory`, a free port) with one client
           subscribed to every channel and reading all it is sent;
  stalled  the same with one client that subscribes to every channel, then never reads again (a dead link).
Each client is a separate process (this script with --client), connected and subscribed before the run starts,
speaking Foxglove's WebSocket protocol (`websockets`). fps is the camera loop's, from the time between one frame's
end and the next's (the models loading and the closing are not in it): 1 / the median of those intervals, so that a
burst of another process's work on a shared machine moves it less than it moves frames / elapsed time (also shown,
"mean fps"). Beside it, the CPU time this process spent per frame over the same span (every thread: the loop, the
detector's, the publisher, foxglove-sdk's).
--record: every side also records (`carpe run --record X --live P`: the recorder and the live view composed by
`recorder.tee.tee_factory`), so that the ratios are the live view's cost on a recorded run.

Prints each run's fps and what its client received, the median fps of each side and the ratios
median(reading) / median(without) and median(stalled) / median(without). Target: both >= 0.95 (PASS, else FAIL).
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
PETS = DATA / "pets09-s2l1" / "vtest.avi"
TARGET = "box:633,242,42,81@0"
TARGET_RATIO = 0.95
SIDES = ("without", "reading", "stalled")


# -- the client (run as a separate process) --------------------------------------------------------------


def client(port: int, mode: str) -> None:
    """Subscribe to every advertised channel, say so on stdout, then read until closed ("read") or never ("stall");
    "read" prints the messages and bytes it received when the server closes the connection."""
    import websockets

    async def run() -> None:
        sock = socket.create_connection(("127.0.0.1", port))
        if mode == "stall":
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 * 1024)  # a slow link
        ws = await websockets.connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=["foxglove.sdk.v1"],
            sock=sock,
            max_size=None,
            max_queue=4 if mode == "stall" else 64,
            ping_interval=None,
        )
        await ws.recv()  # serverInfo
        channels = json.loads(await ws.recv())["channels"]
        subscriptions = [{"id": c["id"], "channelId": c["id"]} for c in channels]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
        print("subscribed", flush=True)
        if mode == "stall":
            await asyncio.Event().wait()  # until the benchmark ends this process
        messages = size = 0
        try:
            async for message in ws:
                messages += 1
                size += len(message)
        except websockets.ConnectionClosed:
            pass
        print(json.dumps({"messages": messages, "bytes": size}), flush=True)

    asyncio.run(run())


# -- the benchmark ---------------------------------------------------------------------------------------------


def _one_run(side: str, frames: int, options: dict, record_to: Path | None) -> dict:
    from carpe.runner import run_pipeline
    from recorder.live import LiveAddress, LiveViewFactory
    from recorder.tee import tee_factory
    from recorder.writer import recorder_factory

    recorder = recorder_factory(record_to, TARGET) if record_to is not None else None
    factory, watcher = recorder, None
    if side != "without":
        live = LiveViewFactory.serving(LiveAddress("127.0.0.1", 0), **options)
        factory = live if recorder is None else tee_factory(live, recorder)
        port = live.server.port
        mode = "read" if side == "reading" else "stall"
        watcher = subprocess.Popen(
            [sys.executable, __file__, "--client", str(port), mode], stdout=subprocess.PIPE, text=True
        )
        assert watcher.stdout is not None
        line = watcher.stdout.readline().strip()
        if line != "subscribed":
            raise SystemExit(f"the {mode} client did not subscribe: {line!r}")
    ends: list[tuple[float, float]] = []  # (wall, this process's CPU) at each frame's end
    summary = run_pipeline(
        str(PETS),
        target_text=TARGET,
        max_frames=frames,
        progress=False,
        recorder_factory=factory,
        on_frame=lambda _: ends.append((time.perf_counter(), time.process_time())),
    )
    (wall_0, cpu_0), (wall_1, cpu_1) = ends[0], ends[-1]
    row = {
        "frames": summary.frames,
        "fps": 1.0 / statistics.median(b[0] - a[0] for a, b in itertools.pairwise(ends)),
        "mean_fps": (len(ends) - 1) / (wall_1 - wall_0),
        "cpu_ms": 1e3 * (cpu_1 - cpu_0) / (len(ends) - 1),
        "received": "-",
    }
    if summary.recording is not None:
        row["report"] = summary.recording
    if record_to is not None:
        record_to.unlink()
    if watcher is not None:
        if side == "reading":
            out, _ = watcher.communicate(timeout=30)
            received = json.loads(out.strip().splitlines()[-1])
            row["received"] = f"{received['messages']} msgs, {received['bytes'] / 1e6:.1f} MB"
        else:
            watcher.terminate()
            watcher.wait(timeout=10)
            row["received"] = "never read"
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=100, help="frames per run (default 100)")
    parser.add_argument("--runs", type=int, default=12, help="rounds of without / reading / stalled (default 12)")
    parser.add_argument("--jpeg-quality", type=int, default=None, help="the live stream's (default: recorder.live's)")
    parser.add_argument(
        "--image-hz", type=float, default=None, help="live images a second at most, 0: all (default: recorder.live's)"
    )
    parser.add_argument("--record", action="store_true", help="every side also records the run (to a temporary file)")
    parser.add_argument("--client", nargs=2, metavar=("PORT", "MODE"), help=argparse.SUPPRESS)  # the client process
    args = parser.parse_args()
    if args.client:
        client(int(args.client[0]), args.client[1])
        return 0
    if not PETS.exists():
        print(f"PETS09-S2L1: no data at {PETS} (set CARPE_DATA)", file=sys.stderr)
        return 2
    if args.frames < 2 or args.runs < 1:
        parser.error("--frames must be >= 2 and --runs >= 1")
    from recorder.live import LIVE_IMAGE_HZ, LIVE_JPEG_QUALITY

    quality = LIVE_JPEG_QUALITY if args.jpeg_quality is None else args.jpeg_quality
    image_hz = LIVE_IMAGE_HZ if args.image_hz is None else args.image_hz
    options = {"jpeg_quality": quality, "image_hz": image_hz}

    plan = [("warm-up", "reading")]
    for round_ in range(args.runs):
        for k in range(len(SIDES)):
            plan.append((str(len(plan)), SIDES[(round_ + k) % len(SIDES)]))
    rows = []
    with tempfile.TemporaryDirectory(prefix="carpe-live-overhead-") as tmp:
        for label, side in plan:
            record_to = Path(tmp) / f"run-{label}.mcap" if args.record else None
            row = _one_run(side, args.frames, options, record_to)
            rows.append((label, side, row))
            print(
                f"  run {label:>7} {side:8} {row['fps']:6.2f} frames/s (mean {row['mean_fps']:5.2f}) "
                f"{row['cpu_ms']:6.1f} CPU ms/frame  "
                f"client: {row['received']}",
                flush=True,
            )

    fps = {side: [row["fps"] for label, s, row in rows if s == side and label != "warm-up"] for side in SIDES}
    medians = {side: statistics.median(values) for side, values in fps.items()}
    print(
        f"PETS09-S2L1, {args.frames} frames per run, {args.runs} rotating rounds after a warm-up; "
        f"live JPEG quality {quality}, at most {image_hz:g} images/s (0: every frame)"
        + ("; every side recording" if args.record else "")
    )
    for label, side, row in rows:
        if "report" in row:
            print(f"  run {label:>7} {side:8} " + row["report"].describe().replace("\n  ", "\n" + " " * 19))
    cpu = {
        side: statistics.median(r["cpu_ms"] for label, s, r in rows if s == side and label != "warm-up")
        for side in SIDES
    }
    print("  median frames/s: " + ", ".join(f"{side} {medians[side]:.2f}" for side in SIDES))
    print("  median CPU ms/frame: " + ", ".join(f"{side} {cpu[side]:.1f}" for side in SIDES))
    for side in ("reading", "stalled"):
        print(f"  CPU per frame {side} / without = {cpu[side] / cpu['without']:.3f}")
    for side in ("reading", "stalled"):
        rounds = [w / wo for w, wo in zip(fps[side], fps["without"], strict=True)]  # the same round's runs
        print(f"  per-round ratios {side}/without: {', '.join(f'{r:.3f}' for r in rounds)}")
    for side in ("reading", "stalled"):
        ratio = medians[side] / medians["without"]
        verdict = "PASS" if ratio >= TARGET_RATIO else "FAIL"
        print(f"  ratio median({side}) / median(without) = {ratio:.3f} (target >= {TARGET_RATIO}): {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
