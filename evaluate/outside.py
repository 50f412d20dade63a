"""Outside policies: ``rgdagger-evaluate drive --policy MODULE:FACTORY``.

This imports the user's module and runs the user's code (the module's top level, the
factory, every ``predict``) inside the drive's process, with the user's rights: give it only
code you trust, as you would to ``python -m``.

The protocol, precisely:

- ``MODULE`` is a dotted module name, imported with the current folder first on
  ``sys.path`` (as ``python -m`` does), or a file ``path/to/policy.py``; ``FACTORY`` is an
  attribute of it (dots reach further: ``zoo:Models.small``), called with no arguments.
- The factory returns an object with ``predict(frame)`` or ``predict_batch(frames)`` (or
  both).
  ``predict(frame)``: ``frame`` is one driver view, a read-only C-contiguous uint8 RGB numpy
  array of shape (66, 200, 3) (``rgdagger.datasets.network_input.INPUT_SHAPE``; the frame the
  log keeps, cut to the network input). It returns the steering: a real number, or an array
  with exactly one element, finite, in [-1, 1] (full left is -1... as the simulator's
  ``steer``; nothing is clipped: a value outside is an error).
  ``predict_batch(frames)``: ``frames`` (N, 66, 200, 3) as above, returns N steerings
  (shape (N,) or (N, 1)).
- A test drive is closed loop: every frame depends on the steering before it, so the drive
  asks for one steering per step: ``predict(frame)`` if the object has it, else
  ``predict_batch`` on a batch of one. Before driving (and before any file is made), the
  object is asked once about a probe batch of frames (both methods when it has both, and they
  must agree within 1e-4), so a wrong shape or range fails at once, not at step 1,000.
- An SB3 model or policy returns ``(actions, state)`` from ``predict``: wrap it in
  ``rgdagger.collect.sb3.SB3Steering(model)``.

The log is a test log like any other, with ``--algo`` as its algorithm name (which must not
be one of the toolkit's own, so an outside model's rows stand beside ours in the report and
are never averaged into them); no checkpoint is attached and ``novice_sha256`` is empty.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rgdagger.algorithms import ALGORITHMS, BASE
from rgdagger.datasets.network_input import INPUT_SHAPE
from rgdagger.errors import PolicyError
from rgdagger.train.novice import NoviceOutput

PROBE_FRAMES = 4
"""Frames in the probe batch a policy is checked on before the drive."""
AGREE = 1e-4
"""``predict`` and ``predict_batch`` must agree this closely on the probe."""
EXAMPLE = "mypackage.policies:make_policy"


def check_label(name: str) -> str:
    """``--algo`` for an outside policy: a name of its own (the report's row)."""
    if name in ALGORITHMS or name == BASE:
        raise PolicyError(
            f"--algo {name} is one of the toolkit's algorithms; give the outside policy's "
            f"rows a name of their own (e.g. --algo sb3-bc), so they stand beside ours"
        )
    if not name or any(c in name for c in "/\\ \t\n"):
        raise PolicyError(f"--algo {name!r}: a name without spaces or slashes, e.g. sb3-bc")
    return name


def _import_module(name: str, spec: str) -> Any:
    if name.endswith(".py"):
        path = Path(name)
        if not path.is_file():
            raise PolicyError(f"--policy {spec}: {path} is not a file")
        mod_spec = importlib.util.spec_from_file_location(path.stem, path)
        if mod_spec is None or mod_spec.loader is None:
            raise PolicyError(f"--policy {spec}: cannot load {path} as a module")
        module = importlib.util.module_from_spec(mod_spec)
        sys.modules.setdefault(path.stem, module)
        mod_spec.loader.exec_module(module)
        return module
    cwd = os.getcwd()
    added = cwd not in sys.path
    if added:
        sys.path.insert(0, cwd)
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name is not None and (name == exc.name or name.startswith(exc.name + ".")):
            raise PolicyError(
                f"--policy {spec}: no module named {exc.name!r} (searched the current folder "
                f"{cwd} and the installed packages; a file works too: path/to/policy.py:FACTORY)"
            ) from exc
        raise PolicyError(f"--policy {spec}: importing {name} failed: {exc}") from exc
    finally:
        if added:
            sys.path.remove(cwd)


def _run_user(what: str, spec: str, fn: Any, *args: Any) -> Any:
    try:
        return fn(*args)
    except PolicyError:
        raise
    except Exception as exc:
        raise PolicyError(f"--policy {spec}: {what} raised {type(exc).__name__}: {exc}") from exc


def _steerings(value: Any, n: int, what: str) -> np.ndarray:
    """``value`` as ``n`` finite steerings in [-1, 1], or a PolicyError saying what is wrong."""
    if isinstance(value, tuple) and len(value) == 2:
        raise PolicyError(
            f"{what} returned a pair (SB3's (actions, state)?): wrap an SB3 model in "
            "rgdagger.collect.sb3.SB3Steering(model)"
        )
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PolicyError(
            f"{what} returned {type(value).__name__}, expected a number (steering)"
        ) from exc
    if arr.size != n or (n > 1 and arr.ndim > 2) or (arr.ndim == 2 and arr.shape[1] != 1):
        want = "one steering (a number or shape (1,))" if n == 1 else f"shape ({n},) or ({n}, 1)"
        raise PolicyError(f"{what} returned shape {arr.shape}, expected {want}")
    flat = arr.reshape(n)
    bad = ~np.isfinite(flat) | (np.abs(flat) > 1.0)
    if bad.any():
        raise PolicyError(f"{what} returned steering {float(flat[bad][0])!r}, outside [-1, 1]")
    return flat


@dataclass
class OutsideNovice:
    """An outside object as the drive's novice (``NoviceLike``): one steering per frame."""

    policy: Any
    spec: str
    steps: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        predict = getattr(self.policy, "predict", None)
        batch = getattr(self.policy, "predict_batch", None)
        if not callable(predict) and not callable(batch):
            public = sorted(a for a in dir(self.policy) if not a.startswith("_"))[:12]
            raise PolicyError(
                f"--policy {self.spec}: the factory returned a {type(self.policy).__name__}, "
                f"which has neither predict(frame) nor predict_batch(frames) (it has: "
                f"{', '.join(public) or 'nothing public'})"
            )
        self._predict = predict if callable(predict) else None
        self._batch = batch if callable(batch) else None

    def check(self, frames: np.ndarray) -> None:
        """Ask about ``frames`` (N, 66, 200, 3) through every method the object has."""
        frames = _read_only(frames)
        n = len(frames)
        one = batch = None
        if self._predict is not None:
            what = f"--policy {self.spec}: predict(frame)"
            one = np.array([_steerings(_run_user("predict", self.spec, self._predict, f),
                                       1, what)[0] for f in frames])  # fmt: skip
        if self._batch is not None:
            what = f"--policy {self.spec}: predict_batch(frames {frames.shape})"
            batch = _steerings(_run_user("predict_batch", self.spec, self._batch, frames), n, what)
        if one is not None and batch is not None and np.max(np.abs(one - batch)) > AGREE:
            raise PolicyError(
                f"--policy {self.spec}: predict and predict_batch disagree on the same frames "
                f"({one.tolist()} against {batch.tolist()})"
            )

    def predict(self, frame: np.ndarray) -> NoviceOutput:
        """One step's steering as the loop's novice output (no variance, no P(unsafe))."""
        self.steps += 1
        view = _read_only(frame)
        what = f"--policy {self.spec}: at step {self.steps}, the policy"
        if self._predict is not None:
            value = _run_user(f"at step {self.steps}, predict", self.spec, self._predict, view)
        else:
            value = _run_user(f"at step {self.steps}, predict_batch", self.spec, self._batch,
                              view[None])  # fmt: skip
        steer = _steerings(value, 1, what)[0]
        return NoviceOutput(float(steer), None, None)


def _read_only(frames: np.ndarray) -> np.ndarray:
    view = frames.view()
    view.flags.writeable = False  # the same bytes go to the log: the policy may not change them
    return view


def probe_frames(n: int = PROBE_FRAMES, seed: int = 0) -> np.ndarray:
    """(n, 66, 200, 3) uint8 frames a policy is checked on: black, white and noise."""
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 256, (n, *INPUT_SHAPE), dtype=np.uint8)
    frames[0] = 0
    if n > 1:
        frames[1] = 255
    return frames


