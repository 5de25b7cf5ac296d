"""`carpe report`: one self-contained HTML page about a recorded session (and, with `vs`, another beside it).

The page shows what the CARPE-ID papers plot for a run: the target's distance d against its threshold
lambda_d over time (Fig. 2), which MOT ID is followed frame by frame and why, the re-ID delay and
tracking-length histograms (Fig. 3), the target crop at every re-identification and the metrics of
`replay.metrics.evaluate` when ground truth is given.

Everything is inline (plots as PNG and crops as JPEG `data:` URIs, CSS in a <style>), so the file can be
mailed or attached to a CI run. The page is a function of its inputs: plots are drawn with matplotlib's
default style whatever the user's matplotlibrc says, PNGs carry no Software/date metadata, and the HTML
holds no generation time, so two reports of the same inputs are byte-identical.
"""

from __future__ import annotations

import base64
import html
import io
import json
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import matplotlib.style
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

from carpe.types import DECISION_SOURCES, Decision
from recorder import codec
from recorder.format import TOPIC_TRACKS
from recorder.session import Session, SessionError, decode_image
from replay.engine import config_changes

# TABLE_ROWS and format_cell: the rows and cell format of `format_table`, so that the page and `carpe eval` agree
from replay.metrics import (
    TABLE_ROWS,
    EvalResult,
    evaluate,
    format_cell,
    iou,
    load_gt_boxes,
    load_mot_gt,
    load_mot_others,
)

MAX_CROPS = 24  # crops per session: a page stays a few MB even for a long session
CROP_HEIGHT = 128  # pixels
IOU_THRESHOLD = 0.5  # the frame outcome band uses evaluate's default
_DPI = 100
_COLUMN_WIDTH_IN = {1: 12.8, 2: 6.4}  # figure width per column count: the page is about 1300 px wide

SOURCE_COLOURS = {"mot": "#1f77b4", "face": "#9467bd", "reid": "#2ca02c", "none": "#7f7f7f"}
OUTCOME_COLOURS = {
    "correct": "#2ca02c",
    "wrong": "#d62728",
    "missed": "#ff7f0e",
    "wrong (gt absent)": "#8c564b",
}
_REID_COLOUR, _DROP_COLOUR = "#2ca02c", "#d62728"
_DISTANCE_COLOUR, _THRESHOLD_COLOUR = "#1f77b4", "#ff7f0e"

SECTIONS = (
    "Target distance and threshold over time",
    "Target timeline",
    "Re-ID delays and tracking lengths",
    "Crops at each re-identification",
    "Metrics",
)


# -- what is read --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GroundTruth:
    boxes: dict[int, tuple[float, float, float, float]]  # 0-based frame -> the target's x1y1x2y2
    others: dict[int, list[tuple[float, float, float, float]]] | None  # everybody else, when known
    description: str


@dataclass(frozen=True)
class Crop:
    frame: int
    seconds: float
    target_id: int
    distance: float | None
    threshold: float | None
    jpeg: bytes


@dataclass(frozen=True)
class SessionData:
    """One session's decisions, tracks, figures and crops: everything the page shows of it."""

    label: str  # "A" or "B"
    session: Session
    decisions: list[tuple[Decision, str]]
    track_ids: dict[int, tuple[int, ...]]  # frame -> every confirmed track id
    num_frames: int
    result: EvalResult  # with an empty gt when there is none: only the tracking lengths then mean something
    outcomes: list[str] | None  # per frame, with gt (see `frame_outcomes`)
    crops: list[Crop]
    reid_frames: int  # every "reid" event, also those beyond MAX_CROPS

    @property
    def name(self) -> str:
        return self.session.path.name

    @property
    def fps(self) -> float:
        return self.session.fps

    def per_frame_targets(self) -> list[int | None]:
        """The reported target per frame 0 .. num_frames - 1 (None also for a frame without a record)."""
        targets: list[int | None] = [None] * self.num_frames
        for decision, _ in self.decisions:
            targets[decision.frame] = decision.target_id
        return targets


