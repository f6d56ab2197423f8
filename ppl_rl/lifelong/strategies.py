"""The methods of the comparison, one strategy each, on one shared backbone.

A strategy owns the trainable modules of a method and decides, per stage, which parameters train,
which data they see (ER's replay buffers included), how an old skill is evaluated, which runs share
its pre-training and what it reports beyond success (prompt weights). Everything else (data,
budget, evaluation, checkpoints) is the stage loop's (:mod:`ppl_rl.lifelong.loop`), identical for
every method, which asks the strategy rather than testing the method's name.

=============================  ===================  ===================  =================
method                         pre-training         new skill            sees old data
=============================  ===================  ===================  =================
``multitask``                  backbone             (none)               n/a
``moe``                        backbone + experts   (none)               n/a
``sequential``                 backbone             fine-tune all        no
``er``                         backbone             fine-tune all        bounded replay
``lora``                       backbone             new adapter only     no
``ppl``                        backbone + prompts   new components only  no
``ppl_text``                   as ``ppl``, text-only prompt query
``ppl_no_pretrain_prompts``    backbone only        new components only  no
``ppl_alg1``                   as ``ppl``           new components +     no
                                                    backbone (lower lr)
``ppl_xattn``                  as ``ppl``, prompts also prefix the condition tokens
=============================  ===================  ===================  =================
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn

from ppl_rl import keys
from ppl_rl.config import LIFELONG_LR, METHODS, Config, policy_module_settings
from ppl_rl.envs.entities import state_entities
from ppl_rl.modules.actor import ChunkDiffusionActor, DiffusionPolicy, DiffusionPolicyConfig
from ppl_rl.modules.attention import projection_rms
from ppl_rl.modules.lora import DEFAULT_LORA_TARGETS, TaskLoRA
from ppl_rl.modules.prompt_pool import PrimitivePromptPool
from ppl_rl.modules.query import MotionAwareQuery
from ppl_rl.objectives.diffusion import DiffusionLoss
from ppl_rl.seeds import REPLAY_SEED_FACTOR

ParamGroups = list[dict[str, Any]]


class Strategy:
    """Base class: a diffusion-transformer backbone trained on every stage's data.

    Args:
        cfg: the experiment configuration.
        state_dim: state width of the suite.
        action_dim: action width of the suite.
        text_dim: width of the frozen text embedding.
        stats: normalisation statistics (``{STATE: ..., ACTION: ...}``) of the pre-training data.
    """

    name = "multitask"
    #: Methods with the same family pre-train with the same computation (modules, loss,
    #: parameters), so a run may copy the pre-training of another (``pretrain_from``).
    pretrain_family = "multitask"
    #: Whether the method has a lifelong stage.
    lifelong = False
    #: Whether the method uses primitive prompts.
    uses_prompts = False
    #: What the prompt query reads (``text`` or ``text_flow``), for figure labels; ``None``
    #: without prompts.
    prompt_query_type: str | None = None
    ffn = "mlp"
    #: What a prompt prefixes (:data:`~ppl_rl.modules.transformer.PROMPT_TARGETS`).
    prompt_targets = "self"

    def __init__(self, cfg: Config, state_dim: int, action_dim: int, text_dim: int, stats: dict) -> None:
        self.cfg = cfg
        self.policy = DiffusionPolicy(
            DiffusionPolicyConfig(
                state_dim=state_dim,
                action_dim=action_dim,
                text_dim=text_dim,
                ffn=self.ffn,
                n_experts=cfg.baseline.moe_experts,
                moe_top_k=cfg.baseline.moe_top_k,
                prompt_placement=cfg.prompt.placement,
                prompt_targets=self.prompt_targets,
                image_shape=(3, cfg.env.image_size, cfg.env.image_size) if cfg.policy.use_image else None,
                state_entities=state_entities(cfg.env.suite) if cfg.policy.state_encoder == "entity" else None,
                **policy_module_settings(cfg.policy),
            )
        )
        self.policy.set_normalization_stats(stats)
        self.modules = nn.ModuleDict({"policy": self.policy})
        self.loss_module = DiffusionLoss(self.policy, prompt_module=self.prompt_module())

    @classmethod
    def reads_flow(cls, cfg: Config) -> bool:
        """Whether the method's policy reads optical flow (its datasets and envs then provide it)."""
        return False

    @property
    def learn_mode(self) -> str:
        """Mode of the evaluations made while a skill is learned (FWT checkpoints, digests).

        ``scoped`` for prompt methods: a skill is registered with the pool when its stage starts,
        so its scope is every component and the later ``scoped`` evaluations of that skill repeat
        the very same arithmetic (BWT exactly 0). Other methods have one mode, ``open``.
        """
        return "scoped" if self.uses_prompts else "open"

    def eval_modes(self) -> list[str]:
        """The inference modes old skills are evaluated in: ``prompt.modes``, or ``open`` only
        for methods without prompts."""
        return list(self.cfg.prompt.modes) if self.uses_prompts else ["open"]

    # ------------------------------------------------------------------ structure
    def prompt_module(self) -> TensorDictModuleBase | None:
        """TensorDict module writing ``PROMPT`` from a batch, or ``None`` (no prompts)."""
        return None

    def setup_pretrain(self) -> ParamGroups:
        """Prepare pre-training; returns the optimiser's parameter groups."""
        self.modules.requires_grad_(True)
        return [{"params": list(self.policy.parameters()), "lr": self.cfg.train.lr_backbone}]

    def lifelong_lr(self, default: float) -> float:
        """Learning rate of what a lifelong stage trains: ``train.lr_lifelong`` if set, else the
        method's :data:`~ppl_rl.config.LIFELONG_LR`, else ``default`` (the backbone's)."""
        lr = self.cfg.train.lr_lifelong
        return float(LIFELONG_LR.get(self.name, default) if lr is None else lr)

    def setup_stage(self, stage: int, skill: str, skill_id: int, data: Any = None) -> ParamGroups:
        """Prepare lifelong stage ``stage`` (1-based) learning ``skill``; returns parameter groups.

        ``data`` is the stage's training data (``sample``, ``state_dict``), for initialisations
        that read it (PPL's ``prompt.new_init=query``), or ``None`` where only the structure
        matters (weights loaded next). Called again, in order, when a run is resumed, so it must
        only change structure in a deterministic way (initialisations are seeded; reading the data
        leaves its sampling state as it was).
        """
        raise NotImplementedError(f"method {self.name!r} has no lifelong stage")

    def register_skill(self, skill: str, skill_id: int) -> None:
        """Record that ``skill`` is learned with the current structure.

        Called after pre-training for the pre-training skills, and right after :meth:`setup_stage`
        for a lifelong skill (its prompt scope is then every component, the new ones included).
        """

    # ------------------------------------------------------------------ training
    def train_data(self, stage: int, skill: str, current: Any) -> Any:
        """The sampler of a lifelong stage; only the current skill's data by default."""
        return current

    def learned(self, datasets: Sequence[Any]) -> None:
        """Called when the skills of ``datasets`` are learned: the pre-training skills when the
        lifelong sequence starts, then each stage's skill once its stage is trained (and when a
        resumed run passes it again). Nothing to keep by default; ER keeps bounded replay."""

    def stage_facts(self) -> dict[str, Any]:
        """Method-specific facts added to the results entry of the stage just learned (ER's
        ``replay_bytes``); none by default."""
        return {}

    def loss(self, batch: TensorDictBase) -> TensorDictBase:
        return self.loss_module(batch)

    def trainable_parameters(self) -> int:
        return sum(p.numel() for p in self.modules.parameters() if p.requires_grad)

    # ------------------------------------------------------------------ evaluation
    def eval_policy(self, text_module: nn.Module, skill: str, skill_id: int, mode: str = "open",
                    seed: int | None = None) -> TensorDictSequential:
        """A TensorDict policy for ``skill``: text embedding, then the (prompted) actor.

        Args:
            text_module: the frozen :class:`~ppl_rl.modules.text.TextEmbedding`.
            skill: skill name (selects the LoRA adapter).
            skill_id: the skill's index (selects the prompt scope in ``scoped`` mode).
            mode: ``"open"`` or ``"scoped"`` (prompt methods).
            seed: seed of the actor's sampling generator.
        """
        actor = ChunkDiffusionActor(self.policy, prompt_module=self._eval_prompt_module(mode), seed=seed)
        return TensorDictSequential(text_module, actor)

    def _eval_prompt_module(self, mode: str) -> TensorDictModuleBase | None:
        return None

    def structure(self) -> dict[str, Any]:
        """Structural facts for results (components, adapters)."""
        return {}

    def prompt_weights(self, rollout: TensorDictBase) -> torch.Tensor | None:
        """The prompt-pool weights ``alpha`` ``[T, M]`` of the policy at every step of ``rollout``
        (``open`` mode, the paper's weight-response figure); ``None`` for methods without prompts."""
        return None

    def fingerprint(self, skill: str, skill_id: int, mode: str = "open") -> str:
        """sha256 of every tensor the policy of ``skill`` computes with (and how).

        Two equal fingerprints mean the evaluated function is the same to the last bit, so a
        seeded evaluation of it gives the same result: the stage loop then reuses the earlier
        evaluation instead of running it again (and says so in the results).
        """
        h = hashlib.sha256(f"{self.name}|{mode}".encode())
        for name, value in self._fingerprint_tensors(skill, skill_id, mode):
            h.update(name.encode())
            h.update(value.detach().cpu().contiguous().view(-1).view(torch.uint8).numpy().tobytes())
        return h.hexdigest()

    def _fingerprint_tensors(self, skill: str, skill_id: int, mode: str):
        for name, value in self.modules.state_dict().items():
            if isinstance(value, torch.Tensor):
                yield name, value


