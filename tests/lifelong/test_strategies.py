"""Each method trains exactly the parameters it should, and its policy runs in a TorchRL collector."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from ppl_rl import keys
from ppl_rl.config import FINE_TUNE_LR, METHODS, load_config
from ppl_rl.lifelong.strategies import make_strategy

S, A, DT, B = 31, 4, 32, 6


#: What a PPL lifelong stage trains: the newest chunk's prompts, keys, attention vectors and state maps.
NEWEST = {f"pool.{x}.1" for x in ("P", "K", "A", "O")}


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


def _strategy(method: str, *overrides: str):
    # PPL's prompts, maps and query without the weight deltas it carries by default, unless a test
    # names them: the structure most tests here check (test_weight_deltas_* and
    # test_ppl_defaults_carry_mean_mixed_weight_deltas check the deltas).
    if not any(o.startswith("prompt.delta_rank=") for o in overrides):
        overrides = ("prompt.delta_rank=0", *overrides)
    cfg = load_config(["profile=smoke", f"method={method}", *overrides])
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
    newest = NEWEST
    assert with_grad == trainable == newest
    per_component = (cfg.policy.n_layers * cfg.prompt.prompt_length * cfg.policy.d_model
                     + 2 * cfg.prompt.query_dim + S * S)  # the state map (prompt.state_map, default)
    assert s.trainable_parameters() == cfg.prompt.m_new * per_component


class _Windows:
    """A stand-in for a stage's dataset: seeded batches with a sampling state."""

    def __init__(self, cfg):
        self.cfg, self.calls = cfg, 0

    def sample(self, n):
        self.calls += 1
        return _batch(self.cfg)

    def state_dict(self):
        return {"calls": self.calls}

    def load_state_dict(self, state):
        self.calls = state["calls"]


@pytest.mark.parametrize("placement", ["pre_proj", "post_proj", "pre_proj_raw"])
def test_query_initialised_components_weigh_one_and_leave_the_policy_unchanged(placement):
    cfg = load_config(["profile=smoke", "method=ppl", "prompt.delta_rank=0", "prompt.new_init=query",
                       f"prompt.placement={placement}"])
    s = make_strategy(cfg, S, A, DT, _stats())
    s.setup_pretrain()
    s.register_skill("grasp_cube", 0)
    s.modules.eval()
    batch = _batch(cfg)
    with torch.no_grad():
        before = s.pool(s.query(batch.clone()), mode="open")[keys.PROMPT]
    data = _Windows(cfg)
    groups = s.setup_stage(1, "grasp_banana", 4, data=data)
    assert data.calls == 0  # the stage's sampling state is left as it was
    with torch.no_grad():
        after = s.pool(s.query(batch.clone()), mode="open")
    m = cfg.prompt.m_pre
    # The batch is the data's (every window the same skill): its mean query gives weight 1.
    q_mean = s.query(batch.clone())[keys.PROMPT_QUERY].mean(0)
    alpha_new = torch.nn.functional.cosine_similarity(q_mean * s.pool.A[1], s.pool.K[1], dim=-1)
    assert torch.allclose(alpha_new, torch.ones_like(alpha_new), atol=1e-5)
    # Windows of random queries around that mean weigh well above a random component's ~0.1.
    assert after[keys.PROMPT_WEIGHTS][:, m:].mean() > 0.4
    assert torch.count_nonzero(s.pool.P[1]) == 0
    assert torch.allclose(after[keys.PROMPT], before, atol=1e-6)  # P_new = 0: same prompt, same policy
    with_grad, trainable = _grads(s, cfg, groups)
    # P_new = 0 and O_new = 0: the weights of the new components have no gradient yet.
    assert with_grad == {"pool.P.1", "pool.O.1"} and trainable == NEWEST


def test_post_proj_prompts_start_at_the_scale_of_the_projected_tokens():
    from ppl_rl.modules.attention import projection_rms

    cfg = load_config(["profile=smoke", "method=ppl", "prompt.delta_rank=0", "prompt.placement=post_proj"])
    s = make_strategy(cfg, S, A, DT, _stats())
    attn = [layer.self_attn for layer in s.policy.model.layers]
    rms = projection_rms(*(lin for a in attn for lin in (a.k_proj, a.v_proj)))
    assert s.pool.P[0].std().item() == pytest.approx(rms, rel=0.1)
    s.setup_pretrain()
    s.register_skill("grasp_cube", 0)
    with torch.no_grad():
        for a in attn:
            a.k_proj.weight.mul_(3.0)  # a trained backbone: other scales
            a.v_proj.weight.mul_(3.0)
    s.setup_stage(1, "grasp_banana", 4)
    assert s.pool.P[1].std().item() == pytest.approx(3 * rms, rel=0.1)


