"""Bootstrap intervals, IQM and the probability of improvement against hand computations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rgdagger.evaluate import stats as s

# --- the IQM and resamples as counts ---------------------------------------------------------


def test_iqm_hand_computed():
    assert s.iqm([4, 1, 3, 2]) == pytest.approx(2.5)  # cut 1 each end: mean(2, 3)
    assert s.iqm([0, 1, 2, 3, 10, 100, 7, 5]) == pytest.approx(4.25)  # mean(2, 3, 5, 7)
    assert s.iqm([0, 1, 8]) == pytest.approx(3.0)  # fewer than four: nothing cut
    assert s.iqm(np.arange(10.0)) == pytest.approx(4.5)  # cut 2 each end: mean(2..7)
    assert [s.trim_count(n) for n in (1, 3, 4, 7, 8, 10)] == [0, 0, 1, 1, 2, 2]
    with pytest.raises(ValueError, match="no values"):
        s.iqm([])


def test_resample_counts_are_the_drawn_indices():
    counts = s.resample_counts(np.random.default_rng(7), 5, 400)
    draws = np.random.default_rng(7).integers(0, 5, size=(400, 5))
    assert counts.shape == (400, 5) and (counts.sum(axis=1) == 5).all()
    assert (counts == np.stack([np.bincount(d, minlength=5) for d in draws])).all()
    shared = s.shared_counts(0, 400, 5, "k")
    assert shared is s.shared_counts(0, 400, 5, "k") and not shared.flags.writeable
    assert (shared == s.resample_counts(s.key_rng(0, "counts", 5, "k"), 5, 400)).all()


def test_replicates_on_a_fixed_resample_set():
    values = np.array([0.0, 1.0, 5.0, 10.0])
    resamples = [[0, 0, 1, 2], [3, 3, 3, 1], [0, 1, 2, 3]]
    counts = np.stack([np.bincount(r, minlength=4) for r in resamples])
    # by hand: means (0+0+1+5)/4, (10+10+10+1)/4, 16/4; IQM cuts one value at each end:
    # [0, 0, 1, 5] -> mean(0, 1); [1, 10, 10, 10] -> mean(10, 10); [0, 1, 5, 10] -> mean(1, 5)
    assert s.mean_replicates(values, counts).tolist() == pytest.approx([1.5, 7.75, 4.0])
    assert s.iqm_replicates(values, counts).tolist() == pytest.approx([0.5, 10.0, 3.0])
    unsorted = values[[2, 0, 3, 1]]  # the IQM sorts; the order of the units does not matter
    assert s.iqm_replicates(unsorted, counts[:, [2, 0, 3, 1]]).tolist() == pytest.approx(
        [0.5, 10.0, 3.0]
    )


def test_iqm_replicates_match_expanded_resamples():
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 4, 5, 9, 12):
        values = np.round(rng.exponential(2.0, n), 1)  # ties included
        draws = rng.integers(0, n, size=(200, n))
        counts = np.stack([np.bincount(d, minlength=n) for d in draws])
        expected = [s.iqm(values[d]) for d in draws]
        assert s.iqm_replicates(values, counts) == pytest.approx(expected, abs=1e-12)
        assert s.mean_replicates(values, counts) == pytest.approx(values[draws].mean(axis=1))


def test_percentile_interval_interpolates_and_respects_bounds():
    assert s.percentile_interval(np.array([0.0, 1.0, 2.0, 3.0]), 0.5) == pytest.approx(
        (0.75, 2.25)  # positions 0.25 * 3 and 0.75 * 3, linear interpolation
    )
    assert s.percentile_interval(np.arange(101.0), 0.95) == pytest.approx((2.5, 97.5))
    assert s.percentile_interval(np.array([-1.0, 2.0]), 0.9, s.NONNEGATIVE)[0] == 0.0
    with pytest.raises(ValueError, match="confidence"):
        s.percentile_interval(np.arange(3.0), 95)


# --- bootstrap intervals ---------------------------------------------------------------------


def test_bootstrap_of_two_values_by_hand():
    # [0, 4]: a resample's mean is 0 (p 1/4), 2 (1/2) or 4 (1/4), so the 2.5% and 97.5%
    # quantiles of 10,000 resamples are 0 and 4 exactly.
    est = s.bootstrap_estimates([[0.0, 4.0]], resamples=10_000)
    assert est["mean"] == s.Estimate(2.0, 0.0, 4.0)
    assert est["iqm"] == s.Estimate(2.0, 0.0, 4.0)  # n = 2: nothing cut


def test_bootstrap_matches_a_loop_over_the_same_draws():
    x = np.array([3.0, 0.0, 7.5, 1.0, 2.0, 9.0])
    est = s.bootstrap_estimates([x], seed=11, key=("a",), resamples=3000, confidence=0.9)
    # the counts of key ("a", stratum 0) at n = 6, the j-th drawn unit being the j-th smallest
    draws = s.key_rng(11, "counts", 6, "a", 0).integers(0, x.size, size=(3000, x.size))
    ranked = np.sort(x)
    means = ranked[draws].mean(axis=1)
    iqms = np.array([s.iqm(ranked[d]) for d in draws])
    assert (est["mean"].low, est["mean"].high) == pytest.approx(
        tuple(np.quantile(means, [0.05, 0.95]))
    )
    assert (est["iqm"].low, est["iqm"].high) == pytest.approx(
        tuple(np.quantile(iqms, [0.05, 0.95]))
    )
    assert est["mean"].value == pytest.approx(x.mean()) and est["iqm"].value == pytest.approx(
        3.375
    )  # mean(1, 2, 3, 7.5)


def test_stratified_bootstrap_resamples_each_stratum_on_its_own():
    a, b = np.array([0.0, 1.0, 2.0]), np.array([10.0, 20.0])
    est = s.bootstrap_estimates([a, b], seed=5, stratum_keys=["m1", "m2"], resamples=2000)
    da = s.key_rng(5, "counts", 3, "m1").integers(0, 3, size=(2000, 3))  # own stream each
    db = s.key_rng(5, "counts", 2, "m2").integers(0, 2, size=(2000, 2))
    pooled = np.concatenate([a[da], b[db]], axis=1).mean(axis=1)
    assert (est["mean"].low, est["mean"].high) == pytest.approx(
        tuple(np.quantile(pooled, [0.025, 0.975]))
    )
    # every resample keeps three values of a and two of b: the pooled mean stays in
    # [(0*3 + 10*2) / 5, (2*3 + 20*2) / 5] = [4, 9.2]
    assert 4.0 <= est["mean"].low <= est["mean"].high <= 9.2


def test_no_interval_with_one_seed_and_bad_input():
    one = s.bootstrap_estimates([[3.0]])
    assert one["mean"] == s.Estimate(3.0) and not one["mean"].has_interval
    assert s.bootstrap_estimates([[]])["iqm"] == s.Estimate(None)
    assert s.bootstrap_estimates([[1.0, 2.0], [5.0]])["mean"] == s.Estimate(8.0 / 3)
    with pytest.raises(ValueError, match="finite"):
        s.bootstrap_estimates([[1.0, math.nan]])
    with pytest.raises(ValueError, match="resamples"):
        s.bootstrap_estimates([[1.0, 2.0]], resamples=0)
    with pytest.raises(ValueError, match="stratum keys"):
        s.bootstrap_estimates([[1.0, 2.0]], stratum_keys=["a", "b"])


def test_bootstrap_many_is_each_sample_on_its_own():
    rng = np.random.default_rng(8)
    samples = [rng.exponential(1.0, n) for n in (5, 3, 5, 1, 0, 8)]
    many = s.bootstrap_many(samples, seed=3, key=("k",), resamples=2000)
    for x, est in zip(samples, many, strict=True):
        if x.size == 0:
            assert est["mean"] == s.Estimate(None)
            continue
        alone = s.bootstrap_estimates([x], seed=3, key=("k",), stratum_keys=[None],
                                      resamples=2000)  # fmt: skip
        assert est["mean"].value == pytest.approx(alone["mean"].value)
        assert est["mean"].has_interval == (x.size > 1)
    # same key, same size: the same counts, so a sample's interval does not depend on the
    # others (and not on their order)
    again = s.bootstrap_many(samples[::-1], seed=3, key=("k",), resamples=2000)[::-1]
    assert again == many


def test_nonnegative_quantities_never_get_a_negative_bound():
    rng = np.random.default_rng(2)
    for trial in range(200):
        n = int(rng.integers(2, 8))
        falls = rng.poisson(0.4, n).astype(float)  # mostly zeros: the hard case for t
        est = s.bootstrap_estimates([falls], key=(trial,), resamples=500, bounds=s.NONNEGATIVE)
        for e in est.values():
            assert e.low is not None and e.high is not None
            assert 0.0 <= e.low <= e.high
        t = s.student_t_estimate(falls, bounds=s.NONNEGATIVE)
        assert t.low is None or t.low >= 0.0


def test_student_t_is_clipped_to_the_range():
    # [0, 0, 0, 3]: mean 0.75, std 1.5, t(0.975, 3) = 3.182446305 -> 0.75 ± 2.3868
    t = s.student_t_estimate([0.0, 0.0, 0.0, 3.0], bounds=s.NONNEGATIVE)
    assert t.value == pytest.approx(0.75)
    assert t.low == 0.0
    assert t.high == pytest.approx(0.75 + 3.182446305284 * 1.5 / 2, rel=1e-9)
    free = s.student_t_estimate([0.0, 0.0, 0.0, 3.0])
    assert free.low == pytest.approx(0.75 - 3.182446305284 * 1.5 / 2, rel=1e-9)
    assert s.student_t_estimate([2.0]) == s.Estimate(2.0)


def test_key_rng_is_stable_and_keyed():
    a = s.key_rng(0, "rg", 3).integers(0, 1 << 30, 4)
    assert (a == s.key_rng(0, "rg", 3).integers(0, 1 << 30, 4)).all()
    assert not (a == s.key_rng(0, "rg", 4).integers(0, 1 << 30, 4)).all()
    assert not (a == s.key_rng(1, "rg", 3).integers(0, 1 << 30, 4)).all()
    # fixed across processes and versions of this code (sha256 of the key, not hash()):
    assert s.key_rng(0, "rg", 3).integers(0, 1 << 30) == s.key_rng(0, "rg", "3").integers(
        0, 1 << 30
    )


# --- probability of improvement --------------------------------------------------------------


def test_probability_of_improvement_is_mann_whitney_with_ties_half():
    # x = [1, 2, 3], y = [2, 4]: x < y for (1,2), (1,4), (2,4), (3,4); (2,2) a tie -> U = 4.5
    assert s.improvement_probability([[1, 2, 3]], [[2, 4]]) == pytest.approx(4.5 / 6)
    assert s.improvement_probability([[2, 4]], [[1, 2, 3]]) == pytest.approx(1.5 / 6)
    # a second stratum of ties only (0.5) is averaged in, not pooled
    assert s.improvement_probability([[1, 2, 3], [5, 5]], [[2, 4], [5, 5]]) == pytest.approx(
        (0.75 + 0.5) / 2
    )
    assert s.improvement_probability([[0]], [[1]]) == 1.0
    with pytest.raises(ValueError, match="same"):
        s.improvement_probability([[1]], [[1], [2]])


def test_improvement_replicates_on_fixed_resamples():
    x, y = np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0])
    # resample x -> [1, 1, 3], y -> [2, 2]: pairs 1<2 (x4), 3>2 (x2): U = 4 of 6
    cx, cy = np.array([[2, 0, 1]]), np.array([[2, 0]])
    assert s.improvement_replicates([x], [y], [cx], [cy]).tolist() == pytest.approx([4 / 6])
    # x -> [2, 2, 2], y -> [2, 2]: all ties -> 0.5
    cx2, cy2 = np.array([[0, 3, 0]]), np.array([[2, 0]])
    assert s.improvement_replicates([x], [y], [cx2], [cy2]).tolist() == [0.5]


def test_probability_of_improvement_interval():
    x, y = [0.0, 1.0, 1.0, 2.0], [2.0, 3.0, 2.0, 5.0]
    est = s.probability_of_improvement([x], [y], resamples=4000)
    assert est.value == pytest.approx(s.improvement_probability([x], [y]))
    assert 0.0 <= est.low <= est.value <= est.high == 1.0  # x is never worse: the top is 1
    back = s.probability_of_improvement([y], [x], resamples=4000)
    assert back.value == pytest.approx(1.0 - est.value)
    one = s.probability_of_improvement([[1.0]], [[2.0, 3.0]])
    assert one == s.Estimate(1.0)


# --- Student t (kept as the named alternative) -----------------------------------------------


def test_student_t_quantiles():
    for p in (0.9, 0.975, 0.995):
        assert s.student_t_ppf(p, 1) == pytest.approx(math.tan(math.pi * (p - 0.5)), rel=1e-10)
        assert s.student_t_ppf(p, 2) == pytest.approx(
            (2 * p - 1) / math.sqrt(2 * p * (1 - p)), rel=1e-10
        )
    assert s.student_t_ppf(0.975, 9) == pytest.approx(2.262157162798, rel=1e-9)
    assert s.student_t_ppf(0.975, 1e7) == pytest.approx(1.959964, abs=1e-5)
    assert s.student_t_ppf(0.025, 4) == pytest.approx(-s.student_t_ppf(0.975, 4))
    assert s.student_t_cdf(s.student_t_ppf(0.8, 5), 5) == pytest.approx(0.8, abs=1e-12)
    with pytest.raises(ValueError, match="quantile"):
        s.student_t_ppf(1.0, 3)
    with pytest.raises(ValueError, match="degrees"):
        s.student_t_ppf(0.9, 0)


def test_ci_half_width():
    assert s.ci_half_width(1.0, 3) == pytest.approx(2.4841377118, rel=1e-9)
    assert s.ci_half_width(1.0, 1) is None
    assert s.ci_half_width(None, 5) is None


def test_interval_spec_checks_and_describes():
    assert s.IntervalSpec().describe() == (
        "95% percentile-bootstrap intervals (10,000 resamples of the seeds)"
    )
    assert s.IntervalSpec(s.STUDENT_T).describe() == "95% Student-t intervals of the mean"
    with pytest.raises(ValueError, match="method"):
        s.IntervalSpec("bca")
    with pytest.raises(ValueError, match="resamples"):
        s.IntervalSpec(resamples=0)


def test_few_units_give_the_same_intervals_as_the_expanded_resamples():
    # three units: 10 distinct resamples, weighted instead of expanded; numpy's quantiles of
    # the expanded replicates are the reference
    for n, x in ((3, [0.0, 1.5, 4.0]), (5, [2.0, 2.0, 3.0, 7.0, 1.0])):
        est = s.bootstrap_many([x], seed=2, key=("few",), resamples=5000, confidence=0.9)[0]
        counts = s.shared_counts(2, 5000, n, "few")
        ranked = np.sort(np.asarray(x))
        means = counts @ ranked / n
        iqms = s.iqm_weights(counts) @ ranked
        assert (est["mean"].low, est["mean"].high) == pytest.approx(
            tuple(np.quantile(means, [0.05, 0.95])), abs=1e-12
        )
        assert (est["iqm"].low, est["iqm"].high) == pytest.approx(
            tuple(np.quantile(iqms, [0.05, 0.95])), abs=1e-12
        )
