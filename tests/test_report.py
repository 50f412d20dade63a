"""Report tables, plots and report.md from a synthetic step index with known numbers."""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path

import polars as pl
import pytest

from rgdagger.datasets.index import index_logs
from rgdagger.datasets.log import LogWriter
from rgdagger.datasets.records import RunMetadata, TrackInfo
from rgdagger.datasets.synthetic import (
    arc_track,
    synthetic_frame,
    synthetic_steps,
    write_synthetic_log,
)
from rgdagger.datasets.track import Track
from rgdagger.errors import DataError
from rgdagger.evaluate import plots
from rgdagger.evaluate import tables as r
from rgdagger.evaluate.__main__ import main as evaluate_cli
from rgdagger.evaluate.logs import split_index
from rgdagger.evaluate.metrics import eval_metrics, train_metrics
from rgdagger.evaluate.stats import IntervalSpec

DT = 0.2
SPEED = 20.0 / 3.6
T975_2 = 4.302652729749  # t(0.975, 2)


def drive(
    algorithm: str,
    seed: int,
    iteration: int,
    kind: str,
    controller: str,
    queried: str,
    falls: int = 0,
) -> pl.DataFrame:
    """One single-track drive; the first `falls` steps are falls."""
    n = len(controller)
    q = [c == "1" for c in queried]
    return pl.DataFrame(
        {
            "track_index": [0] * n,
            "step": list(range(n)),
            "controller": ["expert" if c == "E" else "novice" for c in controller],
            "expert_queried": q,
            "expert_steer": [0.5 if x else None for x in q],
            "novice_mean": [0.25] * n,
            "fall": [i < falls for i in range(n)],
            "speed": [SPEED] * n,
            "dt": [DT] * n,
            "file": [f"{algorithm}/s{seed}/i{iteration}/{kind}.mcap"] * n,
            "file_sha256": [f"{seed:064d}"] * n,
            "algorithm": [algorithm] * n,
            "iteration": [iteration] * n,
            "seed": [seed] * n,
            "kind": [kind] * n,
        },
        schema_overrides={"expert_steer": pl.Float64, "iteration": pl.Int32, "seed": pl.Int64},
    )


def synthetic_index(seeds: tuple[int, ...]) -> pl.DataFrame:
    """bc: expert drives all 10 steps. rg: seed + iteration expert steps of 10, queried only
    then. Test drives of 20 steps: bc falls 10 - iteration, rg falls seed + iteration."""
    frames = []
    for s in seeds:
        for i in range(3):
            frames.append(drive("bc", s, i, "train", "E" * 10, "1" * 10))
            e = 10 if i == 0 else s + i
            frames.append(
                drive("rg", s, i, "train", "N" * (10 - e) + "E" * e, "0" * (10 - e) + "1" * e)
            )
            frames.append(drive("bc", s, i, "test", "N" * 20, "1" * 20, falls=10 - i))
            frames.append(drive("rg", s, i, "test", "N" * 20, "0" * 20, falls=s + i))
    return pl.concat(frames)


@pytest.fixture(scope="module")
def three_seeds() -> tuple[pl.DataFrame, pl.DataFrame]:
    index = synthetic_index((1, 2, 3))
    return train_metrics(index), eval_metrics(index)


def test_format_number():
    assert r.format_number(3000.0000000002) == "3000"
    assert r.format_number(46.4213) == "46.42"
    assert r.format_number(0.0012, 2) == "1.2e-03"
    assert r.format_number(0.0) == "0"
    assert r.format_number(None) == r.MISSING
    assert r.format_number(float("nan")) == r.MISSING
    assert r.format_mean(2.0, 1.0) == "2 ± 1"
    assert r.format_mean(2.5, None) == "2.50"
    assert r.format_mean(1392.0, 3.61) == "1392.00 ± 3.61"
    assert r.format_interval(1.5, 2.5) == "[1.50, 2.50]"
    assert r.format_interval(2.0, 2.5) == "[2.00, 2.50]"  # side by side: the same decimals
    assert r.format_interval(2.0, 4.0) == "[2, 4]"
    assert r.format_interval(2.0, None) == r.MISSING
    assert r.format_estimate(1.4, 1.0, 1.8) == "1.40 [1.00, 1.80]"
    assert r.format_estimate(3.0, None, None) == "3"


