"""Replay of session logs into Rerun: pure helpers, the .rrd written, the CLI and bad input."""

from __future__ import annotations

import os

os.environ.setdefault("RERUN_ANALYTICS", "off")

import shutil
import socket
import subprocess
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from rgdagger.config.datasets import LogConfig
from rgdagger.datasets.index import find_logs
from rgdagger.datasets.log import LogReader
from rgdagger.datasets.synthetic import write_synthetic_log
from rgdagger.errors import LogError
from rgdagger.evaluate import __main__ as cli
from rgdagger.evaluate import replay
from rgdagger.evaluate.replay import Sinks, replay_logs
from rgdagger.view import viewer
from rgdagger.view.entities import (
    SERIES,
    change_rows,
    controller_runs,
    drive_series,
    gap_rows,
    log_stem,
    media_type,
    session_root,
)

RERUN = str(Path(viewer.rerun_cli()))
ENV = {**os.environ, "RERUN_ANALYTICS": "off"}


@pytest.fixture(autouse=True)
def _strict_rerun():
    """Make Rerun raise on bad input instead of logging a warning."""
    previous = rr.strict_mode()
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(previous)


def _log(tmp_path: Path, name: str = "drive.mcap", **kw) -> Path:
    kw.setdefault("n_tracks", 2)
    kw.setdefault("steps_per_track", 15)
    return write_synthetic_log(tmp_path / name, **kw)


def _chunks(rrd: Path) -> dict[str, list]:
    """entity path -> chunks of the file's (first) recording."""
    out: dict[str, list] = {}
    for chunk in RrdReader(rrd).stream():
        out.setdefault(chunk.entity_path, []).append(chunk)
    return out


def _rows(chunks: dict[str, list], entity: str, component: str) -> int:
    """Rows of ``entity`` whose chunk carries ``component`` (e.g. 'Scalars:scalars')."""
    n = 0
    for chunk in chunks.get(entity, []):
        if component in chunk.to_record_batch().schema.names:
            n += chunk.num_rows
    return n


def _column(chunks: dict[str, list], entity: str, component: str) -> list:
    values = []
    for chunk in chunks.get(entity, []):
        batch = chunk.to_record_batch()
        if component in batch.schema.names:
            values += batch.column(component).to_pylist()
    return values


def _views(rrd: Path) -> set[tuple[str, str, str]]:
    """(kind, name, origin) of every view in the file's blueprint(s)."""
    rd = RrdReader(rrd)
    rows: dict[str, dict[str, str]] = {}
    for bp in rd.blueprints():
        for chunk in rd.stream(store=bp):
            batch = chunk.to_record_batch()
            for key in ("class_identifier", "display_name", "space_origin"):
                name = f"ViewBlueprint:{key}"
                if name in batch.schema.names:
                    rows.setdefault(chunk.entity_path, {})[key] = batch.column(name)[0][0].as_py()
    return {(r["class_identifier"], r["display_name"], r["space_origin"]) for r in rows.values()}


def _verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [RERUN, "rrd", "verify", str(path)], capture_output=True, text=True, env=ENV, timeout=60
    )


# --- pure helpers ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("valid", "carry", "rows", "clears", "carry_out"),
    [
        ([1, 1, 0, 0, 1, 0], False, [0, 1, 4], [2, 5], False),
        ([0, 1], True, [1], [0], True),  # the batch before ended with a value
        ([0, 0, 0], False, [], [], False),  # never a value: nothing to end
        ([0, 0], True, [], [0], False),
        ([1, 1], False, [0, 1], [], True),
        ([], True, [], [], True),
    ],
)
def test_gap_rows(valid, carry, rows, clears, carry_out) -> None:
    got_rows, got_clears, got_carry = gap_rows(np.array(valid, dtype=bool), carry)
    assert got_rows.tolist() == rows
    assert got_clears.tolist() == clears
    assert got_carry is carry_out


def test_gap_rows_batches_equal_one_pass() -> None:
    rng = np.random.default_rng(3)
    valid = rng.random(101) < 0.6
    rows, clears, _ = gap_rows(valid)
    carry, got_rows, got_clears = False, [], []
    for start in range(0, 101, 7):
        r, c, carry = gap_rows(valid[start : start + 7], carry)
        got_rows += (r + start).tolist()
        got_clears += (c + start).tolist()
    assert got_rows == rows.tolist() and got_clears == clears.tolist()


