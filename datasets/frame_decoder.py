"""The selected frames decoded out of their logs into ``frames.npy``, in parallel tasks.

Each log's camera frames are read straight from its chunks with mcapio's scanner
(:class:`ChunkFrames`): no step record is decoded. Frame chunks (schema 1.1: uncompressed,
camera only) are located from their message indexes and read in place: each JPEG goes from the
mapped file to ``cv2.imdecode`` without a copy, after its chunk's CRC (over the mapped bytes)
has passed. Older files' chunks (frames inside the zstd step chunks) are decompressed, only
those whose time span holds a wanted frame. Either way a few chunks make one task on a thread
pool (zstd, CRC and imdecode release the GIL; one OpenCV thread each). A decoded frame is
cropped and resized to the network input when larger, and goes to
:class:`~rgdagger.datasets.frames_file.FramesFile` in small batches. A frame chunk that fails
its CRC raises :class:`FrameChunkDamaged` (the build leaves those frames out and says so).
:func:`decoder_identity` names what turns a logged JPEG into a frame's bytes.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import mmap
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import cv2 as _cv2
import numpy as np
import polars as pl
from tqdm import tqdm

from rgdagger import __version__
from rgdagger.datasets import mcapio
from rgdagger.datasets.frames_file import FrameHasher, FramesFile
from rgdagger.datasets.log_channels import TOPIC_CAMERA, decode_images
from rgdagger.datasets.network_input import INPUT_SHAPE, to_network_input
from rgdagger.datasets.records import METADATA_NAME, RunMetadata
from rgdagger.errors import DataError


class FrameChunkDamaged(DataError):
    """A frame chunk of a log fails its CRC: its frames cannot be used."""

    def __init__(self, path: str, number: int, offset: int, why: str, steps: list[int]) -> None:
        self.path, self.number, self.offset, self.why = path, number, offset, why
        self.steps = steps
        """The steps whose frames the chunk holds."""
        super().__init__(
            f"{path}: damaged log: chunk {number} at byte {offset} (the camera frames of "
            f"{len(steps)} steps) is corrupted: {why}"
        )


_IMREAD_RGB: int | None = getattr(_cv2, "IMREAD_COLOR_RGB", None)
"""OpenCV >= 4.11 decodes JPEG straight to RGB; older ones decode BGR and convert."""
_WRITE_BATCH = 32
"""Decoded frames per ``pwritev``: few enough that the thread's heap recycles their memory
(fresh pages cost a fault per 4 KiB), enough that the syscall costs < 0.1 µs per frame."""
_CHUNKS_PER_TASK = 64
"""Chunks per decoding task (~320 frames at 5 Hz and 1 s chunks): enough that the column-wise
record walk costs a few µs per frame, few enough that two threads share the work evenly."""


def decoder_identity() -> dict[str, Any]:
    """What turns a logged JPEG into a frame's bytes: a set's frames are reused by a later
    build only when this matches (another libjpeg/OpenCV may round differently)."""
    return {"opencv": _cv2.__version__, "rgdagger": __version__, "frame_shape": list(INPUT_SHAPE)}


def _decode_frame(buf) -> np.ndarray | None:
    """Decode one JPEG/PNG frame as RGB, or None when it does not decode. OpenCV >= 4.11
    decodes straight to RGB (no colour conversion pass); older ones convert."""
    if _IMREAD_RGB is not None:
        return _cv2.imdecode(np.frombuffer(buf, dtype=np.uint8), _IMREAD_RGB)
    img = _cv2.imdecode(np.frombuffer(buf, dtype=np.uint8), _cv2.IMREAD_COLOR)
    return None if img is None else _cv2.cvtColor(img, _cv2.COLOR_BGR2RGB)


def _network_frame(img: np.ndarray) -> np.ndarray:
    """A decoded frame as one contiguous network-input row (cropped and resized if larger: the
    crop depends on the frame size alone, as the camera's does)."""
    if img.shape != INPUT_SHAPE:
        img = to_network_input(img)
    return img if img.flags.c_contiguous else np.ascontiguousarray(img)


class ChunkFrames:
    """One log's camera frames read straight from its chunks with mcapio's scanner.

    No step record is decoded (``LogReader`` decodes all of them when it opens; the build
    needs only the frames). The index has already validated the file (metadata,
    schema version, damage); a chunk that fails its CRC is skipped (the index left its steps
    out). Only the chunks whose time span holds a wanted frame are decompressed, in parallel
    tasks of a few chunks each (zstd, CRC and imdecode release the GIL).
    """

    def __init__(self, path: str) -> None:
        self.path = path
        self._fh = open(path, "rb")  # noqa: SIM115
        try:
            self.buf = mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ)
            self.scan = mcapio.scan(self.buf)
        except (OSError, ValueError) as exc:
            self._fh.close()
            raise DataError(f"{path}: cannot read the log's frames: {exc}") from None
        records = [m for m in self.scan.metadata if m.name == METADATA_NAME]
        self.config = (
            dict(RunMetadata.from_mcap(records[0].metadata, path).config) if records else {}
        )
        header = self.scan.header
        self._require_crc = header is not None and header.library.startswith("rgdagger/")
        camera = [cid for cid, c in self.scan.channels.items() if c.topic == TOPIC_CAMERA]
        candidates = mcapio.in_place_chunks(self.scan, camera, require_crc=self._require_crc)
        self._in_place, _ = mcapio.in_place_messages(self.buf, self.scan, candidates)
        self._in_place_set = set(self._in_place.chunks)

    def tasks(
        self, steps: np.ndarray, sim_times: np.ndarray, rows: np.ndarray, chunks_per_task: int
    ) -> list[tuple[list, dict[int, int], dict[int, tuple[int, int]] | None]]:
        """(chunks, {step: output row}, spans) work items covering every wanted frame: of frame
        chunks with the spans ({step: (start, end)} in the file) of their JPEGs, read in place;
        of other chunks (older files) with spans None, found by their time spans."""
        out: list[tuple[list, dict[int, int], dict[int, tuple[int, int]] | None]] = []
        steps = np.asarray(steps, dtype=np.int64)
        rest = np.ones(len(steps), dtype=bool)
        msgs = self._in_place
        if len(msgs):
            found = np.isin(msgs.sequence, steps)
            seq, chunk = msgs.sequence[found], msgs.chunk[found]
            image, data_field, _ = decode_images(self.buf, msgs.start[found], msgs.end[found])
            if data_field is not None:
                ok = image.ok & data_field.present
                a, b = data_field.value.astype(np.int64), data_field.end
                spans: dict[int, tuple[int, int, int]] = {}  # the last frame of a step wins
                for s_, c, x, y in zip(seq[ok].tolist(), chunk[ok].tolist(), a[ok].tolist(),
                                       b[ok].tolist(), strict=True):  # fmt: skip
                    spans[s_] = (c, x, y)
                row_of = dict(zip(steps.tolist(), rows.tolist(), strict=True))
                by_chunk: dict[int, list[int]] = {}
                for s_, (c, _, _) in spans.items():
                    by_chunk.setdefault(c, []).append(s_)
                numbers = sorted(by_chunk)
                refs = self.scan.chunks
                for i in range(0, len(numbers), chunks_per_task):
                    group = numbers[i : i + chunks_per_task]
                    wanted = {s_: row_of[s_] for c in group for s_ in by_chunk[c]}
                    out.append(([refs[c] for c in group], wanted,
                                {s_: spans[s_][1:] for s_ in wanted}))  # fmt: skip
                rest = ~np.isin(steps, np.fromiter(spans, np.int64, len(spans)))
        if rest.any():
            out += self._chunk_tasks(steps[rest], sim_times[rest], rows[rest], chunks_per_task)
        return out

    def chunk_steps(self, number: int) -> list[int]:
        """The steps whose frames frame chunk ``number`` holds."""
        msgs = self._in_place
        return msgs.sequence[msgs.chunk == number].tolist()

    def _chunk_tasks(
        self, steps: np.ndarray, sim_times: np.ndarray, rows: np.ndarray, chunks_per_task: int
    ) -> list[tuple[list, dict[int, int], None]]:
        """Work items over the chunks that are not frame chunks, by their time spans."""
        t = np.round(sim_times * 1e9).astype(np.int64)
        order = np.argsort(t, kind="stable")
        t_sorted = t[order]
        chunks = [c for c in self.scan.chunks if c.number not in self._in_place_set]
        starts = np.array([c.start_time for c in chunks], dtype=np.int64)
        ends = np.array([c.end_time for c in chunks], dtype=np.int64)
        lo = np.searchsorted(t_sorted, starts, "left")
        hi = np.searchsorted(t_sorted, ends, "right")
        needed = [i for i in range(len(chunks)) if hi[i] > lo[i]]
        out: list[tuple[list, dict[int, int], None]] = []
        for a in range(0, len(needed), chunks_per_task):
            group = needed[a : a + chunks_per_task]
            wanted: dict[int, int] = {}
            for i in group:
                sel = order[lo[i] : hi[i]]
                wanted.update(zip(steps[sel].tolist(), rows[sel].tolist(), strict=True))
            out.append(([chunks[i] for i in group], wanted, None))
        return out

    def decode_in_place(
        self, refs: list, wanted: dict[int, int], spans: dict[int, tuple[int, int]],
        out: FramesFile,
    ) -> list[int]:  # fmt: skip
        """Check the CRC of the frame chunks ``refs`` where they lie, then decode their wanted
        frames straight from the mapped file and write them to ``out``; the rows filled.
        FrameChunkDamaged when a chunk fails its CRC."""
        for ref in refs:
            try:
                mcapio.check_chunk_crc(self.buf, ref, require_crc=self._require_crc)
            except mcapio.ChunkCorrupt as exc:
                raise FrameChunkDamaged(
                    self.path, ref.number, ref.offset, str(exc), self.chunk_steps(ref.number)
                ) from None
        return self._decode_spans(np.frombuffer(self.buf, dtype=np.uint8), spans, wanted, out)

    def _decode_spans(
        self, data: Any, spans: dict[int, tuple[int, int]], wanted: dict[int, int], out: FramesFile
    ) -> list[int]:
        """Decode each step's JPEG ``data[a:b]`` (``spans``: step -> byte span) into its row
        ``wanted[step]`` of ``out``, written in batches; the rows filled."""
        filled: list[int] = []
        batch_rows: list[int] = []
        batch: list[np.ndarray] = []
        for seq, (a, b) in spans.items():
            img = _decode_frame(data[a:b])
            if img is None:
                raise DataError(f"{self.path}: step {seq}: the frame does not decode")
            batch_rows.append(wanted[seq])
            batch.append(_network_frame(img))
            if len(batch) == _WRITE_BATCH:
                out.write_frames(batch_rows, batch)
                filled += batch_rows
                batch_rows, batch = [], []
        out.write_frames(batch_rows, batch)
        filled += batch_rows
        return filled

    def decode(self, refs: list, wanted: dict[int, int], out: FramesFile) -> list[int]:
        """Decode the wanted frames found in ``refs`` and write them to ``out``; the rows.
        The chunks' records and image messages are located column-wise (numpy), as the log
        reader does; a chunk that does not read is skipped (the index left its steps out)."""
        datas = []
        for ref in refs:
            with contextlib.suppress(mcapio.ChunkCorrupt):
                datas.append(mcapio.read_chunk(self.buf, ref))
        joined = b"".join(datas)
        recs = mcapio.chunk_record_table(joined, np.cumsum([0] + [len(d) for d in datas]))
        channels = dict(self.scan.channels)
        mcapio.add_definitions(joined, recs, {}, channels)  # the index reported bad ones
        camera = [cid for cid, c in channels.items() if c.topic == TOPIC_CAMERA]
        keys = np.fromiter(wanted, dtype=np.int64, count=len(wanted))
        rows = np.flatnonzero(
            (recs.opcode == mcapio.Opcode.MESSAGE)
            & np.isin(recs.channel, camera)
            & np.isin(recs.sequence, keys)
        )
        image, data_field, _ = decode_images(joined, recs.start[rows], recs.end[rows])
        if data_field is None:
            return []
        ok = image.ok & data_field.present
        spans = {  # a step logged with two frames: the last one, as LogReader does
            seq: (a, b)
            for seq, a, b in zip(recs.sequence[rows][ok].tolist(),
                                 data_field.value[ok].tolist(), data_field.end[ok].tolist(),
                                 strict=True)
        }  # fmt: skip
        return self._decode_spans(memoryview(joined), spans, wanted, out)

    def close(self) -> None:
        with contextlib.suppress(BufferError):  # a view still held: unmapped when it goes
            self.buf.close()
        self._fh.close()


