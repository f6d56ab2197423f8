"""A third suite is one file and one registry line (``toy_suite.py``): the registry, the env
factories, the expert, TorchRL's spec check, and a small diffusion policy trained on the expert's
episodes and evaluated through the evaluation engine, batched and one at a time alike."""

from __future__ import annotations

import os
import sys

import pytest
import torch
from torchrl.envs import CatFrames, Compose, InitTracker, TransformedEnv, UnsqueezeTransform
from torchrl.envs.utils import check_env_specs

sys.path.insert(0, os.path.dirname(__file__))

import toy_suite  # noqa: E402  (registers the suite)

from ppl_rl import envs, keys  # noqa: E402
from ppl_rl.evaluation import episode_seeds, evaluate_policy  # noqa: E402
from ppl_rl.modules.actor import ChunkDiffusionActor, DiffusionPolicy  # noqa: E402
from ppl_rl.objectives import DiffusionLoss  # noqa: E402

SUITE = toy_suite.NAME


def test_registered_suite_is_listed_and_built():
    assert SUITE in envs.list_suites() and envs.suite_unavailable(SUITE) is None
    suite = envs.get_suite(SUITE)
    assert suite.pretrain_skills == ["reach_left"] and suite.lifelong_skills == ["reach_right"]
    assert suite.proprio_dims == (0, 1)
    env = envs.make_env(suite=SUITE, skill="reach_right", image_size=16)
    batch = envs.make_env(suite=SUITE, skill="reach_right", image_size=16, n_envs=3)
    try:
        assert isinstance(env, toy_suite.ToyEnv) and isinstance(batch, envs.SkillBatchEnv)
        assert isinstance(envs.make_expert(env), toy_suite.ToyExpert)
        check_env_specs(env)
        check_env_specs(batch)
        td = batch.reset()
        assert td[keys.IMAGE].shape == (3, 3, 16, 16) and td[keys.STATE].shape == (3, toy_suite.STATE_DIM)
    finally:
        env.close()
        batch.close()


def test_expert_through_the_engine():
    one_env = envs.make_env(suite=SUITE, skill="reach_left", render=False)
    try:
        one = evaluate_policy(envs.make_expert(one_env), one_env, 5, seed=0, skill=0, progress=False)
    finally:
        one_env.close()
    assert one.success_rate == 1.0 and one.seeds == episode_seeds(0, 0, 5)


def _policy_env(skill: str, n_envs: int | None) -> TransformedEnv:
    env = envs.make_env(suite=SUITE, skill=skill, render=False, n_envs=n_envs)
    step = (keys.OBSERVATION, "state_step")
    return TransformedEnv(env, Compose(
        InitTracker(), UnsqueezeTransform(dim=-2, in_keys=[keys.STATE], out_keys=[step]),
        CatFrames(N=2, dim=-2, in_keys=[step], out_keys=[keys.STATE_HISTORY])))


@pytest.fixture(scope="module")
def trained_policy():
    """A small diffusion policy trained on the expert's episodes of both skills (20 steps)."""
    torch.manual_seed(0)
    windows = []
    for skill in ("reach_left", "reach_right"):
        env = _policy_env(skill, None)
        expert = envs.make_expert(env)
        for s in range(4):
            env.set_seed(s)
            td = env.rollout(20, expert, break_when_any_done=True)
            t = td.shape[0]
            idx = (torch.arange(t)[:, None] + torch.arange(8)).clamp(max=t - 1)
            windows.append(td.select(keys.STATE_HISTORY).clone().set(keys.ACTION, td[keys.ACTION][idx]))
        env.close()
    data = torch.cat(windows)
    policy = DiffusionPolicy(state_dim=toy_suite.STATE_DIM, action_dim=envs.ACTION_DIM, horizon=8, n_action_steps=4,
                             d_model=32, n_layers=1, n_heads=2, num_inference_steps=4, prediction_type="sample")
    states = data[keys.STATE_HISTORY].reshape(-1, toy_suite.STATE_DIM)
    actions = data[keys.ACTION].reshape(-1, envs.ACTION_DIM)
    policy.set_normalization_stats({
        keys.STATE: {"min": states.min(0).values, "max": states.max(0).values,
                     "mean": states.mean(0), "std": states.std(0)},
        keys.ACTION: {"min": -torch.ones(envs.ACTION_DIM), "max": torch.ones(envs.ACTION_DIM),
                      "mean": actions.mean(0), "std": actions.std(0)}})
    loss = DiffusionLoss(policy)
    opt = torch.optim.Adam(policy.parameters(), lr=1e-3)
    losses = []
    for _ in range(20):
        out = loss(data[torch.randint(0, data.shape[0], (16,))])
        opt.zero_grad()
        out["loss_diffusion"].backward()
        opt.step()
        losses.append(float(out["loss_diffusion"]))
    assert losses[-1] < losses[0]
    return policy.eval()


def test_trained_policy_through_the_engine_at_any_batch_size(trained_policy):
    results = {}
    for n_envs in (None, 3):
        env = _policy_env("reach_right", n_envs)
        try:
            results[n_envs] = evaluate_policy(ChunkDiffusionActor(trained_policy), env, 4, seed=1, skill=1,
                                              progress=False)
        finally:
            env.close()
    one, batched = results[None], results[3]
    assert len(set(one.action_digests)) == 4
    assert (batched.successes, batched.episode_lengths, batched.action_digests) == (
        one.successes, one.episode_lengths, one.action_digests)
