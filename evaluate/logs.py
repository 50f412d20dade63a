"""Evaluation's I/O edge: logs in (the index split, drive maps, a novice's predictions on
logged frames), re-scoring tables out. The tables themselves are built in ``tables``."""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from rgdagger import configlib
from rgdagger.algorithms import BASE
from rgdagger.atomic import write_text_atomic
from rgdagger.collect.pictures import DrivenTrack, plot_drive_map
from rgdagger.collect.rules import make_rule
from rgdagger.collect.session import DriveJob, rule_rng
from rgdagger.config import Config
from rgdagger.datasets.index import file_kind
from rgdagger.datasets.log import LogReader, LogWarning, read_metadata
from rgdagger.datasets.network_input import to_network_input
from rgdagger.errors import DataError
from rgdagger.evaluate.metrics import display_name
from rgdagger.evaluate.rescore import logged_control, logged_rules, novice_error, rescore_rule
from rgdagger.evaluate.tables import frame_markdown, write_csv


def split_index(frame: pl.DataFrame) -> tuple[pl.DataFrame, pl.DataFrame]:
    """(training drives, test drives) of an index; the shared base drive is given to every
    algorithm found in the index (iteration 0 is the same expert drive for all of them)."""
    train = frame.filter(pl.col("kind") == "train")
    test = frame.filter(pl.col("kind") == "test")
    algos = sorted(set(frame["algorithm"].unique().to_list()) - {BASE})
    base = train.filter(pl.col("algorithm") == BASE)
    rest = train.filter(pl.col("algorithm") != BASE)
    if base.height and algos:
        copies = [base.with_columns(pl.lit(a).alias("algorithm")) for a in algos]
        train = pl.concat([*copies, rest], how="vertical")
    return train, test


RUN_VARYING = ("seed", "rules")
"""Keys the logs of one run differ in by design: each seed's own, and the thresholds of
the calibrated budget variants (``rules.target_rate`` and the ``[rules]`` fragment)."""


@dataclass(frozen=True)
class RunConfig:
    """The config a report records: the run's own (from its logs, or --config)."""

    config: dict[str, Any]
    source: str
    """Where it comes from: "--config ..." or the log it was read from."""
    varying: tuple[str, ...] = ()
    """Keys whose values differ between the logs (the Config section names them)."""

    def note(self) -> str:
        text = f"The run's config, from {self.source}."
        if self.varying:
            text += f" Keys that differ between the logs: {', '.join(self.varying)}."
        return text


def recorded_configs(logs: Sequence[Path]) -> dict[str, dict[str, Any]]:
    """Each log's recorded config (the metadata's resolved config), by file name."""
    return {str(p): dict(read_metadata(p).config) for p in logs}


def run_config(recorded: Mapping[str, Mapping[str, Any]]) -> RunConfig:
    """The run's config from its logs' records: the first log's (in file-name order), with
    every key any other log differs in (``seed`` across seeds, ``rules.*`` of calibrated
    variants, or a stage run with another config)."""
    names = sorted(n for n, c in recorded.items() if c)
    if not names:
        return RunConfig({}, "no log (none records its config)")
    first = recorded[names[0]]
    varying = sorted(
        {
            d.key
            for n in names[1:]
            for d in configlib.config_differences(first, recorded[n], ignore=configlib.STAGE_KEYS)
        }
    )
    return RunConfig(dict(first), f"the logs' metadata ({names[0]})", tuple(varying))


def write_drive_maps(logs: Sequence[Path], out_dir: Path) -> list[Path]:
    """A top-down map per algorithm of its newest training drive (the lowest seed of the
    newest iteration): a panel per (readable) track, the road, the path coloured by who drove,
    the falls (``out_dir/<algo>_iter_NN.png``), titled with the algorithm's display name."""
    newest: dict[str, tuple[int, int, Path]] = {}
    for path in logs:
        meta = read_metadata(path)
        if meta.kind != "train" or meta.algorithm == BASE:
            continue
        key = (meta.iteration, -meta.seed)
        old = newest.get(meta.algorithm)
        if old is None or key >= (old[0], -old[1]):
            newest[meta.algorithm] = (meta.iteration, meta.seed, Path(path))
    written = []
    for algo, (iteration, seed, path) in sorted(newest.items()):
        with warnings.catch_warnings():  # the index has said what it skipped
            warnings.simplefilter("ignore", LogWarning)
            reader = LogReader(path, allow_damaged=True)
        roads = {r.track_index: r for r in reader.tracks()}
        frame = reader.steps_frame()
        driven = []
        for index in frame["track_index"].unique(maintain_order=True):
            if index not in roads:  # a damaged log lost this road (the index warned)
                continue
            steps = frame.filter(pl.col("track_index") == index)
            falls = steps.filter(pl.col("fall")).select("x", "y").to_numpy()
            road = roads[index]
            n_falls = len(falls)
            driven.append(DrivenTrack(
                road.to_track(), steps.select("x", "y").to_numpy(), steps["controller"].to_numpy(),
                falls if n_falls else None,
                label=f"track {index}: {road.track_id}, {n_falls} fall{'s' * (n_falls != 1)}",
            ))  # fmt: skip
        reader.close()
        if not driven:  # a damaged log lost every road it has steps for (the index warned)
            continue
        out = out_dir / f"{algo}_iter_{iteration:02d}.png"
        plot_drive_map(driven, out, title=f"{display_name(algo)}, iteration {iteration}, "
                       f"seed {seed}: training drive, {len(driven)} tracks")  # fmt: skip
        written.append(out)
    return written


