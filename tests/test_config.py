"""Config files and overrides: unknown keys and wrong types are errors, the paper's reading is one file."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from carpe.config import (
    AT_LEAST_ONE,
    PAPER_REID,
    SETTING_STAGES,
    ConfigError,
    PipelineConfig,
    apply_overrides,
    load_config,
    paper_reid,
    setting,
    stage_of_setting,
)

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_paper_config_file_is_the_papers_reading():
    config = load_config(CONFIGS / "paper.toml")
    assert config.reid == paper_reid()
    assert {key: getattr(config.reid, key) for key in PAPER_REID} == PAPER_REID


def test_overrides_are_typed():
    config = apply_overrides(
        PipelineConfig(), ["reid.threshold_k=3", "faces.enabled=true", "tracker.track_buffer_frames=12"]
    )
    assert config.reid.threshold_k == 3.0 and config.faces.enabled is True and config.tracker.track_buffer_frames == 12


@pytest.mark.parametrize(
    "override, message",
    [
        ("reid.nope=1", "unknown key 'nope'"),
        ("nope.key=1", "unknown section 'nope'"),
        ("reid.confirm_frames=2.5", "expected int"),
        ("faces.enabled=maybe", "expected bool"),
        ("reid", "expected section.key=value"),
    ],
)
def test_bad_overrides(override, message):
    with pytest.raises(ConfigError, match=message):
        apply_overrides(PipelineConfig(), [override])


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    broken = tmp_path / "broken.toml"
    broken.write_text("[reid\nthreshold_k = 2")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(broken)
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[reid]\nthreshold = 2.0\n")
    with pytest.raises(ConfigError, match=r"config.reid: unknown key\(s\) \['threshold'\]"):
        load_config(unknown)


def test_a_config_recorded_before_a_setting_existed_keeps_what_it_did():
    from carpe.config import recorded_config_from_dict

    old = PipelineConfig().to_dict()
    for key in [k for k in old["reid"] if k.startswith("head") or k == "sure_confirm_frames"]:
        del old["reid"][key]  # a session of the release before the learned head
    assert recorded_config_from_dict(old).reid.head is False  # replays decide as it was recorded
    assert recorded_config_from_dict(PipelineConfig().to_dict()).reid.head is True  # a session of now: as written
    assert PipelineConfig().reid.head is True  # new runs have the head


def undeclared_stages(config: type) -> list[str]:
    """'section.key' of every setting of `config`'s sections that declares no stage, or one not in SETTING_STAGES."""
    return [
        f"{section.name}.{item.name}"
        for section in dataclasses.fields(config)
        for item in dataclasses.fields(section.default_factory())
        if item.metadata.get("stage") not in SETTING_STAGES
    ]


def test_every_setting_declares_the_stage_it_changes():
    """The replay planner starts at the stage a setting declares (`setting(default, stage, domain)`): a new setting
    must say which stage it changes, a new faces.* one whether faces are found again or only re-matched."""
    assert undeclared_stages(PipelineConfig) == [], "declare each with carpe.config.setting(default, stage, domain)"

    @dataclasses.dataclass(frozen=True)
    class Section:
        declared: int = setting(1, "tracker", AT_LEAST_ONE)
        plain: int = 2  # no stage: the check names it

    @dataclasses.dataclass(frozen=True)
    class Config:
        section: Section = dataclasses.field(default_factory=Section)

    assert undeclared_stages(Config) == ["section.plain"]
    assert stage_of_setting("faces.tolerance") == "face-matching" and stage_of_setting("record.compression") == "none"
    with pytest.raises(ValueError, match="expected one of"):
        setting(1, "decisions", AT_LEAST_ONE)
    with pytest.raises(ConfigError, match="unknown key 'nope'"):
        stage_of_setting("reid.nope")


def test_a_removed_setting_replays_when_it_agreed_with_its_successor_and_is_refused_otherwise() -> None:
    from carpe.config import REMOVED, Fixed, apply_overrides, recorded_config_from_dict

    assert REMOVED["reid"] == {"head_trust": "head_accept", "head_lead": Fixed(0.0)}
    recorded = PipelineConfig().to_dict()
    recorded["reid"]["head_trust"] = recorded["reid"]["head_accept"]  # what every session recorded it as
    assert recorded_config_from_dict(recorded) == PipelineConfig()
    recorded["reid"]["head_trust"] = 0.3
    with pytest.raises(ConfigError, match=r"recorded with reid.head_trust=0.3, which this carpe removed"):
        recorded_config_from_dict(recorded)
    # a setting removed with the value it now has: a session recorded with that value replays, others are refused
    recorded = PipelineConfig().to_dict()
    recorded["reid"]["head_lead"] = 0.0
    assert recorded_config_from_dict(recorded) == PipelineConfig()
    recorded["reid"]["head_lead"] = 0.05  # the default of the releases that had it
    with pytest.raises(ConfigError, match=r"reid.head_lead=0.05, which this carpe removed \(it now decides as "):
        recorded_config_from_dict(recorded)
    with pytest.raises(ConfigError, match="head_lead"):
        apply_overrides(PipelineConfig(), ["reid.head_lead=0.05"])  # no longer a setting
