"""The replay layer's commands (`carpe replay`, `diff`, `report`, `sweep`, `eval`) and its option of `carpe run`
(`--gt`: score the run), as one `carpe.cli.Plugin`."""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click

from carpe.cli import Extension, Plugin, RunParts, comma_integers, extended, one_line_errors
from carpe.errors import UsageError


@dataclass(frozen=True)
class ReplayParts:
    """What the layers above replay add to one `carpe replay`."""

    adapter_factory: Any = None  # pipeline -> online adapter (`--adapt`, from the adapt layer)


@click.command()
@click.argument("session", type=click.Path(dir_okay=False))
@click.option("--out", "out_path", type=click.Path(dir_okay=False), help="Write the replayed session here.")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="The variant as a full config (TOML).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Change a value of the recorded config.")
@click.option(
    "--from-stage",
    type=click.Choice(["detector", "tracker", "extractor", "decision"]),
    help="Recompute from this stage even if the variant does not need it.",
)
@click.option(
    "--verify", is_flag=True, help="Compare with the recorded decisions: OK, or the first frame that differs."
)
@click.option("--max-frames", type=int, default=None, help="Stop after this many frames (of the range).")
@click.option("--start", type=int, default=None, help="First frame to replay (from the state snapshot before it).")
@click.option("--end", type=int, default=None, help="Stop before this frame (exclusive, as --max-frames counts).")
@click.option(
    "--target",
    "target_text",
    default=None,
    help="Follow someone else than the recorded target (a --target spec of `carpe run`), from the embeddings.",
)
@click.option("--quiet", is_flag=True, help="No progress bar.")
@one_line_errors
def replay(
    session, out_path, config_path, overrides, from_stage, verify, max_frames, start, end, target_text, quiet, **extra
):
    """Replay SESSION through a variant, from the earliest stage the variant changes.

    A session recorded with `carpe run --adapt` replays with its recorded weight swaps; --adapt trains anew.
    --start/--end replay the frames START <= index < END, exactly as a full replay decides them. A split
    session (SESSION_000.mcap, SESSION_001.mcap, ...) replays as one: name its first part or its stem."""
    from replay.engine import Replay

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
    click.echo(job.describe())
    summary = job.run(out_path, verify=verify, progress=not quiet, max_frames=max_frames)
    with_target = sum(record["target_id"] is not None for record in summary.decisions)
    events = ", ".join(f"{k} {v}" for k, v in sorted(summary.events.items()) if k) or "none"
    click.echo(f"{summary.frames} frames, target in {with_target}; events: {events}")
    if summary.swaps:
        from carpe.swap import describe_swaps

        click.echo(f"adaptation: {describe_swaps(summary.swaps, 'applied at')}")
    elif parts.adapter_factory is not None:
        click.echo("adaptation: no weight swap (too few trusted crops for a round)")
    if summary.incomplete_frames:
        click.echo(f"skipped {len(summary.incomplete_frames)} incomplete frame(s): {summary.incomplete_frames[:10]}")
    if summary.out is not None:
        click.echo(f"wrote {summary.out}")
    if verify:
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
        )
        click.echo(f"  recorded: {json.dumps(first['recorded'])}")
        click.echo(f"  replayed: {json.dumps(first['replayed'])}")
        sys.exit(1)


