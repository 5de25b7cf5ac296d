"""Validation at the door: every setting declares its domain, and every way a value comes in (--set, a TOML file, a
recorded session, Python) is checked against it before anything runs, with one line naming key, value and domain."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path
from typing import get_type_hints

import pytest
from click.testing import CliRunner

from carpe import models
from carpe.cli import main
from carpe.config import (
    FLAG,
    LATER_ADDITIONS,
    NAME,
    PAPER_REID,
    TEXT,
    UNIT,
    ConfigError,
    Domain,
    DomainError,
    Flag,
    Integer,
    Number,
    OneOf,
    OutOfDomain,
    PipelineConfig,
    ReidConfig,
    Text,
    TrackerConfig,
    apply_overrides,
    domain_of_setting,
    load_config,
    paper_reid,
    recorded_config_from_dict,
)
from carpe.errors import CarpeError, ModelError, UsageError
from tests.conftest import DATA, PETS_VIDEO, needs_pets

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
NAN_REFUSED = "--set reid.threshold_k=nan: reid.threshold_k must be a finite number > 0"


def every_setting() -> list[tuple[str, dataclasses.Field, type]]:
    """(`section.key`, field, declared type) of every setting of every section of PipelineConfig."""
    found = []
    for section in dataclasses.fields(PipelineConfig):
        cls = section.default_factory
        hints = get_type_hints(cls)
        found += [(f"{section.name}.{item.name}", item, hints[item.name]) for item in dataclasses.fields(cls)]
    return found


# --- every setting has a domain that fits its type, and today's values are in it ------------------------------------

# The domain classes a setting of each declared type may have: a float setting with an Integer domain would refuse
# every float, a bool with a Text domain would take any string.
FITTING = {bool: (Flag,), int: (Integer,), float: (Number,), str: (OneOf, Text)}


def test_every_setting_of_every_section_declares_a_domain_of_its_type() -> None:
    settings = every_setting()
    assert len(settings) > 60  # every section was walked
    missing = [key for key, item, _ in settings if not isinstance(item.metadata.get("domain"), Domain)]
    assert missing == [], "declare each with carpe.config.setting(default, stage, domain)"
    misfits = [key for key, item, hint in settings if not isinstance(item.metadata["domain"], FITTING[hint])]
    assert misfits == []
    assert domain_of_setting("reid.threshold_k") == Number(0.0, low_open=True)
    assert domain_of_setting("record.compression") == OneOf("zstd", "lz4", "none")


def test_the_defaults_the_papers_reading_and_the_later_additions_are_in_their_domains() -> None:
    defaults = PipelineConfig().to_dict()
    outside = [key for key, item, _ in every_setting() if not item.metadata["domain"].contains(_value(defaults, key))]
    assert outside == []
    for section, settings in LATER_ADDITIONS.items():  # what a session recorded before each setting replays with
        for key, value in settings.items():
            domain_of_setting(f"{section}.{key}").check(value)
    assert paper_reid() == load_config(CONFIGS / "paper.toml").reid
    assert {key: getattr(paper_reid(), key) for key in PAPER_REID} == PAPER_REID


def test_the_int8_recipes_are_the_ones_quantize_knows() -> None:
    from carpe.perception.quantize import RECIPES

    assert set(domain_of_setting("extractor.int8_recipe").choices) == set(RECIPES)


def _value(config: dict, key: str):
    section, name = key.split(".")
    return config[section][name]


# --- the domain classes, on hand-picked values ----------------------------------------------------------------------

NAN, INF = float("nan"), float("inf")


@pytest.mark.parametrize(
    ("domain", "described", "inside", "outside"),
    [
        (Number(0.0, low_open=True), "a finite number > 0", [1e-9, 2.0, 2, 1e300], [NAN, INF, -INF, -1, 0, 0.0, True]),
        (Number(0.0), "a finite number >= 0", [0, 0.0, -0.0, 3.5], [-1e-12, -1, NAN, INF, False]),
        (UNIT, "a finite number in [0, 1]", [0, 0.5, 1, 1.0], [-0.001, 1.0000001, NAN, INF, "0.5"]),
        (Number(0.0, 1.0, low_open=True), "a finite number in (0, 1]", [1e-9, 1.0], [0, 0.0, 1.01, NAN]),
        (Number(-1.0, 1.0), "a finite number in [-1, 1]", [-1, -1.0, 0, 1], [-1.0001, 1.5, NAN, -INF]),
        (
            Number(-math.pi / 2, math.pi / 2, low_open=True, high_open=True),
            "a finite number in (-1.5708, 1.5708)",
            [0.0, 1.57, -1.57],
            [math.pi / 2, -math.pi / 2, 2.0, NAN],
        ),
        (Number(high=5.0, high_open=True), "a finite number < 5", [4.99, -1e9], [5, 5.0, INF, NAN]),
        (Number(high=5.0), "a finite number <= 5", [5, -3], [5.01, NAN]),
        (Number(), "a finite number", [-1e300, 0, 1e300], [NAN, INF, -INF, None, "1"]),
        (Integer(1), "an integer >= 1", [1, 2, 10**20], [0, -5, 2.0, 1.5, True, NAN, "3"]),
        (Integer(0), "an integer >= 0", [0, 7], [-1, False, 0.0]),
        (Integer(1, 100), "an integer from 1 to 100", [1, 90, 100], [0, 101, -1, 50.0]),
        (Integer(high=3), "an integer <= 3", [3, -10], [4]),
        (Integer(), "an integer", [-(10**9), 0], [0.5, True]),
        (OneOf("zstd", "lz4", "none"), "one of zstd, lz4, none", ["zstd", "lz4", "none"], ["LZ4", "", None, 1]),
        (FLAG, "true or false", [True, False], [1, 0, "true", None]),
        (TEXT, "text", ["", "a/b.pt"], [None, 3, b"x"]),
        (NAME, "non-empty text", ["yolox_nano_416x416"], ["", None]),
    ],
)
def test_a_domain_takes_its_values_and_refuses_the_rest(domain: Domain, described, inside, outside) -> None:
    assert domain.describe() == described
    assert [value for value in inside if not domain.contains(value)] == []
    assert [value for value in outside if domain.contains(value)] == []
    for value in inside:
        domain.check(value)
    for value in outside:
        with pytest.raises(OutOfDomain, match=re.escape(f"is not {described}")):
            domain.check(value)


def test_a_setting_whose_default_is_outside_its_domain_is_refused_where_it_is_declared() -> None:
    from carpe.config import setting

    with pytest.raises(ValueError, match="setting default -1 is not an integer >= 1"):
        setting(-1, "decision", Integer(1))
    assert Text(empty=False) == NAME and OneOf("a", "b") != OneOf("b", "a")  # frozen values, compared by content


# --- --set -----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("reid.threshold_k=nan", NAN_REFUSED),
        ("reid.threshold_k=-1", "--set reid.threshold_k=-1: reid.threshold_k must be a finite number > 0"),
        ("reid.threshold_k=inf", "--set reid.threshold_k=inf: reid.threshold_k must be a finite number > 0"),
        ("reid.n_max=-5", "--set reid.n_max=-5: reid.n_max must be an integer >= 1"),
        (
            "reid.blacklist_min_cos=-1.5",
            "--set reid.blacklist_min_cos=-1.5: reid.blacklist_min_cos must be a finite number in [-1, 1]",
        ),
        (
            "detector.score_threshold=1.5",
            "--set detector.score_threshold=1.5: detector.score_threshold must be a finite number in [0, 1]",
        ),
        ("record.compression=gzip", "--set record.compression=gzip: record.compression must be one of zstd, lz4, none"),
        ("record.jpeg_quality=0", "--set record.jpeg_quality=0: record.jpeg_quality must be an integer from 1 to 100"),
        ("extractor.model=", "--set extractor.model=: extractor.model must be non-empty text"),
        (" faces.every_n_frames = 0 ", "--set faces.every_n_frames=0: faces.every_n_frames must be an integer >= 1"),
    ],
)
def test_an_override_outside_its_domain_is_refused_naming_key_value_and_domain(override, message) -> None:
    with pytest.raises(DomainError) as caught:
        apply_overrides(PipelineConfig(), ["reid.confirm_frames=2", override])
    assert str(caught.value) == message
    assert isinstance(caught.value, UsageError) and isinstance(caught.value, CarpeError)  # the CLI: one line, exit 1
    assert "\n" not in str(caught.value)


def test_the_last_override_of_a_key_is_the_one_checked_and_named() -> None:
    with pytest.raises(DomainError, match=r"^--set reid.n_max=0: "):
        apply_overrides(PipelineConfig(), ["reid.n_max=-5", "reid.n_max=0"])
    assert apply_overrides(PipelineConfig(), ["reid.n_max=-5", "reid.n_max=7"]).reid.n_max == 7


def test_settings_that_contradict_each_other_are_refused_naming_both() -> None:
    with pytest.raises(DomainError) as caught:
        apply_overrides(PipelineConfig(), ["tracker.low_threshold=0.7"])
    assert str(caught.value) == (
        "--set tracker.low_threshold=0.7, tracker.high_threshold=0.5: tracker.low_threshold must be <= "
        "tracker.high_threshold (the second association takes the scores between)"
    )
    with pytest.raises(DomainError, match=r"^--set camera.fx=700, camera.fy=0.0: camera fx and fy must be positive"):
        apply_overrides(PipelineConfig(), ["camera.fx=700"])
    with pytest.raises(DomainError, match=r"^--set reid.head_min_samples=81, reid.head_short=16, reid.head_long=64: "):
        apply_overrides(PipelineConfig(), ["reid.head_min_samples=81"])
    # each alone would be refused; together they hold
    both = apply_overrides(PipelineConfig(), ["camera.fx=700", "camera.fy=700", "tracker.low_threshold=0.5"])
    assert (both.camera.fy, both.tracker.low_threshold) == (700.0, 0.5)
    assert apply_overrides(PipelineConfig(), ["reid.head_min_samples=80"]).reid.head_min_samples == 80  # 16 + 64
    # a blacklisted ID still tracked is in view every embed_others_every (5) frames: forgetting it after 5 would
    # forget it while it is there; 6 and 0 (never) hold
    with pytest.raises(DomainError, match=r"^--set reid.blacklist_forget_frames=5, reid.embed_others_every=5: "):
        apply_overrides(PipelineConfig(), ["reid.blacklist_forget_frames=5"])
    assert apply_overrides(PipelineConfig(), ["reid.blacklist_forget_frames=6"]).reid.blacklist_forget_frames == 6
    assert apply_overrides(PipelineConfig(), ["reid.blacklist_forget_frames=0"]).reid.blacklist_forget_frames == 0


def test_a_config_built_in_python_is_checked_too() -> None:
    with pytest.raises(DomainError, match=r"^reid.threshold_k=nan: reid.threshold_k must be a finite number > 0$"):
        ReidConfig(threshold_k=NAN)
    with pytest.raises(DomainError, match=r"^tracker.low_threshold=0.9, tracker.high_threshold=0.5: "):
        dataclasses.replace(TrackerConfig(), low_threshold=0.9)
    with pytest.raises(DomainError, match="reid.n_max must be an integer >= 1"):
        ReidConfig(n_max=2.5)  # a float where an integer belongs, which no parser stood in front of


def test_carpe_config_refuses_an_override_in_one_line() -> None:
    result = CliRunner().invoke(main, ["config", "--set", "reid.n_max=-5"])
    assert result.exit_code == 1
    assert result.output.strip().splitlines() == ["Error: --set reid.n_max=-5: reid.n_max must be an integer >= 1"]


# --- TOML files and recordings ---------------------------------------------------------------------------------------


def test_a_toml_file_with_a_bad_value_is_refused_naming_the_file_and_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[reid]\nthreshold_k = nan\n")  # TOML has nan and inf literals
    with pytest.raises(DomainError) as caught:
        load_config(bad)
    assert str(caught.value) == f"{bad}: reid.threshold_k = nan: reid.threshold_k must be a finite number > 0"
    bad.write_text('[record]\nblur_faces = "faces"\n')
    with pytest.raises(DomainError) as caught:
        load_config(bad)
    assert (
        str(caught.value)
        == f"{bad}: record.blur_faces = 'faces': record.blur_faces must be one of none, bystanders, all"
    )
    bad.write_text("[tracker]\nlow_threshold = 0.6\nhigh_threshold = 0.4\n")
    with pytest.raises(DomainError, match=rf"^{bad}: tracker.low_threshold = 0.6, tracker.high_threshold = 0.4: "):
        load_config(bad)
    # an override given with the file is named as the override, not as the file
    bad.write_text("[reid]\nthreshold_k = 2.5\n")
    with pytest.raises(DomainError, match=r"^--set reid.n_max=-5: "):
        load_config(bad, ["reid.n_max=-5"])


def test_a_recorded_value_outside_todays_domain_is_refused_naming_it_as_recorded() -> None:
    recorded = PipelineConfig().to_dict()
    recorded["reid"]["threshold_k"] = -1.0
    with pytest.raises(DomainError) as caught:
        recorded_config_from_dict(recorded)
    assert str(caught.value) == (
        "recorded with reid.threshold_k=-1.0, which this carpe refuses: reid.threshold_k must be a finite number > 0"
    )
    recorded["reid"]["threshold_k"] = NAN  # as a session's metadata holds it: JSON, which writes NaN
    with pytest.raises(DomainError, match=r"^recorded with reid.threshold_k=nan, which this carpe refuses: "):
        recorded_config_from_dict(json.loads(json.dumps(recorded)))
    recorded["reid"]["threshold_k"] = 2.0
    assert recorded_config_from_dict(recorded) == PipelineConfig()


RECORDED_ELSEWHERE = sorted((DATA / "recorded-elsewhere").glob("*.mcap"))


@pytest.mark.skipif(not RECORDED_ELSEWHERE, reason=f"no sessions in {DATA / 'recorded-elsewhere'} (set CARPE_DATA)")
def test_sessions_recorded_by_an_earlier_release_are_in_todays_domains() -> None:
    from recorder.session import Session

    for path in RECORDED_ELSEWHERE:
        assert Session(path).config.extractor.int8_recipe == "v3", path  # they predate 7-bit weights


# --- the CLI: refused at once, before any model loads ----------------------------------------------------------------


def _carpe(*args: str, env: dict[str, str] | None = None) -> tuple[subprocess.CompletedProcess, float]:
    """`python -m carpe ARGS` as a user runs it, and its wall time in seconds."""
    full_env = {**os.environ, **(env or {})}
    full_env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    started = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "carpe", *args], cwd=ROOT, env=full_env, capture_output=True, text=True, timeout=120
    )
    return done, time.perf_counter() - started


# The libraries every model of carpe runs on: the detector and int8 extractor (onnxruntime), the torch extractor,
# the face embedding (dlib). A run that never imports them has loaded no model.
MODEL_LIBRARIES = ("onnxruntime", "torch", "dlib")


@needs_pets
def test_carpe_run_refuses_a_nan_before_any_model_library_is_imported() -> None:
    done, _ = _carpe("run", str(PETS_VIDEO), "--set", "reid.threshold_k=nan", env={"PYTHONPROFILEIMPORTTIME": "1"})
    imported = {line.split("|")[-1].strip() for line in done.stderr.splitlines() if line.startswith("import time:")}
    lines = [line for line in (done.stdout + done.stderr).splitlines() if not line.startswith("import time:")]
    assert done.returncode == 1 and lines == [f"Error: {NAN_REFUSED}"], done.stdout + done.stderr
    assert imported and not {name for name in imported if name.split(".")[0] in MODEL_LIBRARIES}
    # No timing here (a loaded machine would fail it): that no model library is imported is what keeps the refusal
    # under a second (0.46-0.50 s measured on a 2-core machine, where a run that loads the detector takes seconds).


@needs_pets
def test_carpe_run_refuses_a_bad_config_file_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[reid]\nn_max = -5\n")
    done, _ = _carpe("run", str(PETS_VIDEO), "--config", str(bad), "--quiet")
    assert done.returncode == 1
    assert (done.stdout + done.stderr).strip().splitlines() == [
        f"Error: {bad}: reid.n_max = -5: reid.n_max must be an integer >= 1"
    ]


# --- CARPE_MODELS ----------------------------------------------------------------------------------------------------


def test_a_models_folder_that_does_not_exist_is_an_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    missing = tmp_path / "no-such-models"
    monkeypatch.setenv("CARPE_MODELS", str(missing))
    message = rf"^CARPE_MODELS={missing}: not a folder; point it at the folder that holds the model files"
    with pytest.raises(ModelError, match=message):
        models.resolve("yolox_nano_416x416")
    with pytest.raises(ModelError, match=message):
        models.find("osnet_x0_25_msmt17")
    a_file = tmp_path / "models.txt"
    a_file.write_text("")
    monkeypatch.setenv("CARPE_MODELS", str(a_file))
    with pytest.raises(ModelError, match=rf"^CARPE_MODELS={a_file}: not a folder"):
        models.search_dirs()
    monkeypatch.setenv("CARPE_MODELS", str(tmp_path))  # a folder: searched first, as before
    assert models.search_dirs()[0] == tmp_path
    monkeypatch.setenv("CARPE_MODELS", "")  # empty: unset
    assert tmp_path not in models.search_dirs()


@needs_pets
def test_carpe_run_says_so_in_one_line(tmp_path: Path) -> None:
    done, _ = _carpe(
        "run", str(PETS_VIDEO), "--max-frames", "1", "--quiet", env={"CARPE_MODELS": str(tmp_path / "gone")}
    )
    assert done.returncode == 1
    assert (done.stdout + done.stderr).strip().splitlines() == [
        f"Error: CARPE_MODELS={tmp_path / 'gone'}: not a folder; point it at the folder that holds the model files, "
        "or unset it"
    ]


def test_config_error_is_the_usage_kind() -> None:
    assert issubclass(ConfigError, UsageError) and issubclass(DomainError, ConfigError)
