"""The figures of `carpe report`, each drawn with matplotlib (Agg, no pyplot) and returned as an inline PNG
whose bytes repeat for the same inputs (no Software/date metadata)."""

from __future__ import annotations

import base64
import io
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator

from carpe.types import DECISION_SOURCES
from replay.metrics import EvalResult
from replay.report_data import SessionData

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
    styles = {
        "reid": (_REID_COLOUR, "-", "re-identification"),
        "drop": (_DROP_COLOUR, ":", "drop"),
        "reject": (_DROP_COLOUR, "--", "rejected on probation"),
    }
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
