"""Follow suite: how well the single-target follower follows every person of the labelled sequences.

Each sequence (PETS09-S2L1, TUD-Stadtmitte) is recorded once with the live pipeline (`carpe run --record`
to out/follow/, reused while its detector, tracker and extractor settings are the defaults). Every person
of its ground truth seen for at least 2 s is a target, picked at the first frame where nobody else's box
overlaps theirs. For every (target, decision variant) the decision stage is replayed from the recorded
embeddings (`replay.engine.Replay(..., target=spec)`) and scored against that person's gt boxes
(`replay.metrics.evaluate`), from the pick on. CARPE-ID's documented additions were tuned on a few targets
(TUNED_ON, "tuned"); the others are reported apart ("others"). The learned head's few parameters were set
looking at the whole suite, so for the head no target here is out of sample: videos we do not have are.

    python benchmarks/follow_suite.py [--workers 2]
    python benchmarks/follow_suite.py --only default --only "MOT only" --targets 'pets 1\\+19|tud 2'
    python benchmarks/follow_suite.py --variant "k 2.5:reid.threshold_k=2.5" --per-target all --json out/follow/results.json
    python benchmarks/follow_suite.py --markdown     # the summary as a Markdown table, for the README
    python benchmarks/follow_suite.py --perception extractor.backend=torch   # recorded with other perception
"""

from __future__ import annotations

import argparse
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
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

from tqdm import tqdm

from carpe.boxes import iou
from carpe.config import PAPER_REID, ConfigError, PipelineConfig, apply_overrides, section_overrides
from carpe.sources import open_source
from carpe.targets import TargetError, parse_target
from recorder.format import TOPIC_EMBEDDINGS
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
    "  without head learning gate (learn only what it trusts)": ["reid.head_trust=-1000"],
    "  without sure confirmation (both models agree: at once)": ["reid.sure_confirm_frames=3"],
    "  without head alone (re-ID before warm-up / above lambda_d)": ["reid.head_alone=false"],
    "  without head un-blocking (of a blacklisted ID)": ["reid.head_unblocks=false"],
    "without confirm_frames=3": ["reid.confirm_frames=1"],
    "without update_gate": ["reid.update_gate=0"],
    "without drop_gate": ["reid.drop_gate=0"],
    "without blacklist_gate": ["reid.blacklist_gate=0"],
    "without blacklist_min_cos": ["reid.blacklist_min_cos=-1"],
    "without clear_winner_gate": ["reid.clear_winner_gate=0"],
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

    def session(self, perception: Sequence[str] = ()) -> Path:
        """Where its recording is kept: out/follow/, or a folder named after non-default perception settings."""
        if not perception:
            return OUT / f"{self.video.parent.name}.mcap"
        folder = re.sub(r"[^A-Za-z0-9._=-]+", "_", ",".join(perception))
        return OUT / folder / f"{self.video.parent.name}.mcap"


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


@dataclass(frozen=True)
class Outcome:
    target: str
    variant: str
    result: EvalResult | None
    error: str | None = None  # why there is no result (an unresolvable pick, a bad variant)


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


def unambiguous_pick(ids: tuple[int, ...], path: Path) -> tuple[int, Box] | None:
    """The first frame (0-based) where one of the group's boxes overlaps nobody else's by IoU > PICK_MAX_IOU."""
    boxes = {i: load_mot_gt(path, [i]) for i in ids}
    others = load_mot_others(path, ids)
    for frame in sorted({f for per_id in boxes.values() for f in per_id}):
        for i in ids:  # the group's order breaks a tie within one frame
            box = boxes[i].get(frame)
            if box is not None and all(iou(box, other) <= PICK_MAX_IOU for other in others.get(frame, ())):
                return frame, box
    return None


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
        frame, (x1, y1, x2, y2) = pick
        spec = f"box:{x1:g},{y1:g},{x2 - x1:g},{y2 - y1:g}@{frame}"
        targets.append(Target(name, clip, ids, spec, visible / fps, fps, num_frames))
    return targets, notes


