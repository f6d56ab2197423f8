"""Experiment configuration: validated dataclasses, profiles and ``key=value`` overrides.

The configuration is an OmegaConf structured config (the config library under Hydra), so every
field is type-checked and a recipe takes overrides on its command line::

    python recipes/ppl_continual.py profile=smoke method=lora train.batch_size=32

A *profile* (``smoke``, ``default``, ``full``, ``gpu``) sets sizes and budgets first; explicit
overrides are applied on top of it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING, OmegaConf  # noqa: F401  (MISSING re-exported for users)

#: Methods of the comparison (DESIGN.md "Methods compared").
METHODS = (
    "multitask",  # diffusion transformer trained on all pre-training skills
    "moe",  # same, with mixture-of-experts feed-forwards
    "sequential",  # fine-tune everything on each new skill
    "er",  # sequential + bounded replay of earlier skills
    "lora",  # task-specific LoRA adapters on the attention projections
    "ppl",  # primitive prompt learning
    "ppl_text",  # PPL ablation: text-only prompt query
    "ppl_no_pretrain_prompts",  # PPL ablation: no prompts during pre-training
)
#: Methods with a lifelong stage (the others are evaluated after pre-training only).
LIFELONG_METHODS = ("sequential", "er", "lora", "ppl", "ppl_text", "ppl_no_pretrain_prompts")
PROFILES = ("smoke", "default", "full", "gpu")
#: Lifelong learning rate per method when ``train.lr_lifelong`` is unset. Measured on the default
#: profile, seed 0, from the same pre-trained checkpoints, grid {1e-3, 1e-2, 3e-2} for both
#: (docs/RESULTS.md, section 3): PPL FWT 0.06 / 0.18 / 0.23; LoRA 0.18 / 0.21 / diverged. The PPL
#: ablations use PPL's value so that they differ from it in one thing only. Sequential and ER
#: fine-tune at ``lr_backbone``.
LIFELONG_LR: dict[str, float] = {"lora": 1e-2, "ppl": 3e-2, "ppl_text": 3e-2, "ppl_no_pretrain_prompts": 3e-2}
LOGGERS = ("wandb", "csv", "none")


@dataclass
class EnvConfig:
    suite: str = "tabletop"
    image_size: int = 64
    lighting: str = "warm"


@dataclass
class DataConfig:
    #: Folder of demonstrations; ``None`` means ``<run_dir>/../demos`` shared by the runs of a sweep.
    root: str | None = None
    pretrain_episodes: int = 100
    lifelong_episodes: int = 50
    seed: int = 0
    flow_backend: str = "dis"
    #: Restrict the suite's skills (empty: the suite's split).
    pretrain_skills: list[str] = field(default_factory=list)
    lifelong_skills: list[str] = field(default_factory=list)


@dataclass
class PolicyConfig:
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    n_layers: int = 4
    n_heads: int = 4
    d_model: int = 128
    dropout: float = 0.0
    use_image: bool = False
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    #: What the denoiser predicts: ``sample`` (the clean action chunk) or ``epsilon`` (the noise).
    #: ``sample`` by measurement (docs/LEARNING.md): one skill from scratch, batch 64, success
    #: 0.85 against 0.25 for ``epsilon`` after 3000 steps.
    prediction_type: str = "sample"
    ema_decay: float = 0.995


@dataclass
class PromptConfig:
    prompt_length: int = 8
    m_pre: int = 20
    m_new: int = 5
    query: str = "text_flow"
    query_dim: int = 128
    #: ``scoped``: an old skill uses the components that existed when it was learned; ``open``: all.
    modes: list[str] = field(default_factory=lambda: ["scoped", "open"])


@dataclass
class BaselineConfig:
    lora_rank: int = 8
    moe_experts: int = 4
    moe_top_k: int = 2
    #: ER: episodes kept per earlier skill.
    er_episodes_per_skill: int = 10
    #: ER: fraction of each batch drawn from the replay buffers.
    er_replay_fraction: float = 0.5


@dataclass
class TrainConfig:
    batch_size: int = 32
    pretrain_steps: int = 2000
    lifelong_steps: int = 600
    #: 1e-3 rather than DESIGN.md's 1e-4: at the default budget (2000 steps, batch 32) PPL's
    #: mean pre-training success was 0.33 with 1e-3 against 0.08 with 1e-4 (20 episodes per skill).
    lr_backbone: float = 1e-3
    lr_prompt: float = 1e-3
    #: Learning rate of every parameter a lifelong stage trains (the whole backbone for
    #: ``sequential``/``er``, the new adapter for ``lora``, the new components for PPL), for every
    #: method. ``None``: the method's own, :data:`LIFELONG_LR` (``lr_backbone`` for the others),
    #: resolved by :func:`load_config`.
    lr_lifelong: float | None = None
    weight_decay: float = 1e-6
    warmup_steps: int = 100
    grad_clip: float = 1.0


@dataclass
class EvalConfig:
    episodes: int = 20
    seed: int = 100_000
    #: FWT checkpoints per lifelong stage (evaluated on the stage's skill).
    checkpoints_per_stage: int = 2
    videos: int = 0
    #: Episodes run at once (simulators in one batched env, one policy call per chunk for all of
    #: them). Results do not depend on it (same seeds, same per-episode noise, bit for bit).
    n_envs: int = 25


@dataclass
class Config:
    method: str = "ppl"
    profile: str = "default"
    run_dir: str | None = None
    #: A run folder whose finished pre-training this run starts from instead of pre-training
    #: again (a sweep over lifelong settings, or methods that share a pre-training: ``multitask``,
    #: ``sequential``, ``er`` and ``lora``). Every setting that pre-training depends on must match.
    pretrain_from: str | None = None
    logger: str = "none"
    wandb_mode: str = "offline"
    device: str = "cpu"
    seed: int = 0
    text_encoder: str = "auto"
    text_model: str | None = None
    env: EnvConfig = field(default_factory=EnvConfig)
    data: DataConfig = field(default_factory=DataConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    baseline: BaselineConfig = field(default_factory=BaselineConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


#: Profile overrides, applied over the dataclass defaults (which are the ``default`` profile).
#: ``default`` is sized to finish in about half an hour on a 2-core CPU: one training step of the
#: 4-layer, width-128 transformer at batch 64 measured 250-430 ms here, so batch 32, 2000
#: pre-training and 600 steps per new skill, and FWT checkpoints at half and end of each stage.
#: ``full`` follows DESIGN.md (batch 64, FWT checkpoints every quarter, 50 episodes).
PROFILE_OVERRIDES: dict[str, dict[str, Any]] = {
    "smoke": {
        "env": {"image_size": 32},
        "data": {
            "pretrain_episodes": 4,
            "lifelong_episodes": 3,
            "pretrain_skills": ["grasp_cube", "open_drawer"],
            "lifelong_skills": ["grasp_banana", "press_button"],
        },
        "policy": {"n_layers": 2, "d_model": 64, "n_heads": 2, "num_inference_steps": 4},
        "prompt": {"m_pre": 4, "m_new": 2, "query_dim": 32},
        "baseline": {"er_episodes_per_skill": 2},
        "train": {"batch_size": 16, "pretrain_steps": 40, "lifelong_steps": 20, "warmup_steps": 5},
        "eval": {"episodes": 2, "checkpoints_per_stage": 2},
        "text_encoder": "tiny-clip",
    },
    "default": {},
    "full": {
        "data": {"pretrain_episodes": 200, "lifelong_episodes": 50},
        "train": {"batch_size": 64, "pretrain_steps": 20000, "lifelong_steps": 5000},
        "eval": {"episodes": 50, "checkpoints_per_stage": 4},
    },
    "gpu": {
        "device": "cuda",
        "data": {"pretrain_episodes": 200, "lifelong_episodes": 50},
        "policy": {"n_layers": 8, "d_model": 256, "n_heads": 8},
        "train": {"batch_size": 256, "pretrain_steps": 50000, "lifelong_steps": 10000},
        "eval": {"episodes": 50, "checkpoints_per_stage": 4},
    },
}


def _check_choice(name: str, value: str, valid: Sequence[str]) -> None:
    if value not in valid:
        raise ValueError(f"unknown {name} {value!r}; valid: {', '.join(valid)}")


def load_config(overrides: Sequence[str] | None = None, **kwargs: Any) -> Config:
    """Builds a validated :class:`Config` from ``key=value`` overrides.

    Args:
        overrides: dot-list strings such as ``["profile=smoke", "train.batch_size=8"]``.
            ``profile`` is read first and its preset applied beneath the other overrides.
        **kwargs: more overrides as a nested dict (``train={"batch_size": 8}``).

    Returns:
        The merged configuration as a :class:`Config` (an OmegaConf structured object).

    Example:
        >>> cfg = load_config(["profile=smoke", "method=lora"])
        >>> cfg.train.pretrain_steps
        40
    """
    overrides = list(overrides or [])
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} is not of the form key=value")
    cli = OmegaConf.from_dotlist(overrides)
    extra = OmegaConf.create(kwargs)
    profile = OmegaConf.select(cli, "profile", default=None) or extra.get("profile", "default")
    _check_choice("profile", profile, PROFILES)
    base = OmegaConf.structured(Config)
    try:
        cfg = OmegaConf.merge(base, PROFILE_OVERRIDES[profile], {"profile": profile}, extra, cli)
    except Exception as err:  # omegaconf raises ConfigKeyError / ValidationError subclasses
        raise ValueError(f"invalid configuration override: {err}") from err
    _check_choice("method", cfg.method, METHODS)
    _check_choice("logger", cfg.logger, LOGGERS)
    _check_choice("prompt.query", cfg.prompt.query, ("text_flow", "text"))
    _check_choice("policy.prediction_type", cfg.policy.prediction_type, ("sample", "epsilon"))
    if cfg.eval.n_envs < 1:
        raise ValueError(f"eval.n_envs must be >= 1, got {cfg.eval.n_envs}")
    for mode in cfg.prompt.modes:
        _check_choice("prompt mode", mode, ("scoped", "open"))
    if cfg.train.lr_lifelong is None:
        # Stored resolved, so that a run's config.json names the learning rate it used.
        cfg.train.lr_lifelong = LIFELONG_LR.get(cfg.method, cfg.train.lr_backbone)
    if cfg.policy.n_action_steps > cfg.policy.horizon:
        raise ValueError(
            f"policy.n_action_steps={cfg.policy.n_action_steps} exceeds policy.horizon={cfg.policy.horizon}"
        )
    if cfg.prompt.prompt_length % 2:
        raise ValueError(f"prompt.prompt_length must be even (key and value halves), got {cfg.prompt.prompt_length}")
    if cfg.policy.d_model % cfg.policy.n_heads:
        raise ValueError(f"policy.d_model={cfg.policy.d_model} is not divisible by policy.n_heads={cfg.policy.n_heads}")
    return cfg  # type: ignore[return-value]


def to_dict(cfg: Config) -> dict[str, Any]:
    """Plain-dict view of a config (for ``config.json`` and ``results.json``)."""
    if dataclasses.is_dataclass(cfg) and not OmegaConf.is_config(cfg):
        return dataclasses.asdict(cfg)
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
