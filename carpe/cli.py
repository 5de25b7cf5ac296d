"""The one entry point, `carpe`: a thin group. The core's commands are here; every other layer brings its own.

A layer registers a `Plugin` under the `carpe.commands` entry-point group (pyproject.toml), as pytest and flask
plugins do: its commands, and `Extension`s that add its options to a lower layer's command (`carpe run --record`
comes from `recorder`, `--adapt` from `adapt`). The core imports nothing above itself; the group only loads what
the entry points name.

Errors: a `carpe.errors.CarpeError` (or an OSError: a disk, a permission) is printed as one line, exit 1; click's
usage errors keep exit 2; anything else is a bug in carpe and is shown with its traceback and a line saying so.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
import traceback
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any

import click

from carpe import __version__
from carpe.errors import EXIT_NOTHING, CarpeError, UsageError

PLUGIN_GROUP = "carpe.commands"
BUG_LINE = "carpe: this is a bug in carpe, not a problem with your input; please report it with the traceback above"


@dataclass(frozen=True)
class Extension:
    """Options that a higher layer adds to a lower layer's command, and what it makes of their values.

    `apply(values, parts)` gets every option value of the command (its own included) and the command's parts (a
    frozen dataclass the command defines, e.g. `RunParts`) and returns them changed."""

    command: str
    options: tuple[click.Parameter, ...]
    apply: Callable[[Mapping[str, Any], Any], Any]


@dataclass(frozen=True)
class Plugin:
    """What one layer brings to the CLI."""

    commands: tuple[click.Command, ...] = ()
    extensions: tuple[Extension, ...] = ()


@dataclass(frozen=True)
class RunParts:
    """What the layers above the core add to one `carpe run`."""

    recorder_factory: Callable | None = None  # see carpe.runner.RecorderFactory
    adapter_factory: Callable | None = None  # pipeline -> online adapter
    switches_factory: Callable | None = None  # pipeline -> live target switches (see carpe.runner.run_pipeline)
    source_options: Mapping[str, Any] = dataclasses.field(default_factory=dict)  # for carpe.sources.open_source
    with_baseline: bool = False  # also decide with the MOT-only baseline (for scoring)
    after: tuple[Callable[[Any], None], ...] = ()  # called with the RunSummary of a complete run


# The loaded plugins' extensions, filled once by load_plugins (None until then).
_EXTENSIONS: list[Extension] | None = None


def extended(command: str, values: Mapping[str, Any], parts: Any) -> Any:
    """`parts` after every loaded extension of `command` has applied its option values."""
    for extension in _EXTENSIONS or ():
        if extension.command == command:
            parts = extension.apply(values, parts)
    return parts


def load_plugins(group: click.Group) -> None:
    """Add the commands and extensions of every registered plugin to `group`, once, in entry-point name order."""
    global _EXTENSIONS
    if _EXTENSIONS is not None:
        return
    _EXTENSIONS = []
    points = sorted(entry_points(group=PLUGIN_GROUP), key=lambda p: p.name)
    if not points:  # e.g. an install from before the entry points, or a stale carpe.egg-info on sys.path
        raise click.ClickException(
            f"no {PLUGIN_GROUP} entry points: carpe's installed metadata is missing or out of date; "
            "run scripts/setup (or `pip install -e .` in the project folder)"
        )
    for point in points:
        plugin = point.load()
        for command in plugin.commands:
            if command.name in group.commands:
                raise RuntimeError(f"plugin {point.name!r}: command {command.name!r} is already registered")
            group.add_command(command)
        _EXTENSIONS.extend(plugin.extensions)
    for extension in _EXTENSIONS:
        target = group.commands.get(extension.command)
        if target is None:
            raise RuntimeError(f"an extension adds options to {extension.command!r}, which no plugin registers")
        target.params.extend(extension.options)


def one_line_errors(function):
    """A command body whose user-facing errors become one `Error: ...` line (exit 1); CARPE_DEBUG=1 shows the
    traceback instead. Anything else propagates to the group, which calls it a bug."""

    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        try:
            return function(*args, **kwargs)
        except (CarpeError, OSError) as error:
            if os.environ.get("CARPE_DEBUG"):
                raise
            raise click.ClickException(_one_line(error)) from error

    return wrapper


def _one_line(error: BaseException) -> str:
    if isinstance(error, OSError) and not isinstance(error, CarpeError) and error.strerror:
        where = f"{error.filename}: " if error.filename else ""
        return f"{where}{error.strerror}"
    return str(error)


class CarpeGroup(click.Group):
    """The `carpe` group: loads the plugins before anything is parsed; reports a bug as a bug."""

    def make_context(self, info_name, args, parent=None, **extra):
        load_plugins(self)
        return super().make_context(info_name, args, parent=parent, **extra)

    def list_commands(self, ctx):
        load_plugins(self)
        return super().list_commands(ctx)

    def get_command(self, ctx, cmd_name):
        load_plugins(self)
        return super().get_command(ctx, cmd_name)

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort, SystemExit):
            raise
        except KeyboardInterrupt:
            raise
        except Exception:
            if os.environ.get("CARPE_DEBUG"):
                raise
            traceback.print_exc()
            click.echo(BUG_LINE, err=True)
            sys.exit(1)


class FiniteFloat(click.ParamType):
    """A finite number above `minimum` (at it too, when `inclusive`): click.FloatRange lets nan and inf through."""

    name = "number"

    def __init__(self, minimum: float = 0.0, inclusive: bool = False) -> None:
        self.minimum, self.inclusive = minimum, inclusive

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> float:
        try:
            number = float(value)
        except (TypeError, ValueError):
            self.fail(f"{value!r} is not a number", param, ctx)
        above = number >= self.minimum if self.inclusive else number > self.minimum
        if not (math.isfinite(number) and above):
            bound = ">=" if self.inclusive else ">"
            self.fail(f"{value!r}: expected a finite number {bound} {self.minimum:g}", param, ctx)
        return number


# Every command's frame limit: 0 or less would be a run that does nothing and says it succeeded.
MAX_FRAMES = click.IntRange(min=1)

OVERWRITE_HELP = "Replace outputs that exist; without it an existing output is refused before any work starts."


@click.group(cls=CarpeGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="carpe")
def main() -> None:
    """carpe: follow one person through a crowd (CARPE-ID re-identification with face fusion).

    Errors are printed in one line; set CARPE_DEBUG=1 for the full traceback.

    \b
    Exit status: 0 done; 1 refused or failed (one `Error:` line, before any work where the
    values, inputs or outputs are at fault: nothing is written); 2 the command line itself
    (click: an unknown option, a missing argument, a value outside an option's range);
    3 the run ended but has no result to trust (the target was never picked, no frame was
    done: outputs are written, a WARNING is on stderr); 4 a --verify found differences;
    130 / 143 stopped by Ctrl-C / SIGTERM (every output holds what was done).
    """


# -- run ------------------------------------------------------------------------------------------


TARGET_HELP = (
    "Whom to follow; frames count from 0. auto: the largest person in the first frame that has people. "
    "A MOT ID (as `carpe targets` lists). face:NAME (with --gallery). box:X,Y,W,H@FRAME: the person on this box "
    "(left, top, width, height, as MOT's gt.txt; `carpe targets` prints one per track). xyxy:X1,Y1,X2,Y2@FRAME: the "
    "same by its corners. point:X,Y@FRAME: the person under this image point."
)
FPS_HELP = (
    "Frames a second, overriding the rate the source declares (a video's, seqinfo.ini's, a camera's); stamps are "
    "frame index / FPS. A bag or LeRobot dataset keeps its recorded stamps. Default: the source's rate."
)
VIDEO_EXTENSIONS = (".mp4", ".m4v", ".mov", ".avi", ".mkv")


@main.command()
@click.argument("source")
@click.option("--target", "target_text", default="auto", show_default=True, help=TARGET_HELP)
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="Pipeline config (TOML).")
@click.option(
    "--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override a config value, e.g. reid.threshold_k=2.5."
)
@click.option("--gallery", metavar="FILE", help="Face gallery from `carpe faces enroll` (enables faces).")
@click.option("--decisions", "decisions_path", metavar="FILE", help="Write one JSON decision per frame (JSON Lines).")
@click.option(
    "--baseline-decisions",
    "baseline_path",
    metavar="FILE",
    help="Also write the 'MOT only' decisions (no re-ID layer) of the same run.",
)
@click.option(
    "--video", "video_path", metavar="FILE", help=f"Write an annotated video ({', '.join(VIDEO_EXTENSIONS)}; MPEG-4)."
)
@click.option(
    "--overwrite", is_flag=True, help=OVERWRITE_HELP + " Covers --decisions, --baseline-decisions, --video, --record."
)
@click.option("--max-frames", type=MAX_FRAMES, default=None, help="Stop after this many frames.")
@click.option("--fps", type=FiniteFloat(), default=None, help=FPS_HELP)
@click.option("--json", "as_json", is_flag=True, help="Print the run's summary as one JSON object on stdout.")
@click.option("--quiet", is_flag=True, help="No progress.")
@one_line_errors
def run(
    source,
    target_text,
    config_path,
    overrides,
    gallery,
    decisions_path,
    baseline_path,
    video_path,
    overwrite,
    max_frames,
    fps,
    as_json,
    quiet,
    **extension_values,
):
    """Run the live pipeline on SOURCE: a video file, an image-sequence folder, a camera index, or any source kind
    a layer registers (a ROS 1/2 bag, a LeRobot dataset folder, a live ROS 2 topic `ros2:/camera/image_raw`).

    \b
    On a ROS 2 robot (no ROS installation needed: carpe speaks DDS itself): the same ROS_DOMAIN_ID and network as
    the robot; `carpe ros2 topics` lists what is published. The decisions go out under --ros2-ns (/carpe):
    target_pose (geometry_msgs/PoseStamped, only while the target is reported with a position), tracks
    (vision_msgs/Detection2DArray, class_id "target" marks it), target_present (std_msgs/Bool, every frame);
    select_target (std_msgs/String, a --target spec) and select_point (geometry_msgs/PointStamped, an image pixel)
    switch the target live. On the robot: `ros2 topic echo /carpe/target_pose`.

    Exit status 3 when the run ended with no result to trust (the target was never picked, no frame was done)."""
    from carpe.runner import run_pipeline
    from carpe.sources import open_source

    outputs = {"--decisions": decisions_path, "--baseline-decisions": baseline_path, "--video": video_path}
    inputs = {"SOURCE": source, "--config": config_path, "--gallery": gallery}
    check_outputs(outputs, overwrite, inputs)
    if video_path and Path(video_path).suffix.lower() not in VIDEO_EXTENSIONS:
        raise UsageError(f"--video {video_path}: name it {', '.join(VIDEO_EXTENSIONS)}")
    if gallery and not Path(gallery).is_file():
        raise UsageError(f"--gallery {gallery}: no such file (make one with `carpe faces enroll`)")
    values = {
        "source": source,
        "target_text": target_text,
        "fps": fps,
        "overwrite": overwrite,
        "as_json": as_json,
        **extension_values,
    }
    values.update(outputs=outputs, inputs=inputs)  # for an extension's own outputs (--record)
    parts = extended("run", values, RunParts())
    summary = run_pipeline(
        source_spec=open_source(source, fps, **parts.source_options),
        target_text=target_text,
        config_path=config_path,
        overrides=list(overrides) + ([f"faces.gallery={gallery}"] if gallery else []),
        decisions_path=decisions_path,
        baseline_path=baseline_path,
        video_path=video_path,
        max_frames=max_frames,
        fps=fps,
        progress=not quiet,
        with_baseline=bool(baseline_path) or parts.with_baseline,
        recorder_factory=parts.recorder_factory,
        adapter_factory=parts.adapter_factory,
        switches_factory=parts.switches_factory,
    )
    click.echo(json.dumps(summary.to_json_dict()) if as_json else summary.describe())
    if summary.warning():
        click.echo(summary.warning(), err=True)
    if summary.interrupted:
        sys.exit(143 if summary.stopped_by == "SIGTERM" else 130)  # the shell's codes for SIGTERM / SIGINT
    for after in parts.after:
        after(summary)
    if summary.nothing_to_trust:
        sys.exit(EXIT_NOTHING)


def check_outputs(
    outputs: Mapping[str, str | None], overwrite: bool, inputs: Mapping[str, str | None] | None = None
) -> None:
    """Every output of a command (option -> path, None: not asked for) can be written, and none is another output
    or one of the command's `inputs` (an --overwrite would destroy it): checked before any work, with
    carpe.files.check_output's one rule."""
    from carpe.files import check_output

    given = {option: path for option, path in outputs.items() if path}
    for option, path in given.items():
        check_output(path, option, overwrite)
    by_file = {
        os.path.realpath(path): option for option, path in (inputs or {}).items() if path and Path(path).is_file()
    }
    for option, path in given.items():
        other = by_file.setdefault(os.path.realpath(path), option)
        if other != option:
            raise UsageError(f"{option} {path}: the same file as {other}; choose another name")


def comma_integers(text: str | None, option: str) -> list[int] | None:
    """`1,19` -> [1, 19] for an option of integers; None when not given."""
    if not text:
        return None
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"{option} {text!r}: expected comma-separated integers") from None


