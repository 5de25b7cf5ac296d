"""`carpe info`: what a session holds, in one screen (or JSON)."""

from __future__ import annotations

from carpe.config import PipelineConfig
from recorder.format import TOPIC_DROPPED, TOPIC_IMAGE, TOPIC_RAW_IMAGE, TOPIC_SWAP, TOPIC_VIDEO
from recorder.index import SessionIndex
from recorder.session import Session


def _non_default(values: dict, defaults: dict, prefix: str = "") -> dict[str, object]:
    changed: dict[str, object] = {}
    for key, value in values.items():
        if isinstance(value, dict):
            changed.update(_non_default(value, defaults.get(key, {}), f"{prefix}{key}."))
        elif defaults.get(key) != value:
            changed[f"{prefix}{key}"] = value
    return changed


def _index_from_decisions(session: Session) -> SessionIndex:
    """The counts of a session without the writer's index (recovered, split, or from an earlier carpe)."""
    index = SessionIndex()
    for decision, event in session.decisions():
        index.add_decision(decision.frame, decision.target_id is not None, decision.source, event)
    return index


def session_info(session: Session) -> dict:
    """Everything `carpe info` shows, as plain data."""
    index = session.index or _index_from_decisions(session)  # the writer's counts: an hour is not read
    sources, events, with_target = index.sources, index.events, index.with_target
    fps = session.fps
    stats = session.statistics
    config = session.config
    attached = {a.name for a in session.attachments}
    return {
        "path": str(session.path),
        "bytes": session.path.stat().st_size,
        "carpe_version": session.session.get("carpe_version"),
        "schema_version": int(session.session["schema_version"]),
        "source": session.session.get("source"),
        "size": f"{session.session.get('width')}x{session.session.get('height')}",
        "fps": fps,
        "part": int(session.session.get("part", "0")),
        "started_at": session.session.get("started_at"),
        "ended": session.recording.get("ended", "unknown (no closing record: a recovered file)"),
        "duration_s": (stats.message_end_time - stats.message_start_time) / 1e9 if stats.message_count else 0.0,
        "first_frame": index.first_frame,
        "last_frame": index.last_frame,
        "frames": index.frames,  # every recorded frame has a decision
        "dropped_frames": session.count(TOPIC_DROPPED),
        # faces blurred in the images by the recorder (record.blur_faces); None: it blurred none (or a replay copied them)
        "faces_blurred": int(session.recording["faces_blurred"]) if "faces_blurred" in session.recording else None,
        "target": {
            "spec": session.session.get("target"),
            "frames_with_target": with_target,
            "seconds_with_target": with_target / fps if fps > 0 else None,
            "by_source": {name: sources.get(name, 0) for name in ("mot", "face", "reid", "none")},
            "reidentifications": events.get("reid", 0),
            "events": dict(sorted(events.items())),
        },
        "images": _images(session, config),
        "channels": [
            {"topic": c.topic, "schema": c.schema, "encoding": c.encoding, "messages": c.messages}
            for c in session.channels
        ],
        "cpu": None if session.cpu is None else session.cpu.to_dict() | {"describe": session.cpu.describe()},
        "models": {
            name: {"sha256": sha, "attached": any(a.startswith(f"models/{name}/") for a in attached)}
            for name, sha in sorted(session.models.items())
        },
        # online adaptation (`carpe run --adapt`): the weight swaps, without reading their weights
        "swaps": [
            {"frame": m.frame, "weights_sha256": m.weights_sha256, "round": m.round, "steps": m.steps, "loss": m.loss}
            for _, _, m in session.messages([TOPIC_SWAP])
        ],
        "attachments": [{"name": a.name, "media_type": a.media_type, "bytes": a.size} for a in session.attachments],
        "config": config.to_dict(),
        "config_changes": _non_default(config.to_dict(), PipelineConfig().to_dict()),
    }


