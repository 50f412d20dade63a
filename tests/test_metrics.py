"""Metrics over the step index, on synthetic frames with hand-computed answers."""

from __future__ import annotations

import math

import polars as pl
import pytest

from rgdagger.datasets.log import steps_to_frame
from rgdagger.datasets.synthetic import arc_track, synthetic_steps
from rgdagger.errors import DataError
from rgdagger.evaluate import metrics as m

DT = 0.2  # 5 Hz
SPEED = 20.0 / 3.6  # m/s


def make_drive(
    tracks: list[str],
    *,
    algorithm: str = "rg",
    seed: int = 1,
    iteration: int = 1,
    kind: str = "train",
    queried: list[str] | None = None,
    falls: tuple[int, ...] = (),
    novice: list[float | None] | None = None,
    expert: list[float | None] | None = None,
    file: str | None = None,
) -> pl.DataFrame:
    """A step index of one drive: `tracks` are controller strings ("E" expert, "N" novice);
    `queried` strings of "1"/"0" (default: queried exactly when the expert controls)."""
    controller = [c for t in tracks for c in t]
    n = len(controller)
    track_index = [i for i, t in enumerate(tracks) for _ in t]
    track_step = [j for t in tracks for j in range(len(t))]
    q = [c == "1" for s in queried for c in s] if queried else [c == "E" for c in controller]
    assert len(q) == n
    expert = expert if expert is not None else [0.1 if qq else None for qq in q]
    novice = novice if novice is not None else [0.0] * n
    file = file or f"{algorithm}/seed{seed}/iter_{iteration:02d}/{kind}.mcap"
    return pl.DataFrame(
        {
            "track_index": track_index,
            "track_id": [f"{kind}-{i}" for i in track_index],
            "step": list(range(n)),
            "track_step": track_step,
            "sim_time": [i * DT for i in range(n)],
            "controller": ["expert" if c == "E" else "novice" for c in controller],
            "expert_queried": q,
            "expert_steer": expert,
            "novice_mean": novice,
            "novice_var": [None] * n,
            "applied_steer": [0.0] * n,
            "fall": [i in falls for i in range(n)],
            "speed": [SPEED] * n,
            "dt": [DT] * n,
            "file": [file] * n,
            "file_sha256": ["0" * 64] * n,
            "algorithm": [algorithm] * n,
            "iteration": [iteration] * n,
            "seed": [seed] * n,
            "kind": [kind] * n,
        },
        schema_overrides={
            "expert_steer": pl.Float64,
            "novice_mean": pl.Float64,
            "novice_var": pl.Float64,
            "iteration": pl.Int32,
            "seed": pl.Int64,
        },
    )


# Two tracks at 5 Hz. Track 0: N N E E E N N E E N; track 1: E E N E N.
# Expert steps: 5 + 3 = 8 -> t_full = 1.6 s. Queried: 6 + 3 = 9 -> t_limited = 1.8 s.
# Takeovers: track 0 at steps 2 and 7, track 1 at its step 3 (its opening E run is not one,
# nor is the N -> E change across the track boundary) -> 3. Handbacks: 5, 9; 12, 14 -> 4.
# Expert time after takeovers: 0.6 + 0.4 + 0.2 = 1.2 s over 3 takeovers -> 0.4 s.
TRACKS = ["NNEEENNEEN", "EENEN"]
QUERIED = ["1011100110", "11010"]


def test_train_metrics_hand_computed():
    index = make_drive(TRACKS, queried=QUERIED, falls=(4, 12))
    row = m.train_metrics(index).row(0, named=True)
    assert row["algorithm"] == "rg" and row["seed"] == 1 and row["iteration"] == 1
    assert row["steps"] == 15
    assert row["drive_s"] == pytest.approx(3.0)
    assert row["distance_m"] == pytest.approx(15 * DT * SPEED)
    assert row["t_full"] == pytest.approx(1.6)
    assert row["t_limited"] == pytest.approx(1.8)
    assert row["falls"] == 2
    assert (row["takeovers"], row["handbacks"], row["switches"]) == (3, 4, 7)
    assert row["takeover_s"] == pytest.approx(1.2)
    assert row["mean_takeover_s"] == pytest.approx(0.4)


