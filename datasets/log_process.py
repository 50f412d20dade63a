"""The file side of a log in a writer process of its own (``log.writer = "process"``).

A ``ProcessLogFile`` has a ``LogFile``'s methods; each call is packed into a shared ring (a
memfd both processes map) and announced on a pipe, and the writer process (this module run
as ``python -m rgdagger.datasets.log_process``) does the work: the camera frame's JPEG, the
chunks, zstd, the CRCs and the writes, on another core. The drive's process keeps what must be
answered at the call: every check (``LogWriter``), the clock, the events. Why a process and
not a thread: the file side is mostly Python that holds the GIL (measured: a writer thread
was slower than none, ARCHITECTURE "The writer stays on the caller's thread").

What cannot be lost, by construction:

* The file is the caller's ``.partial``, opened by the caller (its errors are the caller's,
  at the call) and handed over as a file descriptor.
* A call's body is in the ring before its announcement is on the pipe (the write to the pipe
  is the barrier that makes it visible), and the writer reads the pipe in order, so whatever
  the caller handed over reaches the file. When the caller dies (SIGKILL, a crash), the
  writer reads the pipe to its end, writes every step it was given, closes the open chunk
  and exits. A body on the pipe that ends early is the caller gone too: what came before it
  is kept. The writer runs in a session of its own, so a Ctrl-C in the terminal reaches only
  the drive, whose ``abort`` then tells the writer to stop (or, after a Ctrl-C inside a pipe
  write, only closes the pipe).
* A failed write in the writer (a full disk) sets a flag in the ring's header, with the
  error on the reply pipe; one of the caller's next calls raises it as its own ``OSError``,
  and ``close`` raises it in any case. A writer that has died is said as such (its exit code).
* The ring never overwrites what the writer has not taken: the caller waits for room (the
  writer's count of bytes taken only grows; a stale read of it only makes the caller wait).
"""

from __future__ import annotations

import contextlib
import json
import mmap
import os
import struct
import subprocess
import sys
import time
import weakref
from dataclasses import asdict
from typing import BinaryIO

import numpy as np

from rgdagger.config.datasets import LogConfig
from rgdagger.datasets.log_file import Frame, LogFile, LogSpec, StepWrite
from rgdagger.datasets.records import NoviceCheckpoint
from rgdagger.errors import OutputError

RING_BYTES = 8 * 2**20
"""The shared ring: ~200 66x200 steps or 9 480x640 steps the writer may lag behind. Mapped
populated, in both processes: a fault per fresh page cost ~50 us a step at 66x200."""
_HEADER_BYTES = 64  # before the ring: [0:8] bytes taken (the writer's), [8] a write failed
_ANNOUNCE = struct.Struct("<BIQ")  # where the body is (ring or pipe), its length, ring position
_IN_RING, _ON_PIPE = 0, 1
_OPEN, _MESSAGES, _STEP, _CLOSE, _ABORT = range(5)
_STEP_HEAD = struct.Struct("<BQqQHHBII")  # op, t, step, pub, items, events, frame kind, h, w
_ITEM = struct.Struct("<HI")  # channel id, length
_EVENT = struct.Struct("<II")  # sequence, length
_MESSAGE = struct.Struct("<HII")  # channel id, sequence, length
_MESSAGES_HEAD = struct.Struct("<BQQH")  # op, t, pub, count
_NO_FRAME, _PIXELS, _ENCODED = range(3)
_REPLY = struct.Struct("<I")
_WAIT_S = 0.0005  # the caller's poll while the ring is full, and the writer's at first
_IDLE_S = 0.008  # the writer's longest sleep while the pipe stays empty
_PIPE_BYTES = 1 << 20  # asked for the announcement pipe (Linux; the default 64 KiB otherwise)


def _map_ring(fd: int) -> mmap.mmap:
    """The ring's header and ring, mapped shared (pages populated where the OS can)."""
    flags = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)
    return mmap.mmap(fd, _HEADER_BYTES + RING_BYTES, flags=flags)


