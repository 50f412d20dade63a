"""The experiment: one plan (``plan.py``), two executors (make through ``makefile.py``, Ray
through ``ray_executor.py``), and the scheduling arithmetic both share (``schedule.py``)."""

from rgdagger.experiment.plan import (
    STAMP_SECTIONS,
    Node,
    Plan,
    plan,
    run_dir,
    section_fingerprints,
)

__all__ = ["STAMP_SECTIONS", "Node", "Plan", "plan", "run_dir", "section_fingerprints"]
