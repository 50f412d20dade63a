"""A rule's threshold for an expert-time budget, from logged step columns: pure, no I/O.

The budget ``F`` is the share of the steps on which the expert should have control (t_full /
drive time). Every search here works on the columns a drive logs (:class:`StepArrays` and the
expert's labels) and returns a :class:`Calibration`: the ``[rules]`` values found and the
share they give on these steps. One documented knob per rule:

- ``vanilla``: β0 for the configured λ, so that β_N = λ^N β0 = F (clipped at 1). The expected
  share is β_N whatever the states.
- ``ensemble``: τ and χ at the same tail count: the largest k such that
  #(d > τ_k or v > χ_k) is nearest to F·n, where τ_k and χ_k are the (k+1)-th largest logged
  discrepancy ‖mean − a_exp‖² and variance (each alone would hand over at most k steps). Both
  criteria of the thesis's Algorithm 3 stay in use.
- ``safe``: the P(unsafe) threshold at the (k+1)-th largest logged P(unsafe), k = round(F·n).
  τ, which defines the safety head's labels, is left as it is: it changes what the head
  learns, not how often the rule hands over.
- ``rg`` and ``rg_doubt``: one scale s on the probLane/probOrient tables, p = min(1, s·max(lane,
  orient)) (times the familiarity factor for rg_doubt). z is uniform, so the expected share is
  mean(min(1, s·m)·f), piecewise linear and increasing in s: solved exactly.
- ``hg`` and ``bc`` have no threshold of their own to set (:class:`NothingToCalibrate`).

Thresholds are strict (``>``), so a threshold equal to a logged value does not hand that step
over; where a budget cannot be reached (e.g. all P(unsafe) equal), the share achieved says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rgdagger.algorithms import ALGORITHMS, CALIBRATED
from rgdagger.collect.rule_types import StepArrays
from rgdagger.config.collect import RulesConfig
from rgdagger.errors import ConfigError, DataError

SMALLEST_THRESHOLD = float(np.nextafter(0.0, 1.0))
"""τ and χ must be positive: a threshold below every logged value becomes this."""


class NothingToCalibrate(ConfigError):
    """The rule has no hyperparameter an expert-time budget could set."""


class MissingInputs(DataError):
    """The logs lack a column (or values of it) that the rule's calibration needs."""


@dataclass(frozen=True)
class Calibration:
    """What a budget gives one rule on some logged steps."""

    rule: str
    budget: float
    """The target share of steps with the expert in control."""
    values: dict[str, float]
    """``[rules]`` keys -> the values found."""
    predicted: float
    """The share of these steps the expert would control (the expectation over z for the
    rules that draw one)."""
    steps: int
    note: str = ""
    """How the values were found; why the budget was not reached."""
    extra: dict[str, float] = field(default_factory=dict)
    """Numbers of the search worth a table column (e.g. the tail count k)."""


# --- the searches, on plain arrays ------------------------------------------------------------


def threshold_above(values: np.ndarray, k: int) -> float:
    """The (k+1)-th largest of ``values`` (k = 0: the largest), so #(values > it) <= k; below
    all of them for k >= n (-inf)."""
    if k >= len(values):
        return -math.inf
    return float(np.sort(values)[::-1][k])


def union_tail_thresholds(d: np.ndarray, v: np.ndarray, target: float) -> tuple[float, float, int]:
    """(τ, χ, count): τ and χ at the same tail count k, the k whose union count
    #(d > τ_k or v > χ_k) is nearest to ``target`` (ties: the smaller k)."""
    n = len(d)
    d_desc, v_desc = np.sort(d)[::-1], np.sort(v)[::-1]

    def count(k: int) -> int:
        tau = d_desc[k] if k < n else -math.inf
        chi = v_desc[k] if k < n else -math.inf
        return int(np.count_nonzero((d > tau) | (v > chi)))

    lo, hi = 0, n  # the smallest k with count(k) >= target, by bisection (count is monotone)
    while lo < hi:
        mid = (lo + hi) // 2
        if count(mid) >= target:
            hi = mid
        else:
            lo = mid + 1
    k = lo
    if k > 0 and abs(count(k - 1) - target) <= abs(count(k) - target):
        k -= 1
    tau = float(d_desc[k]) if k < n else -math.inf
    chi = float(v_desc[k]) if k < n else -math.inf
    return tau, chi, count(k)


