"""The TCP bridge: an outside simulator drives the unchanged collection loop over a socket.

The thesis's simulator (VBS3) computed the RG-DAgger signals itself and sent them to the
Python side over TCP (section 3.1). Here the toolkit is the server and the simulator the
client; the protocol (framing, message types, fields, versioning) is documented in
:mod:`rgdagger.collect.bridge_protocol`.

Toolkit side::

    server = BridgeServer()                      # 127.0.0.1, a free port; .address
    summary = server.drive(cfg, job, "drive.mcap")

``drive`` accepts clients one at a time until one completes the drive; each connection is a
:class:`BridgeConnection` whose ``worlds`` (a session ``WorldFactory``) yields one
:class:`RemoteWorld` per planned track, so ``run_drive`` writes the same MCAP log as with the
built-in simulator. A client that sends a malformed, oversized or late message gets an ERROR
reply and is dropped (a half-written log stays ``.partial`` and is rewritten by the next
client); the server goes on accepting.

Simulator side: :class:`ReferenceSimulator` plays our own simulator (SimWorld + Camera)
through the socket, the reference for any outside simulator. Commands::

    python -m rgdagger.collect.bridge serve --config C.toml --algo rg --iteration 3 \\
        --novice runs/x/rg/iter_02/novice.safetensors --out drive.mcap [--port 7447]
    python -m rgdagger.collect.bridge client --config C.toml [--host 127.0.0.1] [--port 7447]
"""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import logging
import math
import socket
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, TypeVar

import numpy as np

from rgdagger import __version__
from rgdagger.cli import add_common_args, run_main
from rgdagger.collect.bridge_protocol import (
    DEFAULT_MAX_MESSAGE_BYTES,
    IMAGE_FORMATS,
    LENGTH_BYTES,
    PROTOCOL_VERSION,
    BridgeError,
    BridgeTimeout,
    Bye,
    Command,
    ErrorMsg,
    Hello,
    ImageInfo,
    Message,
    MsgType,
    ObservationMsg,
    PeerClosed,
    ProtocolError,
    RemoteError,
    RoadPose,
    TrackRequest,
    TrackStart,
    Welcome,
    decode_body,
    encode_message,
    encoded_image_size,
    read_length,
)
from rgdagger.collect.experts import ExpertView
from rgdagger.collect.geometry import Projection, TrackGeometry
from rgdagger.collect.signals import Signals, lane_span_m, signal_lane, signal_orient
from rgdagger.collect.sim import Observation, StepOutcome
from rgdagger.collect.track import Track
from rgdagger.collect.world import generic_network_input

if TYPE_CHECKING:
    from rgdagger.collect.camera import Camera
    from rgdagger.collect.config import SignalsConfig
    from rgdagger.collect.rollout import DriveSummary
    from rgdagger.collect.rules import Decision, Rule
    from rgdagger.collect.session import DriveJob
    from rgdagger.config import Config

log = logging.getLogger("rgdagger.bridge")

DEFAULT_HOST = "127.0.0.1"
"""The server binds to loopback unless told otherwise (the protocol has no authentication)."""
DEFAULT_PORT = 7447
"""Port of the command-line server and client."""
DEFAULT_TIMEOUT_S = 30.0
"""Server: seconds one client message may take to arrive (from when it is awaited)."""
DEFAULT_CLIENT_TIMEOUT_S = 120.0
"""Client: the toolkit may load a novice or open a log before it answers."""
LINGER_S = 0.5
"""After an ERROR reply, how long the closing side drains the peer's unread bytes (so the
reply is not lost to a TCP reset)."""

T = TypeVar("T")


# ============================================================================= stream


