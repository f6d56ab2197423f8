"""Batched evaluation gives every episode the result it gets one at a time, bit for bit."""

from __future__ import annotations

import pytest
import torch

from ppl_rl.builders import make_policy_env, make_text_encoder
from ppl_rl.config import load_config, policy_state_dims
from ppl_rl.evaluation import evaluate_policy
from ppl_rl.lifelong.strategies import initial_strategy


@pytest.fixture(scope="module")
def ppl_policy():
    cfg = load_config(["profile=smoke", "method=ppl"])
    torch.manual_seed(0)
    text = make_text_encoder(cfg)
    strategy = initial_strategy(cfg, text.embed_dim, {"press_button": 0}, state_dim=31, action_dim=4)
    return cfg, lambda: strategy.eval_policy(text, "press_button", 0, mode="scoped")


def _run(cfg, make_policy, n_envs, episodes=20, defer_flow=False, lazy_render=False):
    env = make_policy_env(cfg, "press_button", with_flow=True, n_envs=n_envs, defer_flow=defer_flow,
                          lazy_render=lazy_render)
    try:
        return evaluate_policy(make_policy(), env, episodes, seed=7, skill=3, progress=False)
    finally:
        env.close()


def test_same_episodes_at_any_batch_size(ppl_policy):
    cfg, make_policy = ppl_policy
    one = _run(cfg, make_policy, None)  # one at a time (an unbatched env: a batch of one)
    assert len(set(one.action_digests)) == 20  # the episodes differ from each other
    for n_envs in (1, 20, 7):  # 7: the last round is padded with a repeated seed
        batched = _run(cfg, make_policy, n_envs)
        assert batched.seeds == one.seeds
        assert batched.successes == one.successes
        assert batched.episode_lengths == one.episode_lengths
        assert batched.action_digests == one.action_digests, f"n_envs={n_envs}"


@pytest.fixture(scope="module")
def ppl_image_policy():
    # The paper's observation: the image history and proprioception (the flow and the images
    # rendered per env, in lock-step batches or one env at a time).
    cfg = load_config(["profile=smoke", "method=ppl", "policy.use_image=true", "policy.state=proprio"])
    torch.manual_seed(0)
    text = make_text_encoder(cfg)
    strategy = initial_strategy(cfg, text.embed_dim, {"press_button": 0},
                                state_dim=len(policy_state_dims(cfg)), action_dim=4)
    return cfg, lambda: strategy.eval_policy(text, "press_button", 0, mode="scoped")


def test_image_policy_episodes_are_the_same_batched_and_one_at_a_time(ppl_image_policy):
    cfg, make_policy = ppl_image_policy
    one = _run(cfg, make_policy, None, episodes=6)
    assert len(set(one.action_digests)) == 6
    for n_envs in (6, 4):
        batched = _run(cfg, make_policy, n_envs, episodes=6)
        assert batched.successes == one.successes and batched.episode_lengths == one.episode_lengths
        assert batched.action_digests == one.action_digests, f"n_envs={n_envs}"


def test_deferred_flow_gives_the_same_episodes(ppl_policy, ppl_image_policy):
    # The evaluator's envs defer the flow to the policy (computed once per planned chunk) and
    # render only the frames it reads then: every episode's success and action digest are those of
    # the env rendering and computing the flow at every step, batched and one at a time, with and
    # without images.
    for (cfg, make_policy), episodes in ((ppl_policy, 8), (ppl_image_policy, 4)):
        eager = _run(cfg, make_policy, None, episodes=episodes)
        assert len(set(eager.action_digests)) == episodes
        for n_envs, lazy in ((None, False), (None, True), (episodes, True), (3, True)):
            deferred = _run(cfg, make_policy, n_envs, episodes=episodes, defer_flow=True, lazy_render=lazy)
            assert deferred.successes == eager.successes and deferred.episode_lengths == eager.episode_lengths
            assert deferred.action_digests == eager.action_digests, f"n_envs={n_envs}, lazy_render={lazy}"


def test_lazy_render_needs_the_deferred_flow(ppl_policy):
    cfg, _ = ppl_policy
    with pytest.raises(ValueError, match="defer_flow=True"):
        make_policy_env(cfg, "press_button", with_flow=True, lazy_render=True)


def test_neighbours_do_not_matter(ppl_policy):
    # Episode e of a 20-episode evaluation is episode e of the first 5: the rows beside it differ.
    cfg, make_policy = ppl_policy
    full = _run(cfg, make_policy, 20)
    head = _run(cfg, make_policy, 20, episodes=5)
    assert head.action_digests == full.action_digests[:5]
