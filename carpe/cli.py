"""The one entry point, `carpe`. Thin: parse, build, call; the work is in the packages."""

from __future__ import annotations

import functools
import json
import os
import sys
from pathlib import Path

import click

from carpe import __version__


class CarpeError(click.ClickException):
    """A user-facing error: printed as `Error: ...`, exit status 1, no traceback."""


def _fail_cleanly(function):
    """Turn the project's own error types into clear CLI errors."""
    import functools

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        from carpe.config import ConfigError
        from carpe.models import ModelError
        from carpe.sources import SourceError
        from carpe.targets import TargetError
        from recorder.recover import RecoverError
        from recorder.session import SessionError
        from recorder.writer import RecorderError
        from replay.engine import ReplayError
        from replay.sweep import SweepError

        try:
            return function(*args, **kwargs)
        except (
            ConfigError,
            ModelError,
            SourceError,
            TargetError,
            RecorderError,
            RecoverError,
            SessionError,
            ReplayError,
            SweepError,
            ValueError,
            OSError,
        ) as error:
            if os.environ.get("CARPE_DEBUG"):
                raise  # the full traceback, for bug reports
            raise CarpeError(str(error)) from error

    return wrapper


def _adapt_options(command):
    """The options of an online adaptation (`carpe run --adapt`, `carpe replay --adapt`), as one `adapt` dict."""
    options = [
        click.option(
            "--adapt-every", type=int, default=100, show_default=True, help="With --adapt: frames between rounds."
        ),
        click.option("--adapt-steps", type=int, default=20, show_default=True, help="With --adapt: steps per round."),
        click.option(
            "--adapt-rounds",
            type=int,
            default=0,
            show_default=True,
            help="With --adapt: at most this many rounds (0: no limit).",
        ),
        click.option(
            "--adapt-train-blocks",
            type=click.Choice(["last", "all"]),
            default="last",
            show_default=True,
            help="With --adapt: the OSNet blocks trained.",
        ),
        click.option(
            "--adapt-recalibrate/--adapt-no-recalibrate",
            default=True,
            show_default=True,
            help="With --adapt: re-estimate the re-identifier's statistics at each swap.",
        ),
    ]
    names = ("adapt_every", "adapt_steps", "adapt_rounds", "adapt_train_blocks", "adapt_recalibrate")

    @functools.wraps(command)
    def wrapper(*args, **kwargs):
        kwargs["adapt"] = {name.removeprefix("adapt_"): kwargs.pop(name) for name in names}
        return command(*args, **kwargs)

    for option in reversed(options):
        wrapper = option(wrapper)
    return wrapper


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="carpe")
def main() -> None:
    """carpe: follow one person through a crowd (CARPE-ID re-identification with face fusion).

    Errors are printed in one line; set CARPE_DEBUG=1 for the full traceback.
    """


# -- run ------------------------------------------------------------------------------------------


