"""Scripted experts: waypoint followers over privileged simulator state."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from ppl_rl import keys
from ppl_rl.envs.sim import MAX_DELTA
from ppl_rl.envs.skills import Phase
from ppl_rl.envs.tabletop import TabletopEnv


class ScriptedExpert:
    """A callable policy ``expert(td) -> td`` that writes ``keys.ACTION`` and ``keys.EXPERT_ACTION``.

    On every new episode of ``env`` (detected through ``env.episode_index``), the expert
    re-plans: it asks the skill for a fresh list of :class:`~ppl_rl.envs.skills.Phase` objects
    with randomised waypoints, drawn from a generator keyed on ``(seed, env seed, episode)``.
    Each step it moves proportionally towards the current phase's target (full speed beyond
    :data:`~ppl_rl.envs.sim.MAX_DELTA`), adds Gaussian noise of standard deviation ``noise`` to
    the translation part, and advances to the next phase once the target is reached (and the
    phase's minimum duration is over) or the phase times out.

    Args:
        env: the :class:`~ppl_rl.envs.tabletop.TabletopEnv` whose simulator it reads, or a
            ``TransformedEnv`` around one (the base env is used).
        seed: seed of the expert's own randomness (waypoints and noise). Defaults to 0.
        noise: standard deviation of the action noise, in action units. Defaults to 0.1.

    Example:
        >>> from ppl_rl.envs import make_env, make_expert
        >>> env = make_env(skill="grasp_cube", render=False, seed=0)
        >>> td = env.rollout(80, policy=make_expert(env, seed=0))
        >>> bool(td["next", "success"].any())
        True
    """

    def __init__(self, env: TabletopEnv, seed: int = 0, noise: float = 0.1) -> None:
        given = env
        # A TransformedEnv (e.g. with InitTracker/StepCounter) wraps the simulator env.
        while not isinstance(env, TabletopEnv) and hasattr(env, "base_env"):
            env = env.base_env
        if not isinstance(env, TabletopEnv):
            raise TypeError(
                f"ScriptedExpert needs a TabletopEnv (or a TransformedEnv around one), got "
                f"{type(given).__name__}."
            )
        if noise < 0:
            raise ValueError(f"noise must be >= 0, got {noise}.")
        self.env = env
        self.seed = int(seed)
        self.noise = float(noise)
        self._planned_for: tuple[int, int] | None = None
        self._phases: list[Phase] = []
        self._rng = np.random.default_rng(0)
        self._phase_i = 0
        self._phase_steps = 0
        self._target: np.ndarray | None = None

    @property
    def phase(self) -> str:
        """Name of the current phase (``"done"`` after the last one)."""
        return self._phases[self._phase_i].name if self._phase_i < len(self._phases) else "done"

    def _replan(self) -> None:
        env = self.env
        self._rng = np.random.default_rng([self.seed, env.seed_value, env.episode_index])
        self._phases = env.skill.plan_fn(env.sim, self._rng)
        self._phase_i = 0
        self._start_phase()
        self._planned_for = (env.seed_value, env.episode_index)

    def _start_phase(self) -> None:
        self._phase_steps = 0
        if self._phase_i < len(self._phases):
            ph = self._phases[self._phase_i]
            self._target = ph.target(self.env.sim) if ph.target is not None else self.env.sim.tcp()

    def act(self) -> np.ndarray:
        """Returns the next action as a float32 ``[4]`` array (noisy; see :attr:`clean_action`)."""
        env = self.env
        if self._planned_for != (env.seed_value, env.episode_index) or env.step_count == 0:
            self._replan()
        tcp = env.sim.tcp()
        # Advance through phases whose goal is met.
        while self._phase_i < len(self._phases):
            ph = self._phases[self._phase_i]
            reached = np.linalg.norm(self._target - tcp) < ph.tol and self._phase_steps >= ph.wait
            if reached or self._phase_steps >= ph.max_steps:
                self._phase_i += 1
                self._start_phase()
            else:
                break
        action = np.zeros(4)
        if self._phase_i < len(self._phases):
            ph = self._phases[self._phase_i]
            action[:3] = np.clip((self._target - tcp) / MAX_DELTA, -1.0, 1.0) * ph.speed
            action[3] = ph.grip
        else:
            # Plan finished: hold still with the last gripper command.
            action[3] = self._phases[-1].grip if self._phases else -1.0
        #: The action before the exploration noise (what the expert meant to do).
        self.clean_action = np.clip(action, -1.0, 1.0).astype(np.float32)
        if self.noise > 0:
            action[:3] += self._rng.normal(0.0, self.noise, size=3)
        self._phase_steps += 1
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(keys.ACTION, torch.from_numpy(self.act()).to(self.env.device))
        tensordict.set(keys.EXPERT_ACTION, torch.from_numpy(self.clean_action).to(self.env.device))
        return tensordict


def make_expert(env: TabletopEnv, seed: int = 0, noise: float = 0.1) -> ScriptedExpert:
    """Returns the scripted expert of ``env``'s skill (see :class:`ScriptedExpert`)."""
    return ScriptedExpert(env, seed=seed, noise=noise)