def test_alg1_variant_trains_the_new_components_and_the_backbone():
    cfg, s = _strategy("ppl_alg1")
    s.setup_pretrain()
    s.register_skill("grasp_cube", 0)
    groups = s.setup_stage(1, "grasp_banana", 4)
    with_grad, trainable = _grads(s, cfg, groups)
    assert NEWEST <= with_grad
    assert any(n.startswith("policy.model") for n in with_grad)
    assert not any(n.startswith(("pool.P.0", "pool.K.0", "query.")) for n in trainable)
    assert {g["lr"] for g in groups} == {cfg.train.lr_lifelong, cfg.train.lr_lifelong_backbone}


def test_cross_attention_variant_prompts_reach_the_condition_tokens():
    cfg, s = _strategy("ppl_xattn")
    assert s.pool.prompt_length == 2 * cfg.prompt.prompt_length
    s.setup_pretrain()
    s.register_skill("grasp_cube", 0)
    groups = s.setup_stage(1, "grasp_banana", 4)
    with_grad, trainable = _grads(s, cfg, groups)
    assert with_grad == trainable == NEWEST
    # The second half of every layer's prompt changes the output through the cross-attention only.
    policy = s.policy.eval()
    obs = _batch(cfg)
    with torch.no_grad():
        prompt = s.pool(s.query(obs.clone()))[keys.PROMPT]
    lp = cfg.prompt.prompt_length
    other = prompt.clone()
    other[:, :, lp:] += torch.randn_like(other[:, :, lp:])
    model = policy.model
    x, t = torch.randn(B, cfg.policy.horizon, A), torch.full((B,), 5)
    c = torch.randn(B, model.n_cond_tokens, cfg.policy.d_model)
    with torch.no_grad():
        out, out2 = model(x, t, c, prompt), model(x, t, c, other)
        same_self = model.encode_condition(c, other).prompt_kv[0][0]
    assert not torch.allclose(out, out2, atol=1e-4)
    assert torch.equal(same_self, model.encode_condition(c, prompt).prompt_kv[0][0])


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
    assert with_grad == NEWEST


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
    from ppl_rl.config import FINE_TUNE_LR, LIFELONG_LR

    expected = FINE_TUNE_LR if method in ("sequential", "er") else LIFELONG_LR[method]
    assert {g["lr"] for g in default} == {expected}
    cfg2 = load_config(["profile=smoke", f"method={method}", "prompt.delta_rank=0", "train.lr_lifelong=0.0123"])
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
    assert pretraining_kin("ppl") == ["ppl", "ppl_alg1"] and pretraining_kin("moe") == ["moe"]
    assert pretraining_kin("ppl_xattn") == ["ppl_xattn"]  # another architecture
    families = {pretraining_settings({"method": m})["pretraining"] for m in ("multitask", "sequential", "er", "lora")}
    assert families == {"multitask"}
    assert pretraining_settings({"method": "gone"})["pretraining"] == "gone"  # a method no longer here
    # The prompts' rate is a pre-training setting only where prompts pre-train.
    for method, reads in [("sequential", False), ("er", False), ("moe", False), ("ppl_no_pretrain_prompts", False),
                          ("ppl", True), ("ppl_text", True), ("ppl_alg1", True)]:
        settings = pretraining_settings({"method": method, "train": {"lr_prompt": 3e-3, "lr_backbone": 3e-3}})
        assert ("train.lr_prompt" in settings) is reads and "train.lr_backbone" in settings, method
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


