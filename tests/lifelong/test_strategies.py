"""Each method trains exactly the parameters it should, and its policy runs in a TorchRL collector."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from ppl_rl import keys
from ppl_rl.config import METHODS, load_config
from ppl_rl.lifelong.strategies import make_strategy

S, A, DT, B = 31, 4, 32, 6


def _stats():
    return {keys.STATE: dict(min=-torch.ones(S), max=torch.ones(S), mean=torch.zeros(S), std=torch.ones(S)),
            keys.ACTION: dict(min=-torch.ones(A), max=torch.ones(A), mean=torch.zeros(A), std=torch.ones(A))}


def _batch(cfg, skill_id: int = 4) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    h = cfg.env.image_size
    return TensorDict({
        keys.STATE_HISTORY: torch.randn(B, cfg.policy.n_obs_steps, S, generator=g),
        keys.ACTION: torch.rand(B, cfg.policy.horizon, A, generator=g) * 2 - 1,
        keys.TEXT_EMBEDDING: torch.randn(B, DT, generator=g),
        keys.FLOW: torch.randn(B, 2, h, h, generator=g),
        keys.SKILL_ID: torch.full((B,), skill_id),
    }, [B])


def _strategy(method: str):
    cfg = load_config(["profile=smoke", f"method={method}"])
    return cfg, make_strategy(cfg, S, A, DT, _stats())


def _grads(strategy, cfg, groups, skill_id=4):
    strategy.modules.zero_grad(set_to_none=True)
    out = strategy.loss(_batch(cfg, skill_id))
    assert set(k for k in out.keys() if k.startswith("loss_")) >= {"loss_diffusion"}
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    in_groups = {id(p) for g in groups for p in g["params"]}
    with_grad = {n for n, p in strategy.modules.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    trainable = {n for n, p in strategy.modules.named_parameters() if id(p) in in_groups}
    return with_grad, trainable


@pytest.mark.parametrize("method", METHODS)
def test_pretraining_trains_the_backbone(method):
    cfg, s = _strategy(method)
    groups = s.setup_pretrain()
    with_grad, trainable = _grads(s, cfg, groups, skill_id=0)
    assert with_grad <= trainable
    assert any(n.startswith("policy.model") for n in with_grad)
    if method in ("ppl", "ppl_text"):
        assert any(n.startswith("pool.") for n in with_grad) and any(n.startswith("query.") for n in with_grad)
    if method == "ppl_no_pretrain_prompts":
        assert not any(n.startswith(("pool.", "query.")) for n in trainable)
    if method == "moe":
        assert any("experts" in n or "router" in n for n in with_grad)


@pytest.mark.parametrize("method", ["sequential", "er"])
def test_finetuning_methods_train_everything(method):
    cfg, s = _strategy(method)
    s.setup_pretrain()
    groups = s.setup_stage(1, "grasp_banana", 4)
    with_grad, trainable = _grads(s, cfg, groups)
    assert trainable == {n for n, _ in s.modules.named_parameters()}


def test_lora_trains_only_the_new_adapter():
    cfg, s = _strategy("lora")
    s.setup_pretrain()
    s.setup_stage(1, "grasp_banana", 4)
    s.register_skill("grasp_banana", 4)
    groups = s.setup_stage(2, "press_button", 7)
    with_grad, trainable = _grads(s, cfg, groups, skill_id=7)
    adapter = {n for n, _ in s.modules.named_parameters() if "lora_" in n and ".press_button." in n}
    # lora_B starts at zero, so only lora_B has a gradient at the first step.
    assert with_grad and with_grad <= trainable == adapter
    assert s.trainable_parameters() == s.lora.num_parameters("press_button")


@pytest.mark.parametrize("method", ["ppl", "ppl_text"])
def test_ppl_trains_only_the_new_components(method):
    cfg, s = _strategy(method)
    s.setup_pretrain()
    s.register_skill("grasp_cube", 0)
    groups = s.setup_stage(1, "grasp_banana", 4)
    with_grad, trainable = _grads(s, cfg, groups)
    newest = {f"pool.{x}.1" for x in ("P", "K", "A")}
    assert with_grad == trainable == newest
    per_component = cfg.policy.n_layers * cfg.prompt.prompt_length * cfg.policy.d_model + 2 * cfg.prompt.query_dim
    assert s.trainable_parameters() == cfg.prompt.m_new * per_component


def test_ppl_without_pretrained_prompts_starts_the_pool_at_the_first_new_skill():
    cfg, s = _strategy("ppl_no_pretrain_prompts")
    s.setup_pretrain()
    s.register_skill("grasp_cube", 0)  # learned without prompts: not in the pool's scopes
    assert not s.pool_active and 0 not in s.pool.skills
    groups = s.setup_stage(1, "grasp_banana", 4)
    with_grad, trainable = _grads(s, cfg, groups)
    assert with_grad and all(n.startswith(("pool.", "query.")) for n in with_grad)
    s.register_skill("grasp_banana", 4)
    groups = s.setup_stage(2, "press_button", 7)
    with_grad, _ = _grads(s, cfg, groups, skill_id=7)
    assert with_grad == {f"pool.{x}.1" for x in ("P", "K", "A")}


def test_full_ppl_policy_runs_in_a_collector_on_the_tabletop_env():
    from torchrl.collectors import Collector
    from torchrl.envs.utils import check_env_specs

    from ppl_rl.builders import make_policy_env
    from ppl_rl.modules.text import TextEmbedding

    cfg, s = _strategy("ppl")
    s.setup_pretrain()
    s.register_skill("grasp_cube", 0)
    text = TextEmbedding(encoder="tiny-clip", tiny_dim=DT)
    env = make_policy_env(cfg, "grasp_cube")
    check_env_specs(env)
    # flow (env transform) -> text -> query -> pool -> actor, the actor re-planning every n_action_steps
    policy = s.eval_policy(text, "grasp_cube", 0, mode="scoped", seed=0)
    collector = Collector(env, policy, frames_per_batch=12, total_frames=12)
    batch = next(iter(collector))
    collector.shutdown()
    assert batch[keys.ACTION].shape == (12, A)
    assert batch[keys.ACTION_CHUNK].shape == (12, cfg.policy.horizon, A)
    assert batch[keys.FLOW].shape[-3] == 2 and batch[keys.TEXT_EMBEDDING].shape == (12, DT)
    # The chunk is re-planned every n_action_steps: the executed actions walk through one chunk.
    n = cfg.policy.n_action_steps
    assert torch.equal(batch[keys.ACTION][:n], batch[keys.ACTION_CHUNK][0, :n])


def test_unknown_method_lists_the_valid_ones():
    with pytest.raises(ValueError, match="valid: multitask, moe"):
        load_config(["method=ewc"])


@pytest.mark.parametrize("method", ["sequential", "er", "lora", "ppl", "ppl_text", "ppl_no_pretrain_prompts"])
def test_lifelong_learning_rate_applies_to_what_a_new_skill_trains(method):
    cfg, s = _strategy(method)
    pre = {id(p): g["lr"] for g in s.setup_pretrain() for p in g["params"]}
    default = s.setup_stage(1, "grasp_banana", 4)
    from ppl_rl.config import LIFELONG_LR

    expected = cfg.train.lr_backbone if method in ("sequential", "er") else LIFELONG_LR[method]
    assert {g["lr"] for g in default} == {expected}
    cfg2 = load_config(["profile=smoke", f"method={method}", "train.lr_lifelong=0.0123"])
    s2 = make_strategy(cfg2, S, A, DT, _stats())
    assert {g["lr"] for g in s2.setup_pretrain()} == set(pre.values())  # pre-training unchanged
    assert {g["lr"] for g in s2.setup_stage(1, "grasp_banana", 4)} == {0.0123}


def test_er_replays_bounded_buffers_of_the_learned_skills(tmp_path):
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "data"))
    from demo_synth import write_skill

    from ppl_rl.data import DemoDataset, MultiSkillDataset

    cfg, er = _strategy("er")
    datasets = []
    for i, skill in enumerate(["a", "b", "c"]):
        write_skill(tmp_path, skill, [6] * 5, skill_id=i)
        datasets.append(DemoDataset(tmp_path, skill, horizon=cfg.policy.horizon,
                                    n_obs_steps=cfg.policy.n_obs_steps, seed=0))
    current = datasets[2]
    assert er.train_data(1, "c", current) is current  # nothing learned yet: nothing to replay
    er.learned(datasets[:2])
    assert [r.n_episodes for r in er.replay] == [cfg.baseline.er_episodes_per_skill] * 2
    assert er.stage_facts() == {"replay_bytes": sum(r.nbytes() for r in er.replay)}
    assert er.stage_facts()["replay_bytes"] > 0
    mix = er.train_data(1, "c", current)
    assert isinstance(mix, MultiSkillDataset) and mix.datasets[0] is current and mix.datasets[1:] == er.replay
    # Methods without replay keep nothing and train on the current skill only.
    _, seq = _strategy("sequential")
    seq.learned(datasets[:2])
    assert seq.stage_facts() == {} and seq.train_data(1, "c", current) is current


def test_pretraining_families_and_strategy_lookup():
    from ppl_rl.lifelong.pretraining import pretraining_settings
    from ppl_rl.lifelong.strategies import STRATEGIES, pretraining_kin, strategy_class

    assert pretraining_kin("er") == ["er", "multitask", "sequential", "lora"]
    assert pretraining_kin("ppl") == ["ppl"] and pretraining_kin("moe") == ["moe"]
    families = {pretraining_settings({"method": m})["pretraining"] for m in ("multitask", "sequential", "er", "lora")}
    assert families == {"multitask"}
    assert pretraining_settings({"method": "gone"})["pretraining"] == "gone"  # a method no longer here
    assert all(strategy_class(m) is cls for m, cls in STRATEGIES.items())
    with pytest.raises(ValueError, match="valid: multitask, moe"):
        strategy_class("ewc")


@pytest.mark.parametrize("method", ["multitask", "lora", "ppl", "ppl_text"])
def test_modes_and_prompt_diagnostics(method):
    cfg, s = _strategy(method)
    s.setup_pretrain()
    batch = _batch(cfg, skill_id=0)
    if s.uses_prompts:
        assert s.learn_mode == "scoped" and s.eval_modes() == list(cfg.prompt.modes)
        assert s.prompt_query_type == ("text" if method == "ppl_text" else cfg.prompt.query)
        weights = s.prompt_weights(batch)
        assert weights.shape == (B, s.pool.num_components)
    else:
        assert s.learn_mode == "open" and s.eval_modes() == ["open"]
        assert s.prompt_query_type is None and s.prompt_weights(batch) is None
