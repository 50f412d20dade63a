"""rgdagger: interactive imitation learning for driving (Reward-Guided DAgger and friends).

Stages, each a subpackage and a command: ``rgdagger.collect`` (simulator, experts,
decision rules, rollouts), ``rgdagger.datasets`` (the MCAP log and the aggregator),
``rgdagger.train`` (the novice) and ``rgdagger.evaluate`` (tables, plots, Rerun replay).

Importing the package registers the Gymnasium environment ``rgdagger/Driving-v0`` without
importing Gymnasium, torch or OpenCV: if Gymnasium is already imported the id is registered
at once (a dictionary entry), otherwise when Gymnasium is first imported. In a fresh process
(a subprocess vector env) ``gym.make("rgdagger:rgdagger/Driving-v0")`` imports this package
first, so the id needs no import at all.
"""

from __future__ import annotations

import sys

TYPE_CHECKING = False  # not typing's: ``import typing`` alone costs about 10 ms
if TYPE_CHECKING:
    from typing import Any

__version__ = "0.1.0"

GYM_ENV_ID = "rgdagger/Driving-v0"
"""The simulator as a Gymnasium environment (``rgdagger.collect.gym_env.DrivingEnv``)."""
GYM_MAX_EPISODE_STEPS = 6000
"""The registered spec's ``max_episode_steps``: the longest drive of the default config
(the base track's 1200 s at 5 Hz). Every drive ends itself (truncated) at its own drive
time, so this limit never cuts a default drive short; a test checks it against the config."""


def register_gym_env(gymnasium: Any = None) -> None:
    """Register :data:`GYM_ENV_ID` with Gymnasium (idempotent; ``gymnasium``: the module)."""
    gym = gymnasium if gymnasium is not None else sys.modules["gymnasium"]
    if not hasattr(gym, "register"):  # a Gymnasium still importing itself: nothing to add to
        return
    if GYM_ENV_ID not in gym.registry:
        gym.register(
            id=GYM_ENV_ID,
            entry_point="rgdagger.collect.gym_env:DrivingEnv",
            max_episode_steps=GYM_MAX_EPISODE_STEPS,
            order_enforce=False,  # the env refuses step() before reset() itself
        )


class _RegisterOnGymnasiumImport:
    """A meta path finder that registers the env once ``import gymnasium`` has finished: it
    finds nothing itself, it only wraps the loader the other finders return for
    ``gymnasium``, then leaves ``sys.meta_path``."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> Any:
        if name != "gymnasium":
            return None
        from importlib.util import find_spec

        sys.meta_path.remove(self)  # the other finders answer; this one is done
        spec = find_spec(name)
        loader = None if spec is None else spec.loader
        if loader is None or not hasattr(loader, "exec_module"):
            return spec
        exec_module = loader.exec_module

        def exec_and_register(module: Any) -> None:
            exec_module(module)
            register_gym_env(module)

        loader.exec_module = exec_and_register  # type: ignore[method-assign]
        return spec


def _register_cheaply() -> None:
    if "gymnasium" in sys.modules:
        register_gym_env(sys.modules["gymnasium"])
    elif not any(isinstance(f, _RegisterOnGymnasiumImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _RegisterOnGymnasiumImport())


_register_cheaply()
