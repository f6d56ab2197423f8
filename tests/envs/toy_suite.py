"""A third suite in one file: a MuJoCo point that reaches a target, two skills, its expert.

All a suite needs: a :class:`~ppl_rl.envs.SkillEnv` subclass (the simulator interface), its
skills, an expert, and one :func:`~ppl_rl.envs.register_suite` line (at the bottom).
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase

from ppl_rl import keys
from ppl_rl.envs import ACTION_DIM, SkillEnv, SkillSpec, SuiteEntry, register_suite

NAME = "toy_reach"
_XML = """
<mujoco>
  <option timestep="0.01"/>
  <visual><quality shadowsize="0" offsamples="0"/></visual>
  <worldbody>
    <light name="key" pos="0 0 2"/>
    <camera name="agentview" pos="0 -1.2 1.2" xyaxes="1 0 0 0 0.7 0.7"/>
    <geom type="plane" size="1 1 0.1" rgba=".8 .8 .8 1"/>
    <body name="target" mocap="true"><geom type="sphere" size="0.04" rgba="0 1 0 1" contype="0"
      conaffinity="0"/></body>
    <body name="point" pos="0 0 0.1">
      <joint name="x" type="slide" axis="1 0 0"/><joint name="y" type="slide" axis="0 1 0"/>
      <geom type="sphere" size="0.03" rgba="1 0 0 1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>
"""
STATE_DIM = 4  # point (x, y), target (x, y)
STEP, TOL = 0.05, 0.05


def _init(side: float):
    def init(env: ToyEnv, rng: np.random.Generator) -> dict:
        env.data.qpos[:] = 0.0
        target = np.array([side * rng.uniform(0.2, 0.5), rng.uniform(-0.3, 0.3)])
        env.data.mocap_pos[0, :2] = target
        mujoco.mj_forward(env.model, env.data)
        return {"target": target}

    return init


def _success(env: ToyEnv, info: dict) -> bool:
    return bool(np.linalg.norm(env.data.qpos[:2] - info["target"]) < TOL)


def toy_skills() -> list[SkillSpec]:
    return [SkillSpec("reach_left", "reach the target on the left", 20, "pretrain", ("reach",),
                      init_fn=_init(-1.0), success_fn=_success),
            SkillSpec("reach_right", "reach the target on the right", 20, "lifelong", ("reach",),
                      init_fn=_init(1.0), success_fn=_success)]


class ToyEnv(SkillEnv):
    """A skill of the toy suite: ``action[:2]`` moves the point by up to ``STEP``."""

    def __init__(self, skill: SkillSpec, image_size: int = 32, lighting: str = "warm", render: bool = True,
                 seed: int | None = None, device: str | torch.device = "cpu", suite_name: str = NAME) -> None:
        super().__init__(skill, STATE_DIM, image_size, lighting, render, device, suite_name)
        self.model = mujoco.MjModel.from_xml_string(_XML)
        self.data = mujoco.MjData(self.model)
        self.info: dict = {}
        self._rng = np.random.default_rng(0)
        self._start(seed)

    def _seed_sim(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def _begin_sim(self) -> bool:
        self.info = self.skill.init_fn(self, self._rng)
        return self.skill.success_fn(self, self.info)

    def _advance_sim(self, action: np.ndarray) -> bool:
        self.data.qpos[:2] += STEP * np.clip(action[:2], -1.0, 1.0)
        mujoco.mj_forward(self.model, self.data)
        return self.skill.success_fn(self, self.info)

    def state(self) -> np.ndarray:
        return np.concatenate([self.data.qpos[:2], self.info["target"]]).astype(np.float32)

    def set_lights(self, colours: np.ndarray) -> None:
        self.model.light_diffuse[0] = colours[0]
        self.model.vis.headlight.ambient[:] = colours[2]
        self.model.vis.headlight.diffuse[:] = colours[3]

    @property
    def render_model(self) -> mujoco.MjModel:
        return self.model

    @property
    def render_data(self) -> mujoco.MjData:
        return self.data


class ToyExpert:
    """Moves straight to the target, with Gaussian noise keyed on (seed, env seed, episode)."""

    def __init__(self, env, seed: int = 0, noise: float = 0.1) -> None:
        while not isinstance(env, ToyEnv) and hasattr(env, "base_env"):
            env = env.base_env
        self.env, self.seed, self.noise = env, int(seed), float(noise)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        env = self.env
        clean = np.zeros(ACTION_DIM, dtype=np.float32)
        clean[:2] = np.clip((env.info["target"] - env.data.qpos[:2]) / STEP, -1.0, 1.0)
        rng = np.random.default_rng([self.seed, env.seed_value, env.episode_index, env.step_count])
        noisy = clean.copy()
        noisy[:2] = np.clip(clean[:2] + rng.normal(0.0, self.noise, 2), -1.0, 1.0)
        td.set(keys.ACTION, torch.from_numpy(noisy))
        td.set(keys.EXPERT_ACTION, torch.from_numpy(clean))
        return td


TOY = register_suite(SuiteEntry(NAME, toy_skills, make_env=ToyEnv, make_expert=ToyExpert, proprio_dims=(0, 1)))
