"""For users' own CI: assert that a variant reproduces a golden session, or changes it only within bounds.

    from replay.testing import assert_reproduces, assert_variant

    def test_golden_session_still_reproduces():
        assert_reproduces("sessions/corridor.mcap")

    def test_higher_threshold_stays_close():
        assert_variant(
            "sessions/corridor.mcap",
            ["reid.threshold_k=2.2"],
            min_agreement_pct=95.0,
            gt="sessions/corridor_gt.txt", target_ids=[3],
            min_metrics={"visible_correct_pct": 75.0}, max_metrics={"wrong_pct_of_reported": 5.0},
        )

Every check replays the session (from the earliest changed stage) and fails with a message naming the
first frame or the figure that is out of bounds.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from carpe.errors import UsageError
from recorder.session import Session
from replay.diff import same_target
from replay.engine import Replay, ReplaySummary
from replay.groundtruth import load_mot_gt, load_mot_others
from replay.metrics import EvalResult, evaluate


@dataclass(frozen=True)
class VariantCheck:
    """What a variant did to a session: the replay, its agreement with the recording, and its figures."""

    replay: ReplaySummary
    agreement_pct: float  # frames following the same person as the recording (or no one in both)
    metrics: EvalResult | None  # with ground truth
    recorded_metrics: EvalResult | None  # the recording's own figures, with ground truth


def check_variant(
    session: str | Path,
    overrides: Sequence[str] = (),
    gt: str | Path | None = None,
    target_ids: Sequence[int] | None = None,
) -> VariantCheck:
    recorded_session = Session(session)
    recorded = recorded_session.decisions()
    summary = Replay(recorded_session, list(overrides)).run()
    agree = sum(same_target(a.box, b["box"]) for (a, _), b in zip(recorded, summary.decisions, strict=True))
    metrics = recorded_metrics = None
    if gt is not None:
        if not target_ids:
            raise UsageError("gt needs target_ids (the gt ids that are the target person)")
        boxes, others = load_mot_gt(gt, target_ids), load_mot_others(gt, target_ids)
        fps, frames = recorded_session.fps, len(recorded)
        metrics = evaluate(summary.decisions, boxes, fps, frames, others=others)
        recorded_metrics = evaluate([d for d, _ in recorded], boxes, fps, frames, others=others)
    return VariantCheck(summary, 100.0 * agree / max(1, len(recorded)), metrics, recorded_metrics)


def assert_reproduces(session: str | Path, overrides: Sequence[str] = ()) -> ReplaySummary:
    """The variant (default: the recorded one) decides every frame exactly as recorded."""
    summary = Replay(session, list(overrides)).run(verify=True)
    if not summary.verified:
        first = summary.first_difference
        raise AssertionError(
            f"{session}: {summary.differing_frames} of {summary.frames} frames differ; first at frame "
            f"{first['frame']}:\n  recorded {first['recorded']}\n  replayed {first['replayed']}"
        )
    return summary


def assert_variant(
    session: str | Path,
    overrides: Sequence[str],
    *,
    min_agreement_pct: float | None = None,
    gt: str | Path | None = None,
    target_ids: Sequence[int] | None = None,
    min_metrics: Mapping[str, float] | None = None,
    max_metrics: Mapping[str, float] | None = None,
) -> VariantCheck:
    """The variant stays within the stated bounds: agreement with the recording, and figures against gt
    (names of `replay.metrics.EvalResult` fields, e.g. visible_correct_pct, f1, wrong_pct_of_reported)."""
    check = check_variant(session, overrides, gt, target_ids)
    failures = []
    if min_agreement_pct is not None and check.agreement_pct < min_agreement_pct:
        failures.append(f"agreement with the recording {check.agreement_pct:.1f} % < {min_agreement_pct} %")
    if (min_metrics or max_metrics) and check.metrics is None:
        raise UsageError("min_metrics / max_metrics need gt and target_ids")
    for name, bound in (min_metrics or {}).items():
        value = getattr(check.metrics, name)
        if value is None or value < bound:
            failures.append(f"{name} = {value} < {bound} (recorded: {getattr(check.recorded_metrics, name)})")
    for name, bound in (max_metrics or {}).items():
        value = getattr(check.metrics, name)
        if value is None or value > bound:
            failures.append(f"{name} = {value} > {bound} (recorded: {getattr(check.recorded_metrics, name)})")
    if failures:
        raise AssertionError(f"{session} with {' '.join(overrides) or 'the recorded variant'}: " + "; ".join(failures))
    return check
