"""Metrics, ground-truth loaders and the decisions file, on hand-computed cases and on the real PETS gt."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from carpe.boxes import iou
from carpe.decisions_io import DecisionsFormatError, DecisionsWriter, read_decisions, write_decisions
from carpe.types import Decision, TargetPose
from replay.groundtruth import load_gt_boxes, load_mot_gt
from replay.metrics import EvalResult, Wait, evaluate, format_table
from tests.conftest import PETS_DIR, PETS_GT, TUD_GT, needs_pets, needs_tud

T = (0.0, 0.0, 10.0, 10.0)  # the target's gt box in the hand-made sequences
P = (100.0, 0.0, 110.0, 10.0)  # somebody else


def rec(frame: int, target_id: int | None = None, box=None, source: str | None = None) -> dict:
    """A decisions record as read_decisions returns it."""
    if source is None:
        source = "none" if target_id is None else "mot"
    return {
        "frame": frame,
        "stamp_ns": frame * 100_000_000,
        "target_id": target_id,
        "box": None if box is None else list(box),
        "source": source,
        "distance": None,
        "threshold": None,
    }


# --- IoU --------------------------------------------------------------------------------------------


def test_iou_edge_cases():
    assert iou(T, T) == 1.0
    assert iou(T, P) == 0.0  # disjoint
    assert iou(T, (10, 0, 20, 10)) == 0.0  # sharing an edge is no overlap
    assert iou(T, (0, 0, 10, 5)) == 0.5  # half of T: 50 / 100, exactly the threshold
    assert iou(T, (5, 0, 15, 10)) == pytest.approx(50 / 150)  # half-shifted: 50 / (100 + 100 - 50)
    assert iou(T, (5, 5, 5, 5)) == 0.0  # zero area
    assert iou((5, 5, 5, 5), (5, 5, 5, 5)) == 0.0  # zero area, even with itself
    assert iou(T, (10, 10, 0, 0)) == 0.0  # inverted
    assert iou(T, (-5, -5, 15, 15)) == pytest.approx(100 / 400)  # T inside a box 4x its area


def test_iou_exactly_half_counts_as_correct():
    result = evaluate([rec(0, 1, (0, 0, 10, 5))], {0: T}, fps=1.0)
    assert (result.true_positives, result.wrong) == (1, 0)
    result = evaluate([rec(0, 1, (0, 0, 10, 4.99))], {0: T}, fps=1.0)
    assert (result.true_positives, result.wrong) == (0, 1)


# --- the 10-frame hand-computed sequence ---------------------------------------------------------------

# frame : gt      reported (id, box, source)   class   why
#   0   : T       1  T  mot                    TP
#   1   : T       1  T  mot                    TP
#   2   : T       2  P  mot                    wrong   tracker jumped to another person -> "lost" wait opens at 2
#   3   : T       2  P  mot                    wrong
#   4   : T       3  T  reid                   TP      re-identified -> wait closes, 2 frames
#   5   : absent  3  T  mot                    wrong   reported while the target is not there
#   6   : absent  -                            TN
#   7   : T       -                            missed  target reappears -> "reappear" wait opens at 7
#   8   : T       3  T  reid                   TP      wait closes, 1 frame
#   9   : T       -                            missed  lost again -> wait opens at 9, never closes (1 frame open)
SEQUENCE = [
    rec(0, 1, T),
    rec(1, 1, T),
    rec(2, 2, P),
    rec(3, 2, P),
    rec(4, 3, T, "reid"),
    rec(5, 3, T),
    rec(6),
    rec(7),
    rec(8, 3, T, "reid"),
    rec(9),
]
SEQUENCE_GT = {t: T for t in (0, 1, 2, 3, 4, 7, 8, 9)}
FPS = 2.0  # so that seconds = frames / 2


def test_hand_computed_sequence_counts():
    r = evaluate(SEQUENCE, SEQUENCE_GT, fps=FPS)
    assert r.frames == 10
    assert r.undecided_frames == 0
    assert r.visible_frames == 8  # all but 5 and 6
    assert r.reported_frames == 7  # 0-5 and 8
    assert r.true_positives == 4  # 0, 1, 4, 8
    assert r.true_negatives == 1  # 6
    assert r.correct == 5
    assert (r.wrong, r.wrong_visible, r.wrong_absent) == (3, 2, 1)  # 2, 3 (visible) and 5 (absent)
    assert r.missed == 2  # 7 and 9
    assert r.correct + r.wrong + r.missed == r.frames


def test_hand_computed_sequence_ratios():
    r = evaluate(SEQUENCE, SEQUENCE_GT, fps=FPS)
    assert r.visible_correct_pct == pytest.approx(50.0)  # 4 TP / 8 visible
    assert r.precision == pytest.approx(4 / 7)  # 4 TP / 7 reported
    assert r.recall == pytest.approx(0.5)
    assert r.f1 == pytest.approx(8 / 15)  # 2 * (4/7) * (1/2) / (4/7 + 1/2)
    assert r.wrong_pct_of_reported == pytest.approx(300 / 7)  # 3 wrong of 7 reported
    assert r.wrong_pct_of_frames == pytest.approx(30.0)  # 3 wrong of 10 frames


def test_hand_computed_sequence_switches_reids_delays_runs():
    r = evaluate(SEQUENCE, SEQUENCE_GT, fps=FPS)
    # ids 1 1 2 2 3 3 - - 3 -: 1 -> 2 and 2 -> 3; 3, null, 3 is not a switch.
    assert r.id_switches == 2
    assert r.reidentifications == 2  # frames 4 and 8
    assert r.waits == (
        Wait("lost", 2, 4, 2, "recovered"),
        Wait("reappear", 7, 8, 1, "recovered"),
        Wait("lost", 9, None, 1, "end"),
    )
    assert r.reid_delay_count == 2
    assert r.reid_delay_mean_s == pytest.approx(0.75)  # (2 + 1) frames / 2 waits / 2 fps
    assert r.reid_delay_max_s == pytest.approx(1.0)  # 2 frames / 2 fps
    assert r.unrecovered_waits == 1
    assert r.unrecovered_durations_s == (0.5,)  # open from 9 to the end (10): 1 frame
    # Runs of one id: 1 at 0-1, 2 at 2-3, 3 at 4-5, 3 at 8 (the null at 6-7 breaks the run).
    assert r.tracking_lengths_s == (1.0, 1.0, 1.0, 0.5)
    assert r.tracking_length_mean_s == pytest.approx(3.5 / 4)
    assert r.tracking_length_max_s == pytest.approx(1.0)


def test_wait_closed_when_target_leaves_view_and_new_wait_on_reappearance():
    # 0 TP; 1-2 wrong (lost at 1); 3-4 gt absent (wait closes unrecovered, open 2 frames);
    # 5 reappears and is followed at once (delay 0); frame 0 opens no wait (start of the sequence).
    decisions = [rec(0, 1, T), rec(1, 2, P), rec(2, 2, P), rec(3), rec(4), rec(5, 1, T)]
    r = evaluate(decisions, {0: T, 1: T, 2: T, 5: T}, fps=10.0)
    assert r.waits == (Wait("lost", 1, None, 2, "left_view"), Wait("reappear", 5, 5, 0, "recovered"))
    assert (r.reid_delay_count, r.reid_delay_mean_s, r.reid_delay_max_s) == (1, 0.0, 0.0)
    assert r.unrecovered_durations_s == (0.2,)
    assert r.id_switches == 2  # 1 -> 2 -> 1


def test_first_appearance_after_absent_start_is_a_wait():
    # gt absent in 0-1, target appears at 2, followed from 4: a "reappear" wait of 2 frames.
    decisions = [rec(0), rec(1), rec(2), rec(3), rec(4, 7, T)]
    r = evaluate(decisions, {2: T, 3: T, 4: T}, fps=4.0)
    assert r.waits == (Wait("reappear", 2, 4, 2, "recovered"),)
    assert r.reid_delay_mean_s == pytest.approx(0.5)


def test_id_switch_ignores_null_gaps():
    decisions = [rec(0, 5, T), rec(1), rec(2, 5, T), rec(3), rec(4, 7, T), rec(5, 7, T)]
    r = evaluate(decisions, {}, fps=1.0)
    assert r.id_switches == 1  # 5 . 5 . 7 7: only 5 -> 7
    assert r.tracking_lengths_s == (1.0, 1.0, 2.0)
    assert (r.reported_frames, r.wrong_absent, r.visible_frames) == (4, 4, 0)
    assert r.precision == 0.0 and r.recall is None and r.visible_correct_pct is None
    assert r.f1 == 0.0  # 2 * 0 / (4 reported + 0 visible)


def test_missing_decision_frames_count_as_nothing_reported_and_break_runs():
    # No record for frame 1; gt runs to frame 3, after the last decision: both are missed.
    decisions = [rec(0, 1, T), rec(2, 1, T)]
    r = evaluate(decisions, {0: T, 1: T, 2: T, 3: T}, fps=1.0)
    assert r.frames == 4 and r.undecided_frames == 2
    assert (r.true_positives, r.missed) == (2, 2)
    assert r.tracking_lengths_s == (1.0, 1.0)
    # Explicit num_frames shortens the evaluation; a decision beyond it is an error.
    assert evaluate(decisions, {0: T, 1: T, 2: T, 3: T}, fps=1.0, num_frames=3).missed == 1
    with pytest.raises(ValueError, match="beyond num_frames"):
        evaluate(decisions, {}, fps=1.0, num_frames=2)


def test_empty_and_bad_arguments():
    r = evaluate([], {}, fps=10.0)
    assert r.frames == 0 and r.precision is None and r.f1 is None and r.reid_delay_mean_s is None
    assert r.tracking_lengths_s == () and r.tracking_length_max_s is None
    with pytest.raises(ValueError, match="fps"):
        evaluate([], {}, fps=0.0)
    with pytest.raises(ValueError, match="two decisions"):
        evaluate([rec(0), rec(0)], {}, fps=1.0)


def test_evaluate_accepts_decision_objects():
    decisions = [Decision(0, 0, 4, T, "mot", 1.0, 2.0), Decision(1, 1, None, None, "none", None, None)]
    r = evaluate(decisions, {0: T, 1: T}, fps=1.0)
    assert (r.true_positives, r.missed) == (1, 1)


def test_to_dict_is_json_and_table_lists_every_result():
    carpe = evaluate(SEQUENCE, SEQUENCE_GT, fps=FPS)
    mot = evaluate([rec(t, 1, T) if t < 2 else rec(t) for t in range(10)], SEQUENCE_GT, fps=FPS)
    data = json.loads(json.dumps(carpe.to_dict()))
    assert data["true_positives"] == 4 and data["waits"][0] == {
        "kind": "lost",
        "start": 2,
        "end": 4,
        "frames": 2,
        "reason": "recovered",
        "untracked": None,  # the tracks are not known
    }
    table = format_table({"CARPE-ID": carpe, "MOT only": mot})
    lines = table.splitlines()
    assert lines[0].split() == ["metric", "CARPE-ID", "MOT", "only"]
    row = next(line for line in lines if line.startswith("visible frames correct %"))
    assert row.split()[-2:] == ["50.0", "25.0"]  # 4/8 and 2/8
    row = next(line for line in lines if line.startswith("re-ID delay mean s"))
    assert row.split()[-2:] == ["0.75", "-"]  # MOT only never recovers: its one wait stays open


# --- ground truth loaders --------------------------------------------------------------------------


@needs_pets
def test_load_mot_gt_pets_ids_1_and_19_are_one_person():
    gt_path = PETS_GT
    only_1 = load_mot_gt(gt_path, [1])
    only_19 = load_mot_gt(gt_path, [19])
    assert (len(only_1), len(only_19)) == (572, 147)
    assert not set(only_1) & set(only_19)  # never in the same frame
    both = load_mot_gt(gt_path, [1, 19])
    assert len(both) == 572 + 147
    # MOT frame 1 is decision frame 0: id 19 at 633,242 with w 42.338, h 81.074.
    assert both[0] == pytest.approx((633.0, 242.0, 633.0 + 42.338, 242.0 + 81.074))
    assert min(only_19) == 0 and max(only_19) == 146  # MOT frames 1..147
    assert min(only_1) == 223 and max(only_1) == 794  # MOT frames 224..795


@needs_tud
def test_load_mot_gt_tud():
    gt = load_mot_gt(TUD_GT, [1])
    assert sorted(gt) == list(range(22))  # id 1 is in MOT frames 1..22
    assert gt[0] == pytest.approx((88.0, 99.0, 88.0 + 61.08, 99.0 + 218.56))


def test_load_mot_gt_overlapping_ids_warns_and_takes_first_listed(tmp_path):
    path = tmp_path / "gt.txt"
    path.write_text("1,3,0,0,10,10,1,-1,-1,-1\n1,7,50,50,10,10,1,-1,-1,-1\n2,7,60,60,5,5,1,-1,-1,-1\n")
    with pytest.warns(UserWarning, match="1 frame"):
        gt = load_mot_gt(path, [7, 3])
    assert gt == {0: (50.0, 50.0, 60.0, 60.0), 1: (60.0, 60.0, 65.0, 65.0)}
    with pytest.warns(UserWarning):
        assert load_mot_gt(path, [3, 7])[0] == (0.0, 0.0, 10.0, 10.0)
    with pytest.raises(ValueError, match=r"\[99\] do not occur"):
        load_mot_gt(path, [3, 99])


def test_load_gt_boxes_zero_based_and_zeros_mean_absent(tmp_path):
    path = tmp_path / "boxes.txt"
    path.write_text("# frame x y w h\n0 10 20 30 40\n1 0 0 0 0\n2,1.5,2.5,3,4\n")
    assert load_gt_boxes(path) == {0: (10.0, 20.0, 40.0, 60.0), 2: (1.5, 2.5, 4.5, 6.5)}
    path.write_text("0 1 2 3 4\n0 1 2 3 4\n")
    with pytest.raises(ValueError, match=":2: frame 0"):
        load_gt_boxes(path)


# --- decisions file ------------------------------------------------------------------------------------


def test_decisions_byte_exact_format_and_round_trip(tmp_path):
    decisions = [
        Decision(0, 0, 3, (1.0, 2.005, 30.0, 40.0), "mot", 0.1234567, 2.5, pose=TargetPose(0.5, None, "none")),
        Decision(1, 100_000_000, None, None, "none", None, None),
        Decision(4, 400_000_000, 9, (5, 6, 7, 8), "reid", 1.5, 2.0, pose=TargetPose(-0.25, 3.14159, "depth")),
    ]
    path = tmp_path / "decisions.jsonl"
    assert write_decisions(path, decisions) == 3
    assert path.read_bytes() == (
        b'{"frame":0,"stamp_ns":0,"target_id":3,"box":[1.0,2.0,30.0,40.0],"source":"mot",'
        b'"distance":0.123457,"threshold":2.5,"bearing_rad":0.5,"distance_m":null}\n'
        b'{"frame":1,"stamp_ns":100000000,"target_id":null,"box":null,"source":"none",'
        b'"distance":null,"threshold":null}\n'
        b'{"frame":4,"stamp_ns":400000000,"target_id":9,"box":[5.0,6.0,7.0,8.0],"source":"reid",'
        b'"distance":1.5,"threshold":2.0,"bearing_rad":-0.25,"distance_m":3.1416}\n'
    )
    assert read_decisions(path) == [d.to_json_dict() for d in decisions]
    # The streaming writer writes the same bytes.
    other = tmp_path / "streamed.jsonl"
    with DecisionsWriter(other) as writer:
        for decision in decisions:
            writer.write(decision)
    assert other.read_bytes() == path.read_bytes()


def test_writer_refuses_non_increasing_frames_and_non_finite_values(tmp_path):
    with DecisionsWriter(tmp_path / "a.jsonl") as writer:
        writer.write(Decision(5, 0, None, None, "none", None, None))
        with pytest.raises(DecisionsFormatError, match="frame 5 follows frame 5"):
            writer.write(Decision(5, 0, None, None, "none", None, None))
        with pytest.raises(DecisionsFormatError, match="'distance' must be a finite number"):
            writer.write(Decision(6, 0, 1, T, "mot", math.inf, 2.0))
    assert len(read_decisions(tmp_path / "a.jsonl")) == 1  # nothing bad reached the file


GOOD = '{"frame":0,"stamp_ns":0,"target_id":1,"box":[0,0,10,10],"source":"mot","distance":null,"threshold":null}'


@pytest.mark.parametrize(
    ("second_line", "message"),
    [
        ('{"frame":1,"stamp_ns":0,"target_id":1,"box":[0,0,10,10],"source":"mot","distance":null}', "missing key"),
        (GOOD.replace('"frame":0', '"frame":1').replace('"mot"', '"guess"'), "'source' must be one of"),
        (GOOD, "frames must increase strictly: frame 0 follows frame 0"),
        (GOOD.replace('"frame":0', '"frame":1.0'), "'frame' must be a non-negative integer"),
        (GOOD.replace('"frame":0', '"frame":1').replace('"target_id":1', '"target_id":null'), "both null or both"),
        (GOOD.replace('"frame":0', '"frame":1').replace("[0,0,10,10]", "[0,0,10]"), "'box' must be null"),
        (GOOD.replace('"frame":0', '"frame":1').replace('"distance":null', '"distance":NaN'), "NaN is not valid"),
        (GOOD.replace('"frame":0', '"frame":1').replace("}", ',"extra":1}'), "unknown key"),
        (GOOD.replace('"frame":0', '"frame":1').replace("}", ',"bearing_rad":0.1}'), "come together"),
        (GOOD[:40], "not valid JSON"),
        ("", "empty line"),
        ("[1, 2]", "expected a JSON object"),
    ],
)
def test_bad_decision_files_name_the_line(tmp_path, second_line, message):
    path = tmp_path / "bad.jsonl"
    path.write_text(GOOD + "\n" + second_line + "\n" + GOOD.replace('"frame":0', '"frame":9') + "\n")
    with pytest.raises(DecisionsFormatError, match=r"bad\.jsonl:2: ") as info:
        read_decisions(path)
    assert message in str(info.value)


# --- real tracker output, MOT-only behaviour --------------------------------------------------------


def _iou_xywh(a: np.ndarray, b: np.ndarray) -> float:
    """An independent IoU on MOT x, y, w, h rows."""
    ix = max(0.0, min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1]))
    inter = ix * iy
    return inter / (a[2] * a[3] + b[2] * b[3] - inter)


@needs_pets
def test_mot_only_on_real_tracker_results(tmp_path):
    fps, num_frames = 7.0, 795  # seqinfo.ini: frameRate=7, seqLength=795
    gt_rows = np.loadtxt(PETS_GT, delimiter=",")
    tracks = np.loadtxt(PETS_DIR / "tracker_results" / "PETS09-S2L1_masa.txt", delimiter=",")
    target_rows = gt_rows[np.isin(gt_rows[:, 1], [1, 19])]
    target = {int(r[0]) - 1: r[2:6] for r in target_rows}  # 0-based frame -> x y w h

    # The track that best matches gt id 19 in MOT frame 1; MOT only follows that id for ever.
    first = tracks[tracks[:, 0] == 1]
    gt19 = gt_rows[(gt_rows[:, 0] == 1) & (gt_rows[:, 1] == 19)][0]
    followed = int(first[np.argmax([_iou_xywh(r[2:6], gt19[2:6]) for r in first]), 1])
    mine = {int(r[0]) - 1: r[2:6] for r in tracks[tracks[:, 1] == followed]}
    decisions = []
    for t in range(num_frames):
        if t in mine:
            x, y, w, h = (float(v) for v in mine[t])
            decisions.append(Decision(t, round(t * 1e9 / fps), followed, (x, y, x + w, y + h), "mot", None, None))
        else:
            decisions.append(Decision(t, round(t * 1e9 / fps), None, None, "none", None, None))
    path = tmp_path / "mot_only.jsonl"
    write_decisions(path, decisions)
    result = evaluate(read_decisions(path), load_mot_gt(PETS_GT, [1, 19]), fps, num_frames)

    # Independent count, frame by frame, on the raw rows.
    hits = sum(1 for t in mine if t in target and _iou_xywh(mine[t], target[t]) >= 0.5)
    wrong = len(mine) - hits
    missed = sum(1 for t in target if t not in mine)
    assert result.visible_frames == len(target) == 719
    assert result.reported_frames == len(mine)
    assert (result.true_positives, result.wrong, result.missed) == (hits, wrong, missed)
    assert result.true_negatives == num_frames - len(set(target) | set(mine))
    assert result.recall == pytest.approx(hits / 719)
    assert result.precision == pytest.approx(hits / len(mine))
    assert result.id_switches == 0 and result.reidentifications == 0
    # Runs of the one id: split wherever the track has a frame gap.
    frames = sorted(mine)
    runs = np.split(np.array(frames), np.flatnonzero(np.diff(frames) != 1) + 1)
    assert result.tracking_lengths_s == pytest.approx([len(run) / fps for run in runs])
    # The target leaves after frame 146 (gt id 19) and returns at 223 (gt id 1), under a new track id,
    # so MOT only never recovers it: one wait opens at 223 and is still open at the end.
    reappear = min(t for t in target if t > 0 and t - 1 not in target)
    assert reappear == 223
    assert result.reid_delay_count == 0
    assert result.waits[-1] == Wait("reappear", 223, None, num_frames - 223, "end")
    assert result.unrecovered_durations_s[-1] == pytest.approx((num_frames - 223) / fps)

    # This tracker's output matches the gt almost exactly, so these hold too (facts of the data).
    assert (len(mine), hits, result.missed) == (147, 147, 572)
    assert result.waits == (Wait("reappear", 223, None, 572, "end"),)
    assert isinstance(result, EvalResult)


def test_wrong_frames_on_another_person_by_hand():
    from replay.metrics import evaluate

    target = {0: (0, 0, 10, 10), 1: (0, 0, 10, 10), 2: (0, 0, 10, 10)}
    others = {0: [(50, 0, 60, 10)], 1: [(50, 0, 60, 10)], 2: [(50, 0, 60, 10)], 3: [(50, 0, 60, 10)]}
    decisions = [
        {"frame": 0, "box": [0, 0, 10, 10], "target_id": 1, "source": "mot"},  # correct
        {"frame": 1, "box": [50, 0, 60, 10], "target_id": 2, "source": "reid"},  # on the other person
        {"frame": 2, "box": [0, 0, 10, 3], "target_id": 2, "source": "mot"},  # on the target, IoU 0.3: poor box
        {"frame": 3, "box": [51, 0, 61, 10], "target_id": 2, "source": "mot"},  # target absent, other person
    ]
    result = evaluate(decisions, target, fps=1.0, num_frames=4, others=others)
    assert result.wrong == 3
    assert result.wrong_on_other_person == 2
    assert result.on_other_frames == ((1, "reid"), (3, "mot"))  # which frames, and how each was decided
    assert evaluate(decisions, target, fps=1.0, num_frames=4).wrong_on_other_person is None


def test_tracked_visible_frames_by_hand():
    """The perception's bound: of the 4 visible frames, a track is on the target in 2 (frame 1's track overlaps it
    by IoU 0.3, frame 3 has no track at all), so 50 %, whatever was decided; the absent frame 4 does not count."""
    from replay.metrics import evaluate

    target = {f: (0, 0, 10, 10) for f in range(4)}
    tracks = {
        0: [(50, 0, 60, 10), (0, 0, 10, 10)],  # on the target (the second)
        1: [(0, 0, 10, 3)],  # IoU 0.3
        2: [(1, 0, 11, 10)],  # IoU 9/11
        4: [(0, 0, 10, 10)],  # the target is not visible
    }
    decisions = [{"frame": f, "box": None, "target_id": None, "source": "none"} for f in range(5)]
    result = evaluate(decisions, target, fps=1.0, num_frames=5, tracks=tracks)
    assert result.visible_frames == 4 and result.true_positives == 0
    assert result.tracked_visible_pct == 50.0
    assert evaluate(decisions, target, fps=1.0, num_frames=5).tracked_visible_pct is None
    assert evaluate(decisions, {}, fps=1.0, num_frames=5, tracks=tracks).tracked_visible_pct is None  # nobody visible
    # frame 2's track overlaps someone else more (IoU 1 with him, 9/11 with the target): one box over two people
    # is the other's, 25 %; one who overlaps a track less than the target does (frame 0: IoU 1/3 with the track
    # (0, 0, 10, 10), which is on the target at IoU 1) changes nothing
    others = {0: [(5, 0, 15, 10)], 2: [(1, 0, 11, 10)]}
    assert evaluate(decisions, target, fps=1.0, num_frames=5, tracks=tracks, others=others).tracked_visible_pct == 25.0
    # the report's row, only where some result knows it (a decisions file or a run keeps no tracks)
    from replay.metrics import format_table

    known, unknown = result, evaluate(decisions, target, fps=1.0, num_frames=5)
    assert "a track on the target %" in format_table({"session": known, "file": unknown})
    assert "a track on the target %" not in format_table({"file": unknown})


def test_detected_visible_frames_by_hand():
    """The detector's bound, as the tracks' (test_tracked_visible_frames_by_hand): of the 4 visible frames a
    detection is on the target in 3 (frame 1's only box overlaps it by IoU 0.3), 75 %; without detections, None."""
    target = {f: (0, 0, 10, 10) for f in range(4)}
    detections = {0: [(0, 0, 10, 10)], 1: [(0, 0, 10, 3)], 2: [(50, 0, 60, 10), (1, 0, 11, 10)], 3: [(0, 0, 10, 9)]}
    decisions = [{"frame": f, "box": None, "target_id": None, "source": "none"} for f in range(4)]
    result = evaluate(decisions, target, fps=1.0, num_frames=4, detections=detections)
    assert result.detected_visible_pct == 75.0 and result.tracked_visible_pct is None
    assert evaluate(decisions, target, fps=1.0, num_frames=4).detected_visible_pct is None
    assert "a detection on the target %" in format_table({"session": result})
    assert "a detection on the target %" not in format_table({"file": evaluate(decisions, target, fps=1.0)})


def test_wait_split_at_the_first_frame_a_track_is_on_the_target_by_hand():
    """The re-ID delay's two shares: the target, visible in all 8 frames, is followed in 0 and 4-5. The wait of
    frames 1-3 (3 frames, recovered at 4) has no track on the target in 1 and 2: 2 frames are the tracker's, 1 the
    re-identifier's, so 3.0 s of delay and 1.0 s from a track on it (fps 1). The wait open from 6 to the end has a
    track on the target from 7: 1 untracked frame, and no delay (never recovered)."""
    target = {f: T for f in range(8)}
    decisions = [rec(f, 1, T) if f in (0, 4, 5) else rec(f) for f in range(8)]
    tracks = {3: [T], 4: [T], 5: [T], 7: [T], 6: [(0.0, 0.0, 10.0, 3.0)]}  # frame 6: IoU 0.3, not on it
    result = evaluate(decisions, target, fps=1.0, num_frames=8, tracks=tracks)
    assert result.waits == (Wait("lost", 1, 4, 3, "recovered", 2), Wait("lost", 6, None, 2, "end", 1))
    assert result.reid_delay_mean_s == 3.0
    assert result.reid_delay_tracked_mean_s == 1.0
    # without the tracks neither share is known
    unknown = evaluate(decisions, target, fps=1.0, num_frames=8)
    assert [w.untracked for w in unknown.waits] == [None, None] and unknown.reid_delay_tracked_mean_s is None
    assert unknown.reid_delay_mean_s == 3.0
    assert "from a track on the target, mean s" in format_table({"session": result})
    assert "from a track on the target, mean s" not in format_table({"file": unknown})
    # a wait with no track on the target in any of its frames is the tracker's alone
    none_on = evaluate(decisions, target, fps=1.0, num_frames=8, tracks={4: [T], 5: [T]})
    assert none_on.waits[0].untracked == 3 and none_on.reid_delay_tracked_mean_s == 0.0


def test_load_mot_others_excludes_the_target(tmp_path):
    from replay.groundtruth import load_mot_others

    gt = tmp_path / "gt.txt"
    gt.write_text("1,1,0,0,10,10,1,-1,-1,-1\n1,2,50,0,10,10,1,-1,-1,-1\n2,3,5,5,1,1,1,-1,-1,-1\n")
    assert load_mot_others(gt, [1]) == {0: [(50.0, 0.0, 60.0, 10.0)], 1: [(5.0, 5.0, 6.0, 6.0)]}
