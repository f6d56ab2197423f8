"""N simulators of one skill stepped inside one TorchRL env (batch size ``[N]``), for any suite.

Evaluation runs many seeded episodes of the same skill; stepping them together amortises the
per-step cost of TensorDict bookkeeping and of the env transforms (flow, frame history) over the
batch, and lets the policy plan every episode's action chunk in one call.

Why not :class:`torchrl.envs.SerialEnv`: it steps N full single envs and stacks N
TensorDicts per step; here the simulators are stepped directly and one TensorDict is built for
the batch (``benchmarks/bench_eval.py`` prints both env-step rates side by side).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from collections.abc import Callable, Sequence

import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from ppl_rl import keys
from ppl_rl.envs.base import SkillEnv, observation_tensordict, renders_at, skill_specs

__all__ = ["SkillBatchEnv"]



class SkillBatchEnv(EnvBase):
    """``n_envs`` episodes of one skill, stepped together (batch size ``[n_envs]``), for any suite.

    Each element is a :class:`~ppl_rl.envs.base.SkillEnv` of the suite (built by ``make_element``,
    without its own rendering) with its own initial-state generator, so element ``i`` seeded with
    ``s`` (:meth:`set_seeds`) draws the very initial state a single env seeded with ``s`` draws, and
    steps the same physics. Keys, shapes (with a leading ``[n_envs]``) and done semantics are those
    of the single env.

    The elements render through one renderer (its GL context costs ~40 ms to create, a Meta-World
    one ~0.5 s; the rest of an element ~2 ms): their models are copies of one scene, so element
    ``i`` is drawn by updating the shared scene from its own data, under its own lights (set on
    element 0's model, which the renderer draws with).

    Supports TorchRL's partial resets (``"_reset"`` ``[n_envs, 1]``) and partial steps
    (``"_step"``, written by ``rollout(..., break_when_all_done=True)``): elements that are not
    stepped keep their state and repeat their last observation.

    Args:
        make_element: ``() -> SkillEnv`` of the skill, with ``render=False`` (the suite's env
            factory, e.g. ``functools.partial(TabletopEnv, skill, render=False)``).
        n_envs: number of simulators (``>= 1``).
        render: render ``keys.IMAGE``. Defaults to ``True``.
        seed: element ``i`` is seeded with ``seed + i``. Defaults to ``None`` (``0 + i``).
        device: device of the output tensors. Defaults to ``"cpu"``.

    Example:
        >>> from ppl_rl.envs import make_env
        >>> env = make_env(skill="grasp_cube", render=False, n_envs=3)
        >>> env.set_seeds([11, 12, 13])
        >>> env.rollout(4)["next", "observation", "state"].shape
        torch.Size([3, 4, 31])
    """

    def __init__(
        self,
        make_element: Callable[[], SkillEnv],
        n_envs: int,
        render: bool = True,
        seed: int | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        if not isinstance(n_envs, int) or n_envs < 1:
            raise ValueError(f"n_envs must be an int >= 1, got {n_envs!r}.")
        super().__init__(device=device, batch_size=torch.Size([n_envs]))
        self.envs = [make_element() for _ in range(n_envs)]
        first = self.envs[0]
        self.skill = first.skill
        self.suite_name = first.suite_name
        self.n_envs = n_envs
        self.render_images = bool(render)
        #: As :attr:`SkillEnv.render_schedule <ppl_rl.envs.base.SkillEnv.render_schedule>`, per
        #: element (each at its own episode step).
        self.render_schedule: tuple[int, int] | None = None
        self.image_size = first.image_size
        self._renderer = None
        self._lights: np.ndarray | None = None
        if self.render_images and not first.own_frames:
            self._renderer = mujoco.Renderer(first.render_model, self.image_size, self.image_size)
        self.state_dim = first.state_dim
        self.action_dim = first.action_dim
        self._frames = np.zeros((n_envs, self.image_size, self.image_size, 3), dtype=np.uint8)
        self._states = np.zeros((n_envs, self.state_dim), dtype=np.float32)
        self._done = np.zeros(n_envs, dtype=bool)
        self._success = np.zeros(n_envs, dtype=bool)
        self._truncated = np.zeros(n_envs, dtype=bool)
        self._skill_id = torch.full((n_envs, 1), self.skill.index, dtype=torch.int64, device=self.device)
        one = skill_specs(self.state_dim, self.image_size, self.render_images, self.skill.instruction,
                          torch.device("cpu"), self.action_dim)
        self.observation_spec = one["observation_spec"].expand(n_envs).to(self.device)
        self.action_spec = one["action_spec"].expand(n_envs, self.action_dim).to(self.device)
        self.reward_spec = one["reward_spec"].expand(n_envs, 1).to(self.device)
        self.done_spec = one["done_spec"].expand(n_envs).to(self.device)
        self._set_seed(seed)

    # --- seeding ------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        base = 0 if seed is None else int(seed)
        self.set_seeds([base + i for i in range(self.n_envs)])

    def set_seeds(self, seeds: Sequence[int]) -> None:
        """Seeds element ``i`` with ``seeds[i]``: its next reset draws that seed's initial state."""
        if len(seeds) != self.n_envs:
            raise ValueError(f"set_seeds needs {self.n_envs} seeds (one per element), got {len(seeds)}.")
        for env, s in zip(self.envs, seeds):
            env._set_seed(int(s))

    # --- EnvBase API --------------------------------------------------------------------
    def _mask(self, td: TensorDictBase | None, key: str) -> np.ndarray:
        if td is None or key not in td.keys():
            return np.ones(self.n_envs, dtype=bool)
        return td.get(key).reshape(self.n_envs, -1).any(-1).cpu().numpy()

    def _refresh(self, i: int) -> None:
        env = self.envs[i]
        self._states[i] = env.state()
        if self.render_images and env.own_frames:  # the element's simulator rendered it in its step
            self._frames[i] = env.current_frame()
        elif self._renderer is not None and renders_at(self.render_schedule, env.step_count):
            lights = env.lighting(env.step_count)
            if self._lights is None or not np.array_equal(lights, self._lights):
                self.envs[0].set_lights(lights)  # the shared renderer draws with model 0's lights
                self._lights = np.array(lights, copy=True)
            self._renderer.update_scene(env.render_data, camera=env.camera, scene_option=env.scene_option)
            self._renderer.render(out=self._frames[i])

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        for i in np.flatnonzero(self._mask(tensordict, "_reset")):
            self._success[i] = self.envs[i].begin_episode()
            self._done[i] = self._truncated[i] = False
            self._refresh(i)
        false = torch.zeros(self.n_envs, 1, dtype=torch.bool, device=self.device)
        return self._observe({keys.DONE: false, keys.TERMINATED: false.clone(), keys.TRUNCATED: false.clone()})

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        if not isinstance(action, torch.Tensor) or action.shape != (self.n_envs, self.action_dim) or \
                action.dtype != torch.float32:
            got = (f"shape={tuple(action.shape)}, dtype={action.dtype}" if isinstance(action, torch.Tensor)
                   else type(action).__name__)
            raise ValueError(f"{type(self).__name__} expects {keys.ACTION!r} float32 of shape "
                             f"({self.n_envs}, {self.action_dim}); got {got}.")
        actions = action.detach().cpu().numpy()
        for i in np.flatnonzero(self._mask(tensordict, "_step")):
            self._success[i], self._truncated[i] = self.envs[i].advance(actions[i])
            self._done[i] = self._success[i] or self._truncated[i]
            self._refresh(i)
        flags = torch.from_numpy(np.stack([self._success, self._truncated, self._done])).to(self.device)
        success, truncated, done = flags.unsqueeze(-1).unbind(0)
        return self._observe({keys.REWARD: success.to(torch.float32), keys.TERMINATED: success.clone(),
                              keys.TRUNCATED: truncated, keys.DONE: done})

    def _observe(self, extra: dict[str, torch.Tensor]) -> TensorDict:
        state = torch.from_numpy(self._states.copy()).to(self.device)
        image = None
        if self.render_images:
            image = torch.from_numpy(np.ascontiguousarray(self._frames.transpose(0, 3, 1, 2))).to(self.device)
        success = torch.from_numpy(self._success.copy()).to(self.device).unsqueeze(-1)
        return observation_tensordict(state, image, self._skill_id.clone(), success, self.skill.instruction,
                                      extra, torch.Size([self.n_envs]), self.device)

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        for env in self.envs:
            if not env.is_closed:
                env.close(raise_if_closed=False)
        super().close(raise_if_closed=raise_if_closed)
