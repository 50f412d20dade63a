"""Metrics over the step index, on synthetic frames with hand-computed answers."""

from __future__ import annotations

import math

import numpy as np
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


# --- aggregation over seeds ------------------------------------------------------------------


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
    assert out.columns == [
        "algorithm", "iteration", "n_seeds", "resamples",
        *m.stat_columns("t_full"), *m.stat_columns("mse"),
    ]  # fmt: skip
    assert out.get_column("algorithm").to_list() == ["bc", "rg"]
    bc, rg = out.rows(named=True)
    assert rg["n_seeds"] == 3 and rg["resamples"] == 10_000
    assert rg["t_full_mean"] == pytest.approx(2.0) and rg["t_full_iqm"] == pytest.approx(2.0)
    assert rg["t_full_std"] == pytest.approx(1.0)
    # [1, 2, 3]: a resample of three 1s (or 3s) has probability 1/27 = 3.7% > 2.5%, so the
    # percentile interval of 10,000 resamples runs from the smallest to the largest value.
    assert (rg["t_full_mean_low"], rg["t_full_mean_high"]) == (1.0, 3.0)
    assert (rg["t_full_iqm_low"], rg["t_full_iqm_high"]) == (1.0, 3.0)
    # mse: the null is left out, n = 2: [0.5, 1.5], each extreme with probability 1/4
    assert rg["mse_mean"] == pytest.approx(1.0)
    assert rg["mse_std"] == pytest.approx(math.sqrt(0.5))
    assert (rg["mse_mean_low"], rg["mse_mean_high"]) == (0.5, 1.5)
    # one seed: the mean only, no spread and no interval
    assert bc["n_seeds"] == 1 and bc["t_full_mean"] == 30.0 and bc["resamples"] == 0
    assert bc["t_full_std"] is None and bc["t_full_mean_low"] is None
    assert bc["t_full_iqm"] == 30.0 and bc["t_full_iqm_high"] is None


def test_aggregate_seeds_student_t_option_is_clipped_at_zero():
    per_seed = pl.DataFrame({"algorithm": ["rg"] * 3, "iteration": [1] * 3, "v": [1, 2, 3]})
    out = m.aggregate_seeds(per_seed, ["v"], method="student-t").row(0, named=True)
    half = 4.302652729749 / math.sqrt(3)  # t(0.975, 2) * std 1 / sqrt(3) = 2.484
    assert out["v_mean_low"] == 0.0  # 2 - 2.484 < 0: a count cannot be negative
    assert out["v_mean_high"] == pytest.approx(2.0 + half, rel=1e-9)
    assert out["v_iqm_low"] is None and out["resamples"] == 0
    free = m.aggregate_seeds(per_seed, ["v"], method="student-t", bounds=(-math.inf, math.inf))
    assert free.get_column("v_mean_low")[0] == pytest.approx(2.0 - half, rel=1e-9)
    ninety = m.aggregate_seeds(per_seed, ["v"], confidence=0.9, method="student-t").row(
        0, named=True
    )
    assert ninety["v_mean_high"] == pytest.approx(
        2.0 + m.stats.student_t_ppf(0.95, 2) / math.sqrt(3)
    )
    with pytest.raises(ValueError, match="confidence"):
        m.aggregate_seeds(per_seed, ["v"], confidence=95)
    with pytest.raises(ValueError, match="method"):
        m.aggregate_seeds(per_seed, ["v"], method="bca")


def test_aggregate_seeds_is_deterministic_and_independent_of_other_groups():
    rng = np.random.default_rng(4)
    per_seed = pl.DataFrame(
        {
            "algorithm": np.repeat(["rg", "vanilla", "bc"], 6),
            "iteration": np.ones(18, np.int64),
            "seed": np.tile(np.arange(6), 3),
            "falls": rng.exponential(3.0, 18),  # continuous: every resample count shows
        }
    )
    out = m.aggregate_seeds(per_seed, ["falls"])
    assert out.equals(
        m.aggregate_seeds(per_seed.sample(fraction=1.0, shuffle=True, seed=1), ["falls"])
    )
    alone = m.aggregate_seeds(per_seed.filter(pl.col("algorithm") == "rg"), ["falls"])
    assert alone.row(0) == out.filter(pl.col("algorithm") == "rg").row(0)
    other = m.aggregate_seeds(per_seed, ["falls"], seed=1)
    assert not other.equals(out)  # the seed is the bootstrap's
    for row in out.iter_rows(named=True):
        assert 0 <= row["falls_mean_low"] <= row["falls_mean"] <= row["falls_mean_high"]


