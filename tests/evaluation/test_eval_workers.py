"""An evaluation spread over worker processes gives every episode its one-process result, bit for bit."""

from __future__ import annotations

import functools
import os
import pickle
import threading
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from tensordict import NonTensorData, TensorDict

from ppl_rl import keys
from ppl_rl.builders import make_policy_env, make_text_encoder
from ppl_rl.config import ConfigError, load_config
from ppl_rl.envs import get_suite
from ppl_rl.evaluation import (
    EvalWorkers,
    UnpicklablePolicyError,
    evaluate_policy,
    evaluate_policy_parallel,
    portable_policy,
    split_episodes,
)
from ppl_rl.lifelong.evaluator import StageEvaluator
from ppl_rl.lifelong.strategies import initial_strategy
from ppl_rl.modules.text import FrozenTextTable, TextEmbedding

SKILL = "press_button"
SUITE = get_suite("tabletop")
INSTRUCTION = SUITE.skill(SKILL).instruction
SID = SUITE.skill(SKILL).index


@pytest.fixture(scope="module")
def ppl():
    """The smoke profile's PPL policy (initial weights; its text-flow query reads rendered flow)."""
    cfg = load_config(["profile=smoke", "method=ppl"])
    torch.manual_seed(0)
    text = make_text_encoder(cfg)
    strategy = initial_strategy(cfg, text.embed_dim, {SKILL: SID}, state_dim=31, action_dim=4)
    return SimpleNamespace(cfg=cfg, text=text, strategy=strategy,
                           policy=lambda: strategy.eval_policy(text, SKILL, SID, mode="scoped"))


@pytest.fixture(scope="module")
def pool():
    with EvalWorkers(3) as workers:
        yield workers


def test_split_episodes_is_contiguous_and_even():
    assert split_episodes(7, 2) == [range(0, 4), range(4, 7)]
    assert split_episodes(7, 3) == [range(0, 3), range(3, 5), range(5, 7)]
    assert split_episodes(2, 3) == [range(0, 1), range(1, 2)]  # no empty part


def test_the_text_table_gives_the_encoders_bits(ppl):
    policy = ppl.policy()
    light = portable_policy(policy, [INSTRUCTION])
    assert isinstance(light.module[0], FrozenTextTable) and light.module[1] is policy.module[1]
    assert isinstance(policy.module[0], TextEmbedding)  # the original keeps its encoder
    # One string for the whole batch (as the env writes it), and a stack of strings.
    shared = TensorDict({keys.INSTRUCTION: NonTensorData(INSTRUCTION, batch_size=[3])}, [3])
    listed = TensorDict({keys.INSTRUCTION: [INSTRUCTION] * 2}, [2])
    for td in (shared, listed):
        want = ppl.text(td.clone())[keys.TEXT_EMBEDDING]
        got = light.module[0](td.clone())[keys.TEXT_EMBEDDING]
        assert got.dtype == want.dtype and torch.equal(got, want)
    with pytest.raises(KeyError, match="not in the table"):
        light.module[0](TensorDict({keys.INSTRUCTION: "open the drawer"}, []))
    # The actor's pickle, not the transformer's: the table adds a few hundred bytes.
    assert len(pickle.dumps(light)) < len(pickle.dumps(policy.module[1])) + 2000
    with pytest.raises(ValueError, match="instructions="):
        portable_policy(policy, None)


