"""The TCP bridge: framing and codecs, a remote world, full sessions against the reference
client, bad clients, equivalence with the in-process log, and the command line."""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import struct
import subprocess
import sys
import threading
from importlib.metadata import entry_points
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from rgdagger.collect.bridge.cli import build_parser
from rgdagger.collect.bridge.cli import main as bridge_cli
from rgdagger.collect.bridge.client import ReferenceSimulator
from rgdagger.collect.bridge.images import decode_image, encoded_image_size
from rgdagger.collect.bridge.messages import (
    RESAMPLE_SPACING_M,
    Bye,
    Command,
    ErrorMsg,
    Hello,
    ImageInfo,
    ObservationMsg,
    RoadPose,
    Roads,
    TrackRequest,
    TrackStart,
    Welcome,
)
from rgdagger.collect.bridge.protocol import (
    ERROR_CODES,
    PROTOCOL_VERSION,
    BridgeError,
    Message,
    MsgType,
    ProtocolError,
    RemoteError,
    decode_message,
    encode_message,
)
from rgdagger.collect.bridge.server import BridgeConnection, BridgeServer, RemoteWorld
from rgdagger.collect.bridge.transport import DEFAULT_HOST, MessageStream
from rgdagger.collect.encoded_frames import EncodedFrameError, check_jpeg
from rgdagger.collect.geometry import TrackGeometry
from rgdagger.collect.session import DriveJob, OwnTrackSim, iteration_tracks, run_drive
from rgdagger.collect.signals import compute_signals
from rgdagger.collect.vehicle import VehicleState
from rgdagger.config import load_config
from rgdagger.datasets.imagecodec import FrameEncoder
from rgdagger.datasets.log import LogReader
from rgdagger.datasets.track import Track
from rgdagger.errors import ConfigError
from rgdagger.train.novice import init_novice

TINY = ["tracks.train_tracks=2", "tracks.train_seconds=4"]


@pytest.fixture(scope="module")
def cfg():
    return load_config(overrides=[*TINY, "log.image_format=png"])


@pytest.fixture(scope="module")
def novice(tmp_path_factory):
    return init_novice(members=1, seed=0, out=tmp_path_factory.mktemp("ckpt") / "n.safetensors")


@pytest.fixture(scope="module")
def track(cfg):
    return iteration_tracks(cfg, 1)[0][0]


def _round(msg: Message) -> Message:
    return decode_message(encode_message(msg.type, msg.header, msg.payload))


def _obs(**kw) -> ObservationMsg:
    base = dict(
        track_index=0,
        step=0,
        time=0.0,
        state=VehicleState(1.0, 2.0, 0.5, 5.5),
        image=ImageInfo("rgb", 2, 1),
        payload=bytes(6),
    )
    return ObservationMsg(**(base | kw))


# ------------------------------------------------------------------------- framing and codec


def test_frame_layout_is_length_type_header_payload():
    data = encode_message(MsgType.BYE, {"a": 1}, b"xy")
    head = b'{"a":1}'
    assert data == struct.pack(">IBI", 5 + len(head) + 2, 7, len(head)) + head + b"xy"
    msg = decode_message(data)
    assert (msg.type, msg.header, msg.payload) == (MsgType.BYE, {"a": 1}, b"xy")


def test_every_message_round_trips(track):
    st = VehicleState(1.25, -3.5, 0.1, 5.555555555555556)
    messages = [
        Hello("1.0", "vbs3", True),
        Welcome("1.0", "rgdagger/0.1.0", 1 << 20, 2.5),
        TrackStart(1, track.track_id),
        Command(0, 3, -0.25, "expert"),
        Command(0, 4, 1.0, None),
        Bye("complete", {"steps": 3}),
        ErrorMsg("timeout", "late"),
        _obs(
            step=3,
            time=0.6000000000000001,
            state=st,
            fall=True,
            done=False,
            signals={"boundary_distance": -0.1, "signal_lane": 1.0},
            road=RoadPose(3.5, 7, 0.2),
            expert_steer=0.5,
            steer=-1.0,
            fall_state=st,
            image=ImageInfo("png", 200, 66),
            payload=b"\x89PNG\r\n\x1a\nrest",
        ),
    ]
    for m in messages:
        assert type(m).from_message(_round(m.to_message())) == m
    req = TrackRequest.from_message(_round(TrackRequest(2, track, 4.0, 0.2).to_message()))
    assert (req.track_index, req.seconds, req.dt, req.track.track_id) == (
        2,
        4.0,
        0.2,
        track.track_id,
    )
    # floats cross as exact decimal reprs: the same road, bit for bit
    assert np.array_equal(req.track.points, track.points)
    assert np.array_equal(req.track.heading, track.heading)
    assert (req.track.width, req.track.spacing, req.track.seed) == (
        track.width,
        track.spacing,
        track.seed,
    )
    back = TrackStart.from_message(_round(TrackStart(0, track.track_id, track).to_message()))
    assert np.array_equal(back.track.points, track.points)


def _raw(msg_type: int, header: bytes, payload: bytes = b"") -> bytes:
    return (
        struct.pack(">IBI", 5 + len(header) + len(payload), msg_type, len(header))
        + header
        + payload
    )


@pytest.mark.parametrize(
    ("data", "code"),
    [
        (struct.pack(">I", 3) + b"abc", "bad_length"),  # N below 5
        (struct.pack(">IBI", 6, 7, 50) + b"x", "bad_length"),  # header longer than the body
        (_raw(7, b"{}")[:-1], "bad_length"),  # truncated
        (_raw(99, b"{}"), "bad_type"),
        (_raw(7, b"{not json"), "bad_json"),
        (_raw(7, b"[1, 2]"), "bad_json"),  # not an object
        (_raw(7, b'{"x": NaN}'), "bad_json"),
        (_raw(7, b'{"x": "\xff"}'), "bad_json"),  # not UTF-8
        (struct.pack(">I", 2**31) + b"\x07", "too_large"),
    ],
)
def test_framing_rejects(data, code):
    with pytest.raises(ProtocolError) as err:
        decode_message(data, max_message_bytes=1 << 20)
    assert err.value.code == code