@main.command()
@click.argument("source")
@click.option(
    "--target",
    "target_text",
    default="auto",
    show_default=True,
    help="Whom to follow: a MOT ID, auto, face:NAME or box:X,Y,W,H@FRAME.",
)
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="Pipeline config (TOML).")
@click.option(
    "--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override a config value, e.g. reid.threshold_k=2.5."
)
@click.option(
    "--gallery", type=click.Path(dir_okay=False), help="Face gallery from `carpe faces enroll` (enables faces)."
)
@click.option(
    "--decisions", "decisions_path", type=click.Path(dir_okay=False), help="Write one JSON decision per frame."
)
@click.option(
    "--baseline-decisions",
    "baseline_path",
    type=click.Path(dir_okay=False),
    help="Also write the 'MOT only' decisions (no re-ID layer) of the same run.",
)
@click.option("--video", "video_path", type=click.Path(dir_okay=False), help="Write an annotated MP4.")
@click.option("--max-frames", type=int, default=None, help="Stop after this many frames.")
@click.option("--fps", type=float, default=None, help="Frame rate, when the source does not declare one.")
@click.option(
    "--gt", "gt_path", type=click.Path(exists=True, dir_okay=False), help="MOT gt.txt to score the run against."
)
@click.option("--target-ids", default=None, help="With --gt: the gt ids that are the target person, e.g. 1,19.")
@click.option(
    "--gt-boxes", type=click.Path(exists=True, dir_okay=False), help="Per-frame target boxes to score against."
)
@click.option(
    "--record",
    "record_path",
    type=click.Path(dir_okay=False),
    help="Record the session to this MCAP file (options: the [record] config section, see `carpe config`).",
)
@click.option("--overwrite", is_flag=True, help="With --record: replace an existing file.")
@click.option("--attach-models", is_flag=True, help="With --record: attach the weights files used to the session.")
@click.option("--topic", default=None, help="For a ROS 2 bag SOURCE: the image topic (default: its only one).")
@click.option(
    "--camera-key", default=None, help="For a LeRobot dataset SOURCE: the image feature (default: its only one)."
)
@click.option(
    "--episode", type=int, default=None, help="For a LeRobot dataset SOURCE: the episode (default: its only one)."
)
@click.option("--adapt", "adapt_online", is_flag=True, help="Fine-tune the extractor online, in a background process.")
@_adapt_options
@click.option("--quiet", is_flag=True, help="No progress bar.")
@_fail_cleanly
def run(
    source,
    target_text,
    config_path,
    overrides,
    gallery,
    decisions_path,
    baseline_path,
    video_path,
    max_frames,
    fps,
    gt_path,
    target_ids,
    gt_boxes,
    record_path,
    overwrite,
    attach_models,
    topic,
    camera_key,
    episode,
    adapt_online,
    adapt,
    quiet,
):
    """Run the live pipeline on SOURCE: a video file, an image-sequence folder, a camera index, a ROS 2 bag (.mcap)
    or a LeRobot dataset folder (one holding meta/info.json)."""
    from carpe.runner import run_pipeline

    ground_truth = _load_ground_truth(gt_path, target_ids, gt_boxes)
    recorder_factory = None
    if record_path:
        from recorder.writer import recorder_factory as make_factory

        recorder_factory = make_factory(Path(record_path), target_text, overwrite, attach_models)
    summary = run_pipeline(
        source_spec=_open_source(source, topic, fps, camera_key, episode),
        target_text=target_text,
        config_path=config_path,
        overrides=list(overrides) + ([f"faces.gallery={gallery}"] if gallery else []),
        decisions_path=decisions_path,
        baseline_path=baseline_path,
        video_path=video_path,
        max_frames=max_frames,
        fps=fps,
        progress=not quiet,
        with_baseline=bool(baseline_path or ground_truth is not None),
        recorder_factory=recorder_factory,
        adapter_factory=_adapter_factory("background", adapt) if adapt_online else None,
    )
    click.echo(summary.describe())
    if summary.interrupted:
        sys.exit(143 if summary.stopped_by == "SIGTERM" else 130)  # the shell's codes for SIGTERM / SIGINT
    if ground_truth is not None:
        from replay.metrics import evaluate, format_table

        gt, others = ground_truth
        results = {"CARPE-ID": evaluate(summary.decisions, gt, summary.fps, summary.frames, others=others)}
        if summary.baseline is not None:
            results["MOT only"] = evaluate(summary.baseline, gt, summary.fps, summary.frames, others=others)
        click.echo(format_table(results))


def _adapter_factory(kind: str, adapt: dict):
    """pipeline -> the online adapter of `carpe run --adapt` ("background") or `carpe replay --adapt` ("sync")."""
    import dataclasses

    from adapt.online import BackgroundAdapter, OnlineConfig, SyncAdapter

    train = dataclasses.replace(OnlineConfig().train, train_blocks=adapt["train_blocks"])
    config = OnlineConfig(  # checked now, before any model loads
        every_frames=adapt["every"],
        steps=adapt["steps"],
        max_rounds=adapt["rounds"],
        train=train,
        recalibrate=adapt["recalibrate"],
    )
    adapter = BackgroundAdapter if kind == "background" else SyncAdapter
    return lambda pipeline: adapter(config, pipeline)


