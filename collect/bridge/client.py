"""The simulator's end of the bridge: :class:`ReferenceSimulator` drives our simulator
(SimWorld + Camera) through the socket, the reference for any outside simulator."""

from __future__ import annotations

import socket
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from rgdagger.collect.bridge.messages import (
    Bye,
    Command,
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
    DEFAULT_MAX_MESSAGE_BYTES,
    IMAGE_FORMATS,
    OWN_ROADS_MINOR,
    PROTOCOL_VERSION,
    BridgeError,
    Message,
    MsgType,
    ProtocolError,
    parse_version,
)
from rgdagger.collect.bridge.transport import (
    DEFAULT_CLIENT_TIMEOUT_S,
    DEFAULT_HOST,
    DEFAULT_PORT,
    MessageStream,
    error_reply,
)
from rgdagger.collect.camera import Camera
from rgdagger.collect.experts import make_expert
from rgdagger.collect.world import SimWorld
from rgdagger.config import Config
from rgdagger.datasets.imagecodec import FrameEncoder
from rgdagger.datasets.track import Track


@dataclass
class ClientReport:
    """What a reference client drove."""

    tracks: int = 0
    steps: int = 0
    falls: int = 0
    bye: Bye | None = None
    track_ids: list[str] = field(default_factory=list)


@dataclass
class _Drive:
    """The track the reference simulator is driving: its world, index and step."""

    world: SimWorld
    index: int
    step: int = 0
    done: bool = False


class ReferenceSimulator:
    """Our simulator (SimWorld + Camera) as the simulator end of the bridge.

    It drives the road each TRACK_REQUEST describes, reports it back in TRACK, and sends one
    OBSERVATION per step with the frame (``frame_format``: raw rgb, the default, and png are
    lossless, so the novice sees the same pixels as in-process; rgb is the fastest on a
    local socket, jpeg the smallest), state, signals and road pose. With
    ``send_expert`` it runs the config's expert itself and sends its action every step (as a
    simulator with its own joystick would); its ``in_control`` is whether the expert drove
    the previous step. With ``roads`` ((road, seconds) pairs or bare roads: the toolkit's
    drive time) it drives roads of its own: it lists them in ROADS (protocol 1.1) and the
    toolkit drives and logs those instead of its plan.
    """

    def __init__(
        self,
        cfg: Config,
        *,
        frame_format: str = "rgb",
        send_expert: bool = False,
        name: str = "rgdagger-reference",
        roads: Sequence[Track | tuple[Track, float | None]] | None = None,
    ) -> None:
        if frame_format not in IMAGE_FORMATS:
            raise ValueError(f"frame format must be one of {IMAGE_FORMATS}, got {frame_format!r}")
        if roads is not None and not roads:
            raise ValueError("roads: give at least one road (or None for the toolkit's plan)")
        self.roads: list[tuple[Track, float | None]] | None = (
            None if roads is None else [r if isinstance(r, tuple) else (r, None) for r in roads]
        )
        self.cfg = cfg
        self.frame_format = frame_format
        self.send_expert = send_expert
        self.name = name
        self.camera = Camera(cfg.camera)
        self.expert = make_expert(cfg.expert, cfg.sim) if send_expert else None
        self._encoder = None
        if frame_format != "rgb":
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
            reply = error_reply(exc)
            if reply is not None:
                stream.fail(*reply)
            raise
        finally:
            stream.close()

    def _session(self, stream: MessageStream) -> ClientReport:
        own = self.roads is not None
        stream.send(Hello(PROTOCOL_VERSION, self.name, self.send_expert, own).to_message())
        welcome = Welcome.from_message(stream.recv())
        if self.roads is not None:
            if parse_version(welcome.protocol)[1] < OWN_ROADS_MINOR:
                raise ProtocolError(
                    "unsupported_version",
                    f"the toolkit speaks protocol {welcome.protocol}; a simulator's own "
                    f"roads (ROADS) need 1.{OWN_ROADS_MINOR} or later: update the toolkit, "
                    "or drive the tracks it requests (no roads)",
                )
            stream.send(Roads(tuple(self.roads)).to_message())
        report = ClientReport()
        drive: _Drive | None = None
        expert_rng = np.random.default_rng(self.cfg.seed)
        while True:
            msg = stream.recv()
            if msg.type == MsgType.BYE:
                report.bye = Bye.from_message(msg)
                return report
            if msg.type == MsgType.TRACK_REQUEST:
                req = TrackRequest.from_message(msg)
                drive = self._start(stream, req, expert_rng)
                report.tracks += 1
                report.track_ids.append(req.track.track_id)
            else:
                report.falls += self._step(stream, drive, Command.from_message(msg))
                report.steps += 1

    def _start(
        self, stream: MessageStream, req: TrackRequest, expert_rng: np.random.Generator
    ) -> _Drive:
        """Build the requested road, report it in TRACK, send the observation after reset."""
        cfg = self.cfg
        if abs(req.dt - cfg.sim.dt) > 1e-12:
            raise ProtocolError(
                "bad_message",
                f"the toolkit steps every {req.dt} s, this simulator's sim.dt is "
                f"{cfg.sim.dt} s: give both sides the same config",
            )
        index = req.track_index
        road = req.track
        if self.roads is not None:  # our own road, as we know it (the request names it)
            if index >= len(self.roads) or self.roads[index][0].track_id != road.track_id:
                raise ProtocolError(
                    "track_mismatch",
                    f"the toolkit asked for track {index} {road.track_id!r}, not one of "
                    "this simulator's roads in its order",
                )
            road = self.roads[index][0]
        world = SimWorld(road, cfg.sim, cfg.signals, self.camera, req.seconds)
        stream.send(TrackStart(index, road.track_id, road).to_message())
        world.reset()
        if self.expert is not None:
            self.expert.reset(road, expert_rng)
        stream.send(self._observation(world, index, False, False, 0.0, None, None))
        return _Drive(world, index)

    def _step(self, stream: MessageStream, drive: _Drive | None, cmd: Command) -> bool:
        """Apply one COMMAND and send the observation after it; whether the car fell."""
        if drive is None or drive.done or (cmd.track_index, cmd.step) != (drive.index, drive.step):
            where = (
                "done"
                if drive is None or drive.done
                else f"at track {drive.index} step {drive.step}"
            )
            raise ProtocolError(
                "unexpected_message",
                f"COMMAND for track {cmd.track_index} step {cmd.step}, but the simulator "
                f"is {where}",
            )
        out = drive.world.step(cmd.steer)
        drive.step, drive.done = out.step_index, out.done
        stream.send(
            self._observation(
                drive.world,
                drive.index,
                out.fall,
                out.done,
                out.steer,
                out.fall_state,
                out.done_reason,
                cmd.controller,
            )
        )
        return bool(out.fall)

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
