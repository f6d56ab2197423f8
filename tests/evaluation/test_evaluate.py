"""The evaluation engine on a tiny fake env whose success depends on the action."""

from __future__ import annotations

import math
import os
import sys

import pytest
import torch
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import check_env_specs

sys.path.insert(0, os.path.dirname(__file__))

from fake_env import TOL, ReachEnv, expert_policy, noisy_policy, right_only_policy, target_of_seed

from ppl_rl import data, keys
from ppl_rl.evaluation import (
    EpisodeSeeder,
    EvalResult,
    episode_seeds,
    evaluate_policy,
    evaluate_skills,
    wilson_interval,
)


def test_fake_env_specs():
    check_env_specs(ReachEnv())


def test_wilson_interval_known_values():
    # k=8, n=10, z=1.96: p=0.8, denom=1+3.8415/10=1.38415, centre=(0.8+0.19208)/1.38415=0.71674,
    # half=1.96*sqrt(0.016+0.0096040)/1.38415=0.22658 -> (0.4902, 0.9433)
    lo, hi = wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == pytest.approx(1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 0)
    with pytest.raises(ValueError):
        wilson_interval(5, 4)


def test_episode_seeds_are_fixed_prefix_stable_and_skill_specific():
    a = episode_seeds(0, 1, 5)
    assert a == episode_seeds(0, 1, 5)
    assert episode_seeds(0, 1, 8)[:5] == a
    assert len(set(a)) == 5
    assert episode_seeds(0, 2, 5) != a and episode_seeds(1, 1, 5) != a
    assert episode_seeds(0, "grasp_cube", 3) == episode_seeds(0, "grasp_cube", 3) != episode_seeds(0, 0, 3)
    with pytest.raises(ValueError):
        episode_seeds(0, 0, 0)
    with pytest.raises(TypeError):
        episode_seeds(0, 1.5, 3)


def test_evaluation_seeds_differ_from_demo_seeds():
    for skill in range(9):
        demo = set(data.demo_episode_seeds(0, skill, 500))
        assert not demo & set(episode_seeds(0, skill, 100))


def test_seeder_sets_initial_states_and_stamps_seed():
    env = TransformedEnv(ReachEnv(render=False), EpisodeSeeder([11, 22]))
    check_env_specs(env)
    env = TransformedEnv(ReachEnv(render=False), EpisodeSeeder([11, 22]))
    for s in (11, 22, 11):  # cyclic past the end
        td = env.reset()
        assert td[keys.EPISODE_SEED].item() == s
        assert td[keys.STATE][1].item() == pytest.approx(target_of_seed(s), abs=1e-6)
    td = env.rand_step(td)
    assert td["next", keys.EPISODE_SEED].item() == 11


def test_expert_succeeds_on_every_initial_state():
    res = evaluate_policy(expert_policy, ReachEnv, n_episodes=12, seed=0, progress=False)
    assert isinstance(res, EvalResult)
    assert res.success_rate == 1.0 and res.n == 12 and all(res.successes)
    assert res.ci_low == pytest.approx(wilson_interval(12, 12)[0]) and res.ci_high == pytest.approx(1.0)
    # Straight-line expert: ceil((|target| - TOL) / STEP) steps, at least one.
    for s, length in zip(res.seeds, res.episode_lengths):
        expected = max(1, math.ceil((abs(target_of_seed(s)) - TOL) / 0.25 - 1e-9))
        assert length == expected
    assert res.seeds == episode_seeds(0, 0, 12)
    assert res.wall_time_s > 0


def test_success_depends_on_action_and_matches_initial_states():
    res = evaluate_policy(right_only_policy, ReachEnv, n_episodes=16, seed=3, progress=False)
    expected = [target_of_seed(s) > -TOL for s in episode_seeds(3, 0, 16)]
    assert res.successes == expected
    assert 0 < res.success_rate < 1
    assert res.success_rate == pytest.approx(sum(expected) / 16)
    # A failed episode runs to the env's horizon.
    assert all(n == 10 for n, ok in zip(res.episode_lengths, res.successes) if not ok)


def test_max_steps_caps_episodes():
    res = evaluate_policy(right_only_policy, ReachEnv, n_episodes=6, seed=3, max_steps=4, progress=False)
    assert max(res.episode_lengths) <= 4


def test_stochastic_policy_is_deterministic_per_episode_and_leaves_rng():
    torch.manual_seed(123)
    before = torch.get_rng_state()
    a = evaluate_policy(noisy_policy, lambda: ReachEnv(horizon=4), 16, seed=1, progress=False)
    assert torch.equal(torch.get_rng_state(), before)
    b = evaluate_policy(noisy_policy, lambda: ReachEnv(horizon=4), 16, seed=1, progress=False)
    assert a.successes == b.successes and a.episode_lengths == b.episode_lengths
    assert 0 < a.success_rate < 1
    # Per-episode determinism: the first 6 episodes of a 16-episode run equal a 6-episode run.
    c = evaluate_policy(noisy_policy, lambda: ReachEnv(horizon=4), 6, seed=1, progress=False)
    assert c.successes == a.successes[:6]