def load_ground_truth(
    gt: str | Path | None, target_ids: Sequence[int] | None, gt_boxes: str | Path | None
) -> GroundTruth | None:
    """The target's boxes from a MOT gt file (with its target ids) or a per-frame boxes file; None without."""
    if gt is not None and gt_boxes is not None:
        raise ValueError("give gt (with target_ids) or gt_boxes, not both")
    if gt is not None:
        if not target_ids:
            raise ValueError("gt needs target_ids (the gt ids of the target person, e.g. 1,19)")
        ids = [int(v) for v in target_ids]
        description = f"{Path(gt).name}, ids {','.join(map(str, ids))}"
        return GroundTruth(load_mot_gt(gt, ids), load_mot_others(gt, ids), description)
    if gt_boxes is not None:
        return GroundTruth(load_gt_boxes(gt_boxes), None, Path(gt_boxes).name)
    return None


def read_track_ids(session: Session) -> dict[int, tuple[int, ...]]:
    """frame -> the confirmed track ids of that frame (the grey background of the timeline)."""
    ids: dict[int, tuple[int, ...]] = {}
    for _, _, _, message in session.raw_messages([TOPIC_TRACKS]):
        tracks = codec.tracks_from_pb(message)
        ids[tracks.frame_index] = tuple(int(v) for v in tracks.ids)
    return ids


def frame_outcomes(decisions: list[tuple[Decision, str]], gt: GroundTruth, num_frames: int) -> list[str]:
    """Per frame: correct / wrong / missed / "wrong (gt absent)" / "absent" (nothing to find, nothing reported).

    The same rule as `evaluate`, on the same rounded boxes (the decisions-file records), so that the band
    and the metrics table count the same frames."""
    boxes = {d.frame: d.to_json_dict()["box"] for d, _ in decisions}
    outcomes = []
    for t in range(num_frames):
        box, target = boxes.get(t), gt.boxes.get(t)
        if target is None:
            outcomes.append("absent" if box is None else "wrong (gt absent)")
        elif box is None:
            outcomes.append("missed")
        else:
            outcomes.append("correct" if iou(box, target) >= IOU_THRESHOLD else "wrong")
    return outcomes


def _image_or_none(message) -> np.ndarray | None:
    """The recorded image as BGR pixels, or None when it does not decode (the report shows no crop then)."""
    try:
        return decode_image(message)
    except SessionError:
        return None


def crop_target(image: np.ndarray, box: Sequence[float], height: int = CROP_HEIGHT) -> bytes | None:
    """The box with a 10 % margin, clipped to the image, scaled to `height` pixels, as JPEG bytes."""
    x1, y1, x2, y2 = (float(v) for v in box)
    mx, my = 0.1 * (x2 - x1), 0.1 * (y2 - y1)
    h, w = image.shape[:2]
    left, top = max(0, int(x1 - mx)), max(0, int(y1 - my))
    right, bottom = min(w, int(np.ceil(x2 + mx))), min(h, int(np.ceil(y2 + my)))
    if right - left < 2 or bottom - top < 2:
        return None  # the box lies outside the image
    crop = image[top:bottom, left:right]
    width = max(1, round(crop.shape[1] * height / crop.shape[0]))
    ok, data = cv2.imencode(".jpg", cv2.resize(crop, (width, height), interpolation=cv2.INTER_AREA))
    return data.tobytes() if ok else None


def read_crops(session: Session, decisions: list[tuple[Decision, str]], limit: int = MAX_CROPS) -> list[Crop]:
    """The target crop of the first `limit` re-identifications, decoding only those frames' images."""
    topic = session.image_topic()
    wanted = {d.frame: d for d, event in decisions if event == "reid" and d.box is not None}
    wanted = {frame: wanted[frame] for frame in sorted(wanted)[:limit]}
    if topic is None or not wanted:
        return []
    crops: dict[int, Crop] = {}
    last = max(wanted)
    for _, sequence, _, message in session.raw_messages([topic]):
        if sequence > last:
            break  # file order is frame order: nothing wanted is left
        decision = wanted.get(sequence)
        image = None if decision is None or sequence in crops else _image_or_none(message)
        jpeg = None if image is None else crop_target(image, decision.box)
        if jpeg is not None:
            crops[sequence] = Crop(
                sequence, sequence / session.fps, decision.target_id, decision.distance, decision.threshold, jpeg
            )
    return [crops[frame] for frame in sorted(crops)]


