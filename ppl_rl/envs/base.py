"""The skill-env base: one skill of a suite as a TorchRL env over a small simulator interface.

Every suite's env (:class:`~ppl_rl.envs.tabletop.TabletopEnv`, Meta-World's
:class:`~ppl_rl.envs.metaworld.MetaWorldEnv`, a test suite's) is a :class:`SkillEnv`: the base owns
the TorchRL side (specs, reset, step, observations, seeding and episode bookkeeping, rendering
through a reused ``mujoco.Renderer``, lighting), the subclass owns the simulator, through these
members (the simulator interface):

- ``_seed_sim(seed)``: seeds the initial-state generator;
- ``_begin_sim() -> bool``: draws the next initial state; returns the success flag;
- ``_advance_sim(action) -> bool``: applies one float32 ``[action_dim]`` action; returns success;
- ``state() -> np.ndarray``: the float32 ``[state_dim]`` state;
- ``set_lights(colours)``: the ``[4, 3]`` light colours (key, fill, ambient, head);
- ``render_model``, ``render_data``, ``camera``: the MuJoCo model, data and camera drawn.

:class:`~ppl_rl.envs.batched.SkillBatchEnv` steps N of them in one env (batch size ``[N]``).
"""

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
from ppl_rl.envs.skills import SkillSpec

__all__ = ["ACTION_DIM", "SkillEnv", "skill_specs"]

#: Every suite's action: ``(dx, dy, dz)`` of the gripper, 1 cm per step at 1, and the gripper
#: command (+1 closes, -1 opens), in ``[-1, 1]``.
ACTION_DIM = 4
_EMPTY = torch.Size([])
# The observation's leaves, from the keys of ppl_rl.keys: ("observation", "state") and
# ("observation", "image", "agentview").
_STATE_LEAF = keys.STATE[-1]
_IMAGE_GROUP, _CAMERA_LEAF = keys.IMAGE[1], keys.IMAGE[2]


def observation_tensordict(state: torch.Tensor, image: torch.Tensor | None, skill_id: torch.Tensor,
                           success: torch.Tensor, instruction: str, extra: dict, batch_size: torch.Size,
                           device: torch.device) -> TensorDict:
    """The TensorDict of one observation of a skill env (one env or a batch of ``batch_size``):
    the state and, when rendered, the camera image, with the skill id, success, instruction and
    ``extra`` (reward and done flags of a step).

    ``_new_unsafe`` skips the checks of TensorDict's constructor: the content is built here and
    known to be consistent, and the checks cost as much as the physics.
    """
    obs = {_STATE_LEAF: state}
    if image is not None:
        obs[_IMAGE_GROUP] = TensorDict._new_unsafe({_CAMERA_LEAF: image}, batch_size=batch_size, device=device)
    return TensorDict._new_unsafe(
        {
            keys.OBSERVATION: TensorDict._new_unsafe(obs, batch_size=batch_size, device=device),
            keys.SKILL_ID: skill_id,
            keys.SUCCESS: success,
            keys.INSTRUCTION: NonTensorData(instruction, batch_size=batch_size, device=device),
            **extra,
        },
        batch_size=batch_size,
        device=device,
    )
assert keys.STATE[0] == keys.IMAGE[0] == keys.OBSERVATION


