"""recipes/compose_dm_control.py: PPL's modules in a TorchRL agent on a dm_control task."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from ppl_rl import keys
from ppl_rl.cli import run_cli

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "compose_dm_control.py"


@pytest.fixture(scope="module")
def recipe():
    spec = importlib.util.spec_from_file_location("compose_dm_control", RECIPE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_env_specs(recipe):
    env = recipe.make_env("cartpole", "swingup", size=16)
    try:
        check_env_specs(env)
        assert env.observation_spec[keys.STATE].shape == (5,)  # position (3) + velocity (2)
        assert env.observation_spec[keys.FLOW].shape == (2, 16, 16)
    finally:
        env.close()


def test_rollout_and_training_step_reach_the_pool(recipe, capsys):
    steps, size = 6, 16
    out = recipe.main(["--steps", str(steps), "--size", str(size)])
    printed = capsys.readouterr().out
    rollout = out["rollout"]
    horizon, n_obs = recipe.HORIZON, recipe.N_OBS
    assert rollout.shape == (steps,)
    assert rollout["pixels"].shape == (steps, 3, size, size) and rollout["pixels"].dtype == torch.uint8
    assert rollout[keys.STATE_HISTORY].shape == (steps, n_obs, 5)
    assert rollout[keys.FLOW].shape == (steps, 2, size, size)
    assert torch.count_nonzero(rollout[keys.FLOW][0]) == 0  # zero flow at the reset
    assert rollout[keys.TEXT_EMBEDDING].shape == (steps, 32)
    assert rollout[keys.ACTION_CHUNK].shape == (steps, horizon, 1)
    assert rollout[keys.ACTION].shape == (steps, 1) and rollout[keys.ACTION].abs().max() <= 1
    # The first history repeats the reset state; the executed action is the chunk's first.
    h = rollout[keys.STATE_HISTORY][0]
    assert torch.equal(h[0], h[1])
    assert torch.equal(rollout[keys.ACTION][0], rollout[keys.ACTION_CHUNK][0, 0])
    assert "prompt_weights                     (6, 4)" in printed and "loss_diffusion" in printed
    assert torch.isfinite(torch.tensor(out["loss"]))
    # Gradients reached every prompt, key and attention vector of the pool.
    pool = out["pool"]
    assert len(list(pool.parameters())) == 3
    for name, p in pool.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


@pytest.mark.parametrize("args, line", [
    (["--domain", "fly"], "error: --domain=fly: unknown dm_control domain; valid: acrobot"),
    (["--task", "walk"], "error: --task=walk: unknown task; valid: balance"),
    (["--size", "4"], "error: --size=4: must be an integer >= 16"),
])
def test_user_error_is_one_line(recipe, capsys, args, line):
    with pytest.raises(SystemExit) as exit_info:
        run_cli(recipe.main, args)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith(line), err
