"""Rewrite an incomplete or damaged log (a crash's ``NAME.partial``) as a complete, indexed file.

Everything that still reads cleanly is kept byte for byte: header, schemas, channels, metadata
records, attachments whose CRC matches, and the messages of every intact chunk (same log and
publish times, same sequence numbers, same chunk boundaries, same kind: a frame chunk of schema
1.1 stays an uncompressed chunk of frames, a step chunk a zstd one). A cut-off last chunk or a
corrupted one is dropped (a frame chunk is checked by its CRC too, which opening a log does not
do); so is a frame chunk whose steps were all lost (a file cut inside the step chunk written
after it); a ``rgdagger.recovery`` metadata record says what was kept.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

from rgdagger import __version__
from rgdagger.atomic import atomic_write
from rgdagger.datasets import mcapio
from rgdagger.datasets.log_channels import CHANNEL_SCHEMA_KEY, CHANNELS, STEPS
from rgdagger.datasets.log_reader import RECOVERY_METADATA, LogReader, LogWarning, step_gaps
from rgdagger.datasets.mcap_writer import FRAMES, McapFileWriter
from rgdagger.datasets.mcap_writer import STEPS as STEP_CHUNK
from rgdagger.datasets.records import SCHEMA_VERSION
from rgdagger.datasets.step_table import STEP_TABLE_ATTACHMENT
from rgdagger.errors import LogError

PARTIAL_SUFFIX = ".partial"


@dataclass(frozen=True)
class RecoverResult:
    """What ``recover`` kept."""

    source: Path
    output: Path
    steps: int
    chunks_kept: int
    chunks_lost: int
    bytes_read: int
    file_size: int
    problems: tuple[str, ...]

    def summary(self) -> str:
        state = "; ".join(self.problems) if self.problems else "the file was complete"
        return (
            f"{self.output}: recovered {self.steps} steps in {self.chunks_kept} chunks from "
            f"{self.source} ({state}; {self.chunks_lost} corrupted chunk(s) dropped, "
            f"{self.bytes_read} of {self.file_size} bytes usable). {self.source} is left as it "
            f"was: {self.next_step()}"
        )

    def next_step(self) -> str:
        """What to do with the source now that the output exists."""
        if self.source.name.endswith(PARTIAL_SUFFIX):
            return (
                "delete it once the recovered log reads as you expect (folders given to "
                "report, replay and rescore skip a .partial beside its complete log; index "
                "and build read it only when named)"
            )
        return "keep it, or replace it with the recovered log once that reads as you expect"


def default_output(path: str | os.PathLike) -> Path:
    """``NAME`` for ``NAME.partial``; ``STEM.recovered.SUFFIX`` otherwise."""
    path = Path(path)
    if path.name.endswith(PARTIAL_SUFFIX) and len(path.name) > len(PARTIAL_SUFFIX):
        return path.with_name(path.name[: -len(PARTIAL_SUFFIX)])
    return path.with_name(f"{path.stem}.recovered{path.suffix or '.mcap'}")


def _schema_decodes(name: str, data: bytes) -> bool:
    """Whether ``data`` is a FileDescriptorSet that defines message ``name`` (what a reader
    decoding by the embedded schema, e.g. Foxglove, needs of it)."""
    from google.protobuf import descriptor_pb2, descriptor_pool

    try:
        fds = descriptor_pb2.FileDescriptorSet.FromString(data)
        pool = descriptor_pool.DescriptorPool()
        for fd in fds.file:
            pool.Add(fd)
        pool.FindMessageTypeByName(name)
    except Exception:
        return False
    return True


def _schema_data(src: Path, scan: mcapio.Scan, sid: int) -> tuple[bytes, str]:
    """The bytes to write for schema ``sid`` and a note when they are not the file's: a copy
    the summary's CRC verifies is kept; otherwise, for a channel of this project at this schema
    version, the project's own schema (the data section has no CRC over its schemas); a copy
    of another version is kept only if it still decodes. Never an unverified copy as is."""
    schema = scan.schemas[sid]
    summary = scan.summary
    if summary is not None and summary.verified and summary.schemas.get(sid) == schema:
        return schema.data, ""
    users = [c for c in scan.channels.values() if c.schema_id == sid]
    for channel in users:
        declared = next((c for c in CHANNELS if c.topic == channel.topic), None)
        version = channel.metadata.get(CHANNEL_SCHEMA_KEY)
        ours = declared is not None and declared.schema_name == schema.name
        if declared is not None and ours and version == SCHEMA_VERSION:
            own = declared.schema_data()
            return own, "" if own == schema.data else f"schema {sid} replaced by rgdagger's own"
    if schema.encoding == "protobuf" and _schema_decodes(schema.name, schema.data):
        return schema.data, ""
    raise LogError(
        f"{src}: schema {sid} ({schema.name!r}) cannot be verified (no CRC-checked summary) and "
        f"does not decode: recovering would write a file other tools cannot read"
    )


def recover(
    path: str | os.PathLike, output: str | os.PathLike | None = None, *, force: bool = False
) -> RecoverResult:
    """Rewrite ``path`` as a complete file at ``output`` (default: ``default_output``)."""
    src = Path(path)
    out = Path(output) if output is not None else default_output(src)
    if out.exists() and out.resolve() == src.resolve():
        raise LogError(f"{src}: the output would overwrite the file being recovered")
    if out.exists() and not force:
        raise LogError(f"{out}: already exists (pass --force to overwrite it)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LogWarning)
        reader = LogReader(src, allow_damaged=True)
    with reader:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", LogWarning)
            reader.verify_frames()  # a frame chunk that fails its CRC is dropped with the rest
        scan = reader.scan
        report = reader.report
        frame_chunks = set(reader.frame_chunks())
        steps = reader.channel_data(STEPS.topic).values["step"]
        orphans = [n for n in frame_chunks if not reader.frames_of_chunk(n) & set(steps.tolist())]
        kept = 0
        notes: list[str] = []
        with atomic_write(out, fsync=True) as tmp, open(tmp, "wb") as fh:
            header = scan.header
            writer = McapFileWriter(
                fh,
                library=header.library if header else f"rgdagger/{__version__}",
                profile=header.profile if header else "",
            )
            for sid, schema in sorted(scan.schemas.items()):
                data, note = _schema_data(src, scan, sid)
                if note:
                    notes.append(note)
                writer.add_schema(schema.name, schema.encoding, data, id=sid)
            for cid, channel in sorted(scan.channels.items()):
                writer.add_channel(
                    channel.topic, channel.message_encoding, channel.schema_id,
                    channel.metadata, id=cid,
                )  # fmt: skip
            for record in scan.metadata:
                if record.name != RECOVERY_METADATA:
                    writer.add_metadata(record.name, record.metadata)
            for att in scan.attachments:
                # the step table indexes the chunks as written, some of which may be gone:
                # the recovered file is read from its chunks
                if att.crc_ok and att.name != STEP_TABLE_ATTACHMENT:
                    writer.add_attachment(
                        att.name, att.media_type, att.data, log_time=att.log_time,
                        create_time=att.create_time,
                    )  # fmt: skip
            for ref, records in reader.raw_good_chunks():
                if ref.number in orphans:
                    continue
                kind = FRAMES if ref.compression == "" else STEP_CHUNK  # as it was
                for cid, seq, log_time, pub, s, e in mcapio.parse_chunk_records(records, {}, {}):
                    writer.add_message(cid, seq, log_time, pub, bytes(records[s:e]), kind)
                writer.flush_chunk()
                kept += 1
            writer.add_metadata(
                RECOVERY_METADATA,
                {
                    "source": src.name,
                    "source_bytes": str(report.file_size),
                    "bytes_read": str(report.bytes_read),
                    "chunks_kept": str(kept),
                    "chunks_lost": str(report.chunks_bad + len(orphans)),
                    "steps": str(len(reader)),
                    "missing_steps": step_gaps(reader.channel_data(STEPS.topic).values["step"]),
                    "problems": "; ".join(report.problems),
                    "schemas": "; ".join(notes),
                    "frame_chunks_without_steps": str(len(orphans)),
                },
            )
            writer.finish()
        return RecoverResult(
            source=src,
            output=out,
            steps=len(reader),
            chunks_kept=kept,
            chunks_lost=report.chunks_bad + len(orphans),
            bytes_read=report.bytes_read,
            file_size=report.file_size,
            problems=report.problems,
        )
