"""Tests of the embedded tabletop skill suite (ppl_rl.envs)."""

from __future__ import annotations

import functools

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from ppl_rl import keys
from ppl_rl.envs import (
    get_suite,
    list_suites,
    make_env,
    make_expert,
    valid_lighting,
)
from ppl_rl.envs.sim import STATE_DIM

SUITE = get_suite("tabletop")
SKILLS = SUITE.skill_names


# --- registry ----------------------------------------------------------------------------------
def test_registry_split_and_indices():
    assert "tabletop" in list_suites()
    assert len(SUITE.pretrain_skills) == 4 and len(SUITE.lifelong_skills) == 5
    assert SUITE.pretrain_skills + SUITE.lifelong_skills == SKILLS
    assert [SUITE.skill(n).index for n in SKILLS] == list(range(len(SKILLS)))
    assert len({SUITE.skill(n).instruction for n in SKILLS}) == len(SKILLS)
    assert SUITE.skill("grasp_cube").instruction == "grasp the cube"


def test_unknown_names_list_valid_ones():
    with pytest.raises(KeyError, match="tabletop"):
        get_suite("nope")
    with pytest.raises(KeyError, match="grasp_cube"):
        SUITE.skill("fly")
    with pytest.raises(KeyError, match="press_button"):
        make_env(skill="fly", render=False)
    with pytest.raises(ValueError, match="warm->cold->dark"):
        make_env(lighting="sunny", render=False)


# --- specs ------------------------------------------------------------------------------------
@pytest.mark.parametrize("skill", SKILLS)
def test_check_env_specs(skill):
    env = make_env(skill=skill, image_size=16, seed=0)
    check_env_specs(env, seed=0)
    td = env.reset()
    assert td[keys.IMAGE].shape == (3, 16, 16) and td[keys.IMAGE].dtype == torch.uint8
    assert td[keys.STATE].shape == (STATE_DIM,) and td[keys.STATE].dtype == torch.float32
    assert td[keys.INSTRUCTION] == SUITE.skill(skill).instruction
    assert td[keys.SKILL_ID].item() == SUITE.skill(skill).index
    assert env.state_dim == STATE_DIM and env.action_dim == 4
    env.close()


def test_no_image_when_render_false():
    env = make_env(skill="grasp_cube", render=False)
    td = env.reset()
    assert keys.IMAGE not in td.keys(True)
    assert keys.IMAGE not in env.observation_spec.keys(True)
    check_env_specs(env)


def test_state_layout_matches_sim():
    env = make_env(skill="close_drawer", render=False, seed=3)
    s = env.reset()[keys.STATE]
    sim = env.sim
    torch.testing.assert_close(s[0:3], torch.tensor(sim.tcp(), dtype=torch.float32))
    torch.testing.assert_close(s[9:12], torch.tensor(sim.obj_pos("mug"), dtype=torch.float32))
    torch.testing.assert_close(s[24:27], torch.tensor(sim.obj_pos("pot"), dtype=torch.float32))
    assert s[29].item() == pytest.approx(sim.drawer_opening(), abs=1e-6) and s[29] > 0.05
    assert s[3].item() == pytest.approx(0.1, abs=2e-3)  # fingers open at reset
    yaw_sc = s[4:29].reshape(5, 5)[:, 3:]
    torch.testing.assert_close(yaw_sc.pow(2).sum(-1), torch.ones(5))


# --- experts ----------------------------------------------------------------------------------
@pytest.mark.parametrize("skill", SKILLS)
def test_expert_succeeds(skill):
    env = make_env(skill=skill, render=False, seed=123)
    expert = make_expert(env, seed=7)
    for _ in range(3):
        td = env.rollout(env.skill.horizon, policy=expert, break_when_any_done=True)
        assert td["next", keys.SUCCESS][-1].item(), f"{skill}: expert failed"
        assert td["next", keys.TERMINATED][-1].item() and td["next", keys.REWARD][-1].item() == 1.0
        assert not td["next", keys.SUCCESS][:-1].any()


def test_expert_through_transformed_env():
    from torchrl.envs import InitTracker, StepCounter, TransformedEnv

    env = TransformedEnv(make_env(skill="press_button", render=False, seed=0), StepCounter())
    env.append_transform(InitTracker())
    td = env.rollout(env.base_env.skill.horizon, policy=make_expert(env, seed=0))
    assert td["next", keys.SUCCESS][-1].item()
    with pytest.raises(TypeError, match="SkillEnv"):
        make_expert(object())


def test_random_policy_does_not_succeed_and_truncates():
    env = make_env(skill="open_drawer", render=False, seed=0)
    td = env.rollout(1000, break_when_any_done=True)
    assert td.shape[0] == env.skill.horizon
    assert td["next", keys.TRUNCATED][-1].item() and not td["next", keys.TERMINATED].any()


# --- determinism ------------------------------------------------------------------------------
def _expert_rollout(seed: int, steps: int = 30):
    env = make_env(skill="place_mug_on_plate", image_size=16, seed=seed)
    return env.rollout(steps, policy=make_expert(env, seed=seed))


