"""Tests of the Meta-World suite (ppl_rl.envs.metaworld).

Meta-World is an optional install (``bash scripts/install.sh metaworld,test`` makes
``.venv-metaworld``): the tests that build its envs run there and are skipped where it is not
importable. The config-validation test runs everywhere; where Meta-World is installed it hides
the package for the duration of the test.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from ppl_rl import keys
from ppl_rl.config import ConfigError, load_config
from ppl_rl.envs import get_suite, list_suites, make_env, make_expert, suite_unavailable

TASK = "reach-v3"  # the fastest expert: about 50 steps


@pytest.fixture(scope="module")
def metaworld():
    return pytest.importorskip("metaworld", reason="Meta-World is not installed here "
                                                   "(bash scripts/install.sh metaworld,test installs it)")


@pytest.fixture(scope="module")
def suite(metaworld):
    return get_suite("metaworld")


# --- without Meta-World: the one clear line ------------------------------------------------------
def test_selecting_the_suite_without_metaworld_is_one_config_line(monkeypatch):
    # None in sys.modules makes importlib.util.find_spec (and an import) say "not installed".
    monkeypatch.setitem(sys.modules, "metaworld", None)
    assert "metaworld" in list_suites()
    assert "bash scripts/install.sh metaworld" in suite_unavailable("metaworld")
    with pytest.raises(ConfigError) as err:
        load_config(["profile=smoke", "env.suite=metaworld"])
    msg = str(err.value)
    assert msg.startswith("env.suite=metaworld: Meta-World is not installed")
    assert "bash scripts/install.sh metaworld" in msg and "\n" not in msg
    with pytest.raises(ModuleNotFoundError, match="bash scripts/install.sh metaworld"):
        get_suite("metaworld")


# --- with Meta-World ----------------------------------------------------------------------------
def test_split_instructions_and_bounds(suite):
    from ppl_rl.envs.metaworld import INSTRUCTIONS, STATE_DIM, state_bounds, task_names

    assert len(suite.pretrain_skills) == 4 and len(suite.lifelong_skills) == 5
    split = suite.pretrain_skills + suite.lifelong_skills
    assert suite.skill_names[:9] == split and set(suite.skill_names) == set(task_names())
    assert [suite.skill(n).index for n in suite.skill_names] == list(range(len(suite.skill_names)))
    assert all(n in INSTRUCTIONS for n in split)
    assert suite.skill("drawer-open-v3").instruction == "open the drawer"
    assert suite.skill("pick-out-of-hole-v3").instruction == "pick out of hole"  # made from the name
    assert suite.skill("pick-out-of-hole-v3").stage == "other"
    lo, hi = state_bounds()
    assert lo.shape == hi.shape == (STATE_DIM,) and np.isfinite(lo).all() and (lo < hi).all()


def test_unknown_task_lists_the_valid_ones(suite):
    with pytest.raises(KeyError, match="valid skills are .*'reach-v3'"):
        suite.skill("fly-v3")
    with pytest.raises(KeyError, match="drawer-open-v3"):
        make_env(suite="metaworld", skill="fly-v3")


def test_specs_single_and_batched(suite):
    env = make_env(suite="metaworld", skill=TASK, image_size=32, seed=0)
    try:
        check_env_specs(env)
        td = env.reset()
        assert td.get(keys.IMAGE).shape == (3, 32, 32) and td.get(keys.IMAGE).dtype == torch.uint8
        assert td.get(keys.STATE).shape == (39,) and td.get(keys.STATE).dtype == torch.float32
        assert td[keys.INSTRUCTION] == "reach the goal position"
        assert int(td.get(keys.SKILL_ID)) == suite.skill(TASK).index
        assert not td.get(keys.DONE).any()
    finally:
        env.close()
    batch = make_env(suite="metaworld", skill=TASK, render=False, n_envs=2)
    try:
        check_env_specs(batch)
    finally:
        batch.close()


def _rollout(env, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    """States (and frames, if rendered) of an episode from a reset under fixed actions."""
    tds = [env.reset()]
    for a in actions:
        tds.append(env.step(tds[-1].set(keys.ACTION, a))["next"])
    states = torch.stack([td.get(keys.STATE) for td in tds])
    frames = torch.stack([td.get(keys.IMAGE) for td in tds]) if keys.IMAGE in tds[0].keys(True) else None
    return states, frames


def _episode(env, seed: int, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
    env.set_seed(seed)
    return _rollout(env, actions)


def test_seeded_initial_states_are_reproducible(suite):
    actions = torch.rand(5, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    env = make_env(suite="metaworld", skill="push-v3", image_size=24)
    other = make_env(suite="metaworld", skill="push-v3", render=False)
    batch = make_env(suite="metaworld", skill="push-v3", image_size=24, n_envs=2)
    try:
        states, frames = _episode(env, 3, actions)
        _episode(env, 4, actions)  # another episode in between changes nothing
        again, frames_again = _episode(env, 3, actions)
        assert torch.equal(again, states) and torch.equal(frames_again, frames)
        assert torch.equal(_episode(other, 3, actions)[0], states)  # nor does the env instance
        assert not torch.equal(_episode(env, 4, actions)[0][0], states[0])  # another seed: another state
        # Element i of the batched env seeded with s runs, and renders, the single env's episode of
        # seed s (element 1 is drawn by element 0's renderer).
        batch.set_seeds([4, 3])
        b_states, b_frames = _rollout(batch, actions.unsqueeze(1).expand(-1, 2, -1).contiguous())
        assert torch.equal(b_states[:, 1], states) and torch.equal(b_frames[:, 1], frames)
    finally:
        for e in (env, other, batch):
            e.close()


def test_expert_succeeds_within_the_horizon(suite):
    env = make_env(suite="metaworld", skill=TASK, render=False, seed=0)
    try:
        td = env.rollout(env.skill.horizon, policy=make_expert(env, seed=0), break_when_any_done=True)
        assert bool(td.get(("next", keys.SUCCESS))[-1]) and td.shape[0] < env.skill.horizon
        assert bool(td.get(("next", keys.TERMINATED))[-1]) and not td.get(("next", keys.TRUNCATED)).any()
        assert td.get(keys.EXPERT_ACTION).shape == td.get(keys.ACTION).shape == (td.shape[0], 4)
        assert float(td.get(keys.ACTION).abs().max()) <= 1.0
        lo, hi = (torch.from_numpy(b) for b in suite.state_bounds())  # policy.state_bounds=env
        states = td.get(("next", keys.STATE))
        assert ((states >= lo) & (states <= hi)).all()
    finally:
        env.close()


def test_lighting_presets_reach_the_frames(suite):
    means = {}
    for light in ("warm", "dark"):
        env = make_env(suite="metaworld", skill=TASK, image_size=16, lighting=light, seed=0)
        try:
            means[light] = env.reset().get(keys.IMAGE).float().mean()
        finally:
            env.close()
    assert means["dark"] < 0.5 * means["warm"]
