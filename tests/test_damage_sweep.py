"""Many damaged copies of one log (byte flips, truncations, zeroed ranges at seeded random
offsets), every command run on each: a clear error, or output equal to the good log's on the
steps it reports, never exit 0 with other data and no warning. Recovered files pass an
independent MCAP reader (the ``mcap`` package, CRCs checked, every message decoded by its
embedded schema)."""

from __future__ import annotations

import json
import random
import shutil
import warnings
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from rgdagger.datasets import mcapio
from rgdagger.datasets.__main__ import main as datasets_main
from rgdagger.datasets.log import LogReader, LogWarning
from rgdagger.datasets.synthetic import write_synthetic_log
from rgdagger.errors import LogError
from tests.test_log_integrity import independent_read, rerun_check

SEED = 19
N_COPIES = 240


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    return write_synthetic_log(tmp_path_factory.mktemp("log") / "drive.mcap", steps_per_track=20)


@pytest.fixture(scope="module")
def truth(good):
    """What the good log holds: step records, frame bytes, events, metadata, attachments."""
    with LogReader(good) as r:
        steps = {s.step: s for s in r.steps()}
        frames = {s: bytes(r.frame_bytes(s)) for s in r.frame_steps()}
        return steps, frames, r.events(), r.metadata, r.attachments()


def damaged_copies(good: Path, n: int = N_COPIES, seed: int = SEED):
    """(name, bytes) of ``n`` damaged copies: a quarter each byte flips, truncations, zeroed
    ranges anywhere and zeroed ranges starting just after a chunk's record header (the case
    that read as an empty chunk), at offsets drawn from ``random.Random(seed)``."""
    data = good.read_bytes()
    chunks = [c.offset for c in mcapio.scan(data).chunks]
    rng = random.Random(seed)
    for i in range(n):
        kind = ("flip", "cut", "zero", "chunk")[i % 4]
        copy = bytearray(data)
        if kind == "flip":
            for _ in range(rng.randint(1, 4)):
                copy[rng.randrange(len(copy))] ^= 1 << rng.randrange(8)
            what = "flip"
        elif kind == "cut":
            at = rng.randrange(len(copy))
            copy = copy[:at]
            what = f"cut{at}"
        else:
            at = rng.randrange(len(copy)) if kind == "zero" else rng.choice(chunks) + 9
            length = rng.choice((8, 40, 300, 3000, 12000))
            copy[at : at + length] = bytes(len(copy[at : at + length]))
            what = f"zero{at}+{length}"
        if bytes(copy) != data:
            yield f"{i:03d}-{what}", bytes(copy)


def _check_reader(path: Path, truth, *, allow: bool) -> str:
    """Open ``path``; 'error', 'same' (all of the good log, no warning) or 'subset' (a warned
    subset). Fails when data differ from the good log's or a difference goes unwarned."""
    steps, frames, events, meta, atts = truth
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", LogWarning)
        try:
            r = LogReader(path, allow_damaged=allow)
        except LogError as exc:
            assert str(path) in str(exc)
            return "error"
        try:  # opening reads no frame chunk (schema 1.1): a reader of frames checks them
            r.verify_frames()
        except LogError as exc:
            r.close()
            assert str(path) in str(exc)
            return "error"
    with r:
        got = r.steps()
        for s in got:
            assert s == steps.get(s.step), (path.name, s.step)
        got_frames = {s: bytes(r.frame_bytes(s)) for s in r.frame_steps()}
        for s, b in got_frames.items():
            assert b == frames.get(s), (path.name, s)
        got_events = r.events()
        for e in got_events:
            assert e in events, (path.name, e)
        assert r.metadata == meta, path.name  # never another run's facts
        got_atts = r.attachments()
        for key, att in got_atts.items():
            assert att == atts.get(key), (path.name, key)
        whole = (
            len(got) == len(steps) and got_frames == frames and got_events == events
            and got_atts == atts
        )  # fmt: skip
        warned = bool(caught) and bool(r.report.problems)
    if not whole:
        assert warned, f"{path.name}: {len(got)} of {len(steps)} steps read without a warning"
        return "subset"
    return "subset" if warned else "same"


def test_every_damaged_copy_reads_right_or_says_why(good, truth, tmp_path):
    seen = {"error": 0, "same": 0, "subset": 0}
    for name, data in damaged_copies(good):
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(data)
        outcome = _check_reader(path, truth, allow=True)
        seen[outcome] += 1
        strict = _check_reader(path, truth, allow=False)
        assert strict in ("error", "same"), name
        path.unlink()
    assert seen["subset"] > N_COPIES // 3  # most damage is read around, not refused


# --- every command -------------------------------------------------------------------------

_FILE_COLUMNS = ("file", "file_sha256", "takeover", "handback")
"""Columns left out of the comparison: the file's name and hash, and the switches (derived:
a gap in step numbers starts a new track, so no switch is counted across lost steps)."""


def _run(main, argv, capsys) -> tuple[int, str, str]:
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def _refused(code: int, err: str, path: Path) -> bool:
    """Exit 2 with one clear `error:` line naming the file, no traceback."""
    assert code == 2 and "Traceback" not in err, err
    assert any(line.startswith("error: ") and path.name in line for line in err.splitlines())
    return True


def _good_outputs(good: Path, tmp: Path, capsys):
    code, out, _ = _run(datasets_main, ["info", "--json", str(good)], capsys)
    assert code == 0
    info = json.loads(out)
    ix = tmp / "good.parquet"
    code, _, _ = _run(
        datasets_main, ["index", str(good), "--no-cache", "--out", str(ix)], capsys
    )  # fmt: skip
    assert code == 0
    return info, pl.read_parquet(ix).drop(_FILE_COLUMNS)


