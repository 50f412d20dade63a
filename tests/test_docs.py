"""The README's generated result blocks and pictures (``make docs``, ``--check``)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from rgdagger import atomic
from rgdagger.errors import DataError
from rgdagger.evaluate import docs
from rgdagger.evaluate.docs import (
    ReportTable,
    blocks_of,
    format_size,
    parse_table_md,
    render_disk_block,
    render_tables_block,
    replace_blocks,
)

T41 = """# Table 4.1: Total expert time

| Mode | RG-DAgger |
| :--- | ---: |
| t_full | 11 |

Seconds, one seed.
"""


def _tables() -> dict[str, ReportTable]:
    out = {}
    for i, name in enumerate(docs.TABLES):
        out[name] = ReportTable(name, f"Title {i}", f"| a |\n| ---: |\n| {i} |\n", "cap")
    return out


def test_parse_table_md_round_trip():
    t = parse_table_md("table_4_1_total_expert_time", T41)
    assert t.title == "Table 4.1: Total expert time"
    assert t.markdown == "| Mode | RG-DAgger |\n| :--- | ---: |\n| t_full | 11 |\n"
    assert t.caption == "Seconds, one seed."
    with pytest.raises(DataError, match="title"):
        parse_table_md("x", "no title\n| a |\n| - |\n")
    with pytest.raises(DataError, match="no Markdown table"):
        parse_table_md("x", "# T\n\njust words\n")


def test_render_tables_block_order_and_text():
    block = render_tables_block(_tables())
    assert block == (
        "#### Title 0\n\n| a |\n| ---: |\n| 0 |\n\n"
        "#### Title 1\n\n| a |\n| ---: |\n| 1 |\n\n"
        "#### Title 2\n\n| a |\n| ---: |\n| 2 |\n\n"
        "#### Title 3\n\n| a |\n| ---: |\n| 3 |\n"
    )
    partial = _tables()
    del partial["falls_per_model"]
    with pytest.raises(DataError, match="no table falls_per_model"):
        render_tables_block(partial)


def test_format_size_and_disk_block():
    assert format_size(int(1.0154 * (1 << 30))) == "1.1 GB"  # du -h rounds up
    assert format_size(1 << 30) == "1.0 GB"
    assert format_size(340 * (1 << 20)) == "340 MB"
    assert format_size(340 * (1 << 20) + 1) == "341 MB"
    assert format_size(12 * 1024) == "12 kB"
    assert format_size(3 * (1 << 20) + 100_000) == "3.1 MB"
    assert format_size(10) == "10 B"
    assert "**1.1 GB**" in render_disk_block("quick", int(1.1 * (1 << 30)))
    assert "du -sh runs/quick" in render_disk_block("quick", 1)


@pytest.mark.skipif(shutil.which("du") is None, reason="needs du")
def test_disk_usage_is_what_du_counts(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "f").write_bytes(b"x" * 50_000)
    (tmp_path / "g").write_bytes(b"y" * 3)
    os.link(tmp_path / "g", tmp_path / "a" / "g_link")  # a hard link counts once
    du = subprocess.run(["du", "-s", "-B1", str(tmp_path)], capture_output=True, text=True)
    assert docs.disk_usage(tmp_path) == int(du.stdout.split()[0])


README = """# x

