"""Rewrite an incomplete or damaged log (a crash's ``NAME.partial``) as a complete, indexed file.

Everything that still reads cleanly is kept byte for byte: header, schemas, channels, metadata
records, attachments whose CRC matches, and the messages of every intact chunk (same log and
publish times, same sequence numbers, same chunk boundaries). A cut-off last chunk or a
corrupted one is dropped; a ``rgdagger.recovery`` metadata record says what was kept.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

from rgdagger import __version__
from rgdagger.atomic import atomic_write
from rgdagger.datasets import mcapio
from rgdagger.datasets.log_reader import LogReader, LogWarning
from rgdagger.datasets.mcap_writer import McapFileWriter
from rgdagger.errors import LogError

RECOVERY_METADATA = "rgdagger.recovery"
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
            f"{self.bytes_read} of {self.file_size} bytes usable)"
        )


def default_output(path: str | os.PathLike) -> Path:
    """``NAME`` for ``NAME.partial``; ``STEM.recovered.SUFFIX`` otherwise."""
    path = Path(path)
    if path.name.endswith(PARTIAL_SUFFIX) and len(path.name) > len(PARTIAL_SUFFIX):
        return path.with_name(path.name[: -len(PARTIAL_SUFFIX)])
    return path.with_name(f"{path.stem}.recovered{path.suffix or '.mcap'}")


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
        scan = reader.scan
        report = reader.report
        kept = 0
        with atomic_write(out, fsync=True) as tmp, open(tmp, "wb") as fh:
            header = scan.header
            writer = McapFileWriter(
                fh,
                library=header.library if header else f"rgdagger/{__version__}",
                profile=header.profile if header else "",
            )
            for sid, schema in sorted(scan.schemas.items()):
                writer.add_schema(schema.name, schema.encoding, schema.data, id=sid)
            for cid, channel in sorted(scan.channels.items()):
                writer.add_channel(
                    channel.topic, channel.message_encoding, channel.schema_id,
                    channel.metadata, id=cid,
                )  # fmt: skip
            for record in scan.metadata:
                if record.name != RECOVERY_METADATA:
                    writer.add_metadata(record.name, record.metadata)
            for att in scan.attachments:
                if att.crc_ok:
                    writer.add_attachment(
                        att.name, att.media_type, att.data, log_time=att.log_time,
                        create_time=att.create_time,
                    )  # fmt: skip
            for _ref, data in reader.raw_good_chunks():
                for cid, seq, log_time, pub, s, e in mcapio.parse_chunk_records(data, {}, {}):
                    writer.add_message(cid, seq, log_time, pub, data[s:e])
                writer.flush_chunk()
                kept += 1
            writer.add_metadata(
                RECOVERY_METADATA,
                {
                    "source": src.name,
                    "source_bytes": str(report.file_size),
                    "bytes_read": str(report.bytes_read),
                    "chunks_kept": str(kept),
                    "chunks_lost": str(report.chunks_bad),
                    "steps": str(len(reader)),
                    "problems": "; ".join(report.problems),
                },
            )
            writer.finish()
        return RecoverResult(
            source=src,
            output=out,
            steps=len(reader),
            chunks_kept=kept,
            chunks_lost=report.chunks_bad,
            bytes_read=report.bytes_read,
            file_size=report.file_size,
            problems=report.problems,
        )