# -- targets --------------------------------------------------------------------------------------


@main.command()
@click.argument("source")
@click.option("--seconds", type=FiniteFloat(), default=3.0, show_default=True, help="How much of the start to look at.")
@click.option(
    "--out",
    "out_path",
    metavar="FILE",
    default="targets.jpg",
    show_default=True,
    help="Contact sheet image to write (.jpg, .jpeg or .png).",
)
@click.option("--overwrite", is_flag=True, help=OVERWRITE_HELP)
@click.option("--config", "config_path", type=click.Path(dir_okay=False), help="Pipeline config (TOML).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE")
@click.option("--json", "as_json", is_flag=True, help="Print the tracks as one JSON object on stdout.")
@one_line_errors
def targets(source, seconds, out_path, overwrite, config_path, overrides, as_json):
    """Save a contact sheet of the tracks seen in the first seconds, and list each track: a --target that picks it
    (box:X,Y,W,H@F at its first frame, ready to paste), its first and last frame (counted from 0) and its frame count.
    The IDs are this run's tracker's: a `carpe run` with the same config gives the same ones."""
    from carpe.contact_sheet import check_sheet_path, make_contact_sheet
    from carpe.files import check_output

    check_sheet_path(out_path)
    check_output(out_path, "--out", overwrite)
    listing = make_contact_sheet(source, seconds, out_path, config_path, list(overrides), overwrite=overwrite)
    if as_json:
        click.echo(json.dumps({"sheet": str(out_path), "tracks": [track.to_json_dict() for track in listing]}))
        return
    click.echo(f"wrote {out_path}")
    for track in listing:
        frames = f"frames {track.first_frame}-{track.last_frame} ({track.frames} frames)"
        click.echo(f"  id {track.track_id:4d}: --target {track.spec:28s} {frames}")


