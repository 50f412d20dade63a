"""The live Rerun view of a drive (``--rerun``): the same entities as the replay of its log, a
log byte-identical to a drive without it, and a viewer that goes away mid-drive."""

from __future__ import annotations

import os

os.environ.setdefault("RERUN_ANALYTICS", "off")
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")  # the live human session, headless
os.environ.setdefault("SDL_AUDIODRIVER", "dummy")

import itertools
import logging
import shutil
import socket
from pathlib import Path

import pyarrow as pa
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
    one, as in the viewer), except for text logs, which show every line: there the value is
    the sorted list of lines at that point. The recording's start time is left out."""
    rows: list[tuple[bytes, str, str, tuple, object]] = []
    for chunk in RrdReader(rrd).stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        times = [t for t in ("step", "sim_time", "wall_time") if t in names]
        row_ids = batch.column(names[0]).to_pylist()  # the RowId column comes first
        for c in (n for n in names if ":" in n):
            values = batch.column(c).to_pylist()
            stamps = [batch.column(t).cast(pa.int64()).to_pylist() for t in times]
            for i, v in enumerate(values):
                if v is not None:
                    point = tuple(s[i] for s in stamps) if times else None
                    rows.append((row_ids[i], chunk.entity_path, c, point, v))
    out: dict[tuple[str, str], dict] = {}
    for _, entity, component, point, value in sorted(rows, key=lambda r: r[0]):
        if component == "RecordingInfo:start_time":
            continue
        points = out.setdefault((entity, component), {})
        if component.startswith("TextLog:"):
            points[point] = sorted([*points.get(point, []), value], key=repr)
        else:
            points[point] = value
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
                                max_share=1.0, path_every=5)  # fmt: skip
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
        events = reader.events()
    assert sum(map(len, want[("/events", "TextLog:text")].values())) == len(events)


def test_the_log_is_byte_identical_to_a_drive_without_the_live_view(tmp_path, tiny_cfg,
                                                                     single_ckpt):  # fmt: skip
    job = DriveJob("vanilla", 1, "train", single_ckpt)
    plain, watched = tmp_path / "plain.mcap", tmp_path / "watched.mcap"
    run_drive(tiny_cfg, job, plain, progress=False, clock=_clock())
    _, live = _live_drive(tiny_cfg, job, watched, tmp_path / "live.rrd", flush_s=0.0)
    assert live.failed is None and live.steps_sent == 60
    assert plain.read_bytes() == watched.read_bytes()


def _slow(seconds: float):
    """A pace hook: each step takes ``seconds`` of wall time (a real-time drive, shortened)."""
    import time

    return lambda sim_time: time.sleep(seconds)


@pytest.mark.skipif(shutil.which(RERUN) is None, reason="no rerun executable")
def test_a_viewer_that_goes_away_mid_drive_is_a_warning(tmp_path, tiny_cfg, single_ckpt,
                                                          caplog):  # fmt: skip
    job = DriveJob("rg", 1, "train", single_ckpt)
    plain, watched = tmp_path / "plain.mcap", tmp_path / "watched.mcap"
    run_drive(tiny_cfg, job, plain, progress=False, clock=_clock())
    lines: list[str] = []
    live = LiveView.open("serve", f"127.0.0.1:{_free_port()}", web_port=_free_port(),
                         announce=lines.append, watch_s=0.05, flush_s=0.0,
                         max_share=1.0)  # fmt: skip
    assert "127.0.0.1" in lines[0] and "http://127.0.0.1:" in lines[0]
    server = live.server
    assert server is not None and server.bind == "127.0.0.1"
    step = live.step

    def step_then_kill(record, frame):  # the viewer side dies after step 20
        step(record, frame)
        if record.step == 20:
            server.stop()

    live.step = step_then_kill  # type: ignore[method-assign]
    caplog.set_level(logging.WARNING, logger="rgdagger.view")
    try:
        summary = run_drive(tiny_cfg, job, watched, progress=False, live=live, clock=_clock(),
                            pace=_slow(0.01))  # fmt: skip
    finally:
        live.close()
    assert summary.steps == 60
    assert plain.read_bytes() == watched.read_bytes()  # the drive and its log are complete
    assert live.failed is not None and "went away" in live.failed
    assert 20 <= live.steps_sent < 60
    assert [r.message for r in caplog.records if "went away" in r.message] != []
    assert all(r.levelno == logging.WARNING for r in caplog.records if r.name == "rgdagger.view")


@pytest.mark.skipif(shutil.which(RERUN) is None, reason="no rerun executable")
def test_cli_serve_streams_a_collection_and_prints_the_web_viewer(tmp_path, capsys,
                                                                    single_ckpt):  # fmt: skip
    grpc, web = _free_port(), _free_port()
    out = tmp_path / "drive.mcap"
    args = ["--set", "tracks.train_tracks=1", "--set", "tracks.train_seconds=4", "--algo", "rg",
            "--iteration", "1", "--novice", str(single_ckpt), "--out", str(out),
            "--rerun", f"serve=:{grpc}", "--rerun-web-port", str(web)]  # fmt: skip
    assert collect_cli(args) == 0
    err = capsys.readouterr().err
    assert f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy" in err
    assert "live view:" in err and "warning" not in err.lower()
    with LogReader(out) as reader:
        assert len(reader) == 20 and reader.report.complete
    with socket.socket() as probe:  # the server stopped with the drive
        assert probe.connect_ex(("127.0.0.1", grpc)) != 0


