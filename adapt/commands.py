"""The adapt layer's commands (`carpe harvest`, `carpe adapt`) and its `--adapt` options of `carpe run` (a
background trainer) and `carpe replay` (training in the loop), as one `carpe.cli.Plugin`."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import click

from carpe.cli import Extension, Plugin, one_line_errors


@click.command()
@click.argument("session", type=click.Path(dir_okay=False))
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True, help="Folder to write (new).")
@click.option("--max-distance-ratio", type=float, default=None, help="Trust a kept ID when d <= this x lambda_d.")
@click.option("--spacing-frames", type=int, default=None, help="At most one crop per track every N frames.")
@click.option("--negatives", type=click.Choice(["visible", "blacklisted"]), default=None, help="Which others.")
@click.option("--quiet", is_flag=True, help="No progress bar.")
@one_line_errors
def harvest(session, out_dir, max_distance_ratio, spacing_frames, negatives, quiet):
    """Crops of SESSION where the identity is trustworthy: the target (positives) and the people beside it
    (distractors), with their provenance, for fine-tuning the extractor."""
    from adapt.harvest import HarvestConfig, harvest_session

    changes = {"max_distance_ratio": max_distance_ratio, "spacing_frames": spacing_frames, "negatives": negatives}
    config = dataclasses.replace(HarvestConfig(), **{k: v for k, v in changes.items() if v is not None})
    summary = harvest_session(session, out_dir, config, progress=not quiet)
    click.echo(summary.describe())


@click.command()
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
@one_line_errors
def adapt(harvests, out_path, steps, regulariser, reg_weight, train_blocks, seed, resume, workers, quiet):
    """Fine-tune the OSNet extractor on the crops of HARVEST folders (from `carpe harvest`): a soft-triplet loss
    on target vs distractor crops, kept near the original by distillation or L2-SP. Seeded and resumable."""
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
    report = adapt_offline(list(harvests), out_path, config, resume=resume, progress=not quiet)
    click.echo(report.describe())


# -- --adapt of carpe run (a background trainer) and carpe replay (training in the loop) ----------------------


def _adapt_options(flag_help: str) -> tuple[click.Parameter, ...]:
    return (
        click.Option(["--adapt", "adapt_online"], is_flag=True, help=flag_help),
        click.Option(
            ["--adapt-every"], type=int, default=100, show_default=True, help="With --adapt: frames between rounds."
        ),
        click.Option(["--adapt-steps"], type=int, default=20, show_default=True, help="With --adapt: steps per round."),
        click.Option(
            ["--adapt-rounds"],
            type=int,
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
