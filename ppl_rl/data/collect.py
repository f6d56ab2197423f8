"""Collect scripted-expert demonstrations into per-skill demo folders."""

from __future__ import annotations

import datetime
import os
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDictBase
from tqdm.auto import tqdm

from ppl_rl.data.storage import DemoWriter, check_target, skill_dir
from ppl_rl.keys import ACTION, EXPERT_ACTION, FLOW, IMAGE, SKILL_ID, STATE, SUCCESS
from ppl_rl.modules.flow import compute_flow

SKILL_GROUPS = ("all", "pretrain", "lifelong")


@dataclass
class CollectionSummary:
    """What :func:`collect_demos` stored for one skill."""

    skill: str
    path: str
    n_episodes: int
    n_steps: int
    attempts: int
    expert_success_rate: float
    seconds: float


def resolve_skills(suite, skills: str | Sequence[str]) -> list[str]:
    """Skill names from a list, a comma-separated string, or a group: ``all``/``pretrain``/``lifelong``.

    Args:
        suite: a ``Suite`` (``ppl_rl.envs.get_suite``).
        skills: the selection.

    Raises:
        ValueError: an unknown skill or group, naming the valid ones.
    """
    valid = [s.name for s in suite.skills]
    if isinstance(skills, str):
        if skills == "all":
            return valid
        if skills == "pretrain":
            return list(suite.pretrain_skills)
        if skills == "lifelong":
            return list(suite.lifelong_skills)
        skills = [s.strip() for s in skills.split(",") if s.strip()]
    names = list(skills)
    bad = [s for s in names if s not in valid]
    if bad or not names:
        raise ValueError(f"unknown skills {bad or names} for suite {suite.name!r}; valid: {valid} "
                         f"or one of {SKILL_GROUPS}")
    return names


def demo_episode_seeds(seed: int, skill_index: int, n: int) -> list[int]:
    """Per-attempt seeds of one skill's demonstrations: an independent stream per ``(seed, skill)``.

    Attempt ``i`` always gets the same seed, whatever happened in the attempts before it, so a
    collection with more episodes extends (rather than reshuffles) a smaller one.
    """
    ss = np.random.SeedSequence([int(seed), int(skill_index)])
    return [int(x) for x in ss.generate_state(n, dtype=np.uint32)]


def flow_of_episode(images: torch.Tensor, backend: str = "dis") -> torch.Tensor:
    """Flow from the previous frame to each frame of an episode; zeros at the first step.

    Args:
        images: uint8 ``[T, 3, H, W]``.
        backend: :func:`ppl_rl.modules.flow.compute_flow` backend.

    Returns:
        float32 ``[T, 2, H, W]``.
    """
    t, _, h, w = images.shape
    flow = torch.zeros(t, 2, h, w, dtype=torch.float32)
    if t > 1:
        flow[1:] = compute_flow(images[:-1], images[1:], backend=backend)
    return flow


def rollout_episode(env, expert, seed: int, max_steps: int) -> TensorDictBase:
    """One seeded expert episode (``env.set_seed(seed)`` then a TorchRL rollout)."""
    env.set_seed(seed)
    return env.rollout(max_steps, policy=expert, break_when_any_done=True, auto_reset=True)