def solve_scale(m: np.ndarray, w: np.ndarray, share: float) -> tuple[float, float]:
    """(s, achieved): the smallest s >= 0 with mean(min(1, s·m)·w) = ``share``, exactly.

    ``m`` in [0, 1] (the larger RG signal), ``w`` in [0, 1] (the familiarity factor; 1 for RG).
    Steps with m·w = 0 never hand over; when ``share`` is beyond mean(w over m > 0) (every
    such step saturated), s is the smallest that saturates them all."""
    n = len(m)
    live = (m > 0) & (w > 0)
    mm, ww = m[live], w[live]
    if n == 0 or mm.size == 0:
        return 1.0, 0.0
    order = np.argsort(-mm, kind="stable")  # saturates first at the largest m
    mm, ww = mm[order], ww[order]
    target = share * n
    # with the j largest saturated (s in [1/m_j, 1/m_{j+1}]): sum = W_j + s · R_j
    sat_w = np.concatenate([[0.0], np.cumsum(ww)])  # W_j
    rest = np.concatenate([np.cumsum((mm * ww)[::-1])[::-1], [0.0]])  # R_j = sum_{i>=j} m_i w_i
    for j in range(mm.size + 1):
        lo = 0.0 if j == 0 else 1.0 / mm[j - 1]
        hi = math.inf if j == mm.size else 1.0 / mm[j]
        if rest[j] == 0.0:
            continue
        s = (target - sat_w[j]) / rest[j]
        if lo <= s <= hi:
            return float(max(s, 0.0)), float(target / n)
    s = 1.0 / float(mm[-1])
    return s, float(sat_w[-1] / n)


def share_scaled(m: np.ndarray, w: np.ndarray, s: float) -> float:
    """mean(min(1, s·m)·w) over steps with m > 0: the expected share of expert control."""
    if len(m) == 0:
        return 0.0
    return float(np.mean(np.where(m > 0, np.minimum(1.0, s * m) * w, 0.0)))


# --- per rule ---------------------------------------------------------------------------------


def _need(name: str, column: np.ndarray, rule: str, what: str) -> np.ndarray:
    missing = int(np.count_nonzero(np.isnan(column)))
    if missing:
        raise MissingInputs(
            f"calibrate {rule}: the logs lack {name} at {missing} of {len(column)} steps ({what})"
        )
    return column


_VAR = "the novice's variance: an ensemble novice's drive, or --novice ENSEMBLE to score one"
_P_UNSAFE = "the safety head's P(unsafe): a SafeDAgger drive, or --novice CKPT with a safety head"
_MEAN = "the novice's steering: a drive with a novice, or --novice CKPT to score one"
_LABEL = (
    "the expert's label: the rule compares the novice with it at every step; use drives that "
    "query the expert at every step (base, bc, vanilla, ensemble or test drives)"
)