class MoEStrategy(Strategy):
    """Multi-task diffusion transformer whose feed-forwards are top-k routed experts."""

    name = "moe"
    pretrain_family = "moe"
    ffn = "moe"


class SequentialStrategy(Strategy):
    """Fine-tunes the whole backbone on each new skill, with no access to earlier data."""

    name = "sequential"
    lifelong = True

    def setup_stage(self, stage: int, skill: str, skill_id: int, data: Any = None) -> ParamGroups:
        groups = self.setup_pretrain()
        for g in groups:
            g["lr"] = self.lifelong_lr(g["lr"])
        return groups


class ERStrategy(SequentialStrategy):
    """Sequential fine-tuning mixed with bounded per-skill replay buffers of earlier skills."""

    name = "er"

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        #: One bounded in-memory buffer per learned skill, in learning order.
        self.replay: list[Any] = []

    def learned(self, datasets: Sequence[Any]) -> None:
        from ppl_rl.data.dataset import make_replay_subset

        b = self.cfg.baseline
        self.replay += [make_replay_subset(d, b.er_episodes_per_skill, seed=self.cfg.seed) for d in datasets]

    def stage_facts(self) -> dict[str, Any]:
        return {"replay_bytes": int(sum(r.nbytes() for r in self.replay))}

    def train_data(self, stage: int, skill: str, current: Any) -> Any:
        from ppl_rl.data.dataset import MultiSkillDataset

        earlier = self.replay
        if not earlier:
            return current
        frac = self.cfg.baseline.er_replay_fraction
        weights = [1.0 - frac] + [frac / len(earlier)] * len(earlier)
        # The replay buffers serve every later stage: reseeded per stage, so that a stage's batches
        # do not depend on the stages before it (nor on where a resumed run restarted).
        return MultiSkillDataset.from_datasets([current, *earlier], weights=weights,
                                               seed=self.cfg.seed * REPLAY_SEED_FACTOR + stage,
                                               reseed_datasets=True)