def read_session(path: str | Path, label: str, gt: GroundTruth | None) -> SessionData:
    """Open, read and score one session (SessionError propagates: the caller says what is wrong)."""
    session = Session(path)
    decisions = sorted(session.decisions(), key=lambda item: item[0].frame)
    num_frames = decisions[-1][0].frame + 1 if decisions else 0
    # evaluate with an empty gt is valid: its tracking lengths depend on the decisions alone.
    boxes = gt.boxes if gt is not None else {}
    others = gt.others if gt is not None else None
    result = evaluate([d for d, _ in decisions], boxes, session.fps, num_frames, IOU_THRESHOLD, others)
    return SessionData(
        label=label,
        session=session,
        decisions=decisions,
        track_ids=read_track_ids(session),
        num_frames=num_frames,
        result=result,
        outcomes=None if gt is None else frame_outcomes(decisions, gt, num_frames),
        crops=read_crops(session, decisions),
        reid_frames=sum(1 for _, event in decisions if event == "reid"),
    )


# -- plots -----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Limits:
    """Axis ranges shared by the columns, so that two sessions are compared at a glance."""

    seconds: float
    distance: float
    max_id: int
    delay: float
    length: float

    @staticmethod
    def of(sessions: Sequence[SessionData]) -> Limits:
        values = [v for s in sessions for d, _ in s.decisions for v in (d.distance, d.threshold) if v is not None]
        ids = [i for s in sessions for frame in s.track_ids.values() for i in frame]
        ids += [d.target_id for s in sessions for d, _ in s.decisions if d.target_id is not None]
        return Limits(
            seconds=max([s.num_frames / s.fps for s in sessions] + [1.0]),
            distance=1.05 * max(values + [1.0]),
            max_id=max(ids + [1]),
            delay=max([w for s in sessions for w in recovered_delays(s.result)] + [1.0]),
            length=max(list(sum((s.result.tracking_lengths_s for s in sessions), ())) + [1.0]),
        )


def recovered_delays(result: EvalResult) -> list[float]:
    """The re-ID delays (seconds) of the waits that ended with the target followed again."""
    return [w.frames / result.fps for w in result.waits if w.end is not None]


def runs(values: Sequence) -> Iterator[tuple[int, int, object]]:
    """(start, length, value) of each run of equal neighbours."""
    start = 0
    for t in range(1, len(values) + 1):
        if t == len(values) or values[t] != values[start]:
            yield start, t - start, values[start]
            start = t


def png_data_uri(figure: Figure) -> str:
    """The figure as an inline PNG; no Software text chunk (matplotlib writes none with a date) so bytes repeat."""
    buffer = io.BytesIO()
    FigureCanvasAgg(figure)  # Agg without pyplot: no global figure registry, no display, no backend switch
    figure.savefig(buffer, format="png", dpi=_DPI, metadata={"Software": None})
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


def _new_figure(columns: int, height_in: float) -> Figure:
    return Figure(figsize=(_COLUMN_WIDTH_IN[columns], height_in), dpi=_DPI, layout="constrained")


def _shade_no_target(ax, data: SessionData, label: str | None = "no target") -> None:
    for start, length, target in runs(data.per_frame_targets()):
        if target is None:
            ax.axvspan(start / data.fps, (start + length) / data.fps, color="0.88", lw=0, label=label, zorder=0)
            label = None  # one legend entry


def _event_markers(ax, data: SessionData) -> None:
    styles = {"reid": (_REID_COLOUR, "-", "re-identification"), "drop": (_DROP_COLOUR, ":", "drop")}
    labelled: set[str] = set()
    for decision, event in data.decisions:
        if event in styles:
            colour, style, label = styles[event]
            ax.axvline(
                decision.frame / data.fps, color=colour, ls=style, lw=1.2, label=None if event in labelled else label
            )
            labelled.add(event)