@pytest.mark.parametrize("method", METHODS)
def test_freezing_parameters_does_not_change_what_the_policy_computes(method):
    # A skill learned while the backbone trains is evaluated again after a later stage has frozen
    # it: the same weights must give the same bits. torch's matmul takes another path (other
    # rounding) for a non-contiguous input when the weight requires grad, even under no_grad;
    # a prefix prompt's halves are such an input. The default width (128) with prompts of 8
    # tokens takes the other path; the smoke width (64) does not.
    cfg = load_config(["profile=smoke", f"method={method}", "prompt.delta_rank=0", "policy.d_model=128"])
    s = make_strategy(cfg, S, A, DT, _stats())
    s.setup_pretrain()
    s.register_skill("grasp_cube", 0)
    batch = _batch(cfg, skill_id=0)

    def chunks():
        out = {}
        for mode in s.eval_modes():
            actor = s.eval_policy(torch.nn.Identity(), "grasp_cube", 0, mode=mode, seed=0).module[-1]
            with torch.no_grad():
                out[mode] = actor(batch.clone())[keys.ACTION_CHUNK]
        return out

    trainable = chunks()
    s.modules.requires_grad_(False)
    frozen = chunks()
    for mode in trainable:
        assert torch.equal(trainable[mode], frozen[mode]), mode


@pytest.mark.parametrize(("part", "prefixes"), [
    ("state_encoder", ("policy.state_encoder.",)),
    ("text_proj", ("policy.text_proj.",)),
    ("cond_encoder", ("policy.model.cond_encoder.", "policy.model.cond_pos_emb")),
    ("cross_attn", tuple(f"policy.model.layers.{i}.{m}" for i in range(2) for m in ("norm2.", "cross_attn."))),
    ("final", ("policy.model.ln_f.", "policy.model.head.")),
])
def test_unfreeze_diagnostic_trains_the_new_components_and_exactly_the_named_part(part, prefixes):
    cfg = load_config(["profile=smoke", "method=ppl", "prompt.delta_rank=0", f"prompt.unfreeze=[{part}]"])
    s = make_strategy(cfg, S, A, DT, _stats())
    s.setup_pretrain()
    s.register_skill("grasp_cube", 0)
    groups = s.setup_stage(1, "grasp_banana", 4)
    with_grad, trainable = _grads(s, cfg, groups)
    newest = NEWEST
    part_params = {n for n, _ in s.modules.named_parameters() if n.startswith(prefixes)}
    assert part_params and trainable == newest | part_params
    assert with_grad <= trainable and with_grad & part_params
    assert groups[-1]["lr"] == FINE_TUNE_LR
    # the pre-trained components stay frozen
    assert not any(n.startswith(("pool.P.0", "pool.K.0", "pool.A.0", "query.")) for n in trainable)


def test_unfreeze_backbone_trains_the_whole_policy_and_is_refused_outside_frozen_ppl():
    cfg = load_config(["profile=smoke", "method=ppl", "prompt.delta_rank=0", "prompt.unfreeze=[backbone]"])
    s = make_strategy(cfg, S, A, DT, _stats())
    s.setup_pretrain()
    s.register_skill("grasp_cube", 0)
    groups = s.setup_stage(1, "grasp_banana", 4)
    _, trainable = _grads(s, cfg, groups)
    assert {n for n, _ in s.modules.named_parameters() if n.startswith("policy.")} <= trainable
    for method in ("lora", "sequential", "ppl_alg1"):
        with pytest.raises(ValueError, match="prompt.unfreeze"):
            load_config(["profile=smoke", f"method={method}", "prompt.unfreeze=[state_encoder]"])
    with pytest.raises(ValueError, match="unknown part 'encoder'"):
        load_config(["profile=smoke", "prompt.unfreeze=[encoder]"])


def test_state_maps_train_in_lifelong_stages_only_and_reach_the_policy():
    cfg = load_config(["profile=smoke", "method=ppl", "prompt.delta_rank=0", "prompt.state_map=true"])
    s = make_strategy(cfg, S, A, DT, _stats())
    groups = s.setup_pretrain()
    _, trainable = _grads(s, cfg, groups, skill_id=0)
    assert "pool.P.0" in trainable and "pool.O.0" not in trainable  # pre-training: maps stay 0
    s.register_skill("grasp_cube", 0)
    groups = s.setup_stage(1, "grasp_banana", 4)
    with_grad, trainable = _grads(s, cfg, groups)
    newest = {f"pool.{x}.1" for x in ("P", "K", "A", "O")}
    assert with_grad == trainable == newest  # the map's gradient comes through the policy
    per_component = (cfg.policy.n_layers * cfg.prompt.prompt_length * cfg.policy.d_model
                     + 2 * cfg.prompt.query_dim + S * S)
    assert s.trainable_parameters() == cfg.prompt.m_new * per_component
    for method in ("lora", "sequential", "multitask"):
        with pytest.raises(ValueError, match="prompt.state_map"):
            load_config(["profile=smoke", f"method={method}", "prompt.state_map=true"])


