"""Watch a drive live in Rerun while it is driven (``--rerun serve|spawn|connect[=ADDR]``).

:class:`LiveView` is the collection loop's observer (``rgdagger.collect.rollout``'s
``DriveObserver``): it gets every step's record and frame, every event the log writer writes,
and each track's start and end, and sends them through the replay's own producer
(:class:`~rgdagger.view.sender.EntitySender`), so the live view has the entity paths, timelines
and blueprint of a later ``rgdagger-evaluate replay`` of the same log.

The drive never waits for the viewer. Steps are buffered and sent as one columnar batch every
``flush_s`` seconds of wall time (at 5 Hz every step; at 500 steps/s about 100 steps), or
later when sending took long: a batch costs about the same whatever its length (a few ms, one
``send_columns`` per entity), so the view waits 1/``max_share`` (20) times the last send's cost
before the next and takes at most about 5% of the drive's time;
sending only hands the batch to the Rerun SDK, whose own threads encode and transmit it. What a
slow viewer cannot take, Rerun's memory limit drops on the viewer side (the server's
``--server-memory-limit`` for ``serve``, the viewer's ``--memory-limit`` for ``spawn``). A
watchdog thread checks twice a second that the viewer is still there (the server process for
``serve``, its port otherwise); when it is gone, the view logs one warning and stops sending,
and the drive goes on. Any error raised while sending is the same: a warning, never the drive's
failure. The log on disk is written by the log writer alone, so it is byte for byte the log of
a drive without ``--rerun``.

Differences from the replay, by design: while a track is driven its path on the map is sent
again every ``path_every`` steps (the last one sent, at the track's end, is the replay's), and
the card and recording properties are sent at the start and again at the end (then they equal
the replay's). A live human session adds its TAKE OVER alerts (the moments the window flashes)
to ``events``; the log does not record alerts, so a replay has only the takeover events.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any
from urllib.parse import quote, urlsplit

os.environ.setdefault("RERUN_ANALYTICS", "off")  # before rerun is imported

import numpy as np
import rerun as rr

from rgdagger.config.datasets import LogConfig
from rgdagger.datasets.imagecodec import FrameEncoder
from rgdagger.datasets.records import DriveEvent, RunMetadata, StepRecord
from rgdagger.datasets.track import Track
from rgdagger.errors import ConfigError
from rgdagger.view.entities import EXPERT_COLOUR, media_type, replay_blueprint
from rgdagger.view.sender import STEP_COLUMNS, At, EntitySender, open_recording
from rgdagger.view.viewer import (
    Server,
    missing_display,
    port_open,
    spawn_viewer,
    start_server,
)

log = logging.getLogger("rgdagger.view")

MODES = ("serve", "spawn", "connect")
DEFAULT_PORT = 9876
"""gRPC port of a served, spawned or connected viewer (Rerun's own default)."""
DEFAULT_WEB_PORT = 9090
DEFAULT_MEMORY_LIMIT = "1GiB"
"""What the viewer side keeps by default (the server for serve, the viewer for spawn)."""
ALERT_TEXT = "TAKE OVER: the rule hands control to the human"
ALERT_STYLE = ("WARN", EXPERT_COLOUR)

_SERIES_FLOATS = (
    "expert_steer", "novice_mean", "novice_var", "novice_p_unsafe", "applied_steer",
    "boundary_distance", "heading_error", "signal_lane", "signal_orient", "rule_z",
    "rule_beta", "rule_p", "rule_discrepancy", "rule_doubt", "rule_safety",
)  # fmt: skip


def _host_port(text: str, default_host: str, default_port: int, what: str) -> tuple[str, int]:
    """``HOST``, ``HOST:PORT``, ``:PORT`` or ``[V6]:PORT`` -> (host, port)."""
    host, port = text, ""
    if text.startswith("["):
        host, _, rest = text[1:].partition("]")
        port = rest.removeprefix(":")
    elif text.count(":") == 1:
        host, port = text.split(":")
    try:
        number = int(port) if port else default_port
    except ValueError:
        raise ConfigError(f"--rerun {what}: bad port {port!r} in {text!r}") from None
    if not 0 < number < 65536:
        raise ConfigError(f"--rerun {what}: port {number} is not in 1..65535")
    return host or default_host, number


def grpc_url(addr: str | None) -> tuple[str, str, int]:
    """``connect``'s address -> (gRPC URL, host, port): a ``rerun+http://HOST:PORT/proxy`` URL
    as ``rerun`` prints it, or ``HOST[:PORT]`` (default 127.0.0.1:9876)."""
    if addr and "://" in addr:
        parts = urlsplit(addr)
        if parts.scheme not in ("rerun", "rerun+http", "rerun+https", "http", "https"):
            raise ConfigError(f"--rerun connect={addr}: not a Rerun gRPC URL (rerun+http://...)")
        host = parts.hostname or "127.0.0.1"
        try:
            port = parts.port or DEFAULT_PORT
        except ValueError:
            raise ConfigError(f"--rerun connect={addr}: bad port") from None
        return addr, host, port
    host, port = _host_port(addr or "", "127.0.0.1", DEFAULT_PORT, "connect")
    shown = f"[{host}]" if ":" in host else host
    return f"rerun+http://{shown}:{port}/proxy", host, port


class LiveView:
    """Streams a drive to a Rerun viewer while it is driven (see the module docstring).

    ``sinks`` makes the recording's sinks (called once per drive: a bridge may start a drive
    again with its next client); ``alive`` says whether the viewer is still there (polled by
    the watchdog; None: not watched); ``server`` is stopped on :meth:`close`. ``flush_s``: how
    long steps gather before they are sent; ``max_share``: the most of the drive's wall time
    the sending may take (after a send that took c seconds, the next waits at least
    c / max_share: on a loaded machine batches grow instead of the drive slowing);
    ``max_batch``: steps that are sent at once whatever the time; ``path_every``: steps between
    re-sends of the path of the track being driven. ``clock``: wall clock of the batching.
    """

    meta: RunMetadata | None
    _rows: list[StepRecord]
    _blobs: list[bytes | None]
    _events: list[DriveEvent]
    _texts: list[tuple[int, float, str, tuple[str, int | None]]]
    _alert_steps: set[int]
    _track: tuple[int, Track, np.ndarray, np.ndarray] | None
    _track_ids: dict[int, str]
    _at: At | None
    _path_xy: list[tuple[float, float]]
    _path_ctrl: list[str]
    _path_fall: list[bool]

    def __init__(
        self,
        sinks: Callable[[], list[Any]],
        *,
        alive: Callable[[], bool] | None = None,
        server: Server | None = None,
        where: str = "the Rerun viewer",
        window_s: float | None = 30.0,
        flush_s: float = 0.2,
        max_share: float = 0.05,
        max_batch: int = 4096,
        path_every: int = 25,
        close_timeout_s: float = 2.0,
        watch_s: float = 0.5,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self._make_sinks = sinks
        self._alive = alive
        self.server = server
        self.where = where
        self.window_s = window_s
        self.flush_s = flush_s
        self.max_share = max_share
        self.max_batch = max(1, int(max_batch))
        self.path_every = max(1, int(path_every))
        self.close_timeout_s = close_timeout_s
        self.watch_s = watch_s
        self._clock = clock
        self.rec: rr.RecordingStream | None = None
        self.out: EntitySender | None = None
        self.failed: str | None = None
        """Why the view stopped sending (the viewer went away, an error), else None."""
        self.steps_sent = 0
        self.batches = 0
        self.send_seconds = 0.0
        """Wall time spent sending (the view's cost to the drive)."""
        self._wait = flush_s
        self._gone = threading.Event()
        self._stop = threading.Event()
        self._watchdog: threading.Thread | None = None
        self._reset_drive()

    # -- construction from the command line ----------------------------------------------------
    @classmethod
    def open(
        cls, mode: str, addr: str | None = None, *, web_port: int = DEFAULT_WEB_PORT,
        memory_limit: str = DEFAULT_MEMORY_LIMIT, announce: Callable[[str], None] | None = None,
        **kw: Any,
    ) -> LiveView:  # fmt: skip
        """The view ``--rerun MODE[=ADDR]`` asks for, its viewer started or checked now, before
        anything is driven (a ConfigError says what is wrong). ``announce`` gets the line that
        says where to watch (default: stderr)."""
        say = announce or (lambda line: print(line, file=sys.stderr, flush=True))
        if mode == "serve":
            bind, port = _host_port(addr or "", "127.0.0.1", DEFAULT_PORT, "serve")
            if port == web_port:
                raise ConfigError(
                    f"--rerun serve: the gRPC and web viewer ports are both {port}; "
                    f"give another with --rerun-web-port"
                )
            server = start_server(bind, port, web_port, memory_limit)
            url = server.grpc_url
            say(
                f"live view: open {server.web_url}/?url={quote(url, safe='')} in a browser, "
                f"or run `rerun {url}` (the server keeps at most {memory_limit}; it stops "
                f"when the drive ends)"
            )
            process = server.process
            return cls(lambda: [rr.GrpcSink(url)], alive=lambda: process.poll() is None,
                       server=server, where=f"the Rerun server ({url})", **kw)  # fmt: skip
        if mode == "spawn":
            why = missing_display()
            if why is not None:
                raise ConfigError(
                    f"--rerun spawn: {why}, so no viewer window can open here; use "
                    f"--rerun serve and open the printed URL in a browser (or --rerun connect "
                    f"to a viewer running elsewhere)"
                )
            port = DEFAULT_PORT if not addr else _host_port(":" + addr.lstrip(":"), "127.0.0.1",
                                                            DEFAULT_PORT, "spawn")[1]  # fmt: skip
            spawn_viewer(port, memory_limit)
            url = f"rerun+http://127.0.0.1:{port}/proxy"
            say(f"live view: streaming to a spawned Rerun viewer ({url})")
            return cls(lambda: [rr.GrpcSink(url)], alive=lambda: port_open("127.0.0.1", port),
                       where=f"the Rerun viewer ({url})", **kw)  # fmt: skip
        if mode == "connect":
            url, host, port = grpc_url(addr)
            if not port_open(host, port, timeout_s=2.0):
                raise ConfigError(
                    f"--rerun connect: nothing listens at {host}:{port} ({url}); start a "
                    f"viewer there (`rerun`), or use --rerun serve or --rerun spawn"
                )
            say(f"live view: streaming to {url}")
            return cls(lambda: [rr.GrpcSink(url)], alive=lambda: port_open(host, port),
                       where=f"the Rerun viewer at {url}", **kw)  # fmt: skip
        raise ConfigError(f"--rerun: unknown mode {mode!r} (one of {', '.join(MODES)})")

    # -- the drive's observer ------------------------------------------------------------------
    def begin_drive(self, metadata: RunMetadata, path: Path, log_cfg: LogConfig) -> None:
        """A drive starts (its writer has its final metadata): a new recording, its blueprint,
        the static styling and the card."""
        self._end_recording()
        self._reset_drive()
        self.meta, self.name = metadata, str(path)
        # the writer's track_start event comes before the track's begin_track
        self._track_ids = {i: t.track_id for i, t in enumerate(metadata.tracks)}
        self._encoder = FrameEncoder(log_cfg.image_format, log_cfg.jpeg_quality,
                                     log_cfg.png_compression)  # fmt: skip
        self._mime = media_type(log_cfg.image_format) or "image/jpeg"
        if self.failed is not None:
            return
        title = f"{metadata.algorithm} iter {metadata.iteration}"

        def start() -> None:
            blueprint = replay_blueprint(("",), names=[title], window_s=self.window_s,
                                         dt=metadata.dt)  # fmt: skip
            self.rec = open_recording(f"{title} ({path.name})", self._make_sinks(), None)
            self.rec.send_blueprint(blueprint)
            self.out = EntitySender(self.rec, meta=metadata)
            self.out.static()
            self.out.card(self.name, metadata, 0, False)

        self._guard(start)
        self._watch()

    def begin_track(self, track: Track, track_index: int, sim_time: float) -> None:
        """A track starts: its road goes out with its first step."""
        self._flush()
        left, right = track.edges()
        self._track = (track_index, track, left, right)
        self._track_ids[track_index] = track.track_id
        self._at = None
        self._path_xy, self._path_ctrl, self._path_fall = [], [], []
        self._path_sent = 0

    def step(self, record: StepRecord, frame: np.ndarray | bytes | None) -> None:
        """One step as driven (after the log writer has it): its record and its frame, the
        bytes the log got (an RGB array is encoded as the log would)."""
        if self.failed is not None or self._gone.is_set():
            self._check()
            return
        try:
            if frame is None or isinstance(frame, bytes):
                blob = frame
            else:
                blob = self._encoder.encode(frame)
        except Exception as exc:  # a frame the log writer would refuse too; not the view's job
            self._fail(f"frame of step {record.step}: {exc}")
            return
        if self._at is None:
            self._at = At(record.step, record.sim_time, record.wall_time)
            self._pending_road = True
        self._rows.append(record)
        self._blobs.append(blob)
        self._path_xy.append((record.x, record.y))
        self._path_ctrl.append(record.controller)
        self._path_fall.append(record.fall)
        if record.step in self._alert_steps:
            self._alert_steps.discard(record.step)
            self._texts.append((record.step, record.sim_time, ALERT_TEXT, ALERT_STYLE))
        waited = self._clock() - self._last_flush
        if len(self._rows) >= self.max_batch or waited >= self._wait:
            self._flush()

    def event(self, event: DriveEvent) -> None:
        """An event the log writer wrote (its ``on_event``)."""
        if self.failed is None:
            self._events.append(event)

    def alert(self, step: int) -> None:
        """A live human's TAKE OVER alert at ``step`` (the step being decided)."""
        self._alert_steps.add(step)

    def end_track(self, sim_time: float) -> None:
        """A track ended: its whole path goes out (the replay's)."""
        self._flush(final_path=True)
        self._track = None

    def end_drive(self, complete: bool) -> None:
        """The drive ended (``complete``: its log was closed, not aborted): the rest goes out,
        with the final card."""
        self._flush(final_path=self._track is not None)
        out, meta, steps = self.out, self.meta, self._steps_total
        if out is not None and meta is not None:
            self._guard(lambda: out.card(self.name, meta, steps, complete))

    def close(self) -> None:
        """Flush what is left (waiting at most ``close_timeout_s``), end the recording and
        stop the server this view started (idempotent)."""
        self._end_recording()
        if self.server is not None:
            self.server.stop()
            self.server = None

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals -----------------------------------------------------------------------------
    def _reset_drive(self) -> None:
        self.meta = None
        self.name = ""
        self._rows = []
        self._blobs = []
        self._events = []
        self._texts = []
        self._alert_steps = set()
        self._track = None
        self._track_ids = {}
        self._at = None
        self._pending_road = False
        self._path_xy = []
        self._path_ctrl = []
        self._path_fall = []
        self._path_sent = 0
        self._steps_total = 0
        self._last_flush = self._clock()

    def _flush(self, final_path: bool = False) -> None:
        """Send the buffered steps, frames, events and (when due) the path."""
        start = self._clock()
        rows, blobs, events, texts = self._rows, self._blobs, self._events, self._texts
        self._steps_total += len(rows)
        self._rows, self._blobs, self._events, self._texts = [], [], [], []
        if self.out is None or self.failed is not None:
            self._last_flush = start
            return
        if self._gone.is_set():
            self._check()
            return
        self._guard(lambda: self._send(rows, blobs, events, texts, final_path))
        self._last_flush = end = self._clock()
        self.send_seconds += end - start
        self._wait = max(self.flush_s, (end - start) / self.max_share)

    def _send(self, rows, blobs, events, texts, final_path: bool) -> None:
        out = self.out
        assert out is not None  # checked by _flush
        if self._pending_road and self._track is not None and self._at is not None:
            _, track, left, right = self._track
            out.road(left, right, track.points, f"{track.track_id} ({track.theme})", self._at)
            self._pending_road = False
        if rows:
            cols: dict[str, np.ndarray] = {
                "step": np.fromiter((r.step for r in rows), np.int64, len(rows)),
                "sim_time": np.fromiter((r.sim_time for r in rows), np.float64, len(rows)),
                "wall_time": np.fromiter((r.wall_time for r in rows), np.float64, len(rows)),
                "controller": np.array([r.controller for r in rows]),
                "expert_queried": np.fromiter((r.expert_queried for r in rows), bool, len(rows)),
                "fall": np.fromiter((r.fall for r in rows), bool, len(rows)),
                "x": np.fromiter((r.x for r in rows), np.float64, len(rows)),
                "y": np.fromiter((r.y for r in rows), np.float64, len(rows)),
                "yaw": np.fromiter((r.yaw for r in rows), np.float64, len(rows)),
            }
            for name in _SERIES_FLOATS:
                cols[name] = np.fromiter(
                    (math.nan if (v := getattr(r, name)) is None else v for r in rows),
                    np.float64, len(rows),
                )  # fmt: skip
            assert set(STEP_COLUMNS) <= set(cols)
            out.steps(cols)
            keep = [i for i, b in enumerate(blobs) if b is not None]
            if keep:
                k = np.asarray(keep)
                out.frames_of(cols["step"][k], cols["sim_time"][k], cols["wall_time"][k],
                              [blobs[i] for i in keep], [self._mime] * len(keep))  # fmt: skip
            self.steps_sent += len(rows)
            self.batches += 1
        grown = len(self._path_xy) - self._path_sent
        if self._at is not None and grown and (final_path or grown >= self.path_every):
            out.path(np.asarray(self._path_xy), np.asarray(self._path_ctrl),
                     np.asarray(self._path_fall), self._at)  # fmt: skip
            self._path_sent = len(self._path_xy)
        if events:
            out.events(events, self._track_ids)
        if texts:
            out.texts(*zip(*texts, strict=True))

    def _guard(self, send: Callable[[], None]) -> None:
        try:
            send()
        except Exception as exc:
            self._fail(f"{type(exc).__name__}: {exc}")

    def _fail(self, why: str) -> None:
        if self.failed is None:
            self.failed = why
            log.warning(
                "live view: %s; the drive goes on without it (its log is complete as always)",
                why,
            )

    def _check(self) -> None:
        if self._gone.is_set() and self.failed is None:
            self._fail(f"{self.where} went away")

    def _watch(self) -> None:
        if self._alive is None or self._watchdog is not None:
            return
        alive, gone, stop, period = self._alive, self._gone, self._stop, self.watch_s

        def watch() -> None:
            while not stop.wait(period):
                try:
                    ok = alive()
                except Exception:
                    ok = False
                if not ok:
                    gone.set()
                    return

        self._watchdog = threading.Thread(target=watch, name="rerun-live-watchdog", daemon=True)
        self._watchdog.start()

    def _end_recording(self) -> None:
        rec, self.rec, self.out = self.rec, None, None
        self._stop.set()
        if self._watchdog is not None:
            self._watchdog.join(timeout=2 * self.watch_s + 1.0)
            self._watchdog = None
        self._stop.clear()
        if rec is None:
            return
        if self.failed is None and not self._gone.is_set():
            try:
                rec.flush(timeout_sec=self.close_timeout_s)
            except Exception as exc:
                self._fail(f"{self.where} did not take the last data within "
                           f"{self.close_timeout_s:g} s ({exc})")  # fmt: skip
        if self.failed is None and not self._gone.is_set():
            rec.disconnect()
        else:  # the viewer is gone: the SDK would wait for it; let it do so in the background
            threading.Thread(target=rec.disconnect, name="rerun-live-close", daemon=True).start()


def open_live(args: Any) -> LiveView | None:
    """The live view the drive arguments ask for (``rgdagger.cli.add_drive_args``: --rerun,
    --rerun-web-port, --rerun-memory-limit); None without --rerun."""
    option = getattr(args, "rerun", None)
    if option is None:
        return None
    return LiveView.open(option.mode, option.addr, web_port=args.rerun_web_port,
                         memory_limit=args.rerun_memory_limit)  # fmt: skip