def plot_distance(data: SessionData, limits: Limits, columns: int) -> str:
    """Fig. 2 of the CARPE-ID paper: d and lambda_d over time, with re-ID and drop markers."""
    figure = _new_figure(columns, 3.4)
    ax = figure.add_subplot()
    t = np.array([d.frame / data.fps for d, _ in data.decisions])
    d = np.array([np.nan if x.distance is None else x.distance for x, _ in data.decisions], float)
    lam = np.array([np.nan if x.threshold is None else x.threshold for x, _ in data.decisions], float)
    _shade_no_target(ax, data)
    ax.plot(t, d, color=_DISTANCE_COLOUR, lw=1.3, label="d (target distance)")
    ax.plot(t, lam, color=_THRESHOLD_COLOUR, lw=1.3, ls="--", label=r"$\lambda_d$ (threshold)")
    _event_markers(ax, data)
    ax.set(xlim=(0, limits.seconds), ylim=(0, limits.distance), xlabel="time (s)", ylabel="distance (eq. 1)")
    ax.set_title(f"{data.label}: {data.name}", fontsize=10)
    figure.legend(loc="outside lower center", ncol=5, fontsize=8, frameon=False)  # below: never over the data
    return png_data_uri(figure)


def _outcome_band(ax, data: SessionData) -> None:
    """Two rows under the timeline: where the gt target is visible, and how each frame was scored."""
    assert data.outcomes is not None
    visible = [o in ("correct", "wrong", "missed") for o in data.outcomes]
    for start, length, value in runs(visible):
        if value:
            ax.broken_barh([(start / data.fps, length / data.fps)], (1.1, 0.8), color="0.35", lw=0)
    for start, length, outcome in runs(data.outcomes):
        if outcome in OUTCOME_COLOURS:
            ax.broken_barh([(start / data.fps, length / data.fps)], (0.1, 0.8), color=OUTCOME_COLOURS[outcome], lw=0)
    ax.set(ylim=(0, 2), yticks=[0.5, 1.5], yticklabels=["outcome", "gt visible"], xlabel="time (s)")


def plot_timeline(data: SessionData, limits: Limits, columns: int) -> str:
    """Per frame the reported MOT ID coloured by its source, over every track present (grey)."""
    with_gt = data.outcomes is not None
    figure = _new_figure(columns, 4.6 if with_gt else 3.8)
    grid = figure.add_gridspec(2 if with_gt else 1, 1, height_ratios=[5, 1] if with_gt else [1])
    ax = figure.add_subplot(grid[0])
    xs = [frame / data.fps for frame, ids in sorted(data.track_ids.items()) for _ in ids]
    ys = [i for _, ids in sorted(data.track_ids.items()) for i in ids]
    ax.scatter(xs, ys, s=6, marker="s", color="0.82", lw=0, label="tracks present", zorder=1)
    t = np.array([d.frame / data.fps for d, _ in data.decisions])
    ids = np.array([0 if d.target_id is None else d.target_id for d, _ in data.decisions], float)
    ax.step(t, np.where(ids > 0, ids, np.nan), where="post", color="0.45", lw=0.7, zorder=2)
    sources = np.array([d.source for d, _ in data.decisions])
    for source in DECISION_SOURCES:
        mask = sources == source
        if mask.any():
            ax.scatter(
                t[mask],
                ids[mask],
                s=12,
                color=SOURCE_COLOURS[source],
                lw=0,
                label="none (row 0)" if source == "none" else source,
                zorder=3,
            )
    top = limits.max_id + 1
    ax.set(xlim=(0, limits.seconds), ylim=(-0.8, top + 0.5), ylabel="MOT ID (0: none)")
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(f"{data.label}: {data.name}", fontsize=10)
    handles = ax.get_legend_handles_labels()[0]
    if with_gt:
        band = figure.add_subplot(grid[1], sharex=ax)
        _outcome_band(band, data)
        ax.tick_params(labelbottom=False)
        handles += [Patch(color=c, label=o) for o, c in OUTCOME_COLOURS.items()]
    else:
        ax.set_xlabel("time (s)")
    ncol = 9 if columns == 1 else 5
    figure.legend(handles=handles, loc="outside lower center", ncol=ncol, fontsize=8, frameon=False, markerscale=1.8)
    return png_data_uri(figure)


