"""The one thread rule: a decision table, make's job slots, and what the stages record."""

from __future__ import annotations

import subprocess
import sys

import pytest

from rgdagger.threads import Threads, apply_threads, choose_threads, make_jobs


@pytest.mark.parametrize(
    ("makeflags", "jobs"),
    [
        ("", None),
        (" -j2 --jobserver-auth=3,4", 2),
        ("-j 4", 4),
        ("--jobs=3", 3),
        (" -j --jobserver-auth=3,4", 0),  # no limit
        ("-k -j8", 8),
        ("--no-print-directory", None),
        ("-junk", None),  # not a jobs flag
    ],
)
def test_make_jobs_from_makeflags(makeflags, jobs):
    assert make_jobs(makeflags) == jobs


@pytest.mark.parametrize(
    ("configured", "env", "cores", "want"),
    [
        (3, {"OMP_NUM_THREADS": "1", "MAKEFLAGS": "-j2"}, 8, Threads(3, "config")),
        (0, {"OMP_NUM_THREADS": "2", "MAKEFLAGS": "-j2"}, 8, Threads(2, "OMP_NUM_THREADS")),
        (0, {"OMP_NUM_THREADS": "x", "MAKEFLAGS": " -j2 --jobserver-auth=3,4"}, 2,
         Threads(1, "make -j2")),
        (0, {"MAKEFLAGS": "-j4"}, 16, Threads(4, "make -j4")),
        (0, {"MAKEFLAGS": "-j8"}, 2, Threads(1, "make -j8")),  # more jobs than cores
        (0, {"MAKEFLAGS": "-j"}, 4, Threads(1, "make -j")),  # unlimited: a job per core
        (0, {"MAKEFLAGS": "-j1"}, 4, Threads(4, "cores")),  # a serial make: alone
        (0, {"OMP_NUM_THREADS": "0"}, 6, Threads(6, "cores")),
        (0, {}, 2, Threads(2, "cores")),
    ],
)  # fmt: skip
def test_the_rule_first_match_wins(configured, env, cores, want):
    assert choose_threads(configured, env, cores) == want


def test_the_record_and_the_refusal():
    t = Threads(1, "make -j2")
    assert t.record() == {"threads": 1, "threads_from": "make -j2"} and str(t) == "1 (make -j2)"
    with pytest.raises(ValueError, match="threads must be >= 0"):
        choose_threads(-1, {}, 2)


def test_apply_sets_torch_and_opencv():
    code = (
        "import torch, cv2\n"
        "from rgdagger.threads import Threads, apply_threads\n"
        "apply_threads(Threads(1, 'config'))\n"
        "print(torch.get_num_threads(), cv2.getNumThreads())\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["1", "1"]


def test_apply_does_not_import_torch():
    code = (
        "import sys\n"
        "from rgdagger.threads import Threads, apply_threads\n"
        "apply_threads(Threads(2, 'config'))\n"
        "print('torch' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
    assert apply_threads(Threads(1, "x")) == Threads(1, "x")
