"""Tests of the LIBERO suites (ppl_rl.envs.libero).

LIBERO is an optional install (``bash scripts/install.sh libero,test`` makes ``.venv-libero``):
the tests that build its envs run there and are skipped where it is not importable. The
config-validation tests run everywhere; where LIBERO is installed they hide it for the test.
"""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import torch

from ppl_rl import keys
from ppl_rl.config import ConfigError, load_config
from ppl_rl.envs import get_suite, list_suites, make_env, suite_unavailable
from ppl_rl.evaluation.evaluate import FIXED_STATES_SEED, episode_seeds

TASK = "turn_on_the_stove"


@pytest.fixture(scope="module")
def libero():
    return pytest.importorskip("libero.libero", reason="LIBERO is not installed here "
                                                       "(bash scripts/install.sh libero,test installs it)")


@pytest.fixture(scope="module")
def suite(libero):
    return get_suite("libero_goal")


@pytest.fixture(scope="module")
def env(libero, suite):
    e = make_env(suite="libero_goal", skill=TASK, render=True, image_size=32, seed=0)
    yield e
    e.close()


# --- without LIBERO: the one clear line ----------------------------------------------------------
def test_selecting_libero_without_it_is_one_config_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "libero", None)
    assert {"libero_goal", "libero_object", "libero_spatial", "libero_10"} <= set(list_suites())
    assert "bash scripts/install.sh libero" in suite_unavailable("libero_goal")
    with pytest.raises(ConfigError) as err:
        load_config(["profile=smoke", "env.suite=libero"])  # resolved to env.libero_suite
    msg = str(err.value)
    assert msg.startswith("env.suite=libero_goal: LIBERO is not installed")
    assert "bash scripts/install.sh libero" in msg and "\n" not in msg
    with pytest.raises(ConfigError, match=r"^env.libero_suite=libero_90: unknown LIBERO benchmark; valid: "):
        load_config(["profile=smoke", "env.suite=libero", "env.libero_suite=libero_90"])


def test_fixed_states_seed_gives_the_states_in_order():
    assert episode_seeds(FIXED_STATES_SEED, 3, 5) == [0, 1, 2, 3, 4]
    assert min(episode_seeds(0, 3, 50)) >= 50  # hashed seeds: sampled states, not the fixed ones (p ~ 1e-8)


# --- with LIBERO ---------------------------------------------------------------------------------
def test_tasks_are_libero_goals_tasks_with_its_language_and_horizon(suite):
    from ppl_rl.envs.libero import ACTION_DIM, HORIZON, N_FIXED_STATES

    assert len(suite.skill_names) == 10 and suite.action_dim == ACTION_DIM == 7
    assert suite.fixed_initial_states == N_FIXED_STATES == 50
    assert suite.skill("open_the_middle_drawer_of_the_cabinet").instruction == "open the middle drawer of the cabinet"
    assert suite.skill(TASK).instruction == "turn on the stove"
    assert {suite.skill(n).horizon for n in suite.skill_names} == {HORIZON}
    assert suite.proprio_dims == tuple(range(8))
    # The default split: the tasks with a scripted expert, each in LIBERO's task order.
    from ppl_rl.envs.libero import LIBERO_GOAL_SPLIT
    from ppl_rl.envs.libero_expert import SCRIPTS

    assert (suite.pretrain_skills, suite.lifelong_skills) == tuple(LIBERO_GOAL_SPLIT)
    assert set(suite.pretrain_skills + suite.lifelong_skills) <= set(SCRIPTS)
    assert [suite.skill(n).stage for n in suite.skill_names].count("other") == 5
    assert [suite.skill(n).index for n in suite.skill_names] == list(range(10))


