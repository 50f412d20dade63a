"""What a build gives back: :class:`BuildResult` and its text summary, and the warning a build
raises when it goes on although something looks off."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl

from rgdagger.datasets.bootstrap import Bootstrap
from rgdagger.datasets.select import SelectionResult


class BuildWarning(UserWarning):
    """A build went on although something looks off (e.g. logs of another algorithm)."""


@dataclass(frozen=True)
class BuildResult:
    """What a build wrote and how."""

    out: Path
    n: int
    fingerprint: str
    """What determines the frames (see :mod:`rgdagger.datasets.build`); the set's name in a card."""
    frames_sha256: str | None
    """sha256 of frames.npy when ``build.hash_frames``, else None."""
    decoded: int
    """Frames decoded from the logs."""
    reused: int
    """Frames copied from the previous set."""
    selection: SelectionResult
    bootstrap: Bootstrap
    manifest: pl.DataFrame = field(repr=False)

    def summary(self) -> str:
        """Frames by iteration and controller, label histogram, stage counts."""
        return format_summary(self)


def label_histogram(labels: np.ndarray, bins: int = 10, width: int = 30) -> list[str]:
    """Text histogram of the labels over [-1, 1]."""
    counts, edges = np.histogram(np.clip(labels, -1, 1), bins=bins, range=(-1.0, 1.0))
    top = max(int(counts.max()), 1)
    return [
        f"  [{lo:+.1f}, {hi:+.1f}{']' if i == bins - 1 else ')'} {c:>7} "
        + "#" * round(width * c / top)
        for i, (lo, hi, c) in enumerate(zip(edges[:-1], edges[1:], counts, strict=True))
    ]


def format_summary(r: BuildResult) -> str:
    m = r.manifest
    table = (
        m.group_by("iteration", "controller")
        .len()
        .pivot(on="controller", index="iteration", values="len")
        .fill_null(0)
        .sort("iteration")
    )
    ctrl = [c for c in ("expert", "novice") if c in table.columns]
    lines = [
        f"wrote {r.out}: {r.n} frames ({r.decoded} decoded, {r.reused} reused), "
        f"fingerprint {r.fingerprint[:16]}",
        "selection:",
        *("  " + line for line in r.selection.report().splitlines()),
        "frames by iteration and controller:",
        "  iteration " + " ".join(f"{c:>8}" for c in ctrl) + "    total",
    ]
    for row in table.iter_rows(named=True):
        vals = [int(row[c]) for c in ctrl]
        lines.append(
            f"  {row['iteration']:>9} " + " ".join(f"{v:>8}" for v in vals) + f" {sum(vals):>8}"
        )
    lines.append("label histogram:")
    lines += label_histogram(m["label"].to_numpy())
    b = r.bootstrap
    lines.append(
        f"bootstrap: {b.parts} parts, {len(b.members)} members "
        f"(each ≥{b.fraction:.0%} of the rows, parts taken with p={b.probability})"
    )
    return "\n".join(lines)