def test_episodes_do_not_depend_on_the_worker_count(ppl, pool, tmp_path):
    # 7 episodes, at most 3 simulators per env: several rounds, padded last rounds, uneven parts.
    env = make_policy_env(ppl.cfg, SKILL, with_flow=True, n_envs=3)
    try:
        one = evaluate_policy(ppl.policy(), env, 7, seed=5, skill=SID, progress=False,
                              video_dir=tmp_path / "one", n_video=4)
    finally:
        env.close()
    assert len(set(one.action_digests)) == 7  # the episodes differ from each other
    env_fn = functools.partial(make_policy_env, ppl.cfg, SKILL, with_flow=True)
    for parts in (2, 3):  # [4, 3] and [3, 2, 2] episodes; with 3 parts the videos span two
        res = evaluate_policy_parallel(ppl.policy(), env_fn, 7, seed=5, skill=SID, workers=pool, parts=parts,
                                       n_envs=3, instructions=[INSTRUCTION], progress=False,
                                       video_dir=tmp_path / str(parts), n_video=4)
        assert res.seeds == one.seeds
        assert res.successes == one.successes
        assert res.episode_lengths == one.episode_lengths
        assert res.action_digests == one.action_digests, f"parts={parts}"
        assert (res.n, res.success_rate, res.ci_low, res.ci_high) == (one.n, one.success_rate, one.ci_low,
                                                                      one.ci_high)
        assert [Path(v).name for v in res.videos] == [Path(v).name for v in one.videos]
        assert all(Path(v).is_file() for v in res.videos)
    # The same processes served both evaluations, with their settings.
    pids = {info["pid"] for info in pool.info}
    assert len(pids) == 3 and pool.submit(os.getpid).result() in pids
    assert {(info["threads"], info["MUJOCO_GL"], info["HF_HUB_OFFLINE"]) for info in pool.info} == {
        (pool.threads, pool.environ["MUJOCO_GL"], "1")}


def _evaluator(ppl, workers: int) -> StageEvaluator:
    cfg = load_config(["profile=smoke", "method=ppl", "eval.episodes=5", "eval.n_envs=2",
                       f"eval.workers={workers}"])
    env = make_policy_env(cfg, SKILL, with_flow=True, n_envs=2)
    try:
        probe = ppl.text(env.reset())  # fixed windows for the entry's action digest
    finally:
        env.close()
    data = SimpleNamespace(text=ppl.text, skill_ids={SKILL: SID}, with_flow=True,
                           probe=lambda skill: probe.clone())
    return StageEvaluator(cfg, ppl.strategy, data, SUITE, Path("unused"), progress=False)


def test_the_evaluator_with_two_workers_gives_the_same_entry(ppl):
    def strip(entry):
        return {k: v for k, v in entry.items() if k != "wall_time_s"}

    one = _evaluator(ppl, 1).entry(SKILL, "scoped", tag="pretrain")
    ev = _evaluator(ppl, 2)
    try:
        two = ev.entry(SKILL, "scoped", tag="pretrain")
        assert ev._workers.started and len(ev._workers.info) == 2
    finally:
        ev.close()
    assert ev._workers is None
    assert strip(two) == strip(one)


def test_zero_workers_is_a_config_error():
    with pytest.raises(ConfigError) as err:
        load_config(["profile=smoke", "eval.workers=0"])
    assert str(err.value) == "eval.workers=0: must be an integer >= 1"


def test_an_unpicklable_policy_is_named_and_nothing_starts(ppl):
    policy = ppl.policy()
    policy.module[1].lock = threading.Lock()  # on this policy's own actor, not on the shared backbone
    workers = EvalWorkers(2)
    env_fn = functools.partial(make_policy_env, ppl.cfg, SKILL, with_flow=True)
    with pytest.raises(UnpicklablePolicyError, match=r"policy\.module\.1\.lock \(lock; .*eval\.workers=1"):
        evaluate_policy_parallel(policy, env_fn, 4, seed=0, workers=workers, instructions=[INSTRUCTION])
    assert not workers.started


def test_a_failing_part_raises_here_and_the_pool_goes_on(ppl, pool):
    env_fn = functools.partial(make_policy_env, ppl.cfg, "no_such_skill", with_flow=True)
    with pytest.raises((KeyError, ValueError), match="no_such_skill"):
        evaluate_policy_parallel(ppl.policy(), env_fn, 3, seed=0, workers=pool, instructions=[INSTRUCTION],
                                 progress=False)
    assert pool.started and pool.submit(os.getpid).result() in {info["pid"] for info in pool.info}
