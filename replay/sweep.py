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
inner), never in completion order. On Ray a job takes its files with it (sessions, ground truth, files named by
grid values), so the nodes of a cluster need not share a disk: see "shipping jobs to Ray" below.
"""

from __future__ import annotations

import csv
import itertools
import mmap
import multiprocessing
import os
import socket
import tempfile
from collections.abc import Callable, Hashable, Iterator, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

from carpe.config import ConfigError, PipelineConfig, apply_overrides, read_toml
from carpe.errors import CarpeError, EnvironmentProblem, UsageError
from carpe.files import atomic_output

if TYPE_CHECKING:
    import numpy as np

    from recorder.session import Session


class SweepError(UsageError):
    """The sweep cannot run as asked: a bad grid file, an unknown key or metric, a missing file."""


class RayClusterError(EnvironmentProblem):
    """The Ray cluster of `--ray ADDRESS` cannot be reached or joined (or a local Ray cannot start)."""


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

    session: str  # as given: a session file, or a split session's first part or stem
    overrides: tuple[str, ...]
    gt: GroundTruthFile | None = None
    parts: tuple[str, ...] = ()  # the session's files (every part of a split one), for shipping; () = `session`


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


# Frame -> recorded box per session content, read once per worker process (a worker runs many variants of
# one session). Keyed by what names the content: the files' paths, sizes and mtimes (a rewritten file is
# another key), or the store objects a Ray job shipped them as.
_RECORDED: dict[Hashable, dict[int, Any]] = {}
_RECORDED_KEPT = 8


def _recorded_boxes(key: Hashable, session: Session) -> dict[int, Any]:
    if key not in _RECORDED:
        if len(_RECORDED) >= _RECORDED_KEPT:
            del _RECORDED[next(iter(_RECORDED))]  # the oldest (dicts keep insertion order)
        _RECORDED[key] = {record["frame"]: record["box"] for record in session.decision_records()}
    return _RECORDED[key]


def _session_paths(session: Session) -> tuple[Path, ...]:
    """The files of an opened session: every part of a split session (`SplitSession.paths`), else its one."""
    return tuple(getattr(session, "paths", (session.path,)))


def _file_key(paths: Sequence[Path]) -> tuple[tuple[str, int, int], ...]:
    return tuple((str(path), (stat := os.stat(path)).st_size, stat.st_mtime_ns) for path in paths)


@lru_cache(maxsize=8)
def _gt_boxes(gt: GroundTruthFile, key: tuple[tuple[str, int, int], ...]) -> dict[int, Any]:
    from replay.groundtruth import load_mot_gt

    return load_mot_gt(gt.file, gt.target_ids)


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
    return _row(job, variant_name(job.overrides), None)


def _row(job: Job, variant: str, content: Hashable | None) -> dict[str, Any]:
    """The row of `job`, named `variant`; `content` keys the recorded boxes (None: the session's files)."""
    from replay.engine import Replay
    from replay.metrics import evaluate

    replay = Replay(job.session, list(job.overrides))
    summary = replay.run()
    plan, decisions, events = summary.plan, summary.decisions, summary.events
    # the replay's own session: a split session's recorded decisions are those of every part
    recorded = _recorded_boxes(content or _file_key(_session_paths(replay.session)), replay.session)
    frames = len(decisions)
    with_target = sum(1 for record in decisions if record["target_id"] is not None)
    row: dict[str, Any] = {
        "session": Path(job.session).name,
        "variant": variant,
        "replayed_from": plan.from_stage,
        "frames": frames,
        "target_frames_pct": 100.0 * with_target / frames if frames else None,
        "reidentifications": events.get("reid", 0),
        "drops": events.get("drop", 0),
        "agreement_pct": _agreement_pct(decisions, recorded),
    }
    if job.gt is not None:
        # num_frames = the frames replayed: a session recorded with --max-frames is scored on those only.
        gt_boxes = _gt_boxes(job.gt, _file_key([Path(job.gt.file)]))
        result = evaluate(decisions, gt_boxes, replay.session.fps, frames)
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
    from recorder.session import SessionError, open_session
    from replay.engine import Replay, ReplayError
    from replay.groundtruth import load_mot_gt

    names = [Path(s).name for s in sessions]
    if not names:
        raise SweepError("no session given")
    if len(set(names)) != len(names):
        raise SweepError(f"sessions must have distinct file names (rows and gt are keyed by them): {names}")
    parts = []
    for session in sessions:
        try:
            opened = open_session(session)  # a split session with all its parts, as the replay reads it
            for overrides in grid.variants:  # the session's own config and stages: cheap, no replay yet
                Replay(opened, overrides)
        except (SessionError, ReplayError, OSError) as error:
            raise SweepError(str(error)) from None
        except ConfigError as error:
            raise SweepError(f"{grid.path}: {error}") from None
        parts.append(tuple(str(path) for path in _session_paths(opened)))
    for name in names:
        gt = grid.gt.get(name)
        if gt is not None:
            try:
                load_mot_gt(gt.file, gt.target_ids)
            except ValueError as error:
                raise SweepError(f"{grid.path}: [gt.{name!r}]: {error}") from None
    return [
        Job(str(session), overrides, grid.gt.get(Path(session).name), files)
        for overrides in grid.variants
        for session, files in zip(sessions, parts, strict=True)
    ]


def _bar(total: int, progress: bool):
    from carpe.progress import progress as progress_bar

    return progress_bar(total, "carpe sweep", "job", enabled=progress)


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


# -- shipping jobs to Ray ------------------------------------------------------------------------------------
#
# A Ray job carries its files, not their paths, so that the nodes of a cluster need not share a disk. The
# driver reads each distinct file once (memory-mapped: a session of several GB is not loaded into its memory)
# and puts it into Ray's object store as one object, which every job on that file shares. A node fetches an
# object once for all its workers; a task gets it as a read-only array in the node's shared memory, writes it
# to a private temporary folder, replays from there and removes the folder. The object store and not a URL
# (s3://, a shared folder): it needs no storage service or credentials, the driver has the bytes already, and
# Ray moves objects between nodes and spills what does not fit in memory (the store takes 30 % of a node's RAM
# by default) to disk itself, so sessions of several GB ship as well as small ones. What it costs: one copy of
# each session in the object store of each node that runs a job on it, plus one on the disk of the worker per
# job running (the replay reads a file).

# Config keys whose value names a file the replay reads: a grid value that names a file on the driver ships too.
FILE_KEYS = ("extractor.weights", "faces.gallery")


@dataclass(frozen=True)
class ShippedJob:
    """A Job as a Ray task gets it: each file by its name in the task's private folder, in the order of the
    task's further arguments (the files' bytes). A worker opens no path of the driver's machine: the overrides as
    given only name the row, a file they name is replaced by its copy (`file_values`)."""

    session: str  # the session's file name as given (a split session's stem or first part)
    files: tuple[str, ...]  # where the task writes its byte arguments, relative to its folder
    overrides: tuple[str, ...]  # as given: they name the row's variant
    file_values: tuple[tuple[int, str], ...]  # (index in overrides, file): that override's value, in the folder
    gt: GroundTruthFile | None  # its file relative to the folder
    content: tuple[str, ...]  # the session's objects: what the recorded boxes are cached by on a worker


def _file_values(overrides: Sequence[str]) -> list[tuple[int, Path]]:
    """(index, file) of each override that names an existing file (FILE_KEYS); others stay as they are."""
    found = []
    for index, override in enumerate(overrides):
        key, _, value = override.partition("=")
        if key.strip() in FILE_KEYS and value.strip() and Path(value.strip()).is_file():
            found.append((index, Path(value.strip())))
    return found


def ship_jobs(jobs: Sequence[Job], put: Callable[[Path], Any]) -> list[tuple[ShippedJob, tuple[Any, ...]]]:
    """Each job as a ShippedJob and the store objects of its files; `put(path)` stores one file (`ray.put` of its
    bytes, see _put_file), once per distinct file however many jobs use it."""
    objects: dict[Path, Any] = {}

    def stored(path: str | Path) -> Any:
        key = Path(path).resolve()
        if key not in objects:
            objects[key] = put(key)
        return objects[key]

    shipped = []
    for job in jobs:
        names: list[str] = []
        refs: list[Any] = []
        for part in job.parts or (job.session,):
            names.append(Path(part).name)  # the driver's names: open_session finds a split session's parts by them
            refs.append(stored(part))
        content = tuple(ref.hex() for ref in refs)  # ObjectRef.hex(): unique in the cluster
        gt = None
        if job.gt is not None:
            names.append(f"gt/{Path(job.gt.file).name}")
            refs.append(stored(job.gt.file))
            gt = GroundTruthFile(names[-1], job.gt.target_ids)
        file_values = []
        for index, path in _file_values(job.overrides):
            names.append(f"set{index}/{path.name}")
            refs.append(stored(path))
            file_values.append((index, names[-1]))
        shipped.append(
            (
                ShippedJob(Path(job.session).name, tuple(names), job.overrides, tuple(file_values), gt, content),
                tuple(refs),
            )
        )
    return shipped


def _put_file(path: Path) -> Any:
    """One file into Ray's object store as a uint8 array (Ray copies it in; workers read it in place)."""
    import numpy as np
    import ray

    with path.open("rb") as handle:
        if os.fstat(handle.fileno()).st_size == 0:
            return ray.put(np.zeros(0, dtype=np.uint8))  # mmap cannot map an empty file
        with mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) as mapped:
            view = np.frombuffer(mapped, dtype=np.uint8)  # a plain ndarray: a np.memmap would be pickled whole
            try:
                return ray.put(view)
            finally:
                del view  # no view may outlive the map


