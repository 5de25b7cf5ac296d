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
import json
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import matplotlib.style

from carpe.errors import UsageError
from carpe.files import atomic_output
from carpe.types import DECISION_SOURCES, Decision
from recorder.session import Session
from replay.engine import config_changes
from replay.groundtruth import GroundTruth, load_ground_truth, mismatch

# TABLE_ROWS and format_cell: the rows and cell format of `format_table`, so that the page and `carpe eval` agree
from replay.metrics import TABLE_ROWS, format_cell
from replay.report_data import SessionData, read_session
from replay.report_plots import Limits, plot_distance, plot_histograms, plot_timeline

SECTIONS = (
    "Target distance and threshold over time",
    "Target timeline",
    "Re-ID delays and tracking lengths",
    "Crops at each re-identification",
    "Metrics",
)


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


def write_report(
    session: str | Path,
    out: str | Path,
    *,
    gt: str | Path | None = None,
    target_ids: list[int] | None = None,
    gt_boxes: str | Path | None = None,
    vs: str | Path | None = None,
    progress: bool = False,
    overwrite: bool = False,
    force: bool = False,
) -> Path:
    """Write the HTML report of `session` (beside `vs` when given) to `out`; returns `out`. An existing `out` is
    refused unless `overwrite`; a gt that is not of the sessions' video (replay.groundtruth.mismatch) or a `vs` of
    another recording (replay.diff.recording_mismatch) unless `force`."""
    from carpe.progress import progress as progress_bar

    out = Path(out)
    inputs = [Path(session)] + ([Path(vs)] if vs is not None else [])
    if any(out.resolve() == path.resolve() for path in inputs):
        raise UsageError(f"{out}: the report must not overwrite an input session")
    if out.exists() and not overwrite:
        raise UsageError(f"{out}: exists (pass --overwrite to replace it)")
    if not out.parent.is_dir():
        raise UsageError(f"cannot write {out}: folder {out.parent} does not exist")
    if vs is not None and not force:
        _check_one_recording(Session(session), Session(vs))
    truth = load_ground_truth(gt, target_ids, gt_boxes)
    with progress_bar(1 + len(inputs) + 3, "carpe report", "step", enabled=progress) as bar:
        sessions = []
        for label, path in zip("AB", inputs, strict=False):
            sessions.append(read_session(path, label, truth))
            if truth is not None and not force:
                _check_belongs(sessions[-1], truth)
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
        page = render_page(sessions, truth, plots)
        with atomic_output(out, overwrite=overwrite) as temporary:  # a reader never sees half a report
            temporary.write_text(page, encoding="utf-8", newline="\n")
        bar.update(1)
    return out


def _check_one_recording(a: Session, b: Session) -> None:
    """Side by side, frame by frame: only sessions of one recording (replay.diff.recording_mismatch)."""
    from replay.diff import recording_mismatch

    why = recording_mismatch(a, b)
    if why:
        raise UsageError(
            f"{a.path.name} and {b.path.name} are not sessions of one recording: {why} (pass --force to compare them)"
        )


def _check_belongs(data: SessionData, truth: GroundTruth) -> None:
    why = mismatch(truth, [decision.to_json_dict() for decision, _ in data.decisions], data.session.session)
    if why:
        raise UsageError(
            f"{data.name} is not of the video the gt annotates ({truth.description}): {why} "
            "(pass --force to report it anyway)"
        )
