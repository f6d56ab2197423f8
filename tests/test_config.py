"""Configuration: resolved defaults, the settings marked in the dataclasses, the policy mapping."""

import dataclasses

import pytest

from ppl_rl.config import ConfigError, PolicyConfig, lifelong_only_keys, load_config, policy_module_settings


def test_lifelong_learning_rate_resolves_to_the_method_default():
    from ppl_rl.config import FINE_TUNE_LR, LIFELONG_LR

    assert load_config(["method=ppl"]).train.lr_lifelong == LIFELONG_LR["ppl"]
    # Fine-tuning keeps its own rate, not pre-training's.
    assert load_config(["method=sequential"]).train.lr_lifelong == FINE_TUNE_LR != load_config([]).train.lr_backbone
    assert load_config(["method=lora", "train.lr_lifelong=0.005"]).train.lr_lifelong == 0.005


def test_lifelong_only_keys_are_the_marked_fields():
    from ppl_rl.lifelong.pretraining import LIFELONG_ONLY_KEYS

    # The tuple pretraining.py kept by hand before the fields were marked, with the settings added
    # since: the same set.
    by_hand = (
        "method", "profile", "run_dir", "pretrain_from", "logger", "wandb_mode",
        "data.lifelong_episodes", "data.lifelong_skills",
        "prompt.m_new", "prompt.modes",
        "baseline.lora_rank", "baseline.er_episodes_per_skill", "baseline.er_replay_fraction",
        "train.lifelong_steps", "train.lr_lifelong", "train.lr_lifelong_backbone", "prompt.new_init",
        "eval.videos", "eval.n_envs", "eval.workers", "eval.test_episodes", "eval.test_seed",
        "prompt.unfreeze", "baseline.lora_targets", "prompt.state_map", "prompt.state_map_mix",
        "prompt.token_map", "prompt.token_map_lr", "prompt.delta_rank", "prompt.delta_lr", "prompt.delta_mix",
        "train.lifelong_cosine_cycles",
    )
    assert set(LIFELONG_ONLY_KEYS) == set(lifelong_only_keys()) == set(by_hand)
    assert len(LIFELONG_ONLY_KEYS) == len(by_hand)


def test_policy_settings_are_the_module_fields_of_the_same_name():
    from ppl_rl.modules.actor import DiffusionPolicyConfig

    module_fields = {f.name for f in dataclasses.fields(DiffusionPolicyConfig)}
    outside = {f.name for f in dataclasses.fields(PolicyConfig) if f.metadata.get("outside_policy_module")}
    assert outside == {"use_image", "state", "state_bounds", "ema_decay", "state_encoder"}
    cfg = load_config(["profile=smoke", "policy.dropout=0.25"])
    settings = policy_module_settings(cfg.policy)
    assert set(settings) == {f.name for f in dataclasses.fields(PolicyConfig)} - outside
    assert set(settings) <= module_fields
    built = DiffusionPolicyConfig(state_dim=3, action_dim=2, **settings)
    assert all(getattr(built, k) == getattr(cfg.policy, k) for k in settings)
    assert built.d_model == 64 and built.dropout == 0.25


@pytest.mark.parametrize(("override", "module", "name"), [
    ("logger=tensorboard", "ppl_rl.loggers", "LOGGER_KINDS"),
    ("prompt.query=flow", "ppl_rl.modules.query", "QUERY_TYPES"),
    ("prompt.modes=[closed]", "ppl_rl.modules.prompt_pool", "POOL_MODES"),
    ("policy.prediction_type=v", "ppl_rl.modules.actor", "PREDICTION_TYPES"),
])
def test_valid_values_are_those_of_the_owning_module(override, module, name, monkeypatch):
    import importlib

    owner = importlib.import_module(module)
    valid = getattr(owner, name)
    with pytest.raises(ConfigError, match=", ".join(valid) + "$"):
        load_config(["profile=smoke", override])
    # The list is read from the owner, not copied: a value the owner adds becomes valid.
    key, _, value = override.partition("=")
    monkeypatch.setattr(owner, name, (*valid, value.strip("[]")))
    assert load_config(["profile=smoke", override])


