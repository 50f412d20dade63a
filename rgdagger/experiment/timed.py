"""``python -m rgdagger.experiment.timed --timings F --kind K --output O -- ARGS``: run one
planned node's command (``python ARGS``, this interpreter) and add its time to timings.csv.

Make's recipes run through it, so a make run keeps the same ``timings.csv`` as a Ray run (for
``rgdagger-experiment plan --timings``). It stays out of the command's way: the exit status is
the command's, a failed command records nothing, and SIGTERM/SIGINT reach the command.
With ``--server DIR`` the command is forked from that folder's warm interpreter
(rgdagger.experiment.forkserver), its imports already done; the first command, or any the
server cannot take, runs as its own process as before.
"""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from rgdagger.experiment import forkserver
from rgdagger.experiment.timings import Timing, write_timings


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m rgdagger.experiment.timed")
    p.add_argument("--timings", type=Path, required=True, metavar="CSV")
    p.add_argument("--kind", required=True)
    p.add_argument("--output", required=True, help="the node's output (the row's key)")
    p.add_argument("--members", type=int, default=1)
    server_help = "fork the command from this folder's server (one is started if none)"
    p.add_argument("--server", type=Path, metavar="DIR", help=server_help)
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- then the interpreter's args")
    args = p.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        p.error("no command after --")
    started, t0 = time.time(), time.perf_counter()
    try:
        rc = forkserver.run(args.server, command) if args.server else None
    except forkserver.ProtocolError as e:  # the server died under a running command
        print(f"error: {e}", file=sys.stderr)
        return 1
    if rc is None:
        rc = _run_here(command)
    if rc == 0:
        seconds = time.perf_counter() - t0
        host = socket.gethostname()
        write_timings(
            args.timings, [Timing(args.output, args.kind, seconds, started, host, args.members)]
        )
    return rc


def _run_here(command: Sequence[str]) -> int:
    """``python COMMAND`` as a child of this process; the exit status as the shell gives it."""
    proc = subprocess.Popen([sys.executable, *command])
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda s, _f: proc.send_signal(s))
    return forkserver.shell_status(proc.wait())


if __name__ == "__main__":
    raise SystemExit(main())