def _open_source(
    spec: str, topic: str | None, fps: float | None, camera_key: str | None = None, episode: int | None = None
):
    """A ROS 2 bag for a .mcap path, a LeRobot dataset for a folder holding meta/info.json, else whatever
    `carpe.sources.open_source` makes of the spec."""
    lerobot = Path(spec, "meta", "info.json").is_file()
    if (camera_key is not None or episode is not None) and not lerobot:
        raise CarpeError("--camera-key and --episode are for LeRobot dataset sources (a folder with meta/info.json)")
    if spec.lower().endswith(".mcap"):
        from recorder.ros2 import Ros2BagSource

        return Ros2BagSource(spec, topic=topic, fps=fps)
    if topic is not None:
        raise CarpeError("--topic is for ROS 2 bag sources (.mcap)")
    if lerobot:
        from recorder.lerobot import LeRobotSource

        return LeRobotSource(spec, camera_key=camera_key, episode=episode, fps=fps)
    return spec


# -- sessions -------------------------------------------------------------------------------------


@main.command()
@click.argument("session", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON (with the full config).")
@_fail_cleanly
def info(session, as_json):
    """What a recorded SESSION holds: source, duration, frames, channels, target summary, models, config."""
    from recorder.session import Session
    from replay.info import format_info, session_info

    summary = session_info(Session(session))
    click.echo(json.dumps(summary, indent=2) if as_json else format_info(summary))


@main.command()
@click.argument("broken", type=click.Path(dir_okay=False))
@click.argument("fixed", type=click.Path(dir_okay=False))
@click.option("--quiet", is_flag=True, help="No progress bar.")
@_fail_cleanly
def recover(broken, fixed, quiet):
    """Rebuild a valid, indexed FIXED session from a BROKEN one (killed recorder, full disk): every complete chunk."""
    from recorder.recover import recover as rebuild

    report = rebuild(broken, fixed, progress=not quiet)
    click.echo(report.describe())


@main.command()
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
@click.option("--max-frames", type=int, default=None, help="Stop after this many frames.")
@click.option(
    "--target",
    "target_text",
    default=None,
    help="Follow someone else than the recorded target (a --target spec of `carpe run`), from the embeddings.",
)
@click.option(
    "--adapt",
    "adapt_online",
    is_flag=True,
    help="Re-run online adaptation in the loop (deterministic) instead of applying the recorded weight swaps.",
)
@_adapt_options
@click.option("--quiet", is_flag=True, help="No progress bar.")
@_fail_cleanly
def replay(
    session,
    out_path,
    config_path,
    overrides,
    from_stage,
    verify,
    max_frames,
    target_text,
    adapt_online,
    adapt,
    quiet,
):
    """Replay SESSION through a variant, from the earliest stage the variant changes.

    A session recorded with `carpe run --adapt` replays with its recorded weight swaps; --adapt trains anew."""
    from replay.engine import Replay

    adapter_factory = _adapter_factory("sync", adapt) if adapt_online else None
    job = Replay(session, list(overrides), config_path, from_stage, adapter_factory=adapter_factory, target=target_text)
    if verify and job.target_changed:
        raise CarpeError(
            "--verify compares with the recorded decisions, which follow the recorded target: drop --target"
        )
    click.echo(job.plan.describe())
    summary = job.run(out_path, verify=verify, progress=not quiet, max_frames=max_frames)
    with_target = sum(record["target_id"] is not None for record in summary.decisions)
    events = ", ".join(f"{k} {v}" for k, v in sorted(summary.events.items()) if k) or "none"
    click.echo(f"{summary.frames} frames, target in {with_target}; events: {events}")
    if summary.swaps:
        from carpe.swap import describe_swaps

        click.echo(f"adaptation: {describe_swaps(summary.swaps, 'applied at')}")
    elif adapt_online:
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
        )
        click.echo(f"  recorded: {json.dumps(first['recorded'])}")
        click.echo(f"  replayed: {json.dumps(first['replayed'])}")
        sys.exit(1)


