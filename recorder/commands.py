"""The recorder's commands (`carpe info`, `carpe recover`, `carpe export ...`) and its options of `carpe run`
(`--record`, and the options of the source kinds it registers), as one `carpe.cli.Plugin`."""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import click

from carpe.cli import OVERWRITE_HELP, Extension, FiniteFloat, Plugin, RunParts, check_outputs, one_line_errors
from carpe.errors import UsageError


@click.command()
@click.argument("session", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print machine-readable JSON (with the full config).")
@one_line_errors
def info(session, as_json):
    """What a recorded SESSION holds: source, duration, frames, channels, target summary, models, config."""
    from recorder.info import format_info, session_info
    from recorder.session import Session

    summary = session_info(Session(session))
    click.echo(json.dumps(summary, indent=2) if as_json else format_info(summary))


@click.command()
@click.argument("broken", type=click.Path(dir_okay=False))
@click.argument("fixed", type=click.Path(dir_okay=False))
@click.option("--overwrite", is_flag=True, help=OVERWRITE_HELP)
@click.option("--quiet", is_flag=True, help="No progress.")
@one_line_errors
def recover(broken, fixed, overwrite, quiet):
    """Rebuild a valid, indexed FIXED session from a BROKEN one (killed recorder, full disk): every complete chunk."""
    from recorder.recover import recover as rebuild

    check_outputs({"FIXED": fixed}, overwrite, {"BROKEN": broken})
    report = rebuild(broken, fixed, progress=not quiet, overwrite=overwrite)
    click.echo(report.describe())


@click.group()
def export() -> None:
    """Convert a recorded session for other tools."""


@export.command("ros2")
@click.argument("session", type=click.Path(dir_okay=False))
@click.option("--out", "out_path", metavar="FILE", required=True, help="ROS 2 bag (.mcap) to write.")
@click.option("--overwrite", is_flag=True, help=OVERWRITE_HELP)
@click.option("--image-topic", default="/camera/image_raw/compressed", show_default=True)
@click.option("--quiet", is_flag=True, help="No progress.")
@one_line_errors
def export_ros2(session, out_path, overwrite, image_topic, quiet):
    """SESSION's images (sensor_msgs), annotations (foxglove_msgs) and decisions (std_msgs/String JSON) as a
    ROS 2 bag, for `ros2 bag play`."""
    from recorder.ros2_export import export_session

    check_outputs({"--out": out_path}, overwrite, {"SESSION": session})
    counts = export_session(session, out_path, image_topic=image_topic, progress=not quiet, overwrite=overwrite)
    click.echo(f"wrote {out_path}: " + ", ".join(f"{topic} {n}" for topic, n in counts.items()))


@export.command("lerobot")
@click.argument("session", type=click.Path(dir_okay=False))
@click.option(
    "--out",
    "out_dir",
    metavar="FOLDER",
    required=True,
    help="Dataset folder to write: a new or an empty one (a folder that holds anything is never replaced, so this "
    "export has no --overwrite).",
)
@click.option("--repo-id", default=None, help="The dataset's repo id (default: carpe/<SESSION file stem>).")
# The choices are recorder.lerobot's CAMERA_FEATURES and recorder.lerobot_video's EXPORT_CODECS (not imported here:
# every command would load PyAV); tests/test_lerobot.py checks that they agree.
@click.option(
    "--camera-feature",
    type=click.Choice(["video", "image"]),
    default="video",
    show_default=True,
    help="video: an MP4 encoded by lerobot (what LeRobot datasets usually hold, about a third of the session's size); "
    "image: lossless PNG frames in the parquet files (about five times the session's size).",
)
@click.option(
    "--vcodec",
    type=click.Choice(["libsvtav1", "h264", "hevc"]),
    default="libsvtav1",
    show_default=True,
    help="The video's encoder (lerobot's default is libsvtav1, AV1).",
)
@click.option("--quiet", is_flag=True, help="No progress.")
@one_line_errors
def export_lerobot(session, out_dir, repo_id, camera_feature, vcodec, quiet):
    """SESSION as a LeRobot dataset (one episode): the camera frames as a video feature (default) or an image
    feature, with the target's box, presence, id, distance, lambda_d and decision source per frame. `carpe run OUT`
    reads it back."""
    from recorder.lerobot import check_dataset_folder, export_session

    check_dataset_folder(out_dir)
    result = export_session(
        session, out_dir, repo_id=repo_id, progress=not quiet, camera_feature=camera_feature, vcodec=vcodec
    )
    skipped = f", {result['skipped_frames']} skipped (no image or decision)" if result["skipped_frames"] else ""
    camera = f"video ({result['vcodec']})" if result["vcodec"] else "image"
    click.echo(
        f"wrote {out_dir}: {result['repo_id']}, episode {result['episode_index']}, "
        f"{result['frames']} frames at {result['fps']} fps, camera as {camera}{skipped}"
    )


# -- carpe run: --record and the source kinds' options ---------------------------------------------------

_RUN_OPTIONS = (
    click.Option(
        ["--record", "record_path"],
        type=click.Path(dir_okay=False),
        help="Record the session to this MCAP file (options: the [record] config section, see `carpe config`); an "
        "existing file needs --overwrite.",
    ),
    click.Option(
        ["--attach-models"], is_flag=True, help="With --record: attach the weights files used to the session."
    ),
    click.Option(
        ["--live", "live_address"],
        metavar="[HOST:]PORT",
        default=None,
        help="Serve the run live over Foxglove's WebSocket protocol (Foxglove: Open connection -> Foxglove WebSocket "
        "-> ws://HOST:PORT); a bare PORT serves this machine only, 0.0.0.0:PORT the network, 0 a free port.",
    ),
    click.Option(
        ["--live-image-hz"],
        type=FiniteFloat(0, inclusive=True),
        default=None,
        help="With --live: images (with their annotations) a second at most, 0: every frame (default 10; the "
        "decisions go out every frame).",
    ),
    click.Option(["--topic"], default=None, help="For a ROS 2 bag SOURCE: the image topic (default: its only one)."),
    click.Option(
        ["--camera-key"], default=None, help="For a LeRobot dataset SOURCE: the image feature (default: its only one)."
    ),
    click.Option(
        ["--episode"],
        type=click.IntRange(min=0),
        default=None,
        help="For a LeRobot dataset SOURCE: the episode (default: its only one).",
    ),
)


def _apply_run_options(values: Mapping[str, Any], parts: RunParts) -> RunParts:
    sources = {**parts.source_options, **{name: values[name] for name in ("topic", "camera_key", "episode")}}
    if values["live_image_hz"] is not None and values["live_address"] is None:
        raise UsageError("--live-image-hz: only with --live")
    factory = parts.recorder_factory
    face_blurs = None
    if values["record_path"] and values["live_address"] is not None:
        from recorder.privacy import one_face_blur

        face_blurs = one_face_blur()  # record.blur_faces: the recording and the live stream share each frame's search
    if values["record_path"]:
        from recorder.writer import recorder_factory

        # one rule with run's own outputs (--overwrite is run's), before the models load
        check_outputs({**values["outputs"], "--record": values["record_path"]}, values["overwrite"], values["inputs"])

        factory = recorder_factory(
            Path(values["record_path"]),
            values["target_text"],
            values["overwrite"],
            values["attach_models"],
            face_blurs=face_blurs,
        )
    if values["live_address"] is not None:
        from recorder.live import LIVE_IMAGE_HZ, LiveAddress, LiveViewFactory
        from recorder.tee import tee_factory

        image_hz = LIVE_IMAGE_HZ if values["live_image_hz"] is None else values["live_image_hz"]
        address = LiveAddress.parse(values["live_address"])
        # the server binds now, before the models load
        live = LiveViewFactory.serving(address, image_hz=image_hz, face_blurs=face_blurs)
        click.echo(f"live view: {live.server.url} (Foxglove: Open connection -> Foxglove WebSocket)", err=True)
        factory = live if factory is None else tee_factory(live, factory)  # live first: it never waits
    return dataclasses.replace(parts, recorder_factory=factory, source_options=sources)


PLUGIN = Plugin(
    commands=(info, recover, export),
    extensions=(Extension("run", _RUN_OPTIONS, _apply_run_options),),
)
