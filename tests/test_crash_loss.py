"""Crash loss is bounded by construction: after every step, what is on disk (what a SIGKILL
leaves) lacks at most the steps whose driving, with the step in flight, fits in
``log.chunk_seconds``. The subprocess SIGKILL test is in test_log_damage; this one checks
every step of drives at several control periods."""

from __future__ import annotations

import math
import warnings

import pytest

from rgdagger.config.datasets import LogConfig
from rgdagger.datasets.log import LogReader, LogWarning, LogWriter
from rgdagger.datasets.records import DriveEvent, RunMetadata, TrackInfo
from rgdagger.datasets.synthetic import arc_track, synthetic_frame, synthetic_steps


def _on_disk(partial) -> int:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        with LogReader(partial, allow_damaged=True) as r:
            return len(r)


@pytest.mark.parametrize(("dt", "chunk_s"), [(0.2, 1.0), (0.1, 1.0), (0.3, 1.0), (0.2, 0.5)])
def test_a_kill_after_any_step_loses_at_most_chunk_seconds(tmp_path, dt, chunk_s):
    tracks = [arc_track(0, 1), arc_track(1, 1)]
    meta = RunMetadata(algorithm="rg", iteration=0, seed=1, dt=dt,
                       tracks=tuple(TrackInfo.of(t) for t in tracks))  # fmt: skip
    per_track = 17
    records = synthetic_steps(tracks, per_track, dt, seed=1, iteration=0)
    path = tmp_path / "d.mcap"
    worst = 0.0
    with LogWriter(path, meta, LogConfig(chunk_seconds=chunk_s), clock=lambda: 1.0) as w:
        written = 0
        for ti, track in enumerate(tracks):
            w.begin_track(track, ti, round(ti * per_track * dt, 9))
            for _ in range(per_track):
                rec = next(records)
                w.write_step(rec, synthetic_frame(rec.step, (24, 32)))
                written += 1
                if rec.fall:
                    w.write_event(DriveEvent("reset", rec.sim_time, ti, rec.step, ""))
                # killed now, while the next step is in flight: that one is lost too
                lost_s = (written - _on_disk(w.partial_path) + 1) * dt
                worst = max(worst, lost_s)
                assert lost_s <= chunk_s + 1e-9, (written, lost_s)
    assert worst >= chunk_s - dt - 1e-9  # the bound is met, not undercut by tiny chunks
    assert math.isclose(worst, dt * math.floor(chunk_s / dt + 1e-9))
