"""Scripted experts for LIBERO tasks: waypoints from the simulator's object poses.

An expert is a list of waypoints (end-effector position, gripper command, how close to get),
computed at the start of an episode from the poses of the task's objects and fixtures, and followed
with LIBERO's own controller (robosuite's operational-space controller, delta actions): the
translation is proportional to the remaining offset, the orientation is held at the episode's
first one (the gripper pointing down; its fingers close along the world's y axis), the gripper
command is -1 (open) or +1 (closed). Gaussian noise of standard deviation ``noise`` is added to the
translation of the executed action, as the other suites' experts do.

Only the tasks in :data:`SCRIPTS` have an expert; ``python -m ppl_rl.envs.check_experts --suite
libero_goal`` measures them on LIBERO's fixed initial states.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from tensordict import TensorDictBase

from ppl_rl import keys

#: Gain of the translation command: a full action (5 cm of target offset per step in LIBERO's
#: controller) at 10 cm of remaining offset.
POS_GAIN = 10.0
#: Gain of the orientation command (LIBERO's controller: a full action is 0.5 rad per step).
ORI_GAIN = 1.0
#: Steps spent closing or opening the gripper in place.
GRIP_STEPS = 12
#: Steps after which a waypoint is left even if not reached (a blocked motion does not stall).
MAX_WAYPOINT_STEPS = 80

# Waypoint: (position [3], gripper -1/+1, tolerance in metres or None for a timed hold of GRIP_STEPS).
Waypoint = tuple[np.ndarray, float, float | None]


def _bounds(env, obj: str) -> tuple[np.ndarray, np.ndarray]:
    """World-frame bounding box (min, max) of an object's collision geoms."""
    inner = env.libero.env
    m, d = inner.sim.model._model, inner.sim.data._data
    root = m.body(inner.objects_dict[obj].root_body).id
    bodies = {root}
    for i in range(m.nbody):  # the bodies under the object's root body
        j = i
        while j not in bodies and j != 0:
            j = m.body_parentid[j]
        if j in bodies:
            bodies.add(i)
    pts = []
    for g in range(m.ngeom):
        if m.geom_bodyid[g] in bodies and m.geom_group[g] == 0:
            c, h = m.geom_aabb[g][:3], m.geom_aabb[g][3:]
            rot, pos = d.geom_xmat[g].reshape(3, 3), d.geom_xpos[g]
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
            pts.append(pos + (c + corners * h) @ rot.T)
    pts = np.concatenate(pts)
    return pts.min(0), pts.max(0)


def _site(env, name: str) -> np.ndarray:
    inner = env.libero.env
    m, d = inner.sim.model._model, inner.sim.data._data
    return d.site_xpos[m.site(name).id].copy()


def _pick_place(env, obj: str, grasp: Callable, place: Callable, carry: float = 0.12) -> list[Waypoint]:
    """Grasp ``obj`` at ``grasp(lo, hi)`` (the grip site's position, from the object's box), carry it
    ``carry`` above the higher of the two, and release it with the grip site at ``place(lo, hi)``."""
    lo, hi = _bounds(env, obj)
    g = np.asarray(grasp(lo, hi), dtype=np.float64)
    p = np.asarray(place(lo, hi), dtype=np.float64)
    top = max(g[2], p[2]) + carry
    up = lambda x: np.array([x[0], x[1], top])  # noqa: E731
    return [
        (up(g), -1.0, 0.015), (g + [0, 0, 0.03], -1.0, 0.01), (g, -1.0, 0.006), (g, 1.0, None),
        (up(g), 1.0, 0.02), (up(p), 1.0, 0.015), (p, 1.0, 0.008), (p, -1.0, None), (up(p), -1.0, 0.03),
    ]


