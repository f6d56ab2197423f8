"""The strategy interface and the multi-task method: what every method shares.

:class:`Strategy` is abstract: a method says how a lifelong stage trains (:meth:`Strategy.setup_stage`);
:class:`MultitaskStrategy` (``multitask``) is the method without lifelong stages. The other methods
are in :mod:`~ppl_rl.lifelong.strategies.baselines` and :mod:`~ppl_rl.lifelong.strategies.ppl`.
"""

from __future__ import annotations

import abc
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from torch import nn

from ppl_rl.config import Config, policy_module_settings, resolve_lifelong_lr
from ppl_rl.envs.entities import state_entities
from ppl_rl.lifelong.strategies.fingerprint import state_tensors, tensor_fingerprint
from ppl_rl.modules.actor import ChunkDiffusionActor, DiffusionPolicy, DiffusionPolicyConfig
from ppl_rl.modules.flow import DeferredFlow
from ppl_rl.objectives.diffusion import DiffusionLoss

if TYPE_CHECKING:
    from ppl_rl.data.dataset import DemoDataset

ParamGroups = list[dict[str, Any]]


@runtime_checkable
class TrainingData(Protocol):
    """The training data of a phase, as a strategy and the trainer see it: a seeded sampler of
    windows whose sampling state can be saved and restored (a resumed run draws the same batches).

    :class:`~ppl_rl.data.dataset.DemoDataset` (one skill) and
    :class:`~ppl_rl.data.dataset.MultiSkillDataset` (several, weighted: pre-training, ER) are two.
    """

    def sample(self, batch_size: int) -> TensorDictBase:
        """``batch_size`` training windows."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """The sampling state (generators)."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores a sampling state of :meth:`state_dict`."""
        ...

    def nbytes(self) -> int:
        """Bytes the data holds in memory."""
        ...


class Strategy(abc.ABC):
    """Base class of the methods: a diffusion-transformer backbone, trained on the pre-training
    data; a method defines how a lifelong stage trains (:meth:`setup_stage`).

    Args:
        cfg: the experiment configuration.
        state_dim: state width of the suite.
        action_dim: action width of the suite.
        text_dim: width of the frozen text embedding.
        stats: normalisation statistics (``{STATE: ..., ACTION: ...}``) of the pre-training data.
    """

    #: The method (a key of :data:`~ppl_rl.lifelong.strategies.STRATEGIES`).
    name: ClassVar[str]
    #: Methods with the same family pre-train with the same computation (modules, loss,
    #: parameters), so a run may copy the pre-training of another (``pretrain_from``); the plain
    #: backbone's pre-training is ``multitask``'s.
    pretrain_family = "multitask"
    #: Settings this family's pre-training never reads (``pretrain_from`` ignores them): the plain
    #: backbone pre-trains no prompts, so not their learning rate.
    pretrain_unread: ClassVar[tuple[str, ...]] = ("train.lr_prompt",)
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

    def lifelong_lr(self) -> float:
        """Learning rate of what a lifelong stage trains (:func:`ppl_rl.config.resolve_lifelong_lr`:
        ``train.lr_lifelong``, which :func:`~ppl_rl.config.load_config` resolves)."""
        return float(resolve_lifelong_lr(self.cfg))

    @abc.abstractmethod
    def setup_stage(self, stage: int, skill: str, skill_id: int, data: TrainingData | None = None) -> ParamGroups:
        """Prepare lifelong stage ``stage`` (1-based) learning ``skill``; returns parameter groups.

        ``data`` is the stage's training data (``sample``, ``state_dict``), for initialisations
        that read it (PPL's ``prompt.new_init=query``), or ``None`` where only the structure
        matters (weights loaded next). Called again, in order, when a run is resumed, so it must
        only change structure in a deterministic way (initialisations are seeded; reading the data
        leaves its sampling state as it was).
        """

    def register_skill(self, skill: str, skill_id: int) -> None:
        """Record that ``skill`` is learned with the current structure.

        Called after pre-training for the pre-training skills, and right after :meth:`setup_stage`
        for a lifelong skill (its prompt scope is then every component, the new ones included).
        """

    # ------------------------------------------------------------------ training
    def train_data(self, stage: int, skill: str, current: DemoDataset) -> TrainingData:
        """The sampler of a lifelong stage; only the current skill's data by default."""
        return current

    def learned(self, datasets: Sequence[DemoDataset]) -> None:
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
        # A policy that reads the flow computes it itself when the env defers it (evaluation envs:
        # `make_policy_env(defer_flow=True)`), once per planned chunk; an eager env's flow passes.
        flow = DeferredFlow(backend=self.cfg.data.flow_backend) if self.reads_flow(self.cfg) else None
        actor = ChunkDiffusionActor(self.policy, prompt_module=self._eval_prompt_module(mode), seed=seed,
                                    observation_module=flow)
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
        return tensor_fingerprint(f"{self.name}|{mode}", self._fingerprint_tensors(skill, skill_id, mode))

    def _fingerprint_tensors(self, skill: str, skill_id: int, mode: str) -> Iterator[tuple[str, torch.Tensor]]:
        """The tensors the policy of ``skill`` in ``mode`` reads (all of them by default)."""
        return state_tensors(self.modules)



class MultitaskStrategy(Strategy):
    """Multi-task diffusion transformer: the backbone trained on the pre-training skills; no
    lifelong stage."""

    name = "multitask"

    def setup_stage(self, stage: int, skill: str, skill_id: int, data: TrainingData | None = None) -> ParamGroups:
        raise NotImplementedError(f"method {self.name!r} has no lifelong stage")