def skill_specs(state_dim: int, image_size: int, render: bool, instruction: str,
                device: torch.device, action_dim: int = ACTION_DIM) -> dict[str, Composite | Bounded | Unbounded]:
    """The specs of a skill env of batch size ``[]``: ``observation_spec``, ``action_spec``
    (``[action_dim]`` in ``[-1, 1]``), ``reward_spec`` and ``done_spec`` (the keys every suite shares)."""
    obs = {_STATE_LEAF: Unbounded(shape=(state_dim,), dtype=torch.float32, device=device)}
    if render:
        s = image_size
        obs[_IMAGE_GROUP] = Composite(
            {_CAMERA_LEAF: Bounded(0, 255, shape=(3, s, s), dtype=torch.uint8, device=device)}, device=device)
    return {
        "observation_spec": Composite(
            {
                keys.OBSERVATION: Composite(obs, device=device),
                keys.INSTRUCTION: NonTensor(shape=(), example_data=instruction, device=device),
                keys.SKILL_ID: Unbounded(shape=(1,), dtype=torch.int64, device=device),
                keys.SUCCESS: Categorical(2, shape=(1,), dtype=torch.bool, device=device),
            },
            device=device,
        ),
        "action_spec": Bounded(-1.0, 1.0, shape=(action_dim,), dtype=torch.float32, device=device),
        "reward_spec": Unbounded(shape=(1,), dtype=torch.float32, device=device),
        "done_spec": Composite(
            {k: Categorical(2, shape=(1,), dtype=torch.bool, device=device)
             for k in (keys.DONE, keys.TERMINATED, keys.TRUNCATED)},
            device=device,
        ),
    }


def renders_at(schedule: tuple[int, int] | None, step: int) -> bool:
    """Whether a frame is rendered at ``step`` of an episode under a render ``schedule``.

    ``schedule`` is ``(period, window)``: the ``window`` frames that end at every multiple of
    ``period`` (steps ``t`` with ``t % period == 0`` or ``t % period >= period - window + 1``);
    ``None`` renders every step. A policy that plans a chunk every ``period`` steps (its
    ``n_action_steps``), at steps ``0, period, 2 * period, ...``, and reads the last ``window``
    frames when it plans (its image history, or the two frames of the optical flow), reads nothing
    else.
    """
    if schedule is None:
        return True
    period, window = schedule
    phase = step % period
    return phase == 0 or phase >= period - window + 1


def check_render_schedule(schedule) -> tuple[int, int] | None:
    """``schedule`` as ``(period, window)`` ints, or ``None``; a clear error otherwise."""
    if schedule is None:
        return None
    try:
        period, window = (int(v) for v in schedule)
    except (TypeError, ValueError):
        raise ValueError(f"render_schedule must be (period, window) or None, got {schedule!r}") from None
    if not 1 <= window <= period:
        raise ValueError(f"render_schedule=(period={period}, window={window}) needs 1 <= window <= period")
    return period, window