def test_markdown_table():
    text = r.markdown_table(["a", "b|c"], [["x", "1"], ["y", "2"]])
    assert text.splitlines() == ["| a | b\\|c |", "| :--- | ---: |", "| x | 1 |", "| y | 2 |"]
    with pytest.raises(ValueError, match="2 cells"):
        r.markdown_table(["a", "b"], [["x"]])


def test_table_4_1_numbers(three_seeds):
    train, _ = three_seeds
    table = r.total_expert_time_table(train)
    frame = table.frame
    assert frame.get_column("mode").to_list() == ["t_limited", "t_full"]
    # bc: 2 iterations (base left out) x 10 steps x 0.2 s = 4 s, every seed
    assert frame.get_column("bc").to_list() == pytest.approx([4.0, 4.0])
    assert frame.get_column("bc_std").to_list() == pytest.approx([0.0, 0.0])
    # rg, seed s: 0.2 * ((s + 1) + (s + 2)) -> 1.0, 1.4, 1.8: mean 1.4, std 0.4
    assert frame.get_column("rg").to_list() == pytest.approx([1.4, 1.4])
    assert frame.get_column("rg_std").to_list() == pytest.approx([0.4, 0.4])
    # three seeds: a resample of one value thrice has probability 1/27 > 2.5%, so the
    # bootstrap interval runs from the smallest to the largest seed
    assert frame.get_column("rg_mean_low").to_list() == pytest.approx([1.0, 1.0])
    assert frame.get_column("rg_mean_high").to_list() == pytest.approx([1.8, 1.8])
    assert frame.get_column("rg_iqm").to_list() == pytest.approx([1.4, 1.4])  # n < 4: the mean
    assert frame.get_column("rg_n_seeds").to_list() == [3, 3]
    assert frame.get_column("resamples").to_list() == [10_000, 10_000]
    md = table.markdown
    assert md.splitlines()[0] == "| Mode | Behavior Cloning | RG-DAgger |"
    assert "| t_full | 4 ± 0 | 1.40 ± 0.40 |" in md
    assert "| t_full: mean, 95% CI | [4, 4] | [1.00, 1.80] |" in md
    assert "| t_full: IQM [95% CI] | 4 [4, 4] | 1.40 [1.00, 1.80] |" in md
    assert "| Seeds | 3 | 3 |" in md
    assert "3 seeds" in table.caption and "iteration(s) 0 left out" in table.caption
    assert "10,000 resamples" in table.caption and "fewer than 5 seeds" in table.caption


def test_table_4_1_student_t_option(three_seeds):
    train, _ = three_seeds
    table = r.total_expert_time_table(train, spec=IntervalSpec("student-t"))
    low = table.frame.get_column("rg_mean_low")[1]
    assert low == pytest.approx(1.4 - T975_2 * 0.4 / math.sqrt(3))
    assert "| t_full: mean, 95% CI | [4, 4] | [0.41, 2.39] |" in table.markdown
    assert "Student-t" in table.caption
    assert table.frame.get_column("resamples").to_list() == [0, 0]


def test_table_4_1_with_base_included(three_seeds):
    train, _ = three_seeds
    frame = r.total_expert_time_table(train, exclude_iterations=()).frame
    assert frame.get_column("bc").to_list() == pytest.approx([6.0, 6.0])
    assert frame.get_column("rg").to_list() == pytest.approx([3.4, 3.4])


def test_one_seed_has_no_spread_or_interval():
    index = synthetic_index((2,))
    table = r.total_expert_time_table(train_metrics(index))
    assert table.frame.get_column("rg").to_list() == pytest.approx([1.4, 1.4])
    assert table.frame.get_column("rg_std").null_count() == 2
    assert table.frame.get_column("rg_mean_low").null_count() == 2
    assert "CI" not in table.markdown and "±" not in table.markdown
    assert "[" not in table.markdown
    assert "one seed: intervals over seeds are unavailable" in table.caption
    falls = r.falls_summary_table(eval_metrics(index))
    assert falls.markdown.splitlines()[0] == (
        "| DAgger variant | Mean (Average) | Standard deviation |"
    )
    assert "unavailable" in falls.caption
    drives = r.eval_drives_table(eval_metrics(index))
    assert "[" not in drives.markdown and "unavailable" in drives.caption
    poi = r.improvement_table(eval_metrics(index))
    assert "| RG-DAgger | Behavior Cloning | 1 | 2 | 1, 1 |" in poi.markdown
    assert "unavailable" in poi.caption