def calibrate(
    rule: str,
    steps: StepArrays,
    expert: np.ndarray,
    budget: float,
    cfg: RulesConfig,
    iteration: int,
) -> Calibration:
    """The ``[rules]`` values that give ``rule`` the expert control on a share ``budget`` of
    ``steps`` (``expert``: the logged labels, NaN where not queried; ``iteration``: the DAgger
    iteration the values are for, which only Vanilla's β_i depends on)."""
    if not (math.isfinite(budget) and 0.0 < budget < 1.0):
        raise ConfigError(f"--budget must be a share in (0, 1), got {budget!r}")
    if rule not in ALGORITHMS:
        raise ConfigError(f"unknown rule {rule!r}; known: {', '.join(ALGORITHMS)}")
    if rule not in CALIBRATED:
        why = {
            "bc": "the expert always drives",
            "hg": "the expert gates itself (hg_offset_m, hg_heading_deg and hg_release model "
            "the human's own judgement of when to take over, not a rule's threshold)",
        }.get(rule, "it has no threshold")
        raise NothingToCalibrate(f"{rule} has no hyperparameter of its own to calibrate: {why}")
    n = len(steps)
    if n == 0:
        raise DataError(f"calibrate {rule}: no steps")
    if rule == "vanilla":
        decay = cfg.lam**iteration
        beta0 = min(1.0, budget / decay) if decay > 0 else 1.0
        note = f"β_{iteration} = λ^{iteration}·β0 with λ = {cfg.lam}"
        if beta0 >= 1.0 and budget > decay:
            note += f"; capped at β0 = 1 (β_{iteration} at most {decay:.4g})"
        return Calibration(rule, budget, {"beta0": beta0}, beta0 * decay, n, note)
    if rule == "ensemble":
        mean = _need("novice_mean", steps.novice_mean, rule, _MEAN)
        var = _need("novice_var", steps.novice_var, rule, _VAR)
        label = _need("expert_steer", np.asarray(expert, dtype=np.float64), rule, _LABEL)
        diff = mean - label
        d = diff * diff
        tau, chi, count = union_tail_thresholds(d, var, budget * n)
        values = {"tau": max(tau, SMALLEST_THRESHOLD), "chi": max(chi, SMALLEST_THRESHOLD)}
        return Calibration(
            rule, budget, values, count / n, n,
            "τ and χ at the same tail count k of the discrepancy and the variance",
        )  # fmt: skip
    if rule == "safe":
        p = _need("novice_p_unsafe", steps.novice_p_unsafe, rule, _P_UNSAFE)
        k = round(budget * n)
        thr = threshold_above(p, k)
        thr = min(1.0, max(0.0, thr))
        hits = int(np.count_nonzero(p > thr))
        note = "the (k+1)-th largest P(unsafe), k = round(F·n)"
        if hits < k:
            note += f"; tied values: {hits} of the {k} steps wanted exceed it"
        return Calibration(rule, budget, {"safe_threshold": thr}, hits / n, n, note)
    # rg, rg_doubt: the larger signal, scaled
    lane, orient = steps.signal_lane, steps.signal_orient
    for name, col in (("signal_lane", lane), ("signal_orient", orient)):
        _need(name, col, rule, "RG-DAgger's safety signals")
    m = np.maximum(lane, orient)
    if rule == "rg":
        w = np.ones(n)
    else:
        var = _need("novice_var", steps.novice_var, rule, _VAR)
        w = np.maximum(cfg.doubt_floor, np.minimum(1.0, var / cfg.doubt_scale))
    s, achieved = solve_scale(m, w, budget)
    note = "p = min(1, rg_scale·max(signalLane, signalOrient))" + (
        "·f" if rule == "rg_doubt" else ""
    )
    if achieved < budget - 1e-12:
        note += f"; at most {achieved:.4g} reachable (steps with p = 0 never hand over)"
    return Calibration(rule, budget, {"rg_scale": s}, share_scaled(m, w, s), n, note)


def rules_fragment(calibrations: list[Calibration], comment: str = "") -> str:
    """The ``[rules]`` TOML fragment of the values found (``--config`` takes it as it is)."""
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    lines.append("[rules]")
    seen: dict[str, float] = {}
    for cal in calibrations:
        for key, value in cal.values.items():
            if key in seen and seen[key] != value:
                raise ConfigError(
                    f"calibrate: {key} found twice with different values ({seen[key]!r}, "
                    f"{value!r}); calibrate those rules into separate fragments"
                )
            seen[key] = value
    for key, value in seen.items():
        lines.append(f"{key} = {value!r}")
    return "\n".join(lines) + "\n"
