"""`replay.sweep`: a grid of decision-stage variants over two real sessions, the same rows on every backend."""

from __future__ import annotations

from pathlib import Path

import pytest

from replay.sweep import METRICS, SweepError, format_results, load_grid, read_csv, run_sweep, sort_rows, write_csv
from tests.conftest import PETS_GT, TUD_GT

THRESHOLDS = [1.0, 1.25, 1.5, 1.75, 2.0, 2.25, 2.5, 3.0, 3.5, 4.0]  # 2.0 is the recorded default
RECORDED = "reid.confirm_frames=3 reid.threshold_k=2.0"  # ReidConfig defaults, in sorted key order


def _write_grid(folder: Path, body: str) -> Path:
    path = folder / "grid.toml"
    path.write_text(body, encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def grid_file(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("grid")
    return _write_grid(
        folder,
        f"""
[grid]
"reid.threshold_k" = {THRESHOLDS}
"reid.confirm_frames" = [1, 3]

[gt."pets.mcap"]
file = "{PETS_GT}"
target_ids = [1, 19]

[gt."tud.mcap"]
file = "{TUD_GT}"
target_ids = [2]
""",
    )


@pytest.fixture(scope="module")
def sessions(pets_session, tud_session) -> list[Path]:
    return [pets_session, tud_session]


@pytest.fixture(scope="module")
def in_process_rows(sessions, grid_file) -> list[dict]:
    return run_sweep(sessions, load_grid(grid_file), workers=1, progress=False)


@pytest.fixture(scope="module")
def pool_rows(sessions, grid_file) -> list[dict]:
    return run_sweep(sessions, load_grid(grid_file), workers=2, progress=False)


def test_grid_order(grid_file):
    grid = load_grid(grid_file)
    assert len(grid.variants) == 20
    # keys in sorted order, values in file order, the last key varying fastest
    assert grid.variants[0] == ("reid.confirm_frames=1", "reid.threshold_k=1.0")
    assert grid.variants[1] == ("reid.confirm_frames=1", "reid.threshold_k=1.25")
    assert grid.variants[10] == ("reid.confirm_frames=3", "reid.threshold_k=1.0")
    assert set(grid.gt) == {"pets.mcap", "tud.mcap"}


def test_in_process(in_process_rows, tmp_path):
    rows = in_process_rows
    assert len(rows) == 2 * 20
    assert [r["session"] for r in rows[:2]] == ["pets.mcap", "tud.mcap"]  # variants outer, sessions inner
    assert all(r["replayed_from"] == "decision" for r in rows)
    recorded = [r for r in rows if r["variant"] == RECORDED]
    assert len(recorded) == 2
    assert all(r["agreement_pct"] == 100.0 for r in recorded)
    assert all(r["f1"] is not None and r["frames"] > 100 for r in rows)
    assert len({(r["session"], r["variant"]) for r in rows}) == 40
    assert any(r["agreement_pct"] < 100.0 for r in rows)  # the grid does change decisions

    ordered = sort_rows(rows, "f1")
    keys = [(-r["f1"], r["session"], r["variant"]) for r in ordered]
    assert keys == sorted(keys)
    table = format_results(rows, sort="f1")
    print("\n" + table)
    lines = table.splitlines()
    assert len(lines) == 2 + 40
    assert {line.index("reid.") for line in lines[2:]} == {lines[0].index("variant")}  # aligned columns
    assert {len(line) for line in lines[2:]} == {len(lines[1])}  # numbers right-aligned to the rule

    path = write_csv(rows, tmp_path / "results.csv")
    assert read_csv(path) == rows
    assert not list(tmp_path.glob(".*partial"))


def test_pool_gives_the_same_rows(in_process_rows, pool_rows):
    assert pool_rows == in_process_rows


def test_ray_gives_the_same_rows(sessions, grid_file, pool_rows):
    pytest.importorskip("ray")
    rows = run_sweep(sessions, load_grid(grid_file), workers=2, ray_address="local", progress=False)
    assert rows == pool_rows


def test_unknown_key(tmp_path):
    path = _write_grid(tmp_path, '[grid]\n"reid.treshold_k" = [1.0, 2.0]\n')
    with pytest.raises(SweepError, match=r"treshold_k") as caught:
        load_grid(path)
    assert str(path) in str(caught.value)


def test_unknown_key_in_a_variant(tmp_path):
    path = _write_grid(tmp_path, '[[variant]]\n"detector.nope" = 1\n')
    with pytest.raises(SweepError, match=r"nope"):
        load_grid(path)


def test_missing_gt_file(tmp_path):
    path = _write_grid(
        tmp_path, '[grid]\n"reid.threshold_k" = [2.0]\n[gt."pets.mcap"]\nfile = "no/gt.txt"\ntarget_ids = [1]\n'
    )
    with pytest.raises(SweepError, match=r"gt file .*no/gt.txt not found"):
        load_grid(path)


def test_empty_grid(tmp_path):
    with pytest.raises(SweepError, match="empty"):
        load_grid(_write_grid(tmp_path, "[grid]\n"))
    with pytest.raises(SweepError, match="non-empty list"):
        load_grid(_write_grid(tmp_path, '[grid]\n"reid.threshold_k" = []\n'))


def test_unknown_sort_metric():
    rows = [{"session": "a.mcap", "variant": "recorded", **dict.fromkeys(METRICS)}]
    with pytest.raises(SweepError, match=r"unknown sort metric 'fscore'.*visible_correct_pct"):
        format_results(rows, sort="fscore")


def test_recorded_variant_and_bools(tmp_path):
    grid = load_grid(_write_grid(tmp_path, '[[variant]]\n\n[[variant]]\n"reid.enabled" = false\n'))
    assert grid.variants == ((), ("reid.enabled=false",))


def test_carpe_sweep_command(sessions, grid_file, in_process_rows, tmp_path):
    from click.testing import CliRunner

    from carpe.cli import main

    out = tmp_path / "cli.csv"
    args = ["sweep", *map(str, sessions), "--grid", str(grid_file), "--out", str(out), "--sort", "f1", "--quiet"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert read_csv(out) == in_process_rows
    assert result.output == format_results(in_process_rows, sort="f1") + f"wrote {out} ({len(in_process_rows)} rows)\n"
    bad = CliRunner().invoke(main, [*args[:-3], "--sort", "speed"])
    assert bad.exit_code == 1 and "speed" in bad.output