def test_table_4_2_numbers(three_seeds):
    train, _ = three_seeds
    table = r.expert_time_per_iteration_table(train)
    frame = table.frame
    assert frame.get_column("iteration").to_list() == [0, 1, 2]
    assert frame.get_column("bc_t_full").to_list() == pytest.approx([2.0, 2.0, 2.0])
    # rg at iteration 1: 0.2 * (s + 1) -> 0.4, 0.6, 0.8
    assert frame.get_column("rg_t_full").to_list() == pytest.approx([2.0, 0.6, 0.8])
    assert frame.get_column("rg_t_limited").to_list() == pytest.approx([2.0, 0.6, 0.8])
    assert frame.get_column("rg_t_full_std")[1] == pytest.approx(0.2)
    # iteration 1, seeds 0.4, 0.6, 0.8 s: the interval runs from the least to the most
    assert (
        frame.get_column("rg_t_full_mean_low")[1],
        frame.get_column("rg_t_full_mean_high")[1],
    ) == pytest.approx((0.4, 0.8))
    assert "| 1 | 2 ± 0 | 2 ± 0 | 0.60 ± 0.20 | 0.60 ± 0.20 |" in table.markdown


def test_table_4_3_numbers(three_seeds):
    _, test = three_seeds
    table = r.falls_summary_table(test)
    rows = {row["algorithm"]: row for row in table.frame.iter_rows(named=True)}
    # rg, seed s: models 1, 2 fall s + 1, s + 2 -> mean s + 1.5, std sqrt(0.5)
    rg = rows["rg"]
    assert rg["models"] == 2 and rg["n_seeds"] == 3
    assert rg["mean_falls"] == pytest.approx(3.5)
    assert rg["std_falls"] == pytest.approx(math.sqrt(0.5))
    assert rg["mean_falls_std_over_seeds"] == pytest.approx(1.0)
    # pooled falls [2, 3, 4] (model 1) and [3, 4, 5] (model 2): IQM cuts one at each end ->
    # mean(3, 3, 4, 4); each model's three seeds are resampled on their own, so the mean of
    # a resample lies in [(2*3 + 3*3)/6, (4*3 + 5*3)/6] = [2.5, 4.5]
    assert rg["iqm_falls"] == pytest.approx(3.5)
    assert 2.5 <= rg["mean_falls_low"] < 3.5 < rg["mean_falls_high"] <= 4.5
    assert 2.5 <= rg["iqm_falls_low"] < 3.5 < rg["iqm_falls_high"] <= 4.5
    assert rg["total_falls"] == pytest.approx(7.0)
    # totals 5, 7, 9 over three seeds: from the smallest to the largest (see Table 4.1)
    assert (rg["total_falls_low"], rg["total_falls_high"]) == (5.0, 9.0)
    assert rg["resamples"] == 10_000
    # bc: models fall 9, 8 in every seed
    assert rows["bc"]["mean_falls"] == pytest.approx(8.5)
    assert rows["bc"]["mean_falls_std_over_seeds"] == pytest.approx(0.0)
    assert (rows["bc"]["mean_falls_low"], rows["bc"]["mean_falls_high"]) == (8.5, 8.5)
    line = next(x for x in table.markdown.splitlines() if x.startswith("| RG-DAgger"))
    assert line.startswith("| RG-DAgger | 3.50 | 0.71 | [") and line.endswith("| 3 |")
    assert "stratified by model" in table.caption
    t = r.falls_summary_table(test, spec=IntervalSpec("student-t"))
    assert "| RG-DAgger | 3.50 | 0.71 | [1.02, 5.98] | 3.50 | 3 |" in t.markdown


