"""Primitive Prompt Learning and its ablations and variants (``ppl*`` methods)."""

from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from ppl_rl import keys
from ppl_rl.config import FINE_TUNE_LR, Config
from ppl_rl.lifelong.strategies.base import ParamGroups, Strategy, TrainingData
from ppl_rl.lifelong.strategies.fingerprint import pool_tensors_used
from ppl_rl.lifelong.strategies.prompt_init import initial_prompt_std, mean_query, new_component_std
from ppl_rl.modules.prompt_pool import PrimitivePromptPool
from ppl_rl.modules.query import MotionAwareQuery
from ppl_rl.objectives.diffusion import DiffusionLoss


class PPLStrategy(Strategy):
    """Primitive Prompt Learning: a motion-aware query weighs an expandable prompt pool.

    Pre-training trains backbone, query network and ``M_pre`` components jointly; each lifelong
    skill appends ``M_new`` components (orthogonal to the others) and trains only those. With
    ``prompt.state_map`` a lifelong stage's components also carry maps of the normalised state
    (:class:`~ppl_rl.modules.prompt_pool.PrimitivePromptPool`, ``state_dim``), with
    ``prompt.token_map`` maps of the condition tokens (``token_dim``).
    """

    name = "ppl"
    pretrain_family = "ppl"
    pretrain_unread = ()
    lifelong = True
    uses_prompts = True
    query_type = "text_flow"
    pretrain_prompts = True

    def __init__(self, cfg: Config, state_dim: int, action_dim: int, text_dim: int, stats: dict) -> None:
        pc = cfg.prompt
        self.query = MotionAwareQuery(text_dim, pc.query_dim, query=self._query_type(cfg))
        n0 = pc.m_pre if self.pretrain_prompts else pc.m_new
        # A layer's prompt: the self-attention prefix, then (ppl_xattn) the condition-token prefix.
        length = pc.prompt_length * (2 if self.prompt_targets == "self_cross" else 1)
        self.pool = PrimitivePromptPool(
            n0, n_layers=cfg.policy.n_cond_layers + cfg.policy.n_layers, prompt_length=length,
            embed_dim=cfg.policy.d_model,
            query_dim=pc.query_dim, seed=cfg.seed, prompt_init_std=initial_prompt_std(cfg),
            state_dim=state_dim if pc.state_map else 0, state_map_mix=pc.state_map_mix,
            token_dim=cfg.policy.d_model if pc.token_map else 0,
            delta_rank=pc.delta_rank, delta_layers=cfg.policy.n_layers if pc.delta_rank else 0,
            delta_mix=pc.delta_mix,
        )
        #: The pool takes part once it holds trained components (always, with pre-trained prompts).
        self.pool_active = self.pretrain_prompts
        self._plain_loss: DiffusionLoss | None = None
        super().__init__(cfg, state_dim, action_dim, text_dim, stats)
        self.modules.update({"query": self.query, "pool": self.pool})

    @classmethod
    def _query_type(cls, cfg: Config) -> str:
        return cfg.prompt.query if cls.query_type == "text_flow" else cls.query_type

    @classmethod
    def reads_flow(cls, cfg: Config) -> bool:
        return cls._query_type(cfg) == "text_flow"

    @property
    def prompt_query_type(self) -> str:
        return self.query.query_type

    def prompt_weights(self, rollout: TensorDictBase) -> torch.Tensor:
        _, weights = self.pool.compute(self.query(rollout)[keys.PROMPT_QUERY])
        return weights

    def prompt_module(self) -> TensorDictModuleBase | None:
        return _PoolPrompt(self)

    def loss(self, batch: TensorDictBase) -> TensorDictBase:
        if not self.pool_active:  # pre-training of the no-pre-trained-prompts ablation
            if self._plain_loss is None:
                self._plain_loss = DiffusionLoss(self.policy)
            return self._plain_loss(batch)
        return self.loss_module(batch)

    def setup_pretrain(self) -> ParamGroups:
        self.modules.requires_grad_(True)
        groups = [{"params": list(self.policy.parameters()), "lr": self.cfg.train.lr_backbone}]
        if self.pretrain_prompts:
            groups[0]["params"] += list(self.query.parameters())
            # State and token maps (prompt.state_map, prompt.token_map) are what lifelong
            # components add: pre-training trains the encoders themselves, and its maps stay 0.
            maps = {id(p) for p in self.pool.map_parameters()}
            for p in self.pool.map_parameters():
                p.requires_grad_(False)
            groups.append({"params": [p for p in self.pool.parameters() if id(p) not in maps],
                           "lr": self.cfg.train.lr_prompt})
        else:
            self.query.requires_grad_(False)
            self.pool.requires_grad_(False)
        return groups

    def setup_stage(self, stage: int, skill: str, skill_id: int, data: TrainingData | None = None) -> ParamGroups:
        self.modules.requires_grad_(False)
        if self.pool_active:
            self.pool.expand(self.cfg.prompt.m_new, **self._new_component_init(data))
        else:
            # Without pre-trained prompts the first lifelong stage trains the initial chunk
            # (and the query network, which nothing has trained yet); later stages expand.
            self.query.requires_grad_(True)
            self.pool_active = True
        self.pool.freeze_old()
        own_rate = {id(p) for p in [*self.pool.T.parameters(), *self.pool.delta_parameters()]}  # groups below
        params = [p for p in self.pool.parameters() if p.requires_grad and id(p) not in own_rate]
        lr = self.lifelong_lr()
        groups = [{"params": params, "lr": lr}]
        if self.pool.token_dim:
            groups.append({"params": [p for p in self.pool.T.parameters() if p.requires_grad],
                           "lr": self.cfg.prompt.token_map_lr})
        if self.pool.delta_rank:
            groups.append({"params": [p for p in self.pool.delta_parameters() if p.requires_grad],
                           "lr": self.cfg.prompt.delta_lr})
        q = [p for p in self.query.parameters() if p.requires_grad]
        if q:
            groups.append({"params": q, "lr": lr})
        extra = self.unfrozen_parameters()
        if extra:
            groups.append({"params": extra, "lr": FINE_TUNE_LR})  # the backbone's fine-tuning rate
        return groups

    def unfrozen_parameters(self) -> list[nn.Parameter]:
        """The backbone parameters of ``prompt.unfreeze`` (the decomposition diagnostic), made
        trainable; none by default."""
        parts = self.cfg.prompt.unfreeze
        if not parts:
            return []
        policy, model = self.policy, self.policy.model
        layers = list(model.layers)
        modules = {
            "state_encoder": [policy.state_encoder, policy.image_encoder],
            "text_proj": [policy.text_proj],
            "cond_encoder": [model.cond_encoder, model.cond_layers],
            "cross_attn": [m for layer in layers for m in (layer.norm2, layer.cross_attn)],
            "self_attn": [m for layer in layers for m in (layer.norm1, layer.self_attn)],
            "ffn": [m for layer in layers for m in (layer.norm3, layer.ffn)],
            "final": [model.ln_f, model.head],
            "backbone": [policy],
        }
        params: dict[int, nn.Parameter] = {}
        for part in parts:
            for module in modules[part]:
                if module is not None:
                    params.update((id(p), p) for p in module.parameters())
        if "cond_encoder" in parts or "backbone" in parts:
            params[id(model.cond_pos_emb)] = model.cond_pos_emb
        out = list(params.values())
        for p in out:
            p.requires_grad_(True)
        return out

    def _new_component_init(self, data: TrainingData | None) -> dict[str, Any]:
        """``PrimitivePromptPool.expand`` settings of a stage's new components."""
        if self.cfg.prompt.placement == "post_proj":
            init = {"prompt_init_std": new_component_std(self.policy, self.prompt_targets)}
        else:
            init = {}
        if self.cfg.prompt.new_init == "query" and data is not None:
            init["query"] = self.mean_query(data)
        return init

    def mean_query(self, data: TrainingData, n: int = 256) -> torch.Tensor:
        """Mean prompt query ``[Dq]`` over ``n`` training windows of ``data``
        (:func:`~ppl_rl.lifelong.strategies.prompt_init.mean_query`)."""
        return mean_query(self.query, data, n)

    def register_skill(self, skill: str, skill_id: int) -> None:
        if self.pool_active:
            self.pool.register_skill(int(skill_id))

    def _eval_prompt_module(self, mode: str) -> TensorDictModuleBase | None:
        return _PoolPrompt(self, mode=mode)

    def structure(self) -> dict[str, Any]:
        return {"components": self.pool.num_components, "chunks": self.pool.chunk_sizes,
                "pool_active": self.pool_active}

    def _fingerprint_tensors(self, skill: str, skill_id: int, mode: str):
        uses_pool = self.pool_active and (mode == "open" or int(skill_id) in self.pool.skills)
        n_chunks = len(self.pool.chunk_sizes)
        if uses_pool and mode == "scoped":
            n_chunks = self.pool.chunks_in_scope(int(skill_id))
        return pool_tensors_used(super()._fingerprint_tensors(skill, skill_id, mode), uses_pool, n_chunks)


