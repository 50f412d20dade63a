"""The toolkit's end of the bridge: a server that accepts simulators one at a time, and the
remote world, expert and rule tap that let ``run_drive`` drive through the socket.

    server = BridgeServer()                      # 127.0.0.1, a free port; .address
    summary = server.drive(cfg, job, "drive.mcap")

``drive`` accepts clients one at a time until one completes the drive; each connection is a
:class:`BridgeConnection`, a session ``WorldFactory`` that yields one :class:`RemoteWorld`
per track, so ``run_drive`` writes the same MCAP log as with the built-in simulator. The
tracks are the toolkit's plan, or the simulator's own roads when it sent them (ROADS,
protocol 1.1: ``own_tracks``). A remote world passes a JPEG frame to the log as it came
(``encoded_frame``) and decodes it only when the novice needs its pixels. A client that
sends a malformed, oversized or late message gets an ERROR reply and is dropped (a
half-written log stays ``.partial`` and is rewritten by the next client); the server goes
on accepting.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import socket
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

import numpy as np

from rgdagger import __version__
from rgdagger.collect.bridge.images import decode_image
from rgdagger.collect.bridge.messages import (
    Bye,
    Command,
    Hello,
    ObservationMsg,
    Roads,
    TrackRequest,
    TrackStart,
    Welcome,
)
from rgdagger.collect.bridge.protocol import (
    DEFAULT_MAX_MESSAGE_BYTES,
    PROTOCOL_VERSION,
    BridgeError,
    BridgeTimeout,
    MsgType,
    ProtocolError,
)
from rgdagger.collect.bridge.transport import (
    DEFAULT_HOST,
    DEFAULT_TIMEOUT_S,
    MessageStream,
    error_reply,
)
from rgdagger.collect.camera import Camera
from rgdagger.collect.experts import ExpertView
from rgdagger.collect.geometry import Projection, TrackGeometry
from rgdagger.collect.rollout import DriveSummary
from rgdagger.collect.rule_types import Decision, Rule, RuleContext, UniformSource, WrappedRule
from rgdagger.collect.session import DriveJob, LiveObserver, run_drive
from rgdagger.collect.signals import Signals, lane_span_m, signal_lane, signal_orient
from rgdagger.collect.sim import Observation, StepOutcome
from rgdagger.collect.world import generic_network_input
from rgdagger.config import Config
from rgdagger.config.collect import SignalsConfig
from rgdagger.datasets.track import Track, TrackKind

log = logging.getLogger("rgdagger.bridge")

T = TypeVar("T")


class ControlTap(WrappedRule):
    """Wraps a decision rule to report each decision (who controls) to a callback."""

    def __init__(self, rule: Rule, on_decision: Callable[[Decision], None]) -> None:
        super().__init__(rule)
        self._on_decision = on_decision

    def decide(
        self, ctx: RuleContext, query_expert: Callable[[], float], rng: UniformSource
    ) -> Decision:
        decision = self.rule.decide(ctx, query_expert, rng)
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
        return self._frame  # type: ignore[return-value]  # set by the decode above

    def network_input(self, frame: np.ndarray) -> np.ndarray:
        return generic_network_input(frame)

    def encoded_frame(self) -> bytes | None:
        """The simulator's JPEG as it came (checked when it was received: SOI/EOI, declared
        size, size limit), to be logged without a decode; None for an rgb or png frame."""
        obs = self._current()
        if obs.image is None or obs.image.format != "jpeg":
            return None
        return obs.payload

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
            reason,  # type: ignore[arg-type]  # one of the StepOutcome reasons, as sent
        )

    def expert_view(self) -> ExpertView:
        obs = self._current()
        assert self._projection is not None  # _current() has posed the car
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
            assert computed is not None  # no road sent: projected above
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


class BridgeConnection:
    """One accepted simulator, after the handshake: worlds, expert and rule tap for
    ``run_drive``."""

    def __init__(
        self, stream: MessageStream, hello: Hello, peer: str, roads: Roads | None = None
    ) -> None:
        self.stream = stream
        self.hello = hello
        self.peer = peer
        self.current: ObservationMsg | None = None
        """The latest observation received."""
        self.controller: str | None = None
        """Who controls the step being decided (from the tapped rule), sent with commands."""
        self.expert: RemoteExpert | None = RemoteExpert(self) if hello.sends_expert else None
        """The simulator's expert when it sends one (HELLO expert=true), else None."""
        self.roads: Roads | None = roads
        """The simulator's own roads (HELLO roads=true, then ROADS), else None."""

    def wrap_rule(self, rule: Rule) -> Rule:
        """``rule``, reporting who controls each step (a ``run_drive`` rule_wrapper)."""
        return ControlTap(rule, self._on_decision)

    def _on_decision(self, decision: Decision) -> None:
        self.controller = decision.controller

    def own_tracks(self, kind: TrackKind, seconds: float) -> list[tuple[Track, float]] | None:
        """The simulator's own roads (``OwnTracks``: ``run_drive`` drives and logs these),
        each with its seconds or ``seconds``; None when it drives the toolkit's plan."""
        if self.roads is None:
            return None
        return [(t, seconds if s is None else s) for t, s in self.roads.tracks]

    def __call__(
        self, cfg: Config, tracks: list[tuple[Track, float]], camera: Camera | None = None
    ) -> Iterator[RemoteWorld]:
        """A session ``WorldFactory`` (the connection itself: with :meth:`own_tracks`)."""
        return self.worlds(cfg, tracks, camera)

    def worlds(
        self, cfg: Config, tracks: list[tuple[Track, float]], camera: Camera | None = None
    ) -> Iterator[RemoteWorld]:
        """A session ``WorldFactory``: asks the simulator for each planned track in turn. A
        road the simulator reports in TRACK is the one driven and logged; it keeps the
        drive's kind (base, train or test)."""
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
            road = start.track or track
            if road.kind != track.kind:
                road = dataclasses.replace(road, kind=track.kind)
            yield RemoteWorld(self, index, road, seconds, cfg.sim.dt, cfg.signals)

    def drive(
        self, cfg: Config, job: DriveJob, out: str | Path, *, progress: bool = False,
        live: LiveObserver | None = None,
    ) -> DriveSummary:  # fmt: skip
        """``run_drive`` over this connection (``live``: watched as it goes, ``--rerun``);
        says BYE with the summary when done."""
        summary = run_drive(
            cfg,
            job,
            out,
            progress=progress,
            worlds=self,
            expert=self.expert,
            rule_wrapper=self.wrap_rule,
            live=live,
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
                roads = Roads.from_message(stream.recv()) if hello.own_roads else None
            except BridgeError as exc:
                self._drop(stream, exc)
                continue
            log.info(
                "simulator %s connected (%s%s)", peer, hello.simulator or "unnamed",
                "" if roads is None else f", {len(roads.tracks)} road(s) of its own",
            )  # fmt: skip
            return BridgeConnection(stream, hello, peer, roads)

    def _drop(self, stream: MessageStream, exc: BaseException) -> None:
        reply = error_reply(exc)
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
                reply = error_reply(exc)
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
        live: LiveObserver | None = None,
    ) -> DriveSummary:
        """Drive ``job`` with the next simulator that completes it; the log goes to ``out``.
        ``live`` watches each client's drive (a new recording per client)."""
        return self.serve(
            lambda conn: conn.drive(cfg, job, out, progress=progress, live=live),
            accept_timeout_s=accept_timeout_s,
        )

    def close(self) -> None:
        self._closed = True
        self._sock.close()

    def __enter__(self) -> BridgeServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
