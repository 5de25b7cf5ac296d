"""The adapt layer's commands (`carpe harvest`, `carpe adapt`) and its `--adapt` options of `carpe run` (a
background trainer) and `carpe replay` (training in the loop), as one `carpe.cli.Plugin`."""

from __future__ import annotations

import dataclasses
import json
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import click

from carpe.cli import Extension, Plugin, one_line_errors
from carpe.errors import EXIT_NOTHING


@click.command()
@click.argument("session", type=click.Path(dir_okay=False))
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Folder to write (new).")
@click.option("--overwrite", is_flag=True, help="Replace an earlier harvest at --out (never another folder).")
@click.option(
    "--max-distance-ratio",
    type=click.FloatRange(min=0, min_open=True),
    default=None,
    help="Trust a kept ID when d <= this x lambda_d.",
)
@click.option(
    "--spacing-frames", type=click.IntRange(min=1), default=None, help="At most one crop per track every N frames."
)
@click.option("--negatives", type=click.Choice(["visible", "blacklisted"]), default=None, help="Which others.")
@click.option("--json", "as_json", is_flag=True, help="Print the summary as one JSON object.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@one_line_errors
def harvest(session, out_dir, overwrite, max_distance_ratio, spacing_frames, negatives, as_json, quiet):
    """Crops of SESSION where the identity is trustworthy: the target (positives) and the people beside it
    (distractors), with their provenance, for fine-tuning the extractor.

    Exit status 3 when no positive was harvested (nothing to train the target on; the folder is written)."""
    from adapt.harvest import HarvestConfig, check_out_dir, harvest_session

    check_out_dir(out_dir, overwrite)
    changes = {"max_distance_ratio": max_distance_ratio, "spacing_frames": spacing_frames, "negatives": negatives}
    config = dataclasses.replace(HarvestConfig(), **{k: v for k, v in changes.items() if v is not None})
    summary = harvest_session(session, out_dir, config, progress=not quiet, overwrite=overwrite)
    click.echo(json.dumps({"out": str(summary.out_dir), **summary.to_dict(config)}) if as_json else summary.describe())
    if summary.positives == 0:
        click.echo("WARNING: no positives harvested: nothing to train the target on", err=True)
        sys.exit(EXIT_NOTHING)


@click.command()
@click.argument("harvests", nargs=-1, required=True, type=click.Path(file_okay=False))
@click.option("--out", "out_path", type=click.Path(dir_okay=False), required=True, help="Checkpoint to write (.pt).")
@click.option("--overwrite", is_flag=True, help="Replace an existing --out (to go on training it: --resume).")
@click.option("--steps", type=click.IntRange(min=1), default=100, show_default=True)
@click.option("--regulariser", type=click.Choice(["distill", "l2sp", "none"]), default="distill", show_default=True)
@click.option("--reg-weight", type=click.FloatRange(min=0), default=1.0, show_default=True)
@click.option("--train-blocks", type=click.Choice(["all", "last"]), default="all", show_default=True)
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True)
@click.option("--resume", type=click.Path(dir_okay=False), help="Continue from this checkpoint (may be --out).")
@click.option(
    "--workers",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="DataLoader processes decoding the crops (0: the main process); the weights do not depend on it.",
)
@click.option("--json", "as_json", is_flag=True, help="Print the report as one JSON object.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@one_line_errors
def adapt(
    harvests, out_path, overwrite, steps, regulariser, reg_weight, train_blocks, seed, resume, workers, as_json, quiet
):
    """Fine-tune the OSNet extractor on the crops of HARVEST folders (from `carpe harvest`): a soft-triplet loss
    on target vs distractor crops, kept near the original by distillation or L2-SP. Seeded and resumable:
    `--resume OUT --out OUT --steps MORE` goes on training a checkpoint in place."""
    _check_checkpoint_out(out_path, overwrite, resume)  # before torch loads
    from adapt.config import TrainConfig
    from adapt.offline import adapt_offline

    config = TrainConfig(
        steps=steps,
        regulariser=regulariser,
        reg_weight=reg_weight,
        train_blocks=train_blocks,
        seed=seed,
        workers=workers,
    )
    report = adapt_offline(list(harvests), out_path, config, resume=resume, progress=not quiet, overwrite=overwrite)
    click.echo(json.dumps(report.to_dict()) if as_json else report.describe())


def _check_checkpoint_out(out_path: str, overwrite: bool, resume: str | None) -> None:
    """Before any work: --out can be written (carpe.files.check_output's rule); resuming in place is no overwrite,
    and an existing checkpoint's error says how to go on training it."""
    from adapt.config import RESUME_HINT
    from carpe.errors import OutputError
    from carpe.files import check_output

    out = Path(out_path)
    in_place = resume is not None and Path(resume).resolve() == out.resolve()
    if out.is_file() and not (overwrite or in_place):
        raise OutputError(f"--out {out_path}: {RESUME_HINT.format(out=out_path)}")
    check_output(out_path, "--out", overwrite or in_place)


# -- --adapt of carpe run (a background trainer) and carpe replay (training in the loop) ----------------------


def _adapt_options(flag_help: str) -> tuple[click.Parameter, ...]:
    return (
        click.Option(["--adapt", "adapt_online"], is_flag=True, help=flag_help),
        click.Option(
            ["--adapt-every"],
            type=click.IntRange(min=1),
            default=100,
            show_default=True,
            help="With --adapt: frames between rounds.",
        ),
        click.Option(
            ["--adapt-steps"],
            type=click.IntRange(min=1),
            default=20,
            show_default=True,
            help="With --adapt: steps per round.",
        ),
        click.Option(
            ["--adapt-rounds"],
            type=click.IntRange(min=0),
            default=0,
            show_default=True,
            help="With --adapt: at most this many rounds (0: no limit).",
        ),
        click.Option(
            ["--adapt-train-blocks"],
            type=click.Choice(["last", "all"]),
            default="last",
            show_default=True,
            help="With --adapt: the OSNet blocks trained.",
        ),
        click.Option(
            ["--adapt-recalibrate/--adapt-no-recalibrate"],
            default=True,
            show_default=True,
            help="With --adapt: re-estimate the re-identifier's statistics at each swap.",
        ),
    )


def adapter_factory(kind: str, values: Mapping[str, Any]):
    """pipeline -> the online adapter of `carpe run --adapt` ("background") or `carpe replay --adapt` ("sync");
    its config is checked now, before any model loads."""
    from adapt.online import BackgroundAdapter, OnlineConfig, SyncAdapter

    train = dataclasses.replace(OnlineConfig().train, train_blocks=values["adapt_train_blocks"])
    config = OnlineConfig(
        every_frames=values["adapt_every"],
        steps=values["adapt_steps"],
        max_rounds=values["adapt_rounds"],
        train=train,
        recalibrate=values["adapt_recalibrate"],
    )
    adapter = BackgroundAdapter if kind == "background" else SyncAdapter
    return lambda pipeline: adapter(config, pipeline)


def _apply(kind: str):
    def apply(values: Mapping[str, Any], parts):
        if not values["adapt_online"]:
            return parts
        return dataclasses.replace(parts, adapter_factory=adapter_factory(kind, values))

    return apply


PLUGIN = Plugin(
    commands=(harvest, adapt),
    extensions=(
        Extension(
            "run",
            _adapt_options("Fine-tune the extractor online, in a background process."),
            _apply("background"),
        ),
        Extension(
            "replay",
            _adapt_options(
                "Re-run online adaptation in the loop (deterministic) instead of applying the recorded weight swaps."
            ),
            _apply("sync"),
        ),
    ),
)