class PPLTextStrategy(PPLStrategy):
    """PPL ablation: the prompt query sees the instruction only (no optical flow)."""

    name = "ppl_text"
    pretrain_family = "ppl_text"
    query_type = "text"


class PPLNoPretrainStrategy(PPLStrategy):
    """PPL ablation: the backbone is pre-trained without prompts; prompts start at lifelong."""

    name = "ppl_no_pretrain_prompts"
    pretrain_family = "ppl_no_pretrain_prompts"
    pretrain_unread = ("train.lr_prompt",)
    pretrain_prompts = False


class PPLAlg1Strategy(PPLStrategy):
    """PPL variant, Algorithm 1's reading ("update p and model parameters"): a lifelong stage
    trains the new components and the backbone, the latter at ``train.lr_lifelong_backbone``.
    Old skills' policies change with the backbone, so scoped BWT is no longer 0 by construction."""

    name = "ppl_alg1"
    pretrain_family = "ppl"

    def setup_stage(self, stage: int, skill: str, skill_id: int, data: TrainingData | None = None) -> ParamGroups:
        groups = super().setup_stage(stage, skill, skill_id, data)
        self.policy.requires_grad_(True)
        return [*groups, {"params": list(self.policy.parameters()), "lr": self.cfg.train.lr_lifelong_backbone}]


