"""What this layer adds to `carpe run`: the `ros2:` source kind's options, and for a ros2: source (or any source with
--ros2-ns) the decisions published and the target chosen live over DDS."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import click

from carpe.cli import MAX_FRAMES, Extension, FiniteFloat, Plugin, RunParts, one_line_errors
from carpe.errors import UsageError

if TYPE_CHECKING:  # Cyclone DDS is loaded by a run that speaks ROS 2, not by every carpe command
    from ros2node.link import Ros2Link

_RUN_OPTIONS = (
    click.Option(
        ["--ros2-ns"],
        default=None,
        metavar="NAMESPACE",
        help="Publish the decisions under this ROS 2 namespace: NS/target_pose (geometry_msgs/PoseStamped), NS/tracks "
        "(vision_msgs/Detection2DArray), NS/target_present (std_msgs/Bool); take the target from NS/select_target "
        "(std_msgs/String) and NS/select_point (geometry_msgs/PointStamped). Default /carpe for a ros2: SOURCE; "
        "with another SOURCE, only when given.",
    ),
    click.Option(
        ["--ros2-frame-id"],
        default=None,
        help="frame_id of the published poses and tracks (default: the camera's header.frame_id; 'camera' for a "
        "SOURCE that is not a ROS 2 topic).",
    ),
    click.Option(
        ["--ros2-reliable"], is_flag=True, help="For a ros2: SOURCE: read with reliable QoS (default: sensor data)."
    ),
    click.Option(
        ["--ros2-every-frame"],
        is_flag=True,
        help="For a ros2: SOURCE: decide on every frame in order, holding the publisher back (reliable, keep all; "
        "for a bag played into carpe), instead of the newest frame, counting the ones skipped.",
    ),
    click.Option(
        ["--ros2-wait"],
        type=FiniteFloat(0, inclusive=True),
        default=None,
        metavar="SECONDS",
        help="For a ros2: SOURCE: how long to wait for a publisher, and for the next frame before the run ends "
        "(default 10; 0: for ever).",
    ),
)

_SOURCE_OPTIONS = ("ros2_reliable", "ros2_every_frame", "ros2_wait")


def _apply_run_options(values: Mapping[str, Any], parts: RunParts) -> RunParts:
    is_topic = str(values["source"]).startswith("ros2:")
    given = {name: values[name] for name in _SOURCE_OPTIONS if values[name] not in (None, False)}
    if not is_topic:
        for name in given:
            raise UsageError(f"--{name.replace('_', '-')} is for ros2: sources")
        if values["ros2_ns"] is None:
            if values["ros2_frame_id"] is not None:
                raise UsageError("--ros2-frame-id: only with a ros2: SOURCE or --ros2-ns")
            return parts
    from ros2node.link import Ros2Link

    link = Ros2Link(namespace=values["ros2_ns"] or "/carpe", frame_id=values["ros2_frame_id"])
    sources = dict(parts.source_options)
    if is_topic:
        sources.update(given, ros2_link=link)
    factory = link.publisher_factory() if parts.recorder_factory is None else _tee(link, parts.recorder_factory)
    return dataclasses.replace(
        parts, recorder_factory=factory, source_options=sources, switches_factory=link.selection_factory()
    )


def _tee(link: Ros2Link, other):
    from recorder.tee import tee_factory

    return tee_factory(link.publisher_factory(), other)  # the publisher first: a pose leaves before the recording


# -- carpe ros2 ... -----------------------------------------------------------------------------------


@click.group()
def ros2() -> None:
    """ROS 2 over DDS without ROS: play a video as a camera topic, list what the network publishes."""


@ros2.command("play")
@click.argument("source")
@click.option("--topic", default="/camera/image_raw", show_default=True, help="The ROS 2 image topic to publish.")
@click.option(
    "--fps",
    type=FiniteFloat(0, inclusive=True),
    default=None,
    help="Frames a second (default the source's; 0: as fast as they go).",
)
@click.option("--reliable", is_flag=True, help="Reliable QoS (default: sensor data, best effort).")
@click.option("--compressed", is_flag=True, help="sensor_msgs/CompressedImage (jpeg) instead of Image (bgr8).")
@click.option(
    "--stamps",
    type=click.Choice(["now", "source"]),
    default="now",
    show_default=True,
    help="header.stamp: the publication time (as a camera driver's) or the source's own stamps.",
)
@click.option("--frame-id", default="camera_optical_frame", show_default=True, help="header.frame_id.")
@click.option(
    "--window",
    type=click.IntRange(min=0),
    default=0,
    show_default=True,
    help="Hold back until carpe has decided all but WINDOW-1 of the frames sent (reads NS/tracks); 0: never wait.",
)
@click.option("--ns", "namespace", default="/carpe", show_default=True, help="carpe's namespace, for --window.")
@click.option("--max-frames", type=MAX_FRAMES, default=None, help="Stop after this many frames.")
@click.option(
    "--preload",
    is_flag=True,
    help="Decode every frame first (the player then costs what a camera driver does: DDS only; for measuring).",
)
@one_line_errors
def ros2_play(source, topic, fps, reliable, compressed, stamps, frame_id, window, namespace, max_frames, preload):
    """Publish SOURCE (a video, an image sequence, a bag) as a ROS 2 camera topic."""
    from carpe.sources import open_source
    from ros2node.player import play

    summary = play(
        open_source(source),
        topic,
        fps=fps,
        reliable=reliable,
        compressed=compressed,
        stamps=stamps,
        frame_id=frame_id,
        window=window,
        namespace=namespace,
        max_frames=max_frames,
    )
    click.echo(summary.describe())


@ros2.command("topics")
@click.option(
    "--seconds", type=FiniteFloat(0, inclusive=True), default=2.0, show_default=True, help="How long to listen."
)
@one_line_errors
def ros2_topics(seconds):
    """The topics published on ROS_DOMAIN_ID, with their types (from DDS discovery)."""
    import time

    from cyclonedds.domain import DomainParticipant

    from ros2node import wire
    from ros2node.camera import publications

    participant = DomainParticipant(wire.domain_id())
    time.sleep(seconds)
    for publication in publications(participant):
        click.echo(str(publication))


PLUGIN = Plugin(commands=(ros2,), extensions=(Extension("run", _RUN_OPTIONS, _apply_run_options),))
