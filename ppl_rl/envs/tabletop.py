"""TorchRL environment of the embedded tabletop skill suite."""

from __future__ import annotations

import os

# Headless rendering needs the GL backend chosen before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import torch

from ppl_rl.envs.base import ACTION_DIM, SkillEnv
from ppl_rl.envs.sim import PROPRIO_DIMS, STATE_DIM, TabletopSim, state_bounds
from ppl_rl.envs.skills import SkillSpec, tabletop_skills
from ppl_rl.envs.suites import SuiteEntry, register_suite

__all__ = ["ACTION_DIM", "TABLETOP", "TabletopEnv"]


class TabletopEnv(SkillEnv):
    """One skill of the tabletop suite as a TorchRL environment (batch size ``[]``).

    A :class:`~ppl_rl.envs.base.SkillEnv` over :class:`~ppl_rl.envs.sim.TabletopSim`. The scene
    (table, Cartesian parallel-jaw gripper, cube, mug, banana, plate, pot with a
    handle, a cabinet with a drawer, a button) is shared by all skills; a skill sets the
    instruction, the initial articulation, the success predicate and the horizon. Control runs
    at 20 Hz (``n_substeps`` physics steps of 5 ms per action).

    Observations:
        ``keys.IMAGE``: uint8 ``[3, H, W]`` from the ``agentview`` camera (only if ``render``).
        ``keys.STATE``: float32 ``[31]``, the same layout for every skill::

            0:3    gripper TCP position (x, y, z), metres, world frame
            3      gripper width (distance between the fingers), metres
            4:9    cube   position (3), sin(yaw), cos(yaw)
            9:14   mug    position (3), sin(yaw), cos(yaw)
            14:19  banana position (3), sin(yaw), cos(yaw)
            19:24  plate  position (3), sin(yaw), cos(yaw)
            24:29  pot    position (3), sin(yaw), cos(yaw)
            29     drawer opening (0 closed, up to 0.16 m)
            30     button displacement (0 at rest, down to -0.014 m)

        ``keys.INSTRUCTION``: the skill's instruction (``NonTensor`` string).
        ``keys.SKILL_ID``: int64 ``[1]``, the skill's index in its suite.
        ``keys.SUCCESS``: bool ``[1]``, the skill's success predicate.

    Action: float32 ``[4]`` in ``[-1, 1]``: ``(dx, dy, dz)`` scaled by 1 cm per step, and the
    gripper command (+1 closes, -1 opens). Reward is 1 on success, else 0. An episode terminates
    on success and is truncated at the skill's horizon.

    Args:
        skill: the :class:`~ppl_rl.envs.skills.SkillSpec` to run.
        image_size: rendered image height and width. Defaults to 64.
        lighting: a lighting preset or schedule (see :func:`~ppl_rl.envs.lighting.valid_lighting`).
            Defaults to ``"warm"``.
        render: whether to render ``keys.IMAGE``. Defaults to ``True``.
        seed: seed of the initial-state generator. Defaults to ``None`` (seed 0).
        device: device of the output tensors. Defaults to ``"cpu"``.
        n_substeps: physics steps per control step. Defaults to 10.
        suite_name: name of the suite the skill comes from (for bookkeeping).

    Example:
        >>> from ppl_rl.envs import make_env
        >>> env = make_env(skill="grasp_cube", render=False, seed=0)
        >>> td = env.rollout(5)
        >>> td["next", "observation", "state"].shape
        torch.Size([5, 31])
    """

    def __init__(
        self,
        skill: SkillSpec,
        image_size: int = 64,
        lighting: str = "warm",
        render: bool = True,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        n_substeps: int = 10,
        suite_name: str = "tabletop",
    ) -> None:
        super().__init__(skill, STATE_DIM, image_size, lighting, render, device, suite_name)
        self.n_substeps = int(n_substeps)
        self.sim = TabletopSim(n_substeps=self.n_substeps, offscreen_size=max(image_size, 256))
        self._rng = np.random.default_rng(0)
        self.episode_info: dict = {}
        self._start(seed)

    # --- the simulator interface --------------------------------------------------------
    def _seed_sim(self, seed: int) -> None:
        self._rng = np.random.default_rng(seed)

    def _begin_sim(self) -> bool:
        self.episode_info = self.skill.init_fn(self.sim, self._rng)
        return self.skill.success_fn(self.sim, self.episode_info)

    def _advance_sim(self, action: np.ndarray) -> bool:
        self.sim.apply_action(action)
        return self.skill.success_fn(self.sim, self.episode_info)

    def state(self) -> np.ndarray:
        """The current state, float32 ``[31]``."""
        return self.sim.state()

    def set_lights(self, colours: np.ndarray) -> None:
        self.sim.set_lights(colours)

    @property
    def render_model(self) -> mujoco.MjModel:
        return self.sim.model

    @property
    def render_data(self) -> mujoco.MjData:
        return self.sim.data


def _expert(env, seed: int = 0, noise: float = 0.1):
    from ppl_rl.envs.expert import ScriptedExpert  # it imports this module

    return ScriptedExpert(env, seed=seed, noise=noise)


#: The tabletop suite's registry entry (proprioception: gripper position and width).
TABLETOP = register_suite(SuiteEntry("tabletop", tabletop_skills, make_env=TabletopEnv, make_expert=_expert,
                                     state_bounds=state_bounds, proprio_dims=PROPRIO_DIMS))