# --- recording -------------------------------------------------------------------------------------------


def perception_matches(path: Path, perception: Sequence[str] = ()) -> str | None:
    """None when the session at `path` can be reused, else why not."""
    try:
        recorded = Session(path).config
    except SessionError as error:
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


def ensure_session(clip: Clip, spec: str, perception: Sequence[str] = ()) -> Path:
    """The clip's recording (perception: `section.key=value` settings other than the defaults), made with the
    live pipeline unless a reusable one exists."""
    path = clip.session(perception)
    reason = perception_matches(path, perception) if path.exists() else "none yet"
    if reason is None:
        print(f"{clip.name}: reusing {path.relative_to(ROOT)}")
        return path
    print(f"{clip.name}: recording {path.relative_to(ROOT)} ({reason}) ...", end="", flush=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.stem}.recording.mcap")  # a killed run leaves no file that looks complete
    command = [sys.executable, "-m", "carpe.cli", "run", str(clip.video), "--target", spec]
    command += ["--record", str(temporary), "--overwrite", "--quiet"]
    for setting in [RECORD_ALL, *perception]:
        command += ["--set", setting]
    started = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        temporary.unlink(missing_ok=True)
        sys.exit(f"\n{' '.join(command)} failed ({done.returncode}):\n{done.stdout}{done.stderr}")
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
def _ground_truth(path: str, ids: tuple[int, ...]) -> tuple[dict[int, Box], dict[int, list[Box]]]:
    with warnings.catch_warnings():  # id clashes were reported when the targets were made
        warnings.simplefilter("ignore")
        return load_mot_gt(path, ids), load_mot_others(path, ids)


def run_job(job: Job) -> Outcome:
    """Replay one target through one variant and score it. Top-level, so that the pool can pickle it."""
    try:
        summary = Replay(_session(job.session), [*CURRENT_REID, *job.overrides], target=job.spec).run()
    except (TargetError, ReplayError, ConfigError) as error:
        return Outcome(job.target, job.variant, None, f"{type(error).__name__}: {error}")
    gt, others = _ground_truth(job.gt, job.ids)
    # Scored from the pick on: before it nobody had asked for this person, so those frames say nothing.
    pick = parse_target(job.spec).frame
    gt = {frame: box for frame, box in gt.items() if frame >= pick}
    decisions = [record for record in summary.decisions if record["frame"] >= pick]
    return Outcome(job.target, job.variant, evaluate(decisions, gt, job.fps, job.num_frames, others=others))


def follow_figures(
    perception: Sequence[str] = (), decision: Sequence[str] = (), workers: int = 2
) -> tuple[Summary, list[tuple[Target, EvalResult]]]:
    """The summary of one variant over every target: each clip recorded with `perception` settings, each target
    replayed with `decision` overrides of the current reid defaults (for benchmarks/pipeline_speed.py)."""
    targets, _ = all_targets()
    sessions = {
        clip.name: ensure_session(clip, next(t.spec for t in targets if t.clip == clip), perception) for clip in CLIPS
    }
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


def recovered_delays(result: EvalResult) -> list[float]:
    return [wait.frames / result.fps for wait in result.waits if wait.end is not None]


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
    headers = ["target", "set", "pick", "visible-correct %", "wrong-person %", "wrong %"]
    headers += ["delay mean s", "delay max s", "never recovered", "F1"]
    rows, errors = [], []
    for target in targets:
        outcome = outcomes[(target.name, variant)]
        row = [target.name, "tuned" if target.tuned else "other", target.spec]
        r = outcome.result
        if r is None:
            rows.append(row + ["error"] + ["-"] * 6)
            errors.append(f"  {target.name}: {outcome.error}")
            continue
        row += [cell(r.visible_correct_pct), cell(wrong_person_pct(r)), cell(r.wrong_pct_of_reported or 0.0)]
        row += [cell(r.reid_delay_mean_s, ".2f"), cell(r.reid_delay_max_s, ".2f"), str(r.unrecovered_waits)]
        rows.append(row + [cell(r.f1, ".3f")])
    return "\n".join([render(headers, rows, text_columns=3), *errors])  # errors below: they are long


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


