"""The training set's ``frames.npy``, written row by row while the frames decode.

:class:`FramesFile` writes the rows with positioned writes (``os.pwritev`` straight from each
decoded array, runs of consecutive rows in one call) into a file whose blocks are reserved up
front, so a full disk is an error before any decoding. :class:`FrameHasher` computes the
file's sha256 (``build.hash_frames``) on a background thread as blocks of rows fill.
"""

from __future__ import annotations

import errno
import hashlib
import os
import threading
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rgdagger.datasets.index import file_sha256
from rgdagger.datasets.network_input import INPUT_SHAPE
from rgdagger.errors import DataError

_CANNOT_RESERVE = {errno.EOPNOTSUPP, errno.ENOTSUP, errno.ENOSYS, errno.EINVAL}
"""posix_fallocate errnos that mean "this file system does not reserve blocks" (writing still
works); any other is an error before decoding."""
_IOV_MAX = 512
"""Buffers per ``pwritev`` (Linux allows 1024)."""


class FramesFile:
    """The output ``frames.npy`` written with positioned writes (``os.pwritev`` releases the
    GIL and, unlike stores into a fresh shared memory map, costs no page fault per 4 KiB). Its
    blocks are reserved up front, so a full disk is an error before any decoding."""

    def __init__(self, path: Path, n: int) -> None:
        self.path = path
        self.n = n
        header = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint8, shape=(n, *INPUT_SHAPE))
        self.offset = int(header.offset)
        del header
        self.row_bytes = int(np.prod(INPUT_SHAPE))
        self._fd = os.open(path, os.O_RDWR)
        size = self.offset + n * self.row_bytes
        try:
            os.posix_fallocate(self._fd, 0, size)
        except AttributeError:  # no posix_fallocate here: a full disk shows when writing
            pass
        except OSError as exc:
            if exc.errno not in _CANNOT_RESERVE:  # full disk, quota, file too large, ...
                os.close(self._fd)
                full = exc.errno in (errno.ENOSPC, errno.EDQUOT)
                why = "no room for" if full else "cannot reserve"
                raise DataError(
                    f"{path.parent}: {why} frames.npy ({size / 2**20:,.0f} MiB): {exc.strerror}"
                ) from None

    def header(self) -> bytes:
        return os.pread(self._fd, self.offset, 0)

    def write_frames(self, rows: Sequence[int], frames: Sequence[np.ndarray]) -> None:
        """Write ``frames[i]`` (one C-contiguous frame each) to row ``rows[i]``: each run of
        consecutive rows in one ``pwritev``, straight from the given arrays (no copy into a
        staging buffer). DataError naming the file when the write fails."""
        order = sorted(range(len(rows)), key=rows.__getitem__)
        a = 0
        while a < len(order):
            b = a + 1
            while b < len(order) and b - a < _IOV_MAX and rows[order[b]] == rows[order[b - 1]] + 1:
                b += 1
            pos = self.offset + int(rows[order[a]]) * self.row_bytes
            try:
                _pwritev_all(self._fd, [frames[i] for i in order[a:b]], pos)
            except OSError as exc:
                why = exc.strerror or exc
                raise DataError(f"{self.path}: cannot write frames: {why}") from None
            a = b

    def read_rows(self, a: int, b: int) -> bytes:
        size = (b - a) * self.row_bytes
        data = os.pread(self._fd, size, self.offset + a * self.row_bytes)
        if len(data) != size:
            raise DataError(f"{self.path}: short read of rows {a}-{b}")
        return data

    def close(self, fsync: bool) -> None:
        if self._fd >= 0:
            try:
                if fsync:
                    os.fsync(self._fd)
            finally:
                os.close(self._fd)
                self._fd = -1


def _pwritev_all(fd: int, buffers: list[np.ndarray], pos: int) -> None:
    """Write ``buffers`` back to back at ``pos``; a short write (or a system without
    ``pwritev``) finishes with plain ``pwrite`` calls."""
    # numpy's stubs declare ndarray.__buffer__ only for Python >= 3.12; arrays are buffers.
    done = os.pwritev(fd, buffers, pos) if hasattr(os, "pwritev") else 0  # type: ignore[arg-type]  # numpy: no __buffer__ stub < 3.12
    total = sum(b.nbytes for b in buffers)
    if done < total:
        rest = memoryview(b"".join(buffers))[done:]  # type: ignore[arg-type]  # as above
        while rest.nbytes:
            written = os.pwrite(fd, rest, pos + done)
            rest, done = rest[written:], done + written


class FrameHasher:
    """sha256 of ``frames.npy`` (its header ``prefix``, then the rows), computed while the
    frames decode: a background thread hashes blocks of rows as soon as all of a block's rows
    are marked filled (hashlib releases the GIL, so it overlaps the decoding)."""

    def __init__(self, prefix: bytes, frames: FramesFile, block_rows: int = 64) -> None:
        self._h = hashlib.sha256(prefix)
        self._stale = False
        self._frames = frames
        self._block = block_rows
        n = frames.n
        self._need = np.bincount(np.arange(n) // block_rows) if n else np.zeros(0, np.int64)
        self._have = np.zeros_like(self._need)
        self._cond = threading.Condition()
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="frame-hasher", daemon=True)
        self._thread.start()

    def mark(self, rows: np.ndarray | Sequence[int]) -> None:
        """Rows that hold their final bytes."""
        rows = np.asarray(rows, dtype=np.int64)
        if rows.size:
            with self._cond:
                np.add.at(self._have, rows // self._block, 1)
                self._cond.notify()

    def _run(self) -> None:
        for b in range(self._need.size):
            with self._cond:
                while self._have[b] < self._need[b] and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
            a = b * self._block
            self._h.update(self._frames.read_rows(a, min(a + self._block, self._frames.n)))

    def restart(self) -> None:
        """Rows already hashed were written again: hash the whole file at the end instead."""
        self._stale = True

    def hexdigest(self) -> str:
        self._thread.join()
        if self._stale:  # the header prefix is the file's own: hash the finished file
            return file_sha256(self._frames.path)
        return self._h.hexdigest()

    def cancel(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join()
