"""One drive: tracks laid end to end, a decision rule picking who steers at every step.

The loop is the only place where simulator, camera, novice, expert, rule and log meet:

    frame = world.render()          what the novice sees (and the log keeps; a world's own
                                    JPEG, world.encoded_frame(), is logged as it is instead,
                                    and decoded only when there is a novice to see it)
    novice = novice(frame)          mean, variance, P(unsafe)
    decision = rule(signals, novice, query_expert, rng)
    applied = expert if decision.expert_controls else novice
    log(step record, frame); world.step(applied)

Everything it needs comes in as objects, so another world (a remote simulator, CarRacing),
another expert (a live human, a remote one) or another novice plugs in without touching it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from rgdagger.collect.encoded_frames import EncodedFrameError, check_jpeg
from rgdagger.collect.experts import Expert, ExpertView
from rgdagger.collect.rule_types import Decision, Rule, RuleContext, SignalsLike
from rgdagger.collect.vehicle import VehicleState
from rgdagger.collect.world import EncodedFrames, World
from rgdagger.datasets.control import ExpertTime, control_switches, expert_time
from rgdagger.datasets.imagecodec import FrameEncoder
from rgdagger.datasets.log import DriveEvent, LogWriter, StepRecord
from rgdagger.datasets.track import Track


class NoviceLike(Protocol):
    """What the loop needs of a novice: one frame in, mean/variance/P(unsafe) out."""

    def predict(self, frame: np.ndarray): ...  # -> NoviceOutput


@dataclass
class DriveSummary:
    """Counts of one drive: the one-line summary a collection prints.

    Who drove each step and whether the expert was asked are kept per step; expert time and
    control switches are counted from them by the definitions of
    ``rgdagger.datasets.control`` (the log's metrics and events count the same way).
    """

    dt: float = 0.2
    falls: int = 0
    tracks: int = 0
    wall_seconds: float = 0.0
    per_track: list[dict] = field(default_factory=list)
    expert: list[bool] = field(default_factory=list)
    """Per step: the expert controlled."""
    queried: list[bool] = field(default_factory=list)
    """Per step: the expert was queried."""
    track_index: list[int] = field(default_factory=list)
    """Per step: its track (steps are numbered 0, 1, ... across the drive)."""

    def add_step(self, track_index: int, decision: Decision, fall: bool) -> None:
        """Count one step."""
        self.expert.append(decision.expert_controls)
        self.queried.append(decision.expert_queried)
        self.track_index.append(track_index)
        self.falls += fall

    @property
    def steps(self) -> int:
        return len(self.expert)

    @property
    def expert_time(self) -> ExpertTime:
        """t_full and t_limited of the steps so far."""
        return expert_time(self.expert, self.queried, self.dt)

    @property
    def expert_steps(self) -> int:
        return self.expert_time.expert_steps

    @property
    def queried_steps(self) -> int:
        return self.expert_time.queried_steps

    @property
    def t_full(self) -> float:
        """Seconds with the expert in full control."""
        return self.expert_time.t_full

    @property
    def t_limited(self) -> float:
        """Seconds the expert was queried (with or without control)."""
        return self.expert_time.t_limited

    @property
    def switches(self) -> int:
        """Control switches (takeovers and handbacks) so far."""
        return control_switches(self.expert, self.track_index, range(self.steps)).total

    def line(self) -> str:
        """The one-line summary."""
        return (
            f"{self.steps} steps on {self.tracks} track(s) ({self.steps * self.dt:.0f} s): "
            f"t_full {self.t_full:.1f} s, t_limited {self.t_limited:.1f} s, "
            f"falls {self.falls}, control switches {self.switches}"
        )

    def end_track(self, track_id: str, steps: int, falls: int, first_step: int) -> None:
        """Count one finished track (its steps are ``first_step`` on)."""
        self.tracks += 1
        self.per_track.append(
            {
                "track_id": track_id,
                "steps": steps,
                "falls": falls,
                "expert_steps": expert_time(
                    self.expert[first_step:], self.queried[first_step:]
                ).expert_steps,
            }
        )


ProgressHook = Callable[[DriveSummary], None]


class DriveObserver(Protocol):
    """Sees the drive as it is driven, after the log writer at each point (a live Rerun view,
    ``rgdagger.view.live.LiveView``). It must not raise or wait: the drive does not wait for
    it, and what it does never changes the drive or its log."""

    def begin_track(self, track: Track, track_index: int, sim_time: float) -> None: ...

    def step(self, record: StepRecord, frame: np.ndarray | bytes) -> None:
        """One step: its log record and its frame (with a log writer: the bytes it logs)."""
        ...

    def end_track(self, sim_time: float) -> None: ...


def drive(
    worlds: Iterable[World],
    *,
    dt: float,
    rule: Rule,
    expert: Expert,
    novice: NoviceLike | None,
    iteration: int,
    rng: np.random.Generator,
    expert_rng: np.random.Generator,
    writer: LogWriter | None = None,
    on_step: ProgressHook | None = None,
    clock: Callable[[], float] = time.time,
    pace: Callable[[float], None] | None = None,
    observer: DriveObserver | None = None,
) -> DriveSummary:
    """Drive ``worlds`` (one per track, e.g. :class:`SimWorld`) end to end; log every step.

    ``dt`` is the control period (tracks are laid end to end on the log's clock).
    ``rng`` feeds the rule's draws, ``expert_rng`` the (simulated) expert; both are consumed
    in step order, so the same seeds give the same drive. The expert is asked (``act(view,
    True)``: it is engaged this step) only when the rule queries it. ``pace`` (real-time
    sleep for a live human) is called once per step with the step's sim time. ``observer``
    sees every track start, step (its log record and frame) and track end as it happens.
    """
    summary = DriveSummary(dt=dt)
    t0_wall = time.perf_counter()
    loop = _Loop(
        dt=dt, rule=rule, expert=expert, novice=novice, iteration=iteration, rng=rng,
        expert_rng=expert_rng, writer=writer, on_step=on_step, clock=clock, pace=pace,
        summary=summary, observer=observer,
    )  # fmt: skip
    sim_offset = 0.0
    for track_index, world in enumerate(worlds):
        sim_offset = loop.drive_track(track_index, world, sim_offset)
    summary.wall_seconds = time.perf_counter() - t0_wall
    return summary


@dataclass
class _Loop:
    """One drive's fixed parts (what every step reads) and its global step counter."""

    dt: float
    rule: Rule
    expert: Expert
    novice: NoviceLike | None
    iteration: int
    rng: np.random.Generator
    expert_rng: np.random.Generator
    writer: LogWriter | None
    on_step: ProgressHook | None
    clock: Callable[[], float]
    pace: Callable[[float], None] | None
    summary: DriveSummary
    observer: DriveObserver | None = None
    step: int = 0
    """The drive's next step (global across tracks)."""

    def drive_track(self, track_index: int, world: World, sim_offset: float) -> float:
        """Drive ``world`` to its end from ``sim_offset`` on the log's clock; the sim time at
        its end (where the next track starts)."""
        dt, rule, novice, writer = self.dt, self.rule, self.novice, self.writer
        summary = self.summary
        track = world.track
        obs = world.reset()
        state, signals = obs.state, obs.signals
        self.expert.reset(track, self.expert_rng)
        observer = self.observer
        # watched and logged: the frame is encoded once, here, and both get the same bytes
        encoder = None
        if observer is not None and writer is not None:
            cfg = writer.cfg
            encoder = FrameEncoder(cfg.image_format, cfg.jpeg_quality, cfg.png_compression)
        # a world's own JPEG goes to a JPEG log as it is; pixels only when the novice needs them
        jpeg_source = (
            world
            if writer is not None
            and writer.cfg.image_format == "jpeg"
            and isinstance(world, EncodedFrames)
            else None
        )
        if writer is not None:
            writer.begin_track(track, track_index, sim_offset)
        if observer is not None:
            observer.begin_track(track, track_index, sim_offset)
        expert_in_control = False
        first_step = self.step
        track_steps = track_falls = 0
        while True:
            sim_time = sim_offset + track_steps * dt
            jpeg = jpeg_source.encoded_frame() if jpeg_source is not None else None
            frame = world.render() if jpeg is None or novice is not None else None
            if jpeg is not None:
                _check_world_jpeg(jpeg, frame, track.track_id, track_steps)
            out = None
            if novice is not None:
                assert frame is not None  # rendered above: the novice needs pixels
                out = novice.predict(world.network_input(frame))
            query_expert = _query_once(self.expert, world.expert_view())
            ctx = _rule_context(self.iteration, signals, out, expert_in_control)
            decision = rule.decide(ctx, query_expert, self.rng)
            applied = _applied_steer(rule, decision, ctx)
            result = world.step(applied)
            if writer is not None or observer is not None:
                record = _step_record(
                    track_index, track.track_id, self.step, track_steps, sim_time,
                    ctx, decision, applied, state, result.fall, self.clock(),
                )  # fmt: skip
                if jpeg is not None:
                    data: np.ndarray | bytes = jpeg
                else:
                    assert frame is not None  # rendered: no JPEG of the world's this step
                    data = frame if encoder is None else encoder.encode(frame)
                if writer is not None:
                    _log_step(writer, record, data, dt)
                if observer is not None:
                    observer.step(record, data)
            expert_in_control = decision.expert_controls
            summary.add_step(track_index, decision, result.fall)
            track_falls += result.fall
            track_steps += 1
            self.step += 1
            if self.pace is not None:
                self.pace(sim_time)
            if self.on_step is not None:
                self.on_step(summary)
            state, signals = result.state, result.signals
            if result.done:
                break
        sim_end = sim_offset + track_steps * dt
        if writer is not None:
            writer.end_track(sim_end)
        if observer is not None:
            observer.end_track(sim_end)
        summary.end_track(track.track_id, track_steps, track_falls, first_step)
        return sim_end


def _check_world_jpeg(
    data: bytes, frame: np.ndarray | None, track_id: str, track_step: int
) -> None:
    """A world's JPEG passes the cheap checks (and has the rendered frame's size when there is
    one) before it is logged as it is; a ValueError naming the track and step if not."""
    size = None if frame is None else (frame.shape[1], frame.shape[0])
    try:
        check_jpeg(data, *(size or (None, None)))
    except EncodedFrameError as exc:
        raise EncodedFrameError(
            f"track {track_id} step {track_step}: the world's encoded_frame(): {exc}"
        ) from None


def _query_once(expert: Expert, view: ExpertView) -> Callable[[], float]:
    """The step's ``query_expert`` for the rule: asks ``expert`` (engaged) at most once."""
    asked: list[float] = []

    def query_expert() -> float:
        if not asked:
            asked.append(float(expert.act(view, True)))
        return asked[0]

    return query_expert


def _rule_context(
    iteration: int, signals: SignalsLike, out: Any, expert_in_control: bool
) -> RuleContext:
    """What the rule sees of one step: the signals and the novice's output (``out``, None
    without a novice) as floats, None where the novice has no variance or P(unsafe)."""
    return RuleContext(
        iteration=iteration,
        signals=signals,
        novice_mean=None if out is None else float(out.mean),
        novice_var=None if out is None or out.var is None else float(out.var),
        novice_p_unsafe=None if out is None or out.p_unsafe is None else float(out.p_unsafe),
        expert_in_control=expert_in_control,
    )


def _applied_steer(rule: Rule, decision: Decision, ctx: RuleContext) -> float:
    """The steering the car gets: the controller's, clipped to [-1, 1]."""
    if decision.expert_controls:
        assert decision.expert_steer is not None  # Decision: control implies a query
        applied = decision.expert_steer
    elif ctx.novice_mean is not None:
        applied = ctx.novice_mean
    else:
        raise RuntimeError(f"rule {rule.name!r} gave control to a missing novice")
    return min(1.0, max(-1.0, float(applied)))


def _step_record(
    track_index: int,
    track_id: str,
    step: int,
    track_step: int,
    sim_time: float,
    ctx: RuleContext,
    decision: Decision,
    applied: float,
    state: VehicleState,
    fall: bool,
    wall_time: float,
) -> StepRecord:
    """The log's record of one step: ``state`` and ``ctx`` as the rule saw them before it."""
    signals = ctx.signals
    return StepRecord(
        track_index=track_index,
        track_id=track_id,
        step=step,
        track_step=track_step,
        sim_time=sim_time,
        controller=decision.controller,
        expert_queried=decision.expert_queried,
        expert_steer=decision.expert_steer,
        novice_mean=ctx.novice_mean,
        novice_var=ctx.novice_var,
        novice_p_unsafe=ctx.novice_p_unsafe,
        applied_steer=applied,
        boundary_distance=signals.boundary_distance,
        lateral_offset=signals.lateral_offset,
        heading_error=signals.heading_error,
        signal_lane=signals.signal_lane,
        signal_orient=signals.signal_orient,
        **decision.inputs.as_record(),
        x=state.x,
        y=state.y,
        yaw=state.yaw,
        speed=state.speed,
        fall=fall,
        wall_time=wall_time,
    )


def _log_step(writer: LogWriter, record: StepRecord, frame: np.ndarray | bytes, dt: float) -> None:
    """Write the step and its frame; after a fall, the reset event at the step's end."""
    writer.write_step(record, frame)
    if record.fall:
        writer.write_event(
            DriveEvent(
                "reset",
                record.sim_time + dt,
                record.track_index,
                record.step,
                "back on the centreline, parallel to the road",
            )
        )