class PPLCrossStrategy(PPLStrategy):
    """PPL variant: each layer's prompt also prefixes the cross-attention's condition tokens
    (the observation and text), which the self-attention prefix never reaches; the pool's
    prompts are twice ``prompt.prompt_length`` long (self half, cross half)."""

    name = "ppl_xattn"
    pretrain_family = "ppl_xattn"
    prompt_targets = "self_cross"


class _PoolPrompt(TensorDictModuleBase):
    """Query network then prompt pool in ``mode``, as one module writing ``PROMPT`` (or nothing
    when the pool does not take part yet)."""

    def __init__(self, strategy: PPLStrategy, mode: str = "open") -> None:
        super().__init__()
        self.strategy = strategy
        self.mode = mode
        self.in_keys = list(strategy.query.in_keys) + ([strategy.pool.scope_key] if mode == "scoped" else [])
        self.out_keys = list(strategy.pool.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        s = self.strategy
        if not s.pool_active:
            return tensordict
        if self.mode == "scoped":
            # Skills learned before the pool took part (pre-training skills of the
            # no-pre-trained-prompts ablation) run without prompts, as they were learned.
            skill = tensordict.get(s.pool.scope_key)
            known = [int(v) in s.pool.skills for v in skill.reshape(-1).tolist()]
            if not any(known):
                return tensordict
            if not all(known):
                raise ValueError("a scoped batch mixes skills with and without prompts; evaluate them apart")
        return s.pool(s.query(tensordict), mode=self.mode)