class MessageStream:
    """Framed messages over one connected socket, with a size limit and a deadline per
    message (a client trickling bytes cannot hold a read past ``timeout_s``)."""

    def __init__(
        self,
        sock: socket.socket,
        *,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        timeout_s: float | None = DEFAULT_TIMEOUT_S,
        peer: str = "peer",
    ) -> None:
        self.sock = sock
        self.max_message_bytes = int(max_message_bytes)
        self.timeout_s = timeout_s
        self.peer = peer
        self.closed = False
        if sock.family in (socket.AF_INET, socket.AF_INET6):  # one small message per step
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def send(self, msg: Message) -> None:
        """Send one message (BridgeTimeout / PeerClosed when the socket fails)."""
        data = encode_message(msg.type, msg.header, msg.payload)
        self.sock.settimeout(self.timeout_s)
        try:
            self.sock.sendall(data)
        except TimeoutError:
            raise BridgeTimeout(f"{self.peer}: sending {msg.type.name} timed out") from None
        except OSError as exc:
            raise PeerClosed(
                f"{self.peer}: connection lost sending {msg.type.name}: {exc}"
            ) from None

    def recv(self) -> Message:
        """The next message; an ERROR from the peer is raised as :class:`RemoteError`."""
        deadline = None if not self.timeout_s else time.monotonic() + self.timeout_s
        n = read_length(self._read(LENGTH_BYTES, deadline, first=True), self.max_message_bytes)
        msg = decode_body(self._read(n, deadline))
        if msg.type == MsgType.ERROR:
            raise ErrorMsg.from_message(msg).exception()
        return msg

    def _read(self, n: int, deadline: float | None, first: bool = False) -> memoryview:
        buf = memoryview(bytearray(n))
        got = 0
        while got < n:
            if deadline is not None:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    raise self._late()
                self.sock.settimeout(left)
            try:
                k = self.sock.recv_into(buf[got:])
            except TimeoutError:
                raise self._late() from None
            except OSError as exc:
                raise PeerClosed(f"{self.peer}: connection lost: {exc}") from None
            if k == 0:
                if first and got == 0:
                    raise PeerClosed(f"{self.peer} closed the connection")
                raise ProtocolError(
                    "bad_length", f"{self.peer}: the stream ended inside a message ({got}/{n})"
                )
            got += k
        return buf

    def _late(self) -> BridgeTimeout:
        return BridgeTimeout(f"{self.peer}: no complete message within {self.timeout_s} s")

    def fail(self, code: str, message: str) -> None:
        """Reply ERROR (best effort) and close, draining the peer's unread bytes briefly."""
        if self.closed:
            return
        with contextlib.suppress(BridgeError):
            self.send(ErrorMsg(code, message).to_message())
        self.close(linger=True)

    def close(self, linger: bool = False) -> None:
        """Close the socket (``linger``: half-close first and drain for up to LINGER_S)."""
        if self.closed:
            return
        self.closed = True
        if linger:
            try:
                self.sock.shutdown(socket.SHUT_WR)
                end = time.monotonic() + LINGER_S
                drained = 0
                while drained < 4 * self.max_message_bytes:
                    left = end - time.monotonic()
                    if left <= 0:
                        break
                    self.sock.settimeout(left)
                    chunk = self.sock.recv(65536)
                    if not chunk:
                        break
                    drained += len(chunk)
            except OSError:
                pass
        self.sock.close()


def _reply_code(exc: BaseException) -> tuple[str, str] | None:
    """The ERROR to send for ``exc`` (None: the peer is gone or sent the error itself)."""
    if isinstance(exc, (PeerClosed, RemoteError)):
        return None
    if isinstance(exc, BridgeError):
        return exc.code, str(exc)
    return "internal", f"the toolkit failed: {type(exc).__name__}: {exc}"


# ======================================================================= toolkit side


class ControlTap:
    """Wraps a decision rule to report each decision (who controls) to a callback."""

    def __init__(self, rule: Rule, on_decision: Callable[[Decision], None]) -> None:
        self._rule = rule
        self._on_decision = on_decision

    def __getattr__(self, name: str):
        return getattr(self._rule, name)

    def decide(self, ctx, query_expert, rng):
        decision = self._rule.decide(ctx, query_expert, rng)
        self._on_decision(decision)
        return decision


class RemoteExpert:
    """The simulator's own expert (a joystick, a human, an AI): the action it sent with the
    current observation."""

    def __init__(self, connection: BridgeConnection) -> None:
        self.connection = connection

    def reset(self, track: Track, rng: np.random.Generator) -> None:
        """Nothing to reset: the simulator keeps its expert's state."""

    def act(self, view: ExpertView, in_control: bool) -> float:
        obs = self.connection.current
        if obs is None or obs.expert_steer is None:
            raise ProtocolError(
                "bad_message",
                "the simulator announced expert actions (HELLO expert=true) but the "
                "observation has no expert_steer",
            )
        return obs.expert_steer


