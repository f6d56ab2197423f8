"""SkillBatchEnv over the tabletop suite: N simulators in one env, element for element the single env."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from ppl_rl import keys
from ppl_rl.envs import make_env


def test_specs():
    check_env_specs(make_env(skill="press_button", image_size=16, n_envs=3))


def test_elements_match_single_envs():
    seeds = [5, 17, 99]
    batch = make_env(skill="grasp_cube", image_size=16, n_envs=3)
    batch.set_seeds(seeds)
    singles = [make_env(skill="grasp_cube", image_size=16, seed=s) for s in seeds]
    td = batch.reset()
    tds = [env.reset() for env in singles]
    gen = torch.Generator().manual_seed(0)
    for _ in range(6):
        for i, one in enumerate(tds):
            assert torch.equal(td[keys.STATE][i], one[keys.STATE])
            assert torch.equal(td[keys.IMAGE][i], one[keys.IMAGE])
        action = torch.rand(3, 4, generator=gen) * 2 - 1
        td.set(keys.ACTION, action)
        td = batch.step(td)["next"]
        tds = [env.step(one.set(keys.ACTION, action[i].clone()))["next"] for i, (env, one) in
               enumerate(zip(singles, tds))]


def test_partial_steps_keep_finished_elements():
    batch = make_env(skill="grasp_cube", image_size=16, render=False, n_envs=2)
    td = batch.reset()
    before = td[keys.STATE].clone()
    td.set(keys.ACTION, torch.ones(2, 4))
    td.set("_step", torch.tensor([True, False]))
    out = batch.step(td)["next"]
    assert not torch.equal(out[keys.STATE][0], before[0])
    assert torch.equal(out[keys.STATE][1], before[1])


def test_rollout_until_all_done():
    batch = make_env(skill="grasp_cube", render=False, n_envs=2)
    td = batch.rollout(500, break_when_any_done=False, break_when_all_done=True)
    assert td.shape[1] == batch.skill.horizon
    assert td["next", keys.DONE].any(1).all()


def test_bad_inputs():
    with pytest.raises(ValueError, match="n_envs"):
        make_env(skill="grasp_cube", n_envs=0)
    batch = make_env(skill="grasp_cube", render=False, n_envs=2)
    with pytest.raises(ValueError, match="2 seeds"):
        batch.set_seeds([1, 2, 3])
    td = batch.reset().set(keys.ACTION, torch.zeros(2, 3))
    with pytest.raises(ValueError, match="expects 'action' float32 of shape"):
        batch.step(td)


@pytest.mark.parametrize("n_envs", [None, 2])
def test_render_schedule_renders_the_frames_read_and_repeats_the_last_elsewhere(n_envs):
    from ppl_rl.envs.base import renders_at

    assert [t for t in range(18) if renders_at((8, 2), t)] == [0, 7, 8, 15, 16]
    assert all(renders_at(None, t) for t in range(5)) and all(renders_at((4, 4), t) for t in range(9))
    full = make_env(skill="grasp_cube", image_size=16, n_envs=n_envs, seed=3)
    lazy = make_env(skill="grasp_cube", image_size=16, n_envs=n_envs, seed=3, render_schedule=(8, 2))
    a, b = full.reset(), lazy.reset()
    gen = torch.Generator().manual_seed(0)
    last = b[keys.IMAGE].clone()
    for t in range(1, 18):
        action = torch.rand(*full.batch_size, 4, generator=gen) * 2 - 1
        a = full.step(a.set(keys.ACTION, action))["next"]
        b = lazy.step(b.set(keys.ACTION, action.clone()))["next"]
        assert torch.equal(a[keys.STATE], b[keys.STATE])
        if renders_at((8, 2), t):
            assert torch.equal(a[keys.IMAGE], b[keys.IMAGE]), t
            last = b[keys.IMAGE].clone()
        else:
            assert torch.equal(b[keys.IMAGE], last), t
            assert not torch.equal(a[keys.IMAGE], last), t  # the scene did move: a frame was skipped


def test_render_schedule_bad_values():
    for bad, match in (((8, 0), "1 <= window <= period"), ((2, 3), "1 <= window"), ("ab", "period, window")):
        with pytest.raises(ValueError, match=match):
            make_env(skill="grasp_cube", image_size=16, render_schedule=bad)