def test_change_rows_and_runs() -> None:
    labels = np.array(["novice", "novice", "expert", "expert", "novice"])
    assert change_rows(labels).tolist() == [0, 2, 4]
    assert change_rows(labels, previous="novice").tolist() == [2, 4]
    assert change_rows(labels, previous="expert").tolist() == [0, 2, 4]
    assert change_rows(np.array([], dtype=str)).tolist() == []
    assert controller_runs(labels) == [(0, 2), (2, 4), (4, 5)]
    assert controller_runs(np.array(["expert"])) == [(0, 1)]
    assert controller_runs(np.array([], dtype=str)) == []


def test_media_type_and_stems() -> None:
    assert media_type("jpeg") == "image/jpeg"
    assert media_type("png") == "image/png"
    assert media_type("webp") is None
    assert log_stem(Path("a/drive.mcap")) == "drive"
    assert log_stem(Path("a/test.mcap.partial")) == "test"
    assert session_root(3, Path("x/drive.mcap")) == "iter_03/drive"
    assert session_root(3, Path("y/drive.mcap"), ["iter_03/drive"]) == "iter_03/drive_2"
    assert session_root(12, Path("test.mcap.partial"), ["iter_03/drive"]) == "iter_12/test"


def test_find_logs(tmp_path: Path) -> None:
    (tmp_path / "sub").mkdir()
    for name in ("a.mcap", "sub/b.mcap", "c.mcap.partial", "d.mcap", "d.mcap.partial", "x.txt"):
        (tmp_path / name).write_bytes(b"")
    got = find_logs([tmp_path])
    assert [p.relative_to(tmp_path).as_posix() for p in got] == [
        "a.mcap", "c.mcap.partial", "d.mcap", "sub/b.mcap",
    ]  # fmt: skip
    # a file named explicitly is taken as is (its kind is checked when read); no duplicates
    assert find_logs([tmp_path / "x.txt", tmp_path / "x.txt"]) == [tmp_path / "x.txt"]
    with pytest.raises(LogError, match="no such log file or folder"):
        find_logs([tmp_path / "missing.mcap"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(LogError, match=r"no logs found in .*empty"):
        find_logs([tmp_path / "empty"])


# --- the .rrd of one log -----------------------------------------------------------------------
def test_replay_writes_a_verified_rrd_with_every_entity(tmp_path: Path) -> None:
    log = _log(tmp_path)
    out = tmp_path / "out" / "drive.rrd"
    stats = replay_logs([log], Sinks(rrd=out))
    assert out.is_file() and not (out.parent / "drive.rrd.partial").exists()
    check = _verify(out)
    assert check.returncode == 0, check.stderr

    with LogReader(log) as reader:
        steps = reader.steps()
        events = reader.events()
        first_frame = bytes(reader.frame_bytes(0))
        n_tracks = len(reader.tracks())
    n = len(steps)
    assert stats[0].steps == n == 30 and stats[0].frames == n and stats[0].output == str(out)
    assert stats[0].complete and stats[0].events == len(events)

    rd = RrdReader(out)
    assert len(rd.recordings()) == 1 and len(rd.blueprints()) == 1
    chunks = _chunks(out)
    for entity in (
        "/camera", "/steering/expert", "/steering/novice", "/steering/applied",
        "/signals/signal_lane", "/signals/signal_orient", "/geometry/boundary_distance",
        "/geometry/heading_error_deg", "/controller/in_control", "/controller/expert_queried",
        "/events", "/map", "/map/road", "/map/path", "/map/car", "/log",
    ):  # fmt: skip
        assert entity in chunks, entity
    # camera: one frame per step, the logged JPEG bytes untouched, the media type static
    assert _rows(chunks, "/camera", "EncodedImage:blob") == n
    blobs = _column(chunks, "/camera", "EncodedImage:blob")
    assert bytes(blobs[0][0]) == first_frame
    assert _column(chunks, "/camera", "EncodedImage:media_type") == [["image/jpeg"]]
    # series: applied every step; expert only where queried, a Clear at each gap's start
    assert _rows(chunks, "/steering/applied", "Scalars:scalars") == n
    queried = np.array([s.expert_queried for s in steps])
    assert _rows(chunks, "/steering/expert", "Scalars:scalars") == queried.sum()
    gap_starts = int(np.sum(~queried[1:] & queried[:-1]))  # a gap at step 0 needs no Clear
    assert _rows(chunks, "/steering/expert", "Clear:is_recursive") == gap_starts
    values = [v[0] for v in _column(chunks, "/steering/expert", "Scalars:scalars")]
    assert values == pytest.approx([s.expert_steer for s in steps if s.expert_queried])
    heading = [v[0] for v in _column(chunks, "/geometry/heading_error_deg", "Scalars:scalars")]
    assert heading == pytest.approx([np.degrees(s.heading_error) for s in steps])
    # controller lane: the first step and every change
    controller = np.array([s.controller for s in steps])
    assert _rows(chunks, "/controller/in_control", "StateChange:state") == len(
        change_rows(controller)
    )
    falls = sum(s.fall for s in steps)
    assert _rows(chunks, "/steering/falls", "Scalars:scalars") == falls
    assert _rows(chunks, "/events", "TextLog:text") == len(events)
    texts = [t[0] for t in _column(chunks, "/events", "TextLog:text")]
    assert sum(t.startswith("fall ") for t in texts) == falls
    assert _rows(chunks, "/map/road", "LineStrips2D:strips") == n_tracks
    assert _rows(chunks, "/map/car", "Arrows2D:origins") == n
    # timelines of the per-step entities
    applied = chunks["/steering/applied"][0]
    assert set(applied.timeline_names) == {"step", "sim_time", "wall_time"}
    # the blueprint lays out camera, map, plots, controller lanes and events
    assert {
        ("2D", "camera", "/camera"), ("2D", "map (top-down)", "/"),
        ("TimeSeries", "steering: expert / novice / applied", "/steering"),
        ("TimeSeries", "signals", "/signals"), ("StateTimeline", "controller", "/controller"),
        ("TextLog", "events", "/events"),
    } <= _views(out)  # fmt: skip


def test_iteration_zero_has_no_novice_series_and_png_frames(tmp_path: Path) -> None:
    log = _log(tmp_path, iteration=0, cfg=LogConfig(image_format="png"))
    out = tmp_path / "it0.rrd"
    replay_logs([log], Sinks(rrd=out), batch_steps=4)
    chunks = _chunks(out)
    assert _rows(chunks, "/steering/novice", "Scalars:scalars") == 0  # gaps, never zeros
    assert _rows(chunks, "/steering/applied", "Scalars:scalars") == 30
    assert _column(chunks, "/camera", "EncodedImage:media_type") == [["image/png"]]
    with LogReader(log) as reader:
        assert bytes(_column(chunks, "/camera", "EncodedImage:blob")[0][0]) == bytes(
            reader.frame_bytes(0)
        )


RULE_ENTITIES = {
    "bc": set(),
    "vanilla": {"rule/z", "rule/beta"},
    "ensemble": {"rule/discrepancy", "rule/doubt", "rule/novice_var"},
    "rg": {"rule/z", "rule/p"},
    "safe": {"rule/safety", "rule/novice_p_unsafe"},
    "hg": set(),
    "rg_doubt": {"rule/z", "rule/doubt", "rule/p", "rule/novice_var"},
}
"""What each rule's training drive shows under rule/: its declared inputs, and its novice's
outputs (an ensemble's variance, a safety head's P(unsafe)), written out by hand."""


def _rule_entities(series) -> set[str]:
    return {s.entity for s in series if s.entity.startswith("rule/")}


@pytest.mark.parametrize(("algorithm", "expected"), sorted(RULE_ENTITIES.items()))
def test_rule_entities_per_rule(algorithm: str, expected: set[str]) -> None:
    assert _rule_entities(drive_series(algorithm, "train")) == expected
    # a budget variant decides with its algorithm's rule
    assert _rule_entities(drive_series(f"{algorithm}@10", "train")) == expected
    # a test drive: the novice alone decides (no rule inputs), its novice's outputs stay
    novice_only = {e for e in expected if e.startswith("rule/novice_")}
    assert _rule_entities(drive_series(algorithm, "test")) == novice_only
    # every other series is untouched
    others = {s.entity for s in SERIES if not s.entity.startswith("rule/")}
    assert {s.entity for s in drive_series(algorithm)} - expected == others


def test_rule_entities_base_unknown_and_missing_columns() -> None:
    every_rule = {s.entity for s in SERIES if s.entity.startswith("rule/")}
    assert _rule_entities(drive_series("base", "train")) == set()  # the expert alone
    assert _rule_entities(drive_series("outside", "train")) == every_rule  # not known: all
    assert _rule_entities(drive_series(None)) == every_rule
    assert _rule_entities(drive_series("rg", columns=["rule_z", "expert_steer"])) == {"rule/z"}


def test_declared_inputs_are_what_each_rule_returns() -> None:
    """Algorithm.rule_inputs (what the replay shows) is what the rule computes: the keys of
    decide_arrays' inputs and the non-None fields of decide's RuleInputs."""
    from rgdagger.collect.rule_types import RuleContext, StepArrays
    from rgdagger.collect.rules import RULES, make_rule
    from tests.test_rules import Sig, random_columns

    n = 40
    steps = StepArrays.from_columns(random_columns(n, seed=3), 2)
    starts = np.zeros(n, bool)
    starts[0] = True
    ctx = RuleContext(2, Sig(signal_lane=0.5), novice_mean=0.1, novice_var=0.01,
                      novice_p_unsafe=0.3)  # fmt: skip
    for name in RULES:
        rule = make_rule(name)
        _, _, inputs = rule.decide_arrays(steps, np.zeros(n), np.full(n, 0.5), starts)
        assert set(inputs) == set(rule.spec.rule_inputs), name
        decision = rule.decide(ctx, lambda: 0.0, np.random.default_rng(0))
        record = decision.inputs.as_record()
        used = {k.removeprefix("rule_") for k, v in record.items() if v is not None}
        assert used == set(rule.spec.rule_inputs), name


def test_rg_replay_logs_only_its_rule_inputs(tmp_path: Path) -> None:
    """An RG log has every rule_* column (the synthetic log fills them all); its replay sends
    rule/z and rule/p only. The same log named as an ensemble's sends the ensemble's."""
    out = tmp_path / "rg.rrd"
    replay_logs([_log(tmp_path, "rg.mcap")], Sinks(rrd=out))
    assert {e for e in _chunks(out) if e.startswith("/rule/")} == {"/rule/z", "/rule/p"}
    out = tmp_path / "ens.rrd"
    replay_logs([_log(tmp_path, "ens.mcap", algorithm="ensemble")], Sinks(rrd=out))
    assert {e for e in _chunks(out) if e.startswith("/rule/")} == {
        "/rule/discrepancy", "/rule/doubt", "/rule/novice_var",
    }  # fmt: skip


def test_session_recording_and_folder_of_recordings(tmp_path: Path) -> None:
    a = _log(tmp_path / "iter_01", iteration=1, seed=1)
    b = _log(tmp_path / "iter_02", iteration=2, seed=2)
    t = _log(tmp_path / "iter_02", "test.mcap", iteration=2, seed=3)
    session = tmp_path / "session.rrd"
    stats = replay_logs([a, b, t], Sinks(rrd=session), session=True)
    assert [s.root for s in stats] == ["/iter_01/drive", "/iter_02/drive", "/iter_02/test"]
    assert _verify(session).returncode == 0
    assert len(RrdReader(session).recordings()) == 1
    chunks = _chunks(session)
    views = _views(session)
    for root in ("/iter_01/drive", "/iter_02/drive", "/iter_02/test"):
        assert _rows(chunks, f"{root}/camera", "EncodedImage:blob") == 30
        assert ("2D", "camera", f"{root}/camera") in views
        assert ("TimeSeries", "signals", f"{root}/signals") in views
    folder = tmp_path / "rrds"
    stats = replay_logs([a, b], Sinks(rrd=folder))
    assert sorted(p.name for p in folder.iterdir()) == [
        "rg_iter01_drive.rrd",
        "rg_iter02_drive.rrd",
    ]
    assert all(_verify(Path(s.output)).returncode == 0 for s in stats)


def test_failed_replay_leaves_no_file(tmp_path: Path, monkeypatch) -> None:
    log = _log(tmp_path)
    out = tmp_path / "x.rrd"

    def broken(*args, **kw):
        raise RuntimeError("boom")

    monkeypatch.setattr(replay, "replay_log", broken)
    with pytest.raises(RuntimeError, match="boom"):
        replay_logs([log], Sinks(rrd=out))
    assert not out.exists() and not (tmp_path / "x.rrd.partial").exists()


# --- the command -------------------------------------------------------------------------------
def test_cli_replay_default_output_next_to_log(tmp_path: Path, capsys) -> None:
    _log(tmp_path)
    assert cli.main(["replay", str(tmp_path)]) == 0
    assert (tmp_path / "drive.rrd").is_file()
    err = capsys.readouterr().err
    assert "30 steps" in err and "drive.rrd" in err


def test_cli_bad_inputs(tmp_path: Path, capsys) -> None:
    assert cli.main(["replay", str(tmp_path / "missing.mcap")]) == 2
    assert "error:" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert cli.main(["replay", str(tmp_path / "empty")]) == 2
    assert "no logs found" in capsys.readouterr().err
    text = tmp_path / "notes.mcap"
    text.write_text("hello")
    assert cli.main(["replay", str(text)]) == 2
    assert "not an MCAP file" in capsys.readouterr().err
    from mcap.writer import Writer

    foreign = tmp_path / "foreign.mcap"
    with open(foreign, "wb") as fh:
        w = Writer(fh)
        w.start()
        ch = w.register_channel("/imu", "json", w.register_schema("imu", "jsonschema", b"{}"))
        w.add_message(ch, 0, b"{}", 0)
        w.finish()
    assert cli.main(["replay", str(foreign), "--rrd", str(tmp_path / "f.rrd")]) == 2
    assert "not an rgdagger log" in capsys.readouterr().err
    assert not (tmp_path / "f.rrd").exists() and not (tmp_path / "f.rrd.partial").exists()
    assert cli.main(["replay", str(text), "--batch-steps", "0"]) == 2
    assert "--batch-steps" in capsys.readouterr().err
    log = _log(tmp_path)
    two = [str(log), str(_log(tmp_path, "b.mcap"))]
    (tmp_path / "file.rrd").write_bytes(b"")
    assert cli.main(["replay", *two, "--rrd", str(tmp_path / "file.rrd")]) == 2
    assert "names a folder" in capsys.readouterr().err


def test_cli_damaged_log_replays_what_is_readable(tmp_path: Path, capsys) -> None:
    log = _log(tmp_path, steps_per_track=40)
    data = log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "cut.rrd"
    assert cli.main(["replay", str(cut), "--rrd", str(out)]) == 0
    err = capsys.readouterr().err
    assert "warning:" in err and "incomplete log" in err and "damaged" in err
    assert _verify(out).returncode == 0
    n = _rows(_chunks(out), "/steering/applied", "Scalars:scalars")
    assert 0 < n < 80
    out.unlink()
    assert cli.main(["replay", str(cut), "--rrd", str(out), "--strict"]) == 2
    assert "incomplete log" in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "cut.rrd.partial").exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(shutil.which(RERUN) is None, reason="no rerun executable")
def test_cli_serve_binds_localhost_and_spawn_streams(tmp_path: Path, monkeypatch, capsys) -> None:
    log = _log(tmp_path)
    grpc, web = _free_port(), _free_port()
    seen = {}

    def once(server) -> None:  # instead of waiting for Ctrl-C
        seen["cmd"] = server.process.args
        with socket.create_connection(("127.0.0.1", grpc), timeout=2):
            seen["connected"] = True
        seen["alive"] = server.process.poll() is None

    monkeypatch.setattr(cli, "serve_until_interrupted", once)
    args = ["replay", str(log), "--serve", "--grpc-port", str(grpc), "--web-port", str(web)]
    assert cli.main(args) == 0
    assert seen["connected"] and seen["alive"]
    assert seen["cmd"][seen["cmd"].index("--bind") + 1] == "127.0.0.1"
    err = capsys.readouterr().err
    assert f"rerun+http://127.0.0.1:{grpc}/proxy" in err and f"127.0.0.1:{web}" in err

    # --spawn: the viewer is started, then the recording is streamed to it over gRPC (a served
    # proxy stands in for the native viewer, which cannot open a window here).
    server = viewer.start_server(grpc_port=_free_port(), web_port=_free_port())
    spawned = []
    monkeypatch.setattr(replay, "spawn_viewer", spawned.append)
    monkeypatch.setenv("DISPLAY", ":0")  # the spawn is faked: the no-display refusal stays out
    try:
        out = tmp_path / "both.rrd"
        args = ["replay", str(log), "--spawn", "--viewer-port", str(server.grpc_port)]
        assert cli.main([*args, "--rrd", str(out)]) == 0
        assert spawned == [server.grpc_port] and server.process.poll() is None
        assert _verify(out).returncode == 0
    finally:
        server.stop()
    # stopping stops the whole process group (the viewer binary under the `rerun` script)
    with pytest.raises(ProcessLookupError):
        os.killpg(server.process.pid, 0)
    with socket.socket() as probe:
        assert probe.connect_ex(("127.0.0.1", server.grpc_port)) != 0