def test_seed_s_below_50_is_libero_fixed_state_s(env):
    from libero.libero import benchmark

    bench = benchmark.get_benchmark_dict()["libero_goal"]()
    fixed = bench.get_task_init_states(env.task_index)
    td = env.reset()
    state = td[keys.STATE]
    assert state.shape == (env.state_dim,) and env.state_dim == 8 + 7 * 4 + len(env._joints)
    # The sim started from fixed state 0, then settled 5 no-op steps: the objects stand where
    # fixed state 0 puts them on the table (LIBERO's states hold them a few cm above it, and they drop).
    sim = env.libero.env.sim
    probe = make_env(suite="libero_goal", skill=TASK, render=False, seed=0)
    try:
        probe.libero.set_init_state(fixed[0])
        placed = np.stack([probe.libero.env.sim.data.body_xpos[b] for b in probe._body_ids])
    finally:
        probe.close()
    settled = np.stack([sim.data.body_xpos[b] for b in env._body_ids])
    assert np.abs(settled[:, :2] - placed[:, :2]).max() < 0.005
    # Episode e after set_seed(0) is fixed state e; the same seed replays the same states.
    env.set_seed(0)
    a = [env.reset()[keys.STATE].clone() for _ in range(2)]
    env.set_seed(0)
    b = [env.reset()[keys.STATE].clone() for _ in range(2)]
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1]) and not torch.equal(a[0], a[1])
    # A seed >= 50 samples a state from LIBERO's own placement (seeded: the same twice).
    env.set_seed(1234)
    c = env.reset()[keys.STATE].clone()
    env.set_seed(1234)
    assert torch.equal(env.reset()[keys.STATE], c) and not torch.equal(c, a[0])


def test_a_closed_envs_simulator_is_reused_and_replays_the_same_episode(libero):
    actions = torch.from_numpy(np.random.default_rng(0).uniform(-1, 1, (4, 7)).astype(np.float32))

    def episode(e):
        td = e.reset()
        states = [td[keys.STATE].clone()]
        for a in actions:
            td = e.step(td.set("action", a))["next"]
            states.append(td[keys.STATE].clone())
        return torch.stack(states)

    a = make_env(suite="libero_goal", skill=TASK, render=False, seed=3)
    sim, first = a.libero, episode(a)
    a.close()
    b = make_env(suite="libero_goal", skill=TASK, render=False, seed=3)
    try:
        assert b.libero is sim  # no new build
        assert torch.equal(episode(b), first)
    finally:
        b.close()


def test_step_takes_the_7d_action_and_reports_libero_success(env):
    env.set_seed(0)
    td = env.reset()
    assert td[keys.IMAGE].shape == (3, 32, 32) and td[keys.IMAGE].dtype == torch.uint8
    assert not bool(td[keys.SUCCESS])
    td["action"] = torch.zeros(7)
    out = env.step(td)["next"]
    assert out[keys.STATE].shape == (env.state_dim,) and not bool(out[keys.SUCCESS])
    assert bool(out[keys.SUCCESS]) == bool(env.libero.check_success())
    with pytest.raises(ValueError, match=r"shape=\(7,\)"):
        env.step(td.set("action", torch.zeros(4)))


def test_a_run_on_demos_of_another_action_layout_stops_at_start(tmp_path, libero):
    # Demos of the tabletop's layout (4-D actions) under a LIBERO task's name, pointed at a LIBERO run.
    from tensordict import TensorDict

    from ppl_rl.data.storage import DemoWriter, skill_dir
    from ppl_rl.preflight import check_demos

    cfg = load_config(["profile=smoke", "text_encoder=tiny-clip", "env.suite=libero", f"data.root={tmp_path}",
                       f"data.pretrain_skills=[{TASK}]", "data.lifelong_skills=[put_the_bowl_on_the_plate]",
                       "policy.state=proprio", "method=sequential"])
    assert cfg.env.suite == "libero_goal"  # stored resolved
    with DemoWriter(skill_dir(tmp_path, "libero_goal", TASK), capacity=5 * cfg.data.pretrain_episodes) as w:
        for _ in range(cfg.data.pretrain_episodes):
            w.add_episode(TensorDict({keys.STATE: torch.zeros(5, 8), keys.ACTION: torch.zeros(5, 4)}, [5]),
                          skill_id=0)
        w.finalize({"skill": TASK})
    with pytest.raises(ConfigError, match=r"holds actions \[4\] per step, the libero_goal env takes \[7\]"):
        check_demos(cfg)
    with pytest.raises(ConfigError, match=r"^policy.state_bounds=data_or_env: suite 'libero_goal' gives no state ranges"):
        load_config(["profile=smoke", "env.suite=libero", "policy.state_bounds=data_or_env"])