def test_aggregate_seeds_stratified_over_models():
    # rg: models 1 and 2 over seeds 0..2; pooled mean of [1, 2, 2, 3, 0, 1] and its IQM
    # (6 values, one cut at each end: mean(1, 1, 2, 2)); std over seeds of the seed means
    # (1.5, 2.5, 0.5) = 1.
    test = pl.DataFrame(
        {
            "algorithm": ["rg"] * 6,
            "seed": [0, 0, 1, 1, 2, 2],
            "iteration": [1, 2] * 3,
            "falls": [1, 2, 2, 3, 0, 1],
        }
    )
    row = m.aggregate_seeds(test, ["falls"], by=("algorithm",), strata="iteration").row(
        0, named=True
    )
    assert row["n_seeds"] == 3
    assert row["falls_mean"] == pytest.approx(1.5) and row["falls_iqm"] == pytest.approx(1.5)
    assert row["falls_std"] == pytest.approx(1.0)
    # every resample keeps three falls of model 1 (from {0, 1, 2}) and three of model 2
    # (from {1, 2, 3}): the pooled mean lies in [(0*3 + 1*3)/6, (2*3 + 3*3)/6] = [0.5, 2.5]
    assert 0.5 <= row["falls_mean_low"] < 1.5 < row["falls_mean_high"] <= 2.5
    with pytest.raises(DataError, match="seed"):
        m.aggregate_seeds(test.drop("seed"), ["falls"], by=("algorithm",), strata="iteration")


def test_improvement_matrix_hand_computed():
    # model 1: rg falls [0, 1], vanilla [1, 3] -> pairs 0<1, 0<3, 1=1 (half), 1<3: 3.5 / 4
    # model 2: rg [2, 2], vanilla [2, 2] -> all ties: 0.5. Mean over models: 0.6875.
    test = pl.DataFrame(
        {
            "algorithm": ["rg"] * 4 + ["vanilla"] * 4 + ["rg", "vanilla"],
            "seed": [0, 0, 1, 1] * 2 + [0, 0],
            "iteration": [1, 2, 1, 2] * 2 + [0, 0],
            "falls": [0, 2, 1, 2, 1, 2, 3, 2, 9, 0],
        }
    )
    out = m.improvement_matrix(test)  # the base model (iteration 0) is left out
    assert out.columns == list(m.IMPROVEMENT_COLUMNS)
    assert out.select("x", "y").rows() == [("vanilla", "rg"), ("rg", "vanilla")]
    back, forth = out.rows(named=True)
    assert forth["p"] == pytest.approx(0.6875) and back["p"] == pytest.approx(0.3125)
    assert forth["models"] == 2 and forth["seeds_x"] == 2 and forth["resamples"] == 10_000
    assert 0.0 <= forth["p_low"] <= forth["p"] <= forth["p_high"] <= 1.0
    assert back["p_low"] == pytest.approx(1 - forth["p_high"])
    assert back["p_high"] == pytest.approx(1 - forth["p_low"])
    with_base = m.improvement_matrix(test, exclude_iterations=()).row(1, named=True)
    assert with_base["models"] == 3  # model 0 has one seed each: no interval
    assert with_base["p"] == pytest.approx((0.875 + 0.5 + 0.0) / 3) and with_base["p_low"] is None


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


def test_copies_of_the_shared_base_drive_stay_apart():
    # split_index gives the one base file to every algorithm: the copies sit side by side
    # with the same file name and must count as separate drives, in either order.
    base = make_drive(["NNEENE"], algorithm="rg", iteration=0, file="base.mcap")
    alone = m.train_metrics(base).row(0, named=True)
    assert (alone["takeovers"], alone["handbacks"]) == (2, 1)
    copies = [base, base.with_columns(pl.lit("vanilla").alias("algorithm"))]
    for frames in (copies, copies[::-1]):
        out = m.train_metrics(pl.concat(frames))
        assert out.get_column("takeovers").to_list() == [2, 2]
        assert out.get_column("handbacks").to_list() == [1, 1]
        assert out.get_column("t_full").to_list() == pytest.approx([0.6, 0.6])