def _histogram(ax, values: Sequence[float], upper: float, fps: float, title: str, colour: str) -> None:
    bins = np.linspace(0, max(upper, 1 / fps) * 1.0001, 13)
    ax.hist(values, bins=bins, color=colour, edgecolor="white")
    ax.set(xlim=(0, bins[-1]), xlabel="seconds", ylabel="count", title=title)
    if not values:
        ax.text(0.5, 0.5, "none", transform=ax.transAxes, ha="center", va="center", color="0.4")


def plot_histograms(data: SessionData, limits: Limits, columns: int, with_gt: bool) -> str:
    """Fig. 3 of the paper: re-ID delays (needs gt) and tracking lengths."""
    figure = _new_figure(columns, 3.0)
    left, right = figure.subplots(1, 2)
    if with_gt:
        delays = recovered_delays(data.result)
        _histogram(left, delays, limits.delay, data.fps, f"re-ID delay ({len(delays)} recovered)", _REID_COLOUR)
    else:
        left.set_axis_off()
        left.text(0.5, 0.5, "re-ID delay needs ground truth\n(gt + target ids, or gt boxes)", ha="center", va="center")
    lengths = list(data.result.tracking_lengths_s)
    _histogram(right, lengths, limits.length, data.fps, f"tracking length ({len(lengths)} runs)", _DISTANCE_COLOUR)
    figure.suptitle(f"{data.label}: {data.name}", fontsize=10)
    return png_data_uri(figure)


# -- HTML ------------------------------------------------------------------------------------------------

_CSS = """
body{font-family:system-ui,sans-serif;margin:20px;color:#222;max-width:1360px}
h1{font-size:22px}h2{font-size:18px;margin-top:28px;border-bottom:1px solid #ccc}h3{font-size:14px;margin:6px 0}
.cols{display:grid;gap:16px}.cols1{grid-template-columns:minmax(0,1fr)}.cols2{grid-template-columns:repeat(2,minmax(0,1fr))}
img.plot{width:100%;height:auto;display:block}
table{border-collapse:collapse;font-size:13px}td,th{border:1px solid #ddd;padding:3px 8px;text-align:left}
td.num{text-align:right;font-variant-numeric:tabular-nums}th{background:#f4f4f4}
.crops{display:flex;flex-wrap:wrap;gap:8px}figure{margin:0;font-size:11px;text-align:center}
figure img{height:128px;display:block;margin:auto;border:1px solid #aaa}.note{color:#666;font-style:italic}
.compare{background:#f4f8ff;border:1px solid #bcd;padding:8px}
"""


def _e(value: object) -> str:
    return html.escape(str(value), quote=True)


def _number(value: float | None, fmt: str = ".3f") -> str:
    return "-" if value is None else format(value, fmt)


def _table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    """An HTML table; cells after the first are numbers, right-aligned; a label's leading spaces indent it."""
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = "".join(
        f"<tr><th{_indent(str(row[0]))}>{_e(str(row[0]).strip())}</th>"
        + "".join(f'<td class="num">{_e(c)}</td>' for c in row[1:])
        + "</tr>"
        for row in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def _indent(label: str) -> str:
    spaces = len(label) - len(label.lstrip(" "))
    return f' style="padding-left:{8 + 8 * spaces}px"' if spaces else ""


def _columns(cells: Sequence[str]) -> str:
    return f'<div class="cols cols{len(cells)}">' + "".join(f"<div>{cell}</div>" for cell in cells) + "</div>"


def _lineage_text(lineage: dict[str, str]) -> str:
    changes = json.loads(lineage.get("changes", "{}") or "{}")
    changed = ", ".join(f"{key}: {a!r} -> {b!r}" for key, (a, b) in changes.items()) or "none"
    return f"replay of {lineage.get('input', '?')} from stage {lineage.get('replayed_from', '?')}; changes: {changed}"


def format_header(data: SessionData, gt: GroundTruth | None) -> str:
    """What the session is: file, source, frames, fps, target, carpe version, lineage."""
    info = data.session.session
    rows = [
        ("file", data.name),
        ("source", info.get("source", "?")),
        ("size", f"{info.get('width', '?')}x{info.get('height', '?')}"),
        ("frames", len(data.decisions)),
        ("fps", f"{data.fps:g}"),
        ("target", info.get("target", "?")),
        ("carpe version", info.get("carpe_version", "?")),
        ("ground truth", gt.description if gt is not None else "none"),
    ]
    lineage = data.session.metadata.get("carpe.lineage")
    if lineage:
        rows.append(("lineage", _lineage_text(lineage)))
    body = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows)
    return f"<h3>{_e(data.label)}: {_e(data.name)}</h3><table>{body}</table>"


