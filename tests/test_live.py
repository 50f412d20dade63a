"""The live Rerun view of a drive (``--rerun``): the same entities as the replay of its log, a
log byte-identical to a drive without it, and a viewer that goes away mid-drive."""

from __future__ import annotations

import os

os.environ.setdefault("RERUN_ANALYTICS", "off")

import itertools
import logging
import shutil
import socket
from pathlib import Path

import pytest
import rerun as rr
from rerun.chunk import RrdReader

from rgdagger.collect.__main__ import main as collect_cli
from rgdagger.collect.session import DriveJob, run_drive
from rgdagger.config import load_config
from rgdagger.datasets.log import LogReader
from rgdagger.errors import ConfigError
from rgdagger.evaluate import __main__ as evaluate_cli
from rgdagger.evaluate.replay import Sinks, replay_logs
from rgdagger.view import viewer
from rgdagger.view.live import ALERT_TEXT, LiveView, grpc_url

TINY = ["tracks.train_tracks=2", "tracks.train_seconds=6", "tracks.base_seconds=8",
        "tracks.test_seconds=6"]  # fmt: skip
RERUN = viewer.rerun_cli()


@pytest.fixture(scope="module")
def tiny_cfg():
    return load_config(overrides=TINY)


@pytest.fixture(scope="module")
def single_ckpt(tmp_path_factory):
    from rgdagger.train.novice import init_novice

    return init_novice(members=1, seed=2, out=tmp_path_factory.mktemp("ckpt") / "one.safetensors")


def _clock():
    """A wall clock that ticks 0.01 s per reading (the same readings give the same bytes)."""
    ticks = itertools.count()
    return lambda: 1.8e9 + 0.01 * next(ticks)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def view_rows(rrd: Path) -> dict[tuple[str, str], dict]:
    """What a viewer shows of a recording: (entity, component) -> {time point: value}, the
    time point being (step, sim_time, wall_time) where logged (None for static data), and
    the value the last one logged there (a later row at the same point replaces an earlier
    one, as in the viewer). Recording properties that name the moment or file are left out."""
    rows: list[tuple[bytes, str, str, tuple, object]] = []
    for chunk in RrdReader(rrd).stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        times = [t for t in ("step", "sim_time", "wall_time") if t in names]
        row_ids = batch.column(names[0]).to_pylist()  # the RowId column comes first
        for c in (n for n in names if ":" in n):
            values = batch.column(c).to_pylist()
            stamps = [batch.column(t).to_pylist() for t in times]
            for i, v in enumerate(values):
                if v is not None:
                    point = tuple(s[i] for s in stamps) if times else None
                    rows.append((row_ids[i], chunk.entity_path, c, point, v))
    out: dict[tuple[str, str], dict] = {}
    for _, entity, component, point, value in sorted(rows, key=lambda r: r[0]):
        if component == "RecordingInfo:start_time":
            continue
        out.setdefault((entity, component), {})[point] = value
    return out


def _live_drive(cfg, job, out: Path, rrd: Path, clock=None, **kw):
    """A drive streamed live to an .rrd file (the in-file sink stands in for a viewer)."""
    with LiveView(lambda: [rr.FileSink(rrd)], **kw) as live:
        summary = run_drive(cfg, job, out, progress=False, live=live, clock=clock or _clock())
    return summary, live


def test_live_stream_shows_what_the_replay_of_its_log_shows(tmp_path, tiny_cfg, single_ckpt):
    job = DriveJob("rg", 1, "train", single_ckpt)
    log, live_rrd, replay_rrd = tmp_path / "drive.mcap", tmp_path / "live.rrd", tmp_path / "r.rrd"
    # tiny batches and path updates: many sends must add up to the replay's one
    summary, live = _live_drive(tiny_cfg, job, log, live_rrd, flush_s=0.0, max_batch=7,
                                path_every=5)  # fmt: skip
    assert live.failed is None and live.steps_sent == summary.steps == 60
    assert live.batches >= 60 // 7
    replay_logs([log], Sinks(rrd=replay_rrd), batch_steps=512)
    got, want = view_rows(live_rrd), view_rows(replay_rrd)
    assert set(got) == set(want)
    for key in want:
        assert got[key] == want[key], key
    # the comparison is not empty: every step's frame, series and car are there
    assert len(want[("/camera", "EncodedImage:blob")]) == 60
    assert len(want[("/map/car", "Arrows2D:origins")]) == 60
    assert len(want[("/map/road", "LineStrips2D:strips")]) == 2
    with LogReader(log) as reader:
        assert len(want[("/events", "TextLog:text")]) == len(reader.events())