@click.command()
@click.argument("a", type=click.Path(dir_okay=False))
@click.argument("b", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON (every differing event).")
@one_line_errors
def diff(a, b, as_json):
    """How two sessions of one recording decide differently: agreement, first divergence, identity events."""
    from recorder.session import Session
    from replay.diff import diff_sessions

    result = diff_sessions(Session(a), Session(b))
    click.echo(json.dumps(result.to_dict(), indent=2) if as_json else result.describe())


@click.command()
@click.argument("session", type=click.Path(dir_okay=False))
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="The HTML page to write.")
@click.option("--gt", "gt_path", type=click.Path(exists=True, dir_okay=False), help="MOT gt.txt.")
@click.option("--target-ids", default=None, help="With --gt: gt ids of the target person.")
@click.option("--gt-boxes", type=click.Path(exists=True, dir_okay=False), help="One line per frame: frame x y w h.")
@click.option("--vs", "other", type=click.Path(dir_okay=False), help="A second session to show side by side.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@one_line_errors
def report(session, out_path, gt_path, target_ids, gt_boxes, other, quiet):
    """One self-contained HTML page: distance and lambda_d over time, target timeline, delays, crops, metrics."""
    from replay.report import write_report

    ids = comma_integers(target_ids, "--target-ids")
    if gt_path and not ids:
        raise UsageError("--gt needs --target-ids (the gt ids of the target person)")
    path = write_report(session, out_path, gt=gt_path, target_ids=ids, gt_boxes=gt_boxes, vs=other, progress=not quiet)
    click.echo(f"wrote {path}")


@click.command()
@click.argument("sessions", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--grid", "grid_path", type=click.Path(exists=True, dir_okay=False), required=True, help="GRID.toml.")
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="results.csv to write.")
@click.option("--workers", type=int, default=1, show_default=True, help="Worker processes (or Ray CPUs).")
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
def sweep(sessions, grid_path, out_path, workers, ray_address, sort_by, ascending, quiet):
    """Every variant of GRID.toml over every SESSION, each replayed from its earliest changed stage.

    GRID.toml: a [grid] table of config keys and value lists (their product), optional [[variant]]
    tables, optional [gt."SESSION.mcap"] file + target_ids for the ground-truth figures (see README)."""
    from replay.sweep import check_metric, format_results, load_grid, run_sweep, write_csv

    check_metric(sort_by)
    grid = load_grid(grid_path)
    rows = run_sweep(list(sessions), grid, workers=workers, ray_address=ray_address, progress=not quiet)
    write_csv(rows, out_path)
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


@click.command("eval")
@click.argument("decisions", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--gt", "gt_path", type=click.Path(exists=True, dir_okay=False), help="MOT gt.txt.")
@click.option("--target-ids", default=None, help="With --gt: gt ids of the target person (several = one person).")
@click.option("--gt-boxes", type=click.Path(exists=True, dir_okay=False), help="One line per frame: frame x y w h.")
@click.option("--fps", type=float, default=None, help="Frame rate for delays (default: from the stamps).")
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
@one_line_errors
def eval_(decisions, gt_path, target_ids, gt_boxes, fps, as_json):
    """Score decision files or recorded sessions (.mcap) against ground truth, side by side."""
    from carpe.decisions_io import read_decisions
    from recorder.session import Session
    from replay.metrics import evaluate, format_table

    gt = load_ground_truth(gt_path, target_ids, gt_boxes)
    if gt is None:
        raise UsageError("give --gt with --target-ids, or --gt-boxes")
    results = {}
    for path in decisions:
        if path.lower().endswith(".mcap"):
            session = Session(path)
            records, rate = session.decision_records(), fps or session.fps
        else:
            records = read_decisions(path)
            rate = fps or _fps_from_stamps(records)
        results[Path(path).name] = evaluate(records, gt.boxes, rate, len(records), others=gt.others)
    if as_json:
        click.echo(json.dumps({name: result.to_dict() for name, result in results.items()}, indent=2))
    else:
        click.echo(format_table(results))


def _fps_from_stamps(records: list[dict]) -> float:
    if len(records) < 2 or records[-1]["stamp_ns"] <= records[0]["stamp_ns"]:
        raise UsageError("cannot tell the frame rate from the stamps: pass --fps")
    frames = records[-1]["frame"] - records[0]["frame"]
    return frames * 1e9 / (records[-1]["stamp_ns"] - records[0]["stamp_ns"])


# -- carpe run --gt: score the run ----------------------------------------------------------------------------

_RUN_OPTIONS = (
    click.Option(
        ["--gt", "gt_path"], type=click.Path(exists=True, dir_okay=False), help="MOT gt.txt to score the run against."
    ),
    click.Option(["--target-ids"], default=None, help="With --gt: the gt ids that are the target person, e.g. 1,19."),
    click.Option(
        ["--gt-boxes"], type=click.Path(exists=True, dir_okay=False), help="Per-frame target boxes to score against."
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
        click.echo(format_table(results))

    return dataclasses.replace(parts, with_baseline=True, after=(*parts.after, score))


PLUGIN = Plugin(
    commands=(replay, diff, report, sweep, eval_),
    extensions=(Extension("run", _RUN_OPTIONS, _apply_run_options),),
)
