"""A fork server for the planned commands: the heavy imports paid once per run, not per task.

Every planned node is a fresh ``python -m rgdagger.<stage>`` process, and in the quick
experiment a third of the CPU went to imports before any work: ``import torch`` (1.9 s here)
in every drive, test drive and training, and ``torch.optim``'s lazy import of
``torch._dynamo`` (2.0 s more) in every training. The server imports them once, then forks a
child per command; a fork is a few milliseconds and shares those pages.

The pieces, smallest first:

- :class:`Request`, the command a client asks for (argv, cwd, environment, umask) and the
  JSON it travels as, with a size limit;
- :func:`server_key`, what must match between a client and the server (interpreter, the
  ``PYTHON*`` variables, the package's source files): a server started before an edit is
  never used after it;
- :func:`serve`, the server: one per folder (a lock file), bound to a Unix socket in that folder
  (mode 0700, peers checked to be this user), exits after ``idle_s`` without work;
- :func:`run`, the client make's recipes (through ``rgdagger.experiment.timed``) and Ray's
  tasks call: passes the command's stdin/stdout/stderr with the request, forwards
  SIGINT/SIGTERM/SIGHUP to the child and returns its exit status; None when no server can
  take the command (the caller runs it itself, and one is started);
- :func:`local_folder`, a run's server folder on a host's own disk (for Ray's hosts).

Forking is only safe from a process with one thread: the server checks that after its imports
and refuses to serve otherwise (polars, for one, starts threads on import, so it is not
preloaded). torch sets its own threads per child (rgdagger.threads); BLAS keeps the one
thread the server starts with, as make's recipes ask for.
"""

from __future__ import annotations

import atexit
import contextlib
import fcntl
import hashlib
import importlib
import importlib.util
import json
import os
import runpy
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from rgdagger.heap import keep_freed_memory

PRELOAD = ("numpy", "cv2", "torch", "torch.nn", "torch.optim", "torch._dynamo", "safetensors.torch",
           "mcap.reader", "google.protobuf.message")  # fmt: skip
"""What the server imports before it serves: the imports every stage pays and none of them
starts a thread with (checked)."""

SOCKET, LOCK, LOG = "socket", "lock", "server.log"
MAX_REQUEST = 1 << 20
"""Bytes a request may take (argv and environment): anything larger is refused unread."""
READ_TIMEOUT_S = 5.0
IDLE_S = 30.0
_HEADER = struct.Struct("!I")
_ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


class ProtocolError(ValueError):
    """A message on the server's socket that is not a request (too large, cut, not JSON)."""


@dataclass(frozen=True)
class Request:
    """One command for the server: ``python -m MODULE ARGS`` as the client would run it."""

    key: str
    argv: tuple[str, ...]
    cwd: str
    env: Mapping[str, str] = field(default_factory=dict)
    umask: int = 0o022

    @property
    def module(self) -> str | None:
        """The module a ``-m MODULE ...`` command runs; None for any other command line."""
        if len(self.argv) >= 2 and self.argv[0] == "-m" and self.argv[1]:
            return self.argv[1]
        return None

    def encode(self) -> bytes:
        body = json.dumps({**asdict(self), "env": dict(self.env)}).encode()
        if len(body) > MAX_REQUEST:
            raise ProtocolError(f"request of {len(body)} bytes is over {MAX_REQUEST}")
        return _HEADER.pack(len(body)) + body

    @classmethod
    def decode(cls, body: bytes) -> Request:
        try:
            d = json.loads(body)
            return cls(str(d["key"]), tuple(map(str, d["argv"])), str(d["cwd"]),
                       {str(k): str(v) for k, v in d["env"].items()}, int(d["umask"]))  # fmt: skip
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            raise ProtocolError(f"malformed request: {e}") from None


def _source_dirs() -> list[Path]:
    """The folders of rgdagger and its mapped stage packages (collect/, train/, ...)."""
    dirs = []
    for name in ("rgdagger", "rgdagger.collect", "rgdagger.datasets", "rgdagger.train",
                 "rgdagger.evaluate"):  # fmt: skip
        spec = importlib.util.find_spec(name)
        for loc in (spec.submodule_search_locations or []) if spec else []:
            dirs.append(Path(loc))
    return dirs


