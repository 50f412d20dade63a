"""Selections on hand-built index frames: named rules, every filter at its edges, counts, errors.

The frame below is small enough to count by hand. Each track is a string, one letter per step:
``E`` expert controls (and is queried), ``q`` novice drives and the expert is queried, ``N``
novice drives, expert not queried.

    log a, iteration 1:  track a0 "NNqEEENNqE" (steps 0-9), track a1 "EEqNNEEN" (steps 10-17)
    log b, iteration 0:  track b0 "EEEE" (steps 0-3)
    log c, iteration 2:  track c0 "NNNEE" (steps 0-4)
    log t, iteration 1, a test drive: track t0 "EEE"

Takeovers (controller becomes expert inside a track): a 3, 9, 15; c 3 (a 10 and b 0 are track
starts, not takeovers). Expert-controlled: a 8, b 4, c 2 (14). Queried: a 11, b 4, c 2 (17).
signal_lane = (step % 10) / 10; falls at a 4 (E), a 12 (q), c 0 (N). dt = 0.2 s.
"""

from __future__ import annotations

import json
import math

import numpy as np
import polars as pl
import pytest

from rgdagger.collect.rules import RULES
from rgdagger.config.datasets import SelectConfig
from rgdagger.datasets.select import (
    SELECTIONS,
    SINCE_TAKEOVER,
    TO_TAKEOVER,
    config_from_mapping,
    parse_int_list,
    parse_range,
    parse_window,
    plan_selection,
    select,
    with_context,
)
from rgdagger.errors import ConfigError, DataError

DT = 0.2


def log_frame(name, iteration, tracks, *, kind="train", falls=(), algorithm="rg"):
    """Index rows of one log from track strings (see the module docstring)."""
    rows, step = [], 0
    for ti, spec in enumerate(tracks):
        prev = None
        for k, ch in enumerate(spec):
            controller = "expert" if ch == "E" else "novice"
            queried = ch in "Eq"
            rows.append(
                dict(
                    file=f"{name}.mcap", file_sha256=name * 8, algorithm=algorithm,
                    iteration=iteration, seed=0, kind=kind, schema_version="1.0",
                    track_index=ti, track_id=f"{name}{ti}", step=step, track_step=k,
                    sim_time=round(step * DT, 9), controller=controller, expert_queried=queried,
                    expert_steer=round((step % 7) / 10 - 0.3, 3) if queried else None,
                    signal_lane=(step % 10) / 10, rule_p=None if step % 2 else 0.5,
                    x=float(step), y=0.0, yaw=0.0, fall=step in falls,
                    takeover=prev is not None and prev != controller and controller == "expert",
                    handback=prev is not None and prev != controller and controller == "novice",
                    dt=DT, track_kind=kind, track_time=round(k * DT, 9), has_frame=True,
                )
            )  # fmt: skip
            prev = controller
            step += 1
    return rows


def make_index(extra_rows=()):
    rows = (
        log_frame("a", 1, ["NNqEEENNqE", "EEqNNEEN"], falls={4, 12})
        + log_frame("b", 0, ["EEEE"])
        + log_frame("c", 2, ["NNNEE"], falls={0})
        + log_frame("t", 1, ["EEE"], kind="test")
        + list(extra_rows)
    )
    return pl.DataFrame(rows, schema_overrides={"iteration": pl.Int32, "expert_steer": pl.Float64,
                                                "rule_p": pl.Float64})  # fmt: skip


INDEX = make_index()


def rows(name="rg", **kw) -> list[tuple[str, int]]:
    """(log, step) of the selected rows."""
    out = select(INDEX, name, SelectConfig(**kw)).frame
    return list(
        zip(out["file_sha256"].str.slice(0, 1).to_list(), out["step"].to_list(), strict=True)
    )


def count(name="rg", **kw) -> int:
    return len(rows(name, **kw))