class LoRAStrategy(Strategy):
    """TAIL-style task-specific LoRA adapters on the attention projections.

    Pre-training trains the backbone (no adapter). Each lifelong skill gets its own adapter; only
    that adapter trains. At test time the skill's adapter is selected (pre-training skills run
    on the bare backbone), as TAIL does with known task identity.
    """

    name = "lora"
    lifelong = True

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.lora = lora_adapters(self.policy, self.cfg.baseline.lora_targets, self.cfg.baseline.lora_rank)
        self._training_skill: str | None = None

    def setup_stage(self, stage: int, skill: str, skill_id: int, data: Any = None) -> ParamGroups:
        self.modules.requires_grad_(False)  # encoders too, not only the transformer
        self.lora.add_adapter(skill)  # only the new adapter trains
        self._training_skill = skill
        params = list(self.lora.adapter_parameters(skill).values())
        return [{"params": params, "lr": self.lifelong_lr(self.cfg.train.lr_backbone)}]

    def eval_policy(self, text_module, skill, skill_id, mode="open", seed=None):
        # The adapter being trained stays trainable (evaluation of FWT checkpoints mid-stage).
        self.lora.use(skill, trainable=skill == self._training_skill)
        return super().eval_policy(text_module, skill, skill_id, mode, seed)

    def structure(self) -> dict[str, Any]:
        return {"adapters": list(self.lora.adapters)}

    def _fingerprint_tensors(self, skill: str, skill_id: int, mode: str):
        # A skill's policy reads the backbone and its own adapter only (none for pre-training skills).
        yield from self.lora.tensors_used_by(super()._fingerprint_tensors(skill, skill_id, mode), skill)


