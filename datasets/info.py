"""What a log holds, in numbers: channels, chunks, tracks, duration, expert/novice split, falls."""

from __future__ import annotations

from typing import Any

import polars as pl

from rgdagger.datasets.log_reader import LogReader
from rgdagger.datasets.step_table import (
    STEP_TABLE_ATTACHMENT,
    decode_step_table,
    table_size_bound,
)


def summarize(reader: LogReader) -> dict[str, Any]:
    """Plain-data summary of one log (what ``info`` prints; JSON-able)."""
    meta = reader.metadata
    df = reader.steps_frame()
    dt = meta.dt
    n = df.height
    expert = int((df["controller"] == "expert").sum()) if n else 0
    queried = int(df["expert_queried"].sum()) if n else 0
    per_track = (
        df.group_by("track_index", "track_id", maintain_order=True)
        .agg(
            steps=pl.len(),
            expert_steps=(pl.col("controller") == "expert").sum(),
            falls=pl.col("fall").sum(),
            takeovers=pl.col("takeover").sum(),
        )
        .to_dicts()
        if n
        else []
    )
    roads = {r.track_index: r for r in reader.tracks()}
    for row in per_track:
        road = roads.get(row["track_index"])
        row["length_m"] = round(road.to_track().length, 1) if road is not None else None
        row["seconds"] = round(row["steps"] * dt, 3)
    atts = reader.attachments()
    table = atts.pop(STEP_TABLE_ATTACHMENT, None)
    report = reader.report
    return {
        "file": reader.name,
        "complete": report.complete,
        "damaged": report.damaged and reader.scan.footer,
        "problems": list(report.problems),
        "schema_version": meta.schema_version,
        "tool_version": meta.tool_version,
        "algorithm": meta.algorithm,
        "iteration": meta.iteration,
        "seed": meta.seed,
        "dt": dt,
        "novice_sha256": meta.novice_sha256,
        "attachments": {name: len(a.data) for name, a in atts.items()},
        "steps": n,
        "sim_seconds": round(n * dt, 3),
        "sim_span": [df["sim_time"][0], df["sim_time"][-1]] if n else None,
        "wall_seconds": round(df["wall_time"][-1] - df["wall_time"][0], 3) if n else 0.0,
        "expert_steps": expert,
        "novice_steps": n - expert,
        "expert_queried_steps": queried,
        "t_full_s": round(expert * dt, 3),
        "t_limited_s": round(queried * dt, 3),
        "falls": int(df["fall"].sum()) if n else 0,
        "takeovers": int(df["takeover"].sum()) if n else 0,
        "handbacks": int(df["handback"].sum()) if n else 0,
        "events": len(reader.events()),
        "tracks": per_track,
        "planned_tracks": [t.track_id for t in meta.tracks],
        "channels": [c.__dict__ for c in reader.channels()],
        "chunks": chunk_kinds(reader),
        "step_table": _step_table(table.data, len(reader)) if table is not None else None,
    }


def _step_table(data: bytes, steps: int) -> dict[str, Any]:
    """Size and rows of a step table (schema 1.2) of a log of ``steps`` steps, or why it does
    not read."""
    try:
        table = decode_step_table(data, table_size_bound(steps))
        return {"bytes": len(data), "steps": len(table.columns)}
    except ValueError as exc:
        return {"bytes": len(data), "steps": None, "problem": str(exc)}


def chunk_kinds(reader: LogReader) -> list[dict[str, Any]]:
    """The file's chunks by kind: ``frames`` (schema 1.1's uncompressed frame chunks, which
    opening the log located but did not read) and ``steps`` (every other chunk; in a 1.0 file
    they hold the frames too): count, bytes stored and uncompressed, compressions."""
    frames = set(reader.frame_chunks())
    out = []
    for kind in ("steps", "frames"):
        refs = [c for c in reader.scan.chunks if (c.number in frames) == (kind == "frames")]
        if refs:
            out.append({
                "kind": kind,
                "count": len(refs),
                "bytes": sum(c.data_end - c.data_start for c in refs),
                "uncompressed_bytes": sum(c.uncompressed_size for c in refs),
                "compression": sorted({c.compression or "none" for c in refs}),
            })  # fmt: skip
    return out


def _pct(part: int, whole: int) -> str:
    return f"{100.0 * part / whole:.1f}%" if whole else "-"


def format_summary(s: dict[str, Any]) -> str:
    """The human-readable ``info`` text of ``summarize``'s output."""
    kind = "DAMAGED" if s.get("damaged") else "INCOMPLETE"
    state = "complete" if s["complete"] else f"{kind}: " + "; ".join(s["problems"])
    novice = s["novice_sha256"][:16] + "..." if s["novice_sha256"] else "none (expert only)"
    files = ", ".join(f"{name} {size} B" for name, size in s["attachments"].items())
    attached = f"  (attached: {files})" if files else ""
    lines = [
        f"{s['file']}",
        f"  status      {state}",
        f"  written by  rgdagger {s['tool_version']}, schema {s['schema_version']}",
        f"  run         algorithm {s['algorithm']}, iteration {s['iteration']}, seed {s['seed']}",
        f"  novice      {novice}{attached}",
        f"  duration    {s['sim_seconds']:.1f} s sim ({s['steps']} steps at dt {s['dt']} s), "
        f"{s['wall_seconds']:.1f} s wall",
        f"  control     expert {s['expert_steps']} steps ({s['t_full_s']:.1f} s, "
        f"{_pct(s['expert_steps'], s['steps'])}), novice {s['novice_steps']} steps "
        f"({_pct(s['novice_steps'], s['steps'])}); expert queried {s['expert_queried_steps']} "
        f"steps (t_limited {s['t_limited_s']:.1f} s)",
        f"  falls       {s['falls']}; takeovers {s['takeovers']}, handbacks {s['handbacks']}",
        f"  tracks      {len(s['tracks'])} driven"
        + (f" of {len(s['planned_tracks'])} planned" if s["planned_tracks"] else ""),
    ]
    for t in s["tracks"]:
        length = f"{t['length_m']} m, " if t["length_m"] is not None else ""
        lines.append(
            f"    [{t['track_index']}] {t['track_id']}: {length}{t['steps']} steps "
            f"({t['seconds']:.1f} s), expert {t['expert_steps']}, falls {t['falls']}, "
            f"takeovers {t['takeovers']}"
        )
    kinds = []
    for c in s.get("chunks", []):
        size = f"{c['bytes'] / 1e3:,.1f} kB"
        if c["uncompressed_bytes"] != c["bytes"]:
            size += f" ({c['uncompressed_bytes'] / 1e3:,.1f} kB uncompressed)"
        kinds.append(f"{c['count']} {c['kind']}, {', '.join(c['compression'])}, {size}")
    lines.append("  chunks      " + ("; ".join(kinds) if kinds else "none"))
    table = s.get("step_table")
    if table is None:
        lines.append("  step table  none (the index decodes the step chunks)")
    elif table["steps"] is None:
        lines.append(f"  step table  unreadable: {table['problem']}")
    else:
        lines.append(f"  step table  {table['steps']} steps, {table['bytes'] / 1e3:,.1f} kB "
                     "(what the index reads)")  # fmt: skip
    lines.append("  channels")
    width = max((len(c["topic"]) for c in s["channels"]), default=0)
    for c in s["channels"]:
        lines.append(f"    {c['topic']:<{width}}  {c['count']:>7}  {c['schema']}")
    return "\n".join(lines)