def run_shipped(job: ShippedJob, *data: np.ndarray) -> dict[str, Any]:
    """A ShippedJob on a Ray worker (its byte arguments arrive as arrays): its files written to a private
    temporary folder, replayed from there, the folder removed."""
    with tempfile.TemporaryDirectory(prefix="carpe-sweep-") as folder:
        root = Path(folder)
        for name, blob in zip(job.files, data, strict=True):
            path = root / name
            path.parent.mkdir(parents=True, exist_ok=True)
            with path.open("wb") as handle:
                handle.write(memoryview(blob))
        overrides = list(job.overrides)
        for index, name in job.file_values:
            overrides[index] = f"{overrides[index].partition('=')[0]}={root / name}"
        gt = None if job.gt is None else GroundTruthFile(str(root / job.gt.file), job.gt.target_ids)
        local = Job(str(root / job.session), tuple(overrides), gt)
        # named by the overrides as given, so that a row is the same whichever backend ran it
        return _row(local, variant_name(job.overrides), job.content)


# -- Ray ------------------------------------------------------------------------------------------------------


def _check_reachable(address: str) -> None:
    """A clear error at once for an address nobody listens at (ray.init would retry for minutes)."""
    if address == "auto":
        return  # Ray looks for a cluster on this machine and says when there is none
    host, colon, port = address.removeprefix("ray://").rpartition(":")
    if not colon or not host or not port.isdigit():
        raise RayClusterError(
            f"--ray {address}: expected HOST:PORT (the head node's `ray start --head --port PORT`), "
            "ray://HOST:PORT (Ray Client) or auto"
        )
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=10):
            pass
    except OSError as error:
        reason = error.strerror or str(error) or type(error).__name__
        raise RayClusterError(
            f"cannot reach the Ray cluster at {address}: {reason} "
            f"(is `ray start --head --port {port}` running there, and the port open to this machine?)"
        ) from None


