"""The embedded MuJoCo skill suite: scene, skills, scripted experts and the TorchRL env; the
Meta-World suite (``ppl_rl.envs.metaworld``, an optional install).

Example:
    >>> from ppl_rl.envs import get_suite, make_env, make_expert
    >>> suite = get_suite("tabletop")
    >>> env = make_env(skill=suite.pretrain_skills[0], image_size=64)
    >>> td = env.rollout(20, policy=make_expert(env, seed=0))
"""

from __future__ import annotations

import os

# Headless rendering: the GL backend must be chosen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import torch

from ppl_rl.envs.expert import ScriptedExpert
from ppl_rl.envs.lighting import LIGHT_PRESETS, LIGHT_SCHEDULES, LightingSchedule, valid_lighting
from ppl_rl.envs.skills import Phase, SkillSpec
from ppl_rl.envs.suites import Suite, get_suite, list_suites, suite_unavailable
from ppl_rl.envs.tabletop import ACTION_DIM, TabletopEnv
from ppl_rl.envs.batched import TabletopBatchEnv  # noqa: E402  (needs TabletopEnv)
# Imports Meta-World itself only when one of its envs is built.
from ppl_rl.envs.metaworld import MetaWorldBatchEnv, MetaWorldEnv, MetaWorldExpert, is_metaworld_env


def make_env(
    suite: str = "tabletop",
    skill: str = "grasp_cube",
    image_size: int = 64,
    lighting: str = "warm",
    render: bool = True,
    seed: int | None = None,
    device: str | torch.device = "cpu",
    n_envs: int | None = None,
) -> TabletopEnv | TabletopBatchEnv | MetaWorldEnv | MetaWorldBatchEnv:
    """Builds the TorchRL env of one skill of a suite.

    Args:
        suite: suite name (see :func:`list_suites`). Defaults to ``"tabletop"``.
        skill: skill name within the suite. Defaults to ``"grasp_cube"``.
        image_size: rendered image height and width. Defaults to 64.
        lighting: a preset (``warm``, ``cold``, ``dark``) or an in-episode schedule
            (``warm->cold``, ``warm->cold->dark``). Defaults to ``"warm"``.
        render: whether to render the agentview image. Defaults to ``True``.
        seed: seed of the initial-state generator. Defaults to ``None`` (seed 0).
        device: device of the output tensors. Defaults to ``"cpu"``.
        n_envs: ``None`` (default) for one episode at a time; an int for a
            :class:`TabletopBatchEnv` (:class:`MetaWorldBatchEnv` for ``metaworld``) of that many
            simulators (batch size ``[n_envs]``; element ``i`` seeded with ``seed + i``).

    Returns:
        A :class:`TabletopEnv` with batch size ``[]``, or a :class:`TabletopBatchEnv`; for the
        ``metaworld`` suite a :class:`MetaWorldEnv` or a :class:`MetaWorldBatchEnv`.

    Raises:
        KeyError: unknown suite or skill (the message lists the valid names).
        ValueError: unknown lighting (the message lists the valid values).
        ModuleNotFoundError: the suite needs an optional install that is missing (the message
            names the install command).
    """
    if lighting not in LIGHT_SCHEDULES:
        raise ValueError(f"Unknown lighting {lighting!r}; valid values are {valid_lighting()}.")
    spec = get_suite(suite).skill(skill)
    if suite == "metaworld":
        from ppl_rl.envs.metaworld import make_metaworld_env

        return make_metaworld_env(spec, image_size=image_size, lighting=lighting, render=render, seed=seed,
                                  device=device, n_envs=n_envs, suite_name=suite)
    if n_envs is not None:
        return TabletopBatchEnv(spec, n_envs, image_size=image_size, lighting=lighting, render=render,
                                seed=seed, device=device, suite_name=suite)
    return TabletopEnv(spec, image_size=image_size, lighting=lighting, render=render, seed=seed,
                       device=device, suite_name=suite)


def make_expert(env, seed: int = 0, noise: float = 0.1) -> ScriptedExpert | MetaWorldExpert:
    """Returns the expert of ``env``'s skill: Meta-World's scripted policy for a
    :class:`MetaWorldEnv`, else the tabletop's :class:`ScriptedExpert`.

    Args:
        env: the env (or a ``TransformedEnv`` around it) whose simulator the expert reads.
        seed: seed of the expert's own randomness. Defaults to 0.
        noise: standard deviation of the action noise, in action units. Defaults to 0.1.
    """
    if is_metaworld_env(env):
        return MetaWorldExpert(env, seed=seed, noise=noise)
    return ScriptedExpert(env, seed=seed, noise=noise)


__all__ = [
    "ACTION_DIM",
    "LIGHT_PRESETS",
    "LIGHT_SCHEDULES",
    "LightingSchedule",
    "MetaWorldBatchEnv",
    "MetaWorldEnv",
    "MetaWorldExpert",
    "Phase",
    "ScriptedExpert",
    "SkillSpec",
    "Suite",
    "TabletopBatchEnv",
    "TabletopEnv",
    "get_suite",
    "list_suites",
    "make_env",
    "make_expert",
    "suite_unavailable",
    "valid_lighting",
]
