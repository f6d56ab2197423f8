"""Meta-World v3 tasks as TorchRL environments: the ``metaworld`` suite.

Every Meta-World v3 task (``reach-v3``, ``drawer-open-v3``, ...; :func:`task_names`) is a skill of
the suite, under Meta-World's own name, as a :class:`~ppl_rl.envs.base.SkillEnv` (the keys,
specs and done semantics of every suite; batched by :class:`~ppl_rl.envs.batched.SkillBatchEnv`), so demonstration collection, storage, datasets,
training and evaluation run on it unchanged. The experts are Meta-World's scripted policies
(``metaworld.policies``) behind the interface of :class:`~ppl_rl.envs.expert.ScriptedExpert`.

Meta-World is an optional install (it pins ``mujoco==3.3.0``, older than the default install's):
``bash scripts/install.sh metaworld`` makes ``.venv-metaworld`` with it. It is imported only when
a Meta-World env or the suite is built, so ``ppl_rl`` imports without it.

Example:
    >>> from ppl_rl.envs import make_env, make_expert  # doctest: +SKIP
    >>> env = make_env(suite="metaworld", skill="drawer-open-v3", image_size=64, seed=0)  # doctest: +SKIP
    >>> td = env.rollout(env.skill.horizon, policy=make_expert(env), break_when_any_done=True)  # doctest: +SKIP
    >>> bool(td["next", "success"].any())  # doctest: +SKIP
    True
"""

from __future__ import annotations

import importlib.util
import os
import warnings

# Headless rendering needs the GL backend chosen before mujoco is imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import torch
from tensordict import TensorDictBase

from ppl_rl import keys
from ppl_rl.envs.base import ACTION_DIM, SkillEnv
from ppl_rl.envs.skills import SkillSpec
from ppl_rl.envs.suites import SuiteEntry, register_suite

__all__ = [
    "DEFAULT_CAMERA",
    "INSTRUCTIONS",
    "LIFELONG_TASKS",
    "METAWORLD_INSTALL",
    "PRETRAIN_TASKS",
    "METAWORLD",
    "STATE_DIM",
    "MetaWorldEnv",
    "MetaWorldExpert",
    "instruction_of",
    "metaworld_missing",
    "metaworld_skills",
    "state_bounds",
    "task_names",
]

#: The command that installs the suite's dependencies (into ``.venv-metaworld``).
METAWORLD_INSTALL = "bash scripts/install.sh metaworld"

#: Meta-World's observation: the current frame (18), the previous frame (18), the goal (3).
STATE_DIM = 39

#: The default split (every expert at >= 0.95 over 100 seeded episodes, ``docs/metaworld_experts.txt``).
#: The pre-training tasks hold the primitives the lifelong ones reuse: reach, push, grasp and
#: place, pull.
PRETRAIN_TASKS = ("reach-v3", "push-v3", "pick-place-v3", "drawer-open-v3")
LIFELONG_TASKS = ("button-press-topdown-v3", "door-open-v3", "window-open-v3", "faucet-open-v3",
                  "plate-slide-v3")