def test_versions_minor_accepted_major_rejected():
    assert Hello.from_message(Hello("1.7").to_message()).protocol == "1.7"
    with pytest.raises(ProtocolError) as err:
        Hello.from_message(Hello("2.0").to_message())
    assert err.value.code == "unsupported_version" and "2.0" in str(err.value)
    for bad in ("1", "one.two", 1.0):
        with pytest.raises(ProtocolError, match=r"MAJOR\.MINOR"):
            Hello.from_message(Message(MsgType.HELLO, {"protocol": bad}))
    with pytest.raises(ProtocolError, match="'protocol' is missing"):
        Hello.from_message(Message(MsgType.HELLO, {}))


@pytest.mark.parametrize(
    ("header_change", "payload", "match"),
    [
        ({"state": None}, bytes(6), "'state' must be a JSON object"),
        ({"state": {"x": 1, "y": 2, "yaw": "a", "speed": 1}}, bytes(6), "'yaw' must be a number"),
        ({"step": -1}, bytes(6), "'step' must be >= 0"),
        ({"step": 1.5}, bytes(6), "'step' must be an integer"),
        ({"fall": 1}, bytes(6), "'fall' must be true or false"),
        ({"expert_steer": 1.5}, bytes(6), "'expert_steer' must be in"),
        ({"signals": {"signal_lane": 2.0}}, bytes(6), "'signal_lane' must be in"),
        ({}, bytes(5), "the payload has 5"),  # rgb 2x1 needs 6 bytes
        ({"image": None}, b"", "'image' is missing"),
        ({"image": {"format": "gif", "width": 2, "height": 1}}, bytes(6), "'format' must be"),
    ],
)
def test_observation_rejects(header_change, payload, match):
    msg = _obs().to_message()
    header = msg.header | header_change
    with pytest.raises(ProtocolError, match=match) as err:
        ObservationMsg.from_message(Message(MsgType.OBSERVATION, header, payload))
    assert err.value.code == "bad_message"


def test_other_messages_reject_bad_fields():
    with pytest.raises(ProtocolError, match="'steer' must be in"):
        Command.from_message(Message(MsgType.COMMAND, {"track_index": 0, "step": 0, "steer": 2}))
    with pytest.raises(ProtocolError, match="'controller' must be one of"):
        Command.from_message(Command(0, 0, 0.0, "robot").to_message())
    with pytest.raises(ProtocolError) as err:
        Command.from_message(Bye().to_message())
    assert err.value.code == "unexpected_message"
    with pytest.raises(ProtocolError, match="'centre' is missing"):
        TrackStart.from_message(
            Message(MsgType.TRACK, {"track_index": 0, "track_id": "t", "road": {"width": 3.0}})
        )


def test_road_from_edges_is_resampled_to_the_centre():
    x = np.array([0.0, 1.0, 1.5, 4.0, 10.0])  # uneven samples of a straight road along x
    road = {"left": [[v, 1.5] for v in x], "right": [[v, -1.5] for v in x], "theme": "city"}
    start = TrackStart.from_message(
        Message(MsgType.TRACK, {"track_index": 0, "track_id": "vbs-1", "road": road})
    )
    t = start.track
    assert t.width == pytest.approx(3.0) and t.spacing == RESAMPLE_SPACING_M
    assert len(t.points) == 21 and np.allclose(t.points[:, 0], np.arange(21) * 0.5)
    assert np.allclose(t.points[:, 1], 0.0) and np.allclose(t.heading, 0.0)
    assert (t.track_id, t.theme, t.kind) == ("vbs-1", "city", "train")


# ----------------------------------------------------------------- a remote world, in memory


def test_remote_world_fills_in_what_the_simulator_leaves_out(cfg, track):
    a, b = socket.socketpair()
    toolkit = MessageStream(a, timeout_s=5)
    sim = MessageStream(b, timeout_s=5)
    conn = BridgeConnection(toolkit, Hello(), "test")
    world = RemoteWorld(conn, 0, track, 0.4, cfg.sim.dt, cfg.signals)
    x, y = track.points[10] + track.normals[10] * 0.7  # 0.7 m left of the centreline
    frame = np.arange(66 * 200 * 3, dtype=np.uint8).reshape(66, 200, 3)
    info = ImageInfo("rgb", 200, 66)
    sim.send(
        _obs(
            state=VehicleState(x, y, track.heading[10] + 0.5, 5.0),
            image=info,
            payload=frame.tobytes(),
        ).to_message()
    )
    first = world.reset()
    want = TrackGeometry(track).project(x, y, None, track.heading[10] + 0.5)
    assert first.projection == want
    assert first.signals == compute_signals(want, track.width, cfg.signals)
    assert first.signals.signal_orient == 0.4  # 28.6 deg heading error
    assert np.array_equal(world.render(), frame)
    assert world.network_input(world.render()).shape == (66, 200, 3)
    # a command goes out with the step it answers; the sent signals win over computed ones
    conn.controller = "novice"
    done = _obs(
        step=1,
        time=0.2,
        state=VehicleState(x, y, 0.0, 5.0),
        done=True,
        image=None,
        payload=b"",
        signals={"signal_lane": 0.25},
        road=RoadPose(5.0, 10, 0.0),
    )
    sim.send(done.to_message())
    out_box = {}
    t = threading.Thread(target=lambda: out_box.setdefault("o", world.step(-0.5)))
    t.start()
    t.join(5)
    assert Command.from_message(sim.recv()) == Command(0, 0, -0.5, "novice")
    out = out_box["o"]
    assert out.done and out.steer == -0.5 and out.signals.signal_lane == 0.25
    assert out.projection.s == 5.0 and world.expert_view().applied_steer == -0.5
    # the planned drive time ends the track even if the simulator does not say done
    world2 = RemoteWorld(conn, 1, track, 0.2, cfg.sim.dt, cfg.signals)
    sim.send(_obs(track_index=1, state=VehicleState(x, y, 0.0, 5.0)).to_message())
    world2.reset()
    sim.send(_obs(track_index=1, step=1, state=VehicleState(x, y, 0.0, 5.0)).to_message())
    assert world2.step(0.0).done
    # an observation for another step is refused
    world3 = RemoteWorld(conn, 2, track, 1.0, cfg.sim.dt, cfg.signals)
    sim.send(_obs(track_index=2, step=4).to_message())
    with pytest.raises(ProtocolError, match="expected track 2 step 0"):
        world3.reset()
    toolkit.close()
    sim.close()


