"""Rerun viewers for replays and live views: the ``rerun`` executable, a spawned native viewer,
and a served web viewer (bound to localhost unless told otherwise)."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("RERUN_ANALYTICS", "off")  # before rerun is imported

import rerun as rr

from rgdagger.errors import LogError


def rerun_cli() -> str:
    """Path of the ``rerun`` executable (next to this Python, else on PATH)."""
    local = Path(sys.executable).with_name("rerun")
    if local.is_file():
        return str(local)
    found = shutil.which("rerun")
    if found is None:
        raise LogError("the `rerun` viewer executable was not found (pip install rerun-sdk)")
    return found


def spawn_viewer(port: int, memory_limit: str = "75%") -> None:
    """Start a native viewer on ``port`` (reused if one is already listening) that keeps at
    most ``memory_limit`` (dropping the oldest data beyond it)."""
    rr.spawn(port=port, connect=False, memory_limit=memory_limit, executable_path=rerun_cli())


def missing_display() -> str | None:
    """Why a native viewer cannot open a window here (no X11 or Wayland display on Linux),
    else None."""
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        return "no display (DISPLAY and WAYLAND_DISPLAY are unset)"
    return None


def port_open(host: str, port: int, timeout_s: float = 0.5) -> bool:
    """Whether ``host:port`` accepts a TCP connection now."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def wait_for_port(host: str, port: int, timeout_s: float = 15.0,
                  alive: Callable[[], bool] = lambda: True) -> None:  # fmt: skip
    """Block until ``host:port`` accepts TCP connections (LogError after ``timeout_s``)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if not alive():
            raise LogError(f"the rerun server on {host}:{port} exited while starting")
        try:
            with socket.create_connection((host, port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise LogError(f"the rerun server on {host}:{port} did not start within {timeout_s:.0f} s")


@dataclass
class Server:
    """A ``rerun --serve-web`` process (gRPC proxy + web viewer) bound to ``bind``."""

    process: subprocess.Popen
    bind: str
    grpc_port: int
    web_port: int

    @property
    def grpc_url(self) -> str:
        host = "127.0.0.1" if self.bind in ("0.0.0.0", "::", "") else self.bind
        return f"rerun+http://{_url_host(host)}:{self.grpc_port}/proxy"

    @property
    def web_url(self) -> str:
        host = "127.0.0.1" if self.bind in ("0.0.0.0", "::", "") else self.bind
        return f"http://{_url_host(host)}:{self.web_port}"

    def stop(self) -> None:
        """Stop the server and every process it started (its whole process group)."""
        group = self.process.pid
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(group, sig)
            except (ProcessLookupError, PermissionError):
                break
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                self.process.poll()  # reap the script
                try:
                    os.killpg(group, 0)
                except ProcessLookupError:
                    return
                time.sleep(0.05)


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


def start_server(bind: str = "127.0.0.1", grpc_port: int = 9876, web_port: int = 9090,
                 memory_limit: str = "1GiB") -> Server:  # fmt: skip
    """Start ``rerun --serve-web`` bound to ``bind`` (localhost by default) and wait for it."""
    cmd = [
        rerun_cli(), "--serve-web", "--bind", bind, "--port", str(grpc_port),
        "--web-viewer-port", str(web_port), "--server-memory-limit", memory_limit,
    ]  # fmt: skip
    env = {**os.environ, "RERUN_ANALYTICS": "off"}
    # its own process group: the `rerun` script starts the viewer binary as a child, and
    # stopping the group stops both (stopping the script alone left the server running)
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, env=env,
                            start_new_session=True)  # fmt: skip
    server = Server(proc, bind, grpc_port, web_port)
    host = "127.0.0.1" if bind in ("0.0.0.0", "::", "") else bind
    try:
        wait_for_port(host, grpc_port, alive=lambda: proc.poll() is None)
    except BaseException:
        server.stop()
        raise
    return server