#: Per task: (instruction, horizon, primitives). A task not listed gets an instruction made
#: from its name (:func:`instruction_of`), Meta-World's own horizon (500 steps) and no primitives.
#: The horizons are 1.5 times the longest of 20 seeded expert episodes (action noise 0.1, the
#: collection's), rounded up to ten steps; ``python -m ppl_rl.envs.check_experts --suite metaworld``
#: checks them over 100 episodes.
_TASKS: dict[str, tuple[str, int, tuple[str, ...]]] = {
    "reach-v3": ("reach the goal position", 120, ("reach",)),
    "push-v3": ("push the puck to the goal", 110, ("reach", "grasp", "push")),
    "pick-place-v3": ("pick up the puck and place it at the goal", 100,
                      ("reach", "grasp", "lift", "move", "place")),
    "drawer-open-v3": ("open the drawer", 150, ("reach", "hook", "pull")),
    "button-press-topdown-v3": ("press the button from the top", 120, ("reach", "press")),
    "door-open-v3": ("open the door", 140, ("reach", "hook", "pull")),
    "window-open-v3": ("slide the window open", 150, ("reach", "push")),
    "faucet-open-v3": ("turn the faucet on", 110, ("reach", "push")),
    "plate-slide-v3": ("slide the plate into the goal", 90, ("reach", "push")),
    "drawer-close-v3": ("close the drawer", 130, ("reach", "push")),
    "door-close-v3": ("close the door", 120, ("reach", "push")),
    "window-close-v3": ("slide the window closed", 140, ("reach", "push")),
    "faucet-close-v3": ("turn the faucet off", 110, ("reach", "push")),
    "button-press-v3": ("press the button", 100, ("reach", "press")),
    "coffee-button-v3": ("press the button of the coffee machine", 70, ("reach", "press")),
    "handle-press-v3": ("press the handle down", 70, ("reach", "press")),
    "lever-pull-v3": ("pull the lever up", 230, ("reach", "pull")),
    "peg-insert-side-v3": ("insert the peg into the hole", 440, ("reach", "grasp", "lift", "move", "place")),
    "sweep-into-v3": ("sweep the puck into the hole", 100, ("reach", "grasp", "push")),
    "dial-turn-v3": ("turn the dial", 170, ("reach", "push")),
}
#: Instructions of the tasks of :data:`_TASKS`.
INSTRUCTIONS: dict[str, str] = {name: t[0] for name, t in _TASKS.items()}
#: Horizon of a task not in :data:`_TASKS`: Meta-World's ``max_path_length``.
DEFAULT_HORIZON = 500

#: The agent-view camera. Meta-World's ``corner*`` cameras are authored upside down; the env
#: turns them upright (:func:`_turn_cameras_upright`).
DEFAULT_CAMERA = "corner3"
_UPSIDE_DOWN_CAMERAS = ("corner", "corner2", "corner3", "corner4")



# --- availability and task names ---------------------------------------------------------------
def metaworld_missing() -> str | None:
    """Why the ``metaworld`` suite cannot run in this environment (one line), or ``None``."""
    if importlib.util.find_spec("metaworld") is None:
        return (f"Meta-World is not installed in this environment; run `{METAWORLD_INSTALL}` "
                f"(it installs ppl_rl with Meta-World into .venv-metaworld)")
    return None


def _require_metaworld() -> None:
    missing = metaworld_missing()
    if missing:
        raise ModuleNotFoundError(missing)


def task_names() -> list[str]:
    """Every Meta-World v3 task name, in Meta-World's order (needs Meta-World)."""
    _require_metaworld()
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return list(ALL_V3_ENVIRONMENTS)


def instruction_of(task: str) -> str:
    """The instruction of ``task``: from :data:`INSTRUCTIONS`, else made from its name.

    Example:
        >>> instruction_of("drawer-open-v3"), instruction_of("pick-out-of-hole-v3")
        ('open the drawer', 'pick out of hole')
    """
    if task in INSTRUCTIONS:
        return INSTRUCTIONS[task]
    return task.removesuffix("-v3").replace("-", " ")


def metaworld_skills() -> list[SkillSpec]:
    """Every Meta-World v3 task as a skill: the default split first, then the other tasks.

    The split's tasks have the stages ``pretrain`` and ``lifelong``; the others the stage
    ``other`` (outside the split, selectable with ``data.pretrain_skills`` / ``data.lifelong_skills``).
    """
    names = task_names()
    split = (*PRETRAIN_TASKS, *LIFELONG_TASKS)
    unknown = [n for n in split if n not in names]
    if unknown:
        raise KeyError(f"The metaworld split names tasks Meta-World does not have: {unknown}.")
    skills = []
    for name in [*split, *(n for n in names if n not in split)]:
        stage = "pretrain" if name in PRETRAIN_TASKS else "lifelong" if name in LIFELONG_TASKS else "other"
        _, horizon, primitives = _TASKS.get(name, (None, DEFAULT_HORIZON, ()))
        skills.append(SkillSpec(name, instruction_of(name), horizon, stage, primitives))
    return skills