def test_token_maps_train_in_lifelong_stages_only_and_reach_the_policy():
    cfg = load_config(["profile=smoke", "method=ppl", "prompt.delta_rank=0", "prompt.state_map=true",
                       "prompt.token_map=true"])
    s = make_strategy(cfg, S, A, DT, _stats())
    _, trainable = _grads(s, cfg, s.setup_pretrain(), skill_id=0)
    assert "pool.P.0" in trainable and not {"pool.O.0", "pool.T.0"} & trainable  # maps stay 0
    s.register_skill("grasp_cube", 0)
    groups = s.setup_stage(1, "grasp_banana", 4)
    assert [g["lr"] for g in groups] == [cfg.train.lr_lifelong, cfg.prompt.token_map_lr]
    assert groups[1]["params"] == [s.pool.T[1]]
    with_grad, trainable = _grads(s, cfg, groups)
    assert with_grad == trainable == {f"pool.{x}.1" for x in ("P", "K", "A", "O", "T")}
    d = cfg.policy.d_model
    per_component = (cfg.policy.n_layers * cfg.prompt.prompt_length * d + 2 * cfg.prompt.query_dim
                     + S * S + d * d)
    assert s.trainable_parameters() == cfg.prompt.m_new * per_component
    with pytest.raises(ValueError, match="prompt.token_map"):
        load_config(["profile=smoke", "method=lora", "prompt.token_map=true"])


@pytest.mark.parametrize("method", ["multitask", "lora", "ppl"])
def test_entity_state_encoder_gives_one_token_per_entity_and_step(method):
    from ppl_rl.envs.entities import tabletop_entities

    cfg = load_config(["profile=smoke", f"method={method}", "prompt.delta_rank=0", "policy.state_encoder=entity"])
    s = make_strategy(cfg, S, A, DT, _stats())
    n_entities = len(tabletop_entities())
    assert s.policy.config.n_cond_tokens == cfg.policy.n_obs_steps * n_entities + 1
    groups = s.setup_pretrain()
    with_grad, _ = _grads(s, cfg, groups, skill_id=0)
    assert any(n.startswith("policy.state_encoder.type_emb") for n in with_grad)
    with pytest.raises(ValueError, match="policy.state_encoder=entity: reads the privileged state"):
        load_config(["profile=smoke", "policy.state_encoder=entity", "policy.state=proprio"])


@pytest.mark.parametrize(("targets", "must", "must_not"), [
    ("attention", ("self_attn.q_proj", "cross_attn.out_proj"), ("ffn.", "state_encoder", "head")),
    ("attention_ffn", ("self_attn.k_proj", "ffn.fc1"), ("state_encoder", "head")),
    ("all", ("self_attn.v_proj", "ffn.fc2", "state_encoder.", "text_proj.proj", "head"), ()),
])
def test_lora_target_sets_adapt_the_named_layers_and_train_only_the_new_adapter(targets, must, must_not):
    cfg = load_config(["profile=smoke", "method=lora", f"baseline.lora_targets={targets}"])
    s = make_strategy(cfg, S, A, DT, _stats())
    s.setup_pretrain()
    groups = s.setup_stage(1, "grasp_banana", 4)
    s.register_skill("grasp_banana", 4)
    with_grad, trainable = _grads(s, cfg, groups)
    adapted = {n.rsplit(".lora_", 1)[0] for n in trainable}
    assert all(any(m in a for a in adapted) for m in must), adapted
    assert not any(m in a for a in adapted for m in must_not), adapted
    assert trainable == {n for n, _ in s.modules.named_parameters() if "lora_" in n and ".grasp_banana." in n}
    assert with_grad <= trainable