def scored_results(
    variant: str, targets: list[Target], outcomes: dict[tuple[str, str], Outcome]
) -> list[tuple[Target, EvalResult]]:
    """The variant's (target, result) pairs, in target order, leaving out the targets that failed."""
    pairs = [(t, outcomes[(t.name, variant)].result) for t in targets]
    return [(t, r) for t, r in pairs if r is not None]


def summarise(scored: list[tuple[Target, EvalResult]], errors: list[str]) -> Summary:
    def mean_of(keep: Callable[[Target], bool]) -> float | None:
        return mean([r.visible_correct_pct or 0.0 for t, r in scored if keep(t)])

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
    )


def summary_table(summaries: dict[str, Summary], markdown: bool) -> str:
    headers = ["variant", "PETS pairs", "TUD", "all", "tuned", "others", "max wrong-person %"]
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


def checks(s: Summary, scored: list[tuple[Target, EvalResult]]) -> list[tuple[str, str]]:
    """The issue's bars for the default row: (PASS, FAIL or SKIP when nothing was measured, what)."""
    weak = [t.name for t, r in scored if wrong_person_pct(r) >= 2 or (r.visible_correct_pct or 0.0) < 50]
    weak += [f"{name} (error)" for name in s.errors]

    def verdict(value: float | None, passed: Callable[[float], bool]) -> str:
        return "SKIP" if value is None else "PASS" if passed(value) else "FAIL"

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
            verdict(s.delay_mean, lambda v: v <= 0.5),
            f"pooled re-ID delay mean <= 0.5 s: {cell(s.delay_mean, '.2f')}",
        ),
    ]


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
            {
                "target": t.name,
                "variant": outcome.variant,
                "overrides": variants[outcome.variant],
                "sequence": t.clip.name,
                "ids": list(t.ids),
                "spec": t.spec,
                "tuned": t.tuned,
                "error": outcome.error,
                **(outcome.result.to_dict() if outcome.result is not None else {}),
            }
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


def make_jobs(targets: list[Target], variants: dict[str, list[str]], sessions: dict[str, Path]) -> list[Job]:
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
    print(f"\nsummary: mean visible-correct % over {len(targets)} targets, wrong-person % of the frames reported")
    print(summary_table(summaries, args.markdown))
    if DEFAULT_ROW in summaries:
        print(f"\nchecks ({DEFAULT_ROW} row, over the targets run):")
        for verdict, text in checks(summaries[DEFAULT_ROW], scored_by_row[DEFAULT_ROW]):
            print(f"  {verdict}  {text}")
    if args.json is not None:
        write_json(args.json, targets, variants, outcomes)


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
    args = parser.parse_args()
    started = time.perf_counter()

    variants = choose_variants(args.variant, args.only)
    missing = [str(path) for clip in CLIPS for path in (clip.video, clip.gt) if not path.exists()]
    if missing:
        print(f"no data at {', '.join(missing)} (set CARPE_DATA)", file=sys.stderr)
        return 2
    everyone, notes = all_targets()
    print_targets(everyone, notes)
    targets = [t for t in everyone if args.targets is None or re.search(args.targets, t.name)]
    if not targets or not variants:
        print("nothing to run (check --targets / --only)", file=sys.stderr)
        return 2

    # Each recording follows its clip's first target whatever --targets says: the perception is the same.
    sessions = {
        clip.name: ensure_session(clip, next(t.spec for t in everyone if t.clip == clip), args.perception)
        for clip in CLIPS
        if any(t.clip == clip for t in targets)
    }
    recorded = time.perf_counter()
    jobs = make_jobs(targets, variants, sessions)
    outcomes = run_jobs(jobs, args.workers)
    replayed = time.perf_counter()

    report(args, targets, variants, outcomes)
    print(
        f"\nwall time {replayed - started:.1f} s: sessions {recorded - started:.1f} s, "
        f"{len(jobs)} replays {replayed - recorded:.1f} s on {args.workers} workers"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
