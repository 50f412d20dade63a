"""The README's result blocks and pictures, generated from a run folder (``make docs``).

The README marks each generated block with a pair of comments,

    <!-- results:quick:begin -->
    ... generated, do not edit by hand ...
    <!-- results:quick:end -->

where ``quick`` is the run folder's name (``runs/quick``) and an optional part after it says
what the block holds: ``results:quick`` the report's tables (:data:`TABLES`, in that order),
``results:quick:disk`` the run folder's disk use. :func:`render_tables_block` and
:func:`render_disk_block` are pure (report tables in, Markdown out); :func:`replace_blocks`
swaps blocks in a text; :func:`plan_docs` works out the new README and pictures without
writing, so ``--check`` (what ``make demo`` runs at its end) only says what differs and
``make docs`` writes it all atomically (each file under a temporary name, then renamed; the
README last).

``python -m rgdagger.evaluate.docs [RUN] [--check]``; RUN defaults to ``runs/quick``.
"""

from __future__ import annotations

import argparse
import difflib
import math
import os
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from rgdagger.atomic import write_bytes_atomic, write_text_atomic
from rgdagger.cli import run_main
from rgdagger.errors import DataError

TABLES: tuple[str, ...] = (
    "table_4_1_total_expert_time",
    "table_4_2_expert_time_per_iteration",
    "falls_per_model",
    "control_switches",
)
"""The report tables (``report/tables/<name>.md``) of a ``results:RUN`` block, in order."""

PICTURES: dict[str, dict[str, str]] = {
    "quick": {
        "fig_4_1_expert_time_per_iteration.png":
            "report/plots/fig_4_1_expert_time_per_iteration.png",
        "fig_4_3_falls_per_model.png": "report/plots/fig_4_3_falls_per_model.png",
        "rg_drive_map.png": "report/maps/rg_iter_*.png",
    },
}  # fmt: skip
"""Per run name: picture under docs/images -> its source in the run folder (a glob takes the
last match in name order: the newest iteration's map)."""

DEFAULT_RUN = Path("runs/quick")
BLOCK = re.compile(
    r"^(?P<begin><!-- results:(?P<name>[\w.-]+)(?::(?P<part>[\w-]+))?:begin -->\n)"
    r"(?P<body>.*?)"
    r"^(?P<end><!-- results:(?P=name)(?::(?P=part))?:end -->)$",
    re.S | re.M,
)
"""A generated block: its markers each on a line of their own (a marker quoted in prose, as
in the README's own explanation, is text)."""
_MARK = re.compile(r"^<!-- results:([\w.:-]+):(begin|end) -->$", re.M)


@dataclass(frozen=True)
class ReportTable:
    """A report table as ``tables/<name>.md`` holds it: title, Markdown table, caption."""

    name: str
    title: str
    markdown: str
    caption: str = ""


def parse_table_md(name: str, text: str) -> ReportTable:
    """``# Title``, a blank line, the table's ``|`` lines, then the caption (what
    ``rgdagger.evaluate.tables.write_table`` writes)."""
    lines = text.splitlines()
    if not lines or not lines[0].startswith("# "):
        raise DataError(f"{name}.md: expected a '# title' first line")
    rows = [ln for ln in lines[1:] if ln.startswith("|")]
    if len(rows) < 2:
        raise DataError(f"{name}.md: no Markdown table in it")
    last = max(i for i, ln in enumerate(lines) if ln.startswith("|"))
    caption = "\n".join(lines[last + 1 :]).strip()
    return ReportTable(name, lines[0][2:].strip(), "\n".join(rows) + "\n", caption)


def render_tables_block(tables: Mapping[str, ReportTable], names: Sequence[str] = TABLES) -> str:
    """The body of a ``results:RUN`` block: each named table as ``#### title`` and its table,
    in ``names`` order. A name the report lacks is an error (a block never silently shrinks)."""
    missing = [n for n in names if n not in tables]
    if missing:
        raise DataError(f"the report has no table {', '.join(missing)}")
    return "\n".join(f"#### {tables[n].title}\n\n{tables[n].markdown}" for n in names)


def format_size(n_bytes: int) -> str:
    """Bytes as ``du -h`` shows them: binary units, rounded up, one decimal under 10
    (1.1 GB for 1.02 GiB, as ``du -sh`` says 1.1G), whole numbers from 10 up."""
    for unit, scale in (("GB", 1 << 30), ("MB", 1 << 20), ("kB", 1 << 10)):
        if n_bytes >= scale:
            value = n_bytes / scale
            if value < 10:
                return f"{math.ceil(round(value * 10, 6)) / 10:.1f} {unit}"
            return f"{math.ceil(round(value, 6))} {unit}"
    return f"{n_bytes} B"