def test_collecting_demos_on_libero_is_refused_in_one_line(tmp_path, libero, capsys, recipe_main):
    from ppl_rl.cli import run_cli

    with pytest.raises(SystemExit) as exit_:
        run_cli(recipe_main("collect_demos"), ["suite=libero_goal", f"skills=[{TASK}]", "episodes=2", f"out={tmp_path}"])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1 and "has no scripted expert" in err
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
@pytest.mark.parametrize("task", ["put_the_bowl_on_the_plate", "put_the_cream_cheese_in_the_bowl"])
def test_scripted_experts_succeed_from_libero_fixed_states(libero, task):
    # Two of LIBERO's fixed initial states, with the experts' action noise; the full figures (50
    # states per task) are check_experts' (README).
    from ppl_rl.envs import make_expert

    env = make_env(suite="libero_goal", skill=task, render=False, seed=0)
    try:
        expert = make_expert(env, seed=0, noise=0.1)
        for _ in range(2):
            td = env.rollout(300, policy=expert, break_when_any_done=True)
            assert bool(td["next", keys.SUCCESS].any()), task
            assert td[keys.EXPERT_ACTION].shape[-1] == 7 and (td[keys.ACTION].abs() <= 1).all()
    finally:
        env.close()


@pytest.mark.slow
def test_collect_demos_writes_a_libero_demo_folder(tmp_path, libero):
    from ppl_rl.data import collect_demos
    from ppl_rl.data.dataset import DemoDataset

    summary = collect_demos("libero_goal", ["put_the_cream_cheese_in_the_bowl"], episodes=1, image_size=32,
                            seed=0, out=tmp_path, progress=False)
    assert summary["put_the_cream_cheese_in_the_bowl"].n_episodes == 1
    ds = DemoDataset(tmp_path, "put_the_cream_cheese_in_the_bowl", suite="libero_goal", with_flow=True)
    assert ds.action_dim == 7 and ds.state_dim == 8 + 7 * 4 + 4


def test_the_entity_layout_is_every_libero_goal_tasks_state(libero, suite):
    # policy.state_encoder=entity (the default where a suite names its entities) reads
    # LIBERO_GOAL_ENTITIES: the proprioception, each object's 7 numbers, each fixture joint.
    from ppl_rl.envs.entities import LIBERO_GOAL_ENTITIES, state_entities
    from ppl_rl.envs.libero import PROPRIO_DIM

    assert state_entities("libero_goal") == LIBERO_GOAL_ENTITIES
    for spec in suite.skills:
        e = make_env(suite="libero_goal", skill=spec.name, render=False)
        try:
            objects, joints = e._objects, e._joints
            sizes = [PROPRIO_DIM, *[7] * len(objects), *[1] * len(joints)]
            assert [len(x) for x in LIBERO_GOAL_ENTITIES] == sizes, spec.name
            assert [i for x in LIBERO_GOAL_ENTITIES for i in x] == list(range(e.state_dim)), spec.name
            assert objects == ["akita_black_bowl_1", "cream_cheese_1", "wine_bottle_1", "plate_1"], spec.name
        finally:
            e.close()
    cfg = load_config(["env.suite=libero", "policy.state_bounds=data"])
    assert cfg.policy.state_encoder == "entity"