def _init_thread() -> None:
    _cv2.setNumThreads(1)


def decode_rows(
    frames: FramesFile,
    manifest: pl.DataFrame,
    todo: np.ndarray,
    files: dict[str, str],
    threads: int,
    progress: bool,
    hasher: FrameHasher | None = None,
) -> int:
    """Decode the frames of manifest rows ``todo`` into ``frames``, log by log, in parallel
    tasks; the number of rows filled. DataError naming the log and steps when a wanted frame
    is not found."""
    if todo.size == 0:
        return 0
    sha_col = manifest["source_sha256"].to_numpy()[todo]
    step_col = manifest["step"].to_numpy()[todo]
    time_col = manifest["sim_time"].to_numpy()[todo]
    done = 0
    with (
        ThreadPoolExecutor(max_workers=threads, initializer=_init_thread) as pool,
        tqdm(total=int(todo.size), unit="frame", desc="decoding", disable=not progress) as bar,
    ):
        for sha in dict.fromkeys(sha_col.tolist()):
            sel = sha_col == sha
            rows, steps, times = todo[sel], step_col[sel], time_col[sel]
            source = ChunkFrames(files[sha])
            filled = _decode_log(source, rows, steps, times, frames, pool, bar, hasher)
            missing = [int(s) for r, s in zip(rows, steps, strict=True) if int(r) not in filled]
            if missing:
                raise DataError(
                    f"{files[sha]}: no readable camera frame for {len(missing)} selected step(s) "
                    f"({', '.join(map(str, missing[:5]))}{', ...' if len(missing) > 5 else ''})"
                )
            done += len(filled)
    return done


