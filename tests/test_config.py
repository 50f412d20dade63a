"""The typed config: defaults, TOML, --set overrides, strict errors that name the key."""

from __future__ import annotations

import pytest

from rgdagger import configlib
from rgdagger.config import Config, config_dict, load_config
from rgdagger.errors import ConfigError


def test_defaults_are_the_thesis_protocol():
    cfg = load_config()
    assert cfg.sim.speed_kmh == 20.0 and cfg.sim.control_hz == 5.0
    assert cfg.sim.road_width_m == 3.1
    assert cfg.tracks.base_seconds == 1200 and cfg.tracks.train_tracks == 10
    assert cfg.tracks.train_seconds == 30 and cfg.tracks.test_seconds == 900
    assert cfg.rules.beta0 == 0.75 and cfg.rules.tau == 0.8 and cfg.rules.chi == 0.02
    assert cfg.signals.lane_probs == (1.0, 1.0, 1.0, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1)


def test_toml_then_overrides(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('seed = 7\n[sim]\nspeed_kmh = 30\n[tracks]\nthemes = ["city"]\n')
    cfg = load_config(path, ["sim.speed_kmh=25", "train.epochs=3"])
    assert cfg.seed == 7
    assert cfg.sim.speed_kmh == 25.0 and isinstance(cfg.sim.speed_kmh, float)
    assert cfg.tracks.themes == ("city",)
    assert cfg.train.epochs == 3
    # untouched sections keep their defaults
    assert cfg.sim.control_hz == 5.0


def test_round_trip_through_plain_data():
    cfg = load_config(overrides=["seed=3", "expert.kind=human"])
    again = configlib.from_dict(Config, config_dict(cfg))
    assert again == cfg


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("sim.bogus=1", "unknown key bogus"),
        ("sim.speed_kmh='fast'", "sim.speed_kmh: expected a number"),
        ("sim.speed_kmh=-1", "sim.speed_kmh must be a positive number"),
        ("sim.road_width_m=1.5", "too narrow"),
        ("expert.kind=robot", "expert.kind: 'robot' is not one of"),
        ("train.epochs=1.5", "train.epochs: expected an integer"),
        ("nosuch.key=1", "unknown key nosuch"),
        ("sim", "expected KEY=VALUE"),
    ],
)
def test_bad_values_name_the_key(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(overrides=[override])


def test_bad_toml_names_the_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("[sim\nspeed = 1")
    with pytest.raises(ConfigError, match=r"broken\.toml: not valid TOML"):
        load_config(path)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")


def test_field_docstrings_are_the_help():
    docs = configlib.field_docs(Config)
    assert "Master seed" in docs["seed"]
    rows = configlib.describe(Config)
    keys = [k for k, _, _ in rows]
    assert "sim.speed_kmh" in keys and "rules.beta0" in keys
    assert all(doc for _, _, doc in rows), [k for k, _, d in rows if not d]


def test_resolved_config_round_trips_through_toml(tmp_path, capsys):
    from rgdagger.__main__ import main as rgdagger_cli

    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    assert rgdagger_cli(["config", "--config", str(root / "configs/quick.toml")]) == 0
    resolved = tmp_path / "resolved.toml"
    resolved.write_text(capsys.readouterr().out)
    assert load_config(resolved) == load_config(root / "configs/quick.toml")


def test_config_reference_in_docs_is_current():
    from rgdagger.__main__ import reference_markdown

    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    assert (root / "docs/CONFIG.md").read_text() == reference_markdown(), (
        "docs/CONFIG.md is stale: run `python -m rgdagger config --reference > docs/CONFIG.md`"
    )


def test_shipped_configs_load():
    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    quick = load_config(root / "configs/quick.toml")
    thesis = load_config(root / "configs/thesis.toml")
    assert len(quick.experiment.algorithms) == 7 and quick.seeds == (0,)
    assert thesis.tracks.base_seconds == 1200 and thesis.experiment.iterations == 10
    assert thesis.experiment.ensemble_members == 10
