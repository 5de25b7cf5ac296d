"""Follow suite: how well the single-target follower follows every person of the labelled sequences.

Each sequence (PETS09-S2L1, TUD-Stadtmitte) is recorded once with the live pipeline (`carpe run --record`
to out/follow/, reused while its detector, tracker and extractor settings are the defaults). Every person
of its ground truth seen for at least 2 s is a target, picked at the first frame where nobody else's box
overlaps theirs. For every (target, decision variant) the decision stage is replayed from the recorded
embeddings (`replay.engine.Replay(..., target=spec)`) and scored against that person's gt boxes
(`replay.metrics.evaluate`), from the pick on.

A user clicks on a person the tracker shows; the first clean gt frame may come before the tracker has the
person, and a box pick (carpe.targets.TargetResolver) then refuses. So a refused pick is moved, as a user would
click again: to the first unambiguous gt frame (the same rule: nobody else's box overlaps by IoU > PICK_MAX_IOU)
after the frame the refusal names ("lost at frame N"), or after F + PICK_STEP frames when it names none, and
replayed again, at most PICK_MOVES times; after that the target is an error. It depends only on the gt and on
the recorded tracks, so it is deterministic and the same in every row. The tables show the pick actually used
(with the refused one), and a moved target is scored from its moved pick on. CARPE-ID's documented additions were tuned on a few targets
(TUNED_ON, "tuned"); the others are reported apart ("others"). The learned head's few parameters were set
looking at the whole suite, so for the head no target here is out of sample: videos we do not have are.

    python benchmarks/follow_suite.py [--workers 2]
    python benchmarks/follow_suite.py --only default --only "MOT only" --targets 'pets 1\\+19|tud 2'
    python benchmarks/follow_suite.py --variant "k 2.5:reid.threshold_k=2.5" --per-target all --json out/follow/results.json
    python benchmarks/follow_suite.py --markdown     # the summary as a Markdown table, for the README
    python benchmarks/follow_suite.py --perception extractor.backend=torch   # recorded with other perception

Robustness matrix (`--matrix`): the default row alone over the perceptions a robot could give it (MATRIX: other
extractors, sessions recorded on another machine, a worse camera, a later pick), each recorded once and cached
like the suite's recordings (a camera's copy of each sequence under out/follow/cameras/, benchmarks/camera_copies.py);
the targets as rows, the cells as columns, each target's worst cell, and the issue's bars as checks. The cell
"pick +1 s" picks each target at its first unambiguous frame at least 1 s after its clean pick (moved as above
when refused).

    python benchmarks/follow_suite.py --matrix [--json out/follow/matrix.json]
    python benchmarks/follow_suite.py --matrix --cell default --cell "jpeg q30" --targets 'pets'
    python benchmarks/follow_suite.py --matrix --adapt   # also the other extractors with online fine-tuning (slow)

Leave-one-out over the matrix (`--matrix --rows`): every row of VARIANTS (or those of --only / --variant, and
always the default row) over every cell (no --adapt); per row and cell the all mean and max wrong-person, and
per row whether its replayed decisions (a hash of each target's decision records and pick) differ from the
default row's in any cell: a knob whose row changes nothing anywhere decides nothing here.

    python benchmarks/follow_suite.py --matrix --rows [--json out/follow/rows.json]   # ~20 min on 2 workers
"""

from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing
import os
import re
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache, partial
from pathlib import Path

from camera_copies import Camera, ensure_copy
from tqdm import tqdm

from adapt.config import AdaptError
from carpe.boxes import iou
from carpe.config import PAPER_REID, ConfigError, PipelineConfig, apply_overrides, section_overrides
from carpe.sources import open_source
from carpe.targets import TargetError, parse_target
from recorder import codec
from recorder.format import TOPIC_EMBEDDINGS, TOPIC_TRACKS
from recorder.session import Session, SessionError
from replay.engine import Replay, ReplayError
from replay.groundtruth import Box, load_mot_gt, load_mot_others
from replay.metrics import EvalResult, evaluate
from replay.sweep import thread_env

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("CARPE_DATA", ROOT.parent / "shared" / "data"))
OUT = ROOT / "out" / "follow"

# The decision stage of every row starts from this code's defaults, not from the config the session was
# recorded with (a session recorded by an older version would otherwise replay that version's defaults).
CURRENT_REID = tuple(section_overrides(PipelineConfig(), "reid"))

# Rows: name -> `section.key=value` overrides of the current defaults. Add a row per new part.
VARIANTS: dict[str, list[str]] = {
    "MOT only": ["reid.enabled=false", "reid.drop_gate=0"],  # follow the first ID, never re-identify
    "paper (Algorithm 1 as written)": [f"reid.{key}={value}" for key, value in PAPER_REID.items()],
    "default": [],
    "CARPE-ID + additions, no learned head (the previous default)": ["reid.head=false"],
    "  without head drop (hand-over caught by the head)": ["reid.head_drop_frames=0"],
    "  without head switch (kept ID in doubt, target sure elsewhere)": ["reid.head_switch=false"],
    "  without agreeing cues (head first + nearest: smaller margin)": ["reid.head_agree_margin=0.3"],
    "  without head hold (a wavering candidate keeps its count)": ["reid.head_hold=false"],
    "  without head veto (candidates it scores low refused)": ["reid.head_accept=-1000"],
    "  without sure confirmation (both models agree: at once)": ["reid.sure_confirm_frames=3"],
    "  without head alone (re-ID before warm-up / above lambda_d)": ["reid.head_alone=false"],
    "  without head un-blocking (of a blacklisted ID)": ["reid.head_unblocks=false"],
    "  without probation (a re-identified ID trusted and learnt at once)": ["reid.probation_frames=0"],
    "  without the statistics on probation (only the head's rival rejects)": ["reid.probation_rival_ratio=0"],
    "  without un-blocked waiting (a distractor the head un-blocks taken at once)": ["reid.unblocked_waits=false"],
    "  without cold re-identification (none before the warm-up while the head is silent)": ["reid.cold_reid=false"],
    "  without vouching (the drop gate strikes a kept ID however clearly it is everybody's best)": [
        "reid.vouch_others=0",
        "reid.gate_memory=false",
    ],
    "  without the drop gate's memory (the head alone takes back an ID the gate let go)": ["reid.gate_memory=false"],
    "  without the drop gate's memory of probation (the clear winner takes back an ID the gate let go on it)": [
        "reid.probation_gate_memory=false"
    ],
    "  without the update gate's warm-up (the gate refuses the model's first updates)": ["reid.update_gate_warm=false"],
    "  without holding a re-blocked candidate (blocked again, it starts from nothing)": ["reid.hold_blocked=false"],
    "  without the head's first frames on probation (one poor frame rejects all through it)": [
        "reid.probation_head_frames=0"
    ],
    "  without early re-identification (nobody before the warm-up but by a sure head)": ["reid.early_reid_updates=0"],
    "  without the unreported first frame after a long absence (followed from the adoption)": [
        "reid.long_away_frames=0"
    ],
    "  without the leader (a track first on both models for 10 frames, blacklisted or above lambda_d)": [
        "reid.leader_frames=0"
    ],
    "  without rejected IDs staying blocked (the head may un-block an ID rejected on probation)": [
        "reid.rejected_stay_blocked=false"
    ],
    "  without embedding the blacklisted while the target is missing (every 5th frame)": [
        "reid.embed_blacklisted=false"
    ],
    "  without known others (a track the head scored low for 30 frames untouched may be re-identified)": [
        "reid.known_other_frames=0"
    ],
    "  without the head's band on probation (any higher score of another track rejects the ID)": [
        "reid.probation_head_band=0"
    ],
    "without confirm_frames=3": ["reid.confirm_frames=1"],
    "without update_gate": ["reid.update_gate=0"],
    "without drop_gate": ["reid.drop_gate=0"],
    "without blacklist_gate": ["reid.blacklist_gate=0"],
    "without blacklist_min_cos": ["reid.blacklist_min_cos=-1"],
    "without clear_winner_gate": ["reid.clear_winner_gate=0"],
    "without compact embeddings (float32 vectors)": ["reid.compact_embeddings=false"],
}
DEFAULT_ROW = "default"

# The targets CARPE-ID's additions (confirm_frames, the gates, clear winner) were tuned on, in earlier
# releases; every other target is reported apart. The head's parameters were set on the whole suite.
TUNED_ON = frozenset({"pets 1+19", "pets 3+11", "pets 5+9", "tud 2", "tud 3", "tud 6", "tud 7", "tud 8"})

