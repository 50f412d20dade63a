"""``rgdagger-bridge``: ``serve`` (the toolkit end, writes the log) and ``client`` (the
reference simulator). The protocol is described in ``docs/BRIDGE_PROTOCOL.md``.

    rgdagger-bridge serve --config C.toml --algo rg --iteration 3 \\
        --novice runs/x/rg/iter_02/novice.safetensors --out drive.mcap [--port 7447]
    rgdagger-bridge client --config C.toml [--host 127.0.0.1] [--port 7447] [--roads R.json]
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import logging
import sys
from pathlib import Path

from rgdagger.cli import Subcommand, SubcommandTool, add_drive_args
from rgdagger.collect.bridge.client import ReferenceSimulator
from rgdagger.collect.bridge.messages import Roads
from rgdagger.collect.bridge.protocol import (
    DEFAULT_MAX_MESSAGE_BYTES,
    IMAGE_FORMATS,
    PROTOCOL_VERSION,
    Message,
    MsgType,
    ProtocolError,
)
from rgdagger.collect.bridge.server import BridgeServer
from rgdagger.collect.bridge.transport import (
    DEFAULT_CLIENT_TIMEOUT_S,
    DEFAULT_HOST,
    DEFAULT_PORT,
    DEFAULT_TIMEOUT_S,
)
from rgdagger.collect.rollout import DriveSummary
from rgdagger.collect.rules import make_rule
from rgdagger.collect.session import DriveJob
from rgdagger.config import Config, load_config
from rgdagger.datasets.track import Track
from rgdagger.errors import CheckpointError, ConfigError

log = logging.getLogger("rgdagger.bridge")


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _check_job(job: DriveJob) -> None:
    """The novice a job needs is given and exists (run_drive checks again, later)."""
    if job.novice is None and (job.kind == "test" or job.iteration >= 1):
        what = "a test drive" if job.kind == "test" else f"iteration {job.iteration}"
        raise ConfigError(f"{what} needs a novice: pass --novice CHECKPOINT")
    if job.novice is not None and not Path(job.novice).exists():
        raise CheckpointError(f"{job.novice}: novice checkpoint not found")


def _config(args: argparse.Namespace) -> Config:
    """The config of either command, once its --timeout is checked."""
    cfg = load_config(args.config, args.overrides)
    if not args.timeout > 0:
        raise ConfigError(f"--timeout must be positive, got {args.timeout}")
    return cfg


# --- serve ------------------------------------------------------------------------------------
def _serve_args(p: argparse.ArgumentParser) -> None:
    add_drive_args(p, kinds=("train", "test"), seed=False)
    p.add_argument(
        "--bind",
        default=DEFAULT_HOST,
        metavar="HOST",
        help=f"address to listen on (default {DEFAULT_HOST}; the protocol has "
        "no authentication, so open it wider only on a trusted network)",
    )
    p.add_argument(
        "--port",
        type=int,
        default=DEFAULT_PORT,
        help=f"port to listen on (default {DEFAULT_PORT}; 0 picks a free one)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=DEFAULT_TIMEOUT_S,
        metavar="S",
        help="seconds a simulator message may take before it is dropped",
    )
    p.add_argument(
        "--accept-timeout",
        type=float,
        default=None,
        metavar="S",
        help="give up when no simulator completes the handshake within S seconds (the wait "
        "starts again after a client is dropped mid-drive)",
    )
    p.add_argument(
        "--max-message-mib",
        type=float,
        default=DEFAULT_MAX_MESSAGE_BYTES / 2**20,
        metavar="MIB",
        help="largest message accepted",
    )


def _serve_run(args: argparse.Namespace) -> int:
    cfg = _config(args)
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
    view = None
    if args.rerun is not None:
        from rgdagger.view.live import open_live  # rerun: only a live view needs it

        view = open_live(args)
    try:
        summary = _serve(args, cfg, job, view)
    finally:
        if view is not None:
            view.close()
    print(f"{args.out}: {summary.line()}")
    return 0


def _serve(args: argparse.Namespace, cfg: Config, job: DriveJob, view) -> DriveSummary:
    with BridgeServer(
        args.bind,
        args.port,
        max_message_bytes=int(args.max_message_mib * 2**20),
        timeout_s=args.timeout,
    ) as server:
        host, port = server.address
        print(f"listening on {host}:{port} (protocol {PROTOCOL_VERSION})", flush=True)
        progress = not args.no_progress and sys.stderr.isatty()
        return server.drive(
            cfg, job, args.out, progress=progress, accept_timeout_s=args.accept_timeout,
            live=view,
        )  # fmt: skip


# --- client -----------------------------------------------------------------------------------
def _client_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default=DEFAULT_HOST, help="the toolkit's address")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="the toolkit's port")
    p.add_argument(
        "--frame-format",
        choices=IMAGE_FORMATS,
        default="rgb",
        help="camera frame encoding on the wire: rgb (raw, lossless, fastest; default), "
        "png (lossless), jpeg (smallest, lossy: the novice then sees other pixels)",
    )
    p.add_argument(
        "--send-expert",
        action="store_true",
        help="run the config's expert here and send its action every step",
    )
    p.add_argument(
        "--roads",
        type=Path,
        default=None,
        metavar="FILE.json",
        help="drive roads of your own instead of the toolkit's tracks: a JSON file "
        '{"tracks": [road, ...]} as in the ROADS message (docs/BRIDGE_PROTOCOL.md; '
        "protocol 1.1)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=DEFAULT_CLIENT_TIMEOUT_S,
        metavar="S",
        help="seconds to wait for the toolkit's next message",
    )


def load_roads(path: Path) -> list[tuple[Track, float | None]]:
    """The roads of a ``--roads`` file (checked as a ROADS message is); ConfigError if not."""
    try:
        header = json.loads(path.read_text(), parse_constant=_no_constant)
    except OSError as exc:
        raise ConfigError(f"--roads {path}: cannot read it: {exc.strerror or exc}") from None
    except ValueError as exc:
        raise ConfigError(f"--roads {path}: not JSON: {exc}") from None
    if not isinstance(header, dict):
        raise ConfigError(f'--roads {path}: expected a JSON object {{"tracks": [...]}}')
    try:
        return list(Roads.from_message(Message(MsgType.ROADS, header)).tracks)
    except ProtocolError as exc:
        raise ConfigError(f"--roads {path}: {exc}") from None


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not allowed")


def _client_run(args: argparse.Namespace) -> int:
    cfg = _config(args)
    roads = None if args.roads is None else load_roads(args.roads)
    client = ReferenceSimulator(
        cfg, frame_format=args.frame_format, send_expert=args.send_expert, roads=roads
    )
    report = client.run(args.host, args.port, timeout_s=args.timeout)
    print(
        f"drove {report.tracks} track(s), {report.steps} steps, {report.falls} falls; "
        f"toolkit said bye ({report.bye.reason if report.bye else '-'})"
    )
    return 0


COMMANDS: dict[str, Subcommand] = {
    "serve": Subcommand(
        "toolkit end: drive one iteration (or a test drive) over the socket",
        _serve_args,
        _serve_run,
        True,
        examples="""
            rgdagger-bridge serve --config configs/quick.toml --algo rg --iteration 1 \\
                --novice runs/quick/seed_0/base/novice_single.safetensors --out drive.mcap
            rgdagger-bridge serve --config configs/quick.toml --kind test --algo rg --iteration 1 \\
                --novice runs/quick/seed_0/rg/iter_01/novice.safetensors --out test.mcap --port 0
        """,
        description=f"The toolkit is the server: it listens on {DEFAULT_HOST}:{DEFAULT_PORT} "
        f"(--bind, --port), waits for one simulator to complete the handshake (for ever "
        f"unless --accept-timeout), plans the tracks, runs the rule, the novice and the log "
        f"exactly as rgdagger-collect does, and writes --out. A simulator message may take "
        f"{DEFAULT_TIMEOUT_S:g} s (--timeout) and {DEFAULT_MAX_MESSAGE_BYTES // 2**20} MiB "
        f"(--max-message-mib); a client that breaks the protocol gets an ERROR and is "
        f"dropped, and the next one is served. Protocol {PROTOCOL_VERSION}: "
        f"docs/BRIDGE_PROTOCOL.md.",
    ),
    "client": Subcommand(
        "the reference simulator: our simulator over TCP",
        _client_args,
        _client_run,
        True,
        examples="""
            rgdagger-bridge client --config configs/quick.toml
            rgdagger-bridge client --config configs/quick.toml --port 7448 --frame-format png
        """,
        description=f"Connects to a serving toolkit at {DEFAULT_HOST}:{DEFAULT_PORT} (--host, "
        f"--port), drives the tracks it is sent with the built-in simulator and sends rgb "
        f"frames (--frame-format), waiting up to {DEFAULT_CLIENT_TIMEOUT_S:g} s for each "
        f"toolkit message (--timeout). Use the same --config as the server.",
    ),
}


TOOL = SubcommandTool(
    "rgdagger-bridge",
    f"The TCP bridge between the toolkit and a simulator (protocol {PROTOCOL_VERSION}, "
    "see docs/BRIDGE_PROTOCOL.md).",
    COMMANDS,
)
build_parser, main = TOOL.build_parser, TOOL.main  # main: the console script rgdagger-bridge


if __name__ == "__main__":
    sys.exit(main())
