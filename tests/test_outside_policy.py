"""``rgdagger-evaluate drive --policy MODULE:FACTORY``: an outside model's test drive writes
the test log our checkpoints do, reaches the report beside them, and bad specs or bad
answers are named before any file is made."""

from __future__ import annotations

import numpy as np
import pytest

from rgdagger.datasets.log import LogReader
from rgdagger.errors import PolicyError
from rgdagger.evaluate.__main__ import main as evaluate_main
from rgdagger.evaluate.outside import OutsidePolicy, probe_frames

TINY = ["tracks.test_seconds=6", "tracks.base_seconds=8", "tracks.train_seconds=6"]
SET = [arg for o in TINY for arg in ("--set", o)]

POLICIES = '''
import numpy as np

from rgdagger.train.novice import load_novice

CKPT = None  # set by the test


class Ours:
    """Our checkpoint behind the outside protocol: must drive exactly as --novice does."""

    def __init__(self):
        self.novice = load_novice(CKPT)

    def predict(self, frame):
        return self.novice.predict(frame).mean


class BatchOnly:
    def predict_batch(self, frames):
        return np.full((len(frames), 1), 0.05, np.float32)


class Both:
    def predict(self, frame):
        return np.float32(0.02)

    def predict_batch(self, frames):
        return np.full(len(frames), 0.02)


class Disagree(Both):
    def predict_batch(self, frames):
        return np.full(len(frames), -0.3)


class Pair:
    def predict(self, frame):
        return np.zeros(1), None


class Wide:
    def predict(self, frame):
        return np.zeros(2)


class Over:
    def predict(self, frame):
        return 1.5


class NotANumber:
    def predict(self, frame):
        return float("nan")


class Words:
    def predict(self, frame):
        return "left"


class Writes:
    def predict(self, frame):
        frame[0, 0, 0] = 1  # the frame is the log's: read-only
        return 0.0


class Raises:
    def predict(self, frame):
        raise RuntimeError("model not on this device")


class GoesBad:
    """Passes the probe, then answers out of range at drive step 5."""

    def __init__(self):
        self.calls = 0

    def predict(self, frame):
        self.calls += 1
        return 0.0 if self.calls < 4 + 5 else 3.0


def nothing():
    return object()


def broken():
    raise ValueError("no weights file")


NOT_CALLABLE = 3
'''


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    from rgdagger.train.novice import init_novice

    out = tmp_path_factory.mktemp("ckpt") / "one.safetensors"
    return init_novice(members=1, seed=2, out=out)


@pytest.fixture
def policies(tmp_path, ckpt, monkeypatch):
    """A module ``outside_pols`` in the current folder (imported by name, the folder first)."""
    (tmp_path / "outside_pols.py").write_text(
        POLICIES.replace("CKPT = None", f"CKPT = {str(ckpt)!r}")
    )
    monkeypatch.chdir(tmp_path)
    monkeypatch.delitem(__import__("sys").modules, "outside_pols", raising=False)
    return tmp_path


def _drive(out, *extra):
    return evaluate_main(["drive", "--iteration", "1", "--out", str(out), "--no-progress",
                          *SET, *extra])  # fmt: skip


def test_outside_policy_writes_the_test_log_our_checkpoint_does(policies, ckpt, tmp_path):
    ours, theirs = tmp_path / "ours.mcap", tmp_path / "theirs.mcap"
    assert _drive(ours, "--algo", "bc", "--novice", str(ckpt)) == 0
    assert _drive(theirs, "--algo", "outside", "--policy", "outside_pols:Ours") == 0
    a, b = LogReader(ours), LogReader(theirs)
    assert (b.metadata.algorithm, b.metadata.kind, b.metadata.iteration) == ("outside", "test", 1)
    assert b.metadata.novice_sha256 == "" and b.novice_checkpoint() is None
    assert a.metadata.tracks == b.metadata.tracks  # the same held-out road
    sa, sb = a.steps_frame().drop("wall_time"), b.steps_frame().drop("wall_time")
    assert sa.height == 30  # 6 s at 5 Hz
    assert (sb["controller"] == "novice").all()
    assert sa.equals(sb)  # step for step the same drive
    assert a.frame_steps() == b.frame_steps()
    assert bytes(a.frame_bytes(7)) == bytes(b.frame_bytes(7))


