"""One progress view for a whole run: tasks done / running / failed / left per kind, and the
time left estimated from the tasks measured so far (``schedule.time_left``)."""

from __future__ import annotations

import sys
from types import TracebackType

from tqdm import tqdm

from rgdagger.experiment.ray_executor import RayRun


def _clock(seconds: float) -> str:
    m, s = divmod(int(seconds + 0.5), 60)
    return f"{m // 60}:{m % 60:02d}:{s:02d}" if m >= 60 else f"{m}:{s:02d}"


class ProgressView:
    """A tqdm bar over the run's tasks; its text: the per-kind tally and ``~M:SS left``."""

    def __init__(self, total: int, enabled: bool = True) -> None:
        self.bar = tqdm(
            total=total, unit="task", disable=not enabled, file=sys.stderr, dynamic_ncols=True,
            bar_format="{n_fmt}/{total_fmt} tasks |{bar:20}| {elapsed} · {desc}",
        )  # fmt: skip

    def update(self, run: RayRun) -> None:
        self.bar.n = sum(run.tally.done.values())
        self.bar.set_description_str(f"{run.tally.line()} · ~{_clock(run.eta())} left")

    def __enter__(self) -> ProgressView:
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.bar.close()