# PETS gt gives a person who leaves and comes back a new id (see the data README): these are one person each.
PETS_PAIRS: tuple[tuple[int, ...], ...] = ((1, 19), (3, 11), (5, 9), (4, 12), (6, 10), (2, 13))
PETS_CLUSTERS: tuple[tuple[int, ...], ...] = ((15, 14, 18, 8),)

MIN_VISIBLE_S = 2.0  # shorter appearances leave nothing to follow
PICK_MAX_IOU = 0.3  # a pick is unambiguous when no other person's box overlaps it more than this
PICK_MOVES = 4  # a refused pick is moved to a later unambiguous frame at most this many times
PICK_STEP = 5  # frames: a refusal that names no frame moves the pick past F + this
REFUSED_AT = re.compile(r"lost at frame (\d+)")  # the frame a refused box pick names (TargetResolver)
PERCEPTION = ("detector", "tracker", "extractor")  # the sections a recording's stage outputs depend on
# Recordings embed every track every frame, so that every target and variant can be replayed from them; each
# replay then uses only the embeddings its own decisions need (reid.embed_others_every), exactly what a live
# run of it embeds: the int8 extractor's embedding of a crop does not depend on the other crops of its batch.
RECORD_ALL = "reid.embed_others_every=0"


@dataclass(frozen=True)
class Clip:
    """A labelled sequence. Every gt id is a person of its own, except those grouped in `pairs` (people who
    leave and come back: reported first, in this order) and `clusters` (other ids of one person)."""

    key: str  # first word of its targets' names
    name: str
    video: Path
    gt: Path
    pairs: tuple[tuple[int, ...], ...] = ()
    clusters: tuple[tuple[int, ...], ...] = ()
    camera: str = ""  # the Camera.folder its frames went through ("": as labelled)

    @property
    def stem(self) -> str:
        """The sequence's name in file names: the folder of its gt (<stem>/gt/gt.txt), a camera copy's too."""
        return self.gt.parent.parent.name

    def session(self, perception: Sequence[str] = ()) -> Path:
        """Where its recording is kept: out/follow/, or a folder named after non-default perception settings
        and the camera."""
        settings = [*perception, *([f"camera={self.camera}"] if self.camera else [])]
        if not settings:
            return OUT / f"{self.stem}.mcap"
        folder = re.sub(r"[^A-Za-z0-9._=-]+", "_", ",".join(settings))
        return OUT / folder / f"{self.stem}.mcap"


CLIPS = (
    Clip(
        "pets",
        "PETS09-S2L1",
        DATA / "pets09-s2l1" / "vtest.avi",
        DATA / "pets09-s2l1" / "gt" / "gt.txt",
        PETS_PAIRS,
        PETS_CLUSTERS,
    ),
    Clip(
        "tud",
        "TUD-Stadtmitte",
        DATA / "tud-stadtmitte" / "TUD-Stadtmitte.mp4",
        DATA / "tud-stadtmitte" / "gt" / "gt.txt",
    ),
)


@dataclass(frozen=True)
class Target:
    name: str
    clip: Clip
    ids: tuple[int, ...]
    spec: str  # box:X,Y,W,H@F, the gt box at the pick frame
    visible_s: float
    fps: float
    num_frames: int

    @property
    def tuned(self) -> bool:
        return self.name in TUNED_ON

    @property
    def reentry(self) -> bool:
        return self.ids in self.clip.pairs


@dataclass(frozen=True)
class Job:
    """One (target, variant) replay; everything a worker needs, picklable."""

    target: str
    variant: str
    session: str
    spec: str
    overrides: tuple[str, ...]
    gt: str
    ids: tuple[int, ...]
    fps: float
    num_frames: int
    adapt: bool = False  # re-embedded with online fine-tuning (adapt.online.SyncAdapter)
    cell: str = ""  # --matrix --rows: the cell it is replayed in (variant is then the row)


@dataclass(frozen=True)
class Outcome:
    target: str
    variant: str
    result: EvalResult | None
    error: str | None = None  # why there is no result (an unresolvable pick, a bad variant)
    swaps: int = 0  # weight swaps applied (online fine-tuning)
    spec: str = ""  # the pick replayed (the job's, or where a refusal moved it)
    refusals: tuple[str, ...] = ()  # the refused picks' errors, in order
    cell: str = ""
    digest: str = ""  # sha256 of the pick and every decision record (or of the error): equal decisions, equal digest
    follow_digest: str = ""  # the same of each frame's (frame, followed track, box) alone: whom it follows

    @property
    def moved(self) -> bool:
        return bool(self.refusals) and self.result is not None


# --- targets ---------------------------------------------------------------------------------------------


def gt_ids(path: Path) -> list[int]:
    """Every id of a MOT gt file, ascending."""
    with path.open(encoding="utf-8") as handle:
        return sorted({int(float(line.split(",")[1])) for line in handle if line.strip()})


def person_groups(clip: Clip) -> list[tuple[int, ...]]:
    """The pairs in their listed order, then every other group (a cluster or a single id) by first id."""
    grouped = {i for ids in clip.pairs + clip.clusters for i in ids}
    rest = list(clip.clusters) + [(i,) for i in gt_ids(clip.gt) if i not in grouped]
    return list(clip.pairs) + sorted(rest, key=lambda ids: ids[0])


@lru_cache(maxsize=128)
def unambiguous_frames(ids: tuple[int, ...], path: str) -> tuple[tuple[int, Box], ...]:
    """Every frame (0-based, ascending) where one of the group's boxes overlaps nobody else's by IoU >
    PICK_MAX_IOU, with that box (the group's order breaks a tie within one frame)."""
    boxes = {i: load_mot_gt(path, [i]) for i in ids}
    others = load_mot_others(path, ids)
    found = []
    for frame in sorted({f for per_id in boxes.values() for f in per_id}):
        for i in ids:
            box = boxes[i].get(frame)
            if box is not None and all(iou(box, other) <= PICK_MAX_IOU for other in others.get(frame, ())):
                found.append((frame, box))
                break
    return tuple(found)


def unambiguous_pick(ids: tuple[int, ...], path: Path | str, start: int = 0) -> tuple[int, Box] | None:
    """The first unambiguous frame >= `start` (see unambiguous_frames) and the group's box there."""
    return next(((f, box) for f, box in unambiguous_frames(tuple(ids), str(path)) if f >= start), None)


def moved_pick(spec: str, refusal: str, gt: Path | str, ids: tuple[int, ...]) -> str | None:
    """Where a refused box pick is moved: the first unambiguous gt frame after the frame the refusal names
    (REFUSED_AT), or after F + PICK_STEP when it names none; None when there is none."""
    picked = parse_target(spec)
    if picked.kind != "box":
        return None
    frame = picked.frame
    named = REFUSED_AT.search(refusal)
    after = max(int(named.group(1)), frame) if named else frame + PICK_STEP
    pick = unambiguous_pick(ids, gt, after + 1)
    return None if pick is None else box_spec(pick[1], pick[0])


def make_targets(clip: Clip) -> tuple[list[Target], list[str]]:
    """The clip's targets and a note per group left out (too short, no unambiguous frame, gt clashes)."""
    info = open_source(str(clip.video)).info
    fps, num_frames = float(info.fps), int(info.num_frames)
    targets, notes = [], []
    for ids in person_groups(clip):
        name = f"{clip.key} {'+'.join(str(i) for i in ids)}"
        with warnings.catch_warnings(record=True) as caught:  # two of the ids in one frame: say so, once
            warnings.simplefilter("always")
            visible = len(load_mot_gt(clip.gt, ids))
        notes += [f"{name}: {w.message}" for w in caught]
        if visible < MIN_VISIBLE_S * fps:
            notes.append(f"{name}: left out, visible {visible / fps:.1f} s < {MIN_VISIBLE_S:g} s")
            continue
        pick = unambiguous_pick(ids, clip.gt)
        if pick is None:
            notes.append(f"{name}: left out, never apart from the others (IoU > {PICK_MAX_IOU:g} in every frame)")
            continue
        frame, box = pick
        targets.append(Target(name, clip, ids, box_spec(box, frame), visible / fps, fps, num_frames))
    return targets, notes


def box_spec(box: Box, frame: int) -> str:
    x1, y1, x2, y2 = box
    return f"box:{x1:g},{y1:g},{x2 - x1:g},{y2 - y1:g}@{frame}"


# --- recording -------------------------------------------------------------------------------------------