def test_condition_layers_take_prompts_and_lora_and_freeze_with_the_backbone():
    # policy.n_cond_layers: PPL's components carry one more prompt per condition layer; a stage
    # trains only them, and their prompts reach the loss through the condition layers; LoRA's
    # attention adapters cover the condition layers' self-attention too.
    cfg = load_config(["profile=smoke", "method=ppl", "prompt.delta_rank=0", "policy.n_cond_layers=1"])
    s = make_strategy(cfg, S, A, DT, _stats())
    assert s.pool.n_layers == cfg.policy.n_layers + 1
    s.setup_pretrain()
    s.register_skill("grasp_cube", 0)
    groups = s.setup_stage(1, "grasp_banana", 4)
    with_grad, trainable = _grads(s, cfg, groups)
    assert with_grad == trainable == NEWEST
    g = s.pool.P[1].grad.reshape(cfg.prompt.m_new, cfg.policy.n_layers + 1, -1)
    assert g[:, 0].abs().sum() > 0  # the condition layer's prompts learn
    cfg = load_config(["profile=smoke", "method=lora", "policy.n_cond_layers=1"])
    s = make_strategy(cfg, S, A, DT, _stats())
    s.setup_pretrain()
    groups = s.setup_stage(1, "grasp_banana", 4)
    s.register_skill("grasp_banana", 4)
    with_grad, trainable = _grads(s, cfg, groups)
    assert any("cond_layers.0.self_attn.q_proj" in n for n in with_grad), trainable
    with pytest.raises(Exception, match="policy.n_cond_layers"):
        load_config(["method=ppl_xattn", "policy.n_cond_layers=1"])


def test_weight_deltas_train_with_the_new_components_at_their_own_rate():
    # prompt.delta_rank: a stage's new components carry self-attention weight deltas; the stage
    # trains exactly them beside the prompts (DB starts at zero, so DA has no gradient yet), at
    # prompt.delta_lr; pre-training has none.
    cfg = load_config(["profile=smoke", "method=ppl", "prompt.delta_rank=2", "prompt.delta_lr=5e-4"])
    s = make_strategy(cfg, S, A, DT, _stats())
    s.setup_pretrain()
    assert s.pool.delta_chunks == []
    s.register_skill("grasp_cube", 0)
    groups = s.setup_stage(1, "grasp_banana", 4)
    assert s.pool.delta_chunks == [1]
    with_grad, trainable = _grads(s, cfg, groups)
    assert trainable == NEWEST | {"pool.DA.1", "pool.DB.1"}
    assert with_grad == NEWEST | {"pool.DB.1"}
    (delta_group,) = [g for g in groups if any(p is s.pool.DB["1"] for p in g["params"])]
    assert delta_group["lr"] == 5e-4 and len(delta_group["params"]) == 2
    for bad in (["method=lora", "prompt.delta_rank=2"], ["method=ppl_no_pretrain_prompts", "prompt.delta_rank=2"],
                ["method=ppl", "prompt.delta_rank=-1"], ["method=ppl", "prompt.delta_rank=0", "prompt.delta_mix=mean"]):
        with pytest.raises(Exception, match="prompt.delta_rank"):
            load_config(bad)


def test_ppl_defaults_carry_mean_mixed_weight_deltas():
    # PPL's default lifelong components carry rank-2 weight deltas mixed by 1 / n at 1e-2
    # (docs/PPL.md, section 5); the methods that read none resolve to none, and
    # ppl_rl.config.EARLIER_PPL gives back the pool of the earlier figures.
    from ppl_rl.config import EARLIER_PPL

    for method in ("ppl", "ppl_text", "ppl_alg1"):
        q = load_config([f"method={method}"]).prompt
        assert (q.delta_rank, q.delta_mix, q.delta_lr) == (2, "mean", 1e-2)
        assert load_config([f"method={method}", "prompt.delta_rank=2", "prompt.delta_lr=1e-2",
                            "prompt.delta_mix=mean"]) == load_config([f"method={method}"])
    for method in ("sequential", "er", "lora", "ppl_no_pretrain_prompts"):
        q = load_config([f"method={method}"]).prompt
        assert (q.delta_rank, q.delta_mix, q.delta_lr) == (0, "alpha", 1e-3)
    q = load_config(["method=ppl", *EARLIER_PPL]).prompt
    assert (q.delta_rank, q.delta_mix, q.delta_lr) == (0, "alpha", 1e-3)  # what runs made before stored
    assert load_config(["method=ppl", "prompt.delta_rank=1"]).prompt.delta_mix == "mean"
    assert load_config(["method=ppl", "prompt.delta_mix=alpha"]).prompt.delta_rank == 2