@dataclass(frozen=True)
class OutsidePolicy:
    """``MODULE:FACTORY`` as a drive's novice source (``rgdagger.collect.session.NoviceSource``):
    ``load`` imports, calls the factory and checks the object on :func:`probe_frames`."""

    spec: str

    def __post_init__(self) -> None:
        module, sep, attr = self.spec.partition(":")
        if not sep or not module or not attr:
            raise PolicyError(
                f"--policy expects MODULE:FACTORY (e.g. {EXAMPLE} or policy.py:make), "
                f"got {self.spec!r}"
            )

    @property
    def checkpoint(self) -> None:
        """Nothing is attached to the log: the weights are the user's."""
        return None

    def load(self) -> OutsideNovice:
        module_name, _, attr = self.spec.partition(":")
        module = _import_module(module_name, self.spec)
        obj: Any = module
        for part in attr.split("."):
            if not hasattr(obj, part):
                names = sorted(
                    n for n in dir(obj) if not n.startswith("_") and callable(getattr(obj, n))
                )
                where = getattr(module, "__file__", module_name)
                raise PolicyError(
                    f"--policy {self.spec}: {module_name} ({where}) has no attribute "
                    f"{attr!r}; its callables: {', '.join(names[:12]) or 'none'}"
                )
            obj = getattr(obj, part)
        if not callable(obj):
            raise PolicyError(
                f"--policy {self.spec}: {attr} is a {type(obj).__name__}, not a factory "
                f"(a function or class called with no arguments)"
            )
        novice = OutsideNovice(_run_user("the factory", self.spec, obj), self.spec)
        novice.check(probe_frames())
        return novice

    def __str__(self) -> str:
        return self.spec