def test_tasks_without_a_script_have_no_expert(libero, suite):
    from ppl_rl.envs import make_expert, suite_entry

    assert not suite_entry("libero_goal").has_expert(TASK)
    assert not suite_entry("libero_goal").has_expert("push_the_plate_to_the_front_of_the_stove")  # measured 0 of 4
    assert not suite_entry("libero_10").has_expert("put_the_bowl_on_the_plate")  # another scene
    env = make_env(suite="libero_goal", skill=TASK, render=False, seed=0)
    try:
        with pytest.raises(NotImplementedError, match="no scripted expert for LIBERO's 'turn_on_the_stove'"):
            make_expert(env)
    finally:
        env.close()


# --- LIBERO's files and the env agree ------------------------------------------------------------
def _write_libero_file(path, task_index: int, steps: int, size: int, n_demos: int = 1) -> None:
    """A demo file in the layout of LIBERO's ``scripts/create_dataset.py``, made by stepping
    LIBERO's own env from fixed state 0 as LIBERO's evaluation starts an episode: ``states[j]`` the
    state before action ``j``, the obs keys the observation after it (LIBERO's order), images as
    robosuite renders them."""
    import h5py
    import robosuite.utils.transform_utils as T
    from libero.libero import benchmark
    from libero.libero.envs import OffScreenRenderEnv

    bench = benchmark.get_benchmark_dict()["libero_goal"]()
    env = OffScreenRenderEnv(bddl_file_name=bench.get_task_bddl_file_path(task_index), camera_heights=size,
                             camera_widths=size)
    rng = np.random.default_rng(0)
    keys_ = ("ee_pos", "ee_ori", "ee_states", "gripper_states", "joint_states", "agentview_rgb", "eye_in_hand_rgb")
    demos = []
    for d in range(n_demos):
        env.seed(0)
        env.reset()
        env.set_init_state(bench.get_task_init_states(task_index)[d])
        for _ in range(5):  # LIBERO's evaluation start (and LiberoEnv's reset): 5 no-op steps
            env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        rec, states, actions = {k: [] for k in keys_}, [], []
        for _ in range(steps):
            states.append(env.get_sim_state())
            action = np.concatenate([rng.uniform(-0.5, 0.5, 6), [rng.choice([-1.0, 1.0])]])
            obs, _, _, _ = env.step(action)
            actions.append(action)
            ee = np.hstack([obs["robot0_eef_pos"], T.quat2axisangle(obs["robot0_eef_quat"].copy())])
            for k, v in {"ee_pos": ee[:3], "ee_ori": ee[3:], "ee_states": ee,
                         "gripper_states": obs["robot0_gripper_qpos"], "joint_states": obs["robot0_joint_pos"],
                         "agentview_rgb": obs["agentview_image"], "eye_in_hand_rgb": obs["robot0_eye_in_hand_image"]}.items():
                rec[k].append(v)
        demos.append((rec, states, actions))
    env.close()
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = "Libero_Kitchen_Tabletop_Manipulation"
        data.attrs["problem_info"] = json.dumps({"language_instruction": bench.get_task(task_index).language})
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["bddl_file_name"] = bench.get_task_bddl_file_path(task_index)
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": "Libero_Kitchen_Tabletop_Manipulation",
                                             "problem_name": "libero_kitchen_tabletop_manipulation",
                                             "env_kwargs": {}})
        data.attrs["num_demos"] = n_demos
        data.attrs["total"] = steps * n_demos
        for d, (rec, states, actions) in enumerate(demos):
            demo = data.create_group(f"demo_{d}")
            obs = demo.create_group("obs")
            for k, v in rec.items():
                obs.create_dataset(k, data=np.stack(v))
            demo.create_dataset("actions", data=np.stack(actions))
            demo.create_dataset("states", data=np.stack(states))
            rewards = np.zeros(steps, np.uint8)
            rewards[-1] = 1
            demo.create_dataset("rewards", data=rewards)
            demo.create_dataset("dones", data=rewards.copy())
            demo.attrs["num_samples"] = steps
            demo.attrs["init_state"] = states[0]


