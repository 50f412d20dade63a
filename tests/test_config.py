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
        ("sim.bogus=1", "unknown key 'sim.bogus'"),
        ("sim.speed_kmh='fast'", "sim.speed_kmh: expected a number"),
        ("sim.speed_kmh=-1", "sim.speed_kmh must be a positive number"),
        ("sim.road_width_m=1.5", "too narrow"),
        ("expert.kind=robot", "expert.kind: 'robot' is not one of"),
        ("train.epochs=1.5", "train.epochs: expected an integer"),
        ("nosuch.key=1", "unknown key 'nosuch.key'"),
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


# --- a bad --set key names the --set argument and the nearest key -----------------------------


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("train.epoch=3",
         "--set train.epoch=3: unknown key 'train.epoch'; did you mean train.epochs?"),
        ("trains.epochs=3",
         "--set trains.epochs=3: unknown key 'trains.epochs'; did you mean train.epochs?"),
        ("sim.speed_kmh.x=1", "--set sim.speed_kmh.x=1: sim.speed_kmh is a value, not a table"),
        ("zzzz=1", "--set zzzz=1: unknown key 'zzzz'"),
    ],
)  # fmt: skip
def test_a_bad_set_key_names_the_set_argument_and_the_nearest_key(tmp_path, override, message):
    conf = tmp_path / "c.toml"
    conf.write_text("seed = 1\n")
    with pytest.raises(ConfigError) as err:
        load_config(conf, [override])
    assert str(err.value) == message  # the --set argument, never the TOML file
    assert "c.toml" not in str(err.value)


def test_a_set_key_under_a_free_form_table_is_the_tables_to_check():
    cfg = load_config(overrides=["select.ranges.signal_lane=[0.3, 1.0]"])
    assert cfg.select.ranges == {"signal_lane": (0.3, 1.0)}


def test_a_misspelt_key_in_a_file_suggests_the_nearest(tmp_path):
    conf = tmp_path / "c.toml"
    conf.write_text("[train]\nepoch = 3\n")
    with pytest.raises(
        ConfigError, match=r"c\.toml: train: unknown key epoch; did you mean epochs\?"
    ):
        load_config(conf)


# --- the config-differs warning: a pure diff -----------------------------------------------------


def test_config_differences_by_hand():
    ours = {
        "seed": 0,
        "tracks": {"base_seconds": 1200.0, "test_seconds": 900.0},
        "train": {"epochs": 30, "members": 1},
        "experiment": {"seeds": [0]},
    }
    recorded = {"seed": 0, "tracks": {"base_seconds": 300, "test_seconds": 900},
                "train": {"epochs": 8, "members": 3}, "experiment": {"seeds": [0.0]},
                "log": {"chunk_seconds": 1.0}}  # fmt: skip
    diffs = configlib.config_differences(ours, recorded)
    # 900 and 900.0 are the same (a TOML integer for a float key); ours' order; a key only
    # one side has (log.chunk_seconds: another version's config) is not compared
    assert [(d.key, d.ours, d.recorded) for d in diffs] == [
        ("tracks.base_seconds", 1200.0, 300),
        ("train.epochs", 30, 8),
        ("train.members", 1, 3),
    ]
    assert str(diffs[0]) == "tracks.base_seconds 1200.0 here, 300 recorded"
    kept = configlib.config_differences(ours, recorded, ignore=("train.members", "log"))
    assert [d.key for d in kept] == ["tracks.base_seconds", "train.epochs"]
    assert configlib.config_differences(ours, ours) == []
    assert configlib.config_differences({"a": True}, {"a": 1}) != []  # a bool is not a number


def test_describe_differences_is_compact():
    diffs = [configlib.Difference(f"k{i}", i, i + 1) for i in range(6)]
    assert configlib.describe_differences(diffs[:1]) == "k0 0 here, 1 recorded"
    text = configlib.describe_differences(diffs, limit=2)
    assert text == "k0 0 here, 1 recorded; k1 1 here, 2 recorded (and 4 more keys)"
    long = configlib.Difference("x", "a" * 100, "b")
    assert len(str(long)) < 70


def test_the_warning_names_the_input_and_skips_the_stage_keys():
    import warnings

    ours = config_dict(load_config())
    quick = config_dict(load_config(__import__("pathlib").Path(__file__).resolve().parents[1]
                                    / "configs/quick.toml"))  # fmt: skip
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert configlib.warn_config_differs(quick, {"a": quick, "b": None}) == {}
        members = dict(quick, train=dict(quick["train"], members=7, safety_head=True))
        assert configlib.warn_config_differs(quick, {"card": members}) == {}  # stage keys
        found = configlib.warn_config_differs(
            ours, {"x.mcap": quick, "y.mcap": quick, "z.mcap": quick}
        )
    assert set(found) == {"x.mcap", "y.mcap", "z.mcap"}
    assert len(caught) == 1 and caught[0].category is configlib.ConfigWarning
    text = str(caught[0].message)
    assert "3 inputs (x.mcap, ...)" in text
    assert "tracks.base_seconds 1200.0 here, 300.0 recorded" in text
    assert "more key" in text and "--config" in text