def server_key(env: Mapping[str, str] | None = None) -> str:
    """What a client and the server must share: this interpreter, the ``PYTHON*`` variables a
    fresh ``python`` started with ``env`` would read (its import path, the hash seed make
    exports, -O and the rest: fixed at a start, a fork cannot change them), and every source
    file of the package (path, size, mtime), so an edit is never served stale."""
    env = os.environ if env is None else env
    start = sorted((k, v) for k, v in env.items() if k.startswith("PYTHON"))
    h = hashlib.sha256(json.dumps([sys.executable, sys.version, start]).encode())
    for d in _source_dirs():
        for f in sorted(d.rglob("*.py")):
            st = f.stat()
            h.update(f"{f}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def local_folder(run_dir: str | Path) -> Path:
    """A server folder on this host's own disk for a run (Ray's nodes share the runs folder,
    and a Unix socket belongs to one host): under the temporary directory, per user."""
    digest = hashlib.sha256(str(Path(run_dir).resolve()).encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"rgdagger-forkserver-{os.getuid()}" / digest


def thread_count() -> int:
    """Threads of this process (Linux: /proc/self/task)."""
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:
        return 0  # unknown: treated as not safe to fork from


# -- wire ------------------------------------------------------------------------------------


def _recv_exact(conn: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = conn.recv(n - len(buf))
        if not chunk:
            raise ProtocolError(f"connection closed after {len(buf)} of {n} bytes")
        buf += chunk
    return bytes(buf)


def read_request(conn: socket.socket) -> tuple[Request, list[int]]:
    """A request and the three file descriptors sent with it (stdin, stdout, stderr)."""
    head, fds, _flags, _addr = socket.recv_fds(conn, _HEADER.size, 3)
    try:
        if len(head) < _HEADER.size:
            head += _recv_exact(conn, _HEADER.size - len(head))
        (size,) = _HEADER.unpack(head)
        if size > MAX_REQUEST:
            raise ProtocolError(f"request of {size} bytes is over {MAX_REQUEST}")
        if len(fds) != 3:
            raise ProtocolError(f"expected 3 file descriptors, got {len(fds)}")
        return Request.decode(_recv_exact(conn, size)), fds
    except BaseException:
        for fd in fds:
            os.close(fd)
        raise


def _reply(conn: socket.socket, **msg: object) -> None:
    with contextlib.suppress(OSError):
        conn.sendall(json.dumps(msg).encode() + b"\n")


def _peer_uid(conn: socket.socket) -> int:
    creds = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    return int(struct.unpack("3i", creds)[1])


@contextlib.contextmanager
def _socket_path(folder: Path) -> Iterator[str]:
    """A short path to ``folder``'s socket, through a descriptor of the folder: AF_UNIX paths
    are limited to 107 bytes and a runs folder can be deeper. No chdir: a Ray worker is one
    process for all its tasks."""
    fd = os.open(folder, os.O_PATH | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        yield f"/proc/self/fd/{fd}/{SOCKET}"
    finally:
        os.close(fd)


# -- server ----------------------------------------------------------------------------------


@dataclass
class _Job:
    pid: int
    pidfd: int
    conn: socket.socket
    gone: bool = False
    """The client went away: its command was sent SIGTERM; the server only waits for it."""


class _Log:
    def __init__(self, path: Path) -> None:
        self.path = path

    def __call__(self, msg: str) -> None:
        with contextlib.suppress(OSError), open(self.path, "a") as f:
            f.write(f"{time.strftime('%H:%M:%S')} [{os.getpid()}] {msg}\n")


def serve(folder: Path, preload: Sequence[str] = PRELOAD, idle_s: float = IDLE_S) -> Request | None:
    """Be the fork server of ``folder`` until idle; returns in a forked child only, with the
    request that child must run (its descriptors already in place). One server per folder: a
    second one exits at once (None), as does a server whose imports left more than one thread.
    """
    folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(folder, 0o700)
    log = _Log(folder / LOG)
    lock = os.open(folder / LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(lock)
        return None
    t0 = time.perf_counter()
    os.environ.update(_ONE_THREAD_ENV)  # BLAS reads these as it loads: no pool of its own
    keep_freed_memory()  # the children inherit it
    for name in preload:
        with contextlib.suppress(ImportError):
            importlib.import_module(name)
    key = server_key()
    threads = thread_count()
    if threads != 1:
        log(f"not serving: {threads} threads after importing {', '.join(preload)}")
        os.close(lock)
        return None
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    with contextlib.suppress(FileNotFoundError):
        os.unlink(folder / SOCKET)  # a dead server's: the lock says no live one has it
    with _socket_path(folder) as path:
        listener.bind(path)
    listener.listen(16)
    log(f"serving, imports took {time.perf_counter() - t0:.2f} s")
    jobs: dict[int, _Job] = {}  # pidfd -> job
    last_work = time.monotonic()
    accepting = True
    while jobs or (accepting and time.monotonic() - last_work < idle_s):
        waits: list[int | socket.socket] = [*jobs]
        waits += [j.conn for j in jobs.values() if not j.gone]
        ready, _, _ = select.select([listener, *waits] if accepting else waits, [], [], 1.0)
        for r in ready:
            if r is listener:
                child, stale = _accept(listener, key, jobs, log)
                if child is not None:  # in the forked child: the server's state is dropped
                    os.close(lock)
                    return child
                if stale:  # code changed under it: stop taking commands, let a new one start
                    accepting = False
                    _unbind(folder, listener)
            elif isinstance(r, int):
                _finish(jobs.pop(r), log)
            elif isinstance(r, socket.socket):
                _client_gone(r, jobs, log)
        if ready or jobs:
            last_work = time.monotonic()
        if accepting and not (folder / LOCK).exists():  # the run's folder was removed
            break
    if accepting:
        _unbind(folder, listener)
    log("exiting: " + ("idle" if accepting else "stale"))
    os.close(lock)
    return None


def _unbind(folder: Path, listener: socket.socket) -> None:
    with contextlib.suppress(FileNotFoundError):
        os.unlink(folder / SOCKET)
    listener.close()


def _accept(
    listener: socket.socket, key: str, jobs: dict[int, _Job], log: _Log
) -> tuple[Request | None, bool]:
    """Take one connection: fork its command (the request, in the child), or refuse it (and
    say whether for stale code)."""
    try:
        conn, _ = listener.accept()
    except OSError as e:  # the client gave up between select and accept
        log(f"accept failed: {e}")
        return None, False
    conn.settimeout(READ_TIMEOUT_S)
    try:
        if _peer_uid(conn) != os.getuid():
            raise ProtocolError("a client of another user")
        req, fds = read_request(conn)
    except (ProtocolError, OSError) as e:
        log(f"refused: {e}")
        _reply(conn, error=str(e))
        conn.close()
        return None, False
    if req.key != key or req.module is None:
        why = "stale: the client's code or interpreter differs" if req.key != key else "not -m"
        _reply(conn, error=why)
        conn.close()
        for fd in fds:
            os.close(fd)
        log(f"refused: {why}")
        return None, req.key != key
    pid = os.fork()
    if pid == 0:
        _become_child(listener, jobs, conn, fds)
        return req, False
    with contextlib.suppress(OSError):  # the child does it too: whichever runs first
        os.setpgid(pid, pid)  # so a signal forwarded at once finds the group
    for fd in fds:
        os.close(fd)
    conn.settimeout(None)
    pidfd = os.pidfd_open(pid)
    jobs[pidfd] = _Job(pid, pidfd, conn)
    _reply(conn, pid=pid)
    log(f"forked {pid}: {' '.join(req.argv[:2])}")
    return None, False


def _become_child(listener: socket.socket, jobs: dict[int, _Job], conn: socket.socket,
                  fds: list[int]) -> None:  # fmt: skip
    """In the forked child: drop the server's sockets, take the client's stdio."""
    listener.close()
    for j in jobs.values():
        j.conn.close()
        os.close(j.pidfd)
    conn.close()
    for target, fd in enumerate(fds):
        os.dup2(fd, target)
        os.close(fd)
    os.setpgid(0, 0)


def _finish(job: _Job, log: _Log) -> None:
    _, status = os.waitpid(job.pid, 0)
    code = os.waitstatus_to_exitcode(status)
    os.close(job.pidfd)
    _reply(job.conn, status=code)
    job.conn.close()
    log(f"{job.pid} exited {code}")


def _client_gone(conn: socket.socket, jobs: dict[int, _Job], log: _Log) -> None:
    """A client's socket is readable: it never writes after its request, so it has gone (killed,
    or make interrupted): its command is stopped too, as it would be without the server."""
    for job in jobs.values():
        if job.conn is conn:
            job.gone = True
            with contextlib.suppress(ProcessLookupError):
                os.killpg(job.pid, signal.SIGTERM)
            log(f"client of {job.pid} gone: SIGTERM")


def run_child(req: Request) -> int:
    """Run the request's ``-m MODULE ARGS`` here as ``python`` would; its exit status."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGCHLD, signal.SIGPIPE):
        signal.signal(sig, signal.SIG_DFL)
    os.environ.clear()
    os.environ.update(req.env)
    os.umask(req.umask)
    os.chdir(req.cwd)
    sys.stdin = open(0, closefd=False)  # noqa: SIM115 - the process's own stdio
    sys.stdout = open(1, "w", buffering=1 if os.isatty(1) else -1, closefd=False)  # noqa: SIM115
    sys.stderr = open(2, "w", buffering=1, errors="backslashreplace", closefd=False)  # noqa: SIM115
    assert req.module is not None
    sys.argv = [req.module, *req.argv[2:]]
    sys.path[0] = req.cwd  # as `python -m` does: the working directory first
    try:
        runpy.run_module(req.module, run_name="__main__", alter_sys=True)
        return 0
    except SystemExit as e:
        if e.code is None or isinstance(e.code, int):
            return e.code or 0
        print(e.code, file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        traceback.print_exc()
        return 128 + signal.SIGINT
    except BaseException:
        traceback.print_exc()
        return 1


def exit_without_teardown(code: int) -> None:
    """End a child as the interpreter would, minus the teardown of every module: wait for
    its threads, run its atexit handlers, flush, then ``os._exit``. Tearing down torch's
    modules took 0.5-1 s per process here, for nothing a command needs."""
    with contextlib.suppress(Exception):
        threading._shutdown()  # type: ignore[attr-defined]  # joins non-daemon threads
    with contextlib.suppress(Exception):
        atexit._run_exitfuncs()
    for f in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            f.flush()
    os._exit(code)


# -- client ----------------------------------------------------------------------------------


def start(folder: Path, env: Mapping[str, str] | None = None) -> None:
    """Start a server for ``folder`` in the background, with ``env`` (default: this
    process's; it exits at once if one runs)."""
    folder.mkdir(parents=True, exist_ok=True, mode=0o700)
    with open(os.devnull, "rb") as null, open(folder / LOG, "ab") as out:
        subprocess.Popen([sys.executable, "-m", "rgdagger.experiment.forkserver", str(folder)],
                         stdin=null, stdout=out, stderr=out, start_new_session=True,
                         close_fds=True, env=None if env is None else dict(env))  # fmt: skip


def server_running(folder: Path) -> bool:
    """Whether a server holds ``folder``'s lock (serving, or still importing)."""
    try:
        fd = os.open(folder / LOCK, os.O_RDWR | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


def run(
    folder: Path,
    argv: Sequence[str],
    env: Mapping[str, str] | None = None,
    cwd: str | None = None,
    stdio: Sequence[int] = (0, 1, 2),
) -> int | None:
    """Run ``python ARGV`` through ``folder``'s server, with ``env`` (default: this process's),
    ``cwd`` and the descriptors ``stdio`` as its stdin/stdout/stderr: the exit status (128 + N
    for a signal), or None when no server took it (none yet, a stale one, a refusal, a folder
    not this user's alone): the caller runs the command itself. Starts a server when none
    holds the folder, for the commands after this."""
    env = dict(os.environ if env is None else env)
    req = Request(server_key(env), tuple(argv), cwd or os.getcwd(), env, _umask())
    if req.module is None:
        return None
    try:
        st = folder.stat()
        private = st.st_uid == os.getuid() and not st.st_mode & 0o077
    except FileNotFoundError:
        private = True  # the server makes it, 0700
    if not private:
        return None  # someone else's folder: never hand them our environment
    conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        with _socket_path(folder) as path:
            conn.connect(path)
    except OSError:
        conn.close()
        if not server_running(folder):
            start(folder, env)
        return None
    with conn:
        socket.send_fds(conn, [req.encode()], list(stdio))
        replies = conn.makefile("rb")
        first = _next_reply(replies)
        if "pid" not in first:
            return None  # refused (stale code: the server exits, the next command starts one)
        pid = int(first["pid"])
        with _forwarding_signals(pid):
            last = _next_reply(replies)
    if "status" not in last:
        raise ProtocolError(f"the fork server lost command {pid}: {last}")
    return shell_status(int(last["status"]))


def shell_status(code: int) -> int:
    """An exit code as the shell reports it: a command killed by signal N (``-N`` from
    ``waitstatus_to_exitcode`` or ``subprocess``) is 128 + N."""
    return code if code >= 0 else 128 - code


@contextlib.contextmanager
def _forwarding_signals(pid: int) -> Iterator[None]:
    """SIGTERM/SIGINT/SIGHUP to this process go to the command's process group (only the
    main thread may set handlers: a client in another thread, a Ray task's, does without)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    forward = lambda s, _f: _kill(pid, s)  # noqa: E731
    old = {s: signal.signal(s, forward) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _next_reply(replies: object) -> dict:
    line = replies.readline()  # type: ignore[attr-defined]
    try:
        return dict(json.loads(line)) if line else {}
    except ValueError:
        return {}


def _kill(pid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(pid, sig)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1:
        print("usage: python -m rgdagger.experiment.forkserver FOLDER", file=sys.stderr)
        return 2
    req = serve(Path(args[0]))
    if req is not None:  # the forked child
        exit_without_teardown(run_child(req))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