def _shared_memory(size: int) -> int:
    """A file descriptor of ``size`` bytes of memory the writer process can map."""
    if hasattr(os, "memfd_create"):
        fd = os.memfd_create("rgdagger-log-ring", os.MFD_CLOEXEC)
    else:  # not Linux: an unnamed temporary file
        import tempfile

        with tempfile.TemporaryFile() as fh:
            fd = os.dup(fh.fileno())
    os.ftruncate(fd, size)
    return fd


class ProcessLogFile:
    """A ``LogFile`` whose work is done by a writer process (see the module docstring).

    ``fh`` is the open ``.partial``: its descriptor goes to the writer and this side closes
    its own copy. Raises ``OSError`` when the writer cannot be started.
    """

    def __init__(self, fh: BinaryIO, spec: LogSpec, novice: NoviceCheckpoint | None) -> None:
        self._proc: subprocess.Popen | None = None  # set once started
        self._failure: Exception | None = None  # the writer's first failure, once known
        self._torn = False  # a body was cut short on the pipe: the pipe is out of step
        self._written = 0  # ring bytes handed over (a position that only grows)
        fds: list[int] = []
        try:
            self._ring_fd = _shared_memory(_HEADER_BYTES + RING_BYTES)
            fds.append(self._ring_fd)
            ops_r, self._ops = os.pipe()
            fds += (ops_r, self._ops)
            self._replies, reply_w = os.pipe()
            fds += (self._replies, reply_w)
            self._map = _map_ring(self._ring_fd)
            self._ring = memoryview(self._map)[_HEADER_BYTES:]
            with contextlib.suppress(AttributeError, OSError):  # F_SETPIPE_SZ: Linux only
                import fcntl

                fcntl.fcntl(self._ops, fcntl.F_SETPIPE_SZ, _PIPE_BYTES)
            out = fh.fileno()
            # -P: the caller's working directory is not put on the writer's path (a stray
            # module there would shadow what the writer imports)
            proc = subprocess.Popen(
                [sys.executable, "-P", "-m", "rgdagger.datasets.log_process",
                 str(ops_r), str(reply_w), str(self._ring_fd), str(out)],
                pass_fds=(ops_r, reply_w, self._ring_fd, out), stdin=subprocess.DEVNULL,
                start_new_session=True,
            )  # fmt: skip
            self._proc = proc
            # also when the writer is dropped without close or abort: its pipe closes, the
            # writer keeps what it was handed and exits
            self._release = weakref.finalize(self, _release, self._ops, self._replies,
                                             self._ring_fd, proc)  # fmt: skip
            fds = [ops_r, reply_w]  # the writer's ends: closed here, the rest by _release
            for fd in (ops_r, reply_w):
                os.close(fd)
                fds.remove(fd)
            weights = novice.weights if novice is not None else b""
            card = novice.card if novice is not None else b""
            head = json.dumps({
                "spec": {**asdict(spec), "cfg": asdict(spec.cfg)},
                "weights": len(weights) if novice is not None else None, "card": len(card),
            }).encode()  # fmt: skip
            self._send(b"".join((bytes([_OPEN]), _REPLY.pack(len(head)), head, weights, card)))
        except BaseException:
            for fd in fds:
                with contextlib.suppress(OSError):
                    os.close(fd)
            if self._proc is not None:
                self._release()
            raise
        finally:
            fh.close()  # the writer has its own copy

    # -- handing calls over ------------------------------------------------------------------
    def _check(self) -> None:
        """Raise the writer's failure, if it reported one."""
        if self._failure is None and self._map[8]:
            self._failure = self._reply_error()
        if self._failure is not None:
            raise self._failure

    def _send(self, head: bytes, tail: Frame = None) -> None:
        """One call's body (``head``, then a frame's pixels or bytes), in the ring when it fits
        in half of it, else on the pipe."""
        self._check()
        if tail is None:
            view = None
        elif isinstance(tail, np.ndarray):
            view = np.ascontiguousarray(tail).data.cast("B")
        else:
            view = memoryview(tail).cast("B")
        n = len(head) + (view.nbytes if view is not None else 0)
        if n <= RING_BYTES // 2:
            pos = self._room(n)
            at = pos % RING_BYTES
            mid = at + len(head)
            self._ring[at:mid] = head
            if view is not None:
                self._ring[mid : at + n] = view
            self._written = pos + n
            self._pipe_write(_ANNOUNCE.pack(_IN_RING, n, pos))
        else:
            self._pipe_write(_ANNOUNCE.pack(_ON_PIPE, n, 0))
            self._pipe_write(head)
            if view is not None:
                self._pipe_write(view)

    def _room(self, n: int) -> int:
        """The ring position for a body of ``n`` bytes once the writer has taken enough."""
        pos = self._written
        if pos % RING_BYTES + n > RING_BYTES:  # a body is never split: skip the ring's tail
            pos += RING_BYTES - pos % RING_BYTES
        while pos + n - int.from_bytes(self._map[0:8], "little") > RING_BYTES:
            self._check()
            self._alive()
            time.sleep(_WAIT_S)
        return pos

    def _pipe_write(self, data: bytes | memoryview) -> None:
        view = memoryview(data).cast("B")
        try:
            while view:
                view = view[os.write(self._ops, view) :]
        except BrokenPipeError:
            self._torn = True
            self._alive()
            raise self._died() from None
        except BaseException:  # a Ctrl-C inside a body: the writer would read on into it
            self._torn = bool(view)
            raise

    def _alive(self) -> None:
        assert self._proc is not None  # started before anything is sent
        if self._proc.poll() is not None:
            raise self._died()

    def _died(self) -> Exception:
        assert self._proc is not None
        code = self._proc.wait()
        self._failure = self._failure or self._reply_error(missing_ok=True) or OutputError(
            f"the log's writer process (pid {self._proc.pid}) exited with code {code}"
        )  # fmt: skip
        return self._failure

    def _reply(self) -> dict | None:
        """The writer's next reply, or None if it has exited without one."""
        head = _read_exactly(self._replies, _REPLY.size)
        if head is None:
            return None
        body = _read_exactly(self._replies, _REPLY.unpack(head)[0])
        return None if body is None else json.loads(body)

    def _reply_error(self, missing_ok: bool = False) -> Exception | None:
        reply = self._reply()
        if reply is None:
            return None if missing_ok else self._died()
        return _as_error(reply.get("error"))

    # -- a LogFile's methods -----------------------------------------------------------------
    def messages(self, t: int, pub: int, messages: list[tuple[int, int, bytes]]) -> None:
        parts = [_MESSAGES_HEAD.pack(_MESSAGES, t, pub, len(messages))]
        parts += [_MESSAGE.pack(cid, seq, len(data)) for cid, seq, data in messages]
        parts += [data for _, _, data in messages]
        self._send(b"".join(parts))

    def step(self, write: StepWrite) -> None:
        t, step, pub, items, frame, events = write
        if frame is None:
            kind, h, w = _NO_FRAME, 0, 0
        elif isinstance(frame, np.ndarray):
            kind, (h, w, _) = _PIXELS, frame.shape
        else:
            kind, h, w = _ENCODED, len(frame), 0
        parts = [_STEP_HEAD.pack(_STEP, t, step, pub, len(items), len(events), kind, h, w)]
        parts += [_ITEM.pack(cid, len(data)) for cid, data in items]
        parts += [_EVENT.pack(seq, len(data)) for seq, data in events]
        parts += [data for _, data in items]
        parts += [data for _, data in events]
        self._send(b"".join(parts), frame)

    def close(self, create_ns: int) -> None:
        """Finish the file in the writer; its failure, if any, is raised here."""
        self._finish(struct.pack("<BQ", _CLOSE, create_ns))

    def abort(self) -> None:
        """Tell the writer to close the open chunk and stop; whatever it says is dropped (the
        error that stopped the drive is the one to report). After a body cut short on the
        pipe nothing more is sent: the pipe is closed, and the writer, reading a body that
        ends early, takes it as the caller gone (keeps what came before it)."""
        if not self._release.alive:  # already finished (a close that failed)
            return
        if self._torn:
            self._shut()
            return
        with contextlib.suppress(Exception):
            self._finish(bytes([_ABORT]))

    def _finish(self, op: bytes) -> None:
        try:
            if self._torn:
                raise OutputError("the log's writer process was cut off in the middle of a call")
            failure = self._failure
            if failure is None:
                self._send(op)
                reply = self._reply()
                failure = self._died() if reply is None else _as_error(reply.get("error"))
            if failure is not None:
                raise failure
        finally:
            self._shut()

    def _shut(self) -> None:
        """Let the writer go (it exits at the end of the pipe) and release the ring."""
        self._release()
        with contextlib.suppress(BufferError):  # a frame array still viewing it: the GC's job
            self._ring.release()
            self._map.close()


