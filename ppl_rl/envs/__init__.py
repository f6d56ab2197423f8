"""Skill suites as TorchRL envs: the skill-env base (``base.py``) and its batched env
(``batched.py``), the suite registry (``suites.py``), the embedded MuJoCo tabletop suite (scene,
skills, scripted experts, ``tabletop.py``) and the Meta-World suite (``metaworld.py``, an optional
install). A new suite is one module defining a :class:`SkillEnv` and one :func:`register_suite` call.

Example:
    >>> from ppl_rl.envs import get_suite, make_env, make_expert
    >>> suite = get_suite("tabletop")
    >>> env = make_env(skill=suite.pretrain_skills[0], image_size=64)
    >>> td = env.rollout(20, policy=make_expert(env, seed=0))
"""

from __future__ import annotations

import dataclasses
import os

# Headless rendering: the GL backend must be chosen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")

import torch

from ppl_rl.envs.base import ACTION_DIM, SkillEnv, check_render_schedule
from ppl_rl.envs.batched import SkillBatchEnv
from ppl_rl.envs.expert import ScriptedExpert
from ppl_rl.envs.lighting import LIGHT_PRESETS, LIGHT_SCHEDULES, LightingSchedule, valid_lighting
from ppl_rl.envs.skills import Phase, SkillSpec
from ppl_rl.envs.suites import Suite, SuiteEntry, get_suite, list_suites, register_suite, suite_entry, suite_unavailable
from ppl_rl.envs.tabletop import TabletopEnv
# Imports Meta-World itself only when one of its envs is built.
from ppl_rl.envs.metaworld import MetaWorldEnv, MetaWorldExpert


def make_env(
    suite: str = "tabletop",
    skill: str = "grasp_cube",
    image_size: int = 64,
    lighting: str = "warm",
    render: bool = True,
    seed: int | None = None,
    device: str | torch.device = "cpu",
    n_envs: int | None = None,
    max_episode_steps: int | None = None,
    render_schedule: tuple[int, int] | None = None,
) -> SkillEnv | SkillBatchEnv:
    """Builds the TorchRL env of one skill of a suite, with the suite's registry entry.

    Args:
        suite: suite name (see :func:`list_suites`). Defaults to ``"tabletop"``.
        skill: skill name within the suite. Defaults to ``"grasp_cube"``.
        image_size: rendered image height and width. Defaults to 64.
        lighting: a preset (``warm``, ``cold``, ``dark``) or an in-episode schedule
            (``warm->cold``, ``warm->cold->dark``). Defaults to ``"warm"``.
        render: whether to render the agentview image. Defaults to ``True``.
        seed: seed of the initial-state generator. Defaults to ``None`` (seed 0).
        device: device of the output tensors. Defaults to ``"cpu"``.
        n_envs: ``None`` (default) for one episode at a time; an int for the suite's batched env
            (a :class:`SkillBatchEnv`) of that many simulators (batch size ``[n_envs]``; element
            ``i`` seeded with ``seed + i``).
        max_episode_steps: cap on the skill's horizon (``env.max_episode_steps``). Default
            ``None``: the skill's own.
        render_schedule: ``(period, window)``: render only the ``window`` frames ending at every
            multiple of ``period`` steps (:func:`~ppl_rl.envs.base.renders_at`), the frames a
            policy that plans every ``period`` steps reads; the others repeat the last rendered
            frame. Default ``None``: every frame.

    Returns:
        The suite's :class:`SkillEnv` (``TabletopEnv``, ``MetaWorldEnv``...) with batch size
        ``[]``, or its batched env.

    Raises:
        KeyError: unknown suite or skill (the message lists the valid names).
        ValueError: unknown lighting (the message lists the valid values).
        ModuleNotFoundError: the suite needs an optional install that is missing (the message
            names the install command).
    """
    if lighting not in LIGHT_SCHEDULES:
        raise ValueError(f"Unknown lighting {lighting!r}; valid values are {valid_lighting()}.")
    spec = get_suite(suite).skill(skill)
    if max_episode_steps is not None and max_episode_steps < spec.horizon:
        spec = dataclasses.replace(spec, horizon=int(max_episode_steps))
    schedule = check_render_schedule(render_schedule)
    entry = suite_entry(suite)
    if n_envs is not None:
        env = entry.build_batch_env(spec, n_envs, render=render, seed=seed, device=device, image_size=image_size,
                                    lighting=lighting, suite_name=suite)
    else:
        env = entry.make_env(spec, image_size=image_size, lighting=lighting, render=render, seed=seed,
                             device=device, suite_name=suite)
    env.render_schedule = schedule
    return env


def make_expert(env, seed: int = 0, noise: float = 0.1):
    """Returns the expert of ``env``'s skill: its suite's (the registry entry's ``make_expert``).

    Args:
        env: the env (or a ``TransformedEnv`` around it) whose simulator the expert reads.
        seed: seed of the expert's own randomness. Defaults to 0.
        noise: standard deviation of the action noise, in action units. Defaults to 0.1.
    """
    base = env
    while not isinstance(base, (SkillEnv, SkillBatchEnv)) and hasattr(base, "base_env"):
        base = base.base_env
    if not isinstance(base, (SkillEnv, SkillBatchEnv)):
        raise TypeError(f"make_expert needs a suite's env (a SkillEnv, or a TransformedEnv around one), got "
                        f"{type(env).__name__}.")
    return suite_entry(base.suite_name).make_expert(env, seed=seed, noise=noise)


__all__ = [
    "ACTION_DIM",
    "LIGHT_PRESETS",
    "LIGHT_SCHEDULES",
    "LightingSchedule",
    "MetaWorldEnv",
    "MetaWorldExpert",
    "Phase",
    "ScriptedExpert",
    "SkillBatchEnv",
    "SkillEnv",
    "SkillSpec",
    "Suite",
    "SuiteEntry",
    "TabletopEnv",
    "get_suite",
    "list_suites",
    "make_env",
    "make_expert",
    "register_suite",
    "suite_entry",
    "suite_unavailable",
    "valid_lighting",
]
