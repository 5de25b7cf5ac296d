"""The replay layer's commands (`carpe replay`, `diff`, `report`, `sweep`, `eval`) and its option of `carpe run`
(`--gt`: score the run), as one `carpe.cli.Plugin`."""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import click

from carpe.cli import Extension, Plugin, RunParts, comma_integers, extended, one_line_errors
from carpe.errors import EXIT_DIFFERS, EXIT_NOTHING, EXIT_OK, InputError, OutputError, UsageError

GT_HELP = "MOT gt.txt (frame,id,x,y,w,h,...): its frames count from 1, read as frame - 1 (carpe counts from 0)."
TARGET_IDS_HELP = (
    "With --gt: the gt ids of the target person (column 2 of the gt file; several = one person who came back "
    "under a new id, e.g. 1,19)."
)
HINTED_IDS_HELP = TARGET_IDS_HELP + " Left out, the error names the gt id the first reported box is on."
GT_BOXES_HELP = "One line per frame: frame x y w h (frames from 0, as in the decisions)."
FORCE_GT_HELP = (
    "Score against a gt that is not of this video as far as carpe can tell: another image size or frame count "
    "(its seqinfo.ini), decisions past its last frame, boxes outside its images."
)
OVERWRITE_HELP = "Replace an existing --out (never an input)."


@dataclass(frozen=True)
class ReplayParts:
    """What the layers above replay add to one `carpe replay`."""

    adapter_factory: Any = None  # pipeline -> online adapter (`--adapt`, from the adapt layer)


def check_new_output(path: str | Path | None, option: str, overwrite: bool, inputs: Iterable[Any] = ()) -> None:
    """Before any work: `path` (the output of `option`) can be written, by carpe.files.check_output's one rule,
    and is none of the command's `inputs` (an --overwrite would destroy what the command reads)."""
    from carpe.files import check_output

    if path is None:
        return
    check_output(path, option, overwrite)
    for given in inputs:
        if given is not None and Path(given).resolve() == Path(path).resolve():
            raise OutputError(f"{option} {path}: the same file as the input {given}; choose another name")


def warn(text: str) -> None:
    """A warning: on stderr, so that stdout holds the results only (a --json reader parses it whole)."""
    if text:
        click.echo(text, err=True)


