"""The one definition of control switches and expert time (rgdagger.datasets.control), and
every counter of them agreeing on a real log: the writer's events, the reader's flags, the
metrics, the re-scoring and the collection summary."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from rgdagger.collect.rollout import DriveSummary
from rgdagger.collect.rule_types import RuleContext
from rgdagger.collect.rules import HGDAgger
from rgdagger.collect.signals import Signals
from rgdagger.datasets.control import (
    control_switches,
    expert_time,
    switch_between,
    track_starts,
)
from rgdagger.datasets.log import LogReader, LogWriter
from rgdagger.datasets.records import RunMetadata, StepRecord, TrackInfo
from rgdagger.datasets.synthetic import arc_track, synthetic_frame
from rgdagger.evaluate.metrics import train_metrics
from rgdagger.evaluate.rescore import logged_control, rescore_rule

DT = 0.2


def test_switches_by_hand():
    controls = np.array([0, 1, 1, 0, 0, 1, 1, 0], dtype=bool)
    track = [0, 0, 0, 0, 1, 1, 1, 1]
    # changes at 1, 3 (track 0) and 5, 7 (track 1); the change into step 4 is a track start
    sw = control_switches(controls, track, range(8))
    assert sw.total == 4 and (sw.takeovers, sw.handbacks) == (2, 2)
    assert sw.takeover.tolist() == [0, 1, 0, 0, 0, 1, 0, 0]
    assert sw.handback.tolist() == [0, 0, 0, 1, 0, 0, 0, 1]
    assert sw.starts.tolist() == [1, 0, 0, 0, 1, 0, 0, 0]
    assert control_switches(controls[:1], track[:1], [0]).total == 0
    assert control_switches([], [], []).total == 0


def test_a_step_gap_starts_a_new_track():
    # one track, steps 3 and 4 lost: the expert at step 5 is no takeover
    sw = control_switches([0, 0, 0, 1, 1, 0], [0] * 6, [0, 1, 2, 5, 6, 7])
    assert sw.starts.tolist() == [1, 0, 0, 1, 0, 0]
    assert (sw.takeovers, sw.handbacks) == (0, 1)
    assert track_starts(["a", "a", "b", "b"], [0, 1, 2, 3]).tolist() == [1, 0, 1, 0]
    # an expert-driven track start is never a takeover (Behavior Cloning has none)
    assert control_switches([1, 1, 1, 1], [0, 0, 1, 1], range(4)).total == 0


@pytest.mark.parametrize("expert_before", [False, True])
@pytest.mark.parametrize("expert", [False, True])
@pytest.mark.parametrize("track_before", [0, 1])
@pytest.mark.parametrize("step_gap", [1, 2, 0, -1])
def test_one_pair_of_steps_switches_as_the_columns_say(expert_before, expert, track_before,
                                                       step_gap):  # fmt: skip
    before, after = (expert_before, track_before, 10), (expert, 0, 10 + step_gap)
    columns = control_switches([expert_before, expert], [track_before, 0], [10, 10 + step_gap])
    want = "takeover" if columns.takeovers else "handback" if columns.handbacks else None
    assert switch_between(before, after) == want
    # by hand: a change of controller between consecutive steps of one track, nothing else
    switch = expert != expert_before and track_before == 0 and step_gap == 1
    assert (want is not None) == switch


def test_expert_time_counts_control_as_a_query():
    t = expert_time([1, 0, 1, 0, 0], [0, 1, 1, 0, 0], DT)
    assert (t.steps, t.expert_steps, t.queried_steps) == (5, 2, 3)
    assert t.t_full == pytest.approx(0.4) and t.t_limited == pytest.approx(0.6)
    assert expert_time([1, 1], [True, None], 1.0).t_limited == 2.0
    assert expert_time([], [], DT).t_full == 0.0


def test_mismatched_columns_are_refused():
    with pytest.raises(ValueError, match="2 values for 3 steps"):
        control_switches([0, 1, 1], [0, 0], [0, 1, 2])
    with pytest.raises(ValueError, match="1-D"):
        expert_time([[1, 0]], [[1, 0]], DT)
    with pytest.raises(ValueError, match="queried has 1 values for 2 steps"):
        expert_time([1, 0], [1], DT)


# Lateral offsets per track, chosen so that HG-DAgger (takes over above 0.9 m, hands back
# below 0.45 m) ends track 0 in expert control and starts track 1 with the novice (a change
# across the boundary, no switch), and starts track 2 in expert control (no takeover).
OFFSETS = (
    [0.0, 0.0, 1.2, 1.0, 0.3, 0.0, 0.0, 1.2, 1.0, 1.0],
    [0.0, 0.0, 1.2, 0.2, 0.0, 1.0],
    [1.2, 1.0, 0.1, 0.0, 1.3, 0.0],
)
EXPECTED = (5, 4)  # takeovers: 2 + 2 + 1; handbacks: 1 + 1 + 2


def _write_hg_log(path):
    """A three-track drive whose controller is HG-DAgger's, written by the real LogWriter;
    returns the DriveSummary the collection loop would have counted."""
    tracks = [arc_track(i, 4) for i in range(len(OFFSETS))]
    meta = RunMetadata(
        algorithm="hg", iteration=1, seed=4, dt=DT, config={"seed": 4},
        tracks=tuple(TrackInfo.of(t) for t in tracks),
    )  # fmt: skip
    rule, summary, step = HGDAgger(), DriveSummary(dt=DT), 0
    with LogWriter(path, meta, clock=lambda: 1.7e9) as log:
        for ti, (track, offsets) in enumerate(zip(tracks, OFFSETS, strict=True)):
            log.begin_track(track, ti, step * DT)
            in_control = False
            for k, offset in enumerate(offsets):
                signals = Signals(
                    boundary_distance=track.width / 2 - offset, lateral_offset=offset,
                    heading_error=0.0, signal_lane=0.0, signal_orient=0.0,
                )  # fmt: skip
                ctx = RuleContext(1, signals, novice_mean=0.05, expert_in_control=in_control)
                decision = rule.decide(ctx, lambda: -0.3, None)
                applied = decision.expert_steer if decision.expert_controls else 0.05
                x, y = track.points[k]
                rec = StepRecord(
                    track_index=ti, track_id=track.track_id, step=step, track_step=k,
                    sim_time=round(step * DT, 9), controller=decision.controller,
                    expert_queried=decision.expert_queried, expert_steer=decision.expert_steer,
                    novice_mean=0.05, novice_var=None, novice_p_unsafe=None,
                    applied_steer=applied, boundary_distance=signals.boundary_distance,
                    lateral_offset=offset, heading_error=0.0, signal_lane=0.0,
                    signal_orient=0.0, **decision.inputs.as_record(), x=float(x), y=float(y),
                    yaw=float(track.heading[k]), speed=20 / 3.6, fall=False,
                    wall_time=1.7e9 + step * DT,
                )  # fmt: skip
                log.write_step(rec, synthetic_frame(step))
                summary.add_step(ti, decision, False)
                in_control = decision.expert_controls
                step += 1
            log.end_track()
    return summary


def test_writer_events_metrics_rescore_and_summary_agree_on_several_tracks(tmp_path):
    path = tmp_path / "hg.mcap"
    summary = _write_hg_log(path)
    with LogReader(path) as reader:
        steps, events, meta = reader.steps_frame(), reader.events(), reader.metadata
    ends = steps.group_by("track_index", maintain_order=True).agg(
        pl.col("controller").first().alias("first"), pl.col("controller").last().alias("last")
    )
    assert ends["first"].to_list() == ["novice", "novice", "expert"]
    assert ends["last"].to_list() == ["expert", "expert", "novice"]
    kinds = [e.kind for e in events]
    written = (kinds.count("takeover"), kinds.count("handback"))
    assert written == EXPECTED
    # no event at a track's first step, whoever drives it
    firsts = set(steps.filter(pl.col("track_step") == 0)["step"].to_list())
    assert not {e.step for e in events if e.kind in ("takeover", "handback")} & firsts
    # the reader's per-step flags
    assert (int(steps["takeover"].sum()), int(steps["handback"].sum())) == EXPECTED
    # the metrics over the step index
    index = steps.with_columns(
        file=pl.lit(str(path)), algorithm=pl.lit(meta.algorithm), seed=pl.lit(meta.seed),
        iteration=pl.lit(meta.iteration), kind=pl.lit("train"),
    )  # fmt: skip
    row = train_metrics(index).row(0, named=True)
    assert (row["takeovers"], row["handbacks"]) == EXPECTED
    assert row["switches"] == sum(EXPECTED)
    # re-scoring HG on its own log reproduces it, switches included
    res = rescore_rule(steps, HGDAgger(), meta.iteration, None, meta.dt)
    assert res.agreement == 1.0 and res.switches == sum(EXPECTED)
    time, switches = logged_control(steps, meta.dt)
    assert (switches.takeovers, switches.handbacks) == EXPECTED
    # the collection loop's summary of the same decisions
    assert summary.switches == sum(EXPECTED)
    # and the same expert time everywhere
    assert summary.t_full == time.t_full == res.t_full == pytest.approx(row["t_full"])
    assert summary.t_limited == time.t_limited == res.t_limited == pytest.approx(row["t_limited"])
    assert time.expert_steps == (steps["controller"] == "expert").sum() > 0


def test_a_gap_left_by_lost_steps_is_no_switch_for_metrics_or_rescore(tmp_path):
    """Steps lost from a damaged log (a gap in the step numbers) end a track for every
    counter: a controller change across the gap is no takeover for the metrics, the
    re-scoring's logged counts and the one definition alike."""
    path = tmp_path / "hg.mcap"
    _write_hg_log(path)
    with LogReader(path) as reader:
        steps, meta = reader.steps_frame(), reader.metadata
    expert = (steps["controller"] == "expert").to_numpy()
    # the first takeover inside a track, and lose the novice steps just before it
    takeover = next(
        i for i in range(1, len(expert))
        if expert[i] and not expert[i - 1] and steps["track_step"][i] >= 3
    )  # fmt: skip
    damaged = pl.concat([steps[: takeover - 2], steps[takeover:]])
    assert damaged["step"][takeover - 2] - damaged["step"][takeover - 3] == 3  # the gap
    want = control_switches(
        damaged["controller"] == "expert", damaged["track_index"], damaged["step"]
    )
    assert (want.takeovers, want.handbacks) == (EXPECTED[0] - 1, EXPECTED[1])
    index = damaged.with_columns(
        file=pl.lit(str(path)), algorithm=pl.lit(meta.algorithm), seed=pl.lit(meta.seed),
        iteration=pl.lit(meta.iteration), kind=pl.lit("train"),
    )  # fmt: skip
    row = train_metrics(index).row(0, named=True)
    assert (row["takeovers"], row["handbacks"]) == (want.takeovers, want.handbacks)
    _, logged = logged_control(damaged, meta.dt)
    assert (logged.takeovers, logged.handbacks) == (want.takeovers, want.handbacks)
    res = rescore_rule(damaged, HGDAgger(), meta.iteration, None, meta.dt)
    assert res.steps == damaged.height