def test_row_order_does_not_matter():
    index = make_drive(TRACKS, queried=QUERIED, falls=(4, 12))
    shuffled = index.sample(fraction=1.0, shuffle=True, seed=3)
    assert m.train_metrics(shuffled).equals(m.train_metrics(index))


def test_expert_control_counts_as_queried():
    # A log that says "not queried" on an expert-controlled step still costs expert time.
    index = make_drive(["NEEN"], queried=["0000"])
    row = m.train_metrics(index).row(0, named=True)
    assert row["t_limited"] == pytest.approx(0.4) == pytest.approx(row["t_full"])


def test_behavior_cloning_has_no_takeovers():
    index = make_drive(["EEEEE", "EEEEE"], algorithm="bc")
    row = m.train_metrics(index).row(0, named=True)
    assert row["t_full"] == pytest.approx(2.0)
    assert row["t_limited"] == pytest.approx(2.0)
    assert (row["takeovers"], row["handbacks"], row["switches"]) == (0, 0, 0)
    assert row["mean_takeover_s"] is None


def test_takeover_run_is_cut_at_track_end():
    # Takeover at step 2, the run lasts to the end of track 0 (3 steps); track 1 opens with E.
    row = m.train_metrics(make_drive(["NNEEE", "EN"])).row(0, named=True)
    assert (row["takeovers"], row["handbacks"]) == (1, 1)
    assert row["mean_takeover_s"] == pytest.approx(0.6)


def test_groups_and_files_sum():
    a = make_drive(["NNEE"], file="a.mcap")
    b = make_drive(["ENNN"], file="b.mcap")  # same drive key, second file: opening E only
    other = make_drive(["EEEE"], iteration=2)
    test_rows = make_drive(["EEEE"], kind="test")
    out = m.train_metrics(pl.concat([other, a, b, test_rows]))
    assert out.select("iteration").to_series().to_list() == [1, 2]
    first = out.row(0, named=True)
    assert first["steps"] == 8
    assert first["t_full"] == pytest.approx(0.6)
    assert (first["takeovers"], first["handbacks"]) == (1, 1)
    assert first["mean_takeover_s"] == pytest.approx(0.4)


def test_rows_sorted_by_algorithm_order():
    frames = [make_drive(["E"], algorithm=a) for a in ("zzz", "rg", "bc", "vanilla")]
    out = m.train_metrics(pl.concat(frames))
    assert out.get_column("algorithm").to_list() == ["bc", "vanilla", "rg", "zzz"]