def test_cli_spawn_without_a_display_says_so_and_suggests_serve(tmp_path, capsys, monkeypatch,
                                                                single_ckpt):  # fmt: skip
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(viewer.sys, "platform", "linux")
    out = tmp_path / "t.mcap"
    args = ["drive", "--algo", "rg", "--iteration", "1", "--novice", str(single_ckpt),
            "--out", str(out), "--rerun", "spawn"]  # fmt: skip
    assert evaluate_cli.main(args) == 2
    err = capsys.readouterr().err
    assert "no display" in err and "--rerun serve" in err and "Traceback" not in err
    assert not out.exists() and not out.with_name("t.mcap.partial").exists()


def test_cli_connect_to_nothing_and_bad_options_fail_before_driving(tmp_path, capsys):
    out = tmp_path / "d.mcap"
    base = ["--iteration", "0", "--set", "tracks.base_seconds=2", "--out", str(out)]
    assert collect_cli([*base, "--rerun", f"connect=127.0.0.1:{_free_port()}"]) == 2
    err = capsys.readouterr().err
    assert "error: --rerun connect: nothing listens at 127.0.0.1" in err
    assert not out.exists() and not out.with_name("d.mcap.partial").exists()
    for bad, says in [("watch", "give serve, spawn or connect"), ("serve=", "empty address")]:
        with pytest.raises(SystemExit) as exit_:  # argparse: usage and the reason
            collect_cli([*base, "--rerun", bad])
        assert exit_.value.code == 2 and says in capsys.readouterr().err
    for bad, says in [("serve=:99999", "port 99999 is not in 1..65535"),
                      ("connect=ftp://x", "not a Rerun gRPC URL")]:  # fmt: skip
        assert collect_cli([*base, "--rerun", bad]) == 2
        assert says in capsys.readouterr().err
    assert not out.exists() and not out.with_name("d.mcap.partial").exists()


def test_grpc_urls():
    assert grpc_url(None) == ("rerun+http://127.0.0.1:9876/proxy", "127.0.0.1", 9876)
    assert grpc_url("10.0.0.2") == ("rerun+http://10.0.0.2:9876/proxy", "10.0.0.2", 9876)
    assert grpc_url("host:1234")[1:] == ("host", 1234)
    assert grpc_url("[::1]:1234") == ("rerun+http://[::1]:1234/proxy", "::1", 1234)
    url = "rerun+http://example.org:9877/proxy"
    assert grpc_url(url) == (url, "example.org", 9877)
    with pytest.raises(ConfigError, match="not a Rerun"):
        grpc_url("ftp://example.org")
    with pytest.raises(ConfigError, match="bad port"):
        grpc_url("host:http")


def test_take_over_alerts_of_a_live_human_session_are_events(tmp_path, single_ckpt):
    import pygame

    from rgdagger.collect.human import LiveSession
    from rgdagger.collect.rule_types import NO_INPUTS, Decision, Rule

    class HandOver(Rule):  # the expert (the human) drives steps 4-6 and 9
        name = "handover"

        def __init__(self) -> None:
            self.calls = 0

        def decide(self, ctx, query_expert, rng):
            step, self.calls = self.calls, self.calls + 1
            if step in (4, 5, 6, 9):
                return Decision(True, True, float(query_expert()), NO_INPUTS)
            return Decision(False, False, None, NO_INPUTS)

        def decide_arrays(self, steps, expert, z, starts):
            raise NotImplementedError

    class Clock:
        t = 0.0

        def time(self):
            return self.t

        def sleep(self, s):
            self.t += max(0.0, s)

    cfg = load_config(overrides=["tracks.train_tracks=1", "tracks.train_seconds=3"])
    session = LiveSession(cfg, clock=Clock(), event_source=lambda: [], wait_for_start=False)
    rrd, out = tmp_path / "human.rrd", tmp_path / "human.mcap"
    try:
        with LiveView(lambda: [rr.FileSink(rrd)], flush_s=0.0) as live:
            session.on_alert = live.alert
            run_drive(cfg, DriveJob("rg", 1, "train", single_ckpt), out, progress=False,
                      expert=session.expert, pace=session.pace, live=live,
                      rule_wrapper=lambda _: session.wrap_rule(HandOver()))  # fmt: skip
    finally:
        session.close()
        pygame.quit()
    assert session.alerts == [4, 9]
    texts = view_rows(rrd)[("/events", "TextLog:text")]
    lines = [(point[0], line[0]) for point, at in texts.items() for line in at]
    assert sorted(s for s, line in lines if line == ALERT_TEXT) == [4, 9]
    # the log's own takeover events are there as in the replay, beside the alerts
    assert sorted(s for s, line in lines if line.startswith("takeover")) == [4, 9]


def test_a_bridge_drive_is_watched_live_like_its_replay(tmp_path, tiny_cfg, single_ckpt):
    import threading

    from rgdagger.collect.bridge.client import ReferenceSimulator
    from rgdagger.collect.bridge.server import BridgeServer

    job = DriveJob("rg", 1, "train", single_ckpt)
    log, live_rrd, replay_rrd = tmp_path / "b.mcap", tmp_path / "live.rrd", tmp_path / "r.rrd"
    box: dict = {}
    with LiveView(lambda: [rr.FileSink(live_rrd)]) as live, BridgeServer(timeout_s=10) as server:

        def run() -> None:
            try:
                box["summary"] = server.drive(tiny_cfg, job, log, accept_timeout_s=30, live=live)
            except BaseException as exc:  # surfaced below
                box["error"] = exc

        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        ReferenceSimulator(tiny_cfg).run(*server.address, timeout_s=30)
        thread.join(30)
    assert "error" not in box, box.get("error")
    assert live.failed is None and live.steps_sent == box["summary"].steps == 60
    replay_logs([log], Sinks(rrd=replay_rrd))
    assert view_rows(live_rrd) == view_rows(replay_rrd)
