"""Imitation-style behaviour cloning with stable-baselines3 machinery on rgdagger/Driving-v0.

    pip install 'rgdagger[sb3]'
    OMP_NUM_THREADS=1 python examples/sb3_bc.py --steps 1500 --epochs 10 --out sb3_bc.safetensors
    RGDAGGER_SB3_POLICY=sb3_bc.safetensors rgdagger-evaluate drive \\
        --policy examples/sb3_bc.py:load --algo sb3-bc --iteration 1 --out sb3_bc_test.mcap

What it does, as ``imitation``'s ``BC`` would (its loss, its defaults):

1. Expert rollouts: :class:`rgdagger.collect.sb3.ExpertPolicy` (the privileged AI expert as
   an SB3 policy) drives a ``DummyVecEnv`` of the env on the base track (``kind="base"``,
   track 0: the road of the toolkit's own D0), and every (observation, action) pair is kept.
2. Supervised BC of an SB3 ``ActorCriticPolicy`` whose features extractor is the Fig. 3.3
   network (:class:`rgdagger.collect.sb3.PilotNetExtractor`, ``net_arch=[]``): minimise
   ``-log_prob(expert action) - ent_weight * entropy`` over shuffled minibatches with the
   policy's own Adam optimizer.
3. The weights are written as safetensors (no pickle: SB3's ``policy.save`` is a torch
   pickle); :func:`load` rebuilds the policy from code and returns it as the
   ``predict(frame) -> steering`` object ``--policy`` drives (its mean action).

Everything is seeded (``--seed``): the same arguments give the same weights on one thread.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from safetensors.torch import load_file, save_file
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.utils import set_random_seed
from stable_baselines3.common.vec_env import DummyVecEnv

import rgdagger  # noqa: F401  registers rgdagger/Driving-v0
from rgdagger.collect.sb3 import ExpertPolicy, PilotNetExtractor, SB3Steering
from rgdagger.config import Config

ENT_WEIGHT = 1e-3
"""imitation's BC default entropy weight."""
ALIASES = ("pi_features_extractor.", "vf_features_extractor.")
"""Other names of the one shared extractor in an ActorCriticPolicy's state dict."""


@dataclass
class Rollouts:
    """Expert (observation, action) pairs."""

    obs: np.ndarray
    """(N, 66, 200, 3) uint8."""
    acts: np.ndarray
    """(N, 1) float32."""


def collect(steps: int, seed: int = 0, config: Config | None = None) -> Rollouts:
    """``steps`` expert steps on the base track (one env; the drive is ``steps`` long)."""
    cfg = config or Config()
    seconds = steps * cfg.sim.dt

    def make() -> gym.Env:
        return gym.make("rgdagger/Driving-v0", config=cfg, kind="base", track_index=0,
                        duration_s=seconds)  # fmt: skip

    venv = DummyVecEnv([make])
    venv.seed(seed)
    expert = ExpertPolicy(venv)
    obs_list, act_list = [], []
    obs = venv.reset()
    for _ in range(steps):
        acts, _ = expert.predict(obs, deterministic=True)
        obs_list.append(obs)
        act_list.append(acts)
        obs, _, _, _ = venv.step(acts)  # the last step ends the drive (auto-reset)
    venv.close()
    return Rollouts(np.concatenate(obs_list), np.concatenate(act_list).astype(np.float32))


def make_policy(lr: float = 1e-3) -> ActorCriticPolicy:
    """The SB3 policy: Fig. 3.3 as its features extractor, nothing between it and the head."""
    env_obs = gym.spaces.Box(0, 255, (66, 200, 3), np.uint8)
    env_act = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    return ActorCriticPolicy(
        env_obs,
        env_act,
        lr_schedule=lambda _: lr,
        net_arch=[],
        features_extractor_class=PilotNetExtractor,
    )


def train_bc(
    policy: ActorCriticPolicy, data: Rollouts, epochs: int, batch_size: int = 64, seed: int = 0
) -> list[float]:
    """imitation's BC loss over ``epochs`` of shuffled minibatches; the mean loss per epoch."""
    rng = np.random.default_rng(seed)
    obs = torch.as_tensor(data.obs)
    acts = torch.as_tensor(data.acts)
    losses = []
    policy.set_training_mode(True)
    for _ in range(epochs):
        order = rng.permutation(len(obs))
        total = 0.0
        for start in range(0, len(order), batch_size):
            idx = torch.as_tensor(order[start : start + batch_size])
            batch_obs = policy.obs_to_tensor(obs[idx].numpy())[0]
            _, log_prob, entropy = policy.evaluate_actions(batch_obs, acts[idx])
            assert entropy is not None  # a Gaussian policy has one
            loss = -log_prob.mean() - ENT_WEIGHT * entropy.mean()
            policy.optimizer.zero_grad()
            loss.backward()
            policy.optimizer.step()
            total += loss.item() * len(idx)
        losses.append(total / len(order))
    policy.set_training_mode(False)
    return losses


def run(steps: int, epochs: int, out: Path, seed: int = 0) -> dict[str, float]:
    """Collect, train, save; returns the timings (s) and the first and last epoch's loss."""
    set_random_seed(seed)
    t0 = time.perf_counter()
    data = collect(steps, seed)
    t1 = time.perf_counter()
    policy = make_policy()
    losses = train_bc(policy, data, epochs, seed=seed)
    t2 = time.perf_counter()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    state = {k: v for k, v in policy.state_dict().items() if not k.startswith(ALIASES)}
    save_file(state, str(tmp))  # each tensor once, by one name: the same weights, same bytes
    tmp.replace(out)
    return {"collect_s": t1 - t0, "train_s": t2 - t1, "first_loss": losses[0],
            "last_loss": losses[-1]}  # fmt: skip


def load() -> SB3Steering:
    """``--policy examples/sb3_bc.py:load``: the weights in ``$RGDAGGER_SB3_POLICY``."""
    path = os.environ.get("RGDAGGER_SB3_POLICY", "sb3_bc.safetensors")
    policy = make_policy()
    missing, unexpected = policy.load_state_dict(load_file(path), strict=False)
    if unexpected or not all(k.startswith(ALIASES) for k in missing):
        raise ValueError(f"{path}: not this policy's weights ({unexpected or missing})")
    policy.set_training_mode(False)
    return SB3Steering(policy)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500, help="expert steps (5 per second)")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("sb3_bc.safetensors"))
    args = parser.parse_args(argv)
    res = run(args.steps, args.epochs, args.out, args.seed)
    print(f"{args.out}: {args.steps} expert steps in {res['collect_s']:.1f} s, {args.epochs} "
          f"epochs in {res['train_s']:.1f} s, loss {res['first_loss']:.3f} -> "
          f"{res['last_loss']:.3f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