def render_disk_block(run_name: str, n_bytes: int) -> str:
    """The body of a ``results:RUN:disk`` block: one sentence with the run folder's size."""
    return (
        f"The {run_name} run takes about **{format_size(n_bytes)}** of disk "
        f"(`du -sh runs/{run_name}`, measured by `make docs` after the run).\n"
    )


def disk_usage(folder: Path) -> int:
    """Bytes on disk under ``folder`` as ``du`` counts them (allocated blocks; each hard-linked
    file once)."""
    total, seen = 0, set()
    for root, _dirs, files in os.walk(folder):
        total += os.lstat(root).st_blocks * 512  # du counts the folders too
        for f in files:
            st = os.lstat(os.path.join(root, f))
            if (st.st_dev, st.st_ino) in seen:
                continue
            seen.add((st.st_dev, st.st_ino))
            total += st.st_blocks * 512
    return total


def blocks_of(text: str) -> dict[tuple[str, str], str]:
    """(run name, part) -> body of every generated block in ``text``; unpaired or nested
    markers are an error."""
    found = {(m["name"], m["part"] or "tables"): m["body"] for m in BLOCK.finditer(text)}
    marks = _MARK.findall(text)
    if len(marks) != 2 * len(found):
        raise DataError(
            f"README: {len(marks)} results markers but {len(found)} begin/end pairs "
            "(each <!-- results:NAME:begin --> needs its <!-- results:NAME:end -->)"
        )
    return found


def replace_blocks(text: str, bodies: Mapping[tuple[str, str], str]) -> str:
    """``text`` with the body of each block in ``bodies`` ((name, part) -> body) replaced;
    blocks not in ``bodies`` are kept as they are."""
    blocks_of(text)  # unpaired markers: an error before anything changes

    def swap(m: re.Match[str]) -> str:
        key = (m["name"], m["part"] or "tables")
        if key not in bodies:
            return m.group(0)
        body = bodies[key]
        return m["begin"] + body + ("" if body.endswith("\n") else "\n") + m["end"]

    return BLOCK.sub(swap, text)


def read_report_tables(run: Path) -> dict[str, ReportTable]:
    """Every ``report/tables/*.md`` of a run folder, by name."""
    folder = run / "report" / "tables"
    if not folder.is_dir():
        raise DataError(f"{run}: no report ({folder} is missing: run `make demo` or `make report`)")
    return {p.stem: parse_table_md(p.stem, p.read_text()) for p in sorted(folder.glob("*.md"))}


def picture_sources(run: Path, name: str) -> dict[str, Path]:
    """docs/images name -> its file in the run folder (:data:`PICTURES`); a missing one is an
    error."""
    out = {}
    for image, pattern in PICTURES.get(name, {}).items():
        matches = sorted(run.glob(pattern))
        if not matches:
            raise DataError(f"{run}: no {pattern} for docs/images/{image}")
        out[image] = matches[-1]
    return out


@dataclass
class DocsPlan:
    """What ``make docs`` would write: the README's new text and each picture's bytes, and
    what differs from what is there now."""

    readme: Path
    old_text: str
    new_text: str
    pictures: dict[Path, bytes] = field(default_factory=dict)
    """docs/images path -> new bytes."""
    sources: dict[Path, Path] = field(default_factory=dict)
    """docs/images path -> the run's file it comes from."""
    blocks: list[str] = field(default_factory=list)
    """The blocks filled in (``results:quick``, ``results:quick:disk``)."""

    @property
    def changed_blocks(self) -> list[str]:
        old, new = blocks_of(self.old_text), blocks_of(self.new_text)
        return [_label(k) for k in new if old.get(k) != new[k]]

    @property
    def changed_pictures(self) -> list[Path]:
        return [p for p, data in self.pictures.items() if not p.is_file() or p.read_bytes() != data]

    @property
    def up_to_date(self) -> bool:
        return self.old_text == self.new_text and not self.changed_pictures


def _label(key: tuple[str, str]) -> str:
    name, part = key
    return f"results:{name}" + ("" if part == "tables" else f":{part}")


