"""How much of the scene the re-identifier asks to be embedded: the share of track-frames `CarpeId.needs` marks.

    python benchmarks/embed_share.py [--session out/follow/pets09-s2l1.mcap] [--target SPEC ...] [--variant K=V ...]

Each target is replayed from the decision stage of a follow-suite recording (every track embedded, so that any
variant can be replayed; `benchmarks/follow_suite.py` makes it), once with the current defaults and once with the
--variant overrides, and the script prints, per target and side, the track-frames the decisions asked to be
embedded out of all track-frames: what a live run of that variant embeds (README, "Speed"). Defaults: the PETS
re-entry pairs 1+19, 3+11, 5+9 and 4+12 at the suite's picks, against the rules before vouching.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import follow_suite  # noqa: E402  (a sibling script: its recordings and CURRENT_REID)

from carpe.reid import carpe_id  # noqa: E402
from replay.engine import Replay  # noqa: E402

TARGETS = {
    "pets 1+19": "box:633,242,42.338,81.074@0",
    "pets 3+11": "box:715,283,37.167,111.69@16",
    "pets 5+9": "box:499,158,31.03,75.17@0",
    "pets 4+12": "box:724,269,25.136,99.601@21",
}


def embedded_share(session: str, target: str, overrides: list[str]) -> tuple[int, int]:
    """(track-frames marked for embedding, all track-frames) of one decision-stage replay."""
    counts = [0, 0]
    original = carpe_id.CarpeId.needs

    def counting(self, state, ids, frame_index, face_target=None):
        mask = original(self, state, ids, frame_index, face_target)
        counts[0] += int(mask.sum())
        counts[1] += len(ids)
        return mask

    carpe_id.CarpeId.needs = counting
    try:
        Replay(session, [*follow_suite.CURRENT_REID, *overrides], target=target).run()
    finally:
        carpe_id.CarpeId.needs = original
    return counts[0], counts[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--session", default=str(follow_suite.OUT / "pets09-s2l1.mcap"))
    parser.add_argument("--target", action="append", help="a --target spec (repeatable; default: four PETS pairs)")
    parser.add_argument(
        "--variant", action="append", help="section.key=value for the other side (default: vouching off)"
    )
    args = parser.parse_args()
    if not Path(args.session).exists():
        print(f"no session {args.session}: run python benchmarks/follow_suite.py first", file=sys.stderr)
        return 2
    targets = {spec: spec for spec in args.target} if args.target else TARGETS
    variant = args.variant or ["reid.vouch_others=0", "reid.gate_memory=false"]
    print(f"share of track-frames embedded: defaults | {' '.join(variant)}")
    for name, spec in targets.items():
        marked, total = embedded_share(args.session, spec, [])
        other, _ = embedded_share(args.session, spec, variant)
        print(f"  {name:12s} {100 * marked / total:5.1f} % | {100 * other / total:5.1f} %   ({total} track-frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