def state_bounds() -> tuple[np.ndarray, np.ndarray]:
    """The range of every dimension of the Meta-World state, float32 ``[39]`` each.

    Meta-World's observation space bounds the hand (its ``_HAND_SPACE``) and the gripper opening
    (``[-1, 1]``) but leaves the object slots unbounded. Here the hand and the goal take the hand
    space, which holds the table and what lies on it; an object position the hand space widened
    to hold 0 (a task with one object leaves the second slot at zeros); every quaternion
    component ``[-1, 1]``. The layout is the same for every task.
    """
    _require_metaworld()
    from metaworld.sawyer_xyz_env import SawyerXYZEnv

    xyz_lo, xyz_hi = SawyerXYZEnv._HAND_SPACE.low, SawyerXYZEnv._HAND_SPACE.high
    obj = (np.minimum(xyz_lo, 0.0), np.maximum(xyz_hi, 0.0))
    # One frame: hand (3), gripper (1), object 1 pos (3) + quat (4), object 2 pos (3) + quat (4).
    one = [(xyz_lo, xyz_hi), ([-1.0], [1.0])] + [obj, ([-1.0] * 4, [1.0] * 4)] * 2
    parts = [*one, *one, (xyz_lo, xyz_hi)]
    lo = np.concatenate([np.asarray(p[0], dtype=np.float32) for p in parts])
    hi = np.concatenate([np.asarray(p[1], dtype=np.float32) for p in parts])
    assert lo.shape == (STATE_DIM,)
    return lo, hi


# --- the Meta-World simulator -----------------------------------------------------------------
def _make_task_env(task: str):
    """Meta-World's env of ``task`` with the goal observable and seeded initial states.

    As Meta-World's own goal-observable constructors (``ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE``) do,
    but with ``seeded_rand_vec``: every reset draws the task's randomisation vector (object and
    goal positions) from the env's generator (``env.seed(s)``), not from a fixed task.
    """
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    mw = ALL_V3_ENVIRONMENTS[task]()
    mw._partially_observable = False  # the goal is part of the state (Meta-World's MT setting)
    del mw.sawyer_observation_space  # a cached property that depends on the observability
    mw._freeze_rand_vec = False
    mw.seeded_rand_vec = True
    mw._set_task_called = True
    return mw


def _turn_cameras_upright(model: mujoco.MjModel) -> None:
    """Rotates Meta-World's upside-down cameras by 180 degrees about their optical axis."""
    half_turn = np.array([0.0, 0.0, 0.0, 1.0])
    for name in _UPSIDE_DOWN_CAMERAS:
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if i >= 0:
            q = np.empty(4)
            mujoco.mju_mulQuat(q, model.cam_quat[i].copy(), half_turn)
            model.cam_quat[i] = q