def test_probability_of_improvement_table(three_seeds):
    _, test = three_seeds
    table = r.improvement_table(test)
    # models 1, 2: rg falls s + i (2..5), bc 10 - i (9, 8): rg always has fewer
    assert "| RG-DAgger | Behavior Cloning | 1 | [1, 1] | 2 | 3, 3 |" in table.markdown
    pairs = {(x, y): p for x, y, p in table.frame.select("x", "y", "p").rows()}
    assert pairs == {("bc", "rg"): 0.0, ("rg", "bc"): 1.0}
    assert "ties counted half" in table.caption


def test_falls_per_model_and_test_drive_tables(three_seeds):
    _, test = three_seeds
    frame = r.falls_per_model_table(test).frame
    assert frame.get_column("iteration").to_list() == [0, 1, 2]
    assert frame.get_column("bc").to_list() == pytest.approx([10.0, 9.0, 8.0])
    assert frame.get_column("rg").to_list() == pytest.approx([2.0, 3.0, 4.0])  # mean of s + i
    drives = r.eval_drives_table(test).frame
    bc0 = drives.filter((pl.col("algorithm") == "bc") & (pl.col("iteration") == 0)).row(
        0, named=True
    )
    assert bc0["novice_mse_mean"] == pytest.approx(0.0625)  # (0.25 - 0.5) ** 2
    assert bc0["falls_per_km_mean"] == pytest.approx(10 / (20 * DT * SPEED / 1000))
    rg0 = drives.filter((pl.col("algorithm") == "rg") & (pl.col("iteration") == 0)).row(
        0, named=True
    )
    assert rg0["novice_mse_mean"] is None  # rg's test drives were never labelled


def test_control_switches_table(three_seeds):
    train, _ = three_seeds
    rows = {
        row["algorithm"]: row for row in r.control_switches_table(train).frame.iter_rows(named=True)
    }
    assert rows["bc"]["switches_mean"] == 0 and rows["bc"]["mean_takeover_s_mean"] is None
    # rg: one takeover per iteration, none handed back (the run ends with the track)
    assert rows["rg"]["takeovers_mean"] == 2 and rows["rg"]["handbacks_mean"] == 0
    assert rows["rg"]["mean_takeover_s_mean"] == pytest.approx((0.5 + 0.7 + 0.9) / 3)


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_write_report(tmp_path):
    index = synthetic_index((1, 2, 3))
    config = {"rules": {"beta0": 0.75}, "seed": 1}
    out = r.write_report(tmp_path / "rep", index, index, config, seeds=[1, 2, 3])
    assert out == tmp_path / "rep" / "report.md"
    text = out.read_text()
    assert "Seeds: 1, 2, 3 (3 seeds)." in text and "Seeds found" not in text
    assert '"beta0": 0.75' in text
    links = re.findall(r"\]\(([^)]+)\)", text)
    assert len(links) >= 2 * 8 + len(plots.FIGURE_FILES) + 2
    assert "seeds are the unit of replication" in text
    assert "**Warning: 3 seeds back these intervals**" in text
    assert "10,000 resamples" in text and "probability_of_improvement.csv" in text
    for link in links:
        assert (out.parent / link).is_file(), link
    for key, name in plots.FIGURE_FILES.items():
        png = out.parent / "plots" / name
        assert f"plots/{name}" in text, key
        assert png.stat().st_size > 5000
        assert png_size(png) == (
            round(plots.FIGSIZE[0] * plots.DPI),
            round(plots.FIGSIZE[1] * plots.DPI),
        )
    csv = pl.read_csv(out.parent / "tables" / "table_4_1_total_expert_time.csv")
    assert csv.get_column("rg").to_list() == pytest.approx([1.4, 1.4])
    sources = pl.read_csv(out.parent / "tables" / "sources.csv")
    assert sources.height == 2 * 2 * 3 * 3  # algorithms x kinds x iterations x seeds
    leftovers = [p for p in out.parent.rglob("*") if p.name.startswith(".")]
    assert leftovers == []