def perception_matches(path: Path, perception: Sequence[str] = ()) -> str | None:
    """None when the session at `path` can be reused, else why not."""
    try:
        recorded = Session(path).config
    except (SessionError, ConfigError) as error:  # damaged, or recorded by a carpe whose settings this one refuses
        return str(error)
    wanted = apply_overrides(PipelineConfig(), list(perception)).to_dict()
    changed = [section for section in PERCEPTION if recorded.to_dict()[section] != wanted[section]]
    if recorded.reid.embed_others_every != 0:
        changed.append("embedding (not every track)")
    if changed:
        return f"its {', '.join(changed)} settings are not the wanted ones"
    # the same settings can name other weights: an int8 model of an older recipe
    from carpe.perception.extractor import build_extractor

    first = next(iter(Session(path).messages([TOPIC_EMBEDDINGS])), None)
    if first is not None and first[2].weights_sha256 != build_extractor(recorded.extractor).weights_hash:
        return "its embeddings come from other extractor weights"
    return None


def record_clip(clip: Clip, targets: list[Target], perception: Sequence[str] = ()) -> Path:
    """The clip's recording, following its first target whatever --targets says: the perception is the same."""
    first = next(t for t in targets if t.clip == clip)
    return ensure_session(clip, first.spec, tuple(perception), first.ids)


def ensure_session(clip: Clip, spec: str, perception: Sequence[str] = (), ids: tuple[int, ...] = ()) -> Path:
    """The clip's recording (perception: `section.key=value` settings other than the defaults), made with the
    live pipeline unless a reusable one exists. The live run follows `spec` (the person of gt `ids`: a refused
    pick is moved as in the replays; the stage outputs recorded do not depend on whom it follows)."""
    path = clip.session(perception)
    reason = perception_matches(path, perception) if path.exists() else "none yet"
    if reason is None:
        print(f"{clip.name}: reusing {path.relative_to(ROOT)}")
        return path
    print(f"{clip.name}: recording {path.relative_to(ROOT)} ({reason}) ...", end="", flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.stem}.recording.mcap")  # a killed run leaves no file that looks complete
    started = time.perf_counter()
    for moves in range(PICK_MOVES + 1):
        command = [sys.executable, "-m", "carpe.cli", "run", str(clip.video), "--target", spec]
        command += ["--record", str(temporary), "--overwrite", "--quiet"]
        for setting in [RECORD_ALL, *perception]:
            command += ["--set", setting]
        done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
        if done.returncode in (0, 3):  # 3: never picked; the stage outputs recorded do not depend on the pick
            break
        temporary.unlink(missing_ok=True)
        output = done.stdout + done.stderr
        moved = moved_pick(spec, output, clip.gt, ids) if ids and REFUSED_AT.search(output) else None
        if moved is None or moves == PICK_MOVES:
            sys.exit(f"\n{' '.join(command)} failed ({done.returncode}):\n{output}")
        print(f" pick {spec} refused, following {moved} ...", end="", flush=True)
        spec = moved
    temporary.replace(path)
    print(f" {time.perf_counter() - started:.0f} s")
    return path


# --- replaying (in the workers) ------------------------------------------------------------------------

_SESSIONS: dict[str, Session] = {}  # per worker process: each session file is opened once


def _session(path: str) -> Session:
    if path not in _SESSIONS:
        _SESSIONS[path] = Session(path)
    return _SESSIONS[path]


@lru_cache(maxsize=64)
def _bound_boxes(path: str) -> tuple[dict[int, list[Box]], dict[int, list[Box]] | None]:
    """A session's track and detection boxes, read once per worker process (the bounds, `evaluate(tracks=,
    detections=)`)."""
    return _session(path).bound_boxes()


@lru_cache(maxsize=64)
def _ground_truth(path: str, ids: tuple[int, ...]) -> tuple[dict[int, Box], dict[int, list[Box]]]:
    with warnings.catch_warnings():  # id clashes were reported when the targets were made
        warnings.simplefilter("ignore")
        return load_mot_gt(path, ids), load_mot_others(path, ids)


def run_job(job: Job) -> Outcome:
    """Replay one target through one variant and score it. Top-level, so that the pool can pickle it."""
    adapter_factory = None
    if job.adapt:  # as `carpe replay --adapt` does, with its defaults
        from adapt.online import OnlineConfig, SyncAdapter

        adapter_factory = partial(SyncAdapter, OnlineConfig())
    spec, refusals = job.spec, []
    failed = partial(Outcome, job.target, job.variant, None, cell=job.cell)
    while True:  # a refused box pick is moved (moved_pick), at most PICK_MOVES times
        try:
            replay = Replay(
                _session(job.session), [*CURRENT_REID, *job.overrides], adapter_factory=adapter_factory, target=spec
            )
            summary = replay.run()
            break
        except TargetError as error:
            text = f"{type(error).__name__}: {error}"
            moved = moved_pick(spec, str(error), job.gt, job.ids) if len(refusals) < PICK_MOVES else None
            if moved is None:
                digest = _digest(spec, text)
                return failed(text, spec=spec, refusals=tuple(refusals), digest=digest, follow_digest=digest)
            refusals.append(text)
            spec = moved
        except (ReplayError, ConfigError, AdaptError) as error:
            text = f"{type(error).__name__}: {error}"
            digest = _digest(spec, text)
            return failed(text, spec=spec, refusals=tuple(refusals), digest=digest, follow_digest=digest)
    gt, others = _ground_truth(job.gt, job.ids)
    # Scored from the pick on: before it nobody had asked for this person, so those frames say nothing.
    pick = parse_target(spec).frame
    gt = {frame: box for frame, box in gt.items() if frame >= pick}
    decisions = [record for record in summary.decisions if record["frame"] >= pick]
    tracks, detections = _bound_boxes(job.session)
    result = evaluate(decisions, gt, job.fps, job.num_frames, others=others, tracks=tracks, detections=detections)
    return Outcome(
        job.target,
        job.variant,
        result,
        swaps=len(summary.swaps),
        spec=spec,
        refusals=tuple(refusals),
        cell=job.cell,
        digest=_digest(spec, summary.decisions),
        follow_digest=_digest(spec, [[d["frame"], d["target_id"], d["box"]] for d in summary.decisions]),
    )


