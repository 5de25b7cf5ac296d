"""`carpe info`: what a session holds, in one screen (or JSON)."""

from __future__ import annotations

from collections import Counter

from carpe.config import PipelineConfig
from recorder.format import TOPIC_DROPPED, TOPIC_SWAP
from recorder.session import Session


def _non_default(values: dict, defaults: dict, prefix: str = "") -> dict[str, object]:
    changed: dict[str, object] = {}
    for key, value in values.items():
        if isinstance(value, dict):
            changed.update(_non_default(value, defaults.get(key, {}), f"{prefix}{key}."))
        elif defaults.get(key) != value:
            changed[f"{prefix}{key}"] = value
    return changed


def session_info(session: Session) -> dict:
    """Everything `carpe info` shows, as plain data."""
    decisions = session.decisions()
    sources = Counter(decision.source for decision, _ in decisions)
    events = Counter(event for _, event in decisions if event)
    with_target = sum(1 for decision, _ in decisions if decision.target_id is not None)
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
        "first_frame": decisions[0][0].frame if decisions else None,
        "last_frame": decisions[-1][0].frame if decisions else None,
        "frames": len(decisions),  # every recorded frame has a decision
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