def _decode_log(
    source: ChunkFrames,
    rows: np.ndarray,
    steps: np.ndarray,
    times: np.ndarray,
    frames: FramesFile,
    pool: ThreadPoolExecutor,
    bar: tqdm,
    hasher: FrameHasher | None,
) -> set[int]:
    """Decode one log's wanted frames (output ``rows``, logged ``steps`` at sim ``times``) on
    ``pool``; the rows filled. Closes ``source``.

    A step whose frame is logged twice may be found by two tasks (their chunks' time spans
    both hold it); such rows are decoded once more in a single task, where the last copy in
    the file wins, as in ``LogReader``, and ``hasher`` then hashes the finished file."""
    futures: list[concurrent.futures.Future] = []
    filled: set[int] = set()
    twice: set[int] = set()
    try:
        tasks = source.tasks(steps, times, rows, _CHUNKS_PER_TASK)
        futures = [
            pool.submit(source.decode, refs, w, frames) if spans is None
            else pool.submit(source.decode_in_place, refs, w, spans, frames)
            for refs, w, spans in tasks
        ]  # fmt: skip
        for f in futures:
            got = f.result()
            seen = filled.intersection(got)
            twice |= seen
            bar.update(len(got) - len(seen))
            filled.update(got)
            if hasher is not None:
                hasher.mark(got)
        if twice:  # every chunk that may hold them, in file order, in one task
            again = np.isin(rows, np.fromiter(twice, np.int64, len(twice)))
            ((refs, wanted, _),) = source._chunk_tasks(
                steps[again], times[again], rows[again], len(source.scan.chunks)
            )
            source.decode(refs, wanted, frames)
            if hasher is not None:
                hasher.restart()
    finally:
        for f in futures:
            f.cancel()
        concurrent.futures.wait(futures)
        source.close()
    return filled