def test_a_libero_file_imported_gives_the_env_features_step_for_step(tmp_path, libero, suite):
    import h5py

    from ppl_rl.data.hdf5 import import_hdf5
    from ppl_rl.data.storage import open_demo_folder

    size, steps = 32, 6
    task = suite.skill(TASK)
    _write_libero_file(tmp_path / "demo.hdf5", task.index, steps, size)  # skills in LIBERO's order
    import_hdf5(tmp_path / "demo.hdf5", tmp_path / "demos", "libero_goal", TASK,
                state_keys=["ee_pos", "ee_ori", "gripper_states"], image_key="agentview_rgb", progress=False)
    data, meta = open_demo_folder(tmp_path / "demos" / "libero_goal" / TASK)
    assert meta["instruction"] == task.instruction
    with h5py.File(tmp_path / "demo.hdf5", "r") as f:
        states, actions = f["data/demo_0/states"][()], f["data/demo_0/actions"][()]
    env = make_env(suite="libero_goal", skill=TASK, render=True, image_size=size, seed=0)
    try:
        env.set_seed(0)
        env.reset()  # fixed state 0, as the file's episode started
        assert np.abs(env.libero.get_sim_state() - states[0]).max() < 1e-9
        # The file's actions through the env: the same features, step for step (LIBERO's obs j is
        # the observation after action j).
        for j in range(steps):
            env.advance(actions[j].astype(np.float32))
            np.testing.assert_allclose(data[keys.STATE][j].numpy(), env.state()[:8], atol=1e-6, err_msg=f"step {j}")
            ours, theirs = env._render_image().int(), data[keys.IMAGE][j].int()
            diff = (ours - theirs).abs()
            assert torch.equal(ours, theirs), f"step {j}: {int((diff > 0).sum())} of {diff.numel()} differ, max {int(diff.max())}"
        # Replaying the file's states (as LIBERO's dataset script does) puts the robot where the
        # obs say within a physics substep: robosuite computes an obs before the last substep's
        # integration (mj_step's positions are those of its start), a state after it.
        for j in range(steps - 1):
            env.load_sim_state(states[j + 1])
            assert np.abs(data[keys.STATE][j].numpy()[:3] - env.state()[:3]).max() < 0.005
    finally:
        env.close()


@pytest.mark.slow
def test_the_smoke_run_trains_on_imported_libero_files_and_scores_on_the_fixed_states(tmp_path, libero, recipe_main):
    # LIBERO's datasets are hub downloads: files of LIBERO's layout, made as in the test above, stand in.
    from ppl_rl.cli import run_cli
    from ppl_rl.config import SMOKE_SKILLS
    from ppl_rl.data.hdf5 import import_hdf5

    pre, life = SMOKE_SKILLS["libero_goal"]
    suite = get_suite("libero_goal")
    for name, n in [(s, 4) for s in pre] + [(s, 3) for s in life]:
        path = tmp_path / f"{name}_demo.hdf5"
        _write_libero_file(path, suite.skill(name).index, steps=12, size=32, n_demos=n)
        import_hdf5(path, tmp_path / "demos", "libero_goal", name, state_keys=["ee_pos", "ee_ori", "gripper_states"],
                    image_key="agentview_rgb", progress=False)
    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit) as exit_:
        run_cli(recipe_main("ppl_continual"), ["profile=smoke", "env.suite=libero", "policy.state=proprio",
                                                       "method=ppl", f"data.root={tmp_path / 'demos'}",
                                                       f"run_dir={run_dir}"])
    assert exit_.value.code == 0
    results = json.loads((run_dir / "results.json").read_text())
    assert results["suite"] == "libero_goal" and results["skills"]["lifelong"] == life
    stage = results["stages"][1]
    assert stage["checkpoints"][0]["seeds"] == [0, 1]  # evaluation: LIBERO's fixed states 0 and 1
    assert min(stage["test"]["seeds"]) >= 50  # test episodes: sampled states