@main.command()
@click.argument("a", type=click.Path(dir_okay=False))
@click.argument("b", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON (every differing event).")
@_fail_cleanly
def diff(a, b, as_json):
    """How two sessions of one recording decide differently: agreement, first divergence, identity events."""
    from recorder.session import Session
    from replay.diff import diff_sessions

    result = diff_sessions(Session(a), Session(b))
    click.echo(json.dumps(result.to_dict(), indent=2) if as_json else result.describe())


@main.command()
@click.argument("session", type=click.Path(dir_okay=False))
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="The HTML page to write.")
@click.option("--gt", "gt_path", type=click.Path(exists=True, dir_okay=False), help="MOT gt.txt.")
@click.option("--target-ids", default=None, help="With --gt: gt ids of the target person.")
@click.option("--gt-boxes", type=click.Path(exists=True, dir_okay=False), help="One line per frame: frame x y w h.")
@click.option("--vs", "other", type=click.Path(dir_okay=False), help="A second session to show side by side.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@_fail_cleanly
def report(session, out_path, gt_path, target_ids, gt_boxes, other, quiet):
    """One self-contained HTML page: distance and lambda_d over time, target timeline, delays, crops, metrics."""
    from replay.report import write_report

    ids = [int(v) for v in target_ids.split(",")] if target_ids else None
    if gt_path and not ids:
        raise CarpeError("--gt needs --target-ids (the gt ids of the target person)")
    path = write_report(session, out_path, gt=gt_path, target_ids=ids, gt_boxes=gt_boxes, vs=other, progress=not quiet)
    click.echo(f"wrote {path}")


@main.command()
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
@_fail_cleanly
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


@main.command()
@click.argument("session", type=click.Path(dir_okay=False))
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Folder to write (new).")
@click.option("--max-distance-ratio", type=float, default=None, help="Trust a kept ID when d <= this x lambda_d.")
@click.option("--spacing-frames", type=int, default=None, help="At most one crop per track every N frames.")
@click.option("--negatives", type=click.Choice(["visible", "blacklisted"]), default=None, help="Which others.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@_fail_cleanly
def harvest(session, out_dir, max_distance_ratio, spacing_frames, negatives, quiet):
    """Crops of SESSION where the identity is trustworthy: the target (positives) and the people beside it
    (distractors), with their provenance, for fine-tuning the extractor."""
    import dataclasses

    from adapt.harvest import HarvestConfig, harvest_session

    changes = {"max_distance_ratio": max_distance_ratio, "spacing_frames": spacing_frames, "negatives": negatives}
    config = dataclasses.replace(HarvestConfig(), **{k: v for k, v in changes.items() if v is not None})
    summary = harvest_session(session, out_dir, config, progress=not quiet)
    click.echo(summary.describe())


@main.command()
@click.argument("harvests", nargs=-1, required=True, type=click.Path(file_okay=False))
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="Checkpoint to write (.pt).")
@click.option("--steps", type=int, default=100, show_default=True)
@click.option("--regulariser", type=click.Choice(["distill", "l2sp", "none"]), default="distill", show_default=True)
@click.option("--reg-weight", type=float, default=1.0, show_default=True)
@click.option("--train-blocks", type=click.Choice(["all", "last"]), default="all", show_default=True)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--resume", type=click.Path(dir_okay=False), help="Continue from this checkpoint (may be --out).")
@click.option(
    "--workers",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="DataLoader processes decoding the crops (0: the main process); the weights do not depend on it.",
)
@click.option("--quiet", is_flag=True, help="No progress bar.")
@_fail_cleanly
def adapt(harvests, out_path, steps, regulariser, reg_weight, train_blocks, seed, resume, workers, quiet):
    """Fine-tune the OSNet extractor on the crops of HARVEST folders (from `carpe harvest`): a soft-triplet loss
    on target vs distractor crops, kept near the original by distillation or L2-SP. Seeded and resumable."""
    from adapt.trainer import TrainConfig, adapt_offline

    config = TrainConfig(
        steps=steps,
        regulariser=regulariser,
        reg_weight=reg_weight,
        train_blocks=train_blocks,
        seed=seed,
        workers=workers,
    )
    report = adapt_offline(list(harvests), out_path, config, resume=resume, progress=not quiet)
    click.echo(report.describe())


@main.group()
def export() -> None:
    """Convert a recorded session for other tools."""


@export.command("ros2")
@click.argument("session", type=click.Path(dir_okay=False))
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="ROS 2 bag (.mcap) to write.")
@click.option("--image-topic", default="/camera/image_raw/compressed", show_default=True)
@click.option("--quiet", is_flag=True, help="No progress bar.")
@_fail_cleanly
def export_ros2(session, out_path, image_topic, quiet):
    """SESSION's images (sensor_msgs), annotations (foxglove_msgs) and decisions (std_msgs/String JSON) as a
    ROS 2 bag, for `ros2 bag play`."""
    from recorder.ros2 import export_session

    counts = export_session(session, out_path, image_topic=image_topic, progress=not quiet)
    click.echo(f"wrote {out_path}: " + ", ".join(f"{topic} {n}" for topic, n in counts.items()))


