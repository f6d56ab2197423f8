"""Bad input to the recipes: one ``error:`` line, exit status 2, nothing created, no traceback.

The subprocess cases run the real entry point (``python recipes/...``), as a user does; the
in-process ones check :func:`~ppl_rl.config.validate_config`, :func:`~ppl_rl.preflight.preflight`
and :func:`~ppl_rl.cli.run_cli` directly, which is fast.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ppl_rl.cli import run_cli, user_errors
from ppl_rl.config import PROFILES, ConfigError, load_config
from ppl_rl.preflight import preflight

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
SMOKE = ["profile=smoke"]


def _run(tmp_path: Path, *args: str, recipe: str = "ppl_continual.py",
         **env: str) -> subprocess.CompletedProcess:
    full_env = dict(os.environ, HF_HUB_OFFLINE="1", MUJOCO_GL="egl", PYTHONPATH=str(ROOT),
                    # An empty cache: CLIP is missing whatever this machine has downloaded.
                    HF_HOME=str(tmp_path / "hf_home"))
    full_env.pop("PPL_DEBUG", None)
    full_env.update(env)
    return subprocess.run([sys.executable, str(RECIPES / recipe), *args], env=full_env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=180)


def _assert_user_error(proc: subprocess.CompletedProcess, prefix: str) -> str:
    """Exit 2 and a stderr of exactly one line, ``error: <prefix>...``; returns the line."""
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].strip(), proc.stderr
    assert lines[0].startswith(f"error: {prefix}"), lines[0]
    return lines[0]


# ----------------------------------------------------------------------------- the recipes
@pytest.mark.parametrize("override", [
    "train.batch_size=0",  # was: RuntimeError in torch.multinomial, after the run folder existed
    "eval.episodes=-3",  # was: ValueError after training
    "prompt.m_new=0",  # was: ValueError in PrimitivePromptPool.expand after pre-training
    "env.image_size=0",  # was: ValueError traceback from tabletop.py
    "data.lifelong_skills=[fly]",  # was: KeyError traceback
    "text_encoder=clip",  # offline, empty cache; was: RuntimeError traceback
])
def test_bad_override_is_one_line_before_anything_is_created(tmp_path, override):
    proc = _run(tmp_path, *SMOKE, f"run_dir={tmp_path / 'r'}", override)
    line = _assert_user_error(proc, f"{override}: ")
    assert not (tmp_path / "r").exists()
    assert not (tmp_path / "demos").exists()
    if override.startswith("data.lifelong_skills"):
        assert "grasp_cube" in line  # the valid names are listed


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_cuda_without_cuda_is_one_line(tmp_path):
    proc = _run(tmp_path, *SMOKE, f"run_dir={tmp_path / 'r'}", "device=cuda")
    _assert_user_error(proc, "device=cuda: ")
    assert not (tmp_path / "r").exists()


def test_run_dir_that_is_a_file_is_refused_and_left_alone(tmp_path):
    target = tmp_path / "r"
    target.write_text("not a run\n")
    proc = _run(tmp_path, *SMOKE, f"run_dir={target}")
    _assert_user_error(proc, f"run_dir={target}: ")
    assert target.read_text() == "not a run\n"


def test_study_checks_every_run_before_the_first_starts(tmp_path):
    out = tmp_path / "study"
    proc = _run(tmp_path, *SMOKE, "methods=[ppl,nope]", f"out={out}", recipe="study.py")
    _assert_user_error(proc, "method=nope: ")
    assert not out.exists()  # the valid first run did not start either


def test_debug_shows_the_traceback(tmp_path):
    proc = _run(tmp_path, *SMOKE, f"run_dir={tmp_path / 'r'}", "train.batch_size=0", PPL_DEBUG="1")
    assert proc.returncode != 0 and proc.returncode != 2
    assert "Traceback" in proc.stderr and "ConfigError: train.batch_size=0" in proc.stderr
    assert not (tmp_path / "r").exists()


def _recipe(name: str, monkeypatch):
    """A recipe imported as a module (``recipes/`` on the path for its ``_common``)."""
    monkeypatch.syspath_prepend(str(RECIPES))
    spec = importlib.util.spec_from_file_location(f"{name}_recipe", RECIPES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # dataclasses look the module up
    spec.loader.exec_module(module)
    return module


def _exit_line(main, argv, capsys) -> str:
    with pytest.raises(SystemExit) as info:
        run_cli(main, argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1, err
    return err.strip()


def test_collect_demos_refuses_an_unknown_skill_before_collecting(tmp_path, monkeypatch, capsys):
    recipe = _recipe("collect_demos", monkeypatch)
    line = _exit_line(recipe.main, ["skills=[fly]", "episodes=1", f"out={tmp_path / 'd'}"], capsys)
    assert line.startswith("error: skills=[fly]: ") and "grasp_cube" in line
    assert not (tmp_path / "d").exists()
    line = _exit_line(recipe.main, ["episodes=0", f"out={tmp_path / 'd'}"], capsys)
    assert line == "error: episodes=0: must be an integer >= 1"


def test_collect_demos_settings_are_a_runs_env_and_data_settings(tmp_path, monkeypatch, capsys):
    from ppl_rl.config import DataConfig, EnvConfig

    recipe = _recipe("collect_demos", monkeypatch)
    defaults = recipe.CollectConfig()
    assert all(getattr(defaults, f) == getattr(EnvConfig(), f) for f in ("suite", "image_size", "lighting"))
    assert (defaults.seed, defaults.flow_backend) == (DataConfig().seed, DataConfig().flow_backend)
    # A run's checks, on the recipe's own (unprefixed) keys.
    out = f"out={tmp_path / 'd'}"
    line = _exit_line(recipe.main, ["image_size=4", out], capsys)
    assert line == "error: image_size=4: must be an integer >= 8"
    assert _exit_line(recipe.main, ["flow_backend=sift", out], capsys) == (
        "error: flow_backend=sift: unknown flow backend; valid: dis, farneback, raft")
    assert _exit_line(recipe.main, ["seed=-1", out], capsys) == "error: seed=-1: must be an integer >= 0"
    assert not (tmp_path / "d").exists()


def test_eval_lighting_refuses_a_missing_run_without_creating_it(tmp_path, monkeypatch, capsys):
    recipe = _recipe("eval_lighting", monkeypatch)
    line = _exit_line(recipe.main, [*SMOKE, f"run_dir={tmp_path / 'r'}"], capsys)
    assert line.startswith(f"error: run_dir={tmp_path / 'r'}: no run there")
    assert not (tmp_path / "r").exists()
    line = _exit_line(recipe.main, [*SMOKE, f"run_dir={tmp_path / 'r'}", "lightings=[warm,pink]"], capsys)
    assert line.startswith("error: lightings=[warm,pink]: unknown lighting 'pink'")


# ----------------------------------------------------------------------------- validate_config
@pytest.mark.parametrize(("overrides", "message"), [
    (["policy.n_obs_steps=0"], "policy.n_obs_steps=0: must be an integer >= 1"),
    (["prompt.m_pre=0"], "prompt.m_pre=0: must be an integer >= 1"),
    (["train.pretrain_steps=0"], "train.pretrain_steps=0: must be an integer >= 1"),
    (["eval.checkpoints_per_stage=0"], "eval.checkpoints_per_stage=0: must be an integer >= 1"),
    (["eval.videos=3"], "eval.videos=3: must be an integer in [0, eval.episodes=2]"),
    (["policy.ema_decay=1"], "policy.ema_decay=1.0: must be a number in [0, 1)"),
    (["policy.num_inference_steps=101"],
     "policy.num_inference_steps=101: must be an integer in [1, policy.num_train_timesteps=100]"),
    (["train.lr_backbone=0"], "train.lr_backbone=0.0: must be a number > 0"),
    (["train.lr_lifelong=-1e-3"], "train.lr_lifelong=-0.001: must be a number > 0"),
    (["baseline.er_replay_fraction=1.5"], "baseline.er_replay_fraction=1.5: must be a number in [0, 1]"),
    (["baseline.moe_top_k=5"], "baseline.moe_top_k=5: must be an integer in [1, baseline.moe_experts=4]"),
    (["env.lighting=pink"], "env.lighting=pink: unknown lighting; valid: warm, cold, dark, warm->cold, "
                            "warm->cold->dark"),
    (["data.flow_backend=sift"], "data.flow_backend=sift: unknown flow backend; valid: dis, farneback, raft"),
    (["data.action_label=noisy"], "data.action_label=noisy: unknown action label; valid: executed, clean"),
    (["text_encoder=bert"], "text_encoder=bert: unknown text encoder; valid: auto, clip, minilm, tiny-clip"),
    (["data.lifelong_skills=[grasp_cube]"], "data.lifelong_skills=[grasp_cube]: skills ['grasp_cube'] are "
                                            "also pre-training skills"),
    (["policy.prediction_type=v"],
     "policy.prediction_type=v: unknown prediction type; valid: sample, epsilon"),
    (["eval.n_envs=0"], "eval.n_envs=0: must be an integer >= 1"),
    (["prompt.prompt_length=7"],
     "prompt.prompt_length=7: must be an even integer >= 2 (key and value halves)"),
    (["train.batch_size=abc"],
     "train.batch_size=abc: Value 'abc' of type 'str' could not be converted to Integer"),
    (["trian.batch_size=8"], "trian.batch_size=8: Key 'trian' not in 'Config'. Did you mean: 'train'?"),
    (["batch_size"], "batch_size: not of the form key=value"),
    (["policy.image_shift=4"], "policy.image_shift=4: shifts the image history; set policy.use_image=true "
                               "as well, or leave it at 0"),
    (["policy.use_image=true", "policy.state=proprio", "policy.image_shift=-1"],
     "policy.image_shift=-1: must be an integer >= 0"),
])
def test_invalid_settings_are_one_line_config_errors(overrides, message):
    with pytest.raises(ConfigError) as info:
        load_config([*SMOKE, *overrides])
    assert str(info.value) == message
    assert isinstance(info.value, ValueError)  # callers that caught ValueError still do


@pytest.mark.parametrize("profile", PROFILES)
def test_every_profile_and_the_defaults_validate(profile):
    if profile == "gpu" and not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="^device=cuda: "):
            load_config([f"profile={profile}"])
        return
    cfg = load_config([f"profile={profile}"])
    assert cfg.profile == profile


# ----------------------------------------------------------------------------- preflight, run_cli
def test_preflight_checks_paths_and_returns_the_encoder(tmp_path):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(ConfigError, match=f"^data.root={a_file}/demos: {a_file} is a file"):
        preflight(load_config([*SMOKE, f"run_dir={tmp_path / 'r'}", f"data.root={a_file / 'demos'}"]))
    with pytest.raises(ConfigError, match=f"^pretrain_from={tmp_path / 'none'}: does not exist"):
        preflight(load_config([*SMOKE, f"run_dir={tmp_path / 'r'}", f"pretrain_from={tmp_path / 'none'}"]))
    with pytest.raises(ConfigError, match=f"^pretrain_from={a_file}: is not a directory"):
        preflight(load_config([*SMOKE, f"run_dir={tmp_path / 'r'}", f"pretrain_from={a_file}"]))
    text = preflight(load_config([*SMOKE, f"run_dir={tmp_path / 'r'}"]))
    assert text.encoder_name == "tiny-clip"
    assert not (tmp_path / "r").exists()


def test_run_cli_reports_user_errors_and_lets_bugs_through(monkeypatch, capsys):
    monkeypatch.delenv("PPL_DEBUG", raising=False)

    def bad_input(argv):
        with user_errors():
            raise KeyError("Unknown skill 'fly'")  # a library's KeyError, marked as the user's

    with pytest.raises(SystemExit) as info:
        run_cli(bad_input, [])
    assert info.value.code == 2
    assert capsys.readouterr().err == "error: Unknown skill 'fly'\n"  # no KeyError quotes

    def bug(argv):
        raise KeyError("a bug")

    with pytest.raises(KeyError, match="a bug"):
        run_cli(bug, [])
    with pytest.raises(SystemExit) as info:
        run_cli(lambda argv: {"results": 1}, [])  # a recipe's return value means success
    assert info.value.code == 0
    monkeypatch.setenv("PPL_DEBUG", "1")
    with pytest.raises(ConfigError):
        run_cli(bad_input, [])