def lora_adapters(policy: DiffusionPolicy, targets: str, rank: int) -> TaskLoRA:
    """The :class:`TaskLoRA` of ``baseline.lora_targets=targets`` over ``policy``.

    ``attention`` adapts the transformer's attention projections (:data:`DEFAULT_LORA_TARGETS`,
    injected into ``policy.model`` as before the setting existed, so parameter names and
    fingerprints are unchanged); the wider sets adapt the named linear layers of the whole policy.
    """
    if targets == "attention":
        return TaskLoRA(policy.model, rank=rank)
    linear = [name for name, m in policy.named_modules() if isinstance(m, nn.Linear)]
    if targets == "attention_ffn":
        linear = [n for n in linear if re.fullmatch(DEFAULT_LORA_TARGETS, n) or re.fullmatch(r".*layers\.\d+\.ffn\..*", n)]
    pattern = "|".join(re.escape(n) for n in linear)
    return TaskLoRA(policy, rank=rank, target_modules=f"^({pattern})$")


class PPLStrategy(Strategy):
    """Primitive Prompt Learning: a motion-aware query weighs an expandable prompt pool.

    Pre-training trains backbone, query network and ``M_pre`` components jointly; each lifelong
    skill appends ``M_new`` components (orthogonal to the others) and trains only those.
    """

    name = "ppl"
    pretrain_family = "ppl"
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
            n0, n_layers=cfg.policy.n_layers, prompt_length=length, embed_dim=cfg.policy.d_model,
            query_dim=pc.query_dim, seed=cfg.seed, prompt_init_std=initial_prompt_std(cfg),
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
            groups.append({"params": list(self.pool.parameters()), "lr": self.cfg.train.lr_prompt})
        else:
            self.query.requires_grad_(False)
            self.pool.requires_grad_(False)
        return groups

    def setup_stage(self, stage: int, skill: str, skill_id: int, data: Any = None) -> ParamGroups:
        self.modules.requires_grad_(False)
        if self.pool_active:
            self.pool.expand(self.cfg.prompt.m_new, **self._new_component_init(data))
        else:
            # Without pre-trained prompts the first lifelong stage trains the initial chunk
            # (and the query network, which nothing has trained yet); later stages expand.
            self.query.requires_grad_(True)
            self.pool_active = True
        self.pool.freeze_old()
        params = [p for p in self.pool.parameters() if p.requires_grad]
        lr = self.lifelong_lr(self.cfg.train.lr_backbone)
        groups = [{"params": params, "lr": lr}]
        q = [p for p in self.query.parameters() if p.requires_grad]
        if q:
            groups.append({"params": q, "lr": lr})
        extra = self.unfrozen_parameters()
        if extra:
            groups.append({"params": extra, "lr": self.cfg.train.lr_backbone})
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
            "cond_encoder": [model.cond_encoder],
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

    def _new_component_init(self, data: Any) -> dict[str, Any]:
        """``PrimitivePromptPool.expand`` settings of a stage's new components."""
        if self.cfg.prompt.placement == "post_proj":
            # At the RMS of the projected keys and values the prompts sit beside, as trained.
            attn = [m for layer in self.policy.model.layers for m in (layer.self_attn, layer.cross_attn)
                    if self.prompt_targets == "self_cross" or m is layer.self_attn]
            init = {"prompt_init_std": projection_rms(*(lin for a in attn for lin in (a.k_proj, a.v_proj)))}
        else:
            init = {}
        if self.cfg.prompt.new_init == "query" and data is not None:
            init["query"] = self.mean_query(data)
        return init

    def mean_query(self, data: Any, n: int = 256) -> torch.Tensor:
        """Mean prompt query ``[Dq]`` over ``n`` training windows of ``data``; the data's sampling
        state is left as it was (the stage's batches do not change)."""
        state = data.state_dict()
        batch = data.sample(n)
        data.load_state_dict(state)
        with torch.no_grad():
            return self.query(batch)[keys.PROMPT_QUERY].mean(0)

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
        for name, value in super()._fingerprint_tensors(skill, skill_id, mode):
            if name.startswith(("pool.", "query.")):
                if not uses_pool or name.endswith("_extra_state"):
                    continue
                if name.startswith("pool.") and int(name.rsplit(".", 1)[-1]) >= n_chunks:
                    continue
            yield name, value


