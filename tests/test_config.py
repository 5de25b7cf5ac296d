"""Config files and overrides: unknown keys and wrong types are errors, the paper's reading is one file."""

from __future__ import annotations

from pathlib import Path

import pytest

from carpe.config import PAPER_REID, ConfigError, PipelineConfig, apply_overrides, load_config, paper_reid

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