def _release(ops: int, replies: int, ring_fd: int, proc: subprocess.Popen) -> None:
    """Close the caller's ends and wait for the writer to finish what it was handed."""
    for fd in (ops, replies, ring_fd):
        with contextlib.suppress(OSError):
            os.close(fd)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(timeout=60)


def _read_exactly(fd: int, n: int) -> bytes | None:
    """``n`` bytes from ``fd``, or None at its end."""
    parts, left = [], n
    while left:
        chunk = os.read(fd, left)
        if not chunk:
            return None
        parts.append(chunk)
        left -= len(chunk)
    return b"".join(parts)


def _as_error(error: dict | None) -> Exception | None:
    """The caller's exception for the writer's reported ``error`` (None: all went well): the
    OSError the write raised there, or a RuntimeError for anything else (a bug)."""
    if error is None:
        return None
    if error["kind"] == "os":
        return OSError(error["errno"], error["strerror"])
    return RuntimeError(f"the log's writer process failed: {error['message']}")


# =============================================================================================
# the writer process


def _error_reply(exc: BaseException) -> dict:
    if isinstance(exc, OSError) and exc.errno is not None:
        return {"error": {"kind": "os", "errno": exc.errno, "strerror": exc.strerror}}
    return {"error": {"kind": "bug", "message": f"{type(exc).__name__}: {exc}"}}