def _digest(spec: str, decisions: list | str) -> str:
    """sha256 of a replay's pick and decision records (or its error)."""
    text = json.dumps([spec, decisions], sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


def follow_figures(
    perception: Sequence[str] = (), decision: Sequence[str] = (), workers: int = 2
) -> tuple[Summary, list[tuple[Target, EvalResult]]]:
    """The summary of one variant over every target: each clip recorded with `perception` settings, each target
    replayed with `decision` overrides of the current reid defaults (for benchmarks/pipeline_speed.py)."""
    targets, _ = all_targets()
    sessions = {clip.name: record_clip(clip, targets, perception) for clip in CLIPS}
    outcomes = {
        (o.target, o.variant): o for o in run_jobs(make_jobs(targets, {"row": list(decision)}, sessions), workers)
    }
    scored = scored_results("row", targets, outcomes)
    return summarise(scored, [t.name for t in targets if outcomes[(t.name, "row")].result is None]), scored


def run_jobs(jobs: list[Job], workers: int) -> list[Outcome]:
    """Every job on a spawned process pool; the outcomes in job order."""
    # One BLAS thread per worker (workers x threads beyond the cores only fight over them), set in the
    # environment the spawned workers inherit, as `carpe sweep` does.
    outcomes: list[Outcome | None] = [None] * len(jobs)
    context = multiprocessing.get_context("spawn")  # a forked child would inherit half-copied thread pools
    with thread_env(), ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = {pool.submit(run_job, job): index for index, job in enumerate(jobs)}
        for future in tqdm(as_completed(futures), total=len(jobs), unit="job", desc="follow suite"):
            outcomes[futures[future]] = future.result()
    return [outcome for outcome in outcomes if outcome is not None]


# --- figures -----------------------------------------------------------------------------------------------


def wrong_person_pct(result: EvalResult) -> float:
    """100 * frames on another gt person / frames reported (0 when nothing was reported)."""
    return 100.0 * (result.wrong_on_other_person or 0) / result.reported_frames if result.reported_frames else 0.0


def runs_on_others(result: EvalResult) -> str:
    """The frames on another person in runs of consecutive frames, each with how it began: "391 reid" (adopted by
    re-identification that frame, and not reported on him after it), "412-414 reid, kept" (kept after), "165 mot"."""
    runs: list[list[tuple[int, str]]] = []
    for frame, source in result.on_other_frames:
        if runs and frame == runs[-1][-1][0] + 1:
            runs[-1].append((frame, source))
        else:
            runs.append([(frame, source)])
    return ", ".join(
        f"{run[0][0]} {run[0][1]}" if len(run) == 1 else f"{run[0][0]}-{run[-1][0]} {run[0][1]}, kept" for run in runs
    )


def recovered_delays(result: EvalResult) -> list[float]:
    return [wait.frames / result.fps for wait in result.waits if wait.end is not None]


def tracked_delays(result: EvalResult) -> list[float] | None:
    """The recovered waits' re-identifier's shares (`Wait.tracked_frames`), None when the tracks were not known."""
    shares = [wait.tracked_frames for wait in result.waits if wait.end is not None]
    return None if None in shares else [(share or 0) / result.fps for share in shares]


def pooled_tracked_delay(results: Iterable[EvalResult]) -> float | None:
    """The mean of every recovered wait's re-identifier's share (`tracked_delays`), None where one is not known."""
    shares = [tracked_delays(r) for r in results]
    return None if None in shares else mean([d for share in shares for d in share or ()])


def mean(values: Sequence[float]) -> float | None:
    return sum(values) / len(values) if values else None


def cell(value: float | int | None, fmt: str = ".1f") -> str:
    return "-" if value is None else format(value, fmt)


def render(headers: list[str], rows: list[list[str]], markdown: bool = False, text_columns: int = 1) -> str:
    """A table: columns padded to their widest cell (the first `text_columns` left-aligned, the numbers
    right-aligned), or Markdown."""
    if markdown:
        lines = [headers, ["---"] * text_columns + ["---:"] * (len(headers) - text_columns), *rows]
        return "\n".join("| " + " | ".join(line) + " |" for line in lines)
    widths = [max(len(row[i]) for row in [headers, *rows]) for i in range(len(headers))]
    return "\n".join(
        "  ".join(
            text.ljust(w) if i < text_columns else text.rjust(w)
            for i, (text, w) in enumerate(zip(row, widths, strict=True))
        )
        for row in [headers, *rows]
    )


def per_target_table(variant: str, targets: list[Target], outcomes: dict[tuple[str, str], Outcome]) -> str:
    headers = ["target", "set", "pick", "visible-correct %", "on a track %", "on a detection %", "wrong-person %"]
    headers += ["wrong %", "delay mean s", "delay max s", "never recovered", "F1"]
    rows, errors = [], []
    for target in targets:
        outcome = outcomes[(target.name, variant)]
        row = [target.name, "tuned" if target.tuned else "other", pick_text(target, outcome)]
        r = outcome.result
        if r is None:
            rows.append(row + ["error"] + ["-"] * 8)
            errors.append(f"  {target.name}: {outcome.error}")
            continue
        row += [cell(r.visible_correct_pct), cell(r.tracked_visible_pct), cell(r.detected_visible_pct)]
        row += [cell(wrong_person_pct(r))]
        row += [cell(r.wrong_pct_of_reported or 0.0)]
        row += [cell(r.reid_delay_mean_s, ".2f"), cell(r.reid_delay_max_s, ".2f"), str(r.unrecovered_waits)]
        rows.append(row + [cell(r.f1, ".3f")])
    return "\n".join([render(headers, rows, text_columns=3), *errors])  # errors below: they are long


def pick_text(target: Target, outcome: Outcome) -> str:
    """The pick replayed, and the suite's first pick where a refusal moved it."""
    used = outcome.spec or target.spec
    return used if used == target.spec else f"{used} (moved from @{parse_target(target.spec).frame})"


def brief_refusal(error: str) -> str:
    """A refused pick's error without its advice: `@F: why`."""
    spec, _, why = error.removeprefix("TargetError: --target ").partition(": ")
    return f"@{spec.rpartition('@')[2]}: {why.split(': pick a frame')[0]}"


@dataclass(frozen=True)
class Summary:
    """One variant's figures over the targets that have a result."""

    reentry: float | None  # mean visible-correct %, PETS re-entry pairs
    tud: float | None
    overall: float | None
    tuned: float | None
    out_of_sample: float | None
    max_wrong_person: float | None
    pooled_wrong_person: float | None
    min_visible_correct: float | None
    delay_mean: float | None  # pooled over every recovered wait
    delay_max: float | None
    unrecovered: int
    f1_mean: float | None  # mean over targets of their F1 (each frame scored as decided, before it is learnt from)
    errors: list[str]  # targets without a result
    # the perception's bound: mean % of visible frames with a track on the target (PETS pairs, TUD, all)
    tracked_reentry: float | None = None
    tracked_tud: float | None = None
    tracked_overall: float | None = None
    # the detector's: mean % of visible frames with a detection on the target
    detected_reentry: float | None = None
    detected_tud: float | None = None
    detected_overall: float | None = None
    # the pooled re-ID delay counted from the first frame a track was on the target (`Wait.untracked`): the
    # re-identifier's share of delay_mean
    delay_tracked_mean: float | None = None


def scored_results(
    variant: str, targets: list[Target], outcomes: dict[tuple[str, str], Outcome]
) -> list[tuple[Target, EvalResult]]:
    """The variant's (target, result) pairs, in target order, leaving out the targets that failed."""
    pairs = [(t, outcomes[(t.name, variant)].result) for t in targets]
    return [(t, r) for t, r in pairs if r is not None]


def summarise(scored: list[tuple[Target, EvalResult]], errors: list[str]) -> Summary:
    def mean_of(keep: Callable[[Target], bool]) -> float | None:
        return mean([r.visible_correct_pct or 0.0 for t, r in scored if keep(t)])

    def bound_of(keep: Callable[[Target], bool], field: str = "tracked_visible_pct") -> float | None:
        values = [getattr(r, field) for t, r in scored if keep(t)]
        return None if None in values else mean(values)  # None: not known for every target

    results = [r for _, r in scored]
    reported = sum(r.reported_frames for r in results)
    delays = [d for r in results for d in recovered_delays(r)]
    return Summary(
        reentry=mean_of(lambda t: t.reentry),
        tud=mean_of(lambda t: t.clip.key == "tud"),
        overall=mean_of(lambda t: True),
        tuned=mean_of(lambda t: t.tuned),
        out_of_sample=mean_of(lambda t: not t.tuned),
        max_wrong_person=max((wrong_person_pct(r) for r in results), default=None),
        pooled_wrong_person=100.0 * sum(r.wrong_on_other_person or 0 for r in results) / reported if reported else None,
        min_visible_correct=min((r.visible_correct_pct or 0.0 for r in results), default=None),
        delay_mean=mean(delays),
        delay_max=max(delays, default=None),
        unrecovered=sum(r.unrecovered_waits for r in results),
        f1_mean=mean([r.f1 or 0.0 for r in results]),
        errors=errors,
        tracked_reentry=bound_of(lambda t: t.reentry),
        tracked_tud=bound_of(lambda t: t.clip.key == "tud"),
        tracked_overall=bound_of(lambda t: True),
        detected_reentry=bound_of(lambda t: t.reentry, "detected_visible_pct"),
        detected_tud=bound_of(lambda t: t.clip.key == "tud", "detected_visible_pct"),
        detected_overall=bound_of(lambda t: True, "detected_visible_pct"),
        delay_tracked_mean=pooled_tracked_delay(results),
    )


def summary_table(summaries: dict[str, Summary], markdown: bool, label: str = "variant") -> str:
    headers = [label, "PETS pairs", "TUD", "all", "tuned", "others", "max wrong-person %"]
    headers += ["pooled wrong-person %", "min visible-correct", "delay mean s", "delay max s", "never recovered"]
    headers += ["F1 mean", "errors"]
    rows = [
        [
            name,
            *(cell(v) for v in (s.reentry, s.tud, s.overall, s.tuned, s.out_of_sample)),
            *(cell(v) for v in (s.max_wrong_person, s.pooled_wrong_person, s.min_visible_correct)),
            cell(s.delay_mean, ".2f"),
            cell(s.delay_max, ".2f"),
            str(s.unrecovered),
            cell(s.f1_mean, ".3f"),
            str(len(s.errors)),
        ]
        for name, s in summaries.items()
    ]
    return render(headers, rows, markdown)


def bound_table(summaries: dict[str, Summary]) -> str:
    """Per cell: the detector's and the perception's bounds (`Summary.detected_*`, `tracked_*`) and what was
    followed, PETS pairs, TUD and all, each as "on a detection / on a track / followed"."""
    headers = ["cell", "PETS pairs", "TUD", "all", "delay mean s", "from a track on it s"]

    def bounds(detected: float | None, tracked: float | None, followed: float | None) -> str:
        return " / ".join(cell(v) for v in (detected, tracked, followed))

    rows = [
        [
            name,
            bounds(s.detected_reentry, s.tracked_reentry, s.reentry),
            bounds(s.detected_tud, s.tracked_tud, s.tud),
            bounds(s.detected_overall, s.tracked_overall, s.overall),
            cell(s.delay_mean, ".2f"),
            cell(s.delay_tracked_mean, ".2f"),
        ]
        for name, s in summaries.items()
    ]
    return render(headers, rows, markdown=True)


def within_delay_bar(seconds: float) -> bool:
    """The re-ID delay bar, 0.5 s: a mean of frames / fps sums to within a few ulps of a value exactly at it (76 s
    over 152 waits reads 0.5000000000000003), so it is compared at a microsecond."""
    return round(seconds, 6) <= 0.5


def verdict(value: float | None, passed: Callable[[float], bool]) -> str:
    """PASS or FAIL, or SKIP when nothing was measured."""
    return "SKIP" if value is None else "PASS" if passed(value) else "FAIL"


def checks(s: Summary, scored: list[tuple[Target, EvalResult]]) -> list[tuple[str, str]]:
    """The issue's bars for the default row: (PASS, FAIL or SKIP when nothing was measured, what)."""
    weak = [t.name for t, r in scored if wrong_person_pct(r) >= 2 or (r.visible_correct_pct or 0.0) < 50]
    weak += [f"{name} (error)" for name in s.errors]
    return [
        (
            verdict(s.reentry, lambda v: v >= 85),
            f"mean visible-correct over PETS re-entry pairs >= 85: {cell(s.reentry)}",
        ),
        (verdict(s.tud, lambda v: v >= 85), f"mean visible-correct over TUD people >= 85: {cell(s.tud)}"),
        (
            "FAIL" if weak else "PASS",
            "every target wrong-person < 2 % and visible-correct >= 50 %"
            + (f": not {', '.join(weak)}" if weak else ""),
        ),
        (
            verdict(s.delay_mean, within_delay_bar),
            f"pooled re-ID delay mean <= 0.5 s: {cell(s.delay_mean, '.2f')}",
        ),
    ]


# --- robustness matrix -------------------------------------------------------------------------------------

ELSEWHERE = DATA / "recorded-elsewhere"
COPIES = OUT / "cameras"  # the sequences as the matrix's cameras give them (MOT-style folders, written once)


@dataclass(frozen=True)
class Cell:
    """A column of the robustness matrix: what the default row is replayed over."""

    name: str
    perception: tuple[str, ...] = ()  # the detector/tracker/extractor settings it is recorded with
    camera: Camera | None = None  # what the frames go through before the detector
    recorded: Path | None = None  # a session recorded elsewhere, replayed as it is (of the clip it names)
    pick_delay_s: float = 0.0  # every target picked this long after its first clean frame
    adapt: bool = False  # re-embedded with online fine-tuning (--adapt): reported beside, no bar

    @property
    def default_perception(self) -> bool:
        return not (self.perception or self.camera or self.recorded or self.adapt)


MATRIX = (
    Cell("default"),
    Cell("torch", ("extractor.backend=torch",)),
    Cell("market1501", ("extractor.model=osnet_x0_25_market1501",)),
    Cell("retail-0288", ("extractor.model=person-reidentification-retail-0288",)),
    Cell("int8 elsewhere", recorded=ELSEWHERE / "pets09-s2l1-int8-avx2.mcap"),
    Cell("torch elsewhere", recorded=ELSEWHERE / "pets09-s2l1-torch-avx2.mcap"),
    Cell("jpeg q30", camera=Camera(jpeg_quality=30)),
    Cell("half rate", camera=Camera(keep_every=2)),
    Cell("pick +1 s", pick_delay_s=1.0),
)


def adapted(cells: Iterable[Cell]) -> list[Cell]:
    """The cells of other extractors once more, their embeddings recomputed with online fine-tuning."""
    return [
        replace(c, name=f"{c.name} + adapt", adapt=True)
        for c in cells
        if any(setting.startswith("extractor.") for setting in c.perception)
    ]


@dataclass
class CellRun:
    """A cell's targets (their picks are the cell's) and the session each clip of theirs replays from."""

    cell: Cell
    targets: list[Target]
    sessions: dict[str, Path]  # clip name -> session
    notes: list[str] = field(default_factory=list)


# ensure_session, cached over the cells that share one
Recorder = Callable[[Clip, str, tuple[str, ...], tuple[int, ...]], Path]


def prepare_cell(cell: Cell, everyone: list[Target], chosen: Callable[[Target], bool], record: Recorder) -> CellRun:
    """The cell's chosen targets and their sessions, copied and recorded where none is reusable yet."""
    if cell.recorded is not None:
        return recorded_cell(cell, everyone, chosen)
    targets, notes = everyone, []
    if cell.camera is not None:  # other frames: the copy's own targets (a pick moves to a kept frame)
        targets = []
        for clip in CLIPS:
            found, skipped = make_targets(camera_clip(clip, cell.camera))
            targets += found
            notes += skipped
    # Each recording follows its clip's first target, before any later pick: the perception is the same.
    first: dict[str, Target] = {}
    for t in targets:
        first.setdefault(t.clip.name, t)
    if cell.pick_delay_s:
        targets, skipped = later_picks(targets, cell.pick_delay_s)
        notes += skipped
    targets = [t for t in targets if chosen(t)]
    sessions = {}
    for name in dict.fromkeys(t.clip.name for t in targets):
        sessions[name] = record(first[name].clip, first[name].spec, cell.perception, first[name].ids)
    return CellRun(cell, targets, sessions, notes)


def camera_clip(clip: Clip, camera: Camera) -> Clip:
    """The clip as `camera` gives it: a sequence folder under out/follow/cameras/, with its gt renumbered."""
    folder = COPIES / camera.folder / clip.stem
    gt = ensure_copy(clip.video, clip.gt, folder, camera)
    return replace(clip, video=folder, gt=gt, camera=camera.folder)


def later_picks(targets: list[Target], delay_s: float) -> tuple[list[Target], list[str]]:
    """Each target picked `delay_s` later: its gt box at the first unambiguous frame (unambiguous_pick's rule)
    at least `delay_s` after its clean pick, and a note per target never unambiguous again."""
    picked, notes = [], []
    for t in targets:
        pick = unambiguous_pick(t.ids, t.clip.gt, parse_target(t.spec).frame + round(delay_s * t.fps))
        if pick is None:
            notes.append(f"{t.name}: left out, never apart from the others {delay_s:g} s after its pick")
            continue
        frame, box = pick
        picked.append(replace(t, spec=box_spec(box, frame)))
    return picked, notes


def recorded_cell(cell: Cell, everyone: list[Target], chosen: Callable[[Target], bool]) -> CellRun:
    """A session recorded elsewhere, replayed with each target of its clip picked as in the suite."""
    assert cell.recorded is not None
    if not cell.recorded.exists():
        return CellRun(cell, [], {}, [f"left out: no session {cell.recorded}"])
    session = Session(cell.recorded)
    source = session.session.get("source", "")
    clip = next((c for c in CLIPS if source == f"video:{c.video.name}"), None)
    if clip is None:
        return CellRun(cell, [], {}, [f"left out: its source {source!r} is none of the clips"])
    targets = [t for t in everyone if t.clip == clip and chosen(t)]
    return CellRun(cell, targets, {clip.name: cell.recorded}, [describe_recorded(session)])


def describe_recorded(session: Session) -> str:
    """Who recorded the session, with which extractor, and whether every track of every frame has an embedding
    (a decision replay of a target whose frame lacks one fails, naming it)."""
    info, extractor = session.session, session.config.extractor
    frames = missing = 0
    for _, _, bundle in session.frames([TOPIC_TRACKS, TOPIC_EMBEDDINGS]):
        tracks = codec.tracks_from_pb(bundle[TOPIC_TRACKS]).ids if TOPIC_TRACKS in bundle else ()
        embedded = codec.embeddings_from_pb(bundle[TOPIC_EMBEDDINGS]).ids if TOPIC_EMBEDDINGS in bundle else ()
        unembedded = set(tracks) - set(embedded)
        frames += bool(unembedded)
        missing += len(unembedded)
    embedded = "every track embedded" if not missing else f"{missing} tracks in {frames} frames not embedded"
    cpu = session.cpu
    return (
        f"{session.path.name}: carpe {info.get('carpe_version', '?')}, started {info.get('started_at', '?')}, "
        f"CPU {cpu.model if cpu else 'not recorded'}, extractor {extractor.model} {extractor.backend}"
        + (f" (int8 recipe {extractor.int8_recipe})" if extractor.backend == "int8" else "")
        + f", reid.embed_others_every={session.config.reid.embed_others_every}: {embedded}"
    )


def matrix_jobs(runs: list[CellRun]) -> list[Job]:
    """The default row over every cell's targets (a job's variant is its cell), cells outer."""
    jobs = []
    for run in runs:
        jobs += make_jobs(run.targets, {run.cell.name: VARIANTS[DEFAULT_ROW]}, run.sessions, run.cell.adapt)
    return jobs


def vc_wp(outcome: Outcome | None) -> str:
    """A matrix cell: visible-correct % / wrong-person %, "-" for a target the cell has not, "error"."""
    if outcome is None:
        return "-"
    r = outcome.result
    moved = " *" if outcome.moved else ""
    return "error" if r is None else f"{cell(r.visible_correct_pct)} / {cell(wrong_person_pct(r))}{moved}"


def print_moves(outcomes: Iterable[Outcome], where: Callable[[Outcome], str]) -> None:
    """Below a table: each moved pick (marked *), once per place and move: the refusals and the pick used."""
    moves: dict[tuple[str, tuple[str, ...], str], list[str]] = {}
    for o in outcomes:
        if o.refusals:
            moves.setdefault((where(o), o.refusals, o.spec), []).append(o.target)
    if moves:
        print(f"  * pick moved (refused: moved past the frame named, to the next unambiguous frame; <= {PICK_MOVES}x):")
    for (place, refusals, spec), moved in moves.items():
        steps = "; ".join(f"refused {brief_refusal(refusal)}" for refusal in refusals)
        print(f"    {place}, {', '.join(dict.fromkeys(moved))}: {steps}; picked @{spec.rpartition('@')[2]}")


def matrix_table(names: list[str], runs: list[CellRun], by_key: dict[tuple[str, str], Outcome]) -> str:
    headers = ["target", *(run.cell.name + (" (no bar)" if run.cell.adapt else "") for run in runs)]
    rows = [[name, *(vc_wp(by_key.get((name, run.cell.name))) for run in runs)] for name in names]
    return render(headers, rows, markdown=True)


def worst_cells(names: list[str], scored: dict[str, list[tuple[Target, EvalResult]]]) -> dict[str, dict]:
    """Per target, over the cells with a bar: the cell of its lowest visible-correct and of its highest
    wrong-person, with the value."""
    worst: dict[str, dict] = {}
    for name in names:
        results = [(cell_name, r) for cell_name, pairs in scored.items() for t, r in pairs if t.name == name]
        if not results:
            continue
        low = min(results, key=lambda item: item[1].visible_correct_pct or 0.0)
        high = max(results, key=lambda item: wrong_person_pct(item[1]))
        worst[name] = {
            "visible_correct": {"cell": low[0], "value": low[1].visible_correct_pct or 0.0},
            "wrong_person": {"cell": high[0], "value": wrong_person_pct(high[1])},
        }
    return worst


def worst_table(worst: dict[str, dict]) -> str:
    def where(entry: dict) -> str:
        return f"{cell(entry['value'])} in {entry['cell']}"

    headers = ["target", "lowest visible-correct %", "highest wrong-person %"]
    rows = [[name, where(w["visible_correct"]), where(w["wrong_person"])] for name, w in worst.items()]
    return render(headers, rows, markdown=True)


def matrix_checks(
    cells: list[Cell], summaries: dict[str, Summary], scored: dict[str, list[tuple[Target, EvalResult]]]
) -> list[tuple[str, str]]:
    """The issue's bars over the cells run (adaptation has none): (PASS, FAIL or SKIP, what)."""
    barred = [c for c in cells if not c.adapt]
    defaults = [c for c in barred if c.default_perception]
    high = []  # per cell, the targets above the bar or without a result
    for c in barred:
        above = [f"{t.name} {cell(wrong_person_pct(r))}" for t, r in scored[c.name] if wrong_person_pct(r) >= 2]
        above += [f"{name} error" for name in summaries[c.name].errors]
        high += [f"{c.name}: {', '.join(above)}"] if above else []
    found = [
        (
            "FAIL" if high else "PASS" if barred else "SKIP",
            "every cell: every target wrong-person < 2 %" + (f"; not {'; '.join(high)}" if high else ""),
        )
    ]
    for c in defaults:
        s = summaries[c.name]
        found.append((verdict(s.reentry, lambda v: v >= 85), f"{c.name}: PETS pairs mean >= 85: {cell(s.reentry)}"))
        found.append((verdict(s.tud, lambda v: v >= 85), f"{c.name}: TUD mean >= 85: {cell(s.tud)}"))
        low = [t.name for t, r in scored[c.name] if (r.visible_correct_pct or 0.0) < 50]
        low += [f"{name} (error)" for name in s.errors]
        found.append(
            (
                "FAIL" if s.errors else verdict(s.min_visible_correct, lambda v: v >= 50),
                f"{c.name}: every target visible-correct >= 50: min {cell(s.min_visible_correct)}"
                + (f", not {', '.join(low)}" if low else ""),
            )
        )
    for c in barred:
        if not c.default_perception:
            s = summaries[c.name]
            found.append((verdict(s.overall, lambda v: v >= 75), f"{c.name}: all mean >= 75: {cell(s.overall)}"))
    delays = [d for c in defaults for _, r in scored[c.name] for d in recovered_delays(r)]
    share = pooled_tracked_delay(r for c in defaults for _, r in scored[c.name])
    found.append(
        (
            verdict(mean(delays), within_delay_bar),
            f"re-ID delay mean <= 0.5 s, pooled over the default-perception cells "
            f"({', '.join(c.name for c in defaults) or 'none run'}): {cell(mean(delays), '.4f')} over {len(delays)} waits"
            f" (from a track on the target: {cell(share, '.4f')})",
        )
    )
    return found


def write_matrix_json(
    path: Path,
    runs: list[CellRun],
    outcomes: list[Outcome],
    summaries: dict[str, Summary],
    found: list[tuple[str, str]],
    worst: dict[str, dict],
) -> None:
    by_key = {(o.target, o.variant): o for o in outcomes}
    cells = []
    for run in runs:
        c = run.cell
        results = [result_record(t, by_key[(t.name, c.name)]) for t in run.targets]
        cells.append(
            {
                "cell": c.name,
                "perception": list(c.perception),
                "camera": None if c.camera is None else {**asdict(c.camera), "folder": c.camera.folder},
                "recorded": None if c.recorded is None else str(c.recorded),
                "pick_delay_s": c.pick_delay_s,
                "adapt": c.adapt,
                "sessions": {name: str(p) for name, p in run.sessions.items()},
                "notes": run.notes,
                "summary": asdict(summaries[c.name]),
                "results": results,
            }
        )
    document = {
        "row": DEFAULT_ROW,
        "cells": cells,
        "checks": [{"verdict": v, "what": what} for v, what in found],
        "worst": worst,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(document, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {len(cells)} cells to {path}")


def result_record(t: Target, outcome: Outcome) -> dict:
    r = outcome.result
    return {
        "target": t.name,
        "sequence": t.clip.name,
        "ids": list(t.ids),
        "spec": outcome.spec or t.spec,
        "spec_asked": t.spec,
        "pick_refusals": list(outcome.refusals),
        "tuned": t.tuned,
        "error": outcome.error,
        "weight_swaps": outcome.swaps,
        **({} if r is None else {"wrong_person_pct": wrong_person_pct(r), **r.to_dict()}),
    }


def choose_cells(names: Sequence[str], adapt: bool) -> list[Cell]:
    """MATRIX (or the cells named by --cell), and with --adapt their other extractors adapted."""
    known = {c.name: c for c in [*MATRIX, *adapted(MATRIX)]}
    unknown = [name for name in names if name not in known]
    if unknown:
        sys.exit(f"--cell: no cell {unknown}; cells: {list(known)}")
    cells = [c for c in MATRIX if not names or c.name in names]
    if adapt:
        cells += adapted(cells)
    # an adapted cell named by --cell runs without --adapt
    return cells + [known[name] for name in names if known[name].adapt and known[name] not in cells]


def run_matrix(args: argparse.Namespace, everyone: list[Target], started: float) -> int:
    cells = choose_cells(args.cell, args.adapt)
    record: Recorder = lru_cache(maxsize=None)(ensure_session)  # the cells that share a recording check it once
    chosen = (lambda t: re.search(args.targets, t.name) is not None) if args.targets else (lambda t: True)
    runs = []
    for c in cells:
        runs.append(prepare_cell(c, everyone, chosen, record))
        sessions = ", ".join(os.path.relpath(path, ROOT) for path in runs[-1].sessions.values())
        print(f"cell {c.name}: {len(runs[-1].targets)} targets, replayed from {sessions or 'nothing'}")
    recorded = time.perf_counter()
    jobs = matrix_jobs(runs)
    outcomes = run_jobs(jobs, args.workers)
    replayed = time.perf_counter()
    report_matrix(args, runs, outcomes)
    print_wall_time(started, recorded, replayed, len(jobs), args.workers, "copies and sessions")
    return 0


def run_rows(args: argparse.Namespace, everyone: list[Target], started: float) -> int:
    """--matrix --rows: every row of VARIANTS (or --only / --variant, with the default row) over every cell."""
    variants = choose_variants(args.variant, args.only)
    if DEFAULT_ROW not in variants:
        variants = {DEFAULT_ROW: VARIANTS[DEFAULT_ROW], **variants}
    cells = choose_cells(args.cell, adapt=False)
    record: Recorder = lru_cache(maxsize=None)(ensure_session)
    chosen = (lambda t: re.search(args.targets, t.name) is not None) if args.targets else (lambda t: True)
    runs = [prepare_cell(c, everyone, chosen, record) for c in cells if not c.adapt]
    for run in runs:
        print(f"cell {run.cell.name}: {len(run.targets)} targets" + "".join(f"; note: {n}" for n in run.notes))
    recorded = time.perf_counter()
    jobs = [
        replace(job, cell=run.cell.name)
        for run in runs
        for job in make_jobs(run.targets, variants, run.sessions, run.cell.adapt)
    ]
    outcomes = run_jobs(jobs, args.workers)
    replayed = time.perf_counter()
    report_rows(args, runs, variants, outcomes)
    print_wall_time(started, recorded, replayed, len(jobs), args.workers, "copies and sessions")
    return 0


def report_rows(
    args: argparse.Namespace, runs: list[CellRun], variants: dict[str, list[str]], outcomes: list[Outcome]
) -> None:
    """Per row and cell: all mean / max wrong-person; per row: the cells whose decisions differ from the default
    row's (any record of any target: `digest`; whom it follows: `follow_digest`)."""
    by_key = {(o.cell, o.variant, o.target): o for o in outcomes}
    summaries: dict[str, dict[str, Summary]] = {}
    differs: dict[str, dict[str, list[str]]] = {}  # row -> cell -> targets whose decision records differ
    follows: dict[str, dict[str, list[str]]] = {}  # row -> cell -> targets followed otherwise (frame, track, box)
    for row in variants:
        for run in runs:
            name = run.cell.name
            mine = {t.name: by_key[(name, row, t.name)] for t in run.targets}
            base = {t.name: by_key[(name, DEFAULT_ROW, t.name)] for t in run.targets}
            scored = [(t, r) for t in run.targets if (r := mine[t.name].result) is not None]
            summaries.setdefault(row, {})[name] = summarise(scored, [t for t, o in mine.items() if o.result is None])
            differs.setdefault(row, {})[name] = [t for t in mine if mine[t].digest != base[t].digest]
            follows.setdefault(row, {})[name] = [t for t in mine if mine[t].follow_digest != base[t].follow_digest]
    print_moves([o for o in outcomes if o.variant == DEFAULT_ROW], lambda o: o.cell)
    headers = ["row", *(run.cell.name for run in runs), "cells differing", "target-cells differing (followed)"]
    rows = []
    for row in variants:
        line = [row.strip()]
        for run in runs:
            s = summaries[row][run.cell.name]
            mark = "" if not differs[row][run.cell.name] else " ≠"
            errors = f" e{len(s.errors)}" if s.errors else ""
            line.append(f"{cell(s.overall)} / {cell(s.max_wrong_person)}{errors}{mark}")
        changed = [name for name, targets in differs[row].items() if targets]
        total = sum(len(t) for t in differs[row].values())
        followed = sum(len(t) for t in follows[row].values())
        line += [f"{len(changed)}/{len(runs)}", f"{total} ({followed})"]
        rows.append(line)
    print(
        f"\nleave-one-out over the matrix: all mean visible-correct % / max wrong-person % per cell"
        f" (eN: N targets without a result; ≠: decisions differ from the {DEFAULT_ROW} row's in this cell)"
    )
    print(render(headers, rows, markdown=True))
    nothing = [row.strip() for row in variants if row != DEFAULT_ROW and not any(differs[row].values())]
    records_only = [
        row.strip()
        for row in variants
        if row != DEFAULT_ROW and any(differs[row].values()) and not any(follows[row].values())
    ]
    print(f"\nrows whose decisions equal the {DEFAULT_ROW} row's in every cell and target (change nothing anywhere):")
    print("\n".join(f"  {row}" for row in nothing) or "  none")
    if records_only:
        print(
            "rows that change decision records (distance, threshold, source) but never whom or which box is followed:"
        )
        print("\n".join(f"  {row}" for row in records_only))
    if args.json is not None:
        document = {
            "cells": [run.cell.name for run in runs],
            "rows": [
                {
                    "row": row,
                    "overrides": variants[row],
                    "changes_nothing": row != DEFAULT_ROW and not any(differs[row].values()),
                    "cells": {
                        name: {
                            "summary": asdict(summaries[row][name]),
                            "differing_targets": differs[row][name],
                            "followed_otherwise": follows[row][name],
                        }
                        for name in summaries[row]
                    },
                }
                for row in variants
            ],
            "outcomes": [
                {
                    "cell": o.cell,
                    "row": o.variant,
                    "target": o.target,
                    "spec": o.spec,
                    "pick_refusals": list(o.refusals),
                    "error": o.error,
                    "digest": o.digest,
                    "follow_digest": o.follow_digest,
                    **(
                        {}
                        if o.result is None
                        else {"wrong_person_pct": wrong_person_pct(o.result), **o.result.to_dict()}
                    ),
                }
                for o in outcomes
            ],
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(document, indent=1) + "\n", encoding="utf-8")
        print(f"wrote {len(variants)} rows x {len(runs)} cells to {args.json}")


def report_matrix(args: argparse.Namespace, runs: list[CellRun], outcomes: list[Outcome]) -> None:
    by_key = {(o.target, o.variant): o for o in outcomes}
    names = list(dict.fromkeys(t.name for run in runs for t in run.targets))
    scored = {run.cell.name: scored_results(run.cell.name, run.targets, by_key) for run in runs}
    summaries = {
        run.cell.name: summarise(
            scored[run.cell.name], [t.name for t in run.targets if by_key[(t.name, run.cell.name)].result is None]
        )
        for run in runs
    }
    print("\ncells:")
    for run in runs:
        c = run.cell
        what = [*c.perception]
        what += [c.camera.describe()] if c.camera else []
        what += [f"recorded elsewhere: {c.recorded.name}"] if c.recorded else []
        what += [f"picked {c.pick_delay_s:g} s after the first clean frame"] if c.pick_delay_s else []
        if c.adapt:
            swaps = sum(by_key[(t.name, c.name)].swaps for t in run.targets)
            what.append(f"online fine-tuning (`carpe replay --adapt` defaults): {swaps} weight swaps in all; no bar")
        print(f"  {c.name}: {'; '.join(what) or 'the suite as it is'}")
        for note in run.notes:
            print(f"    note: {note}")
    for run in runs:
        if args.per_target in ("all", run.cell.name):
            print(f"\n{run.cell.name}: per target (wrong-person / wrong: % of the frames reported)")
            print(per_target_table(run.cell.name, run.targets, by_key))
    print(f"\nmatrix ({DEFAULT_ROW} row): visible-correct % / wrong-person % (of the frames reported)")
    print(matrix_table(names, runs, by_key))
    print_moves(outcomes, lambda o: o.variant)
    errors: dict[tuple[str, str], list[str]] = {}  # below the matrix, once per cell and error: they are long
    for o in outcomes:
        if o.error:
            errors.setdefault((o.variant, o.error), []).append(o.target)
    for (name, error), failed in errors.items():
        print(f"  {name}, {', '.join(failed)}: {error}")
    print("\nsummary per cell: mean visible-correct %, wrong-person % of the frames reported")
    print(summary_table(summaries, markdown=True, label="cell"))
    print("\nthe perception's bounds per cell: mean % of visible frames with a detection on the target / with a")
    print("track on it (no decision can follow the target in a frame without one) / the mean visible-correct %")
    print("followed; and the pooled re-ID delay, from each wait's start and from its first frame with a track on")
    print("the target (the re-identifier's share)")
    print(bound_table(summaries))
    worst = worst_cells(names, {run.cell.name: scored[run.cell.name] for run in runs if not run.cell.adapt})
    if worst:
        print("\neach target's worst cell (cells with a bar)")
        print(worst_table(worst))
    unsafe = [
        f"  {run.cell.name}, {t.name} ({r.reported_frames} reported): {runs_on_others(r)}"
        for run in runs
        if not run.cell.adapt
        for t, r in scored[run.cell.name]
        if wrong_person_pct(r) >= 2
    ]
    if unsafe:
        print("\nthe frames on another person of every target-cell at >= 2 % (the frame, and how each run began)")
        print("\n".join(unsafe))
    found = matrix_checks([run.cell for run in runs], summaries, scored)
    print("\nchecks:")
    for verdict_text, what in found:
        print(f"  {verdict_text}  {what}")
    if args.json is not None:
        write_matrix_json(args.json, runs, outcomes, summaries, found, worst)


# --- command line ------------------------------------------------------------------------------------------


def choose_variants(extra: Iterable[str], only: Sequence[str]) -> dict[str, list[str]]:
    """VARIANTS (or the rows named by --only) and the --variant rows, minus those whose keys do not exist."""
    unknown = [name for name in only if name not in VARIANTS]
    if unknown:
        sys.exit(f"--only: no row {unknown}; rows: {list(VARIANTS)}")
    variants = {name: overrides for name, overrides in VARIANTS.items() if not only or name in only}
    for item in extra:
        name, _, body = item.partition(":")
        variants[name] = [kv for kv in body.split(",") if kv]
    usable = {}
    for name, overrides in variants.items():
        try:
            apply_overrides(PipelineConfig(), overrides)
        except ConfigError as error:  # e.g. a row for a part that this checkout does not have yet
            print(f"skipping row {name!r}: {error}", file=sys.stderr)
            continue
        usable[name] = overrides
    return usable


def print_targets(targets: list[Target], notes: list[str]) -> None:
    print(
        f"\n{len(targets)} targets (visible >= {MIN_VISIBLE_S:g} s, picked where nobody overlaps by IoU > {PICK_MAX_IOU:g}):"
    )
    for t in targets:
        tag = "tuned" if t.tuned else "other"
        print(f"  {t.name:14s} {tag:13s} visible {t.visible_s:5.1f} s  {t.spec}")
    for note in notes:
        print(f"  note: {note}")


def write_json(path: Path, targets: list[Target], variants: dict[str, list[str]], outcomes: list[Outcome]) -> None:
    by_name = {t.name: t for t in targets}
    records = []
    for outcome in outcomes:
        t = by_name[outcome.target]
        records.append(
            {"variant": outcome.variant, "overrides": variants[outcome.variant], **result_record(t, outcome)}
        )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(records, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {len(records)} results to {path}")


def all_targets() -> tuple[list[Target], list[str]]:
    """Every clip's targets, in report order, and the notes to print with them."""
    targets, notes = [], []
    for clip in CLIPS:
        found, skipped = make_targets(clip)
        targets += found
        notes += skipped
    names = {t.name for t in targets}
    notes += [f"TUNED_ON names {name!r}, which is no target" for name in sorted(TUNED_ON - names)]
    return targets, notes


def make_jobs(
    targets: list[Target], variants: dict[str, list[str]], sessions: dict[str, Path], adapt: bool = False
) -> list[Job]:
    """Variants outer, targets inner: the order of the JSON records."""
    return [
        Job(
            t.name,
            name,
            str(sessions[t.clip.name]),
            t.spec,
            tuple(overrides),
            str(t.clip.gt),
            t.ids,
            t.fps,
            t.num_frames,
            adapt,
        )
        for name, overrides in variants.items()
        for t in targets
    ]


def report(
    args: argparse.Namespace, targets: list[Target], variants: dict[str, list[str]], outcomes: list[Outcome]
) -> None:
    by_key = {(o.target, o.variant): o for o in outcomes}
    for name in list(variants) if args.per_target == "all" else [args.per_target]:
        if name not in variants:
            print(f"\n(no per-target table: row {name!r} was not run)")
            continue
        print(f"\n{name}: per target (wrong-person / wrong: % of the frames reported)")
        print(per_target_table(name, targets, by_key))
    scored_by_row = {name: scored_results(name, targets, by_key) for name in variants}
    summaries = {
        name: summarise(scored, [t.name for t in targets if by_key[(t.name, name)].result is None])
        for name, scored in scored_by_row.items()
    }
    print_moves(outcomes, lambda o: "picks")
    print(f"\nsummary: mean visible-correct % over {len(targets)} targets, wrong-person % of the frames reported")
    print(summary_table(summaries, args.markdown))
    if DEFAULT_ROW in summaries:
        print(f"\nchecks ({DEFAULT_ROW} row, over the targets run):")
        for verdict, text in checks(summaries[DEFAULT_ROW], scored_by_row[DEFAULT_ROW]):
            print(f"  {verdict}  {text}")
    if args.json is not None:
        write_json(args.json, targets, variants, outcomes)


def print_wall_time(started: float, recorded: float, replayed: float, jobs: int, workers: int, first: str) -> None:
    """How long the recordings (`first`: what they were) and the replays took."""
    print(
        f"\nwall time {replayed - started:.1f} s: {first} {recorded - started:.1f} s, "
        f"{jobs} replays {replayed - recorded:.1f} s on {workers} workers"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2, help="replay processes (default 2)")
    parser.add_argument("--variant", action="append", default=[], help="NAME:key=value,key=value (repeatable)")
    parser.add_argument("--only", action="append", default=[], help="run only this row of VARIANTS (repeatable)")
    parser.add_argument("--targets", default=None, help="run only the targets whose name matches this regex")
    parser.add_argument("--per-target", default=DEFAULT_ROW, help="the row whose per-target table is printed, or 'all'")
    parser.add_argument("--json", type=Path, default=None, help="write every (target, variant) result here")
    parser.add_argument("--markdown", action="store_true", help="print the summary as a Markdown table")
    parser.add_argument(
        "--perception",
        action="append",
        default=[],
        help="record with this detector/tracker/extractor setting, e.g. extractor.backend=torch (repeatable)",
    )
    parser.add_argument("--matrix", action="store_true", help="the default row over MATRIX's perceptions")
    parser.add_argument("--cell", action="append", default=[], help="--matrix: run only this cell (repeatable)")
    parser.add_argument(
        "--rows", action="store_true", help="--matrix: every row of VARIANTS over every cell (leave-one-out; slow)"
    )
    parser.add_argument(
        "--adapt", action="store_true", help="--matrix: also the other extractors with online fine-tuning (slow)"
    )
    args = parser.parse_args()
    if args.matrix and (args.perception or (not args.rows and (args.only or args.variant))):
        parser.error("--matrix runs its rows over its own perceptions: no --perception; --only, --variant need --rows")
    if not args.matrix and (args.cell or args.adapt or args.rows):
        parser.error("--cell, --adapt and --rows are options of --matrix")
    if args.rows and args.adapt:
        parser.error("--rows runs the cells without online fine-tuning: no --adapt")
    started = time.perf_counter()

    variants = choose_variants(args.variant, args.only)
    missing = [str(path) for clip in CLIPS for path in (clip.video, clip.gt) if not path.exists()]
    if missing:
        print(f"no data at {', '.join(missing)} (set CARPE_DATA)", file=sys.stderr)
        return 2
    everyone, notes = all_targets()
    print_targets(everyone, notes)
    if args.matrix:
        return (run_rows if args.rows else run_matrix)(args, everyone, started)
    targets = [t for t in everyone if args.targets is None or re.search(args.targets, t.name)]
    if not targets or not variants:
        print("nothing to run (check --targets / --only)", file=sys.stderr)
        return 2

    sessions = {
        clip.name: record_clip(clip, everyone, args.perception)
        for clip in CLIPS
        if any(t.clip == clip for t in targets)
    }
    recorded = time.perf_counter()
    jobs = make_jobs(targets, variants, sessions)
    outcomes = run_jobs(jobs, args.workers)
    replayed = time.perf_counter()

    report(args, targets, variants, outcomes)
    print_wall_time(started, recorded, replayed, len(jobs), args.workers, "sessions")
    return 0


if __name__ == "__main__":
    sys.exit(main())