def _connect(address: str, workers: int) -> None:
    import ray

    local = address == "local"
    if not local:
        _check_reachable(address)
    try:
        ray.init(
            address=address,  # "local" starts a new instance even where RAY_ADDRESS or a `ray start` names one
            num_cpus=workers if local else None,
            include_dashboard=False,
            log_to_driver=False,
            runtime_env={"env_vars": dict(THREAD_ENV)},
        )
    except (ConnectionError, TimeoutError, RuntimeError) as error:  # RuntimeError: e.g. another Ray version
        first_line = next(iter(str(error).strip().splitlines()), type(error).__name__)
        what = "start a local Ray instance" if local else f"join the Ray cluster at {address}"
        raise RayClusterError(f"cannot {what}: {first_line}") from None


def _run_ray(jobs: list[Job], workers: int, address: str, progress: bool, resources: Mapping[str, float]) -> list[dict]:
    import ray

    started = not ray.is_initialized()
    if started:
        _connect(address, workers)
    try:
        shipped = ship_jobs(jobs, _put_file)
        remote = ray.remote(num_cpus=1)(run_shipped)
        if resources:
            remote = remote.options(resources=dict(resources))
        # the objects as top-level arguments: Ray fetches them to the node before the task starts
        refs = [remote.remote(job, *objects) for job, objects in shipped]
        index = {ref: i for i, ref in enumerate(refs)}
        rows: list[dict | None] = [None] * len(jobs)
        pending = list(refs)
        with _bar(len(jobs), progress) as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    rows[index[ref]] = _result(ref)
                    bar.update(1)
        return rows  # type: ignore[return-value]
    finally:
        if started:
            ray.shutdown()


def _result(ref: Any) -> dict[str, Any]:
    """A task's row; a job's own user-facing error raised as itself (as in-process), not in Ray's wrapping, whose
    text is the remote traceback."""
    import ray

    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as error:
        if isinstance(error.cause, CarpeError | OSError):
            raise error.cause from error
        raise


def run_sweep(
    sessions: Sequence[str | Path],
    grid: Grid,
    workers: int = 1,
    ray_address: str | None = None,
    progress: bool = True,
    ray_resources: Mapping[str, float] | None = None,
) -> list[dict]:
    """Every variant of `grid` on every session; rows in job order (see make_jobs), whatever the backend.

    ray_address: None = no Ray; "local" = start a local Ray with `workers` CPUs; else a cluster's address
    ("HOST:PORT" of its head, "ray://HOST:10001" or "auto"), whose nodes must have carpe installed; the jobs
    take their files with them (see "shipping jobs to Ray"). ray_resources: custom Ray resources each job
    needs besides one CPU (e.g. {"carpe": 1} to keep jobs on the nodes started with that resource).
    """
    if workers < 1:
        raise SweepError(f"workers must be >= 1, got {workers}")
    jobs = make_jobs(sessions, grid)
    if ray_address is not None:
        return _run_ray(jobs, workers, ray_address, progress, ray_resources or {})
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


def write_csv(rows: Sequence[dict], path: str | Path, overwrite: bool = False) -> Path:
    """The rows in job order, columns in COLUMNS order; written to a temporary name, then renamed (over an existing
    file only when `overwrite`)."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise SweepError(f"{path}: exists (pass --overwrite to replace it)")
    with atomic_output(path, overwrite=overwrite) as temporary:  # a reader never sees half a table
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