# --- named selections ------------------------------------------------------------------------
def test_registry_mirrors_the_decision_rules():
    assert set(SELECTIONS) == set(RULES)
    for name, cls in RULES.items():
        assert SELECTIONS[name].label_steps == cls.label_steps
    assert SELECTIONS["bc"].label_steps == SELECTIONS["vanilla"].label_steps == "queried"
    for name in ("ensemble", "rg", "hg", "safe", "rg_doubt"):
        assert SELECTIONS[name].label_steps == "expert_controlled"


def test_expert_controlled_selection_takes_every_iteration_up_to_the_newest():
    got = rows("rg")
    a = [3, 4, 5, 9, 10, 11, 15, 16]
    assert got == [("a", s) for s in a] + [("b", s) for s in range(4)] + [("c", 3), ("c", 4)]
    for name in ("ensemble", "hg", "safe", "rg_doubt"):
        assert count(name) == 14


def test_queried_selection_keeps_every_labelled_step():
    assert count("vanilla") == 17 and count("bc") == 17
    assert ("a", 2) in rows("vanilla") and ("a", 0) not in rows("vanilla")


def test_upto_aggregates_d0_to_dn_and_always_keeps_the_base():
    assert count(upto=0) == 4  # b only
    assert count(upto=1) == 12  # b + a
    assert count(upto=2) == 14
    assert count(upto=99) == 14


def test_test_drives_never_enter_a_training_set():
    assert all(log != "t" for log, _ in rows("vanilla"))


def test_label_is_the_expert_steer_as_float32():
    out = select(INDEX, "vanilla").frame
    assert out["label"].dtype == pl.Float32
    np.testing.assert_allclose(out["label"].to_numpy(), out["expert_steer"].to_numpy(), atol=1e-7)
    assert out["label"].null_count() == 0


def test_rows_without_a_frame_are_not_selected():
    index = INDEX.with_columns(
        has_frame=~((pl.col("file_sha256") == "a" * 8) & (pl.col("step") == 3))
    )
    assert select(index, "rg").frame.height == 13


# --- user filters ----------------------------------------------------------------------------
def test_iterations_filter_can_drop_the_base_explicitly():
    assert count(iterations=(1, 2)) == 10
    assert count(iterations=(0,)) == 4


def test_tracks_and_controller():
    assert count(tracks=("a1",)) == 4
    assert count(tracks=("a1", "c0")) == 6
    assert rows("vanilla", controller="novice") == [("a", 2), ("a", 8), ("a", 12)]
    assert count("vanilla", controller="expert") == 14


def test_time_windows_are_half_open_and_union():
    # sim_time in [0.6, 1.0): steps 3 and 4 of every log
    assert rows(time=((0.6, 1.0),)) == [("a", 3), ("a", 4), ("b", 3), ("c", 3), ("c", 4)]
    assert count(time=((0.6, 1.0), (3.0, 3.2))) == 6  # + a 15 (3.0 s); a 16 at 3.2 is out
    # track_time [0, 0.4): first two steps of each track
    assert rows(track_time=((0.0, 0.4),)) == [("a", 10), ("a", 11), ("b", 0), ("b", 1)]


def test_ranges_are_inclusive_and_open_ended():
    assert rows(ranges={"signal_lane": (0.5, math.inf)}) == [
        ("a", 5),
        ("a", 9),
        ("a", 15),
        ("a", 16),
    ]
    assert rows(ranges={"signal_lane": (0.5, 0.5)}) == [("a", 5), ("a", 15)]
    assert count(ranges={"signal_lane": (-math.inf, 0.4)}) == 10
    assert count(ranges={"signal_lane": (-math.inf, math.inf)}) == 14


def test_a_range_over_nulls_removes_those_rows():
    # rule_p is null on odd steps; expert rows on even steps: a 4, 10, 16; b 0, 2; c 4
    assert count(ranges={"rule_p": (-math.inf, math.inf)}) == 6