def _predict_log(novice, reader, steps: list[int], chunk: int = 256) -> np.ndarray:
    """The novice's steering on a log's frames, streamed in chunks (any logged frame size
    is cropped and resized to the network's input first)."""
    out = []
    for start in range(0, len(steps), chunk):
        frames = [f for _, f in reader.iter_frames(steps[start : start + chunk])]
        frames = [to_network_input(f) for f in frames]
        out.append(np.asarray(novice.predict_batch(np.stack(frames)).mean))
    return np.concatenate(out) if out else np.zeros(0)


def rescore_logs(
    logs: Sequence[Path],
    cfg: Config,
    *,
    rule: str | None = None,
    draws: str = "seed",
    checkpoint: Path | None = None,
    attached: bool = False,
    out: Path | None = None,
    rules: str = "config",
    strict: bool = False,
) -> pl.DataFrame:
    """One row per log: logged expert time and switches, and what ``rule`` (with ``cfg.rules``,
    or with ``rules="logged"`` each log's own ``[rules]``) and/or a novice would have done.
    Writes rescore.md/.csv to ``out`` when given."""

    fixed_rule = make_rule(rule, cfg.rules) if rule is not None else None
    fixed = None
    if checkpoint is not None:
        from rgdagger.train.novice import load_novice  # torch: only a novice needs it

        fixed = load_novice(checkpoint)
    rows = []
    for path in logs:
        reader = LogReader(path, allow_damaged=not strict)  # damage: warned, or refused
        meta = reader.metadata
        steps = reader.steps_frame()
        if steps.height == 0:
            raise DataError(f"{path}: the log has no steps")
        dt = float(meta.dt)
        kind = file_kind([t.kind for t in meta.tracks])
        logged, switches = logged_control(steps, dt)
        row = {
            "file": str(path), "algorithm": meta.algorithm, "iteration": meta.iteration,
            "seed": meta.seed, "kind": kind, "steps": steps.height,
            "logged_t_full": logged.t_full, "logged_t_limited": logged.t_limited,
            "logged_switches": switches.total,
        }  # fmt: skip
        # no rule given: each log's own, as the drive ran it (the expert alone at
        # iteration 0, the novice alone in a test drive), unless only novices are scored
        own = rule is None and checkpoint is None and not attached
        chosen = fixed_rule
        if own:
            chosen = DriveJob(meta.algorithm, meta.iteration, kind).rule(cfg)
        if chosen is not None:
            z = None
            if draws == "logged":
                if steps["rule_z"].null_count():
                    raise DataError(f"{path}: rule_z is not logged at every step; use --draws seed")
                z = steps["rule_z"].to_numpy()
            rng = rule_rng(meta.seed, meta.algorithm, meta.iteration, kind)
            if rules == "logged":  # the thresholds the drive ran with (a calibrated drive's)
                logged_cfg = logged_rules(meta.config, where=str(path))
                chosen = (
                    DriveJob(meta.algorithm, meta.iteration, kind).rule(
                        dataclasses.replace(cfg, rules=logged_cfg)
                    )
                    if own
                    else make_rule(chosen.name, logged_cfg)
                )
            res = rescore_rule(steps, chosen, meta.iteration, rng, dt, z=z, where=str(path))
            row |= {
                "rule": chosen.name, "t_full": res.t_full, "t_limited": res.t_limited,
                "switches": res.switches, "labels": res.labels, "agreement": res.agreement,
            }  # fmt: skip
        for label, novice in (("checkpoint", fixed), ("attached", None if not attached else 1)):
            if novice is None:
                continue
            if label == "attached":
                att = reader.novice_checkpoint()
                if att is None:
                    raise DataError(f"{path}: no novice attached (an iteration-0 drive)")
                from rgdagger.train.novice import load_novice_bytes  # torch, as above

                novice = load_novice_bytes(att.weights, att.card)
            pred = _predict_log(novice, reader, steps["step"].to_list())
            labels = steps["expert_steer"].to_numpy().astype(np.float64)
            err = novice_error(pred, labels)
            row |= {f"{label}_mse": err["mse"], f"{label}_mae": err["mae"],
                    f"{label}_labelled": err["labelled"]}  # fmt: skip
        rows.append(row)
        reader.close()
    table = pl.DataFrame(rows)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "rescore.md", frame_markdown(table))
        write_csv(table, out / "rescore.csv")
    return table