def test_engine_matches_plain_rollouts():
    # Reference: env.rollout per episode after seeding env and torch with the episode seed.
    seeds = episode_seeds(5, 0, 10)
    env = TransformedEnv(ReachEnv(horizon=4), InitTracker())
    ref = []
    for s in seeds:
        env.set_seed(s)
        torch.manual_seed(s)
        td = env.rollout(100, noisy_policy)
        ref.append((bool(td["next", keys.SUCCESS].any()), td.shape[0]))
    res = evaluate_policy(noisy_policy, lambda: ReachEnv(horizon=4), 10, seed=5, progress=False)
    assert list(zip(res.successes, res.episode_lengths)) == ref


def test_env_instance_is_reused_and_left_open():
    env = ReachEnv()
    closed = []
    env.close = lambda *a, **k: closed.append(1)
    res = evaluate_policy(expert_policy, env, 3, seed=0, progress=False)
    assert res.success_rate == 1.0
    assert closed == []
    env.rollout(3, expert_policy)
    built = []

    def env_fn():
        e = ReachEnv()
        e.close = lambda *a, **k: built.append("closed")
        return e

    evaluate_policy(expert_policy, env_fn, 2, seed=0, progress=False)
    assert built == ["closed"]


def test_policy_module_eval_mode_restored():
    class Mod(torch.nn.Module):
        def forward(self, td):
            assert not self.training
            return expert_policy(td)

    m = Mod().train()
    evaluate_policy(m, ReachEnv, 2, seed=0, progress=False)
    assert m.training


def test_videos_written(tmp_path):
    res = evaluate_policy(
        right_only_policy, ReachEnv, 4, seed=3, video_dir=tmp_path, n_video=2, progress=False
    )
    assert len(res.videos) == 2
    for path, s, ok in zip(res.videos, res.seeds, res.successes):
        assert os.path.getsize(path) > 100
        assert f"seed{s}" in path and ("_ok" in path) == ok
    import cv2

    cap = cv2.VideoCapture(res.videos[0])
    n_frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    assert n_frames == res.episode_lengths[0] + 1


def test_bad_arguments():
    with pytest.raises(ValueError, match="n_episodes"):
        evaluate_policy(expert_policy, ReachEnv, 0, seed=0)
    with pytest.raises(ValueError, match="video_dir"):
        evaluate_policy(expert_policy, ReachEnv, 2, seed=0, n_video=1)
    with pytest.raises(ValueError, match="render=True"):
        evaluate_policy(expert_policy, lambda: ReachEnv(render=False), 2, seed=0, n_video=1, video_dir="/tmp")


def test_evaluate_skills_by_name_and_index():
    out = evaluate_skills(
        lambda name, env: expert_policy if name == "a" else right_only_policy,
        {"a": 0, "b": 1},
        lambda name: ReachEnv(),
        n_episodes=8,
        seed=0,
        progress=False,
    )
    assert list(out) == ["a", "b"]
    assert out["a"].success_rate == 1.0
    assert out["b"].seeds == episode_seeds(0, 1, 8)
    d = out["b"].to_dict()
    assert EvalResult.from_dict(d) == out["b"]


def test_env_without_success_is_rejected_and_closed():
    closed = []

    def env_fn():
        e = ReachEnv()
        del e.observation_spec[keys.SUCCESS]
        e.close = lambda *a, **k: closed.append(1)
        return e

    with pytest.raises(ValueError, match="no 'success' entry"):
        evaluate_policy(expert_policy, env_fn, 2, seed=0, progress=False)
    assert closed == [1]


def test_repeated_seed_gets_all_its_episodes(monkeypatch):
    import ppl_rl.evaluation.evaluate as ev

    monkeypatch.setattr(ev, "episode_seeds", lambda seed, skill, n: [7, 8, 7][:n])
    res = ev.evaluate_policy(right_only_policy, ReachEnv, 3, seed=0, progress=False)
    assert res.seeds == [7, 8, 7]
    assert res.successes[0] == res.successes[2] and res.episode_lengths[0] == res.episode_lengths[2]


def test_transformed_env_is_not_unwrapped_or_modified():
    from torchrl.envs import StepCounter

    user_env = TransformedEnv(ReachEnv(), Compose(InitTracker(), StepCounter()))
    transforms_before = list(user_env.transform)
    res = evaluate_policy(right_only_policy, user_env, 6, seed=3, progress=False)
    plain = evaluate_policy(right_only_policy, ReachEnv, 6, seed=3, progress=False)
    assert (res.successes, res.episode_lengths) == (plain.successes, plain.episode_lengths)
    assert list(user_env.transform) == transforms_before
    assert all(t.container is user_env for t in user_env.transform)
    td = user_env.rollout(3, expert_policy)
    assert "step_count" in td


def test_eval_result_from_episodes_is_the_one_builder():
    from ppl_rl.evaluation import Episode
    from ppl_rl.evaluation.workers import _assemble

    res = evaluate_policy(right_only_policy, ReachEnv, 6, seed=3, progress=False)
    assert EvalResult.from_episodes(res.episodes(), res.wall_time_s) == res
    parts = [evaluate_policy(right_only_policy, ReachEnv, 6, seed=3, progress=False, episodes=r)
             for r in (range(0, 2), range(2, 6))]
    whole = _assemble(parts, res.wall_time_s)
    assert whole == res
    assert EvalResult.from_episodes([Episode(1, True, 3, "d", "v.mp4"), Episode(2, False, 4, "e")], 1.0).videos == [
        "v.mp4"]

