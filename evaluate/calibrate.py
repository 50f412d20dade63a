"""``rgdagger-evaluate calibrate``: a rule's thresholds for an expert-time budget, from logs.

Reads the logged step columns (or, with a novice checkpoint, that novice's outputs on the
logged frames: what the experiment's calibration node does with pi_{i-1} before iteration i),
runs the pure search of ``rgdagger.collect.rule_calibration``, and replays the calibrated rule
over each log with the log's own random stream (``rule_rng``) to count the switches it would
make. Writes the ``[rules]`` fragment (``--config`` layers it over a config as it is) and a
Markdown + CSV table beside it.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl

from rgdagger import configlib
from rgdagger.atomic import atomic_write, write_text_atomic
from rgdagger.collect.rule_arrays import replay_arrays
from rgdagger.collect.rule_calibration import Calibration, calibrate, rules_fragment
from rgdagger.collect.rule_types import StepArrays
from rgdagger.collect.rules import make_rule
from rgdagger.collect.session import rule_rng
from rgdagger.config import Config
from rgdagger.config.collect import RulesConfig
from rgdagger.datasets.control import control_switches, track_starts
from rgdagger.datasets.index import file_kind
from rgdagger.datasets.log import LogReader
from rgdagger.datasets.network_input import to_network_input
from rgdagger.errors import ConfigError, DataError
from rgdagger.evaluate.tables import frame_markdown


@dataclass
class _Logged:
    """One log's columns as the search needs them."""

    path: Path
    algorithm: str
    iteration: int
    seed: int
    kind: str
    dt: float
    steps: StepArrays
    expert: np.ndarray
    track: np.ndarray
    step: np.ndarray


@dataclass(frozen=True)
class CalibrationRun:
    """The calibrations of one command, the table and what the novice scoring cost."""

    calibrations: list[Calibration]
    table: pl.DataFrame
    seconds: dict[str, float] = field(default_factory=dict)
    """Wall time: reading the logs, scoring the novice, searching and replaying."""


def _predict(novice, reader: LogReader, steps: list[int], chunk: int = 256):
    """The novice's mean, variance and P(unsafe) on a log's frames (NaN where it has none)."""
    n = len(steps)
    out = {k: np.full(n, np.nan) for k in ("novice_mean", "novice_var", "novice_p_unsafe")}
    for start in range(0, n, chunk):
        frames = [to_network_input(f) for _, f in reader.iter_frames(steps[start : start + chunk])]
        batch = novice.predict_batch(np.stack(frames))
        sl = slice(start, start + len(frames))
        out["novice_mean"][sl] = np.asarray(batch.mean, dtype=np.float64)
        if batch.var is not None:
            out["novice_var"][sl] = np.asarray(batch.var, dtype=np.float64)
        if batch.p_unsafe is not None:
            out["novice_p_unsafe"][sl] = np.asarray(batch.p_unsafe, dtype=np.float64)
    return out


def read_logs(logs: Sequence[Path], novice_path: Path | None = None) -> tuple[list[_Logged], float]:
    """Each log's step columns; with ``novice_path`` its novice outputs replace the logged
    ones. Returns the logs and the seconds spent scoring the novice."""
    novice = None
    if novice_path is not None:
        from rgdagger.train.novice import load_novice  # torch: only --novice needs it

        if not Path(novice_path).exists():
            raise ConfigError(f"--novice {novice_path}: checkpoint not found")
        novice = load_novice(novice_path)
    scoring = 0.0
    out = []
    for path in logs:
        reader = LogReader(path)
        try:
            meta = reader.metadata
            frame = reader.steps_frame()
            if frame.height == 0:
                raise DataError(f"{path}: the log has no steps")
            columns: dict[str, object] = {c: frame[c] for c in frame.columns}
            if novice is not None:
                t0 = time.perf_counter()
                columns |= _predict(novice, reader, frame["step"].to_list())
                columns.pop("rule_safety", None)  # the logged P(unsafe) was another novice's
                scoring += time.perf_counter() - t0
        finally:
            reader.close()
        steps = StepArrays.from_columns(columns, int(meta.iteration))
        out.append(
            _Logged(
                Path(path), meta.algorithm, int(meta.iteration), int(meta.seed),
                file_kind([t.kind for t in meta.tracks]), float(meta.dt), steps,
                frame["expert_steer"].cast(pl.Float64).fill_null(np.nan).to_numpy(),
                frame["track_index"].to_numpy(), frame["step"].to_numpy(),
            )
        )  # fmt: skip
    return out, scoring


