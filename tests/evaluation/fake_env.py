"""A tiny TorchRL env whose success depends on the action, and policies for it."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from ppl_rl import keys

STEP = 0.25
TOL = 0.15


class ReachEnv(EnvBase):
    """1-D reaching: ``pos`` starts at 0, the target is drawn in [-1, 1] from the seeded generator.

    ``pos += STEP * action``; success (and termination) once ``|pos - target| < TOL``;
    truncation at ``horizon`` steps. The state is ``[pos, target]``; the image a tiny frame whose
    brightness encodes ``pos`` (for video tests).
    """

    def __init__(self, horizon: int = 10, image_size: int = 8, render: bool = True):
        super().__init__(batch_size=torch.Size([]))
        self.horizon = horizon
        self.image_size = image_size
        self.render = render
        self.rng = np.random.default_rng(0)
        self.n_resets = 0
        obs = {
            keys.STATE: Unbounded(shape=(2,), dtype=torch.float32),
            keys.SUCCESS: Categorical(2, shape=(1,), dtype=torch.bool),
            keys.INSTRUCTION: NonTensor(shape=(), example_data="reach the target"),
        }
        if render:
            obs[keys.IMAGE] = Bounded(0, 255, shape=(3, image_size, image_size), dtype=torch.uint8)
        self.observation_spec = Composite(obs)
        self.action_spec = Bounded(-1.0, 1.0, shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))
        self.done_spec = Composite(
            {
                k: Categorical(2, shape=(1,), dtype=torch.bool)
                for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED)
            }
        )

    def _obs(self) -> TensorDict:
        td = TensorDict(
            {
                keys.STATE: torch.tensor([self.pos, self.target], dtype=torch.float32),
                keys.SUCCESS: torch.tensor([abs(self.pos - self.target) < TOL]),
                keys.INSTRUCTION: "reach the target",
            },
            batch_size=[],
        )
        if self.render:
            level = int(np.clip((self.pos + 1) * 127, 0, 255))
            td.set(keys.IMAGE, torch.full((3, self.image_size, self.image_size), level, dtype=torch.uint8))
        return td

    def _reset(self, tensordict: TensorDictBase | None = None) -> TensorDictBase:
        self.n_resets += 1
        self.target = float(self.rng.uniform(-1.0, 1.0))
        self.pos = 0.0
        self.t = 0
        td = self._obs()
        td.set(keys.SUCCESS, torch.tensor([False]))
        td.set(keys.DONE, torch.tensor([False]))
        td.set(keys.TERMINATED, torch.tensor([False]))
        td.set(keys.TRUNCATED, torch.tensor([False]))
        return td

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        a = float(tensordict.get(keys.ACTION).clamp(-1, 1).item())
        self.pos += STEP * a
        self.t += 1
        td = self._obs()
        success = bool(td.get(keys.SUCCESS).item())
        truncated = (not success) and self.t >= self.horizon
        td.set(keys.REWARD, torch.tensor([float(success)]))
        td.set(keys.TERMINATED, torch.tensor([success]))
        td.set(keys.TRUNCATED, torch.tensor([truncated]))
        td.set(keys.DONE, torch.tensor([success or truncated]))
        return td

    def _set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)


def expert_policy(td: TensorDictBase) -> TensorDictBase:
    """Moves straight to the target: always succeeds within 5 steps."""
    pos, target = td.get(keys.STATE).unbind(-1)
    td.set(keys.ACTION, ((target - pos) / STEP).clamp(-1, 1).unsqueeze(-1))
    return td


def right_only_policy(td: TensorDictBase) -> TensorDictBase:
    """Moves only right: succeeds exactly on the initial states with target > -TOL."""
    pos, target = td.get(keys.STATE).unbind(-1)
    td.set(keys.ACTION, ((target - pos) / STEP).clamp(0, 1).unsqueeze(-1))
    return td


def noisy_policy(td: TensorDictBase) -> TensorDictBase:
    """The expert plus torch noise: its outcome depends on torch's global generator."""
    td = expert_policy(td)
    td.set(keys.ACTION, (td.get(keys.ACTION) + 1.5 * torch.randn(1)).clamp(-1, 1))
    return td


def target_of_seed(seed: int) -> float:
    return float(np.random.default_rng(seed).uniform(-1.0, 1.0))