# -- faces ----------------------------------------------------------------------------------------


@main.group()
def faces() -> None:
    """Face galleries for --target face:NAME."""


@faces.command("enroll")
@click.argument("name")
@click.argument("images", nargs=-1, required=True)
@click.option(
    "--gallery",
    metavar="FILE",
    required=True,
    help="Gallery file to create, or to extend: an existing gallery keeps its people, and NAME's new faces are added "
    "to NAME's (this is not an overwrite, so it needs no --overwrite).",
)
@click.option("--force", is_flag=True, help="Enrol from an image with several faces: its largest (said on stderr).")
@one_line_errors
def faces_enroll(name, images, gallery, force):
    """Enrol NAME from portrait IMAGES, one face each: an image with no face, or with several (unless --force), is
    refused and nothing is enrolled."""
    from carpe.config import FaceConfig
    from carpe.files import check_output
    from carpe.perception.faces import FaceError, FaceGallery, FaceRecognizer

    path = Path(gallery)
    check_output(path, "--gallery", overwrite=True)  # the folder, and not a folder: extending is no overwrite
    for image in images:
        if not Path(image).is_file():
            raise FaceError(f"cannot read image {image}: no such file")
    book = FaceGallery.load(path) if path.exists() else FaceGallery()
    recognizer = FaceRecognizer(FaceConfig(enabled=True), book)
    vectors = recognizer.enroll(
        name, [Path(p) for p in images], force=force, note=lambda line: click.echo(line, err=True)
    )
    book.save(path)  # enroll added the vectors to `book`
    click.echo(f"enrolled {name!r} from {len(vectors)} image(s) into {path} ({len(book.names)} people)")