@click.command()
@click.argument("session", type=click.Path(dir_okay=False))
@click.option(
    "--out", "out_path", type=click.Path(dir_okay=False), help="Write the replayed session here (a new file)."
)
@click.option("--overwrite", is_flag=True, help=OVERWRITE_HELP)
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="The variant as a full config (TOML).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Change a value of the recorded config.")
@click.option(
    "--from-stage",
    type=click.Choice(["detector", "tracker", "extractor", "decision"]),
    help="Recompute from this stage even if the variant does not need it.",
)
@click.option(
    "--verify", is_flag=True, help="Compare with the recorded decisions: OK, or the first frame that differs (exit 4)."
)
@click.option(
    "--max-frames", type=click.IntRange(min=1), default=None, help="Stop after this many frames (of the range)."
)
@click.option(
    "--start",
    type=int,
    default=None,
    help="First frame to replay (frames count from 0; from the state snapshot before it).",
)
@click.option("--end", type=int, default=None, help="Stop before this frame (exclusive, as --max-frames counts).")
@click.option(
    "--target",
    "target_text",
    default=None,
    help="Follow someone else than the recorded target (a --target spec of `carpe run`), from the embeddings.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the summary (and the verify result) as one JSON object.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@one_line_errors
def replay(
    session,
    out_path,
    overwrite,
    config_path,
    overrides,
    from_stage,
    verify,
    max_frames,
    start,
    end,
    target_text,
    as_json,
    quiet,
    **extra,
):
    """Replay SESSION through a variant, from the earliest stage the variant changes.

    A session recorded with `carpe run --adapt` replays with its recorded weight swaps; --adapt trains anew.
    --start/--end replay the frames START <= index < END, exactly as a full replay decides them. A split
    session (SESSION_000.mcap, SESSION_001.mcap, ...) replays as one: name its first part or its stem.

    \b
    Exit status: 0 done (and --verify OK); 1 refused or failed; 3 nothing to trust: no frame replayed, or
    (without --verify) the target was never picked; 4 --verify found a difference."""
    from replay.engine import Replay

    check_new_output(out_path, "--out", overwrite, [session])
    parts = extended("replay", extra, ReplayParts())
    job = Replay(
        session,
        list(overrides),
        config_path,
        from_stage,
        adapter_factory=parts.adapter_factory,
        target=target_text,
        start=start,
        end=end,
    )
    if verify and job.target_changed:
        raise UsageError(
            "--verify compares with the recorded decisions, which follow the recorded target: drop --target"
        )
    if not as_json:
        click.echo(job.describe(with_warning=False))
    warn(job.cpu_warning())
    summary = job.run(out_path, verify=verify, progress=not quiet, max_frames=max_frames, overwrite=overwrite)
    if as_json:
        click.echo(json.dumps({**summary.to_dict(verify), "plan": job.describe(with_warning=False)}))
    else:
        _echo_summary(summary, parts, verify)
    warn(summary.warning())
    status = replay_status(summary, verify)
    if status != EXIT_OK:
        sys.exit(status)


def replay_status(summary, verify: bool) -> int:
    """The exit status of a replay: nothing replayed is nothing to trust (3); a verify that found a difference is
    4; without --verify, a target never picked is nothing to trust either (with --verify the comparison is the
    result asked for, and it holds)."""
    if summary.frames == 0:
        return EXIT_NOTHING
    if verify:
        return EXIT_OK if summary.verified else EXIT_DIFFERS
    return EXIT_NOTHING if summary.unpicked else EXIT_OK


def _echo_summary(summary, parts: ReplayParts, verify: bool) -> None:
    with_target = sum(record["target_id"] is not None for record in summary.decisions)
    events = ", ".join(f"{k} {v}" for k, v in sorted(summary.events.items()) if k) or "none"
    click.echo(f"{summary.frames} frames, target in {with_target}; events: {events}")
    if summary.swaps:
        from carpe.swap import describe_swaps

        click.echo(f"adaptation: {describe_swaps(summary.swaps, 'applied at')}")
    elif parts.adapter_factory is not None:
        click.echo("adaptation: no weight swap (too few trusted crops for a round)")
    if summary.incomplete_frames:
        warn(f"skipped {len(summary.incomplete_frames)} incomplete frame(s): {summary.incomplete_frames[:10]}")
    if summary.out is not None:
        click.echo(f"wrote {summary.out}")
    if verify:
        _echo_verify(summary)


def _echo_verify(summary) -> None:
    if summary.frames == 0:
        click.echo("verify: nothing compared (0 frames replayed)")
        return
    if summary.verified:
        click.echo(f"verify: OK ({summary.frames} frames decided exactly as recorded)")
        return
    first = summary.first_difference
    click.echo(
        f"verify: DIFFERS in {summary.differing_frames} of {summary.frames} frames; first at frame {first['frame']}"
        + (
            f" (expected where embeddings are recomputed on another CPU: {summary.other_cpu})"
            if summary.other_cpu
            else ""
        )
        + (
            f" (expected: the embeddings were recomputed from the recorded {summary.lossy_frames} frames, which are "
            "lossy and cannot reproduce the embeddings of the camera's pixels exactly; a decision-stage replay is exact)"
            if summary.lossy_frames
            else ""
        )
    )
    click.echo(f"  recorded: {json.dumps(first['recorded'])}")
    click.echo(f"  replayed: {json.dumps(first['replayed'])}")


@click.command()
@click.argument("a", type=click.Path(dir_okay=False))
@click.argument("b", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON (every differing event).")
@click.option(
    "--force", is_flag=True, help="Compare sessions of different recordings (another source, image size or length)."
)
@one_line_errors
def diff(a, b, as_json, force):
    """How two sessions of one recording decide differently: agreement, first divergence, identity events.

    Exit status 3 when they have no frame in common (nothing compared)."""
    from recorder.session import Session
    from replay.diff import diff_sessions, recording_mismatch

    first, second = Session(a), Session(b)
    why = None if force else recording_mismatch(first, second)
    if why:
        raise UsageError(f"{a} and {b} are not sessions of one recording: {why} (pass --force to compare them)")
    result = diff_sessions(first, second)
    click.echo(json.dumps(result.to_dict(), indent=2) if as_json else result.describe())
    if result.frames == 0:
        warn("WARNING: the sessions have no frame in common: nothing was compared")
        sys.exit(EXIT_NOTHING)


@click.command()
@click.argument("session", type=click.Path(dir_okay=False))
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="The HTML page to write.")
@click.option("--overwrite", is_flag=True, help=OVERWRITE_HELP)
@click.option("--gt", "gt_path", type=click.Path(exists=True, dir_okay=False), help=GT_HELP)
@click.option("--target-ids", default=None, help=HINTED_IDS_HELP)
@click.option("--gt-boxes", type=click.Path(exists=True, dir_okay=False), help=GT_BOXES_HELP)
@click.option("--force", is_flag=True, help=f"{FORCE_GT_HELP} Or show a --vs session of another recording.")
@click.option("--vs", "other", type=click.Path(dir_okay=False), help="A second session to show side by side.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@one_line_errors
def report(session, out_path, overwrite, gt_path, target_ids, gt_boxes, force, other, quiet):
    """One self-contained HTML page: distance and lambda_d over time, target timeline, delays, crops, metrics."""
    check_new_output(out_path, "--out", overwrite, [session, other])  # before matplotlib loads
    from replay.report import write_report

    ids = comma_integers(target_ids, "--target-ids")
    if gt_path and not ids:
        raise UsageError(target_ids_hint(gt_path, [session]))
    path = write_report(
        session,
        out_path,
        gt=gt_path,
        target_ids=ids,
        gt_boxes=gt_boxes,
        vs=other,
        progress=not quiet,
        overwrite=overwrite,
        force=force,
    )
    click.echo(f"wrote {path}")


@click.command()
@click.argument("sessions", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--grid", "grid_path", type=click.Path(exists=True, dir_okay=False), required=True, help="GRID.toml.")
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="results.csv to write.")
@click.option("--overwrite", is_flag=True, help=OVERWRITE_HELP)
@click.option(
    "--workers", type=click.IntRange(min=1), default=1, show_default=True, help="Worker processes (or Ray CPUs)."
)
@click.option(
    "--ray",
    "ray_address",
    is_flag=False,
    flag_value="local",
    default=None,
    help="Run on Ray: --ray starts a local instance, --ray ADDRESS joins a cluster.",
)
@click.option("--sort", "sort_by", default="visible_correct_pct", show_default=True, help="Metric to sort by.")
@click.option("--ascending", is_flag=True, help="Smallest first.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@one_line_errors
def sweep(sessions, grid_path, out_path, overwrite, workers, ray_address, sort_by, ascending, quiet):
    """Every variant of GRID.toml over every SESSION, each replayed from its earliest changed stage.

    GRID.toml: a [grid] table of config keys and value lists (their product), optional [[variant]]
    tables, optional [gt."SESSION.mcap"] file + target_ids for the ground-truth figures (see README)."""
    from replay.sweep import check_metric, format_results, load_grid, run_sweep, write_csv

    check_metric(sort_by)
    check_new_output(out_path, "--out", overwrite, [*sessions, grid_path])
    grid = load_grid(grid_path)
    rows = run_sweep(list(sessions), grid, workers=workers, ray_address=ray_address, progress=not quiet)
    write_csv(rows, out_path, overwrite=overwrite)
    click.echo(format_results(rows, sort=sort_by, descending=not ascending), nl=False)
    click.echo(f"wrote {out_path} ({len(rows)} rows)")


def load_ground_truth(gt_path: str | None, target_ids: str | None, gt_boxes: str | None):
    """The `GroundTruth` of the --gt / --target-ids / --gt-boxes options, or None without them."""
    from replay.groundtruth import GroundTruth

    if gt_path and gt_boxes:
        raise UsageError("give --gt or --gt-boxes, not both")
    if gt_path:
        ids = comma_integers(target_ids, "--target-ids")
        if not ids:
            raise UsageError("--gt needs --target-ids (the gt ids of the target person, e.g. 1,19)")
        return GroundTruth.from_mot(gt_path, ids)
    if gt_boxes:
        return GroundTruth.from_boxes(gt_boxes)
    return None


def target_ids_hint(gt_path: str, inputs: Iterable[str]) -> str:
    """The error of --gt without --target-ids, naming the gt id the first input's first reported box is on."""
    from replay.groundtruth import ids_on

    text = "--gt needs --target-ids: the gt ids of the target person (column 2 of the gt file, e.g. 1,19)"
    path = next(iter(inputs))
    records = read_scored(path, None, need_rate=False).records
    first = next((record for record in records if record["box"] is not None), None)
    if first is None:
        return text
    found = ids_on(gt_path, first["frame"], first["box"])
    if not found:
        return text + f"; no gt box of frame {first['frame']} is where {Path(path).name} first reports its target"
    track_id, overlap = found[0]
    return text + (
        f"; {Path(path).name} first reports its target at frame {first['frame']} on gt id {track_id} "
        f"(IoU {overlap:.2f}): --target-ids {track_id}, and the ids that person has later"
    )


class Scored(NamedTuple):
    """What `read_scored` reads: the decision records, the frame rate, the session's carpe.session metadata and the
    opened session itself (both None for a decisions file)."""

    records: list[dict]
    rate: float
    source: dict | None
    session: Any = None


def read_scored(path: str, fps: float | None, need_rate: bool = True) -> Scored:
    """The decisions of a decisions file or of a recorded session (.mcap), with their frame rate."""
    from carpe.decisions_io import read_decisions
    from recorder.session import Session

    if path.lower().endswith(".mcap"):
        session = Session(path)
        return Scored(session.decision_records(), fps or session.fps, dict(session.session), session)
    try:
        records = read_decisions(path)
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a decisions file (not text: a JSON object per line)") from None
    if not records:
        return Scored(records, 0.0, None)
    return Scored(records, fps or (_fps_from_stamps(records) if need_rate else 0.0), None)


@click.command("eval")
@click.argument("decisions", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--gt", "gt_path", type=click.Path(exists=True, dir_okay=False), help=GT_HELP)
@click.option("--target-ids", default=None, help=HINTED_IDS_HELP)
@click.option("--gt-boxes", type=click.Path(exists=True, dir_okay=False), help=GT_BOXES_HELP)
@click.option(
    "--fps",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Frame rate for delays (default: from the stamps).",
)
@click.option("--force", is_flag=True, help=FORCE_GT_HELP)
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
@one_line_errors
def eval_(decisions, gt_path, target_ids, gt_boxes, fps, force, as_json):
    """Score decision files or recorded sessions (.mcap) against ground truth, side by side."""
    from replay.metrics import evaluate, format_table

    if gt_path and not gt_boxes and not comma_integers(target_ids, "--target-ids"):
        raise UsageError(target_ids_hint(gt_path, decisions))
    gt = load_ground_truth(gt_path, target_ids, gt_boxes)
    if gt is None:
        raise UsageError("give --gt with --target-ids, or --gt-boxes")
    results = {}
    for path, name in zip(decisions, _names(decisions), strict=True):
        records, rate, source, session = read_scored(path, fps)
        if not records:
            raise InputError(f"{path}: no decision in it: nothing to score")
        if not force:
            check_belongs(gt, records, source, path)
        # a session knows the tracks it decided among and the detections the tracker was given
        tracks, detections = (None, None) if session is None else session.bound_boxes()
        results[name] = evaluate(
            records, gt.boxes, rate, len(records), others=gt.others, tracks=tracks, detections=detections
        )
    if as_json:
        click.echo(json.dumps({name: result.to_dict() for name, result in results.items()}, indent=2))
    else:
        click.echo(format_table(results))


def check_belongs(gt, records: list[dict], source: dict | None, path: str) -> None:
    """A UsageError when the gt is not of the video `records` were decided on (replay.groundtruth.mismatch)."""
    from replay.groundtruth import mismatch

    why = mismatch(gt, records, source)
    if why:
        raise UsageError(
            f"{Path(path).name} is not of the video the gt annotates ({gt.description}): {why} "
            "(pass --force to score it anyway)"
        )


def _names(paths: Iterable[str]) -> list[str]:
    """Each input's column: its file name, or the path as given where two inputs share a name."""
    paths = list(paths)
    names = [Path(path).name for path in paths]
    return [name if names.count(name) == 1 else path for name, path in zip(names, paths, strict=True)]


def _fps_from_stamps(records: list[dict]) -> float:
    if len(records) < 2 or records[-1]["stamp_ns"] <= records[0]["stamp_ns"]:
        raise UsageError("cannot tell the frame rate from the stamps: pass --fps")
    frames = records[-1]["frame"] - records[0]["frame"]
    return frames * 1e9 / (records[-1]["stamp_ns"] - records[0]["stamp_ns"])


# -- carpe run --gt: score the run ----------------------------------------------------------------------------

_RUN_OPTIONS = (
    click.Option(
        ["--gt", "gt_path"], type=click.Path(exists=True, dir_okay=False), help=f"Score the run against it. {GT_HELP}"
    ),
    click.Option(["--target-ids"], default=None, help=TARGET_IDS_HELP),
    click.Option(
        ["--gt-boxes"],
        type=click.Path(exists=True, dir_okay=False),
        help=f"Score the run against them. {GT_BOXES_HELP}",
    ),
)


def _apply_run_options(values: Mapping[str, Any], parts: RunParts) -> RunParts:
    gt = load_ground_truth(values["gt_path"], values["target_ids"], values["gt_boxes"])  # before the run
    if gt is None:
        return parts

    def score(summary) -> None:
        from replay.metrics import evaluate, format_table

        results = {"CARPE-ID": evaluate(summary.decisions, gt.boxes, summary.fps, summary.frames, others=gt.others)}
        if summary.baseline is not None:
            results["MOT only"] = evaluate(summary.baseline, gt.boxes, summary.fps, summary.frames, others=gt.others)
        click.echo(format_table(results), err=bool(values.get("as_json")))  # with --json, stdout is the JSON alone

    return dataclasses.replace(parts, with_baseline=True, after=(*parts.after, score))


PLUGIN = Plugin(
    commands=(replay, diff, report, sweep, eval_),
    extensions=(Extension("run", _RUN_OPTIONS, _apply_run_options),),
)