def test_seeded_determinism():
    a, b, c = _expert_rollout(5), _expert_rollout(5), _expert_rollout(6)
    for key in (keys.ACTION, ("next", *keys.STATE), ("next", *keys.IMAGE)):
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a[keys.ACTION], c[keys.ACTION])
    assert not torch.equal(a[keys.STATE][0], c[keys.STATE][0])


def test_reseeding_replays_and_resets_vary():
    env = make_env(skill="grasp_cube", render=False, seed=1)
    first = env.reset()[keys.STATE]
    second = env.reset()[keys.STATE]
    assert not torch.equal(first, second)
    env.set_seed(1)
    assert torch.equal(env.reset()[keys.STATE], first)


def test_expert_replans_every_reset():
    env = make_env(skill="grasp_cube", render=False, seed=0)
    expert = make_expert(env, seed=0)
    td1 = env.rollout(5, policy=expert)
    td2 = env.rollout(5, policy=expert)
    assert not torch.equal(td1[keys.ACTION], td2[keys.ACTION])


# --- bad inputs -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "action", [torch.zeros(3), torch.zeros(1, 4), torch.zeros(4, dtype=torch.float64)]
)
def test_bad_action_rejected(action):
    env = make_env(skill="grasp_cube", render=False)
    td = env.reset()
    td.set(keys.ACTION, action)
    with pytest.raises(ValueError, match=r"expects 'action'.*\(4,\)"):
        env.step(td)


def test_bad_image_size():
    with pytest.raises(ValueError, match="image_size"):
        make_env(image_size=0)


# --- lighting ---------------------------------------------------------------------------------
def test_lighting_presets_change_image():
    means = {}
    for light in ("warm", "cold", "dark"):
        env = make_env(skill="grasp_cube", image_size=16, lighting=light, seed=0)
        img = env.reset()[keys.IMAGE].float()
        means[light] = img.mean(dim=(1, 2))
        env.close()
    assert means["dark"].sum() < 0.6 * means["warm"].sum()
    # warm is redder than cold relative to blue.
    assert means["warm"][0] / means["warm"][2] > means["cold"][0] / means["cold"][2]


def test_lighting_schedule_changes_within_episode():
    assert set(valid_lighting()) >= {"warm", "cold", "dark", "warm->cold", "warm->cold->dark"}
    env = make_env(skill="press_button", image_size=16, lighting="warm->cold->dark", seed=0)
    td = env.rollout(env.skill.horizon, break_when_any_done=False)
    first = td[keys.IMAGE][0].float().mean()
    last = td[("next", *keys.IMAGE)][-1].float().mean()
    assert last < 0.6 * first
    static = make_env(skill="press_button", image_size=16, lighting="warm", seed=0)
    td_s = static.rollout(3, break_when_any_done=False)
    assert torch.equal(td_s[keys.IMAGE][0], td[keys.IMAGE][0])


# --- TorchRL integration ----------------------------------------------------------------------
def test_collector_random_policy():
    from torchrl.collectors import Collector

    env = make_env(skill="grasp_cube", image_size=16, seed=0)
    collector = Collector(env, policy=None, frames_per_batch=8, total_frames=16)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    assert batches[0][("next", *keys.IMAGE)].shape == (8, 3, 16, 16)
    assert batches[0][keys.ACTION].abs().max() <= 1.0


def test_collector_expert_policy_replans_on_auto_reset():
    from torchrl.collectors import Collector

    env = make_env(skill="grasp_cube", render=False, seed=0)
    collector = Collector(env, policy=make_expert(env, seed=0), frames_per_batch=120, total_frames=120)
    batch = next(iter(collector))
    collector.shutdown()
    # Episodes last about 40 steps: several complete, each one a success.
    n_done = batch["next", keys.DONE].sum().item()
    assert n_done >= 2 and batch["next", keys.SUCCESS].sum().item() == n_done


@pytest.mark.slow
def test_parallel_env_two_workers():
    from torchrl.envs import ParallelEnv

    penv = ParallelEnv(2, functools.partial(make_env, skill="press_button", render=False, seed=0))
    try:
        td = penv.rollout(3)
        assert td.shape == (2, 3)
        assert td[("next", *keys.STATE)].shape == (2, 3, STATE_DIM)
    finally:
        penv.close()


@pytest.mark.parametrize("skill", ["place_cube_on_plate", "press_button", "open_drawer"])
def test_expert_states_lie_within_the_state_bounds(skill):
    from ppl_rl.envs import get_suite, make_expert

    lo, hi = get_suite("tabletop").state_bounds()
    assert lo.shape == hi.shape == (31,) and (hi > lo).all()  # no dimension is constant
    env = make_env(skill=skill, render=False, seed=3)
    td = env.rollout(env.skill.horizon, policy=make_expert(env, seed=3))
    states = td["next", "observation", "state"].numpy()
    from ppl_rl.envs.scene import _has_sleep

    # Without island sleeping (MuJoCo < 3.4: the Meta-World install) a resting object is simulated
    # at every step and sinks up to 8 mm into the table (measured: the plate, under 3.3.0).
    below = 1e-6 if _has_sleep() else 0.01
    assert (states >= lo - below).all() and (states <= hi + 1e-6).all()