def test_falls_excluded_or_only():
    assert count("vanilla", falls="exclude") == 15
    assert rows("vanilla", falls="only") == [("a", 4), ("a", 12)]
    assert count("rg", falls="exclude") == 13
    assert rows("rg", falls="only") == [("a", 4)]


def test_context_columns_stay_inside_a_track():
    ctx = with_context(INDEX).filter(pl.col("file_sha256") == "a" * 8)
    since = dict(zip(ctx["step"], ctx[SINCE_TAKEOVER], strict=True))
    to = dict(zip(ctx["step"], ctx[TO_TAKEOVER], strict=True))
    assert [since[s] for s in (2, 3, 4, 8, 9)] == [None, 0, 1, 5, 0]
    assert since[10] is None and since[15] == 0 and since[17] == 2  # a1 starts afresh
    assert to[9] == 0 and to[10] == 5 and to[2] == 1 and to[0] == 3
    assert ctx.filter(pl.col("track_index") == 0)[TO_TAKEOVER].to_list()[-1] == 0


def test_drop_after_takeover_edges():
    assert count(drop_after_takeover=0) == 14
    assert count(drop_after_takeover=1) == 10  # the takeover steps a 3, 9, 15, c 3
    assert count(drop_after_takeover=2) == 7  # and a 4, 16, c 4
    # a track that starts under the expert has no takeover: a 10, 11 and b survive any k
    assert rows(drop_after_takeover=100) == [("a", 10), ("a", 11)] + [("b", s) for s in range(4)]


def test_add_before_takeover_needs_expert_labels():
    assert count(add_before_takeover=1) == 16  # a 2 and a 8 (queried); a 14 and c 2 not
    assert count(add_before_takeover=2) == 16
    assert count(add_before_takeover=3) == 17  # + a 12
    assert ("a", 12) in rows(add_before_takeover=3)
    # user filters apply after the addition
    assert count(add_before_takeover=3, controller="expert") == 14
    # added rows respect the source stages (iterations up to N)
    assert count(add_before_takeover=3, upto=0) == 4


def test_add_and_drop_compose():
    # +a2, a8, a12 then drop the takeover steps a3, a9, a15, c3
    assert count(add_before_takeover=3, drop_after_takeover=1) == 13


def test_dedup_drops_rows_in_the_same_pose_and_label_cells():
    still = log_frame("s", 1, ["EEEEE"])
    for r in still[1:4]:  # steps 1-3: the car stopped where it was at step 1, same label
        r.update(x=1.0, y=0.0, yaw=0.0, expert_steer=still[1]["expert_steer"])

    def steps_of_s(extra, **kw):
        out = select(make_index(extra), "rg", SelectConfig(**kw)).frame
        return out.filter(pl.col("file_sha256") == "s" * 8)["step"].to_list()

    assert steps_of_s(still) == [0, 1, 2, 3, 4]
    assert steps_of_s(still, dedup=True) == [0, 1, 4]
    assert count(dedup=True) == 14  # a moving car is never deduplicated
    # compared with the previous *selected* row: with step 1 filtered out, 2 and 3 are one run
    assert steps_of_s(still, dedup=True, where="NOT (file_sha256 = 'ssssssss' AND step = 1)") == [
        0,
        2,
        4,
    ]
    # a label change breaks the run
    still[2]["expert_steer"] = 0.9
    assert steps_of_s(still, dedup=True) == [0, 1, 2, 3, 4]


def test_where_is_polars_sql():
    assert rows(where="signal_lane >= 0.5") == rows(ranges={"signal_lane": (0.5, math.inf)})
    assert count("vanilla", where="NOT fall AND controller = 'novice'") == 2


@pytest.mark.parametrize(
    "where, message",
    [
        ("nope > 1", "'nope', not a column"),
        ("signal_lane >>> 1", "not a valid SQL expression"),
        ("signal_lane + 1", "not true/false"),
    ],
)
def test_where_errors(where, message):
    with pytest.raises(DataError, match=message):
        select(INDEX, "rg", SelectConfig(where=where))


