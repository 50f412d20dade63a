"""Outputs appear whole or not at all: written under a temporary name beside the target and
renamed into place when complete (a crash or an error leaves the old file, or none)."""

from __future__ import annotations

import errno
import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path

from rgdagger.errors import OutputError

_FULL = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


def _free(path: Path) -> str:
    """Free space on the file system holding ``path`` (its nearest existing folder)."""
    for folder in (path, *path.parents):
        if folder.is_dir():
            with suppress(OSError):
                free = shutil.disk_usage(folder).free
                return f"{free / 2**20:.1f} MiB free" if free >= 2**20 else f"{free} bytes free"
    return "free space unknown"


def output_problem(
    exc: OSError, path: str | os.PathLike[str] | None = None, *, whole: bool = True
) -> str | None:
    """What a user is told when writing ``path`` (default: the error's own file name) failed
    with ``exc``: full disk or quota, read-only file system, a folder where a file goes, a
    file where a folder goes. None for any other error (a bug or a problem with an input).
    ``whole``: the output is written whole or not at all (says so; a log's .partial is not)."""
    if exc.errno is None:  # a library's OSError with the OS's words only (polars, Rerun)
        exc = _os_error_in(exc) or exc
    where = Path(path) if path is not None else Path(exc.filename) if exc.filename else None
    name = str(where) if where is not None else "an output"
    if exc.errno in _FULL:
        free = f" ({_free(where.parent)})" if where is not None else ""
        nothing = ": nothing was written under its name" if whole else ""
        return f"{name}: no space left on the device{free}{nothing}"
    if exc.errno == errno.EROFS:
        return f"{name}: the file system is read-only"
    if isinstance(exc, IsADirectoryError):
        return f"{exc.filename or name}: is a folder, expected a file"
    if isinstance(exc, (NotADirectoryError, FileExistsError)):
        return f"{exc.filename or name}: a file is in the way (a folder is needed there)"
    return None


_RUST_IO = (
    ("No space left on device", errno.ENOSPC),
    ("Disk quota exceeded", errno.EDQUOT),
    ("Read-only file system", errno.EROFS),
)
"""How libraries that write through Rust (polars' Parquet writer, Rerun) word an OS error
that they raise as their own exception type."""


def _os_error_in(exc: BaseException) -> OSError | None:
    """The OSError behind a library's own exception (by its text), or None."""
    text = str(exc)
    for words, code in _RUST_IO:
        if words in text:
            return OSError(code, words)
    return None


def as_output_error(exc: OSError, path: str | os.PathLike[str] | None = None) -> OSError:
    """``exc`` as an OutputError naming ``path`` when it is one a user can act on, else
    ``exc`` itself (raise the result ``from exc``)."""
    if isinstance(exc, OutputError):
        return exc
    problem = output_problem(exc, path)
    return OutputError(problem) if problem is not None else exc


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_write(path: str | os.PathLike[str], *, fsync: bool = False) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` when the block ends.

    The temporary name is unique (``.NAME.XXXX.tmp``), so concurrent writers never share
    one; it gets the permissions a plain ``open`` would give (``mkstemp`` makes 0600). An
    exception in the block removes it and leaves ``path`` untouched. ``fsync`` flushes the
    file to disk before the rename (checkpoints, recovered logs).
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise as_output_error(exc, path) from exc
    tmp = Path(name)
    try:
        try:
            os.fchmod(fd, 0o666 & ~_umask())
        finally:
            os.close(fd)
        yield tmp
        if fsync:
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
        if path.is_dir():
            raise IsADirectoryError(errno.EISDIR, "Is a directory", str(path))
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise as_output_error(exc, path) from exc
    except BaseException as exc:
        tmp.unlink(missing_ok=True)
        behind = _os_error_in(exc) if isinstance(exc, Exception) else None
        if behind is not None:
            raise as_output_error(behind, path) from exc
        raise


@contextmanager
def atomic_folder(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary folder beside the folder ``path``; when the block ends, move each of
    its entries into ``path`` (a sub-folder replaces the old one whole; files last), so nothing
    half-written ever sits under a final name. Other entries of ``path`` are kept. An exception
    in the block removes the temporary folder and leaves ``path`` as it was."""
    path = Path(path)
    try:
        if path.exists() and not path.is_dir():
            raise NotADirectoryError(errno.ENOTDIR, "Not a directory", str(path))
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
        os.chmod(tmp, 0o777 & ~_umask())
    except OSError as exc:
        raise as_output_error(exc, path) from exc
    try:
        yield tmp
        path.mkdir(exist_ok=True)
        entries = sorted(tmp.iterdir(), key=lambda p: (not p.is_dir(), p.name))
        for entry in entries:
            target = path / entry.name
            if entry.is_dir() and target.is_dir():
                old = Path(tempfile.mkdtemp(prefix=f".{entry.name}.", suffix=".old", dir=path))
                os.replace(target, old / entry.name)
                os.replace(entry, target)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(entry, target)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OutputError):  # name the final path, not the temporary folder's
            raise OutputError(str(exc).replace(str(tmp), str(path))) from exc
        raise as_output_error(exc, path) from exc
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(tmp, ignore_errors=True)


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes, *, fsync: bool = False) -> Path:
    """Write ``data`` to ``path`` through :func:`atomic_write`; returns ``path``."""
    with atomic_write(path, fsync=fsync) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` through :func:`atomic_write`; returns ``path``."""
    return write_bytes_atomic(path, text.encode("utf-8"))