def _concat(logged: list[_Logged]) -> tuple[StepArrays, np.ndarray]:
    names = StepArrays.__dataclass_fields__
    steps = StepArrays(**{k: np.concatenate([getattr(x.steps, k) for x in logged]) for k in names})
    return steps, np.concatenate([x.expert for x in logged])


def with_values(rules: RulesConfig, values: dict[str, float]) -> RulesConfig:
    """``rules`` with the calibrated values (validated as a config would be)."""
    return configlib.replace(rules, **values)


def _replay(cal: Calibration, rules: RulesConfig, logged: list[_Logged]) -> tuple[float, int]:
    """(share of steps the expert controls, switches) of the calibrated rule over each log,
    with the log's own random stream. Labels are only needed by rules whose decision reads
    them (Ensemble); elsewhere a missing label stands in as 0, which the decision ignores."""
    rule = make_rule(cal.rule, with_values(rules, cal.values))
    controls, switches = 0, 0
    for log in logged:
        expert, steps = log.expert, log.steps
        if cal.rule != "ensemble":  # the decision reads neither the label nor the mean
            expert = np.where(np.isnan(expert), 0.0, expert)
            mean = np.where(np.isnan(steps.novice_mean), 0.0, steps.novice_mean)
            steps = dataclasses.replace(steps, novice_mean=mean)
        if cal.rule == "vanilla":  # β_i of the iteration the values are for
            i = int(cal.extra.get("iteration", log.iteration))
            steps = dataclasses.replace(steps, iteration=np.full(len(steps), i, dtype=np.int64))
        rng = rule_rng(log.seed, log.algorithm, log.iteration, log.kind)  # type: ignore[arg-type]
        starts = track_starts(log.track, log.step)
        out = replay_arrays(rule, steps, expert, rng, track_starts=starts)
        controls += int(out.expert_controls.sum())
        switches += control_switches(out.expert_controls, log.track, log.step).total
    n = sum(len(x.steps) for x in logged)
    return controls / n, switches


def calibrate_logs(
    logs: Sequence[Path],
    rules_names: Sequence[str],
    budget: float,
    cfg: Config,
    *,
    iteration: int | None = None,
    novice: Path | None = None,
) -> CalibrationRun:
    """Calibrate each rule in ``rules_names`` to ``budget`` on ``logs`` (see the module doc)."""
    if not logs:
        raise DataError("calibrate: no logs given")
    t0 = time.perf_counter()
    logged, scoring = read_logs(logs, novice)
    t1 = time.perf_counter()
    if iteration is None:
        iterations = sorted({x.iteration for x in logged})
        if len(iterations) != 1:
            raise ConfigError(
                f"calibrate: the logs are of iterations {iterations}; say which iteration the "
                f"values are for with --iteration N"
            )
        iteration = iterations[0]
    steps, expert = _concat(logged)
    calibrations, rows = [], []
    for name in rules_names:
        cal = calibrate(name, steps, expert, budget, cfg.rules, iteration)
        cal.extra["iteration"] = iteration
        share, switches = _replay(cal, cfg.rules, logged)
        calibrations.append(cal)
        rows.append({
            "rule": name, "values": ", ".join(f"{k} = {v:.6g}" for k, v in cal.values.items()),
            "target": budget, "predicted": cal.predicted, "replayed": share,
            "switches": switches, "steps": cal.steps, "iteration": iteration, "note": cal.note,
        })  # fmt: skip
    t2 = time.perf_counter()
    seconds = {"read": t1 - t0 - scoring, "novice": scoring, "search": t2 - t1}
    return CalibrationRun(calibrations, pl.DataFrame(rows), seconds)


def fragment_text(run: CalibrationRun, logs: Sequence[Path], budget: float) -> str:
    """The TOML fragment with a comment naming what it was calibrated on."""
    names = ", ".join(Path(p).name for p in logs[:4]) + (" ..." if len(logs) > 4 else "")
    comment = (
        f"rgdagger-evaluate calibrate: budget {budget:g} of the steps with the expert in "
        f"control\non {len(logs)} log(s): {names}"
    )
    return rules_fragment(run.calibrations, comment)


def write_calibration(run: CalibrationRun, out: Path, text: str) -> list[Path]:
    """``out`` (the fragment), ``out.md`` and ``out.csv`` (the table), each atomically."""
    out = Path(out)
    if out.is_dir():
        raise ConfigError(f"--out {out}: is a folder; give the fragment's file name (calib.toml)")
    written = [write_text_atomic(out, text)]
    md = out.with_suffix(".md")
    written.append(write_text_atomic(md, "# Calibration\n\n" + frame_markdown(run.table)))
    csv = out.with_suffix(".csv")
    with atomic_write(csv) as tmp:
        run.table.write_csv(tmp)
    written.append(csv)
    return written
