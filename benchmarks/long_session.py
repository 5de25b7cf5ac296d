"""What an hour-long session costs its readers: `carpe info`, and a one-minute range in its middle.

    python benchmarks/record_memory.py --minutes 60 --pipeline --keep hour.mcap   # records the hour (flat memory?)
    python benchmarks/long_session.py hour.mcap [--runs 3]

Prints the file's size and what an hour of it is, bytes by channel (the messages' own bytes, before chunk
compression, from the file's chunks; and the file on disk), then, each --runs times with the median:
  info:   `carpe info SESSION` as a process (Python and the CLI's start included), and `session_info` in process;
  range:  a replay of one minute of source time in the session's middle (`carpe replay --start M --end M+1min`,
          the Python API): the time to its first replayed frame (opening, finding and restoring the nearest state
          snapshot, reading from there) and to its end, and that it verifies against the recorded decisions.
Targets (the sessions issue): info under 1 s, the range started in under 1 s.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

from recorder.info import session_info
from recorder.session import Session, _chunk_messages, _chunk_records
from replay.engine import Replay


def bytes_by_channel(session: Session) -> Counter:
    """The messages' bytes by topic, read chunk by chunk (decompressed)."""
    topics = {channel.id: channel.topic for channel in session._channels}
    sizes: Counter = Counter()
    wanted = {channel_id: None for channel_id in topics}
    with open(session.path, "rb") as stream:
        for chunk in session._chunk_indexes:
            stream.seek(chunk.chunk_start_offset)
            records = _chunk_records(stream.read(chunk.chunk_length), session.path)
            for channel_id, _, _, data in _chunk_messages(records, wanted):
                sizes[topics[channel_id]] += len(data)
    return sizes


def timed(work) -> tuple[float, object]:
    start = time.perf_counter()
    result = work()
    return time.perf_counter() - start, result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("session", type=Path)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    session = Session(args.session)
    fps = session.fps
    frames = session.index.frames if session.index is not None else session.count("/carpe/decision")
    hours = frames / fps / 3600
    size = args.session.stat().st_size
    print(f"{args.session.name}: {frames} frames at {fps:g} fps = {hours * 60:.1f} min; {size / 1e9:.3f} GB on disk")
    print(f"  {size / 1e9 / hours:.3f} GB per hour on disk (every channel, chunk compression included)")
    sizes = bytes_by_channel(session)
    for topic, count in sizes.most_common():
        print(f"  {topic:32s} {count / 1e9 / hours:7.3f} GB/h of messages ({count / frames / 1e3:6.2f} KB/frame)")

    info_cli, info_api, first, whole = [], [], [], []
    middle = frames // 2
    minute = int(round(60 * fps))
    carpe = Path(sys.executable).with_name("carpe")
    for _ in range(args.runs):
        seconds, done = timed(lambda: subprocess.run([str(carpe), "info", str(args.session)], capture_output=True))
        if done.returncode != 0:
            print(done.stdout.decode() + done.stderr.decode(), file=sys.stderr)
            return 1
        info_cli.append(seconds)
        info_api.append(timed(lambda: session_info(Session(args.session)))[0])
        first.append(timed(lambda: Replay(args.session, start=middle, end=middle + 1).run(verify=True))[0])
        seconds, summary = timed(lambda: Replay(args.session, start=middle, end=middle + minute).run(verify=True))
        whole.append(seconds)
        if not summary.verified or summary.frames != minute:
            print(f"range replay: {summary.frames} frames, verified {summary.verified}", file=sys.stderr)
            return 1
    print(
        f"  carpe info (process): median {statistics.median(info_cli):.2f} s  (runs {', '.join(f'{s:.2f}' for s in info_cli)})"
    )
    print(f"  session_info (in process): median {statistics.median(info_api):.3f} s")
    print(
        f"  range {middle}..{middle + minute - 1} (one minute): first frame after median {statistics.median(first):.2f} s, "
        f"the minute in {statistics.median(whole):.2f} s, verified"
    )
    print(f"  {'PASS' if statistics.median(info_cli) < 1 else 'FAIL'}  carpe info under 1 s")
    print(f"  {'PASS' if statistics.median(first) < 1 else 'FAIL'}  a mid-session range started in under 1 s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