def format_config_changes(a: SessionData, b: SessionData) -> str:
    changes = config_changes(a.session.config, b.session.config)
    if not changes:
        return "<p>Both sessions were run with the same config.</p>"
    rows = [(key, json.dumps(x), json.dumps(y)) for key, (x, y) in changes.items()]
    return "<h3>Config values that differ</h3>" + _table(["key", f"A: {a.name}", f"B: {b.name}"], rows)


def format_comparison(a: SessionData, b: SessionData) -> str:
    """How often the two sessions follow the same MOT ID, and the first frame where they do not."""
    targets_a = {d.frame: d for d, _ in a.decisions}
    targets_b = {d.frame: d for d, _ in b.decisions}
    common = sorted(targets_a.keys() & targets_b.keys())
    differ = [f for f in common if targets_a[f].target_id != targets_b[f].target_id]
    if not common:
        return '<p class="compare">The two sessions have no frame in common.</p>'
    text = (
        f"The target agrees in {len(common) - len(differ)} of {len(common)} common frames "
        f"({100 * (len(common) - len(differ)) / len(common):.1f} %); "
    )
    if differ:
        f = differ[0]

        def said(d: Decision) -> str:
            return "none" if d.target_id is None else f"id {d.target_id} ({d.source})"

        text += f"first divergence at frame {f} ({f / a.fps:.2f} s): A {said(targets_a[f])}, B {said(targets_b[f])}."
    else:
        text += "no divergence."
    return f'<p class="compare">{_e(text)}</p>'


def format_crops(data: SessionData) -> str:
    if data.session.image_topic() is None:
        return f"<h3>{_e(data.label)}: {_e(data.name)}</h3><p class='note'>This session has no recorded images.</p>"
    if not data.reid_frames:
        return f"<h3>{_e(data.label)}: {_e(data.name)}</h3><p class='note'>No re-identification in this session.</p>"
    figures = []
    for crop in data.crops:
        uri = "data:image/jpeg;base64," + base64.b64encode(crop.jpeg).decode("ascii")
        caption = (
            f"frame {crop.frame} · {crop.seconds:.2f} s · id {crop.target_id}<br>"
            f"d {_number(crop.distance)} · λd {_number(crop.threshold)}"
        )
        figures.append(
            f'<figure><img src="{uri}" alt="target at frame {crop.frame}"><figcaption>{caption}</figcaption></figure>'
        )
    shown = f" (the first {len(data.crops)} shown)" if len(data.crops) < data.reid_frames else ""
    head = f"<h3>{_e(data.label)}: {_e(data.name)}: {data.reid_frames} re-identifications{shown}</h3>"
    return head + f'<div class="crops">{"".join(figures)}</div>'


def format_metrics(sessions: Sequence[SessionData], with_gt: bool) -> str:
    """evaluate's figures as `format_table` shows them, or without gt what the decisions alone tell."""
    header = ["metric", *(f"{s.label}: {s.name}" for s in sessions)]
    if with_gt:
        rows = [
            [label, *(format_cell(getattr(s.result, key), fmt) for s in sessions)] for label, key, fmt in TABLE_ROWS
        ]
        return _table(header, rows)
    return _table(header, _decision_rows(sessions)) + "<p class='note'>Scores and re-ID delays need ground truth.</p>"