@export.command("lerobot")
@click.argument("session", type=click.Path(dir_okay=False))
@click.option(
    "--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Dataset folder to write (new)."
)
@click.option("--repo-id", default=None, help="The dataset's repo id (default: carpe/<SESSION file stem>).")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@_fail_cleanly
def export_lerobot(session, out_dir, repo_id, quiet):
    """SESSION as a LeRobot dataset (one episode): the camera frames as an image feature, with the target's box,
    presence, id, distance, lambda_d and decision source per frame. `carpe run OUT` reads it back."""
    from recorder.lerobot import export_session

    result = export_session(session, out_dir, repo_id=repo_id, progress=not quiet)
    skipped = f", {result['skipped_frames']} skipped (no image or decision)" if result["skipped_frames"] else ""
    click.echo(
        f"wrote {out_dir}: {result['repo_id']}, episode {result['episode_index']}, "
        f"{result['frames']} frames at {result['fps']} fps{skipped}"
    )


def _load_ground_truth(gt_path, target_ids, gt_boxes):
    """(target boxes by frame, everybody else's boxes by frame or None), or None without ground truth."""
    from replay.metrics import load_gt_boxes, load_mot_gt, load_mot_others

    if gt_path and gt_boxes:
        raise CarpeError("give --gt or --gt-boxes, not both")
    if gt_path:
        if not target_ids:
            raise CarpeError("--gt needs --target-ids (the gt ids of the target person, e.g. 1,19)")
        try:
            ids = [int(v) for v in target_ids.split(",") if v.strip()]
        except ValueError:
            raise CarpeError(f"--target-ids {target_ids!r}: expected comma-separated integers") from None
        return load_mot_gt(gt_path, ids), load_mot_others(gt_path, ids)
    if gt_boxes:
        return load_gt_boxes(gt_boxes), None
    return None


# -- eval -----------------------------------------------------------------------------------------


@main.command("eval")
@click.argument("decisions", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--gt", "gt_path", type=click.Path(exists=True, dir_okay=False), help="MOT gt.txt.")
@click.option("--target-ids", default=None, help="With --gt: gt ids of the target person (several = one person).")
@click.option("--gt-boxes", type=click.Path(exists=True, dir_okay=False), help="One line per frame: frame x y w h.")
@click.option("--fps", type=float, default=None, help="Frame rate for delays (default: from the stamps).")
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON.")
@_fail_cleanly
def eval_(decisions, gt_path, target_ids, gt_boxes, fps, as_json):
    """Score decision files or recorded sessions (.mcap) against ground truth, side by side."""
    from carpe.decisions_io import read_decisions
    from recorder.session import Session
    from replay.metrics import evaluate, format_table

    ground_truth = _load_ground_truth(gt_path, target_ids, gt_boxes)
    if ground_truth is None:
        raise CarpeError("give --gt with --target-ids, or --gt-boxes")
    gt, others = ground_truth
    results = {}
    for path in decisions:
        if path.lower().endswith(".mcap"):
            session = Session(path)
            records, rate = session.decision_records(), fps or session.fps
        else:
            records = read_decisions(path)
            rate = fps or _fps_from_stamps(records)
        results[Path(path).name] = evaluate(records, gt, rate, len(records), others=others)
    if as_json:
        click.echo(json.dumps({name: result.to_dict() for name, result in results.items()}, indent=2))
    else:
        click.echo(format_table(results))


def _fps_from_stamps(records: list[dict]) -> float:
    if len(records) < 2 or records[-1]["stamp_ns"] <= records[0]["stamp_ns"]:
        raise CarpeError("cannot tell the frame rate from the stamps: pass --fps")
    frames = records[-1]["frame"] - records[0]["frame"]
    return frames * 1e9 / (records[-1]["stamp_ns"] - records[0]["stamp_ns"])


# -- targets --------------------------------------------------------------------------------------


@main.command()
@click.argument("source")
@click.option("--seconds", type=float, default=3.0, show_default=True, help="How much of the start to look at.")
@click.option(
    "--out",
    "out_path",
    type=click.Path(dir_okay=False),
    default="targets.jpg",
    show_default=True,
    help="Contact sheet image to write.",
)
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="Pipeline config (TOML).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE")
@_fail_cleanly
def targets(source, seconds, out_path, config_path, overrides):
    """Save a contact sheet of the tracks seen in the first seconds, to pick a --target ID."""
    from carpe.contact_sheet import make_contact_sheet

    listing = make_contact_sheet(source, seconds, out_path, config_path, list(overrides))
    click.echo(f"wrote {out_path}")
    for track_id, frames, first in listing:
        click.echo(f"  id {track_id:4d}: seen in {frames} frames from frame {first}")


