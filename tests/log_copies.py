"""Copies of a good log, rewritten chunk by chunk with valid CRCs, with a hook to tamper with
what the writer records: the damage that no byte flip makes (the tests of a reader's
cross-checks)."""

from __future__ import annotations

from pathlib import Path

from rgdagger.datasets import mcapio
from rgdagger.datasets.log import LogReader
from rgdagger.datasets.mcap_writer import FRAMES, STEPS, McapFileWriter


def rewrite(good: Path, out: Path, *, edit=None, before_flush=None, before_finish=None) -> Path:
    """Copy ``good`` into ``out`` (same chunks, valid CRCs): ``edit(topic, seq, data) ->
    data`` on every message, ``before_flush(writer, chunk_number)`` before each chunk is
    written and ``before_finish(writer)`` before the summary (to tamper with the writer's
    message indexes, statistics or chunk index). Each chunk keeps its kind: an uncompressed one
    (schema 1.1's frame chunks) is written uncompressed."""
    with LogReader(good) as r, open(out, "wb") as fh:
        scan = r.scan
        w = McapFileWriter(fh, library=scan.header.library)
        for sid, schema in sorted(scan.schemas.items()):
            w.add_schema(schema.name, schema.encoding, schema.data, id=sid)
        for cid, ch in sorted(scan.channels.items()):
            w.add_channel(ch.topic, ch.message_encoding, ch.schema_id, ch.metadata, id=cid)
        for record in scan.metadata:
            w.add_metadata(record.name, record.metadata)
        for ref, data in r.raw_good_chunks():
            kind = FRAMES if ref.compression == "" else STEPS
            for cid, seq, t, pub, s, e in mcapio.parse_chunk_records(data, {}, {}):
                message = bytes(data[s:e])
                if edit is not None:
                    message = edit(scan.channels[cid].topic, seq, message)
                w.add_message(cid, seq, t, pub, message, kind)
            if before_flush is not None:
                before_flush(w, ref.number)
            w.flush_chunk()
        if before_finish is not None:
            before_finish(w)
        w.finish()
    return out
