"""`carpe sweep --ray ADDRESS` on a real two-node Ray cluster on this machine: the jobs take their files with them.

The second node runs, where `unshare` may make a mount namespace, with an empty folder mounted over pytest's
temporary folder: the sessions, the grid and the gt file are not there for it, so a job that opened a path of
the driver would fail on it. `ray stop` stops every Ray process of the machine (it matches process names),
other tests' instances included, so the fixture stops only what it started: the processes of its `ray start`
process groups and their descendants (Ray's workers have process groups of their own).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from replay import sweep
from replay.sweep import RayClusterError, load_grid, make_jobs, run_shipped, run_sweep, ship_jobs, write_csv
from tests.conftest import PETS_GT

ray = pytest.importorskip("ray")
psutil = pytest.importorskip("psutil")

RAY = Path(sys.executable).with_name("ray")  # the `ray` command of this environment
# Variants that replay from the embeddings the recording has: it embeds the others in view only every few frames
# (reid.embed_others_every), and a variant that needs more (reid.threshold_k=1.0 on this session) fails.
GRID = """
[grid]
"reid.confirm_frames" = [1, 3]

[[variant]]

[[variant]]
"reid.enabled" = false

[gt."pets.mcap"]
file = "gt.txt"
target_ids = [1, 19]

[gt."pets_copy.mcap"]
file = "gt.txt"
target_ids = [1, 19]
"""


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _can_hide(folder: Path) -> bool:
    """Whether a process may get a mount namespace of its own with `folder` covered (a user namespace suffices)."""
    if shutil.which("unshare") is None:
        return False
    probe = _hidden(folder, ["true"])
    return subprocess.run(probe, capture_output=True, timeout=30).returncode == 0


def _hidden(folder: Path, command: list[str]) -> list[str]:
    """`command` in a mount namespace of its own, where an empty tmpfs covers `folder`."""
    script = 'mount -t tmpfs carpe-hidden "$0" && exec "$@"'
    return ["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script, str(folder), *command]


def _stop(groups: list[int]) -> None:
    """SIGKILL, as `ray stop --force` sends, to the processes of `groups` and their descendants, and no other."""
    victims: dict[int, psutil.Process] = {}
    for process in psutil.process_iter():
        try:
            if os.getpgid(process.pid) in groups:
                victims[process.pid] = process
                victims.update((child.pid, child) for child in process.children(recursive=True))
        except (psutil.Error, OSError):
            continue  # gone meanwhile
    for process in victims.values():
        try:
            process.send_signal(signal.SIGKILL)
        except psutil.Error:
            pass
    psutil.wait_procs(list(victims.values()), timeout=10)


@dataclass(frozen=True)
class Cluster:
    address: str
    second_node: str  # its node id
    hidden: Path | None  # what the second node cannot see, or None where no namespace could be made


def _alive_nodes(address: str, deadline: float) -> list[dict]:
    """The cluster's alive nodes once there are two (polled: the second registers after its `ray start`)."""
    ray.init(address=address, include_dashboard=False, log_to_driver=False)
    try:
        while True:
            nodes = [node for node in ray.nodes() if node["Alive"]]
            if len(nodes) >= 2 or time.monotonic() > deadline:
                return nodes
            time.sleep(0.5)
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def cluster(tmp_path_factory) -> Iterator[Cluster]:
    """A head node and a second node with a `second_node` resource, 1 CPU each, on loopback."""
    if not RAY.exists():
        pytest.skip(f"no `ray` command beside {sys.executable}")
    hidden = tmp_path_factory.getbasetemp()  # every file the tests write, the sessions included
    marker = hidden / "driver-only"
    marker.write_text("the driver's disk\n", encoding="utf-8")
    hide = _can_hide(hidden)
    # Ray's sockets are in its temp dir, whose paths may not exceed ~107 bytes: a short folder, beside pytest's.
    temp_dir = Path(tempfile.mkdtemp(prefix="carpe-ray-"))
    port = _free_port()
    address = f"127.0.0.1:{port}"
    common = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--disable-usage-stats", "--temp-dir", str(temp_dir)]
    # fixed default ports (client server 10001, agents 52365) would clash with another Ray on the machine
    head = [str(RAY), "start", "--head", "--port", str(port), "--include-dashboard=false", *common]
    head += ["--ray-client-server-port", str(_free_port()), "--dashboard-port", str(_free_port())]
    head += ["--dashboard-agent-listen-port", str(_free_port())]
    second = [str(RAY), "start", "--address", address, *common, "--resources", json.dumps({"second_node": 1})]
    second += ["--dashboard-agent-listen-port", str(_free_port())]
    groups: list[int] = []
    try:
        for command in (head, _hidden(hidden, second) if hide else second):
            # a session of its own: the daemons it leaves keep its process group, which _stop ends
            started = subprocess.Popen(
                command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True
            )
            groups.append(started.pid)
            output, _ = started.communicate(timeout=120)
            assert started.returncode == 0, output.decode(errors="replace")
        nodes = _alive_nodes(address, time.monotonic() + 60)
        assert len(nodes) == 2, nodes
        (second_node,) = [node["NodeID"] for node in nodes if "second_node" in node["Resources"]]
        yield Cluster(address, second_node, hidden if hide else None)
    finally:
        _stop(groups)
        shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.fixture(scope="module")
def inputs(pets_session, tmp_path_factory) -> tuple[list[Path], Path]:
    """Two sessions (a recorded one and a copy: two objects to ship) and a grid with their ground truth."""
    folder = tmp_path_factory.mktemp("driver")
    sessions = [folder / "pets.mcap", folder / "pets_copy.mcap"]
    for session in sessions:
        shutil.copyfile(pets_session, session)
    shutil.copyfile(PETS_GT, folder / "gt.txt")
    grid = folder / "grid.toml"
    grid.write_text(GRID, encoding="utf-8")
    return sessions, grid