class RemoteWorld:
    """One track driven by the simulator at the other end of a :class:`BridgeConnection`.

    Implements the World protocol: ``render`` is the frame the simulator sent, ``step``
    sends the command and waits for the next observation, ``expert_view`` is built from the
    received state (signals or road pose the simulator left out are computed from the road).
    """

    def __init__(
        self,
        connection: BridgeConnection,
        track_index: int,
        track: Track,
        seconds: float,
        dt: float,
        signals: SignalsConfig,
    ) -> None:
        self.connection = connection
        self.track_index = track_index
        self.track = track
        self.geometry = TrackGeometry(track)
        self.signals_cfg = signals
        self._lane_span = lane_span_m(track.width, signals)
        self._max_steps = math.ceil(seconds / dt - 1e-9)
        self._obs: ObservationMsg | None = None
        self._projection: Projection | None = None
        self._frame: np.ndarray | None = None
        self._frame_step = -1
        self._applied = 0.0
        self._done = False

    # -- World protocol
    def reset(self) -> Observation:
        obs = self._receive(0)
        if obs.done:
            raise ProtocolError("bad_message", "the first observation of a track is done")
        proj, sig = self._pose(obs)
        self._applied = 0.0 if obs.steer is None else obs.steer
        return Observation(obs.state, proj, sig, obs.time, 0)

    def render(self) -> np.ndarray:
        obs = self._current()
        if self._frame_step != obs.step:
            self._frame = decode_image(obs.image, obs.payload, self._frame)
            self._frame_step = obs.step
        return self._frame  # type: ignore[return-value]

    def network_input(self, frame: np.ndarray) -> np.ndarray:
        return generic_network_input(frame)

    def step(self, steer: float) -> StepOutcome:
        obs = self._current()
        if self._done:
            raise RuntimeError(f"track {self.track.track_id} is done")
        cmd = Command(self.track_index, obs.step, float(steer), self.connection.controller)
        self.connection.stream.send(cmd.to_message())
        new = self._receive(obs.step + 1)
        proj, sig = self._pose(new)
        self._applied = float(steer) if new.steer is None else new.steer
        by_time = new.step >= self._max_steps
        self._done = new.done or by_time
        reason = new.done_reason if new.done else "time" if by_time else None
        fall_proj = None
        if new.fall_state is not None:
            fs = new.fall_state
            fall_proj = self.geometry.project(fs.x, fs.y, proj.index, fs.yaw)
        return StepOutcome(
            new.state,
            proj,
            sig,
            new.fall,
            self._done,
            new.time,
            new.step,
            self._applied,
            new.fall_state,
            fall_proj,
            reason,  # type: ignore[arg-type]
        )

    def expert_view(self) -> ExpertView:
        obs = self._current()
        return ExpertView(
            self.track, self.geometry, obs.state, self._projection, obs.time, self._applied
        )

    # -- internals
    def _current(self) -> ObservationMsg:
        if self._obs is None:
            raise RuntimeError("call reset() first")
        return self._obs

    def _receive(self, step: int) -> ObservationMsg:
        msg = self.connection.stream.recv()
        if msg.type == MsgType.BYE:
            raise ProtocolError(
                "unexpected_message",
                f"the simulator ended the session ({Bye.from_message(msg).reason}) during "
                f"track {self.track_index} ({self.track.track_id})",
            )
        obs = ObservationMsg.from_message(msg)
        if obs.track_index != self.track_index or obs.step != step:
            raise ProtocolError(
                "bad_message",
                f"OBSERVATION for track {obs.track_index} step {obs.step}, expected track "
                f"{self.track_index} step {step}",
            )
        if self.connection.expert is not None and obs.expert_steer is None and not obs.done:
            raise ProtocolError(
                "bad_message",
                f"OBSERVATION step {step} has no expert_steer (HELLO announced expert=true)",
            )
        self._obs = obs
        self.connection.current = obs
        return obs

    def _pose(self, obs: ObservationMsg) -> tuple[Projection, Signals]:
        """The car relative to the road and its signals: as sent, the rest computed."""
        sent, st = obs.signals, obs.state
        raw = ("boundary_distance", "lateral_offset", "heading_error")
        computed = None
        if obs.road is None or any(k not in sent for k in raw):
            hint = None if self._projection is None else self._projection.index
            computed = self.geometry.project(st.x, st.y, hint, st.yaw)
        if obs.road is not None:
            index, s, road_heading = obs.road.index, obs.road.s, obs.road.road_heading
        else:
            index, s, road_heading = computed.index, computed.s, computed.road_heading
        bd = sent.get("boundary_distance", computed.boundary_distance if computed else 0.0)
        lateral = sent.get("lateral_offset", computed.lateral if computed else 0.0)
        herr = sent.get("heading_error", computed.heading_error if computed else 0.0)
        cfg = self.signals_cfg
        lane = sent.get("signal_lane")
        if lane is None:
            lane = signal_lane(bd, self._lane_span, cfg.lane_probs)
        orient = sent.get("signal_orient")
        if orient is None:
            orient = signal_orient(herr, cfg.orient_edges_deg, cfg.orient_probs)
        self._projection = Projection(index, s, lateral, road_heading, herr, bd)
        return self._projection, Signals(bd, lateral, herr, lane, orient)