class MetaWorldEnv(SkillEnv):
    """One Meta-World v3 task as a TorchRL environment (batch size ``[]``).

    Keys, shapes and done semantics are those of every :class:`~ppl_rl.envs.base.SkillEnv`:

        ``keys.IMAGE``: uint8 ``[3, H, W]`` from the agent-view camera (only if ``render``).
        ``keys.STATE``: float32 ``[39]``, Meta-World's observation with the goal visible::

            0:3    hand position, metres, world frame
            3      gripper opening (0 closed, 1 open)
            4:11   object 1 position (3), quaternion (4) (zeros where the task has none)
            11:18  object 2 position (3), quaternion (4)
            18:36  the same 18 values one control step earlier
            36:39  goal position

        ``keys.INSTRUCTION``: the task's instruction (``NonTensor`` string).
        ``keys.SKILL_ID``: int64 ``[1]``, the task's index in the suite.
        ``keys.SUCCESS``: bool ``[1]``, Meta-World's ``info["success"]``.

    Action: float32 ``[4]`` in ``[-1, 1]``: ``(dx, dy, dz)`` of the hand, 1 cm per step at 1, and the
    gripper effort (+1 closes, -1 opens): the tabletop's contract, and Meta-World's own. Reward
    is 1 on success, else 0. An episode terminates on success and is truncated at the horizon.

    Seeding: ``set_seed(s)`` seeds Meta-World's generator; each reset then draws the next
    initial state from it (Meta-World's ``seeded_rand_vec`` sampling of the task's object and
    goal positions), so the same seed gives the same initial states in the same order.

    Lighting: the presets and schedules of the tabletop suite, applied to the scene's lights
    (the first takes the key colour, the others the fill colour) and to the headlight.

    Args:
        skill: the task's :class:`~ppl_rl.envs.skills.SkillSpec` (``get_suite("metaworld")``);
            its name is the Meta-World task name.
        image_size: rendered image height and width. Defaults to 64.
        lighting: a lighting preset or schedule. Defaults to ``"warm"``.
        render: whether to render ``keys.IMAGE``. Defaults to ``True``.
        seed: seed of the initial-state generator. Defaults to ``None`` (seed 0).
        device: device of the output tensors. Defaults to ``"cpu"``.
        suite_name: name of the suite the skill comes from (for bookkeeping).
        camera: the agent-view camera. Defaults to :data:`DEFAULT_CAMERA`.

    Raises:
        ModuleNotFoundError: Meta-World is not installed (the message says how to install it).
        KeyError: ``skill`` names no Meta-World task (the message lists the valid ones).

    Example:
        >>> from ppl_rl.envs import make_env  # doctest: +SKIP
        >>> env = make_env(suite="metaworld", skill="reach-v3", render=False, seed=0)  # doctest: +SKIP
        >>> env.rollout(5)["next", "observation", "state"].shape  # doctest: +SKIP
        torch.Size([5, 39])
    """

    def __init__(
        self,
        skill: SkillSpec,
        image_size: int = 64,
        lighting: str = "warm",
        render: bool = True,
        seed: int | None = None,
        device: str | torch.device = "cpu",
        suite_name: str = "metaworld",
        camera: str = DEFAULT_CAMERA,
    ) -> None:
        names = task_names()
        if skill.name not in names:
            raise KeyError(f"Unknown Meta-World task {skill.name!r}; valid tasks are {names}.")
        if not isinstance(image_size, int) or image_size < 8:
            raise ValueError(f"image_size must be an int >= 8, got {image_size!r}.")
        super().__init__(skill, STATE_DIM, image_size, lighting, render, device, suite_name)
        self.mw = _make_task_env(skill.name)
        # Meta-World refuses to step past its own max_path_length (500).
        self.mw.max_path_length = max(self.mw.max_path_length, skill.horizon)
        model = self.mw.model
        # Shadows, multisampling and reflections (the table's and the floor's) cost most of a small
        # frame's render time with a software renderer: without them it is about 2x faster.
        model.vis.quality.shadowsize = 0
        model.vis.quality.offsamples = 0
        model.mat_reflectance[:] = 0.0
        _turn_cameras_upright(model)
        mujoco.mj_forward(model, self.mw.data)  # camera poses follow the model only after a forward
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            valid = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"Unknown camera {camera!r}; valid cameras are {valid}.")
        self.camera = camera
        self._light_ids = np.arange(model.nlight)
        #: The latest raw observation (float64 ``[39]``), what Meta-World's policies read.
        self.last_obs = np.zeros(STATE_DIM)
        self._start(seed)

    # --- the simulator interface --------------------------------------------------------------
    def _seed_sim(self, seed: int) -> None:
        self.mw.seed(seed)

    def _begin_sim(self) -> bool:
        self.last_obs, _ = self.mw.reset()
        _, info = self.mw.evaluate_state(self.last_obs, np.zeros(ACTION_DIM, dtype=np.float32))
        return bool(info["success"])

    def _advance_sim(self, action: np.ndarray) -> bool:
        self.last_obs, _, _, _, info = self.mw.step(np.asarray(action, dtype=np.float32))
        return bool(info["success"])

    def state(self) -> np.ndarray:
        """The current state, float32 ``[39]``."""
        return self.last_obs.astype(np.float32)

    def set_lights(self, colours: np.ndarray) -> None:
        """Sets light colours from a ``[4, 3]`` array (key, fill, ambient, head)."""
        m = self.mw.model
        if len(self._light_ids):
            m.light_diffuse[self._light_ids[0]] = colours[0]
            m.light_diffuse[self._light_ids[1:]] = colours[1]
        m.vis.headlight.ambient[:] = colours[2]
        m.vis.headlight.diffuse[:] = colours[3]

    @property
    def render_model(self) -> mujoco.MjModel:
        return self.mw.model

    @property
    def render_data(self) -> mujoco.MjData:
        return self.mw.data

    def _close_sim(self) -> None:
        self.mw.close()