_IMAGE_FORMATS = {TOPIC_VIDEO: "h264", TOPIC_IMAGE: "jpeg", TOPIC_RAW_IMAGE: "raw"}


def _images(session: Session, config: PipelineConfig) -> dict:
    """The camera channel: its topic and format, and how it was encoded (from the recorded config: reading the
    channel itself would read most of the file)."""
    topic = session.image_topic()
    if topic is None:
        return {"topic": None, "format": "none"}
    images = {"topic": topic, "format": _IMAGE_FORMATS[topic], "messages": session.count(topic)}
    if topic == TOPIC_VIDEO:
        images.update(keyframe_every=config.record.keyframe_every, crf=config.record.video_crf)
    elif topic == TOPIC_IMAGE:
        images.update(quality=config.record.jpeg_quality)
    return images


def _describe_images(images: dict) -> str:
    if images["topic"] is None:
        return "none (record.image_format = none)"
    text = f"{images['format']} on {images['topic']}, {images['messages']} frames"
    if images["format"] == "h264":
        return (
            text
            + f" (foxglove.CompressedVideo, a keyframe every {images['keyframe_every']} frames, crf {images['crf']})"
        )
    if images["format"] == "jpeg":
        return text + f" (foxglove.CompressedImage, quality {images['quality']})"
    return text + " (foxglove.RawImage, bgr8)"


def format_info(info: dict) -> str:
    target = info["target"]
    lines = [
        f"{info['path']}: {info['bytes'] / 1e6:.1f} MB, carpe {info['carpe_version']}, schema v{info['schema_version']}"
        + (f", part {info['part']}" if info["part"] else ""),
        f"  source      {info['source']}, {info['size']} at {info['fps']:g} fps",
        f"  recorded    {info['frames']} frames (frames {info['first_frame']}-{info['last_frame']}), "
        f"{info['duration_s']:.1f} s of source time, {info['dropped_frames']} dropped; ended: {info['ended']}"
        + (f"; faces blurred {info['faces_blurred']}" if info["faces_blurred"] is not None else ""),
        f"  started     {info['started_at']} (wall clock, for the record only)",
        f"  target      {target['spec']}: in {target['frames_with_target']} frames"
        + (f" ({target['seconds_with_target']:.1f} s)" if target["seconds_with_target"] is not None else "")
        + "; "
        + ", ".join(f"{k} {v}" for k, v in target["by_source"].items())
        + f"; {target['reidentifications']} re-identifications",
        "  events      " + (", ".join(f"{k} {v}" for k, v in target["events"].items()) or "none"),
        f"  images      {_describe_images(info['images'])}",
    ]
    if info["swaps"]:
        lines.append(
            f"  adaptation  {len(info['swaps'])} weight swap(s): "
            + ", ".join(f"frame {s['frame']} ({s['weights_sha256'][:12]}, {s['steps']} steps)" for s in info["swaps"])
        )
    lines.append("  channels")
    width = max((len(c["topic"]) for c in info["channels"]), default=10)
    for channel in info["channels"]:
        lines.append(f"    {channel['topic']:<{width}}  {channel['messages']:>7}  {channel['schema']}")
    lines.append("  models")
    for name, model in info["models"].items():
        lines.append(f"    {name:<34} sha256 {model['sha256'][:16]}  {'attached' if model['attached'] else ''}")
    cpu = info["cpu"]
    lines.append(f"  cpu         {cpu['describe'] if cpu else 'not recorded (a session of an earlier carpe)'}")
    if info["attachments"]:
        lines.append("  attachments")
        for attachment in info["attachments"]:
            lines.append(f"    {attachment['name']}  {attachment['bytes'] / 1e6:.1f} MB")
    changes = info["config_changes"]
    lines.append("  config      " + ("defaults, except:" if changes else "all defaults") + " (--json for all values)")
    for key, value in changes.items():
        lines.append(f"    {key} = {value!r}")
    return "\n".join(lines)