class PPLTextStrategy(PPLStrategy):
    """PPL ablation: the prompt query sees the instruction only (no optical flow)."""

    name = "ppl_text"
    pretrain_family = "ppl_text"
    query_type = "text"


class PPLNoPretrainStrategy(PPLStrategy):
    """PPL ablation: the backbone is pre-trained without prompts; prompts start at lifelong."""

    name = "ppl_no_pretrain_prompts"
    pretrain_family = "ppl_no_pretrain_prompts"
    pretrain_prompts = False


class PPLAlg1Strategy(PPLStrategy):
    """PPL variant, Algorithm 1's reading ("update p and model parameters"): a lifelong stage
    trains the new components and the backbone, the latter at ``train.lr_lifelong_backbone``.
    Old skills' policies change with the backbone, so scoped BWT is no longer 0 by construction."""

    name = "ppl_alg1"
    pretrain_family = "ppl"

    def setup_stage(self, stage: int, skill: str, skill_id: int, data: Any = None) -> ParamGroups:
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


def initial_prompt_std(cfg: Config) -> float:
    """Per-entry std of the pool's initial prompts for ``prompt.placement``: 0.02 unnormalised
    before the projections (the earlier default), 1 before them with the LayerNorm (the tokens'
    scale there; the norm makes the forward pass independent of it), and after them the RMS of
    projected unit-variance tokens at the backbone's initialisation (weights N(0, 0.02^2), zero
    biases: 0.02 sqrt(d_model))."""
    placement = cfg.prompt.placement
    if placement == "pre_proj_raw":
        return 0.02
    if placement == "pre_proj":
        return 1.0
    return 0.02 * cfg.policy.d_model ** 0.5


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


STRATEGIES: dict[str, type[Strategy]] = {
    "multitask": Strategy,
    "moe": MoEStrategy,
    "sequential": SequentialStrategy,
    "er": ERStrategy,
    "lora": LoRAStrategy,
    "ppl": PPLStrategy,
    "ppl_text": PPLTextStrategy,
    "ppl_no_pretrain_prompts": PPLNoPretrainStrategy,
    "ppl_alg1": PPLAlg1Strategy,
    "ppl_xattn": PPLCrossStrategy,
}
assert set(STRATEGIES) == set(METHODS)


def strategy_class(method: str) -> type[Strategy]:
    """The strategy class of ``method`` (for what is known before a strategy is built).

    Raises:
        ValueError: unknown method; the message lists the valid ones.
    """
    if method not in STRATEGIES:
        raise ValueError(f"unknown method {method!r}; valid: {', '.join(STRATEGIES)}")
    return STRATEGIES[method]


def pretraining_kin(method: str) -> list[str]:
    """The methods whose pre-training is that of ``method`` (same family), ``method`` first."""
    family = strategy_class(method).pretrain_family
    return [method] + [m for m, cls in STRATEGIES.items() if cls.pretrain_family == family and m != method]


def make_strategy(cfg: Config, state_dim: int, action_dim: int, text_dim: int, stats: dict) -> Strategy:
    """Builds the strategy of ``cfg.method``."""
    strategy = strategy_class(cfg.method)(cfg, state_dim, action_dim, text_dim, stats)
    strategy.modules.to(cfg.device)
    return strategy


def unit_stats(state_dim: int, action_dim: int) -> dict:
    """Normalisation statistics of range [-1, 1], mean 0 and std 1: for a policy that has not seen
    data (its initial weights), in benchmarks, tests and composition examples."""
    ones = {"min": -torch.ones(state_dim), "max": torch.ones(state_dim), "mean": torch.zeros(state_dim),
            "std": torch.ones(state_dim)}
    return {keys.STATE: ones, keys.ACTION: {k: v[:action_dim] for k, v in ones.items()}}


def initial_strategy(cfg: Config, text_dim: int, skills: dict[str, int], state_dim: int, action_dim: int) -> Strategy:
    """The strategy of ``cfg.method`` with its initial weights (:func:`unit_stats`), ``skills``
    (``{name: index}``) registered after pre-training, in eval mode.

    What the measurements of evaluation cost need: that cost does not depend on the weights.
    """
    strategy = make_strategy(cfg, state_dim, action_dim, text_dim, unit_stats(state_dim, action_dim))
    strategy.setup_pretrain()
    for name, index in skills.items():
        strategy.register_skill(name, index)
    strategy.modules.eval()
    return strategy