def test_outside_rows_stand_beside_ours_in_the_report(policies, ckpt, tmp_path):
    ours, theirs = tmp_path / "ours.mcap", tmp_path / "theirs.mcap"
    assert _drive(ours, "--algo", "bc", "--novice", str(ckpt)) == 0
    assert _drive(theirs, "--algo", "sb3-bc", "--policy", "outside_pols:BatchOnly") == 0
    report = tmp_path / "report"
    assert evaluate_main(["report", str(ours), str(theirs), "--out", str(report), *SET]) == 0
    import polars as pl

    drives = pl.read_csv(report / "tables" / "test_drives.csv")
    assert sorted(drives["algorithm"].to_list()) == ["bc", "sb3-bc"]
    falls = pl.read_csv(report / "tables" / "falls_per_model.csv")
    assert {"bc", "sb3-bc"} <= set(falls.columns)
    assert "sb3-bc" in (report / "report.md").read_text()


def test_batch_only_policy_drives_one_frame_at_a_time(policies, tmp_path):
    out = tmp_path / "b.mcap"
    assert _drive(out, "--algo", "outside", "--policy", "outside_pols.py:BatchOnly") == 0
    steps = LogReader(out).steps_frame()
    assert np.allclose(steps["novice_mean"].to_numpy(), 0.05)
    assert np.allclose(steps["applied_steer"].to_numpy(), 0.05)


def test_a_file_path_works_and_both_methods_must_agree(policies):
    novice = OutsidePolicy(f"{policies / 'outside_pols.py'}:Both").load()
    assert novice.predict(probe_frames(1)[0]).mean == pytest.approx(0.02)
    with pytest.raises(PolicyError, match="disagree"):
        OutsidePolicy("outside_pols:Disagree").load()


@pytest.mark.parametrize(
    "spec, message",
    [
        ("outside_pols", "expects MODULE:FACTORY"),
        ("outside_pols:", "expects MODULE:FACTORY"),
        ("no_such_module_xyz:make", "no module named 'no_such_module_xyz'"),
        ("missing.py:make", "is not a file"),
        ("outside_pols:Nope", "has no attribute 'Nope'; its callables: BatchOnly, Both"),
        ("outside_pols:NOT_CALLABLE", "is a int, not a factory"),
        ("outside_pols:nothing", "neither predict\\(frame\\) nor predict_batch"),
        ("outside_pols:broken", "the factory raised ValueError: no weights file"),
        ("outside_pols:Pair", "SB3Steering"),
        ("outside_pols:Wide", "shape \\(2,\\), expected one steering"),
        ("outside_pols:Over", "steering 1.5, outside \\[-1, 1\\]"),
        ("outside_pols:NotANumber", "steering nan"),
        ("outside_pols:Words", "returned str, expected a number"),
        ("outside_pols:Writes", "read-only"),
        ("outside_pols:Raises", "predict raised RuntimeError: model not on this device"),
    ],
)
def test_bad_policies_are_named_before_any_file(policies, tmp_path, capsys, spec, message):
    out = tmp_path / "x.mcap"
    assert _drive(out, "--algo", "outside", "--policy", spec) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "Traceback" not in err
    assert __import__("re").search(message, err), err
    assert not out.exists() and not out.with_name("x.mcap.partial").exists()


def test_a_policy_that_goes_bad_mid_drive_names_the_step(policies, tmp_path, capsys):
    out = tmp_path / "x.mcap"
    assert _drive(out, "--algo", "outside", "--policy", "outside_pols:GoesBad") == 2
    err = capsys.readouterr().err
    assert "at step 5, the policy returned steering 3.0, outside [-1, 1]" in err
    assert not out.exists() and out.with_name("x.mcap.partial").exists()  # steps 1-4 kept


def test_the_model_and_its_label(policies, ckpt, tmp_path, capsys):
    out = tmp_path / "x.mcap"
    assert _drive(out, "--algo", "bc", "--policy", "outside_pols:Both") == 2
    assert "--algo bc is one of the toolkit's algorithms" in capsys.readouterr().err
    assert _drive(out, "--algo", "x", "--policy", "outside_pols:Both", "--novice", str(ckpt)) == 2
    assert "one of them" in capsys.readouterr().err
    assert _drive(out, "--algo", "x") == 2
    assert "--novice CHECKPOINT or --policy MODULE:FACTORY" in capsys.readouterr().err
    assert not out.exists()