# -------------------------------------------------------------------------- full sessions


def _serve(server, cfg, job, out):
    box: dict = {}

    def run():
        try:
            box["summary"] = server.drive(cfg, job, out, accept_timeout_s=30)
        except BaseException as exc:  # surfaced by the test
            box["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, box


def _steps(path):
    return LogReader(path).steps_frame().drop("wall_time")


@pytest.mark.parametrize(
    ("algo", "frame_format", "send_expert"), [("rg", "png", False), ("vanilla", "rgb", True)]
)
def test_bridge_log_equals_in_process_log(tmp_path, cfg, novice, algo, frame_format, send_expert):
    job = DriveJob(algo, 1, "train", novice)
    local = run_drive(cfg, job, tmp_path / "local.mcap", progress=False)
    with BridgeServer(timeout_s=10) as server:
        thread, box = _serve(server, cfg, job, tmp_path / "bridge.mcap")
        client = ReferenceSimulator(cfg, frame_format=frame_format, send_expert=send_expert)
        report = client.run(*server.address, timeout_s=30)
        thread.join(30)
    assert "error" not in box, box.get("error")
    remote = box["summary"]
    assert (remote.steps, remote.falls, remote.switches) == (
        local.steps,
        local.falls,
        local.switches,
    )
    assert report.steps == local.steps and report.bye.summary["steps"] == local.steps
    a, b = _steps(tmp_path / "local.mcap"), _steps(tmp_path / "bridge.mcap")
    assert a.height == 40 and a.equals(b)
    assert (a["controller"] == "novice").any()  # the novice drove: it saw the same pixels
    ra, rb = LogReader(tmp_path / "local.mcap"), LogReader(tmp_path / "bridge.mcap")
    assert ra.events() == rb.events()
    for ta, tb in zip(ra.tracks(), rb.tracks(), strict=True):
        assert ta.track_id == tb.track_id and np.array_equal(ta.centre, tb.centre)
    for step in (0, 17, 39):
        assert np.array_equal(ra.frame(step), rb.frame(step))
    assert rb.metadata.algorithm == algo and rb.novice_checkpoint() is not None


def _bad_client(address, send: bytes, *, close_after: bool = True) -> str:
    """Connect, send raw bytes, return the ERROR code the server replies with."""
    with socket.create_connection(address, timeout=5) as sock:
        stream = MessageStream(sock, timeout_s=5)
        sock.sendall(send)
        with pytest.raises(RemoteError) as err:
            while True:  # skip WELCOME / TRACK_REQUEST until the error arrives
                stream.recv()
        return err.value.code


def _hello() -> bytes:
    m = Hello("1.0", "bad").to_message()
    return encode_message(m.type, m.header)


def test_bad_clients_get_an_error_and_the_next_is_served(tmp_path, cfg, novice):
    job = DriveJob("rg", 1, "train", novice)
    with BridgeServer(timeout_s=1.0) as server:
        thread, box = _serve(server, cfg, job, tmp_path / "drive.mcap")
        addr = server.address
        codes = [
            _bad_client(addr, _raw(42, b"{}")),  # malformed: unknown type
            _bad_client(addr, _raw(1, b"{oops")),  # malformed: bad JSON
            _bad_client(addr, struct.pack(">I", 1 << 30)),  # oversized
            _bad_client(addr, b""),  # slow: says nothing
            _bad_client(addr, _raw(1, b"{}")[:6]),  # slow: half a message
            _bad_client(addr, encode_message(MsgType.HELLO, {"protocol": "2.0"})),
            _bad_client(addr, encode_message(MsgType.COMMAND, {})),  # wrong first message
            # mid-drive: a fine handshake, then the wrong track
            _bad_client(
                addr,
                _hello() + encode_message(MsgType.TRACK, {"track_index": 0, "track_id": "other"}),
            ),
        ]
        assert codes == [
            "bad_type",
            "bad_json",
            "too_large",
            "timeout",
            "timeout",
            "unsupported_version",
            "unexpected_message",
            "track_mismatch",
        ]
        # a simulator with another control period fails on its side and says so
        other = load_config(overrides=[*TINY, "sim.control_hz=10"])
        with pytest.raises(ProtocolError, match=r"sim\.dt"):
            ReferenceSimulator(other).run(*addr, timeout_s=30)
        report = ReferenceSimulator(cfg, frame_format="jpeg").run(*addr, timeout_s=30)
        thread.join(30)
    assert "error" not in box, box.get("error")
    assert report.steps == box["summary"].steps == 40
    assert [d.code for d in server.dropped][-2:] == ["track_mismatch", "bad_message"]
    assert len(server.dropped) == 9
    assert LogReader(tmp_path / "drive.mcap").steps_frame().height == 40
    assert not (tmp_path / "drive.mcap.partial").exists()


def test_server_binds_to_loopback_by_default():
    with BridgeServer() as server:
        host, port = server.address
    assert host == DEFAULT_HOST == "127.0.0.1" and port > 0
    serve = build_parser().parse_args(["serve", "--iteration", "0", "--out", "x.mcap"])
    client = build_parser().parse_args(["client"])
    assert serve.bind == client.host == "127.0.0.1" and serve.port == client.port
    with pytest.raises(ValueError, match="timeout_s"):
        BridgeServer(timeout_s=0)


def test_cli_serve_and_client(tmp_path, capsys):
    out = tmp_path / "base.mcap"
    tiny = ["--set", "tracks.base_seconds=2", "--set", "tracks.train_seconds=2"]
    env = dict(os.environ, RERUN_ANALYTICS="off")
    cmd = [
        sys.executable,
        "-m",
        "rgdagger.collect.bridge",
        "serve",
        "--iteration",
        "0",
        "--out",
        str(out),
        "--port",
        "0",
        "--accept-timeout",
        "60",
        "--no-progress",
        *tiny,
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()
        assert line.startswith("listening on 127.0.0.1:"), line + proc.stderr.read()
        port = line.split(":")[1].split()[0]
        assert bridge_cli(["client", "--port", port, "--frame-format", "jpeg", *tiny]) == 0
        rest, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert "10 steps on 1 track(s)" in rest
    assert "drove 1 track(s), 10 steps" in capsys.readouterr().out
    assert LogReader(out).metadata.algorithm == "base"
    # errors are one line and exit 2
    with socket.create_server(("127.0.0.1", 0)) as s:
        free = s.getsockname()[1]
    assert bridge_cli(["client", "--port", str(free), "--timeout", "2"]) == 2
    assert "error: cannot connect to the toolkit" in capsys.readouterr().err
    assert bridge_cli(["serve", "--iteration", "1", "--algo", "nope", "--out", "x.mcap"]) == 2
    assert "error:" in capsys.readouterr().err
    # a missing novice is reported before the server waits for anyone
    assert bridge_cli(["serve", "--iteration", "1", "--algo", "rg", "--out", "x.mcap"]) == 2
    assert "needs a novice" in capsys.readouterr().err


def test_error_reply_reaches_a_client_that_keeps_sending():
    """An oversized message's ERROR is not lost to a TCP reset from unread bytes."""
    with BridgeServer(timeout_s=2, max_message_bytes=1024) as server:

        def accept():
            with contextlib.suppress(BridgeError):
                server.accept(0.8)

        t = threading.Thread(target=accept, daemon=True)
        t.start()
        code = _bad_client(server.address, struct.pack(">I", 4096) + bytes(4096))
        t.join(5)
    assert code == "too_large"
    assert [d.code for d in server.dropped] == ["too_large"]


def test_frames_are_checked_before_decoding():
    frame = np.random.default_rng(0).integers(0, 256, (66, 200, 3), dtype=np.uint8)
    for fmt in ("png", "jpeg"):
        data = FrameEncoder(fmt).encode(frame)
        assert encoded_image_size(data) == (200, 66)
        assert decode_image(ImageInfo(fmt, 200, 66), data).shape == (66, 200, 3)
        with pytest.raises(ProtocolError, match=r"image says 640x480, the \w+ data is 200x66"):
            decode_image(ImageInfo(fmt, 640, 480), data)
    png = FrameEncoder("png").encode(frame)
    assert np.array_equal(decode_image(ImageInfo("png", 200, 66), png), frame)  # lossless
    with pytest.raises(ProtocolError, match="the payload is jpeg"):
        decode_image(ImageInfo("png", 200, 66), FrameEncoder("jpeg").encode(frame))
    assert encoded_image_size(b"\xff\xd8\xff") is None and encoded_image_size(b"GIF") is None
    huge = _obs(image=ImageInfo("jpeg", 100_000, 100_000), payload=b"\xff\xd8").to_message()
    with pytest.raises(ProtocolError, match="exceeds"):
        ObservationMsg.from_message(huge)


PROTOCOL_DOC = Path(__file__).resolve().parents[1] / "docs" / "BRIDGE_PROTOCOL.md"


def test_protocol_doc_matches_the_code():
    """docs/BRIDGE_PROTOCOL.md names this version, every message type with its code, every
    ERROR code, and its HELLO bytes are what the encoder writes."""
    text = PROTOCOL_DOC.read_text()
    assert text.splitlines()[0] == f"# The TCP bridge protocol, version {PROTOCOL_VERSION}"
    for t in MsgType:
        assert re.search(rf"^\| {t.name} \| {int(t)} \|", text, re.M), t.name
    for code in ERROR_CODES:
        assert f"| `{code}` |" in text, code
    data = encode_message(MsgType.HELLO, Hello("1.0", "vbs3", False).to_message().header)
    shown = f"{data[:4].hex(' ')}  {data[4:5].hex()}  {data[5:9].hex(' ')}  {data[9:].decode()}"
    assert shown in text


def test_console_script_and_module_run_the_cli():
    (script,) = [e for e in entry_points(group="console_scripts") if e.name == "rgdagger-bridge"]
    assert script.load() is bridge_cli
    proc = subprocess.run(
        [sys.executable, "-m", "rgdagger.collect.bridge", "--help"], capture_output=True, text=True
    )
    assert proc.returncode == 0 and "serve" in proc.stdout and "client" in proc.stdout


# ------------------------------------------- a simulator's own roads, JPEG frames as they are

LOOP_R, LOOP_W, LOOP_SPEED = 20.0, 4.0, 5.0


def _loop_road(track_id: str = "loop-A") -> Track:
    """A circle of radius 20 m driven counter-clockwise, sampled every 0.5 m of chord (so the
    toolkit keeps it as sent): a road the toolkit never plans."""
    dtheta = 2 * np.arcsin(0.25 / LOOP_R)
    theta = np.arange(int(2 * np.pi / dtheta)) * dtheta
    centre = LOOP_R * np.stack([np.cos(theta), np.sin(theta)], axis=1)
    heading = np.arctan2(np.cos(theta), -np.sin(theta))  # the tangent, counter-clockwise
    return Track(track_id, "train", 11, centre, heading, LOOP_W, "city", 0.5)


def _jpegs(n: int, size=(66, 200)) -> list[bytes]:
    """``n`` distinct JPEG frames (a gradient shifted per step)."""
    enc = FrameEncoder("jpeg", 80)
    y, x = np.mgrid[: size[0], : size[1]]
    return [
        enc.encode(np.stack([(x + 9 * k) % 256, (y * 3) % 256, np.full_like(x, 40 * k % 256)], -1)
        .astype(np.uint8))
        for k in range(n)
    ]  # fmt: skip


FALL_STEPS = (3, 7)
"""Steps whose command puts the scripted car off the road (its next observation says fall)."""


def _scripted_loop_sim(address, road: Track, seconds: float, frames: list[bytes], box: dict):
    """A fake outside simulator (raw protocol 1.1, no rgdagger simulator): it drives its own
    loop road, puts the car at radius R - 0.1 k (0.1 k m left of the centre line) at angle
    0.05 k rad at step k, moving at 5 m/s, reports a fall after the commands of FALL_STEPS,
    and sends frame k as the JPEG ``frames[k]``."""
    with socket.create_connection(address, timeout=10) as sock:
        s = MessageStream(sock, timeout_s=10)
        s.send(Hello("1.1", "scripted-loop", False, own_roads=True).to_message())
        box["welcome"] = Welcome.from_message(s.recv())
        s.send(Roads(((road, seconds),)).to_message())
        req = TrackRequest.from_message(s.recv())
        box["request"] = req
        s.send(TrackStart(0, road.track_id).to_message())
        commands = []

        def observation(k: int, done: bool = False) -> ObservationMsg:
            theta, r = 0.05 * k, LOOP_R - 0.1 * k
            st = VehicleState(r * np.cos(theta), r * np.sin(theta), theta + np.pi / 2, LOOP_SPEED)
            fall = k - 1 in FALL_STEPS
            if done:
                return ObservationMsg(0, k, 0.2 * k, st, fall, True, done_reason="time")
            return ObservationMsg(
                0, k, 0.2 * k, st, fall, False, image=ImageInfo("jpeg", 200, 66), payload=frames[k]
            )

        s.send(observation(0).to_message())
        n = round(seconds / req.dt)
        for k in range(n):
            commands.append(Command.from_message(s.recv()))
            s.send(observation(k + 1, done=k + 1 == n).to_message())
        box["commands"] = commands
        box["bye"] = Bye.from_message(s.recv())


@pytest.mark.parametrize(("kind", "algo"), [("train", "bc"), ("test", "rg")])
def test_scripted_simulator_own_loop_is_logged_mapped_replayed_and_counted(
    tmp_path, cfg, novice, monkeypatch, kind, algo
):
    """End to end: a fake simulator's own loop over the bridge -> the log records the loop
    and the simulator's JPEG bytes as they came -> the index's metrics, the drive map and
    the Rerun replay read them (numbers by hand)."""
    from rerun.chunk import RrdReader

    from rgdagger.collect.bridge import server as server_module
    from rgdagger.datasets.index import index_log
    from rgdagger.evaluate.logs import write_drive_maps
    from rgdagger.evaluate.metrics import eval_metrics, train_metrics
    from rgdagger.evaluate.replay import Sinks, replay_logs

    jpeg_cfg = load_config(overrides=TINY)  # the default log format: jpeg
    assert jpeg_cfg.log.image_format == "jpeg"
    road, seconds, n = _loop_road(), 2.0, 10
    frames = _jpegs(n + 1)
    decodes = []
    real_decode = server_module.decode_image
    monkeypatch.setattr(
        server_module, "decode_image", lambda *a: decodes.append(1) or real_decode(*a)
    )
    encodes = []
    real_encode = FrameEncoder.encode
    monkeypatch.setattr(
        FrameEncoder, "encode", lambda self, f: encodes.append(1) or real_encode(self, f)
    )
    out = tmp_path / "loop.mcap"
    job = DriveJob(algo, 1, kind, novice)
    sim_box: dict = {}
    with BridgeServer(timeout_s=10) as server:
        thread, box = _serve(server, jpeg_cfg, job, out)
        _scripted_loop_sim(server.address, road, seconds, frames, sim_box)
        thread.join(30)
    assert "error" not in box, box.get("error")
    assert sim_box["welcome"].protocol == PROTOCOL_VERSION == "1.1"
    # the toolkit drove the simulator's road (as the drive's kind), not a planned one
    req = sim_box["request"]
    assert req.track.track_id == "loop-A" and req.track.kind == kind and req.seconds == 2.0
    assert np.array_equal(req.track.points, road.points)
    assert len(sim_box["commands"]) == n == box["summary"].steps
    # the novice saw pixels: each frame decoded once; nothing re-encoded
    assert len(decodes) == n and encodes == []
    with LogReader(out) as reader:
        meta = reader.metadata
        (info,) = meta.tracks
        assert (info.track_id, info.kind, info.theme, info.width) == ("loop-A", kind, "city", 4.0)
        assert info.length == pytest.approx((len(road.points) - 1) * 0.5)
        (rec,) = reader.tracks()
        assert np.array_equal(rec.centre, road.points) and rec.width == 4.0
        assert np.allclose(rec.left, road.points * (1 - 2.0 / LOOP_R))  # 2 m inside the circle
        for k in range(n):  # the simulator's bytes, as they came
            assert bytes(reader.frame_bytes(k)) == frames[k]
        steps = reader.steps_frame()
        # the toolkit computed the signals from the loop: 0.1 k m left of the centre line
        lateral = steps["lateral_offset"].to_numpy()
        assert np.allclose(lateral, 0.1 * np.arange(n), atol=5e-3)
        assert np.allclose(steps["boundary_distance"].to_numpy(), 2.0 - lateral, atol=1e-9)
        assert steps.filter(pl.col("fall"))["step"].to_list() == list(FALL_STEPS)
        assert np.allclose(
            steps["x"].to_numpy(), (LOOP_R - 0.1 * np.arange(n)) * np.cos(0.05 * np.arange(n))
        )
    # metrics by hand: 10 steps of 0.2 s at 5 m/s = 10 m, 2 falls
    index, summary = index_log(out, use_cache=False)
    assert summary.kind == kind and summary.steps == n and summary.frames == n
    if kind == "train":  # BC at iteration 1: the expert drives every step
        (row,) = train_metrics(index).to_dicts()
        assert (row["steps"], row["falls"], row["t_full"], row["t_limited"]) == (n, 2, 2.0, 2.0)
        assert row["distance_m"] == pytest.approx(10.0) and row["switches"] == 0
        (png,) = write_drive_maps([out], tmp_path / "maps")
        assert png.name == "bc_iter_01.png" and png.stat().st_size > 1000
    else:  # the novice alone
        (row,) = eval_metrics(index).to_dicts()
        assert (row["steps"], row["falls"]) == (n, 2)
        assert row["distance_m"] == pytest.approx(10.0)
        assert row["falls_per_km"] == pytest.approx(200.0)
        assert box["summary"].t_full == 0.0
    # the replay draws the loop and shows the simulator's JPEGs
    rrd = tmp_path / "loop.rrd"
    (stats,) = replay_logs([out], Sinks(rrd=rrd))
    assert (stats.tracks, stats.frames, stats.steps) == (1, n, n)
    strips, blobs = [], []
    for chunk in RrdReader(rrd).stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path == "/map/road" and "LineStrips2D:strips" in batch.schema.names:
            strips += batch.column("LineStrips2D:strips").to_pylist()[0]
        if chunk.entity_path == "/camera" and "EncodedImage:blob" in batch.schema.names:
            blobs += [bytes(b[0]) for b in batch.column("EncodedImage:blob").to_pylist()]
    assert len(strips) == 3  # left, right, centre
    assert np.allclose(np.asarray(strips[2]), road.points, atol=1e-5)  # float32 in Rerun
    assert blobs == frames[:n]


def test_check_jpeg_refuses_what_is_not_a_whole_jpeg_of_its_size():
    (good,) = _jpegs(1)
    assert check_jpeg(good, 200, 66) == (200, 66) == check_jpeg(good)
    cases = [
        (b"\x89PNG\r\n\x1a\n" + good[8:], r"start with SOI \(ff d8\)"),
        (good[:-100], r"end with EOI \(ff d9\).*truncated"),
        (b"\xff\xd8\xff\xd9", "no readable start-of-frame"),
        (good[:-2] + bytes(200 * 66 * 3 + 64 * 1024) + b"\xff\xd9", "more than the 105136"),
    ]
    for data, match in cases:
        with pytest.raises(EncodedFrameError, match=match):
            check_jpeg(data)
    with pytest.raises(EncodedFrameError, match="is 200x66, declared 640x480"):
        check_jpeg(good, 640, 480)
    # over the bridge: refused when received (bad_message), before anything is logged
    for data, match in [(good[:-1], "EOI"), (good, "declared 100x66")]:
        msg = _obs(image=ImageInfo("jpeg", 100 if data is good else 200, 66), payload=data)
        with pytest.raises(ProtocolError, match=match) as err:
            ObservationMsg.from_message(_round(msg.to_message()))
        assert err.value.code == "bad_message"


def test_roads_message_round_trips_and_rejects(track):
    loop = _loop_road()
    back = Roads.from_message(_round(Roads(((loop, 3.0), (track, None))).to_message()))
    (a, sa), (b, sb) = back.tracks
    assert (a.track_id, a.theme, a.width, sa, b.track_id, sb) == (
        "loop-A", "city", 4.0, 3.0, track.track_id, None,
    )  # fmt: skip
    assert np.array_equal(a.points, loop.points) and np.array_equal(b.heading, track.heading)
    road = Roads(((loop, 3.0),)).to_message().header["tracks"][0]
    for header, match in [
        ({"tracks": []}, "'tracks' must be a non-empty"),
        ({"tracks": [1]}, r"\[0\] must be a JSON object"),
        ({"tracks": [road | {"seconds": 0}]}, "'seconds' must be in"),
        ({"tracks": [road | {"track_id": ""}]}, "'track_id' must be 1..128 printable"),
        ({"tracks": [road | {"track_id": "a\nb"}]}, "'track_id' must be 1..128 printable"),
        ({"tracks": [road] * 1001}, "more than 1000"),
    ]:
        with pytest.raises(ProtocolError, match=match):
            Roads.from_message(Message(MsgType.ROADS, header))
    # HELLO says roads only when it has them: a 1.0 HELLO's bytes are unchanged
    assert "roads" not in Hello("1.0", "vbs3").to_message().header
    assert Hello.from_message(_round(Hello(own_roads=True).to_message())).own_roads


def test_versions_old_clients_keep_working_a_new_client_gets_a_clear_error(tmp_path):
    # a 1.0 simulator (no roads) is welcomed and asked for the toolkit's tracks, as before
    cfg = load_config(overrides=["tracks.base_seconds=0.4"])
    with BridgeServer(timeout_s=5) as server:
        thread, _ = _serve(server, cfg, DriveJob("bc", 0), tmp_path / "unused.mcap")
        with socket.create_connection(server.address, timeout=5) as sock:
            s = MessageStream(sock, timeout_s=5)
            s.send(Hello("1.0", "old").to_message())
            assert Welcome.from_message(s.recv()).protocol == "1.1"
            req = TrackRequest.from_message(s.recv())
            assert req.track.kind == "base" and req.seconds == 0.4
        server.close()
        thread.join(10)
    # a 1.1 simulator with its own roads, at a 1.0 toolkit: it stops with a clear error
    with socket.create_server(("127.0.0.1", 0)) as listener:

        def old_toolkit():
            conn, _ = listener.accept()
            with conn:
                s = MessageStream(conn, timeout_s=5)
                Hello.from_message(s.recv())
                s.send(Welcome("1.0", "rgdagger/old").to_message())
                with contextlib.suppress(BridgeError):
                    s.recv()

        t = threading.Thread(target=old_toolkit, daemon=True)
        t.start()
        sim = ReferenceSimulator(cfg, roads=[_loop_road()])
        with pytest.raises(ProtocolError, match=r"speaks protocol 1\.0.*need 1\.1") as err:
            sim.run(*listener.getsockname()[:2], timeout_s=5)
        t.join(5)
    assert err.value.code == "unsupported_version"


def test_reference_simulator_own_roads_equal_the_in_process_drive(tmp_path, cfg, novice):
    """The reference client driving its own roads over the bridge writes the log that
    ``run_drive`` writes in-process with the same roads (``OwnTrackSim``): same steps, the
    same roads, the same (lossless) frames."""
    roads = [(_loop_road(), 3.0), (_loop_road("loop-B"), 2.0)]
    job = DriveJob("rg", 1, "train", novice)
    local = run_drive(cfg, job, tmp_path / "local.mcap", progress=False, worlds=OwnTrackSim(roads))
    with BridgeServer(timeout_s=10) as server:
        thread, box = _serve(server, cfg, job, tmp_path / "bridge.mcap")
        report = ReferenceSimulator(cfg, frame_format="png", roads=roads).run(
            *server.address, timeout_s=30
        )
        thread.join(30)
    assert "error" not in box, box.get("error")
    assert report.track_ids == ["loop-A", "loop-B"] and report.steps == local.steps == 25
    a, b = _steps(tmp_path / "local.mcap"), _steps(tmp_path / "bridge.mcap")
    assert a.equals(b) and (a["controller"] == "novice").any()
    ra, rb = LogReader(tmp_path / "local.mcap"), LogReader(tmp_path / "bridge.mcap")
    assert [t.track_id for t in ra.metadata.tracks] == ["loop-A", "loop-B"]
    assert ra.metadata.tracks == rb.metadata.tracks
    for ta, tb in zip(ra.tracks(), rb.tracks(), strict=True):
        assert np.array_equal(ta.centre, tb.centre) and ta.theme == tb.theme == "city"
    for step in (0, 14, 24):
        assert np.array_equal(ra.frame(step), rb.frame(step))


def test_reference_jpeg_frames_reach_the_log_byte_for_byte(tmp_path, monkeypatch):
    """JPEG frames on the wire and a JPEG log: the log holds the bytes the simulator sent
    (the same bytes an in-process drive encodes from the same frame), and with no novice
    nothing is decoded."""
    from rgdagger.collect.bridge import server as server_module

    jpeg_cfg = load_config(overrides=[*TINY, "tracks.base_seconds=4"])
    job = DriveJob("bc", 0)
    local = run_drive(jpeg_cfg, job, tmp_path / "local.mcap", progress=False)
    sent: list[bytes] = []

    class Recording(ReferenceSimulator):
        def _observation(self, *a, **kw):
            msg = super()._observation(*a, **kw)
            if msg.payload:
                sent.append(msg.payload)
            return msg

    decodes = []
    monkeypatch.setattr(server_module, "decode_image", lambda *a: decodes.append(a))
    with BridgeServer(timeout_s=10) as server:
        thread, box = _serve(server, jpeg_cfg, job, tmp_path / "bridge.mcap")
        Recording(jpeg_cfg, frame_format="jpeg").run(*server.address, timeout_s=30)
        thread.join(30)
    assert "error" not in box, box.get("error")
    assert decodes == [] and len(sent) == local.steps == 20
    ra, rb = LogReader(tmp_path / "local.mcap"), LogReader(tmp_path / "bridge.mcap")
    assert _steps(tmp_path / "local.mcap").equals(_steps(tmp_path / "bridge.mcap"))
    for k in range(local.steps):
        assert bytes(rb.frame_bytes(k)) == sent[k] == bytes(ra.frame_bytes(k))


class _JpegWorld:
    """SimWorld with its frames as JPEG bytes too (``EncodedFrames``), counting renders."""

    def __init__(self, world, bad_at: int = -1) -> None:
        self.world, self.track, self.bad_at = world, world.track, bad_at
        self.renders = 0
        self.sent: list[bytes] = []
        self._enc = FrameEncoder("jpeg", 70)

    def reset(self):
        return self.world.reset()

    def render(self):
        self.renders += 1
        return self.world.render()

    def network_input(self, frame):
        return self.world.network_input(frame)

    def step(self, steer):
        return self.world.step(steer)

    def expert_view(self):
        return self.world.expert_view()

    def encoded_frame(self):
        data = self._enc.encode(self.world.render())
        if len(self.sent) == self.bad_at:
            data = data[:-2]
        self.sent.append(data)
        return data


def test_in_process_world_encoded_frames_and_own_tracks(tmp_path, novice):
    jpeg_cfg = load_config(overrides=[*TINY, "tracks.base_seconds=3"])
    made: list[_JpegWorld] = []

    class Factory(OwnTrackSim):
        def __call__(self, cfg, tracks, camera=None):
            for w in super().__call__(cfg, tracks, camera):
                made.append(_JpegWorld(w))
                yield made[-1]

    loop = _loop_road()
    out = tmp_path / "own.mcap"
    summary = run_drive(jpeg_cfg, DriveJob("bc", 0), out, progress=False, worlds=Factory([loop]))
    # a bare road drives the config's seconds for the drive's kind (base: 3 s, 15 steps)
    assert summary.steps == 15 and made[0].renders == 0  # no novice: never decoded
    with LogReader(out) as reader:
        assert reader.metadata.tracks[0].kind == "base"  # the drive's kind
        assert reader.tracks()[0].track_id == "loop-A"
        assert [bytes(reader.frame_bytes(k)) for k in (0, 14)] == [
            made[0].sent[0],
            made[0].sent[14],
        ]
    # with a novice: rendered once a step for it, the JPEG still logged as it is
    made.clear()
    run_drive(
        jpeg_cfg,
        DriveJob("vanilla", 1, novice=novice),
        out,
        progress=False,
        worlds=Factory([(loop, 1.0)]),
    )
    assert made[0].renders == 5
    with LogReader(out) as reader:
        assert bytes(reader.frame_bytes(4)) == made[0].sent[4]
    # a broken JPEG names the track and step; bad plans are refused before a file is made
    bad = tmp_path / "bad.mcap"

    class BadFactory(OwnTrackSim):
        def __call__(self, cfg, tracks, camera=None):
            for w in super().__call__(cfg, tracks, camera):
                yield _JpegWorld(w, bad_at=2)

    with pytest.raises(EncodedFrameError, match=r"track loop-A step 2: .*EOI"):
        run_drive(
            jpeg_cfg, DriveJob("bc", 0), bad, progress=False, worlds=BadFactory([(loop, 1.0)])
        )
    for plan, match in [([], "list is empty"), ([(loop, 0.0)], "seconds must be positive"),
                        (["road"], r"expected \(Track, seconds\)")]:  # fmt: skip
        with pytest.raises(ConfigError, match=match):
            run_drive(jpeg_cfg, DriveJob("bc", 0), tmp_path / "x.mcap", worlds=OwnTrackSim(plan))
    assert not (tmp_path / "x.mcap.partial").exists()


def test_cli_client_drives_roads_from_a_file(tmp_path, capsys):
    loop = _loop_road()
    road = Roads(((loop, 1.0),)).to_message().header
    file = tmp_path / "roads.json"
    file.write_text(json.dumps(road))
    cfg = load_config(overrides=["tracks.base_seconds=2"])
    with BridgeServer(timeout_s=10) as server:
        thread, box = _serve(server, cfg, DriveJob("bc", 0), tmp_path / "own.mcap")
        port = str(server.address[1])
        assert bridge_cli(["client", "--port", port, "--roads", str(file)]) == 0
        thread.join(30)
    assert "error" not in box, box.get("error")
    assert "drove 1 track(s), 5 steps" in capsys.readouterr().out  # its own 1 s, not 2 s
    with LogReader(tmp_path / "own.mcap") as reader:
        assert np.array_equal(reader.tracks()[0].centre, loop.points)
    # a bad file is one line, exit 2, before connecting
    for text, match in [("{", "not JSON"), ("[]", "expected a JSON object"),
                        ('{"tracks": []}', "'tracks' must be a non-empty")]:  # fmt: skip
        file.write_text(text)
        assert bridge_cli(["client", "--port", "1", "--roads", str(file)]) == 2
        assert match in capsys.readouterr().err
    assert bridge_cli(["client", "--roads", str(tmp_path / "none.json")]) == 2
    assert "cannot read it" in capsys.readouterr().err


def test_a_simulator_sending_a_broken_jpeg_is_dropped_and_the_next_one_served(tmp_path):
    """The server does not trust its peer's JPEG: a truncated frame mid-drive is ERROR
    bad_message, that client is dropped, and the next simulator drives the log."""
    jpeg_cfg = load_config(overrides=TINY)
    road = _loop_road()
    frames = _jpegs(11)
    frames[2] = frames[2][: len(frames[2]) // 2]  # cut mid-stream: no EOI
    out = tmp_path / "drive.mcap"
    with BridgeServer(timeout_s=10) as server:
        thread, box = _serve(server, jpeg_cfg, DriveJob("bc", 0), out)
        with pytest.raises(RemoteError) as err:
            _scripted_loop_sim(server.address, road, 2.0, frames, {})
        assert err.value.code == "bad_message" and "EOI" in str(err.value)
        report = ReferenceSimulator(jpeg_cfg, frame_format="jpeg", roads=[(road, 2.0)]).run(
            *server.address, timeout_s=30
        )
        thread.join(30)
    assert "error" not in box, box.get("error")
    assert [d.code for d in server.dropped] == ["bad_message"]
    assert report.steps == 10 and not (tmp_path / "drive.mcap.partial").exists()
    with LogReader(out) as reader:
        assert reader.steps_frame().height == 10 and reader.tracks()[0].track_id == "loop-A"