def test_the_second_node_cannot_see_the_driver_files(cluster):
    if cluster.hidden is None:
        pytest.skip("no mount namespace here (unshare): the second node shares this disk")

    @ray.remote(num_cpus=1)
    def sees(path: str) -> bool:
        return os.path.exists(path)

    marker = str(cluster.hidden / "driver-only")
    ray.init(address=cluster.address, include_dashboard=False, log_to_driver=False)
    try:
        assert ray.get(sees.options(resources={"second_node": 1}).remote(marker)) is False
        assert ray.get(sees.options(resources={"node:__internal_head__": 0.01}).remote(marker)) is True
    finally:
        ray.shutdown()


def test_two_nodes_give_the_csv_of_one_process(cluster, inputs, tmp_path):
    sessions, grid = inputs
    alone = write_csv(run_sweep(sessions, load_grid(grid), progress=False), tmp_path / "alone.csv")

    # the real command, in a process of its own, on whichever nodes Ray picks
    command = [sys.executable, "-m", "carpe.cli", "sweep", *map(str, sessions), "--grid", str(grid)]
    command += ["--out", str(tmp_path / "cli.csv"), "--ray", cluster.address, "--quiet"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=180, cwd=tmp_path)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.endswith(f"wrote {tmp_path / 'cli.csv'} (8 rows)\n")

    # every job on the second node: where the files are hidden, only what was shipped is there
    rows = run_sweep(
        sessions, load_grid(grid), ray_address=cluster.address, progress=False, ray_resources={"second_node": 1}
    )
    second = write_csv(rows, tmp_path / "second.csv")

    assert (tmp_path / "cli.csv").read_bytes() == alone.read_bytes()
    assert second.read_bytes() == alone.read_bytes()
    assert [(r["session"], r["variant"]) for r in rows[:2]] == [("pets.mcap", "reid.confirm_frames=1")] + [
        ("pets_copy.mcap", "reid.confirm_frames=1")
    ]
    assert len({r["agreement_pct"] for r in rows}) > 1  # the variants decide differently: a mix-up would show
    assert all(r["f1"] is not None for r in rows)


def test_an_address_nobody_listens_at(inputs):
    from click.testing import CliRunner

    from carpe.cli import main

    sessions, grid = inputs
    address = f"127.0.0.1:{_free_port()}"
    with pytest.raises(RayClusterError, match=rf"cannot reach the Ray cluster at {address}: .*ray start --head"):
        run_sweep(sessions, load_grid(grid), ray_address=address, progress=False)
    args = ["sweep", *map(str, sessions), "--grid", str(grid), "--out", "x.csv", "--ray", address, "--quiet"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 1
    assert result.output.startswith(f"Error: cannot reach the Ray cluster at {address}")
    assert result.output.count("\n") == 1
    with pytest.raises(RayClusterError, match="expected HOST:PORT"):
        run_sweep(sessions, load_grid(grid), ray_address="headnode", progress=False)


class _Ref(str):
    """A stand-in for an ObjectRef: ship_jobs only asks it for hex()."""

    def hex(self) -> str:  # type: ignore[override]
        return str(self)


def test_a_shipped_job_holds_no_path_of_the_driver(inputs, tmp_path, monkeypatch):
    sessions, grid = inputs
    weights = (tmp_path / "adapted.pth").resolve()
    weights.write_bytes(b"checkpoint bytes")
    jobs = make_jobs(sessions, load_grid(grid))
    jobs.append(sweep.Job(jobs[0].session, (f"extractor.weights={weights}", "reid.threshold_k=2.5"), jobs[0].gt))
    put: list[Path] = []

    def store(path: Path) -> _Ref:
        put.append(path)
        return _Ref(f"object{len(put)}")

    shipped = ship_jobs(jobs, store)
    # each distinct file once, however many jobs use it: two sessions, the gt file, the weights
    assert put == [sessions[0].resolve(), Path(grid.parent / "gt.txt").resolve(), sessions[1].resolve(), weights]
    for job, _ in shipped[:-1]:
        assert str(sessions[0].parent) not in repr(job)
    for job, _ in shipped:  # what a worker opens: names in its own folder (the overrides as given name the row)
        assert "/" not in job.session and job.gt is not None and not Path(job.gt.file).is_absolute()
        assert not any(Path(name).is_absolute() or ".." in name for name in job.files)
    last, objects = shipped[-1]
    assert last.files == ("pets.mcap", "gt/gt.txt", "set0/adapted.pth") and objects[2] == "object4"

    # on the worker: the files written to a private folder, the override pointed at its copy, the row named as given
    seen = {}

    def row(job: sweep.Job, variant: str, content: tuple[str, ...]) -> dict:
        seen.update(weights=Path(job.overrides[0].partition("=")[2]).read_bytes(), variant=variant, session=job.session)
        seen.update(folder=Path(job.session).parent, content=content)
        return {}

    monkeypatch.setattr(sweep, "_row", row)
    data = [np.frombuffer(Path(path).read_bytes(), dtype=np.uint8) for path in (sessions[0], PETS_GT, weights)]
    run_shipped(last, *data)
    assert seen["weights"] == b"checkpoint bytes"
    assert seen["variant"] == f"extractor.weights={weights} reid.threshold_k=2.5"
    assert Path(seen["session"]).name == "pets.mcap" and seen["content"] == ("object1",)
    assert not seen["folder"].exists()  # removed after the job