class _PolledPipe:
    """The announcement pipe read without sleeping in ``read``: when it is empty the writer
    sleeps ``_WAIT_S`` and looks again, so the caller's writes never have a reader to wake."""

    def __init__(self, fd: int) -> None:
        self._fd = fd
        self._buf = bytearray()

    def read(self, n: int) -> bytes:
        """``n`` bytes, or fewer at the pipe's end (the caller has closed it or gone). The
        sleep doubles while the pipe stays empty, up to ``_IDLE_S``: a drive's steps come
        every millisecond or so, a human's every 200 ms."""
        wait = _WAIT_S
        while len(self._buf) < n:
            try:
                chunk = os.read(self._fd, max(1 << 16, n - len(self._buf)))
            except BlockingIOError:
                time.sleep(wait)
                wait = min(2 * wait, _IDLE_S)
                continue
            if not chunk:
                break
            self._buf += chunk
            wait = _WAIT_S
        out = bytes(self._buf[:n])
        del self._buf[:n]
        return out


class _Writer:
    """The writer process's side: reads announcements, runs them on a ``LogFile``."""

    def __init__(self, ops: int, replies: int, ring_fd: int, out: int) -> None:
        os.set_blocking(ops, False)  # polled: a write to a pipe a process sleeps on wakes it,
        self._ops = _PolledPipe(ops)  # which cost the caller ~35 us a step here
        self._replies = replies
        self._map = _map_ring(ring_fd)
        os.close(ring_fd)
        self._ring = memoryview(self._map)[_HEADER_BYTES:]
        self._out = out
        self._file: LogFile | None = None
        self._failed: dict | None = None  # the reply of the first failure

    def reply(self, message: dict) -> None:
        data = json.dumps(message).encode()
        with contextlib.suppress(OSError):  # the caller has gone: nobody to tell
            os.write(self._replies, _REPLY.pack(len(data)) + data)

    def fail(self, exc: BaseException) -> None:
        """The first failure: reported once, flagged in the ring's header; later calls are
        read and dropped until close or abort."""
        if self._failed is None:
            self._failed = _error_reply(exc)
            self.reply(self._failed)
            self._map[8] = 1

    def serve(self) -> None:
        while True:
            head = self._ops.read(_ANNOUNCE.size)
            if len(head) < _ANNOUNCE.size:  # the caller has gone: keep what it handed over
                self._abort()
                return
            where, n, pos = _ANNOUNCE.unpack(head)
            if where == _IN_RING:
                at = pos % RING_BYTES
                body: memoryview | bytes = self._ring[at : at + n]
            else:
                body = self._ops.read(n)
                if len(body) < n:  # cut short: the caller has gone mid-call
                    self._abort()
                    return
            op = body[0]
            if op == _CLOSE:
                self.reply(self._failed or self._close(body))
                return
            if op == _ABORT:
                self._abort()
                self.reply({"ok": True})
                return
            if self._failed is None:
                try:
                    self._run(op, body)
                except Exception as exc:  # the caller is told; it reports it
                    self.fail(exc)
            if where == _IN_RING:
                self._map[0:8] = (pos + n).to_bytes(8, "little")

    def _run(self, op: int, body: memoryview | bytes) -> None:
        if op == _OPEN:
            (size,) = _REPLY.unpack_from(body, 1)
            head = json.loads(bytes(body[5 : 5 + size]))
            spec = LogSpec(**{**head["spec"], "cfg": LogConfig(**head["spec"]["cfg"])})
            at = 5 + size
            novice = None
            if head["weights"] is not None:
                weights = bytes(body[at : at + head["weights"]])
                card = bytes(body[at + head["weights"] : at + head["weights"] + head["card"]])
                novice = NoviceCheckpoint(weights, card)
            self._file = LogFile(os.fdopen(self._out, "wb"), spec, novice)
            return
        file = self._file
        assert file is not None  # the first call is always _OPEN
        if op == _MESSAGES:
            _, t, pub, count = _MESSAGES_HEAD.unpack_from(body)
            at = _MESSAGES_HEAD.size
            fields = [_MESSAGE.unpack_from(body, at + i * _MESSAGE.size) for i in range(count)]
            at += count * _MESSAGE.size
            messages = []
            for cid, seq, size in fields:
                messages.append((cid, seq, bytes(body[at : at + size])))
                at += size
            file.messages(t, pub, messages)
        elif op == _STEP:
            _, t, step, pub, n_items, n_events, kind, h, w = _STEP_HEAD.unpack_from(body)
            at = _STEP_HEAD.size
            items = [_ITEM.unpack_from(body, at + i * _ITEM.size) for i in range(n_items)]
            at += n_items * _ITEM.size
            events = [_EVENT.unpack_from(body, at + i * _EVENT.size) for i in range(n_events)]
            at += n_events * _EVENT.size
            item_bytes, event_bytes = [], []
            for cid, size in items:
                item_bytes.append((cid, bytes(body[at : at + size])))
                at += size
            for seq, size in events:
                event_bytes.append((seq, bytes(body[at : at + size])))
                at += size
            frame: Frame = None
            if kind == _PIXELS:
                frame = np.frombuffer(body, np.uint8, h * w * 3, at).reshape(h, w, 3)
            elif kind == _ENCODED:
                frame = body[at : at + h]
            file.step(StepWrite(t, step, pub, item_bytes, frame, event_bytes))
        else:
            raise ValueError(f"unknown call {op}")

    def _close(self, body: memoryview | bytes) -> dict:
        (create_ns,) = struct.unpack_from("<Q", body, 1)
        try:
            assert self._file is not None
            self._file.close(create_ns)
        except Exception as exc:
            return _error_reply(exc)
        return {"ok": True}

    def _abort(self) -> None:
        """Close the open chunk (unless a write failed: the file says so) and the file."""
        if self._file is not None:
            self._file.abort()


def main(argv: list[str] | None = None) -> int:
    """The writer process: ``python -m rgdagger.datasets.log_process OPS REPLIES RING OUT``
    (file descriptors its parent passed)."""
    ops, replies, ring, out = (int(a) for a in (argv or sys.argv[1:]))
    writer = _Writer(ops, replies, ring, out)
    try:
        writer.serve()
    except BaseException as exc:  # say what went wrong before going
        writer.fail(exc)
        raise
    return 0


if __name__ == "__main__":
    sys.exit(main())