def _bowl_rim(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The grip site on the bowl's rim on its +y side (the fingers close across the wall)."""
    c = (lo + hi) / 2
    return np.array([c[0], hi[1] - 0.006, hi[2] - 0.006])


def _bowl_plate(env) -> list[Waypoint]:
    plo, phi = _bounds(env, "plate_1")
    target = (plo + phi) / 2
    return _pick_place(env, "akita_black_bowl_1", _bowl_rim,
                       lambda lo, hi: np.array([target[0], target[1] + (hi[1] - lo[1]) / 2 - 0.006,
                                                phi[2] + (hi[2] - lo[2]) + 0.01]))


def _bowl_stove(env) -> list[Waypoint]:
    cook = _site(env, "flat_stove_1_cook_region")
    return _pick_place(env, "akita_black_bowl_1", _bowl_rim,
                       lambda lo, hi: np.array([cook[0], cook[1] + (hi[1] - lo[1]) / 2 - 0.006,
                                                cook[2] + (hi[2] - lo[2]) + 0.02]))


def _cheese_bowl(env) -> list[Waypoint]:
    blo, bhi = _bounds(env, "akita_black_bowl_1")
    bowl = (blo + bhi) / 2
    return _pick_place(env, "cream_cheese_1", lambda lo, hi: np.array([*((lo + hi) / 2)[:2], hi[2] - 0.004]),
                       lambda lo, hi: np.array([bowl[0], bowl[1], bhi[2] + 0.03]))


def _bowl_cabinet(env) -> list[Waypoint]:
    top = _site(env, "wooden_cabinet_1_top_side")
    return _pick_place(env, "akita_black_bowl_1", _bowl_rim,
                       lambda lo, hi: np.array([top[0], top[1] + (hi[1] - lo[1]) / 2 - 0.006,
                                                top[2] + (hi[2] - lo[2]) + 0.01]), carry=0.06)


def _bottle_grasp(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The grip site across the wine bottle's body, 6 cm above its base (below the neck)."""
    c = (lo + hi) / 2
    return np.array([c[0], c[1], lo[2] + 0.06])


def _bottle_cabinet(env) -> list[Waypoint]:
    top = _site(env, "wooden_cabinet_1_top_side")
    return _pick_place(env, "wine_bottle_1", _bottle_grasp,
                       # released 3 cm above the top: lower, it strikes the top's edge and tips over
                       lambda lo, hi: np.array([top[0], top[1], top[2] + 0.06 + 0.03]), carry=0.06)


#: Tasks with a scripted expert: name -> waypoints of an episode, from the env at its start.
SCRIPTS: dict[str, Callable] = {
    "put_the_bowl_on_the_plate": _bowl_plate,
    "put_the_bowl_on_the_stove": _bowl_stove,
    "put_the_cream_cheese_in_the_bowl": _cheese_bowl,
    "put_the_bowl_on_top_of_the_cabinet": _bowl_cabinet,
    "put_the_wine_bottle_on_top_of_the_cabinet": _bottle_cabinet,
}


class LiberoExpert:
    """A LIBERO task's scripted expert as a ``td -> td`` policy (the interface of
    :class:`~ppl_rl.envs.expert.ScriptedExpert`): writes ``keys.ACTION`` (noisy) and
    ``keys.EXPERT_ACTION`` (the action before the noise, also :attr:`clean_action`).

    Args:
        env: a :class:`~ppl_rl.envs.libero.LiberoEnv`, or a ``TransformedEnv`` around one.
        seed: seed of the noise, keyed with the env's seed and episode. Defaults to 0.
        noise: standard deviation of the translation noise, in action units. Defaults to 0.1.

    Raises:
        NotImplementedError: the task has no script (:data:`SCRIPTS`).
    """

    def __init__(self, env, seed: int = 0, noise: float = 0.1) -> None:
        from ppl_rl.envs.libero import LiberoEnv, quat2axisangle

        import robosuite.utils.transform_utils as transforms  # LIBERO's quaternion helpers (x, y, z, w)

        self._quat2mat, self._mat2quat, self._axisangle = transforms.quat2mat, transforms.mat2quat, quat2axisangle
        given = env
        while not isinstance(env, LiberoEnv) and hasattr(env, "base_env"):
            env = env.base_env
        if not isinstance(env, LiberoEnv):
            raise TypeError(f"LiberoExpert needs a LiberoEnv (or a TransformedEnv around one), got {type(given).__name__}")
        if env.skill.name not in SCRIPTS:
            raise NotImplementedError(
                f"no scripted expert for LIBERO's {env.skill.name!r} (experts: {sorted(SCRIPTS)}); train on "
                "LIBERO's own datasets (recipes/import_hdf5.py, see README) instead of collecting demos")
        if noise < 0:
            raise ValueError(f"noise must be >= 0, got {noise}")
        self.env, self.seed, self.noise = env, int(seed), float(noise)
        self.script = SCRIPTS[env.skill.name]
        self._episode: tuple[int, int] | None = None
        self.clean_action = np.zeros(7, dtype=np.float32)

    def _start(self) -> None:

        env = self.env
        self._episode = (env.seed_value, env.episode_index)
        self._rng = np.random.default_rng([self.seed, env.seed_value & 0xFFFFFFFF, max(env.episode_index, 0)])
        self._waypoints = self.script(env)
        self._index, self._steps = 0, 0
        self._orientation = self._quat2mat(env._obs["robot0_eef_quat"])

    def act(self) -> np.ndarray:
        """The next action, float32 ``[7]`` (noisy; see :attr:`clean_action`)."""
        env = self.env
        if self._episode != (env.seed_value, env.episode_index) or env.step_count == 0:
            self._start()
        pos = env._obs["robot0_eef_pos"]
        while self._index < len(self._waypoints):
            target, grip, tol = self._waypoints[self._index]
            done = (self._steps >= GRIP_STEPS) if tol is None else (
                np.linalg.norm(target - pos) < tol or self._steps >= MAX_WAYPOINT_STEPS)
            if not done:
                break
            self._index, self._steps = self._index + 1, 0
        target, grip, _ = self._waypoints[min(self._index, len(self._waypoints) - 1)]
        self._steps += 1
        action = np.zeros(7)
        action[:3] = np.clip((target - pos) * POS_GAIN, -1.0, 1.0)
        current = self._quat2mat(env._obs["robot0_eef_quat"])
        error = self._axisangle(self._mat2quat(self._orientation @ current.T))  # the rotation still to make
        action[3:6] = np.clip(error / 0.5 * ORI_GAIN, -1.0, 1.0)
        action[6] = grip
        self.clean_action = action.astype(np.float32)
        if self.noise > 0:
            action[:3] += self._rng.normal(0.0, self.noise, size=3)
        return np.clip(action, -1.0, 1.0).astype(np.float32)

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(keys.ACTION, torch.from_numpy(self.act()).to(self.env.device))
        tensordict.set(keys.EXPERT_ACTION, torch.from_numpy(self.clean_action).to(self.env.device))
        return tensordict