def test_every_command_on_damaged_copies_reads_right_or_says_why(good, truth, tmp_path, capsys):
    from rgdagger.evaluate.__main__ import main as evaluate_main

    good_info, good_index = _good_outputs(good, tmp_path, capsys)
    good_rows = {row["step"]: row for row in good_index.to_dicts()}
    good_dir = tmp_path / "good-report"
    assert evaluate_main(["report", str(good), "--out", str(good_dir)]) == 0
    capsys.readouterr()
    good_report = [  # sources.csv names the file and its sha256, which differ
        p.relative_to(good_dir) for p in good_dir.rglob("*.csv") if p.name != "sources.csv"
    ]
    outcomes: dict[str, dict[str, int]] = {}

    def count(command: str, what: str) -> None:
        outcomes.setdefault(command, {}).setdefault(what, 0)
        outcomes[command][what] += 1

    for name, data in damaged_copies(good, n=120, seed=SEED + 1):
        path = tmp_path / f"{name}.mcap"
        path.write_bytes(data)

        code, out, err = _run(datasets_main, ["info", "--json", str(path)], capsys)
        if code != 0:
            count("info", "error") if _refused(code, err, path) else None
        else:
            info = json.loads(out)
            if "warning: " in err:
                assert not info["complete"] and info["problems"], name
                count("info", "warned")
            else:
                assert {**info, "file": ""} == {**good_info, "file": ""}, name
                count("info", "same")

        ix = tmp_path / "ix.parquet"
        code, out, err = _run(
            datasets_main, ["index", str(path), "--no-cache", "--out", str(ix)], capsys
        )  # fmt: skip
        if code != 0:
            count("index", "error") if _refused(code, err, path) else None
        else:
            rows = pl.read_parquet(ix).drop(_FILE_COLUMNS).to_dicts()
            framed = 0
            for row in rows:
                want = good_rows[row["step"]]
                # a damaged frame chunk costs its steps their frames (schema 1.1), not the steps
                assert row == {**want, "has_frame": row["has_frame"]}, (name, row["step"])
                framed += row["has_frame"] != want["has_frame"]
            if len(rows) != len(good_rows) or framed:
                assert "warning: " in err, name
            count("index", "warned" if "warning: " in err else "same")
            ix.unlink()
        strict = _run(datasets_main, ["index", str(path), "--no-cache", "--strict"], capsys)
        assert strict[0] == 2 or "warning: " not in err, name

        fixed = tmp_path / "fixed.mcap"
        code, out, err = _run(datasets_main, ["recover", str(path), "-o", str(fixed)], capsys)
        if code != 0:
            _refused(code, err, path)
            assert not fixed.exists()
            count("recover", "error")
        else:
            independent_read(fixed)
            if int(name[:3]) % 12 == 0:
                rerun_check(fixed)  # and Rerun's importer
            with LogReader(fixed) as r:  # complete and undamaged, a subset of the good log
                assert r.report.complete, name
                got = r.steps()
                assert all(s == truth[0][s.step] for s in got), name
                if len(got) != len(truth[0]):
                    assert "the file was complete" not in out, name
            count("recover", "ok")
            fixed.unlink()

        if int(name[:3]) % 12 == 0:  # the slower commands on every twelfth copy
            ds = tmp_path / "ds"
            code, out, err = _run(
                datasets_main, ["build", str(path), "--select", "rg", "--out", str(ds),
                                "--no-cache", "--no-progress"], capsys,
            )  # fmt: skip
            if code == 0:
                manifest = pl.read_parquet(ds / "manifest.parquet")
                frames = np.load(ds / "frames.npy", mmap_mode="r")
                if manifest.height != good_index.filter(pl.col("has_frame")).height:
                    assert "warning: " in err, name
                with LogReader(good) as r:
                    for row, step in enumerate(manifest["step"].to_list()[:10]):
                        assert np.array_equal(frames[row], r.frame(step)), (name, step)
                count("build", "ok")
            else:
                count("build", "error") if code == 2 and "error: " in err else None
                assert code == 2, err
            for p in sorted(ds.glob("*")) if ds.exists() else []:
                p.unlink()
            report = tmp_path / "report"
            code, out, err = _run(evaluate_main, ["report", str(path), "--out", str(report)],
                                  capsys)  # fmt: skip
            if code == 0:
                if "warning: " not in err:  # nothing skipped: the good log's report
                    for f in good_report:
                        assert (report / f).read_bytes() == (good_dir / f).read_bytes(), name
                count("report", "ok")
                shutil.rmtree(report)
            else:
                _refused(code, err, path)
                count("report", "error")
            rrd = tmp_path / "r.rrd"
            code, out, err = _run(
                evaluate_main, ["replay", str(path), "--rrd", str(rrd), "--quiet"], capsys
            )  # fmt: skip
            if code == 0:
                assert rrd.is_file()
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", LogWarning)
                    try:
                        damaged = LogReader(path, allow_damaged=True).report.damaged
                    except LogError:
                        damaged = True
                assert not damaged or "warning: " in err, name
                rrd.unlink()
                count("replay", "ok")
            else:
                _refused(code, err, path)
                count("replay", "error")
        path.unlink()
    assert outcomes["recover"].get("ok", 0) > 60, outcomes
    assert outcomes["index"].get("warned", 0) > 60, outcomes