def decode_image(info: ImageInfo | None, payload: bytes, out: np.ndarray | None = None):
    """The RGB uint8 (H, W, 3) frame of an observation (into ``out`` when it fits)."""
    if info is None:
        raise ProtocolError("bad_message", "the observation carries no camera frame")
    shape = (info.height, info.width, 3)
    if info.format == "rgb":
        if out is None or out.shape != shape:
            out = np.empty(shape, np.uint8)
        out[...] = np.frombuffer(payload, np.uint8).reshape(shape)
        return out
    from rgdagger.datasets.imagecodec import decode_frame, sniff_format

    found = sniff_format(payload)
    if found != info.format:
        raise ProtocolError(
            "bad_message", f"image says {info.format}, the payload is {found or 'neither'}"
        )
    size = encoded_image_size(payload)
    if size != (info.width, info.height):  # checked before decoding: no decompression bombs
        raise ProtocolError(
            "bad_message",
            f"image says {info.width}x{info.height}, the {info.format} data is "
            f"{'unreadable' if size is None else '{}x{}'.format(*size)}",
        )
    try:
        frame = decode_frame(payload)
    except ValueError as exc:
        raise ProtocolError("bad_message", f"camera frame: {exc}") from None
    if frame.shape != shape:
        raise ProtocolError(
            "bad_message",
            f"image says {info.width}x{info.height}, the frame is "
            f"{frame.shape[1]}x{frame.shape[0]}",
        )
    if out is None or out.shape != shape:
        return frame
    out[...] = frame
    return out


class BridgeConnection:
    """One accepted simulator, after the handshake: worlds, expert and rule tap for
    ``run_drive``."""

    def __init__(self, stream: MessageStream, hello: Hello, peer: str) -> None:
        self.stream = stream
        self.hello = hello
        self.peer = peer
        self.current: ObservationMsg | None = None
        """The latest observation received."""
        self.controller: str | None = None
        """Who controls the step being decided (from the tapped rule), sent with commands."""
        self.expert: RemoteExpert | None = RemoteExpert(self) if hello.sends_expert else None
        """The simulator's expert when it sends one (HELLO expert=true), else None."""

    def wrap_rule(self, rule: Rule) -> Rule:
        """``rule``, reporting who controls each step (a ``run_drive`` rule_wrapper)."""
        return ControlTap(rule, self._on_decision)  # type: ignore[return-value]

    def _on_decision(self, decision: Decision) -> None:
        self.controller = decision.controller

    def worlds(
        self, cfg: Config, tracks: list[tuple[Track, float]], camera: Camera | None = None
    ) -> Iterator[RemoteWorld]:
        """A session ``WorldFactory``: asks the simulator for each planned track in turn."""
        for index, (track, seconds) in enumerate(tracks):
            self.stream.send(TrackRequest(index, track, seconds, cfg.sim.dt).to_message())
            msg = self.stream.recv()
            start = TrackStart.from_message(msg)
            if start.track_index != index or start.track_id != track.track_id:
                raise ProtocolError(
                    "track_mismatch",
                    f"the simulator started track {start.track_index} {start.track_id!r}, "
                    f"the toolkit asked for track {index} {track.track_id!r}",
                )
            yield RemoteWorld(self, index, start.track or track, seconds, cfg.sim.dt, cfg.signals)

    def drive(
        self, cfg: Config, job: DriveJob, out: str | Path, *, progress: bool = False
    ) -> DriveSummary:
        """``run_drive`` over this connection; says BYE with the summary when done."""
        from rgdagger.collect.session import run_drive

        summary = run_drive(
            cfg,
            job,
            out,
            progress=progress,
            worlds=self.worlds,
            expert=self.expert,
            rule_wrapper=self.wrap_rule,
        )
        self.bye(
            {
                "steps": summary.steps,
                "falls": summary.falls,
                "t_full": summary.t_full,
                "t_limited": summary.t_limited,
                "switches": summary.switches,
            }
        )
        return summary

    def bye(self, summary: dict | None = None) -> None:
        """End the session normally and close."""
        if not self.stream.closed:
            self.stream.send(Bye("complete", summary or {}).to_message())
            self.stream.close(linger=True)

    def close(self) -> None:
        self.stream.close()