def test_eval_metrics_hand_computed():
    # 10 steps; labels at steps 0, 1, 2 (errors 0.1, -0.3, -0.2); step 3 has a label but no
    # novice output and is skipped. MSE = (0.01 + 0.09 + 0.04) / 3.
    novice = [0.1, 0.2, -0.3, None, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    expert = [0.0, 0.5, -0.1, 0.7, None, None, None, None, None, None]
    index = make_drive(
        ["N" * 10],
        kind="test",
        iteration=3,
        falls=(2, 7),
        novice=novice,
        expert=expert,
        queried=["1111000000"],
    )
    row = m.eval_metrics(index).row(0, named=True)
    assert row["iteration"] == 3 and row["steps"] == 10
    assert row["distance_m"] == pytest.approx(10 * DT * SPEED)
    assert row["falls"] == 2
    assert row["falls_per_km"] == pytest.approx(2 / (10 * DT * SPEED / 1000))
    assert row["labelled_steps"] == 3
    assert row["novice_mse"] == pytest.approx(0.14 / 3)


def test_eval_metrics_without_labels_has_null_mse():
    index = make_drive(["NNN"], kind="test", queried=["000"])
    row = m.eval_metrics(index).row(0, named=True)
    assert row["labelled_steps"] == 0 and row["novice_mse"] is None


def test_missing_columns_and_bad_controller_raise():
    index = make_drive(["NE"])
    with pytest.raises(DataError, match="expert_queried"):
        m.train_metrics(index.drop("expert_queried"))
    with pytest.raises(DataError, match="novice_mean"):
        m.eval_metrics(index.drop("novice_mean"))
    bad = index.with_columns(pl.lit("pilot").alias("controller"))
    with pytest.raises(DataError, match="pilot"):
        m.train_metrics(bad)


def test_empty_index_gives_empty_frame_with_columns():
    index = make_drive(["NE"]).clear()
    out = m.train_metrics(index)
    assert out.is_empty() and out.columns == [*m.GROUP_KEYS, *m.TRAIN_VALUES]
    assert m.eval_metrics(index).columns == [*m.GROUP_KEYS, *m.TEST_VALUES]


# --- Student t and aggregation ---------------------------------------------------------------


def test_student_t_quantiles():
    for p in (0.9, 0.975, 0.995):
        assert m.student_t_ppf(p, 1) == pytest.approx(math.tan(math.pi * (p - 0.5)), rel=1e-10)
        assert m.student_t_ppf(p, 2) == pytest.approx(
            (2 * p - 1) / math.sqrt(2 * p * (1 - p)), rel=1e-10
        )
    assert m.student_t_ppf(0.975, 9) == pytest.approx(2.262157162798, rel=1e-9)
    assert m.student_t_ppf(0.975, 1e7) == pytest.approx(1.959964, abs=1e-5)
    assert m.student_t_ppf(0.025, 4) == pytest.approx(-m.student_t_ppf(0.975, 4))
    assert m.student_t_cdf(m.student_t_ppf(0.8, 5), 5) == pytest.approx(0.8, abs=1e-12)
    with pytest.raises(ValueError, match="quantile"):
        m.student_t_ppf(1.0, 3)
    with pytest.raises(ValueError, match="degrees"):
        m.student_t_ppf(0.9, 0)


def test_ci_half_width():
    assert m.ci_half_width(1.0, 3) == pytest.approx(2.4841377118, rel=1e-9)
    assert m.ci_half_width(1.0, 1) is None
    assert m.ci_half_width(None, 5) is None
    assert m.ci_suffix(0.95) == "ci95" and m.ci_suffix(0.9) == "ci90"


def test_aggregate_seeds_known_sample():
    per_seed = pl.DataFrame(
        {
            "algorithm": ["rg"] * 3 + ["bc"],
            "iteration": [1, 1, 1, 1],
            "seed": [1, 2, 3, 1],
            "t_full": [1.0, 2.0, 3.0, 30.0],
            "mse": [0.5, None, 1.5, 2.0],
        }
    )
    out = m.aggregate_seeds(per_seed, ["t_full", "mse"])
    assert out.get_column("algorithm").to_list() == ["bc", "rg"]
    bc, rg = out.rows(named=True)
    assert rg["n_seeds"] == 3
    assert rg["t_full_mean"] == pytest.approx(2.0)
    assert rg["t_full_std"] == pytest.approx(1.0)
    assert rg["t_full_ci95"] == pytest.approx(4.302652729749 / math.sqrt(3), rel=1e-9)
    # mse: nulls skipped, n = 2: mean 1, std sqrt(0.5), t(0.975, 1) * std / sqrt(2)
    assert rg["mse_mean"] == pytest.approx(1.0)
    assert rg["mse_std"] == pytest.approx(math.sqrt(0.5))
    assert rg["mse_ci95"] == pytest.approx(12.706204736174 * math.sqrt(0.5) / math.sqrt(2))
    # one seed: the mean only, no spread and no interval
    assert bc["n_seeds"] == 1 and bc["t_full_mean"] == 30.0
    assert bc["t_full_std"] is None and bc["t_full_ci95"] is None


def test_aggregate_seeds_other_confidence():
    per_seed = pl.DataFrame({"algorithm": ["rg"] * 3, "iteration": [1] * 3, "v": [1, 2, 3]})
    out = m.aggregate_seeds(per_seed, ["v"], confidence=0.9)
    assert out.get_column("v_ci90")[0] == pytest.approx(m.student_t_ppf(0.95, 2) / math.sqrt(3))
    with pytest.raises(ValueError, match="confidence"):
        m.aggregate_seeds(per_seed, ["v"], confidence=95)


def _per_drive(rows: list[tuple[str, int, int, float, float]]) -> pl.DataFrame:
    index = pl.concat(
        [
            make_drive(
                ["E" * e + "N" * (10 - e)],
                algorithm=a,
                seed=s,
                iteration=i,
                queried=["1" * q + "0" * (10 - q)],
            )
            for a, s, i, e, q in rows
        ]
    )
    return m.train_metrics(index)


def test_expert_time_totals_exclude_base_by_default():
    # vanilla: queried every step; expert steps 10 (base), 6, 4 -> t_full 2.0 s without base
    train = _per_drive(
        [("vanilla", 1, 0, 10, 10), ("vanilla", 1, 1, 6, 10), ("vanilla", 1, 2, 4, 10)]
    )
    row = m.expert_time_totals(train).row(0, named=True)
    assert row["iterations"] == 2
    assert row["t_full"] == pytest.approx(2.0)
    assert row["t_limited"] == pytest.approx(4.0)
    everything = m.expert_time_totals(train, exclude_iterations=()).row(0, named=True)
    assert everything["iterations"] == 3 and everything["t_full"] == pytest.approx(4.0)


def test_falls_per_seed():
    test = pl.DataFrame(
        {
            "algorithm": ["rg"] * 4,
            "seed": [1] * 4,
            "iteration": [0, 1, 2, 3],
            "falls": [50, 2, 4, 9],
        }
    )
    row = m.falls_per_seed(test).row(0, named=True)
    assert row["models"] == 3 and row["total_falls"] == 15
    assert row["mean_falls"] == pytest.approx(5.0)
    assert row["std_falls"] == pytest.approx(math.sqrt(((2 - 5) ** 2 + 1 + 4**2) / 2))
    assert m.falls_per_seed(test, exclude_iterations=()).row(0, named=True)["total_falls"] == 65


def test_display_names():
    assert m.display_name("rg_doubt") == "RG-DAgger + doubt"
    assert m.display_name("bc") == "Behavior Cloning"
    assert m.display_name("mine") == "mine"
    assert m.algorithm_order({"rg", "mine", "bc", "hg"}) == ["bc", "rg", "hg", "mine"]


def test_step_order_detection_and_split_files():
    a = make_drive(["NNEE"], file="a.mcap")
    b = make_drive(["NENE"], file="b.mcap")
    in_order = pl.concat([b, a])  # contiguous, in step order: kept as it is (no sort)
    kept = m._in_step_order(in_order)
    assert kept.drop("_block").equals(in_order)
    assert kept.get_column("_block").to_list() == [0] * 4 + [1] * 4
    split = pl.concat([a.head(2), b, a.tail(2)])  # file a in two blocks: sorted
    fixed = m._in_step_order(split)
    assert fixed.get_column("file").to_list() == ["a.mcap"] * 4 + ["b.mcap"] * 4
    assert fixed.get_column("step").to_list() == [0, 1, 2, 3] * 2
    assert m._in_step_order(pl.concat([a.reverse(), b])).get_column("step")[0] == 0
    assert m.train_metrics(split).equals(m.train_metrics(pl.concat([a, b])))
    row = m.train_metrics(split).row(0, named=True)
    # a: takeover at 2 (run 0.4 s); b: takeovers at 1 and 3, handback at 2 (runs 0.2 s each)
    assert (row["takeovers"], row["handbacks"]) == (3, 1)
    assert row["mean_takeover_s"] == pytest.approx(0.8 / 3)


def test_step_gap_breaks_the_sequence():
    # Steps 2..3 lost (a damaged chunk): N N | E E N -> the E after the gap is no takeover.
    index = make_drive(["NNNNEEN"]).filter(~pl.col("step").is_in([2, 3]))
    row = m.train_metrics(index).row(0, named=True)
    assert (row["takeovers"], row["handbacks"]) == (0, 1)
    assert row["t_full"] == pytest.approx(0.4) and row["mean_takeover_s"] is None


def test_switches_match_the_reader_flags():
    """Contract: the derived switches equal the sums of the reader's takeover/handback."""
    tracks = [arc_track(i, seed=4) for i in range(3)]
    # gaps, as in a damaged log: the reader derives its flags from the steps it could read
    kept = [s for s in synthetic_steps(tracks, 40, seed=4) if s.step not in (15, 16, 61)]
    frame = steps_to_frame(kept, 0.2)
    index = frame.with_columns(
        file=pl.lit("x.mcap"),
        algorithm=pl.lit("rg"),
        iteration=pl.lit(1, pl.Int32),
        seed=pl.lit(4, pl.Int64),
        kind=pl.lit("train"),
    )
    row = m.train_metrics(index).row(0, named=True)
    assert row["takeovers"] == index.get_column("takeover").sum() > 0
    assert row["handbacks"] == index.get_column("handback").sum() > 0
    expert = index.filter(pl.col("controller") == "expert").get_column("dt").sum()
    assert row["t_full"] == pytest.approx(expert)