def test_extra_expressions_from_python():
    out = select(INDEX, "rg", extra=[("lane high", pl.col("signal_lane") > 0.45)]).frame
    assert out.height == 4


# --- counts and errors -----------------------------------------------------------------------
def test_every_stage_reports_what_it_removed():
    result = select(INDEX, "rg", SelectConfig(add_before_takeover=3, falls="exclude"))
    got = [(c.name, c.before, c.after, c.removed) for c in result.counts]
    assert got == [
        ("train drives", 30, 27, 3),
        ("iterations 0..2", 27, 27, 0),
        ("has camera frame", 27, 27, 0),
        ("labels of rg (expert_controlled)", 27, 14, 13),
        ("add 3 queried steps before takeover", 14, 17, -3),
        ("falls excluded", 17, 15, 2),
    ]
    assert "+3" in result.report() and result.total == 30


def test_empty_selection_names_the_filter_that_removed_everything():
    with pytest.raises(DataError, match=r"filter 'controller=novice' removed the last 14 of 30"):
        select(INDEX, "rg", SelectConfig(controller="novice"))
    with pytest.raises(DataError, match=r"filter 'tracks nowhere' removed the last 14"):
        select(INDEX, "rg", SelectConfig(tracks=("nowhere",)))
    with pytest.raises(DataError, match="the logs hold no steps"):
        select(INDEX.clear(), "rg")


def test_unknown_selection():
    with pytest.raises(DataError, match=r"unknown selection 'dagger'.*rg"):
        select(INDEX, "dagger")


def test_resolved_selection_is_text_and_lists_columns_used():
    sel = plan_selection(
        "rg", SelectConfig(ranges={"signal_lane": (0.3, math.inf)}, drop_after_takeover=2),
        newest_iteration=2,
    )  # fmt: skip
    desc = sel.describe()
    json.dumps(desc)
    assert desc["label_steps"] == "expert_controlled" and desc["upto"] == 2
    assert any('col("signal_lane")' in s["expr"] for s in desc["stages"])
    used = sel.columns_used()
    assert {"signal_lane", SINCE_TAKEOVER, "controller", "expert_steer", "iteration"} <= set(used)


# --- config and parsing ----------------------------------------------------------------------
def test_config_validation():
    with pytest.raises(ValueError, match=r"select\.drop_after_takeover"):
        SelectConfig(drop_after_takeover=-1)
    with pytest.raises(ValueError, match=r"select\.time"):
        SelectConfig(time=((5.0, 5.0),))
    with pytest.raises(ValueError, match=r"select\.ranges\.signal_lane"):
        SelectConfig(ranges={"signal_lane": (1.0, 0.0)})
    cfg = config_from_mapping({"falls": "exclude", "ranges": {"signal_lane": [0.3, 1]},
                               "time": [[0, 10]]})  # fmt: skip
    assert cfg.falls == "exclude" and cfg.ranges == {"signal_lane": (0.3, 1.0)}
    assert cfg.time == ((0.0, 10.0),)
    with pytest.raises(ConfigError, match="unknown key colour"):
        config_from_mapping({"colour": "red"})


def test_parsers():
    assert parse_int_list("0,2-4, 7") == (0, 2, 3, 4, 7)
    assert parse_window("10:60") == (10.0, 60.0)
    assert parse_window(":5") == (0.0, 5.0) and parse_window("5:") == (5.0, math.inf)
    assert parse_range("signal_lane=0.3:") == ("signal_lane", (0.3, math.inf))
    assert parse_range("x=:-1.5") == ("x", (-math.inf, -1.5))
    for bad, fn in (("4-2", parse_int_list), ("a", parse_int_list), ("5", parse_window),
                    ("x=a:b", parse_range), ("signal_lane", parse_range)):  # fmt: skip
        with pytest.raises(DataError):
            fn(bad)
