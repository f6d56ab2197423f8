"""Builders shared by the stage loop, the benchmarks and the tests: the policy's env, the text
encoder, the demo folder, the optimiser.

One builder per artefact, so that training, evaluation and the measurements of ``benchmarks/``
build it the same way: :func:`make_policy_env` (the skill's env with the transforms a policy
reads), :func:`make_text_encoder`, :func:`demo_root` (where a run's demonstrations live),
:func:`make_optimizer` (AdamW and its schedule) and :func:`segment_bounds` (the training segments
between evaluations). The recipes reach them through :class:`~ppl_rl.lifelong.loop.LifelongExperiment`;
the datasets are built by :class:`~ppl_rl.lifelong.data.SkillData`, the strategies by
:func:`~ppl_rl.lifelong.strategies.make_strategy`.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import CatFrames, Compose, InitTracker, TransformedEnv, UnaryTransform, UnsqueezeTransform

from ppl_rl import keys
from ppl_rl.config import Config, policy_state_dims

_STATE_STEP = (keys.OBSERVATION, "_state_step")
_POLICY_STATE = (keys.OBSERVATION, "_policy_state")
_IMAGE_STEP = (keys.OBSERVATION, "_image_step")


def _take_dims(x: torch.Tensor, dims: tuple[int, ...]) -> torch.Tensor:
    return x[..., list(dims)]


def make_policy_env(cfg: Config, skill: str, lighting: str | None = None, with_flow: bool = True,
                    render: bool = True, n_envs: int | None = None, defer_flow: bool = False,
                    lazy_render: bool = False) -> TransformedEnv:
    """The skill's env with the transforms every policy here expects.

    ``InitTracker`` (``is_init``, which resets the actor's action queue), the optical-flow transform
    (``FLOW``; same backend and image size as the demonstrations), and a ``CatFrames`` history of
    the state (``STATE_HISTORY`` ``[n_obs_steps, S]``, the first frame repeated after a reset, as
    the demonstration windows are padded); of the policy's part of the state only with
    ``policy.state=proprio``. With ``policy.use_image``, a history of the agent-view image too
    (``IMAGE_HISTORY`` ``[n_obs_steps, 3, H, W]``).

    Args:
        cfg: the experiment configuration (suite, image size, lighting, flow backend, n_obs_steps).
        skill: skill name.
        lighting: override of ``cfg.env.lighting`` (robustness evaluation).
        with_flow: add the flow transform (needed by the text-flow prompt query).
        render: render images (required for flow).
        n_envs: ``None`` for one episode at a time; an int for a batch of that many simulators
            (:class:`~ppl_rl.envs.SkillBatchEnv`, batched evaluation).
        defer_flow: the flow transform hands on the frame pair instead of the flow
            (``OpticalFlowTransform(deferred=True)``), and the policy computes the flow where it
            reads it (the strategies' evaluation policies carry a
            :class:`~ppl_rl.modules.flow.DeferredFlow`): once per planned chunk instead of every
            step, with the same result. For policies only; a reader of ``FLOW`` at every step (the
            prompt-weight trace) needs the eager default.
        lazy_render: render only the frames a chunk-planning policy of ``cfg`` reads: the last
            ``n_obs_steps`` frames (two for the flow) before each plan, every
            ``policy.n_action_steps`` steps (``make_env(render_schedule=...)``); the other
            steps repeat the last frame. With ``defer_flow``, for policies only (not for videos,
            nor for a reader of every step).
    """
    from ppl_rl.envs import make_env
    from ppl_rl.modules.flow import OpticalFlowTransform

    use_image = cfg.policy.use_image
    schedule = None
    if lazy_render:
        if with_flow and not defer_flow:
            raise ValueError("lazy_render=True with an eager flow: the flow reads every frame (give defer_flow=True)")
        window = max(cfg.policy.n_obs_steps if use_image else 1, 2 if with_flow else 1)
        schedule = (cfg.policy.n_action_steps, window)
    env = make_env(suite=cfg.env.suite, skill=skill, image_size=cfg.env.image_size,
                   lighting=lighting or cfg.env.lighting, render=render or with_flow or use_image, n_envs=n_envs,
                   max_episode_steps=cfg.env.max_episode_steps, render_schedule=schedule)
    transforms = [InitTracker()]
    if with_flow:
        transforms.append(OpticalFlowTransform(backend=cfg.data.flow_backend, deferred=defer_flow))
    state = keys.STATE
    dims = policy_state_dims(cfg)
    if dims is not None:  # the policy's part of the state (the datasets keep the same dimensions)
        transforms.append(UnaryTransform(in_keys=[keys.STATE], out_keys=[_POLICY_STATE],
                                         fn=partial(_take_dims, dims=tuple(dims))))
        state = _POLICY_STATE
    n = cfg.policy.n_obs_steps
    transforms += [
        UnsqueezeTransform(dim=-2, in_keys=[state], out_keys=[_STATE_STEP]),
        CatFrames(N=n, dim=-2, in_keys=[_STATE_STEP], out_keys=[keys.STATE_HISTORY]),
    ]
    if use_image:
        transforms += [
            UnsqueezeTransform(dim=-4, in_keys=[keys.IMAGE], out_keys=[_IMAGE_STEP]),
            CatFrames(N=n, dim=-4, in_keys=[_IMAGE_STEP], out_keys=[keys.IMAGE_HISTORY]),
        ]
    return TransformedEnv(env, Compose(*transforms))


def make_text_encoder(cfg: Config):
    """The frozen text encoder named by ``cfg.text_encoder`` (``auto``: CLIP, else MiniLM)."""
    from ppl_rl.modules.text import TextEmbedding

    return TextEmbedding(encoder=cfg.text_encoder, model=cfg.text_model, device=cfg.device)


def demo_root(cfg: Config, run_dir: Path) -> Path:
    """Where a run's demonstrations live.

    Runs of a sweep that agree on the data settings share one folder (``<runs>/demos/<tag>``) so
    that every method trains on the same demonstrations.
    """
    if cfg.data.root:
        return Path(cfg.data.root)
    tag = (f"{cfg.env.suite}_img{cfg.env.image_size}_{cfg.env.lighting}_pre{cfg.data.pretrain_episodes}"
           f"_life{cfg.data.lifelong_episodes}_seed{cfg.data.seed}_{cfg.data.flow_backend}")
    return run_dir.parent / "demos" / tag.replace("->", "-")


#: AdamW implementations (``torch.optim.AdamW``'s ``fused``/``foreach`` switches).
OPTIMIZER_IMPLS = {"fused": {"fused": True}, "foreach": {"foreach": True}, "for-loop": {"foreach": False}}


def make_optimizer(groups: Sequence[dict[str, Any]], cfg: Config, total_steps: int, impl: str = "fused",
                   cycles: float = 0.5):
    """AdamW over the strategy's parameter groups and a warm-up + cosine schedule (diffusers').

    The warm-up lasts ``train.warmup_steps``, at most a tenth of ``total_steps`` (so a lifelong
    stage of 1000 steps warms up for at most 100); a shortened warm-up is logged.

    Args:
        groups: the strategy's parameter groups.
        cfg: the experiment configuration (weight decay, warm-up).
        total_steps: length of the schedule.
        impl: AdamW implementation, a key of :data:`OPTIMIZER_IMPLS`. ``fused`` (one kernel for
            all parameters) by measurement: ``python benchmarks/bench_train.py`` prints the
            optimizer time of each.
        cycles: cycles of the cosine (diffusers' ``num_cycles``; 0.5: from the peak to 0).
    """
    from diffusers.optimization import get_cosine_schedule_with_warmup

    if impl not in OPTIMIZER_IMPLS:
        raise ValueError(f"unknown optimizer impl {impl!r}; valid: {list(OPTIMIZER_IMPLS)}")
    groups = [g for g in groups if g["params"]]
    if not groups:
        raise ValueError("nothing to train: the strategy returned no trainable parameter")
    optimizer = torch.optim.AdamW(groups, weight_decay=cfg.train.weight_decay, **OPTIMIZER_IMPLS[impl])
    warmup = min(cfg.train.warmup_steps, max(total_steps // 10, 0))
    if warmup < cfg.train.warmup_steps:
        logging.getLogger(__name__).info("warm-up of %d steps, a tenth of the %d-step schedule (train.warmup_steps=%d)",
                                         warmup, total_steps, cfg.train.warmup_steps)
    scheduler = get_cosine_schedule_with_warmup(optimizer, warmup, max(total_steps, 1), num_cycles=cycles)
    return optimizer, scheduler


def segment_bounds(total_steps: int, n_segments: int) -> list[tuple[int, int]]:
    """Splits ``total_steps`` into ``n_segments`` contiguous ``[start, end)`` ranges."""
    n = max(1, min(n_segments, total_steps))
    edges = [math.floor(i * total_steps / n) for i in range(n + 1)]
    return list(zip(edges[:-1], edges[1:]))