def _decision_rows(sessions: Sequence[SessionData]) -> list[list[object]]:
    sources = [Counter(d.source for d, _ in s.decisions) for s in sessions]
    events = [Counter(e for _, e in s.decisions if e) for s in sessions]
    with_target = [sum(1 for d, _ in s.decisions if d.target_id is not None) for s in sessions]
    rows: list[list[object]] = [
        ["frames", *(len(s.decisions) for s in sessions)],
        ["frames with target", *with_target],
        ["seconds with target", *(f"{n / s.fps:.1f}" for n, s in zip(with_target, sessions, strict=True))],
    ]
    rows += [[f"source {name}", *(c.get(name, 0) for c in sources)] for name in DECISION_SOURCES]
    rows += [[f"event {name}", *(c.get(name, 0) for c in events)] for name in sorted(set().union(*events))]
    rows += [
        ["re-identifications", *(s.reid_frames for s in sessions)],
        ["tracking runs", *(len(s.result.tracking_lengths_s) for s in sessions)],
        ["tracking length mean s", *(_number(s.result.tracking_length_mean_s, ".2f") for s in sessions)],
        ["tracking length max s", *(_number(s.result.tracking_length_max_s, ".2f") for s in sessions)],
    ]
    return rows


def _plots_section(title: str, images: Sequence[str]) -> str:
    cells = [f'<img class="plot" src="{uri}" alt="{_e(title)}">' for uri in images]
    return f"<h2>{_e(title)}</h2>{_columns(cells)}"


def render_page(sessions: Sequence[SessionData], gt: GroundTruth | None, plots: dict[str, list[str]]) -> str:
    """The whole page; `plots`: section title -> one PNG data URI per session."""
    names = " vs ".join(s.name for s in sessions)
    parts = [
        f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>carpe report: {_e(names)}</title>",
        f"<style>{_CSS}</style></head><body><h1>carpe report: {_e(names)}</h1>",
        _columns([format_header(s, gt) for s in sessions]),
    ]
    if len(sessions) == 2:
        parts += [format_comparison(*sessions), format_config_changes(*sessions)]
    for title, images in plots.items():
        parts.append(_plots_section(title, images))
    parts.append(f"<h2>{_e(SECTIONS[3])}</h2>" + _columns([format_crops(s) for s in sessions]))
    parts.append(f"<h2>{_e(SECTIONS[4])}</h2>" + format_metrics(sessions, gt is not None))
    parts.append("</body></html>\n")
    return "\n".join(parts)


# -- the entry point ---------------------------------------------------------------------------------------


def _write_atomically(out: Path, text: str) -> None:
    """A temporary file beside `out`, renamed over it: a reader never sees half a report."""
    temporary = out.with_name(f".{out.name}.partial")
    try:
        temporary.write_text(text, encoding="utf-8", newline="\n")
        temporary.replace(out)
    finally:
        temporary.unlink(missing_ok=True)


def write_report(
    session: str | Path,
    out: str | Path,
    *,
    gt: str | Path | None = None,
    target_ids: list[int] | None = None,
    gt_boxes: str | Path | None = None,
    vs: str | Path | None = None,
    progress: bool = False,
) -> Path:
    """Write the HTML report of `session` (beside `vs` when given) to `out`, replacing it; returns `out`."""
    from tqdm import tqdm

    out = Path(out)
    inputs = [Path(session)] + ([Path(vs)] if vs is not None else [])
    if any(out.resolve() == path.resolve() for path in inputs):
        raise ValueError(f"{out}: the report must not overwrite an input session")
    if not out.parent.is_dir():
        raise ValueError(f"cannot write {out}: folder {out.parent} does not exist")
    with tqdm(total=2 + len(inputs) + 3, unit="step", desc="carpe report", disable=not progress) as bar:
        truth = load_ground_truth(gt, target_ids, gt_boxes)
        bar.update(1)
        sessions = []
        for label, path in zip("AB", inputs, strict=False):
            sessions.append(read_session(path, label, truth))
            bar.update(1)
        limits, columns = Limits.of(sessions), len(sessions)
        plots: dict[str, list[str]] = {}
        with matplotlib.style.context("default"):  # the user's matplotlibrc must not change the page
            plots[SECTIONS[0]] = [plot_distance(s, limits, columns) for s in sessions]
            bar.update(1)
            plots[SECTIONS[1]] = [plot_timeline(s, limits, columns) for s in sessions]
            bar.update(1)
            plots[SECTIONS[2]] = [plot_histograms(s, limits, columns, truth is not None) for s in sessions]
            bar.update(1)
        _write_atomically(out, render_page(sessions, truth, plots))
        bar.update(1)
    return out
