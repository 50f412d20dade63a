"""stable-baselines3 pieces for ``rgdagger/Driving-v0`` (the ``sb3`` extra).

- :class:`PilotNetExtractor`: the thesis's Fig. 3.3 network (``rgdagger.train.model``) as a
  ``BaseFeaturesExtractor``: the four convolutions and the three hidden fully connected
  layers (with their dropout), 10 features. The policy's action head, a linear layer of 10
  inputs, is Fig. 3.3's output layer. Pass ``net_arch=[]`` so nothing is added between::

      policy_kwargs = dict(features_extractor_class=PilotNetExtractor, net_arch=[])

- :class:`ExpertPolicy`: the privileged AI expert as an SB3 ``BasePolicy``, for libraries
  that need a policy object (``imitation``'s ``SimpleDAggerTrainer``, its rollouts). The
  expert acts on the simulator's state, not on pixels, so the policy is bound to a vector
  env of :class:`~rgdagger.collect.gym_env.DrivingEnv` and answers, for the observations
  that env returned last, each env's :meth:`~rgdagger.collect.gym_env.DrivingEnv.expert_action`.

- :class:`SB3Steering`: any SB3 model or policy as the ``predict(frame) -> steering`` object
  that ``rgdagger-evaluate drive --policy module:factory`` drives with.

Works with stable-baselines3 2.2 (the one ``imitation`` 1.0.1 pins, on Gymnasium 0.29) and
2.4+ (Gymnasium 1.x). Observations must reach the extractor as SB3 preprocesses images by
default (``normalize_images=True``: floats in [0, 1]), channels last (66, 200, 3) or
channels first (3, 66, 200) as ``VecTransposeImage`` gives them.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import VecEnv
from torch.nn import functional as F

from rgdagger.datasets.network_input import INPUT_SHAPE
from rgdagger.train.model import FC_LAYERS, PilotNet

FEATURES = FC_LAYERS[-1][0]
"""Features out of the extractor: the last hidden layer of Fig. 3.3 (10)."""


def _layout(space: spaces.Space) -> str:
    shape = getattr(space, "shape", None)
    h, w, c = INPUT_SHAPE
    if shape == (h, w, c):
        return "hwc"
    if shape == (c, h, w):
        return "chw"
    raise ValueError(
        f"PilotNetExtractor takes observations of shape {INPUT_SHAPE} or {(c, h, w)} "
        f"(the driver view), got {shape}"
    )


class PilotNetExtractor(BaseFeaturesExtractor):
    """Fig. 3.3 without its output layer: (B, 66, 200, 3) images in [0, 1] -> (B, 10).

    The layers are a :class:`~rgdagger.train.model.PilotNet`'s (``self.net``, without its
    output layer ``out``, whose place the policy's action head takes), so one of our
    networks' weights can be copied in (``net.load_state_dict(state, strict=False)``) and out.
    """

    def __init__(self, observation_space: spaces.Box) -> None:
        super().__init__(observation_space, FEATURES)
        self.layout = _layout(observation_space)
        self.net = PilotNet()
        del self.net.out  # Fig. 3.3's output layer is the policy's action head

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        x = observations if self.layout == "chw" else observations.permute(0, 3, 1, 2)
        x = x.mul(2.0).sub(1.0)  # [0, 1] -> [-1, 1], as PilotNet's normalise does for uint8
        n = self.net
        for conv in (n.conv1, n.conv2, n.conv3, n.conv4):
            x = F.relu(conv(x))
        x = x.flatten(1)
        for fc in (n.fc1, n.fc2, n.fc3):
            x = n.dropout(F.relu(fc(x)))
        return x


class ExpertPolicy(BasePolicy):
    """The AI expert of each env of ``venv`` as an SB3 policy.

    ``predict(obs)`` must be given the observations ``venv`` returned last (from ``reset``
    or ``step``): the expert's actions are for those states, read from each env's
    ``expert_action()`` (through ``env_method``, so ``DummyVecEnv`` and ``SubprocVecEnv``
    both work, under any wrappers). A batch of another size is refused.
    """

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv.observation_space, venv.action_space)
        self.venv = venv

    def _predict(self, observation: Any, deterministic: bool = False) -> torch.Tensor:
        n = len(observation)
        if n != self.venv.num_envs:
            raise ValueError(
                f"ExpertPolicy answers for the {self.venv.num_envs} envs of its vector env "
                f"(their last observations), got a batch of {n}"
            )
        acts = np.stack(self.venv.env_method("expert_action")).astype(np.float32)
        return torch.as_tensor(acts.reshape(n, -1), device=self.device)

    def forward(self, *args: Any, **kwargs: Any) -> torch.Tensor:
        return self._predict(*args, **kwargs)


class SB3Steering:
    """An SB3 model or policy as ``predict(frame) -> steering`` (``--policy``'s protocol).

    ``predict_batch(frames)`` (N, 66, 200, 3) uint8 -> (N,) steering, deterministic.
    """

    def __init__(self, model: Any) -> None:
        self.model = model

    def predict_batch(self, frames: np.ndarray) -> np.ndarray:
        actions, _ = self.model.predict(frames, deterministic=True)
        return np.asarray(actions, np.float32).reshape(len(frames))

    def predict(self, frame: np.ndarray) -> float:
        return float(self.predict_batch(frame[None])[0])