def test_report_is_byte_identical_for_the_same_logs(tmp_path):
    # (the logs in another order and the index cache: the test below, on real logs)
    index = synthetic_index((1, 2, 3))
    first = r.write_report(tmp_path / "a", index, index, {}, seeds=[1, 2, 3]).parent
    second = r.write_report(tmp_path / "b", index, index, {}, seeds=[1, 2, 3]).parent
    assert _tree(first) == _tree(second)
    other = r.write_report(tmp_path / "c", index, index, {}, seeds=[1, 2, 3],
                           spec=IntervalSpec(seed=1)).parent  # fmt: skip
    assert _tree(other).keys() == _tree(first).keys()


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}  # fmt: skip


def test_report_from_logs_is_the_same_whatever_the_index_cache(tmp_path):
    logs = []
    for seed in (0, 1):
        # the shared base drive: one file that every algorithm's rows point to
        logs.append(write_synthetic_log(tmp_path / "logs" / f"base_{seed}.mcap", n_tracks=1,
                    steps_per_track=12, seed=seed, iteration=0, algorithm="base"))  # fmt: skip
        for alg in ("rg", "vanilla"):
            for it in (1, 2):
                logs.append(write_synthetic_log(tmp_path / "logs" / f"{alg}_{seed}_{it}.mcap",
                            n_tracks=1, steps_per_track=12, seed=seed, iteration=it,
                            algorithm=alg))  # fmt: skip
                logs.append(_test_log(tmp_path / "logs" / f"{alg}_{seed}_{it}_test.mcap",
                                      alg, seed, it))  # fmt: skip
    cache = tmp_path / "cache"
    trees = []
    for name, paths, kwargs in (
        ("none", logs, {"use_cache": False}),
        ("cold", logs, {"cache_dir": cache}),
        ("warm", list(reversed(logs)), {"cache_dir": cache}),
    ):
        index = index_logs(paths, **kwargs)
        assert all(s.cached for s in index.logs) == (name == "warm")
        train, test = split_index(index.frame)
        out = r.write_report(tmp_path / name, train, test, {}, seeds=[0, 1]).parent
        trees.append(_tree(out))
    assert trees[0] == trees[1] == trees[2]
    assert b"probability_of_improvement" in trees[0]["report.md"]


def _test_log(path: Path, algorithm: str, seed: int, iteration: int) -> Path:
    """A test drive's log (one track of kind 'test') with some falls."""
    arc = arc_track(0, seed)
    track = Track(f"test-{seed:04d}", "test", seed, arc.points, arc.heading, arc.width, arc.theme)
    meta = RunMetadata(algorithm=algorithm, iteration=iteration, seed=seed, dt=0.2,
                       tracks=(TrackInfo.of(track),))  # fmt: skip
    with LogWriter(path, meta, clock=lambda: 1.7e9) as w:
        w.begin_track(track, 0, 0.0)
        for rec in synthetic_steps([track], 15, 0.2, seed=seed + 10 * iteration, iteration=0):
            w.write_step(rec, synthetic_frame(rec.step))
    return path


def test_five_seeds_have_no_warning(tmp_path):
    index = synthetic_index((1, 2, 3, 4, 5))
    text = r.write_report(tmp_path, index, index, {}, seeds=[1, 2, 3, 4, 5]).read_text()
    assert "5 seeds" in text and "Warning" not in text and "rough" not in text


def test_one_seed_report_says_intervals_are_unavailable(tmp_path):
    index = synthetic_index((2,))
    out = r.write_report(tmp_path, index, index, {}, seeds=[2])
    text = out.read_text()
    assert "**One seed: intervals over seeds are unavailable**" in text
    assert "95% CI" not in text and "IQM" not in text.split("## Tables")[1].split("## Figures")[0]
    csv = pl.read_csv(tmp_path / "tables" / "table_4_3_falls.csv")
    assert csv.get_column("mean_falls_low").null_count() == csv.height


def test_write_report_one_side_and_errors(tmp_path):
    index = synthetic_index((1,))
    train_only = index.filter(pl.col("kind") == "train")
    out = r.write_report(tmp_path, train_only, train_only, {}, seeds=[7])
    text = out.read_text()
    assert "Seeds found in the logs: 1." in text
    assert "Table 4.1" in text and "Table 4.3" not in text
    assert (tmp_path / "plots" / plots.FIGURE_FILES["fig_4_2"]).is_file()
    assert not (tmp_path / "plots" / plots.FIGURE_FILES["fig_4_3"]).exists()
    with pytest.raises(DataError, match="no training drives and no test drives"):
        r.write_report(tmp_path / "x", index.clear(), index.clear(), {}, seeds=[])