def test_the_earlier_budget_overrides_give_the_budget_of_the_committed_figures():
    # Every committed figure (docs/RESULTS.md, docs/PPL.md) was made with 10000 / 2000 steps at 1e-3;
    # EARLIER_BUDGET is what their commands need today, and it changes nothing else.
    from omegaconf import OmegaConf

    from ppl_rl.config import EARLIER_BUDGET
    from ppl_rl.rundir import flatten_config

    now, then = load_config(["method=sequential"]), load_config(["method=sequential", *EARLIER_BUDGET])
    t = then.train
    assert (t.pretrain_steps, t.lifelong_steps, t.lr_backbone, t.lr_prompt) == (10000, 2000, 1e-3, 1e-3)
    assert t.lr_lifelong == 1e-3  # fine-tuning's rate, then as now
    a, b = (flatten_config(OmegaConf.to_container(c)) for c in (now, then))
    assert {k for k in a if a[k] != b[k]} == {"train.pretrain_steps", "train.lifelong_steps",
                                              "train.lr_backbone",  # train.lr_prompt: 1e-3 then as now
                                              "train.lifelong_cosine_cycles"}  # EARLIER_SCHEDULE


def test_warmup_is_at_most_a_tenth_of_the_schedule_and_says_so(caplog):
    import logging

    import torch

    from ppl_rl.builders import make_optimizer

    p = torch.nn.Parameter(torch.zeros(3))
    cfg = load_config(["train.warmup_steps=500"])
    with caplog.at_level(logging.INFO, logger="ppl_rl.builders"):
        _, full = make_optimizer([{"params": [p], "lr": 1e-3}], cfg, 5000)
        assert not caplog.records  # 500 of 5000 steps: as asked
        _, short = make_optimizer([{"params": [p], "lr": 1e-3}], cfg, 1000)
    assert "warm-up of 100 steps" in caplog.text and "train.warmup_steps=500" in caplog.text
    for scheduler, warmup in ((full, 500), (short, 100)):
        lrs = []
        for _ in range(warmup + 1):
            lrs.append(scheduler.get_last_lr()[0])
            scheduler.optimizer.step()
            scheduler.step()
        assert lrs[warmup] == 1e-3 and lrs[warmup - 1] < 1e-3  # the peak is reached at the warm-up's end


def test_lifelong_cosine_cycles_shape_the_stage_schedule_only():
    import torch

    from ppl_rl.builders import make_optimizer

    from ppl_rl.config import ADDED_SETTINGS, EARLIER_SCHEDULE

    cfg = load_config([])
    assert cfg.train.lifelong_cosine_cycles == 0.25 and "train.lifelong_cosine_cycles" in lifelong_only_keys()
    # The figures made before, the longer profiles and runs made before the setting: the cosine to 0.
    for overrides in (list(EARLIER_SCHEDULE), ["profile=full"], ["profile=gpu", "device=cpu"]):
        assert load_config(overrides).train.lifelong_cosine_cycles == 0.5, overrides
    assert ADDED_SETTINGS["train.lifelong_cosine_cycles"] == 0.5
    p = torch.nn.Parameter(torch.zeros(3))
    ends = {}
    for cycles in (0.5, 0.25):
        _, scheduler = make_optimizer([{"params": [p], "lr": 1e-3}], cfg, 1000, cycles=cycles)
        for _ in range(1000):
            scheduler.optimizer.step()
            scheduler.step()
        ends[cycles] = scheduler.get_last_lr()[0]
    assert ends[0.5] == pytest.approx(0.0, abs=1e-12) and ends[0.25] == pytest.approx(5e-4)
    for bad in ("0", "0.75"):
        with pytest.raises(ConfigError, match="train.lifelong_cosine_cycles"):
            load_config([f"train.lifelong_cosine_cycles={bad}"])