def collect_demos(
    suite: str,
    skills: str | Sequence[str],
    episodes: int,
    image_size: int,
    seed: int,
    out: str | os.PathLike,
    lighting: str = "warm",
    overwrite: bool = False,
    flow_backend: str = "dis",
    max_attempts_factor: float = 3.0,
    expert_noise: float | None = None,
    progress: bool = True,
    images: bool = True,
) -> dict[str, CollectionSummary]:
    """Run the scripted expert of every skill and store its successful episodes.

    Each attempt ``i`` of skill ``k`` resets the env and the expert with
    ``demo_episode_seeds(seed, k.index, ...)[i]``; failed episodes are dropped (their count sets the
    reported expert success rate). Optical flow is computed once here (previous frame to this
    frame, zeros at the first step) and stored as float16. Every skill folder is written
    atomically by :class:`~ppl_rl.data.storage.DemoWriter`.

    Args:
        suite: suite name (``ppl_rl.envs.list_suites()``).
        skills: skill names, or ``"all"``, ``"pretrain"``, ``"lifelong"``.
        episodes: successful episodes to store per skill.
        image_size: rendered image side (pixels).
        seed: root seed of the collection.
        out: demo root; skill folders go to ``<out>/<suite>/<skill>``.
        lighting: lighting preset of the env. Defaults to ``"warm"``.
        overwrite: replace non-empty skill folders. Defaults to False (refuse, before anything runs).
        flow_backend: optical-flow backend. Defaults to ``"dis"``.
        max_attempts_factor: give up on a skill after ``ceil(episodes * factor)`` attempts.
        expert_noise: passed to ``make_expert`` as ``noise`` when given (else its default).
        progress: show a tqdm bar per skill.
        images: render the camera and store the images and their flow (default). ``False``: the env
            does not render and the folders are state-only (state, actions, skill ids), for policies
            that read neither (``policy.use_image=false`` and a text-only prompt query, e.g.
            ``method=ppl_text``); where rendering is slow (LIBERO in software) they cost a fraction.

    Returns:
        ``{skill: CollectionSummary}``.

    Raises:
        FileExistsError: a skill folder is not empty and ``overwrite`` is False.
        RuntimeError: the expert reached fewer than ``episodes`` successes within the attempts.
    """
    from ppl_rl.envs import get_suite, make_env, make_expert  # the env stack is heavy: import late

    if episodes < 1:
        raise ValueError(f"collect_demos: episodes must be >= 1, got {episodes}")
    if max_attempts_factor < 1:
        raise ValueError(f"collect_demos: max_attempts_factor must be >= 1, got {max_attempts_factor}")
    suite_obj = get_suite(suite)
    names = resolve_skills(suite_obj, skills)
    # Refuse before any work is done, not after the first skills were collected.
    for name in names:
        check_target(skill_dir(out, suite, name), overwrite)
    summaries = {}
    for name in names:
        spec = suite_obj.skill(name)
        t0 = time.perf_counter()
        env = make_env(suite=suite, skill=name, image_size=image_size, lighting=lighting, render=bool(images))
        max_attempts = int(np.ceil(episodes * max_attempts_factor))
        seeds = demo_episode_seeds(seed, spec.index, max_attempts)
        path = skill_dir(out, suite, name)
        kept_seeds, attempts = [], 0
        bar = tqdm(total=episodes, desc=f"{name}", unit="ep", disable=not progress, leave=False)
        with DemoWriter(path, capacity=episodes * spec.horizon, overwrite=overwrite) as writer:
            for ep_seed in seeds:
                if writer.n_episodes >= episodes:
                    break
                attempts += 1
                kwargs = {} if expert_noise is None else {"noise": expert_noise}
                expert = make_expert(env, seed=ep_seed, **kwargs)
                td = rollout_episode(env, expert, ep_seed, spec.horizon)
                if not bool(td.get(("next", SUCCESS)).any()):
                    bar.set_postfix(failed=attempts - writer.n_episodes)
                    continue
                episode = td.select(STATE, ACTION, EXPERT_ACTION, SKILL_ID, strict=False).clone()
                if images:
                    frames = td.get(IMAGE)
                    episode.set(IMAGE, frames)
                    episode.set(FLOW, flow_of_episode(frames, flow_backend))
                writer.add_episode(episode, skill_id=spec.index)
                kept_seeds.append(ep_seed)
                bar.update(1)
                bar.set_postfix(failed=attempts - writer.n_episodes)
            bar.close()
            if writer.n_episodes < episodes:
                raise RuntimeError(
                    f"collect_demos: the expert of {name!r} succeeded in {writer.n_episodes}/{attempts} "
                    f"attempts, fewer than the {episodes} episodes asked; raise max_attempts_factor "
                    f"(now {max_attempts_factor}) or fix the expert. Nothing was written to {str(path)!r}."
                )
            meta = writer.finalize(
                {
                    "suite": suite,
                    "skill": name,
                    "skill_index": int(spec.index),
                    "instruction": spec.instruction,
                    "env": {
                        "image_size": int(image_size),
                        "lighting": lighting,
                        "horizon": int(spec.horizon),
                        "state_dim": int(env.state_dim),
                        "action_dim": int(env.action_dim),
                        "images": bool(images),
                        "flow_backend": flow_backend if images else None,
                        "flow_dtype": "float16" if images else None,
                    },
                    "seed": int(seed),
                    "attempts": attempts,
                    "expert_success_rate": writer.n_episodes / attempts,
                    "expert_noise": expert_noise,
                    "episode_seeds": kept_seeds,
                    "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                }
            )
        env.close()
        summaries[name] = CollectionSummary(
            skill=name, path=str(Path(path)), n_episodes=meta["n_episodes"], n_steps=meta["n_steps"],
            attempts=attempts, expert_success_rate=meta["expert_success_rate"],
            seconds=time.perf_counter() - t0,
        )
    return summaries