@faces.command("list")
@click.option("--gallery", type=click.Path(exists=True, dir_okay=False), required=True)
@one_line_errors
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
@click.option("--json", "as_json", is_flag=True, help="Print the models as one JSON object on stdout.")
@one_line_errors
def models_list(as_json):
    """Registered models and where each resolves (not yet verified)."""
    from carpe import models as store

    listing = []
    for name, entry in sorted(store.REGISTRY.items()):
        path = store.find(name)
        listing.append(
            {"name": name, "kind": entry.kind, "licence": entry.licence, "path": str(path) if path else None}
        )
    folders = [str(d) for d in store.search_dirs()]
    if as_json:
        click.echo(json.dumps({"models": listing, "search_dirs": folders}))
        return
    for item in listing:
        licence = item["licence"].split(";")[0]
        click.echo(f"{item['name']:38s} {item['kind']:14s} {licence:10s} {item['path'] or 'MISSING'}")
    click.echo("search order: " + ", ".join(folders))


@models.command("verify")
@click.argument("names", nargs=-1)
@click.option("--json", "as_json", is_flag=True, help="Print the results as one JSON object on stdout.")
@one_line_errors
def models_verify(names, as_json):
    """Check the sha256 of every (or each named) model file; exit 1 if any is missing or corrupt."""
    from carpe import models as store

    results = []
    for name in names or sorted(store.REGISTRY):
        try:
            results.append({"name": name, "ok": True, "path": str(store.resolve(name))})
        except store.ModelError as error:
            results.append({"name": name, "ok": False, "error": str(error)})
    if all(r["ok"] for r in results) and (not names or "osnet_x0_25_msmt17" in names):
        results.append(_verify_int8())
    failed = sum(not r["ok"] for r in results)
    if as_json:
        click.echo(json.dumps({"ok": not failed, "results": results}))
    else:
        for r in results:
            click.echo(_verify_line(r))
    if failed:
        sys.exit(1)