@dataclass(frozen=True)
class DroppedClient:
    """A client the server dropped, and why."""

    peer: str
    code: str
    message: str


class BridgeServer:
    """The toolkit's end of the bridge: listens, does the handshake, serves one client at a
    time and survives bad ones (ERROR reply, close, accept the next)."""

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = 0,
        *,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        backlog: int = 8,
    ) -> None:
        if not (isinstance(max_message_bytes, int) and max_message_bytes >= 1024):
            raise ValueError(
                f"max_message_bytes must be an integer >= 1024, got {max_message_bytes!r}"
            )
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"timeout_s must be a positive number of seconds, got {timeout_s!r}")
        self.max_message_bytes = max_message_bytes
        self.timeout_s = float(timeout_s)
        self.dropped: list[DroppedClient] = []
        """Every client dropped so far (the log also says so)."""
        try:
            self._sock = socket.create_server((host, port), backlog=backlog)
        except OSError as exc:
            raise BridgeError("internal", f"cannot listen on {host}:{port}: {exc}") from None
        self._closed = False

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the server listens on."""
        host, port = self._sock.getsockname()[:2]
        return host, port

    def accept(self, timeout_s: float | None = None) -> BridgeConnection:
        """The next client that completes the handshake; clients that fail it are dropped.
        BridgeTimeout when none arrives within ``timeout_s`` (None: wait for ever)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            if self._closed:
                raise BridgeError("internal", "the server is closed")
            wait = 0.25 if deadline is None else min(0.25, deadline - time.monotonic())
            if wait <= 0:
                raise BridgeTimeout(f"no simulator connected within {timeout_s} s")
            self._sock.settimeout(wait)
            try:
                sock, addr = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                if self._closed:
                    raise BridgeError("internal", "the server is closed") from None
                raise
            peer = f"{addr[0]}:{addr[1]}"
            stream = MessageStream(
                sock,
                max_message_bytes=self.max_message_bytes,
                timeout_s=self.timeout_s,
                peer=f"simulator {peer}",
            )
            try:
                hello = Hello.from_message(stream.recv())
                stream.send(
                    Welcome(
                        PROTOCOL_VERSION,
                        f"rgdagger/{__version__}",
                        self.max_message_bytes,
                        self.timeout_s,
                    ).to_message()
                )
            except BridgeError as exc:
                self._drop(stream, exc)
                continue
            log.info("simulator %s connected (%s)", peer, hello.simulator or "unnamed")
            return BridgeConnection(stream, hello, peer)

    def _drop(self, stream: MessageStream, exc: BaseException) -> None:
        reply = _reply_code(exc)
        code = reply[0] if reply else getattr(exc, "code", "closed")
        self.dropped.append(DroppedClient(stream.peer, code, str(exc)))
        log.warning("dropped %s: %s", stream.peer, exc)
        if reply is None:
            stream.close()
        else:
            stream.fail(*reply)

    def serve(
        self, handler: Callable[[BridgeConnection], T], *, accept_timeout_s: float | None = None
    ) -> T:
        """Accept clients until ``handler`` completes on one; returns its result. A client
        that breaks the protocol, times out or leaves is dropped and the next one served;
        any other exception gets an ERROR reply to the client and propagates."""
        while True:
            conn = self.accept(accept_timeout_s)
            try:
                result = handler(conn)
            except BridgeError as exc:
                self._drop(conn.stream, exc)
                continue
            except BaseException as exc:
                reply = _reply_code(exc)
                if reply is not None:
                    conn.stream.fail(*reply)
                raise
            conn.close()
            return result

    def drive(
        self,
        cfg: Config,
        job: DriveJob,
        out: str | Path,
        *,
        progress: bool = False,
        accept_timeout_s: float | None = None,
    ) -> DriveSummary:
        """Drive ``job`` with the next simulator that completes it; the log goes to ``out``."""
        return self.serve(
            lambda conn: conn.drive(cfg, job, out, progress=progress),
            accept_timeout_s=accept_timeout_s,
        )

    def close(self) -> None:
        self._closed = True
        self._sock.close()

    def __enter__(self) -> BridgeServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ===================================================================== simulator side