class SkillEnv(EnvBase):
    """One skill of a suite as a TorchRL environment (batch size ``[]``), over a simulator.

    Observations: ``keys.STATE`` float32 ``[state_dim]``; ``keys.IMAGE`` uint8 ``[3, H, W]`` from
    the agent-view camera (only if ``render``); ``keys.INSTRUCTION`` (``NonTensor`` string);
    ``keys.SKILL_ID`` int64 ``[1]``; ``keys.SUCCESS`` bool ``[1]``. Action: float32
    ``[action_dim]`` in ``[-1, 1]``. Reward is 1 on success, else 0; an episode terminates on
    success and is truncated at the skill's horizon.

    Episodes are counted from the seed (:attr:`episode_index`), so that experts can key their
    randomness on (seed, episode) and a re-seeded env replays bit-identically.

    A subclass builds its simulator, then calls :meth:`_start`; it provides the members of the
    simulator interface (module docstring).

    Args:
        skill: the :class:`~ppl_rl.envs.skills.SkillSpec` to run.
        state_dim: width of the state.
        image_size: rendered image height and width (``>= 8``).
        lighting: a lighting preset or schedule (see :func:`~ppl_rl.envs.lighting.valid_lighting`).
        render: whether to render ``keys.IMAGE``.
        device: device of the output tensors.
        suite_name: name of the suite the skill comes from (:func:`~ppl_rl.envs.make_expert`
            finds the suite's expert by it).
        action_dim: width of the action. Default :data:`ACTION_DIM` (the tabletop's and
            Meta-World's ``(dx, dy, dz, gripper)``; LIBERO's is 7).
    """

    #: Set by a subclass: the camera drawn (a name in :attr:`render_model`).
    camera: str = "agentview"
    #: Set by a subclass whose simulator renders the agent-view frame itself, during its step (LIBERO:
    #: robosuite's camera observation, what LIBERO's files hold): :meth:`current_frame` returns it,
    #: and no renderer of the env's own draws it.
    own_frames: bool = False
    #: Set by a subclass whose scenes need other visualisation flags than MuJoCo's defaults (e.g.
    #: robosuite's: collision geoms hidden); ``None``: the defaults.
    scene_option: mujoco.MjvOption | None = None

    def __init__(self, skill: SkillSpec, state_dim: int, image_size: int, lighting: str, render: bool,
                 device: str | torch.device, suite_name: str, action_dim: int = ACTION_DIM) -> None:
        if not isinstance(image_size, int) or image_size < 8:
            raise ValueError(f"image_size must be an int >= 8, got {image_size!r}.")
        super().__init__(device=device, batch_size=_EMPTY)
        self.skill = skill
        self.suite_name = suite_name
        self.image_size = image_size
        self.render_images = bool(render)
        #: ``(period, window)`` of :func:`renders_at`: at the steps it skips, the image repeats the
        #: last rendered frame (nobody reads it). ``None`` (default): every step is rendered. A
        #: simulator with :attr:`own_frames` renders in its own step, whatever the schedule.
        self.render_schedule: tuple[int, int] | None = None
        self.lighting = LightingSchedule(lighting, skill.horizon)
        self.state_dim = state_dim
        self.action_dim = int(action_dim)
        self._renderer = None
        self._frame = np.empty((image_size, image_size, 3), dtype=np.uint8)
        self.seed_value = 0
        self.episode_index = -1
        self.step_count = 0
        self._skill_id = torch.tensor([skill.index], dtype=torch.int64, device=self.device)

    def _start(self, seed: int | None) -> None:
        """Finishes construction once the simulator exists: renderer, specs, seed."""
        # One renderer per env, reused for every frame (creating one costs a GL context).
        if self.render_images and not self.own_frames:
            self._renderer = mujoco.Renderer(self.render_model, self.image_size, self.image_size)
        for name, spec in skill_specs(self.state_dim, self.image_size, self.render_images,
                                      self.skill.instruction, self.device, self.action_dim).items():
            setattr(self, name, spec)
        self._set_seed(seed if seed is not None else 0)

    # --- the simulator interface (a subclass's) ---------------------------------------------
    def _seed_sim(self, seed: int) -> None:
        raise NotImplementedError

    def _begin_sim(self) -> bool:
        raise NotImplementedError

    def _advance_sim(self, action: np.ndarray) -> bool:
        raise NotImplementedError

    def state(self) -> np.ndarray:
        """The current state, float32 ``[state_dim]``."""
        raise NotImplementedError

    def set_lights(self, colours: np.ndarray) -> None:
        """Sets the light colours from a ``[4, 3]`` array (key, fill, ambient, head)."""
        raise NotImplementedError

    @property
    def render_model(self) -> mujoco.MjModel:
        raise NotImplementedError

    @property
    def render_data(self) -> mujoco.MjData:
        raise NotImplementedError

    # --- episodes (shared with SkillBatchEnv) --------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        seed = 0 if seed is None else int(seed)
        self.seed_value = seed
        self._seed_sim(seed)
        self.episode_index = -1

    def begin_episode(self) -> bool:
        """Draws the next initial state from the env's generator; returns the success flag."""
        self.episode_index += 1
        self.step_count = 0
        return bool(self._begin_sim())

    def advance(self, action: np.ndarray) -> tuple[bool, bool]:
        """Applies one ``[action_dim]`` action to the simulator; returns ``(success, truncated)``."""
        success = bool(self._advance_sim(action))
        self.step_count += 1
        return success, self.step_count >= self.skill.horizon and not success

    # --- EnvBase API ---------------------------------------------------------------------------
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        success = self.begin_episode()
        flags = torch.tensor([[success], [False], [False], [False]], device=self.device).unbind(0)
        return self._observe(flags[0], {keys.DONE: flags[1], keys.TERMINATED: flags[2],
                                        keys.TRUNCATED: flags[3]})

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(keys.ACTION)
        if not isinstance(action, torch.Tensor) or action.shape != (self.action_dim,) or \
                action.dtype != torch.float32:
            got = (f"shape={tuple(action.shape)}, dtype={action.dtype}" if isinstance(action, torch.Tensor)
                   else type(action).__name__)
            raise ValueError(f"{type(self).__name__} expects {keys.ACTION!r} as Bounded(low=-1, high=1, "
                             f"shape=({self.action_dim},), dtype=torch.float32); got {got}.")
        success, truncated = self.advance(action.detach().cpu().numpy())
        # One allocation for all per-step flags (small-tensor creation dominates the step cost).
        flags = torch.tensor([[success], [success], [truncated], [success or truncated]],
                             device=self.device).unbind(0)
        return self._observe(flags[0], {keys.REWARD: flags[0].to(torch.float32), keys.TERMINATED: flags[1],
                                        keys.TRUNCATED: flags[2], keys.DONE: flags[3]})

    def _observe(self, success: torch.Tensor, extra: dict[str, torch.Tensor]) -> TensorDict:
        state = torch.from_numpy(self.state())
        if self.device.type != "cpu":
            state = state.to(self.device)
        image = self._render_image() if self.render_images else None
        return observation_tensordict(state, image, self._skill_id.clone(), success, self.skill.instruction,
                                      extra, _EMPTY, self.device)

    # --- rendering -----------------------------------------------------------------------------
    def render_into(self, out: np.ndarray) -> None:
        """Renders the agent-view frame into ``out`` (uint8 ``[H, W, 3]``)."""
        if self.own_frames:
            out[:] = self.current_frame()
            return
        if not self.lighting.is_static or self.step_count == 0:
            self.set_lights(self.lighting(self.step_count))
        self._renderer.update_scene(self.render_data, camera=self.camera, scene_option=self.scene_option)
        self._renderer.render(out=out)

    def current_frame(self) -> np.ndarray:
        """The frame the simulator rendered at the current step (uint8 ``[H, W, 3]``), for a
        subclass with :attr:`own_frames`."""
        raise NotImplementedError(f"{type(self).__name__} renders with its own renderer (own_frames is False)")

    def _render_image(self) -> torch.Tensor:
        if renders_at(self.render_schedule, self.step_count):
            self.render_into(self._frame)
        img = torch.from_numpy(self._frame.transpose(2, 0, 1).copy())
        return img if self.device.type == "cpu" else img.to(self.device)

    def render_frame(self, size: int | None = None) -> np.ndarray:
        """Renders the current scene as an ``[H, W, 3]`` uint8 array (e.g. for figures).

        Args:
            size: image size; defaults to the env's ``image_size``. A different size uses a
                temporary renderer.
        """
        self.set_lights(self.lighting(self.step_count))
        if size is None or (size == self.image_size and self._renderer is not None):
            if self._renderer is None:
                self._renderer = mujoco.Renderer(self.render_model, self.image_size, self.image_size)
            self._renderer.update_scene(self.render_data, camera=self.camera, scene_option=self.scene_option)
            return self._renderer.render().copy()
        with mujoco.Renderer(self.render_model, size, size) as r:
            r.update_scene(self.render_data, camera=self.camera, scene_option=self.scene_option)
            return r.render().copy()

    def _close_sim(self) -> None:
        """Releases the simulator (a subclass's, if it holds anything to release)."""

    def close(self, *, raise_if_closed: bool = True) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._close_sim()
        super().close(raise_if_closed=raise_if_closed)
