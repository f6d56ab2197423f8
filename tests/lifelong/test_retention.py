"""Old skills act exactly as when they were learned: re-run in fresh envs, without the cache.

The stage loop reuses the evaluation of a policy whose fingerprint is unchanged (``reused_from``),
so a finished run's zero BWT for scoped PPL and LoRA may only say that the fingerprints agree.
Here the policy of a finished fast run (``conftest.FAST``) is rebuilt as it stands after its last
stage (:meth:`~ppl_rl.lifelong.loop.LifelongExperiment.restore`) and every learned skill is
evaluated again through :func:`ppl_rl.evaluation.evaluate_policy`, in a fresh env, exactly as
:meth:`~ppl_rl.lifelong.evaluator.StageEvaluator.evaluate` does (same env settings, seeds,
episodes), but with no fingerprint cache: its per-episode successes and executed-action digests
must be those recorded when the skill was learned (its pre-training entry, or its stage's kept
FWT checkpoint).
"""

from __future__ import annotations

import pytest

from ppl_rl.builders import make_policy_env
from ppl_rl.evaluation import evaluate_policy
from ppl_rl.lifelong.loop import LifelongExperiment
from ppl_rl.lifelong.strategies import strategy_class
from ppl_rl.results import entries_when_learned

pytestmark = pytest.mark.slow


def _evaluate_afresh(exp: LifelongExperiment, strategy, skill: str, mode: str) -> dict:
    """``StageEvaluator.evaluate`` without the cache: a new policy and env, the loop's settings."""
    cfg = exp.cfg
    sid = exp.skill_ids[skill]
    n = cfg.eval.episodes
    policy = strategy.eval_policy(exp.text, skill, sid, mode=mode, seed=None)
    env = make_policy_env(cfg, skill, with_flow=strategy_class(cfg.method).reads_flow(cfg), render=False,
                          n_envs=min(cfg.eval.n_envs, n))
    try:
        return evaluate_policy(policy, env, n, seed=cfg.eval.seed, skill=sid, progress=False).to_dict()
    finally:
        env.close()


def _restored(fast, method: str):
    run_dir, results = fast.run(method)
    exp = LifelongExperiment(fast.config(method, run_dir), progress=False)
    strategy, learned = exp.restore()
    assert learned == results["skills"]["pretrain"] + results["skills"]["lifelong"]
    return exp, strategy, results


@pytest.mark.parametrize(("method", "mode"), [("ppl", "scoped"), ("lora", "open"), ("ppl_delta", "scoped"),
                                            ("ppl_prefix", "scoped")])
def test_old_skills_replay_exactly_after_the_last_stage(fast, method, mode):
    # ppl: the default, whose new components carry self-attention weight deltas, each stage's a
    # fixed mean of its components' (prompt.delta_mix=mean); ppl_delta: the deltas mixed by the
    # components' weights (alpha); ppl_prefix: no deltas (prompt.delta_rank=0).
    exp, strategy, results = _restored(fast, method)
    if method in ("ppl", "ppl_delta"):  # the deltas were trained: the old lifelong skill's is not zero
        assert strategy.pool.delta_chunks == [1, 2] and strategy.pool.DB["1"].abs().sum() > 0
        assert strategy.pool.delta_mix == ("alpha" if method == "ppl_delta" else "mean")
    elif method == "ppl_prefix":
        assert strategy.pool.delta_rank == 0 and strategy.pool.delta_chunks == []
    assert mode == strategy.learn_mode
    learned = entries_when_learned(results)
    last = results["skills"]["lifelong"][-1]
    successes = []
    for skill, then in learned.items():
        now = _evaluate_afresh(exp, strategy, skill, mode)
        assert now["seeds"] == then["seeds"], skill
        assert now["action_digests"] == then["action_digests"], skill
        assert now["successes"] == then["successes"], skill
        if skill != last:
            successes += now["successes"]
    # Not vacuous: old skills (learned before the last stage) succeed on some episodes.
    assert any(successes), successes


def test_ppl_open_mode_is_not_kept(fast):
    # In open mode an old skill's prompt sums every component, the later ones included: its
    # policy is another function, and nothing promises the same actions.
    exp, strategy, results = _restored(fast, "ppl")
    learned = entries_when_learned(results)
    old = results["skills"]["pretrain"] + results["skills"]["lifelong"][:-1]
    for skill in old:
        assert strategy.fingerprint(skill, exp.skill_ids[skill], "open") != learned[skill]["fingerprint"], skill
    now = {skill: _evaluate_afresh(exp, strategy, skill, "open") for skill in old}
    if all(now[sk]["action_digests"] == learned[sk]["action_digests"] for sk in old):
        pytest.skip("open mode happened to act as the learned policies on every episode")