# --- the experts ------------------------------------------------------------------------------
class MetaWorldExpert:
    """Meta-World's scripted policy of a task, as a ``td -> td`` expert of the project.

    The interface of :class:`~ppl_rl.envs.expert.ScriptedExpert`: it writes ``keys.ACTION`` (the
    policy's action, clipped to ``[-1, 1]``, plus Gaussian noise of standard deviation ``noise``
    on the translation) and ``keys.EXPERT_ACTION`` (the action before the noise, also
    :attr:`clean_action`). The noise comes from a generator keyed on ``(seed, env seed,
    episode)``. The policy reads the env's raw observation (:attr:`MetaWorldEnv.last_obs`).

    Args:
        env: a :class:`MetaWorldEnv`, or a ``TransformedEnv`` around one.
        seed: seed of the expert's noise. Defaults to 0.
        noise: standard deviation of the action noise, in action units. Defaults to 0.1.
    """

    def __init__(self, env: MetaWorldEnv, seed: int = 0, noise: float = 0.1) -> None:
        given = env
        while not isinstance(env, MetaWorldEnv) and hasattr(env, "base_env"):
            env = env.base_env
        if not isinstance(env, MetaWorldEnv):
            raise TypeError(f"MetaWorldExpert needs a MetaWorldEnv (or a TransformedEnv around one), got "
                            f"{type(given).__name__}.")
        if noise < 0:
            raise ValueError(f"noise must be >= 0, got {noise}.")
        from metaworld.policies import ENV_POLICY_MAP

        # The policies warn at every step whose proportional response exceeds the action range,
        # which Meta-World clips by design.
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high", category=UserWarning)
        self.env = env
        self.seed = int(seed)
        self.noise = float(noise)
        self.policy = ENV_POLICY_MAP[env.skill.name]()
        self._rng = np.random.default_rng(0)
        self._noise_for: tuple[int, int] | None = None
        self.clean_action = np.zeros(ACTION_DIM, dtype=np.float32)

    def act(self) -> np.ndarray:
        """Returns the next action as a float32 ``[4]`` array (noisy; see :attr:`clean_action`)."""
        env = self.env
        if self._noise_for != (env.seed_value, env.episode_index) or env.step_count == 0:
            self._rng = np.random.default_rng([self.seed, env.seed_value, env.episode_index])
            self._noise_for = (env.seed_value, env.episode_index)
        action = np.clip(np.asarray(self.policy.get_action(env.last_obs), dtype=np.float64), -1.0, 1.0)
        self.clean_action = action.astype(np.float32)
        if self.noise > 0:
            action[:3] += self._rng.normal(0.0, self.noise, size=3)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(keys.ACTION, torch.from_numpy(self.act()).to(self.env.device))
        tensordict.set(keys.EXPERT_ACTION, torch.from_numpy(self.clean_action).to(self.env.device))
        return tensordict


def _expert(env, seed: int = 0, noise: float = 0.1) -> MetaWorldExpert:
    return MetaWorldExpert(env, seed=seed, noise=noise)


#: The Meta-World suite's registry entry (proprioception: hand position and gripper opening).
METAWORLD = register_suite(SuiteEntry("metaworld", metaworld_skills, make_env=MetaWorldEnv, make_expert=_expert,
                                      state_bounds=state_bounds, proprio_dims=(0, 1, 2, 3),
                                      missing=metaworld_missing))
