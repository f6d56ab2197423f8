"""Evaluation on the real tabletop suite with the scripted expert as the policy."""

from __future__ import annotations

from ppl_rl import envs
from ppl_rl.evaluation import episode_seeds, evaluate_policy, evaluate_skills


def test_expert_on_tabletop_succeeds_and_is_reproducible():
    suite = envs.get_suite("tabletop")
    skill = suite.skill("grasp_cube")
    env = envs.make_env(skill=skill.name, render=False)
    try:
        a = evaluate_policy(envs.make_expert(env, seed=0), env, 4, seed=0, skill=skill.index, progress=False)
        b = evaluate_policy(envs.make_expert(env, seed=0), env, 4, seed=0, skill=skill.index, progress=False)
    finally:
        env.close()
    assert a.success_rate >= 0.75
    assert a.seeds == episode_seeds(0, skill.index, 4)
    assert max(a.episode_lengths) <= skill.horizon
    assert (a.successes, a.episode_lengths) == (b.successes, b.episode_lengths)


def test_evaluate_skills_with_expert_on_two_skills():
    suite = envs.get_suite("tabletop")
    names = [suite.pretrain_skills[0], suite.lifelong_skills[0]]
    out = evaluate_skills(
        lambda name, env: envs.make_expert(env, seed=0),
        {n: suite.skill(n).index for n in names},
        lambda name: envs.make_env(skill=name, render=False),
        n_episodes=3,
        seed=1,
        progress=False,
    )
    assert list(out) == names
    for name in names:
        assert out[name].success_rate >= 2 / 3, (name, out[name].successes)