@dataclass
class ClientReport:
    """What a reference client drove."""

    tracks: int = 0
    steps: int = 0
    falls: int = 0
    bye: Bye | None = None
    track_ids: list[str] = field(default_factory=list)


class ReferenceSimulator:
    """Our simulator (SimWorld + Camera) as the simulator end of the bridge.

    It drives the road each TRACK_REQUEST describes, reports it back in TRACK, and sends one
    OBSERVATION per step with the frame (``frame_format``: raw rgb, the default, and png are
    lossless, so the novice sees the same pixels as in-process; rgb is the fastest on a
    local socket, jpeg the smallest), state, signals and road pose. With
    ``send_expert`` it runs the config's expert itself and sends its action every step (as a
    simulator with its own joystick would); its ``in_control`` is whether the expert drove
    the previous step.
    """

    def __init__(
        self,
        cfg: Config,
        *,
        frame_format: str = "rgb",
        send_expert: bool = False,
        name: str = "rgdagger-reference",
    ) -> None:
        if frame_format not in IMAGE_FORMATS:
            raise ValueError(f"frame format must be one of {IMAGE_FORMATS}, got {frame_format!r}")
        from rgdagger.collect.camera import Camera
        from rgdagger.collect.experts import make_expert

        self.cfg = cfg
        self.frame_format = frame_format
        self.send_expert = send_expert
        self.name = name
        self.camera = Camera(cfg.camera)
        self.expert = make_expert(cfg.expert, cfg.sim) if send_expert else None
        self._encoder = None
        if frame_format != "rgb":
            from rgdagger.datasets.imagecodec import FrameEncoder

            # on the wire speed beats size: the fastest PNG level
            self._encoder = FrameEncoder(frame_format, cfg.log.jpeg_quality, png_compression=1)

    def run(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        timeout_s: float = DEFAULT_CLIENT_TIMEOUT_S,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ) -> ClientReport:
        """Connect, drive every track the toolkit asks for, return at its BYE."""
        try:
            sock = socket.create_connection((host, port), timeout=timeout_s)
        except OSError as exc:
            raise BridgeError(
                "closed", f"cannot connect to the toolkit at {host}:{port}: {exc}"
            ) from None
        stream = MessageStream(
            sock,
            max_message_bytes=max_message_bytes,
            timeout_s=timeout_s,
            peer=f"toolkit {host}:{port}",
        )
        try:
            return self._session(stream)
        except BaseException as exc:
            reply = _reply_code(exc)
            if reply is not None:
                stream.fail(*reply)
            raise
        finally:
            stream.close()

    def _session(self, stream: MessageStream) -> ClientReport:
        from rgdagger.collect.world import SimWorld

        cfg = self.cfg
        stream.send(Hello(PROTOCOL_VERSION, self.name, self.send_expert).to_message())
        Welcome.from_message(stream.recv())
        report = ClientReport()
        world: SimWorld | None = None
        index = step = -1
        done = True
        controller: str | None = None
        expert_rng = np.random.default_rng(cfg.seed)
        while True:
            msg = stream.recv()
            if msg.type == MsgType.BYE:
                report.bye = Bye.from_message(msg)
                return report
            if msg.type == MsgType.TRACK_REQUEST:
                req = TrackRequest.from_message(msg)
                if abs(req.dt - cfg.sim.dt) > 1e-12:
                    raise ProtocolError(
                        "bad_message",
                        f"the toolkit steps every {req.dt} s, this simulator's sim.dt is "
                        f"{cfg.sim.dt} s: give both sides the same config",
                    )
                world = SimWorld(req.track, cfg.sim, cfg.signals, self.camera, req.seconds)
                index, step, controller = req.track_index, 0, None
                stream.send(TrackStart(index, req.track.track_id, req.track).to_message())
                world.reset()
                if self.expert is not None:
                    self.expert.reset(req.track, expert_rng)
                stream.send(self._observation(world, index, False, False, 0.0, None, None))
                done = False
                report.tracks += 1
                report.track_ids.append(req.track.track_id)
                continue
            cmd = Command.from_message(msg)
            if world is None or done or cmd.track_index != index or cmd.step != step:
                raise ProtocolError(
                    "unexpected_message",
                    f"COMMAND for track {cmd.track_index} step {cmd.step}, but the simulator "
                    f"is {'done' if done else f'at track {index} step {step}'}",
                )
            controller = cmd.controller
            out = world.step(cmd.steer)
            step, done = out.step_index, out.done
            report.steps += 1
            report.falls += out.fall
            stream.send(
                self._observation(
                    world,
                    index,
                    out.fall,
                    done,
                    out.steer,
                    out.fall_state,
                    out.done_reason,
                    controller,
                )
            )

    def _observation(
        self, world, index, fall, done, steer, fall_state, reason, controller=None
    ) -> Message:
        sim = world.sim
        st, proj, sig = sim.state, sim.projection, sim.signals
        image, payload = None, b""
        if not done:
            frame = world.render()
            payload = frame.tobytes() if self._encoder is None else self._encoder.encode(frame)
            image = ImageInfo(self.frame_format, frame.shape[1], frame.shape[0])
        expert_steer = None
        if self.expert is not None and not done:
            expert_steer = float(self.expert.act(world.expert_view(), controller == "expert"))
        return ObservationMsg(
            track_index=index,
            step=sim.step_index,
            time=sim.time,
            state=st,
            fall=bool(fall),
            done=bool(done),
            signals={
                "boundary_distance": sig.boundary_distance,
                "lateral_offset": sig.lateral_offset,
                "heading_error": sig.heading_error,
                "signal_lane": sig.signal_lane,
                "signal_orient": sig.signal_orient,
            },
            road=RoadPose(proj.s, proj.index, proj.road_heading),
            expert_steer=expert_steer,
            steer=float(steer),
            fall_state=fall_state,
            done_reason=reason,
            image=image,
            payload=payload,
        ).to_message()


