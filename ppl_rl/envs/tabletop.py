"""TorchRL environment of the embedded tabletop skill suite."""

from __future__ import annotations

import os

# Headless rendering needs the GL backend chosen before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import torch
from tensordict import NonTensorData, TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase

from ppl_rl import keys
from ppl_rl.envs.lighting import LightingSchedule
from ppl_rl.envs.sim import STATE_DIM, TabletopSim
from ppl_rl.envs.skills import SkillSpec

ACTION_DIM = 4
_EMPTY = torch.Size([])


class TabletopEnv(EnvBase):
    """One skill of the tabletop suite as a TorchRL environment (batch size ``[]``).

    The scene (table, Cartesian parallel-jaw gripper, cube, mug, banana, plate, pot with a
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
        if not isinstance(image_size, int) or image_size < 8:
            raise ValueError(f"image_size must be an int >= 8, got {image_size!r}.")
        super().__init__(device=device, batch_size=torch.Size([]))
        self.skill = skill
        self.suite_name = suite_name
        self.image_size = image_size
        self.render_images = bool(render)
        self.lighting = LightingSchedule(lighting, skill.horizon)
        self.n_substeps = int(n_substeps)
        self.sim = TabletopSim(n_substeps=self.n_substeps, offscreen_size=max(image_size, 256))
        self.state_dim = STATE_DIM
        self.action_dim = ACTION_DIM
        # One renderer per env, reused for every frame (creating one costs a GL context).
        self._renderer = (
            mujoco.Renderer(self.sim.model, image_size, image_size) if self.render_images else None
        )
        self._camera = "agentview"
        self._frame = np.empty((image_size, image_size, 3), dtype=np.uint8)
        self._rng = np.random.default_rng(0)
        self.seed_value = 0
        self.episode_index = -1
        self.step_count = 0
        self.episode_info: dict = {}
        self._skill_id = torch.tensor([skill.index], dtype=torch.int64, device=self.device)
        self._make_specs()
        self._set_seed(seed if seed is not None else 0)

    # --- specs --------------------------------------------------------------------------
    def _make_specs(self) -> None:
        # Reads only what every skill env of the package sets (state_dim, render_images,
        # image_size, skill, device): MetaWorldEnv uses it as is.
        obs = {"state": Unbounded(shape=(self.state_dim,), dtype=torch.float32, device=self.device)}
        if self.render_images:
            s = self.image_size
            obs["image"] = Composite(
                agentview=Bounded(0, 255, shape=(3, s, s), dtype=torch.uint8, device=self.device),
                device=self.device,
            )
        self.observation_spec = Composite(
            {
                keys.OBSERVATION: Composite(obs, device=self.device),
                keys.INSTRUCTION: NonTensor(shape=(), example_data=self.skill.instruction,
                                            device=self.device),
                keys.SKILL_ID: Unbounded(shape=(1,), dtype=torch.int64, device=self.device),
                keys.SUCCESS: Categorical(2, shape=(1,), dtype=torch.bool, device=self.device),
            },
            device=self.device,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(ACTION_DIM,), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=(1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            {
                k: Categorical(2, shape=(1,), dtype=torch.bool, device=self.device)
                for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED)
            },
            device=self.device,
        )

    # --- EnvBase API --------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        seed = 0 if seed is None else int(seed)
        self.seed_value = seed
        self._rng = np.random.default_rng(seed)
        # Episodes are counted from the seed so that experts can key their randomness on
        # (seed, episode) and a re-seeded env replays bit-identically.
        self.episode_index = -1

    def begin_episode(self) -> bool:
        """Draws the next initial state from the env's generator; returns the success flag.

        The simulator-level part of :meth:`reset`, shared with
        :class:`~ppl_rl.envs.batched.TabletopBatchEnv`.
        """
        self.episode_index += 1
        self.step_count = 0
        self.episode_info = self.skill.init_fn(self.sim, self._rng)
        return bool(self.skill.success_fn(self.sim, self.episode_info))

    def advance(self, action: np.ndarray) -> tuple[bool, bool]:
        """Applies one ``[4]`` action to the simulator; returns ``(success, truncated)``.

        The simulator-level part of :meth:`step`, shared with
        :class:`~ppl_rl.envs.batched.TabletopBatchEnv`.
        """
        self.sim.apply_action(action)
        self.step_count += 1
        success = bool(self.skill.success_fn(self.sim, self.episode_info))
        return success, self.step_count >= self.skill.horizon and not success

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        success = self.begin_episode()
        flags = torch.tensor([[success], [False], [False], [False]], device=self.device).unbind(0)
        return self._observe(flags[0], {keys.DONE: flags[1], keys.TERMINATED: flags[2],
                                        keys.TRUNCATED: flags[3]})

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        if (
            not isinstance(action, torch.Tensor)
            or action.shape != (ACTION_DIM,)
            or action.dtype != torch.float32
        ):
            got = (
                f"shape={tuple(action.shape)}, dtype={action.dtype}"
                if isinstance(action, torch.Tensor) else type(action).__name__
            )
            raise ValueError(
                f"{type(self).__name__} expects {keys.ACTION!r} as Bounded(low=-1, high=1, "
                f"shape=({ACTION_DIM},), dtype=torch.float32); got {got}."
            )
        success, truncated = self.advance(action.detach().cpu().numpy())
        # One allocation for all per-step flags (small-tensor creation dominates the step cost).
        flags = torch.tensor(
            [[success], [success], [truncated], [success or truncated]], device=self.device
        ).unbind(0)
        reward = flags[0].to(torch.float32)
        return self._observe(flags[0], {keys.REWARD: reward, keys.TERMINATED: flags[1],
                                        keys.TRUNCATED: flags[2], keys.DONE: flags[3]})

    # --- observations -------------------------------------------------------------------
    def _observe(self, success: torch.Tensor, extra: dict[str, torch.Tensor]) -> TensorDict:
        state = torch.from_numpy(self.sim.state())
        if self.device.type != "cpu":
            state = state.to(self.device)
        obs = {"state": state}
        if self.render_images:
            # ``_new_unsafe`` skips the checks of TensorDict's constructor: the content is built
            # here and known to be consistent, and the checks cost as much as the physics.
            obs["image"] = TensorDict._new_unsafe({"agentview": self._render_image()}, batch_size=_EMPTY,
                                                  device=self.device)
        out = TensorDict._new_unsafe(
            {
                keys.OBSERVATION: TensorDict._new_unsafe(obs, batch_size=_EMPTY, device=self.device),
                keys.SKILL_ID: self._skill_id.clone(),
                keys.SUCCESS: success,
                keys.INSTRUCTION: NonTensorData(self.skill.instruction, batch_size=_EMPTY,
                                                device=self.device),
                **extra,
            },
            batch_size=_EMPTY,
            device=self.device,
        )
        return out

    def render_into(self, out: np.ndarray) -> None:
        """Renders the agentview frame into ``out`` (uint8 ``[H, W, 3]``)."""
        if not self.lighting.is_static or self.step_count == 0:
            self.sim.set_lights(self.lighting(self.step_count))
        self._renderer.update_scene(self.sim.data, camera=self._camera)
        self._renderer.render(out=out)

    def _render_image(self) -> torch.Tensor:
        self.render_into(self._frame)
        img = torch.from_numpy(self._frame.transpose(2, 0, 1).copy())
        return img if self.device.type == "cpu" else img.to(self.device)

    def render_frame(self, size: int | None = None) -> np.ndarray:
        """Renders the current scene as an ``[H, W, 3]`` uint8 array (e.g. for figures).

        Args:
            size: image size; defaults to the env's ``image_size``. A different size uses a
                temporary renderer.
        """
        self.sim.set_lights(self.lighting(self.step_count))
        if size is None or (size == self.image_size and self._renderer is not None):
            if self._renderer is None:
                self._renderer = mujoco.Renderer(self.sim.model, self.image_size, self.image_size)
            self._renderer.update_scene(self.sim.data, camera=self._camera)
            return self._renderer.render().copy()
        with mujoco.Renderer(self.sim.model, size, size) as r:
            r.update_scene(self.sim.data, camera=self._camera)
            return r.render().copy()

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close(raise_if_closed=raise_if_closed)
