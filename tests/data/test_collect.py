"""Demo collection with the real skill suite (tiny: 16x16 images, a few episodes)."""

from __future__ import annotations

import sys

import pytest
import torch

import ppl_rl.envs
from ppl_rl.data import DemoDataset, collect_demos, demo_episode_seeds, open_demo_folder, read_meta, skill_dir
from ppl_rl.keys import ACTION, FLOW, IMAGE, SKILL_ID, STATE, STATE_HISTORY

SKILL = "grasp_cube"


def _collect(out, **kw):
    args = {"suite": "tabletop", "skills": [SKILL], "episodes": 2, "image_size": 16, "seed": 0, "out": out,
            "progress": False}
    args.update(kw)
    return collect_demos(**args)


def test_collect_writes_a_complete_folder(tmp_path):
    summary = _collect(tmp_path)[SKILL]
    path = skill_dir(tmp_path, "tabletop", SKILL)
    data, meta = open_demo_folder(path)
    spec = ppl_rl.envs.get_suite("tabletop").skill(SKILL)
    assert summary.n_episodes == meta["n_episodes"] == 2 and summary.n_steps == meta["n_steps"] == data.shape[0]
    assert meta["instruction"] == spec.instruction and meta["skill_index"] == spec.index
    assert meta["env"]["image_size"] == 16 and meta["env"]["lighting"] == "warm"
    assert meta["env"]["horizon"] == spec.horizon and meta["seed"] == 0
    assert 0 < meta["expert_success_rate"] <= 1 and meta["ppl_rl_version"] == ppl_rl.__version__
    assert data[IMAGE].shape[1:] == (3, 16, 16) and data[IMAGE].dtype == torch.uint8
    assert data[ACTION].abs().max() <= 1 and (data[SKILL_ID] == spec.index).all()
    starts = [0, meta["episode_lengths"][0]]
    for s in starts:  # zero flow at the first step of every episode, motion elsewhere
        assert data[FLOW][s].abs().max() == 0
    assert data[FLOW].abs().amax() > 0
    ds = DemoDataset(tmp_path, SKILL, n_obs_steps=2, horizon=16, seed=0)
    b = ds.sample(8)
    assert b[STATE_HISTORY].shape == (8, 2, data[STATE].shape[-1]) and b[ACTION].shape == (8, 16, 4)


def test_state_only_collection_has_the_same_states_and_actions_and_no_frames(tmp_path):
    # images=False: the env does not render; the states and actions are those of the rendered
    # collection (rendering changes nothing the expert or the simulator sees).
    _collect(tmp_path / "img")
    _collect(tmp_path / "state", images=False)
    (img, _), (state, meta) = (open_demo_folder(skill_dir(tmp_path / x, "tabletop", SKILL)) for x in ("img", "state"))
    assert IMAGE not in state.keys() and FLOW not in state.keys() and meta["env"]["images"] is False
    assert torch.equal(state[STATE], img[STATE]) and torch.equal(state[ACTION], img[ACTION])
    ds = DemoDataset(tmp_path / "state", SKILL, n_obs_steps=2, horizon=16, seed=0, with_flow=False)
    assert ds.sample(4)[ACTION].shape == (4, 16, 4)
    with pytest.raises(Exception, match="state-only"):
        DemoDataset(tmp_path / "state", SKILL, n_obs_steps=2, horizon=16, seed=0, with_flow=True)


def test_same_seed_bit_identical_other_seed_differs(tmp_path):
    a = _collect(tmp_path / "a")
    b = _collect(tmp_path / "b")
    _collect(tmp_path / "c", seed=1)
    meta = [read_meta(skill_dir(tmp_path / x, "tabletop", SKILL)) for x in "abc"]
    assert meta[0]["checksum"] == meta[1]["checksum"]
    assert meta[0]["checksum"] != meta[2]["checksum"]
    assert a[SKILL].n_steps == b[SKILL].n_steps


def test_only_successful_episodes_are_kept(tmp_path, monkeypatch):
    spec = ppl_rl.envs.get_suite("tabletop").skill(SKILL)
    seeds = demo_episode_seeds(0, spec.index, 6)
    sabotaged = set(seeds[0::2])  # attempts 0, 2, 4 get an idle policy, which cannot lift the cube
    real = ppl_rl.envs.make_expert

    def make_expert(env, seed=0, **kw):
        if seed not in sabotaged:
            return real(env, seed=seed, **kw)

        def idle(td):
            return td.set(ACTION, torch.tensor([0.0, 0.0, 0.0, -1.0]))
        return idle

    monkeypatch.setattr(ppl_rl.envs, "make_expert", make_expert)
    _collect(tmp_path)
    meta = read_meta(skill_dir(tmp_path, "tabletop", SKILL))
    assert meta["episode_seeds"] == [seeds[1], seeds[3]]
    assert meta["attempts"] == 4 and meta["expert_success_rate"] == 0.5


def test_failing_expert_raises_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(ppl_rl.envs, "make_expert",
                        lambda env, seed=0, **kw: (lambda td: td.set(ACTION, torch.zeros(4))))
    with pytest.raises(RuntimeError, match="succeeded in 0/2 attempts"):
        _collect(tmp_path, episodes=1, max_attempts_factor=2)
    assert not skill_dir(tmp_path, "tabletop", SKILL).exists()
    assert not (tmp_path / "tabletop").exists()  # no temp folder left behind, nor the suite folder it needed


def test_refuses_non_empty_folder_before_collecting(tmp_path, monkeypatch):
    skill_dir(tmp_path, "tabletop", "open_drawer").mkdir(parents=True)
    (skill_dir(tmp_path, "tabletop", "open_drawer") / "stray.txt").write_text("x")
    monkeypatch.setattr(ppl_rl.envs, "make_env", lambda *a, **k: pytest.fail("collected before refusing"))
    with pytest.raises(FileExistsError, match="overwrite=True"):
        _collect(tmp_path, skills=[SKILL, "open_drawer"])


def test_unknown_skill_lists_valid_names(tmp_path):
    with pytest.raises(ValueError, match="valid"):
        _collect(tmp_path, skills=["juggle"])


def test_recipe_prints_summary(tmp_path, capsys, monkeypatch):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "collect_demos_recipe", Path(__file__).parents[2] / "recipes" / "collect_demos.py")
    recipe = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, recipe)  # dataclasses look the module up
    spec.loader.exec_module(recipe)
    recipe.main([f"skills=[{SKILL}]", "episodes=1", "image_size=16", f"out={tmp_path}", "progress=false"])
    out = capsys.readouterr().out
    assert SKILL in out and "success" in out
    assert read_meta(skill_dir(tmp_path, "tabletop", SKILL))["n_episodes"] == 1