def test_plot_one_seed_and_empty(tmp_path):
    index = synthetic_index((1,))
    path = plots.plot_falls_per_model(eval_metrics(index), tmp_path / "f.png")
    assert png_size(path) == (800, 450)
    empty = plots.plot_total_falls(eval_metrics(index.clear()), tmp_path / "e.png")
    assert empty.stat().st_size > 0


def test_report_command_interval_options(tmp_path, capsys):
    logs = tmp_path / "logs"
    for seed in (0, 1):
        for alg in ("rg", "vanilla"):
            write_synthetic_log(logs / f"{alg}_{seed}.mcap", n_tracks=1, steps_per_track=10,
                                seed=seed, iteration=1, algorithm=alg)  # fmt: skip
            _test_log(logs / f"{alg}_{seed}_test.mcap", alg, seed, 1)
    rc = evaluate_cli(["report", str(logs), "--out", str(tmp_path / "t"), "--intervals",
                       "student-t"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    text = (tmp_path / "t" / "report.md").read_text()
    assert "95% Student-t intervals of the mean over seeds" in text
    rc = evaluate_cli(["report", str(logs), "--out", str(tmp_path / "b"), "--resamples", "500"])
    assert rc == 0
    assert "500 resamples" in (tmp_path / "b" / "report.md").read_text()
    rc = evaluate_cli(["report", str(logs), "--out", str(tmp_path / "x"), "--resamples", "0"])
    assert rc == 2 and "resamples must be a positive integer" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


# --- the report's Config section, CSV rounding, sources order (#17) ----------------------------


def _log_with_config(path: Path, algorithm: str, seed: int, iteration: int, config: dict) -> Path:
    arc = arc_track(0, seed)
    track = Track(f"train-{seed:04d}", "train", seed, arc.points, arc.heading, arc.width,
                  arc.theme)  # fmt: skip
    meta = RunMetadata(algorithm=algorithm, iteration=iteration, seed=seed, dt=0.2,
                       config=config, tracks=(TrackInfo.of(track),))  # fmt: skip
    with LogWriter(path, meta, clock=lambda: 1.7e9) as w:
        w.begin_track(track, 0, 0.0)
        for rec in synthetic_steps([track], 12, 0.2, seed=seed, iteration=iteration):
            w.write_step(rec, synthetic_frame(rec.step))
    return path


def _config_json(report: str) -> dict:
    import json

    return json.loads(report.split("## Config")[1].split("```json\n")[1].split("```")[0])


def test_the_config_section_is_the_runs_own_config(tmp_path, capsys):
    from rgdagger.config import config_dict, load_config

    run = config_dict(load_config(overrides=["tracks.train_seconds=15.0", "train.epochs=8"]))
    logs = tmp_path / "logs"
    for seed in (0, 1):
        _log_with_config(logs / f"rg_{seed}.mcap", "rg", seed, 1, dict(run, seed=seed))
    # without --config: the config the logs recorded (before: the built-in defaults,
    # tracks.train_seconds 30 and train.epochs 30)
    assert evaluate_cli(["report", str(logs), "--out", str(tmp_path / "a")]) == 0
    assert "warning" not in capsys.readouterr().err
    text = (tmp_path / "a" / "report.md").read_text()
    config = _config_json(text)
    assert config["tracks"]["train_seconds"] == 15.0 and config["train"]["epochs"] == 8
    assert f"The run's config, from the logs' metadata ({logs / 'rg_0.mcap'})." in text
    assert "Keys that differ between the logs: seed." in text
    # with --config/--set: that config, and a warning where the logs' differ
    assert evaluate_cli(["report", str(logs), "--out", str(tmp_path / "b"),
                         "--set", "train.epochs=30"]) == 0  # fmt: skip
    err = capsys.readouterr().err
    assert err.count("warning:") == 1
    assert "recorded in 2 inputs" not in err and f"recorded in {logs / 'rg_0.mcap'} and " in err
    assert "tracks.train_seconds 30.0 here, 15.0 recorded; train.epochs 30 here, 8 recorded" in err
    text = (tmp_path / "b" / "report.md").read_text()
    assert _config_json(text)["train"]["epochs"] == 30
    assert "The run's config, from --set train.epochs=30." in text


@pytest.mark.parametrize(
    ("column", "rounding"),
    [
        ("t_full", ("decimals", 3)), ("rg_t_limited_mean_low", ("decimals", 3)),
        ("drive_s", ("decimals", 3)), ("mean_takeover_s_iqm", ("decimals", 3)),
        ("expert_s_mean", ("decimals", 3)), ("distance_m_mean_high", ("decimals", 3)),
        ("falls_per_km_mean", ("significant", 7)), ("novice_mse_std", ("significant", 7)),
        ("mean_falls", ("significant", 7)), ("rg", ("significant", 7)),
        ("probability", ("significant", 7)),
    ],
)  # fmt: skip
def test_csv_rounding_by_column_kind(column, rounding):
    assert r.csv_rounding(column) == rounding


def test_csv_values_are_rounded_to_what_they_mean(tmp_path):
    import numpy as np

    assert r.round_significant(np.array([90.00000000000011, 333.33333333333337,
                                         5.999999999999999, 0.028452161950209547, 0.0,
                                         -0.26666666666666666, 123456789.0]), 7).tolist() == [
        90.0, 333.3333, 6.0, 0.02845216, 0.0, -0.2666667, 123456800.0,
    ]  # fmt: skip
    assert r.round_significant(np.array([1 / 3]), 6).tolist() == [0.333333]
    frame = pl.DataFrame({
        "t_full_mean": [90.00000000000011, None, 5.8000000000000007],
        "falls_per_km": [5.999999999999999, float("nan"), 1.0 / 3.0],
        "distance_m": [333.33333333333337, 1.0, 0.0006],
        "steps": [1, 2, 3], "algorithm": ["rg", "bc", "hg"],
    })  # fmt: skip
    path = r.write_csv(frame, tmp_path / "x.csv")
    assert path.read_text().splitlines() == [
        "t_full_mean,falls_per_km,distance_m,steps,algorithm",
        "90.0,6.0,333.333,1,rg",
        ",NaN,1.0,2,bc",
        "5.8,0.3333333,0.001,3,hg",
    ]


def test_report_csvs_carry_no_float_noise(tmp_path):
    index = synthetic_index((1, 2, 3))
    out = r.write_report(tmp_path / "rep", index, index, {}, seeds=[1, 2, 3]).parent
    for csv in sorted((out / "tables").glob("*.csv")):
        for cell in csv.read_text().replace("\n", ",").split(","):
            if "." in cell and cell.replace(".", "").replace("-", "").isdigit():
                digits = cell.lstrip("-0.").replace(".", "")
                assert len(digits) <= 7, (csv.name, cell)


def test_sources_are_in_the_runs_order_whatever_the_input_order():
    rows = []
    for seed in (10, 2):
        for alg in ("rg", "bc", "vanilla"):
            for it, kind in ((1, "test"), (1, "train"), (0, "train")):
                rows.append((f"runs/x/seed_{seed}/{alg}/iter_0{it}/{kind}.mcap", f"{seed}{alg}",
                             alg, seed, it, kind, 5))  # fmt: skip
    cols = ["file", "file_sha256", "algorithm", "seed", "iteration", "kind", "steps"]
    frame = pl.DataFrame(rows, schema=cols, orient="row")
    ordered = r.sources_order(frame)
    keys = list(zip(ordered["seed"], ordered["algorithm"], ordered["iteration"], ordered["kind"],
                    strict=True))  # fmt: skip
    # seed 2 before seed 10 (numbers, not text), algorithms in report order, train before test
    assert keys[:4] == [(2, "bc", 0, "train"), (2, "bc", 1, "train"), (2, "bc", 1, "test"),
                        (2, "vanilla", 0, "train")]  # fmt: skip
    assert keys[-1] == (10, "rg", 1, "test")
    assert ordered.equals(r.sources_order(frame.sample(fraction=1.0, shuffle=True, seed=3)))
