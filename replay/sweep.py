"""Sweep a grid of pipeline variants over recorded sessions: one replay per (session, variant), one table.

    carpe sweep SESSION.mcap... --grid GRID.toml --out results.csv [--workers N] [--ray [ADDRESS]]
        [--sort METRIC] [--ascending]

The grid file (TOML):

    [grid]                       # cartesian product, keys in sorted order, values in file order
    "reid.threshold_k" = [1.5, 2.0, 2.5, 3.0]
    "reid.confirm_frames" = [1, 3]
    [[variant]]                  # extra variants, each a table of overrides, after the grid's
    "reid.enabled" = false
    [gt."pets.mcap"]             # ground truth of a session, matched by file name
    file = "gt/gt.txt"           # relative to the grid file
    target_ids = [1, 19]

Every job is `Replay(session, overrides)` with no output file; a replay is a function of its inputs, so a
row is the same whichever backend ran it: in-process (workers=1), a spawned process pool (workers > 1) or
Ray (`ray_address="local"` or a cluster's address). Rows come back in job order (variants outer, sessions
inner), never in completion order.
"""

from __future__ import annotations

import csv
import itertools
import multiprocessing
import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

from carpe.config import ConfigError, PipelineConfig, apply_overrides, read_toml
from carpe.errors import UsageError
from carpe.files import atomic_output


class SweepError(UsageError):
    """The sweep cannot run as asked: a bad grid file, an unknown key or metric, a missing file."""


# -- the grid ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GroundTruthFile:
    """A MOT gt file and the gt ids that are the target person (several ids = one person), read in each worker
    (`replay.groundtruth.load_mot_gt`)."""

    file: str
    target_ids: tuple[int, ...]


@dataclass(frozen=True)
class Grid:
    path: str  # the grid file, for messages
    variants: tuple[tuple[str, ...], ...]  # each variant's "key=value" overrides, keys sorted
    gt: Mapping[str, GroundTruthFile]  # session file name -> its ground truth


_TOP_LEVEL = frozenset({"grid", "variant", "gt"})