def plan_docs(run: Path, readme: Path, images: Path) -> DocsPlan:
    """Read the run folder and the README; work out every block and picture (nothing written).
    The README must hold at least one block of this run."""
    run, readme = Path(run), Path(readme)
    if not run.is_dir():
        raise DataError(f"{run}: no such run folder (run `make demo` first)")
    if not readme.is_file():
        raise DataError(f"{readme}: no such README")
    name = run.name
    text = readme.read_text()
    keys = [k for k in blocks_of(text) if k[0] == name]
    if not keys:
        raise DataError(f"{readme}: no <!-- results:{name}:begin --> ... end block")
    bodies: dict[tuple[str, str], str] = {}
    for key in keys:
        part = key[1]
        if part == "tables":
            bodies[key] = render_tables_block(read_report_tables(run))
        elif part == "disk":
            bodies[key] = render_disk_block(name, disk_usage(run))
        else:
            raise DataError(f"{readme}: unknown block part {part!r} in {_label(key)}")
    plan = DocsPlan(readme, text, replace_blocks(text, bodies), blocks=[_label(k) for k in keys])
    for image, source in picture_sources(run, name).items():
        plan.pictures[images / image] = source.read_bytes()
        plan.sources[images / image] = source
    return plan


def write_docs(plan: DocsPlan) -> list[Path]:
    """Write what changed (pictures first, the README last), each atomically; the paths."""
    written = []
    for path in plan.changed_pictures:
        written.append(write_bytes_atomic(path, plan.pictures[path]))
    if plan.new_text != plan.old_text:
        written.append(write_text_atomic(plan.readme, plan.new_text))
    return written


def describe_differences(plan: DocsPlan, run: Path, context: int = 1) -> str:
    """What differs between the README (and docs/images) and the run, for people."""
    if plan.up_to_date:
        return f"{plan.readme}: result blocks and pictures match {run}"
    lines = [f"{plan.readme} differs from {run} (`make docs` updates it):"]
    old, new = blocks_of(plan.old_text), blocks_of(plan.new_text)
    for key in new:
        if old.get(key) == new[key]:
            continue
        lines.append(f"  block {_label(key)}:")
        diff = difflib.unified_diff(
            old[key].splitlines(), new[key].splitlines(), "README", str(run), n=context,
            lineterm="",
        )  # fmt: skip
        lines += [f"    {d}" for d in list(diff)[2:]]
    for path in plan.changed_pictures:
        lines.append(f"  picture {path} (from {plan.sources[path]})")
    if any(key[1] == "tables" and old.get(key) != body for key, body in new.items()):
        lines.append(NUMBERS_DIFFER_HINT)
    return "\n".join(lines)


NUMBERS_DIFFER_HINT = (
    "  (the same seed gives other numbers on a CPU whose convolution kernels differ: torch's\n"
    "  oneDNN picks AVX-512 or AVX2 kernels by the host, and they round the gradients apart.\n"
    '  The README says which kernels made its numbers, under "The README\'s results: make docs")'
)
"""What ``--check`` adds when the tables differ: the cause found so far (the README's blocks
and a run on an AVX-512 host, 2026-12-25), which is not a bug."""


def docs_main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m rgdagger.evaluate.docs",
        description="Regenerate the README's result blocks and docs/images from a run folder.",
        epilog="examples:\n  python -m rgdagger.evaluate.docs runs/quick\n"
        "  python -m rgdagger.evaluate.docs runs/quick --check   # say what differs",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("run", nargs="?", type=Path, default=DEFAULT_RUN,
                        help=f"the run folder (default {DEFAULT_RUN})")  # fmt: skip
    parser.add_argument("--readme", type=Path, default=Path("README.md"), help="README to fill")
    parser.add_argument("--images", type=Path, default=Path("docs/images"),
                        help="picture folder (default docs/images)")  # fmt: skip
    parser.add_argument("--check", action="store_true",
                        help="write nothing; say whether the README and pictures match the run "
                        "(exit 0 either way, unless --exit-code)")  # fmt: skip
    parser.add_argument("--exit-code", action="store_true",
                        help="with --check: exit 1 when something differs")  # fmt: skip
    parser.add_argument("--debug", action="store_true", help="tracebacks on errors")
    args = parser.parse_args(argv)
    if args.check:
        try:
            plan = plan_docs(args.run, args.readme, args.images)
        except DataError as exc:  # the check says, it does not fail a demo that ran
            print(f"{args.readme}: cannot compare with {args.run}: {exc}")
            return 1 if args.exit_code else 0
        print(describe_differences(plan, args.run))
        return 1 if args.exit_code and not plan.up_to_date else 0
    plan = plan_docs(args.run, args.readme, args.images)
    written = write_docs(plan)
    what = ", ".join(str(p) for p in written) if written else "nothing (already up to date)"
    print(f"{args.run} -> {', '.join(plan.blocks)} and {len(plan.pictures)} pictures; wrote {what}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point with the shared error handling."""
    return run_main(docs_main, argv)


if __name__ == "__main__":
    sys.exit(main())