# -- faces ----------------------------------------------------------------------------------------


@main.group()
def faces() -> None:
    """Face galleries for --target face:NAME."""


@faces.command("enroll")
@click.argument("name")
@click.argument("images", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("--gallery", type=click.Path(dir_okay=False), required=True, help="Gallery file to create or extend.")
@_fail_cleanly
def faces_enroll(name, images, gallery):
    """Enrol NAME from portrait IMAGES (one face each) into a gallery file."""
    from carpe.config import FaceConfig
    from carpe.perception.faces import FaceGallery, FaceRecognizer

    path = Path(gallery)
    book = FaceGallery.load(path) if path.exists() else FaceGallery()
    recognizer = FaceRecognizer(FaceConfig(enabled=True), book)
    vectors = recognizer.enroll(name, [Path(p) for p in images])
    book.add(name, vectors)
    book.save(path)
    click.echo(f"enrolled {name!r} from {len(vectors)} image(s) into {path} ({len(book.names)} people)")


@faces.command("list")
@click.option("--gallery", type=click.Path(exists=True, dir_okay=False), required=True)
@_fail_cleanly
def faces_list(gallery):
    """List the people in a gallery file."""
    from carpe.perception.faces import FaceGallery

    book = FaceGallery.load(Path(gallery))
    for name in book.names:
        click.echo(f"{name}: {book.count(name)} embedding(s)")


# -- models ---------------------------------------------------------------------------------------


@main.group()
def models() -> None:
    """The model store: list, verify and pull the pretrained files."""


@models.command("list")
def models_list():
    """Registered models and where each resolves (not yet verified)."""
    from carpe import models as store

    for name, entry in sorted(store.REGISTRY.items()):
        path = store.find(name)
        click.echo(f"{name:38s} {entry.kind:14s} {entry.licence.split(';')[0]:10s} {path or 'MISSING'}")
    click.echo("search order: " + ", ".join(str(d) for d in store.search_dirs()))


@models.command("verify")
@click.argument("names", nargs=-1)
def models_verify(names):
    """Check the sha256 of every (or each named) model file; exit 1 if any is missing or corrupt."""
    from carpe import models as store

    failed = 0
    for name in names or sorted(store.REGISTRY):
        try:
            path = store.resolve(name)
            click.echo(f"OK       {name} {path}")
        except store.ModelError as error:
            failed += 1
            click.echo(f"FAILED   {error}")
    if failed:
        sys.exit(1)


@models.command("pull")
@click.argument("names", nargs=-1, required=True)
@_fail_cleanly
def models_pull(names):
    """Download models into the cache folder (needs network), checking their sha256."""
    from carpe import models as store

    for name in names:
        if store.find(name) is not None:
            store.resolve(name)
            click.echo(f"present  {name}")
            continue
        click.echo(f"pulled   {name} -> {store.pull(name)}")


# -- config ---------------------------------------------------------------------------------------


@main.command("config")
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="Pipeline config (TOML).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE")
@_fail_cleanly
def config_show(config_path, overrides):
    """Print the resolved pipeline config (defaults + file + overrides) as JSON."""
    from carpe.config import load_config

    click.echo(json.dumps(load_config(config_path, list(overrides)).to_dict(), indent=2))


if __name__ == "__main__":
    main()