def _value_text(value: Any, where: str) -> str:
    """A TOML scalar as apply_overrides reads it back (bools in TOML spelling, floats round-tripping)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return value
    raise SweepError(f"{where}: expected a number, boolean or string, got {value!r}")


def _grid_variants(table: Any, path: Path) -> list[tuple[str, ...]]:
    if not isinstance(table, dict):
        raise SweepError(f"{path}: [grid] must be a table of key = [values]")
    axes = []
    for key in sorted(table):  # sorted so that the order does not depend on how the file is written
        values = table[key]
        if not isinstance(values, list) or not values:
            raise SweepError(f"{path}: [grid] {key!r} must be a non-empty list of values, got {values!r}")
        axes.append([f"{key}={_value_text(v, f'{path}: [grid] {key!r}')}" for v in values])
    return [tuple(combo) for combo in itertools.product(*axes)] if axes else []


def _extra_variants(tables: Any, path: Path) -> list[tuple[str, ...]]:
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise SweepError(f"{path}: variants are [[variant]] tables of key = value")
    return [tuple(f"{k}={_value_text(t[k], f'{path}: [[variant]] {k!r}')}" for k in sorted(t)) for t in tables]


def _ground_truths(table: Any, path: Path) -> dict[str, GroundTruthFile]:
    if not isinstance(table, dict):
        raise SweepError(f'{path}: [gt."SESSION.mcap"] tables expected')
    gts = {}
    for name, entry in sorted(table.items()):
        where = f'{path}: [gt."{name}"]'
        if not isinstance(entry, dict) or set(entry) != {"file", "target_ids"}:
            raise SweepError(f"{where} must have exactly `file` and `target_ids`")
        ids = entry["target_ids"]
        if not isinstance(ids, list) or not ids or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
            raise SweepError(f"{where}: target_ids must be a non-empty list of integers, got {ids!r}")
        file = (path.parent / str(entry["file"])).resolve()  # relative to the grid file, not the cwd
        if not file.is_file():
            raise SweepError(f"{where}: gt file {file} not found")
        gts[name] = GroundTruthFile(str(file), tuple(ids))
    return gts


def _check_keys(variants: Sequence[tuple[str, ...]], path: Path) -> None:
    """Every variant applied to the defaults, so that a typo fails before any replay starts."""
    for overrides in variants:
        try:
            apply_overrides(PipelineConfig(), list(overrides))
        except ConfigError as error:
            raise SweepError(f"{path}: {error}") from None


def load_grid(path: str | Path) -> Grid:
    """Read and check a grid file (see the module docstring); raises SweepError."""
    path = Path(path)
    try:
        data = read_toml(path, "grid")
    except ConfigError as error:
        raise SweepError(str(error)) from None
    unknown = sorted(set(data) - _TOP_LEVEL)
    if unknown:
        raise SweepError(f"{path}: unknown table(s) {unknown}; expected [grid], [[variant]], [gt.NAME]")
    variants = _grid_variants(data.get("grid", {}), path) + _extra_variants(data.get("variant", []), path)
    if not variants:
        raise SweepError(f"{path}: the grid is empty (give [grid] key = [values] or [[variant]] tables)")
    duplicates = sorted({" ".join(v) or "recorded" for v in variants if variants.count(v) > 1})
    if duplicates:
        raise SweepError(f"{path}: variant(s) listed twice: {duplicates}")
    _check_keys(variants, path)
    return Grid(str(path), tuple(variants), _ground_truths(data.get("gt", {}), path))


# -- one job ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Job:
    """What one worker needs: plain strings and tuples, so it pickles for processes and Ray alike."""

    session: str
    overrides: tuple[str, ...]
    gt: GroundTruthFile | None = None


# (column, cell format in the text table); the CSV writes them in this order.
COLUMNS: tuple[tuple[str, str], ...] = (
    ("session", "s"),
    ("variant", "s"),
    ("replayed_from", "s"),
    ("frames", "d"),
    ("target_frames_pct", ".1f"),
    ("reidentifications", "d"),
    ("drops", "d"),
    ("agreement_pct", ".1f"),
    ("visible_correct_pct", ".1f"),
    ("precision", ".3f"),
    ("recall", ".3f"),
    ("f1", ".3f"),
    ("wrong_pct_of_reported", ".1f"),
    ("reid_delay_mean_s", ".2f"),
    ("id_switches", "d"),
)
METRICS: tuple[str, ...] = tuple(name for name, fmt in COLUMNS if fmt != "s")
GT_METRICS = ("visible_correct_pct", "precision", "recall", "f1", "wrong_pct_of_reported", "reid_delay_mean_s")


def variant_name(overrides: Sequence[str]) -> str:
    return " ".join(overrides) or "recorded"


@lru_cache(maxsize=8)
def _recorded_boxes(path: str, size: int, mtime_ns: int) -> dict[int, Any]:
    """Frame -> recorded box, read once per worker process (size and mtime in the key: a rewritten file)."""
    from recorder.session import Session

    return {record["frame"]: record["box"] for record in Session(path).decision_records()}


@lru_cache(maxsize=8)
def _gt_boxes(gt: GroundTruthFile) -> dict[int, Any]:
    from replay.groundtruth import load_mot_gt

    return load_mot_gt(gt.file, gt.target_ids)


def _replay(session: str, overrides: tuple[str, ...]):
    """The replay of one job, without output."""
    from replay.engine import Replay

    replay = Replay(session, list(overrides))
    return replay.run(), replay.session.fps


def _agreement_pct(decisions: list[dict], recorded: dict[int, Any]) -> float | None:
    """Per recorded frame: the same person as recorded (box IoU >= 0.5), or no target in both."""
    from replay.diff import same_target

    if not recorded:
        return None
    replayed = {record["frame"]: record["box"] for record in decisions}
    same = sum(1 for frame, box in recorded.items() if frame in replayed and same_target(replayed[frame], box))
    return 100.0 * same / len(recorded)


def run_job(job: Job) -> dict[str, Any]:
    """One (session, variant) -> its result row. Top-level, so that processes and Ray can pickle it."""
    from replay.metrics import evaluate

    summary, fps = _replay(job.session, job.overrides)
    plan, decisions, events = summary.plan, summary.decisions, summary.events
    stat = os.stat(job.session)
    frames = len(decisions)
    with_target = sum(1 for record in decisions if record["target_id"] is not None)
    row: dict[str, Any] = {
        "session": Path(job.session).name,
        "variant": variant_name(job.overrides),
        "replayed_from": plan.from_stage,
        "frames": frames,
        "target_frames_pct": 100.0 * with_target / frames if frames else None,
        "reidentifications": events.get("reid", 0),
        "drops": events.get("drop", 0),
        "agreement_pct": _agreement_pct(decisions, _recorded_boxes(job.session, stat.st_size, stat.st_mtime_ns)),
    }
    if job.gt is not None:
        # num_frames = the frames replayed: a session recorded with --max-frames is scored on those only.
        result = evaluate(decisions, _gt_boxes(job.gt), fps, frames)
        row.update({name: getattr(result, name) for name in (*GT_METRICS, "id_switches")})
    else:
        row.update(dict.fromkeys((*GT_METRICS, "id_switches")))
    return {name: row[name] for name, _ in COLUMNS}


# -- running the jobs ---------------------------------------------------------------------------------------

# One thread per job: BLAS reductions may sum in another order with more threads, and two workers on
# two cores each running several threads would only fight over them. Read when numpy loads, so these
# must be in the environment before a worker starts.
THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


@contextmanager
def thread_env() -> Iterator[None]:
    """THREAD_ENV in os.environ while worker processes are started (they inherit it), then restored."""
    saved = {key: os.environ.get(key) for key in THREAD_ENV}
    os.environ.update(THREAD_ENV)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


def make_jobs(sessions: Sequence[str | Path], grid: Grid) -> list[Job]:
    """Variants outer, sessions inner; checks the sessions and their ground truth before any replay."""
    from recorder.session import Session, SessionError
    from replay.engine import Replay, ReplayError
    from replay.groundtruth import load_mot_gt

    names = [Path(s).name for s in sessions]
    if not names:
        raise SweepError("no session given")
    if len(set(names)) != len(names):
        raise SweepError(f"sessions must have distinct file names (rows and gt are keyed by them): {names}")
    for session in sessions:
        try:
            opened = Session(session)
            for overrides in grid.variants:  # the session's own config and stages: cheap, no replay yet
                Replay(opened, overrides)
        except (SessionError, ReplayError, OSError) as error:
            raise SweepError(str(error)) from None
        except ConfigError as error:
            raise SweepError(f"{grid.path}: {error}") from None
    for name in names:
        gt = grid.gt.get(name)
        if gt is not None:
            try:
                load_mot_gt(gt.file, gt.target_ids)
            except ValueError as error:
                raise SweepError(f"{grid.path}: [gt.{name!r}]: {error}") from None
    return [
        Job(str(session), overrides, grid.gt.get(Path(session).name))
        for overrides in grid.variants
        for session in sessions
    ]


def _bar(total: int, progress: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="job", desc="carpe sweep", disable=not progress)


def _run_in_process(jobs: list[Job], progress: bool) -> list[dict]:
    rows = []
    with _bar(len(jobs), progress) as bar:
        for job in jobs:
            rows.append(run_job(job))
            bar.update(1)
    return rows


def _run_pool(jobs: list[Job], workers: int, progress: bool) -> list[dict]:
    rows: list[dict | None] = [None] * len(jobs)
    # spawn, not fork: a forked child inherits the parent's torch / onnxruntime thread pools half-copied.
    context = multiprocessing.get_context("spawn")
    with thread_env(), ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
        futures = {pool.submit(run_job, job): index for index, job in enumerate(jobs)}
        with _bar(len(jobs), progress) as bar:
            for future in as_completed(futures):
                rows[futures[future]] = future.result()
                bar.update(1)
    return rows  # type: ignore[return-value]  # every slot is filled


def _run_ray(jobs: list[Job], workers: int, address: str, progress: bool) -> list[dict]:
    import ray

    started = not ray.is_initialized()
    if started:
        local = address == "local"
        ray.init(
            address=None if local else address,
            num_cpus=workers if local else None,
            include_dashboard=False,
            log_to_driver=False,
            runtime_env={"env_vars": dict(THREAD_ENV)},
        )
    try:
        remote = ray.remote(num_cpus=1)(run_job)
        refs = [remote.remote(job) for job in jobs]
        index = {ref: i for i, ref in enumerate(refs)}
        rows: list[dict | None] = [None] * len(jobs)
        pending = list(refs)
        with _bar(len(jobs), progress) as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    rows[index[ref]] = ray.get(ref)
                    bar.update(1)
        return rows  # type: ignore[return-value]
    finally:
        if started:
            ray.shutdown()


def run_sweep(
    sessions: Sequence[str | Path],
    grid: Grid,
    workers: int = 1,
    ray_address: str | None = None,
    progress: bool = True,
) -> list[dict]:
    """Every variant of `grid` on every session; rows in job order (see make_jobs), whatever the backend.

    ray_address: None = no Ray; "local" = start a local Ray with `workers` CPUs; else a cluster address
    ("ray://host:10001" or "auto"), whose nodes must have carpe installed.
    """
    if workers < 1:
        raise SweepError(f"workers must be >= 1, got {workers}")
    jobs = make_jobs(sessions, grid)
    if ray_address is not None:
        return _run_ray(jobs, workers, ray_address, progress)
    if workers == 1:
        return _run_in_process(jobs, progress)
    return _run_pool(jobs, workers, progress)


# -- output -------------------------------------------------------------------------------------------------


def check_metric(metric: str) -> str:
    if metric not in METRICS:
        raise SweepError(f"unknown sort metric {metric!r}; choose one of: {', '.join(METRICS)}")
    return metric


def sort_rows(rows: Sequence[dict], sort: str, descending: bool = True) -> list[dict]:
    """By `sort`, ties by session then variant; rows without the metric (no gt) last."""
    check_metric(sort)
    ordered = sorted(rows, key=lambda r: (r["session"], r["variant"]))
    known = [r for r in ordered if r[sort] is not None]
    # sorted() is stable with reverse=True too, so the session / variant order survives among ties.
    return sorted(known, key=lambda r: r[sort], reverse=descending) + [r for r in ordered if r[sort] is None]


def _cell(value: Any, fmt: str) -> str:
    if value is None:
        return "-"
    return value if fmt == "s" else format(value, fmt)


def format_results(rows: Sequence[dict], sort: str = "visible_correct_pct", descending: bool = True) -> str:
    """A plain-text table, one row per job, sorted (see sort_rows); text columns left-aligned."""
    header = [name for name, _ in COLUMNS]
    body = [[_cell(row[name], fmt) for name, fmt in COLUMNS] for row in sort_rows(rows, sort, descending)]
    widths = [max(len(line[i]) for line in [header, *body]) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        parts = (
            cell.ljust(width) if fmt == "s" else cell.rjust(width)
            for cell, width, (_, fmt) in zip(cells, widths, COLUMNS, strict=True)
        )
        return "  ".join(parts).rstrip()

    rule = "  ".join("-" * w for w in widths)
    return "\n".join([line(header), rule, *(line(cells) for cells in body)]) + "\n"


def _csv_text(value: Any) -> str:
    # repr of a float is its shortest round-trip form, so read_csv gives back the very same value.
    return "" if value is None else repr(value) if isinstance(value, float) else str(value)


def write_csv(rows: Sequence[dict], path: str | Path) -> Path:
    """The rows in job order, columns in COLUMNS order; written to a temporary name, then renamed."""
    path = Path(path)
    with atomic_output(path, overwrite=True) as temporary:  # a reader never sees half a table
        with temporary.open("w", newline="", encoding="utf-8") as handle:
            writer = csv.writer(handle)
            writer.writerow([name for name, _ in COLUMNS])
            writer.writerows([_csv_text(row[name]) for name, _ in COLUMNS] for row in rows)
    return path


_PARSE: dict[str, Callable[[str], Any]] = {"s": str, "d": int}


def read_csv(path: str | Path) -> list[dict]:
    """A file of write_csv back as rows (empty cells = None)."""
    with Path(path).open(newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        formats = dict(COLUMNS)
        if reader.fieldnames != list(formats):
            raise SweepError(f"{path}: not a sweep table (columns {reader.fieldnames})")
        parse = {name: _PARSE.get(fmt, float) for name, fmt in formats.items()}
        return [{k: (None if v == "" and formats[k] != "s" else parse[k](v)) for k, v in r.items()} for r in reader]