# =========================================================================== commands


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _check_job(job: DriveJob) -> None:
    """The novice a job needs is given and exists (run_drive checks again, later)."""
    from rgdagger.errors import CheckpointError, ConfigError

    if job.novice is None and (job.kind == "test" or job.iteration >= 1):
        what = "a test drive" if job.kind == "test" else f"iteration {job.iteration}"
        raise ConfigError(f"{what} needs a novice: pass --novice CHECKPOINT")
    if job.novice is not None and not Path(job.novice).exists():
        raise CheckpointError(f"{job.novice}: novice checkpoint not found")


def build_parser() -> argparse.ArgumentParser:
    """``serve`` (the toolkit end, writes the log) and ``client`` (the reference simulator)."""
    from rgdagger.collect.rules import RULES

    parser = argparse.ArgumentParser(
        prog="python -m rgdagger.collect.bridge",
        description="The TCP bridge between the toolkit and a simulator "
        f"(protocol {PROTOCOL_VERSION}, see rgdagger.collect.bridge_protocol).",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    serve = sub.add_parser("serve", help="toolkit end: drive one iteration over the socket")
    serve.add_argument(
        "--algo",
        default="bc",
        metavar="NAME",
        help=f"decision rule: {', '.join(RULES)} (default bc)",
    )
    serve.add_argument(
        "--iteration",
        type=int,
        required=True,
        metavar="N",
        help="DAgger iteration: 0 = base track, expert only",
    )
    serve.add_argument(
        "--novice",
        type=Path,
        default=None,
        metavar="CKPT",
        help="the previous iteration's novice (.safetensors + .json card)",
    )
    serve.add_argument(
        "--kind",
        choices=["train", "test"],
        default="train",
        help="a collection (train) or a held-out test drive (test)",
    )
    serve.add_argument(
        "--out",
        type=Path,
        required=True,
        metavar="FILE.mcap",
        help="the log to write (FILE.mcap.partial until complete)",
    )
    serve.add_argument(
        "--bind",
        default=DEFAULT_HOST,
        metavar="HOST",
        help=f"address to listen on (default {DEFAULT_HOST}; the protocol has "
        "no authentication, so open it wider only on a trusted network)",
    )
    serve.add_argument(
        "--port",
        type=int,
        default=DEFAULT_PORT,
        help=f"port to listen on (default {DEFAULT_PORT}; 0 picks a free one)",
    )
    serve.add_argument(
        "--timeout",
        type=float,
        default=DEFAULT_TIMEOUT_S,
        metavar="S",
        help="seconds a simulator message may take before it is dropped",
    )
    serve.add_argument(
        "--accept-timeout",
        type=float,
        default=None,
        metavar="S",
        help="give up when no simulator completes the drive within S seconds",
    )
    serve.add_argument(
        "--max-message-mib",
        type=float,
        default=DEFAULT_MAX_MESSAGE_BYTES / 2**20,
        metavar="MIB",
        help="largest message accepted",
    )
    serve.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_common_args(serve)
    client = sub.add_parser("client", help="the reference simulator: our simulator over TCP")
    client.add_argument("--host", default=DEFAULT_HOST, help="the toolkit's address")
    client.add_argument("--port", type=int, default=DEFAULT_PORT, help="the toolkit's port")
    client.add_argument(
        "--frame-format",
        choices=IMAGE_FORMATS,
        default="rgb",
        help="camera frame encoding on the wire: rgb (raw, lossless, fastest; default), "
        "png (lossless), jpeg (smallest, lossy: the novice then sees other pixels)",
    )
    client.add_argument(
        "--send-expert",
        action="store_true",
        help="run the config's expert here and send its action every step",
    )
    client.add_argument(
        "--timeout",
        type=float,
        default=DEFAULT_CLIENT_TIMEOUT_S,
        metavar="S",
        help="seconds to wait for the toolkit's next message",
    )
    add_common_args(client)
    return parser


def bridge_main(argv: Sequence[str] | None = None) -> int:
    """Parse and run ``serve`` or ``client``."""
    args = build_parser().parse_args(argv)
    from rgdagger.config import load_config
    from rgdagger.errors import ConfigError

    cfg = load_config(args.config, args.overrides)
    if args.timeout is not None and not args.timeout > 0:
        raise ConfigError(f"--timeout must be positive, got {args.timeout}")
    if args.command == "client":
        client = ReferenceSimulator(
            cfg, frame_format=args.frame_format, send_expert=args.send_expert
        )
        report = client.run(args.host, args.port, timeout_s=args.timeout)
        print(
            f"drove {report.tracks} track(s), {report.steps} steps, {report.falls} falls; "
            f"toolkit said bye ({report.bye.reason if report.bye else '-'})"
        )
        return 0
    from rgdagger.collect.rules import make_rule
    from rgdagger.collect.session import DriveJob

    make_rule(args.algo, cfg.rules)  # an unknown name fails before anyone connects
    if args.max_message_mib * 2**20 < 1024:
        raise ConfigError(f"--max-message-mib must be at least 0.001, got {args.max_message_mib}")
    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port must be in 0..65535, got {args.port}")
    job = DriveJob(args.algo, args.iteration, args.kind, args.novice)
    _check_job(job)  # before anyone connects, not after
    if not _is_loopback(args.bind):
        log.warning(
            "listening on %s: any host that reaches it can drive (no authentication)", args.bind
        )
    with BridgeServer(
        args.bind,
        args.port,
        max_message_bytes=int(args.max_message_mib * 2**20),
        timeout_s=args.timeout,
    ) as server:
        host, port = server.address
        print(f"listening on {host}:{port} (protocol {PROTOCOL_VERSION})", flush=True)
        progress = not args.no_progress and sys.stderr.isatty()
        summary = server.drive(
            cfg, job, args.out, progress=progress, accept_timeout_s=args.accept_timeout
        )
    print(f"{args.out}: {summary.line()}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: user errors as one line, tracebacks only with --debug."""
    return run_main(bridge_main, argv)


if __name__ == "__main__":
    sys.exit(main())