before (prose may quote `<!-- results:quick:begin -->`: only a marker on its own line counts)
<!-- results:quick:begin -->
old tables
<!-- results:quick:end -->
middle
<!-- results:quick:disk:begin -->
old disk
<!-- results:quick:disk:end -->
<!-- results:thesis:begin -->
thesis stays
<!-- results:thesis:end -->
after
"""


def test_replace_blocks_only_the_given_ones():
    assert set(blocks_of(README)) == {("quick", "tables"), ("quick", "disk"), ("thesis", "tables")}
    new = replace_blocks(README, {("quick", "tables"): "NEW\n", ("quick", "disk"): "D"})
    assert new == README.replace("old tables", "NEW").replace("old disk", "D")
    assert replace_blocks(new, {("quick", "tables"): "NEW\n"}) == new  # idempotent
    broken = README.replace("<!-- results:quick:end -->\n", "")
    with pytest.raises(DataError, match="markers"):
        replace_blocks(broken, {("quick", "tables"): "x"})


def _run(tmp_path: Path, value: str = "11") -> Path:
    run = tmp_path / "runs" / "quick"
    tables = run / "report" / "tables"
    tables.mkdir(parents=True)
    for name in docs.TABLES:
        (tables / f"{name}.md").write_text(T41.replace("11", value).replace("4.1", name))
    (run / "report" / "plots").mkdir()
    (run / "report" / "maps").mkdir()
    for image in ("fig_4_1_expert_time_per_iteration.png", "fig_4_3_falls_per_model.png"):
        (run / "report" / "plots" / image).write_bytes(b"png " + image.encode() + value.encode())
    (run / "report" / "maps" / "rg_iter_01.png").write_bytes(b"old map")
    (run / "report" / "maps" / "rg_iter_02.png").write_bytes(b"map " + value.encode())
    (run / "seed_0").mkdir()
    (run / "seed_0" / "drive.mcap").write_bytes(b"\0" * 100_000)
    return run


def _cli(*args: str) -> int:
    return docs.main(list(args))


def test_docs_writes_blocks_and_pictures_then_check_says_equal(tmp_path, capsys):
    run = _run(tmp_path)
    readme = tmp_path / "README.md"
    readme.write_text(README)
    images = tmp_path / "images"
    common = ["--readme", str(readme), "--images", str(images)]
    assert _cli(str(run), "--check", *common) == 0  # says, does not fail
    said = capsys.readouterr().out
    assert "differs" in said and "block results:quick:" in said and "results:quick:disk" in said
    assert "picture" in said and readme.read_text() == README  # --check wrote nothing
    assert _cli(str(run), "--check", "--exit-code", *common) == 1
    assert _cli(str(run), *common) == 0
    text = readme.read_text()
    assert "#### Table table_4_2_expert_time_per_iteration: Total expert time" in text
    assert "old tables" not in text and "thesis stays" in text
    assert "kB** of disk" in text  # 100 kB of zeros plus the small files
    assert (images / "rg_drive_map.png").read_bytes() == b"map 11"  # the newest iteration's
    assert (images / "fig_4_3_falls_per_model.png").read_bytes().startswith(b"png fig_4_3")
    assert sorted(p.name for p in images.iterdir()) == [
        "fig_4_1_expert_time_per_iteration.png", "fig_4_3_falls_per_model.png",
        "rg_drive_map.png",
    ]  # fmt: skip
    capsys.readouterr()
    assert _cli(str(run), "--check", "--exit-code", *common) == 0
    assert "match" in capsys.readouterr().out
    # a run with other numbers: check names the block and the line that changed
    other = _run(tmp_path / "b", value="12")
    assert _cli(str(other), "--check", *common) == 0
    said = capsys.readouterr().out
    assert "-| t_full | 11 |" in said and "+| t_full | 12 |" in said
    assert "results:quick:disk" not in said  # the same size
    assert docs.NUMBERS_DIFFER_HINT in said  # other numbers: say the commonest cause
    # the same numbers, more on disk: no word about the numbers
    same = _run(tmp_path / "c")
    (same / "seed_0" / "more.mcap").write_bytes(bytes(300_000))
    assert _cli(str(same), "--check", *common) == 0
    said = capsys.readouterr().out
    assert "results:quick:disk" in said and docs.NUMBERS_DIFFER_HINT not in said


def test_docs_errors_are_one_line_and_write_nothing(tmp_path, capsys, monkeypatch):
    readme = tmp_path / "README.md"
    readme.write_text(README)
    common = ["--readme", str(readme), "--images", str(tmp_path / "img")]
    assert _cli(str(tmp_path / "nope"), *common) == 2
    assert "no such run folder" in capsys.readouterr().err
    assert _cli(str(tmp_path / "nope"), "--check", *common) == 0  # says, does not fail
    assert "cannot compare" in capsys.readouterr().out
    assert _cli(str(tmp_path / "nope"), "--check", "--exit-code", *common) == 1
    run = _run(tmp_path)
    (run / "report" / "maps" / "rg_iter_01.png").unlink()
    (run / "report" / "maps" / "rg_iter_02.png").unlink()
    assert _cli(str(run), *common) == 2
    assert "no report/maps/rg_iter_*.png" in capsys.readouterr().err
    assert readme.read_text() == README and not (tmp_path / "img").exists()
    (run / "report" / "maps" / "rg_iter_02.png").write_bytes(b"m")
    other = tmp_path / "R2.md"
    other.write_text("no blocks here\n")
    assert _cli(str(run), "--readme", str(other), "--images", str(tmp_path / "img")) == 2
    assert "no <!-- results:quick:begin -->" in capsys.readouterr().err

    # a failing write leaves the README as it was (atomic: temporary name, then rename)
    def broken(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(atomic.os, "replace", broken)
    assert _cli(str(run), *common) != 0
    assert readme.read_text() == README
    assert [p.name for p in tmp_path.iterdir() if "tmp" in p.name] == []