def _verify_line(result: Mapping[str, Any]) -> str:
    if not result["ok"]:
        return f"FAILED   {result['error']}"
    if "check" in result:
        return f"OK       {result['name']}: {result['check']}"
    return f"OK       {result['name']} {result['path']}"


def _verify_int8() -> dict[str, Any]:
    """The int8 extractor's start-up check on this machine (measured once per model and CPU, then cached): ok, or
    not when the int8 model computes degraded embeddings here."""
    from carpe.config import ExtractorConfig
    from carpe.errors import CarpeError
    from carpe.perception.extractor import QuantizedReidExtractor

    config = ExtractorConfig()
    label = f"{config.model} int8 {config.int8_recipe}"
    try:
        agreement = QuantizedReidExtractor(config).agreement
    except CarpeError as error:
        return {"name": label, "ok": False, "error": f"{label}: {error}"}
    return {"name": label, "ok": True, "check": agreement.describe()}


@models.command("pull")
@click.argument("names", nargs=-1, required=True)
@one_line_errors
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
@one_line_errors
def config_show(config_path, overrides):
    """Print the resolved pipeline config (defaults + file + overrides) as JSON."""
    from carpe.config import load_config

    click.echo(json.dumps(load_config(config_path, list(overrides)).to_dict(), indent=2))


if __name__ == "__main__":
    # `python -m carpe.cli`: run the one `carpe.cli` module, the one the plugins import.
    import carpe.cli

    carpe.cli.main()
