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

# The errors and checks live in a leaf module (no import cycle can form through them); re-exported.
from ppl_rl.errors import ConfigError, check_choice, check_float, check_int, config_error  # noqa: F401
from ppl_rl.policy_config import DiffusionSettings

#: Methods of the comparison (Yao et al., CVPR 2025, section 4; one strategy each in
#: :mod:`ppl_rl.lifelong.strategies`, whose table says what each trains).
METHODS = (
    "multitask",  # diffusion transformer trained on all pre-training skills
    "moe",  # same, with mixture-of-experts feed-forwards
    "sequential",  # fine-tune everything on each new skill
    "er",  # sequential + bounded replay of earlier skills
    "lora",  # task-specific LoRA adapters on the attention projections
    "ppl",  # primitive prompt learning
    "ppl_text",  # PPL ablation: text-only prompt query
    "ppl_no_pretrain_prompts",  # PPL ablation: no prompts during pre-training
    "ppl_alg1",  # PPL variant, Algorithm 1's reading: new components + the backbone (lower lr)
    "ppl_xattn",  # PPL variant: prompts also prefix the cross-attention's condition tokens
)
PROFILES = ("smoke", "default", "full", "gpu")
#: What a policy's state holds (``policy.state``).
POLICY_STATES = ("privileged", "proprio")
#: Lifelong learning rate per method when ``train.lr_lifelong`` is unset. Measured on the earlier
#: default profile (epsilon prediction, batch 32, 600 steps per skill), seed 0, from the same
#: pre-trained checkpoints, grid {1e-3, 1e-2, 3e-2} for both (docs/RESULTS.md, section 3): PPL FWT
#: 0.06 / 0.18 / 0.23; LoRA 0.18 / 0.21 / diverged. LoRA measured again on today's defaults (entity
#: encoder, 2000 steps per skill, seed 0, the five lifelong skills, docs/RESULTS.md Part 0): FWT
#: 0.56 at 1e-2 (0.00 on two skills) against 0.95 at 1e-3 (0.96 with adapters on every layer,
#: which diverge at 1e-2), hence 1e-3. The PPL ablations use PPL's value so that they differ from
#: it in one thing only. Sequential, ER and MoE fine-tune at :data:`FINE_TUNE_LR`.
LIFELONG_LR: dict[str, float] = {"lora": 1e-3, "ppl": 3e-2, "ppl_text": 3e-2, "ppl_no_pretrain_prompts": 3e-2,
                                 "ppl_alg1": 3e-2, "ppl_xattn": 3e-2}
#: Lifelong learning rate of the methods that fine-tune the backbone (sequential, ER, MoE) when
#: ``train.lr_lifelong`` is unset: 1e-3, the rate every committed fine-tuning result was made with
#: (``train.lr_backbone`` before pre-training moved to 3e-3; a new skill's 50 demonstrations are
#: not the four skills' 400, and 3e-3 was not measured for them).
FINE_TUNE_LR = 1e-3

#: Values of ``baseline.lora_targets``.
LORA_TARGETS: tuple[str, ...] = ("attention", "attention_ffn", "all")

#: Values of ``policy.state_encoder``.
STATE_ENCODERS: tuple[str, ...] = ("flat", "entity")

#: Backbone parts a PPL lifelong stage may also train for the decomposition diagnostic
#: (``prompt.unfreeze``): the observation encoders (state and image), the text projection, the
#: condition-token MLP, every layer's cross-attention (with its LayerNorm), every layer's
#: self-attention (with its LayerNorm), every feed-forward (with its LayerNorm), the final LayerNorm
#: and head, and the whole diffusion policy.
UNFREEZE_PARTS: tuple[str, ...] = ("state_encoder", "text_proj", "cond_encoder", "cross_attn", "self_attn",
                                   "ffn", "final", "backbone")

#: Field metadata of a setting that only lifelong stages read (or that names the run): it may
#: differ between a run and the run whose pre-training it copies (``pretrain_from``). The keys so
#: marked are :func:`lifelong_only_keys`.
LIFELONG_ONLY: dict[str, Any] = {"lifelong_only": True}
#: Field metadata of a ``policy.*`` setting that is not a
#: :class:`~ppl_rl.policy_config.DiffusionSettings` field (the data or the trainer reads it);
#: every other ``policy.*`` setting is one, inherited (:func:`policy_module_settings`).
OUTSIDE_POLICY_MODULE: dict[str, Any] = {"outside_policy_module": True}


@dataclass
class EnvConfig:
    #: A registered suite (``tabletop``, ``metaworld``, ``libero_goal``, ...), or ``libero``: the
    #: LIBERO benchmark ``env.libero_suite`` (stored resolved in ``config.json``).
    suite: str = "tabletop"
    image_size: int = 64
    lighting: str = "warm"
    #: The LIBERO benchmark ``env.suite=libero`` names: ``libero_goal`` (the paper's),
    #: ``libero_object``, ``libero_spatial`` or ``libero_10``.
    libero_suite: str = "libero_goal"
    #: Cap on every skill's horizon (evaluation episodes end there); ``None``: the suite's own.
    max_episode_steps: int | None = None


def resolve_suite(e: Any, prefix: str = "env.") -> str:
    """``env.suite``, with ``libero`` resolved to ``env.libero_suite`` (checked)."""
    if e.suite != "libero":
        return e.suite
    from ppl_rl.envs.libero import LIBERO_SUITES

    check_choice(f"{prefix}libero_suite", e.libero_suite, LIBERO_SUITES, what="LIBERO benchmark")
    return e.libero_suite


@dataclass
class DataConfig:
    #: Folder of demonstrations; ``None`` means ``<run_dir>/../demos`` shared by the runs of a sweep.
    root: str | None = None
    pretrain_episodes: int = 100
    lifelong_episodes: int = field(default=50, metadata=LIFELONG_ONLY)
    seed: int = 0
    flow_backend: str = "dis"
    #: Action labels learned: ``executed`` (the expert's noisy executed actions) or ``clean`` (its
    #: intended actions before the noise, executed noisily: DART-style). See docs/LEARNING.md.
    action_label: str = "executed"
    #: Restrict the suite's skills (empty: the suite's split).
    pretrain_skills: list[str] = field(default_factory=list)
    lifelong_skills: list[str] = field(default_factory=list, metadata=LIFELONG_ONLY)


@dataclass
class PolicyConfig(DiffusionSettings):
    """The policy's settings (``policy.*``).

    The diffusion policy's own settings are inherited from
    :class:`~ppl_rl.policy_config.DiffusionSettings`, the class
    :class:`~ppl_rl.modules.actor.DiffusionPolicyConfig` derives from, and checked by the same
    :func:`~ppl_rl.modules.actor.check_policy_settings`; the fields declared here and marked
    :data:`OUTSIDE_POLICY_MODULE` are read by the data pipeline or the trainer. The defaults here
    are the recipe's and win in every run; two differ from the module's own defaults, which serve
    direct users of :class:`~ppl_rl.modules.actor.DiffusionPolicy` (Diffusion Policy's), and are
    set again here: ``dropout`` (0.0 here, 0.1 there) and ``prediction_type`` (``sample`` here,
    ``epsilon`` there).
    """

    dropout: float = 0.0
    #: The policy reads the agent-view image history (a spatial-softmax conv encoder, one token
    #: per observation step) besides the state.
    use_image: bool = field(default=False, metadata=OUTSIDE_POLICY_MODULE)
    #: What the policy's state holds: ``privileged`` (the whole simulator state, object poses
    #: included) or ``proprio`` (the suite's proprioception only: gripper position and width on
    #: the tabletop); ``proprio`` with ``use_image=true`` is the paper's observation.
    state: str = field(default="privileged", metadata=OUTSIDE_POLICY_MODULE)
    #: What the denoiser predicts: ``sample`` (the clean action chunk) or ``epsilon`` (the noise).
    #: ``sample`` by measurement (docs/LEARNING.md): one skill from scratch, batch 64, success
    #: 0.85 against 0.25 for ``epsilon`` after 3000 steps.
    prediction_type: str = "sample"
    #: Range the state is min-max normalised with: ``data`` (the pre-training demos' range, which
    #: maps a dimension constant there, such as the height of an object no pre-training skill
    #: moves, to 0 for every later skill), ``env`` (the suite's scene bounds: nothing is lost, but
    #: a coarser scale), or ``data_or_env`` (the demos' range, the scene's where the demos' is
    #: constant). See docs/LEARNING.md for the probe that chose the default.
    state_bounds: str = field(default="data_or_env", metadata=OUTSIDE_POLICY_MODULE)
    ema_decay: float = field(default=0.995, metadata=OUTSIDE_POLICY_MODULE)
    #: How the state becomes condition tokens: ``flat`` (one MLP over the whole state, one token per
    #: observation step) or ``entity`` (the suite's entities, :mod:`ppl_rl.envs.entities`, each a
    #: token through one shared encoder with an entity embedding; the privileged state only).
    #: ``None`` (default): ``entity`` where the suite names its entities and the policy reads the
    #: privileged state, else ``flat``, resolved by :func:`load_config`
    #: (:func:`resolve_state_encoder`; docs/PPL.md, section 5).
    state_encoder: str | None = field(default=None, metadata=OUTSIDE_POLICY_MODULE)


@dataclass
class PromptConfig:
    prompt_length: int = 8
    m_pre: int = 20
    m_new: int = field(default=5, metadata=LIFELONG_ONLY)
    query: str = "text_flow"
    query_dim: int = 128
    #: ``scoped``: an old skill uses the components that existed when it was learned; ``open``: all.
    modes: list[str] = field(default_factory=lambda: ["scoped", "open"], metadata=LIFELONG_ONLY)
    #: Where prompts join the attention (:data:`ppl_rl.modules.attention.PROMPT_PLACEMENTS`):
    #: ``pre_proj`` (before the key/value projections, layer-normed as the tokens are: the paper's
    #: equation), ``post_proj`` (beside the projected keys/values, at their RMS: prefix tuning and
    #: the prompt-pool reference code), ``pre_proj_raw`` (before the projections, unnormalised).
    #: ``pre_proj_raw``, the earlier behaviour, by measurement: none of the three is measurably
    #: better (docs/PPL.md: pre-training 0.64 / 0.66 / 0.59 after 2000 steps, FWT within noise).
    placement: str = "pre_proj_raw"
    #: Initialisation of a lifelong stage's new components: ``random`` (orthogonal P, K, A, as
    #: CODA-Prompt), or ``query`` (K from the new skill's mean query times A, so that its
    #: weights start at 1; P at zero, so that the stage starts from the pre-trained policy).
    #: ``random`` by measurement (docs/PPL.md; default profile, seed 0, the same pre-training):
    #: ``query`` raised grasp_banana and place_cube_on_plate (0.60 / 0.56 against 0.50 / 0.36) but
    #: not the five lifelong skills together (mean FWT 0.60 against 0.62).
    new_init: str = field(default="random", metadata=LIFELONG_ONLY)
    #: Diagnostic, not a method: backbone parts (:data:`UNFREEZE_PARTS`) that a PPL lifelong stage
    #: trains beside its new components, at ``train.lr_backbone`` (the rate sequential fine-tuning
    #: uses). The parts are shared, so old skills' policies change with them (BWT is no longer 0 by
    #: construction). It says which frozen part holds a new skill back (docs/PPL.md, section 5).
    unfreeze: list[str] = field(default_factory=list, metadata=LIFELONG_ONLY)
    #: A lifelong stage's new components also carry a map ``O_m`` of the normalised state, mixed by
    #: the pool's weights (``W = sum alpha_m O_m``, the policy reads ``s + W s``; zero at creation,
    #: 0 for the pre-training components). An old skill's map is built from its own components, so
    #: scoped BWT stays exactly 0. It lets a new skill re-read the observation before the frozen
    #: encoder (docs/PPL.md, section 5: what the decomposition found the new skills lack). ``None``
    #: (default): true for the PPL methods, false for the others, resolved by :func:`load_config`.
    state_map: bool | None = field(default=None, metadata=LIFELONG_ONLY)
    #: How a sample's state map is mixed (:data:`~ppl_rl.modules.prompt_pool.STATE_MAP_MIXES`):
    #: ``own`` (default), from the components its own stage added only; ``pool``, from every
    #: component in its scope. Level at seed 0 over the five skills (FWT 0.89 against 0.86, test
    #: episodes 0.82 both); ``own`` removes what earlier skills' maps do to a new one (the fifth
    #: skill 0.84 against 0.56), which grows with every skill, and loses what they give it
    #: (docs/PPL.md, section 5).
    state_map_mix: str = field(default="own", metadata=LIFELONG_ONLY)
    #: A lifelong stage's new components also carry a map ``T_m`` (D x D, zero at creation) of the
    #: condition tokens, mixed as the state maps are (``state_map_mix``): the condition MLP and
    #: the cross-attention read ``c + W c`` of every observation and text token. Like the state
    #: maps, a part of the new components only (scoped BWT stays exactly 0); what it changes is
    #: what a token means to the frozen condition MLP, the part the decomposition found a new skill
    #: needs beside the encoder (docs/PPL.md, section 5). PPL methods only.
    token_map: bool = field(default=False, metadata=LIFELONG_ONLY)
    #: Learning rate of the token maps (Adam). Below the prompts' ``train.lr_lifelong``: Adam moves
    #: every entry by about the rate per step, so a map's first step changes a token by about
    #: ``rate * D`` (D = 128 inputs) where a state map's changes the state by ``rate * S``.
    token_map_lr: float = field(default=1e-2, metadata=LIFELONG_ONLY)
    #: ``r > 0``: a lifelong stage's new components also carry rank-``r`` changes of the decoder
    #: layers' self-attention projections (query, key, value, output), mixed by the components'
    #: weights over the skill's own stage (``Delta W = sum alpha_m DB_m DA_m``, DB zero at
    #: creation; :class:`~ppl_rl.modules.prompt_pool.PrimitivePromptPool`, ``delta_rank``). A prefix
    #: adds keys and values to attend to; a weight delta changes what a layer computes from a
    #: token, which the decomposition found a new skill lacks (docs/PPL.md, section 5). An old
    #: skill's delta is made of its own frozen factors: scoped BWT stays exactly 0. PPL methods
    #: with pre-trained prompts only; 0: none. ``None`` (default) resolves to
    #: :data:`DEFAULT_DELTA_RANK` for those methods and to 0 for the others
    #: (:func:`resolve_delta_rank`).
    delta_rank: int | None = field(default=None, metadata=LIFELONG_ONLY)
    #: Learning rate of the weight-delta factors (Adam); read only with weight deltas. ``None``
    #: (default) resolves to :data:`DEFAULT_DELTA_LR` with weight deltas, and without them to
    #: 1e-3, the value that the runs made before this default stored (so that they resume).
    delta_lr: float | None = field(default=None, metadata=LIFELONG_ONLY)
    #: How a stage's components are weighted in its weight delta
    #: (:data:`~ppl_rl.modules.prompt_pool.DELTA_MIXES`): ``alpha``, by the components' weights,
    #: which the query moves along an episode; ``mean``, ``1 / n`` each, a fixed change per stage
    #: (docs/PPL.md, section 5). ``None`` (default) resolves to ``mean`` with weight deltas and to
    #: ``alpha`` without.
    delta_mix: str | None = field(default=None, metadata=LIFELONG_ONLY)


@dataclass
class BaselineConfig:
    lora_rank: int = field(default=8, metadata=LIFELONG_ONLY)
    #: What a LoRA adapter adapts (:data:`LORA_TARGETS`): ``attention`` (the query, key, value and
    #: output projections of every self- and cross-attention: TAIL's choice, the default),
    #: ``attention_ffn`` (and every feed-forward), ``all`` (every linear layer of the policy, the
    #: observation encoders, condition MLP and head included).
    lora_targets: str = field(default="attention", metadata=LIFELONG_ONLY)
    moe_experts: int = 4
    moe_top_k: int = 2
    #: ER: episodes kept per earlier skill.
    er_episodes_per_skill: int = field(default=10, metadata=LIFELONG_ONLY)
    #: ER: fraction of each batch drawn from the replay buffers.
    er_replay_fraction: float = field(default=0.5, metadata=LIFELONG_ONLY)


@dataclass
class TrainConfig:
    batch_size: int = 64
    #: 5000 pre-training steps at 3e-3 (PPL's prompts at 1e-3) and 1000 steps per new skill (the
    #: earlier default, with which every figure of docs/RESULTS.md and docs/PPL.md was made: 10000
    #: and 2000 at 1e-3, :data:`EARLIER_BUDGET`), so that the default main job fits 25 minutes on
    #: 2 cores; its quality against the earlier budget is measured in docs/LEARNING.md, section 2.
    pretrain_steps: int = 5000
    lifelong_steps: int = field(default=1000, metadata=LIFELONG_ONLY)
    #: Pre-training rate of the backbone. 3e-3: one skill reached at 3000 steps what 1e-3 reached
    #: at 4000 (docs/LEARNING.md, section 1). 1e-3 before, rather than Diffusion Policy's 1e-4 (Chi
    #: et al., RSS 2023): at an earlier budget (2000 steps, batch 32) PPL's mean pre-training
    #: success was 0.33 with 1e-3 against 0.08 with 1e-4 (20 episodes per skill).
    lr_backbone: float = 3e-3
    #: Pre-training rate of PPL's prompt pool (components, keys, attention vectors; the query
    #: network trains with the backbone, at ``lr_backbone``). 1e-3: at 3e-3 PPL's pre-training of
    #: seed 1 diverged after about 800 steps (loss 0.04 up to 0.07-0.14, success 0.02) while seed
    #: 0's did not; at 1e-3 seed 1's trains as seed 0's (0.82), at 2e-3 stably too but no better
    #: (0.75; docs/LEARNING.md, section 2).
    lr_prompt: float = 1e-3
    #: Learning rate of every parameter a lifelong stage trains (the whole backbone for
    #: ``sequential``/``er``, the new adapter for ``lora``, the new components for PPL), for every
    #: method. ``None``: the method's own, :data:`LIFELONG_LR` (:data:`FINE_TUNE_LR` for the others),
    #: resolved by :func:`load_config` (:func:`resolve_lifelong_lr`).
    lr_lifelong: float | None = field(default=None, metadata=LIFELONG_ONLY)
    #: ``ppl_alg1`` only: learning rate of the backbone, which that variant trains in lifelong
    #: stages beside the new components (Algorithm 1: "update p and model parameters").
    lr_lifelong_backbone: float = field(default=1e-4, metadata=LIFELONG_ONLY)
    weight_decay: float = 1e-6
    #: Linear warm-up of every schedule (pre-training and each lifelong stage), at most a tenth of
    #: the schedule's steps (:func:`ppl_rl.builders.make_optimizer` logs when it shortens it).
    warmup_steps: int = 100
    #: Cycles of the cosine learning-rate schedule of each lifelong stage (diffusers'
    #: ``num_cycles``): 0.5 decays from the peak to 0 over the stage, 0.25 to half the peak (what
    #: the first half of a stage twice as long sees). 0.25: from the main job's pre-training (seed
    #: 0), scoped PPL's 1000-step stages learned the five skills to FWT 0.92 (test 0.89) against
    #: 0.86 (0.81) with the cosine to 0, +0.060 [+0.016, +0.104]; sequential fine-tuning, LoRA and
    #: ER with it: 0.98 / 0.88 / 0.95 against 0.99 / 0.86 / 0.96 (docs/PPL.md, section 5). Every
    #: figure made before needs ``train.lifelong_cosine_cycles=0.5`` (:data:`EARLIER_SCHEDULE`);
    #: the ``full`` and ``gpu`` profiles keep 0.5 (not measured at their budgets).
    lifelong_cosine_cycles: float = field(default=0.25, metadata=LIFELONG_ONLY)
    grad_clip: float = 1.0


@dataclass
class EvalConfig:
    #: 50: a single success rate then has a 95% interval about +-0.14 wide (20 gave +-0.2).
    episodes: int = 50
    seed: int = 100_000
    #: FWT checkpoints per lifelong stage (evaluated on the stage's skill).
    checkpoints_per_stage: int = 2
    videos: int = field(default=0, metadata=LIFELONG_ONLY)
    #: Episodes run at once (simulators in one batched env, one policy call per chunk for all of
    #: them). Results do not depend on it (same seeds, same per-episode noise, bit for bit).
    n_envs: int = field(default=25, metadata=LIFELONG_ONLY)
    #: Worker processes one evaluation is spread over: its episodes in as many contiguous parts,
    #: each run in its own process with a batched env of up to ``n_envs`` simulators and
    #: ``cores // workers`` torch threads (:mod:`ppl_rl.evaluation.workers`; the processes start
    #: once, at the first evaluation, and serve the whole run). 1: in the training process. Results
    #: do not depend on it (same seeds, same per-episode noise, bit for bit).
    workers: int = field(default=1, metadata=LIFELONG_ONLY)
    #: FWT picks a stage's best checkpoint on the ``episodes`` above and scores it on the same
    #: ones (the paper's definition), an upward bias that grows with the checkpoints; the kept
    #: checkpoint is also scored on ``test_episodes`` other initial states (seeds from
    #: ``test_seed``), reported as ``fwt_test``. 0: no test episodes.
    test_episodes: int = field(default=50, metadata=LIFELONG_ONLY)
    test_seed: int = field(default=200_000, metadata=LIFELONG_ONLY)


@dataclass
class Config:
    method: str = field(default="ppl", metadata=LIFELONG_ONLY)
    profile: str = field(default="default", metadata=LIFELONG_ONLY)
    run_dir: str | None = field(default=None, metadata=LIFELONG_ONLY)
    #: A run folder whose finished pre-training this run starts from instead of pre-training
    #: again (a sweep over lifelong settings, or methods that share a pre-training: ``multitask``,
    #: ``sequential``, ``er`` and ``lora``). Every setting that pre-training depends on must match.
    pretrain_from: str | None = field(default=None, metadata=LIFELONG_ONLY)
    logger: str = field(default="none", metadata=LIFELONG_ONLY)
    wandb_mode: str = field(default="offline", metadata=LIFELONG_ONLY)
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


#: Lifelong stages before their cosine stopped at half the peak (``train.lifelong_cosine_cycles``):
#: every figure made before docs/RESULTS.md's Part S, on every suite and method, needs this
#: override too (:data:`EARLIER_BUDGET` includes it).
EARLIER_SCHEDULE: tuple[str, ...] = ("train.lifelong_cosine_cycles=0.5",)
#: The default profile's training budget before it was cut to fit 25 minutes: every figure of
#: docs/RESULTS.md and docs/PPL.md was made with it. Give these overrides to reproduce one, or to
#: resume or share the pre-training of a run made before.
EARLIER_BUDGET: tuple[str, ...] = ("train.pretrain_steps=10000", "train.lifelong_steps=2000",
                                   "train.lr_backbone=1e-3", "train.lr_prompt=1e-3", *EARLIER_SCHEDULE)
#: PPL before its lifelong components carried weight deltas by default (``prompt.delta_rank``
#: resolving to :data:`DEFAULT_DELTA_RANK`): every PPL figure made before, except the rows whose
#: command names ``prompt.delta_rank``, needs this override too (any method accepts it).
EARLIER_PPL: tuple[str, ...] = ("prompt.delta_rank=0",)

#: Profile overrides, applied over the dataclass defaults (which are the ``default`` profile).
#: ``default`` is sized by the learning curves of docs/LEARNING.md to finish in 25 minutes on
#: a 2-core CPU (batched evaluation): batch 64, 5000 pre-training steps at 3e-3, PPL's prompts at
#: 1e-3 (about 20 passes over each pre-training skill's windows) and 1000 steps per new skill, FWT checkpoints at half
#: and end of each stage, 50 evaluation episodes per entry. ``full`` and ``gpu`` keep the earlier
#: recipe (pre-training at 1e-3) with longer budgets and FWT checkpoints every quarter.
#: The ``smoke`` profile's two pre-training and two lifelong skills per suite (the tabletop's are
#: in :data:`PROFILE_OVERRIDES`); a suite not listed keeps its own split.
SMOKE_SKILLS: dict[str, tuple[list[str], list[str]]] = {
    "metaworld": (["reach-v3", "push-v3"], ["button-press-topdown-v3", "door-open-v3"]),
    "libero_goal": (["put_the_cream_cheese_in_the_bowl", "put_the_bowl_on_the_plate"],
                    ["put_the_bowl_on_the_stove", "put_the_bowl_on_top_of_the_cabinet"]),
}
#: The ``smoke`` profile's episode cap per suite (LIBERO's 600-step horizon, cut for a smoke run).
SMOKE_MAX_EPISODE_STEPS: dict[str, int] = {"libero_goal": 30}
#: Suites whose smoke runs normalise the state by the demos' range (LIBERO gives no state ranges).
SMOKE_DATA_BOUNDS = ("libero_goal",)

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
        "eval": {"episodes": 2, "checkpoints_per_stage": 2, "test_episodes": 2},
        "text_encoder": "tiny-clip",
    },
    "default": {},
    "full": {
        "data": {"pretrain_episodes": 200, "lifelong_episodes": 50},
        "train": {"batch_size": 64, "pretrain_steps": 20000, "lifelong_steps": 5000, "lr_backbone": 1e-3,
                  "lr_prompt": 1e-3, "lifelong_cosine_cycles": 0.5},
        "eval": {"episodes": 50, "checkpoints_per_stage": 4},
    },
    "gpu": {
        "device": "cuda",
        "data": {"pretrain_episodes": 200, "lifelong_episodes": 50},
        "policy": {"n_layers": 8, "d_model": 256, "n_heads": 8},
        "train": {"batch_size": 256, "pretrain_steps": 50000, "lifelong_steps": 10000, "lr_backbone": 1e-3,
                  "lr_prompt": 1e-3, "lifelong_cosine_cycles": 0.5},
        "eval": {"episodes": 50, "checkpoints_per_stage": 4},
    },
}


def check_skills(key: str, suite: Any, names: Sequence[str]) -> None:
    """Raises :class:`ConfigError` unless every name is a skill of ``suite``, each given once.

    Args:
        key: the dotted key, for the message.
        suite: a :class:`~ppl_rl.envs.Suite`.
        names: skill names.
    """
    for name in names:
        try:
            suite.skill(name)
        except KeyError as err:  # its message lists the valid names
            raise config_error(key, names, err.args[0]) from None
    repeated = sorted({n for n in names if list(names).count(n) > 1})
    if repeated:
        raise config_error(key, names, f"skills {repeated} are given more than once")


def _check_device(device: str) -> None:
    import torch  # only for a device other than the CPU: the config stays light otherwise

    valid = "valid: cpu, cuda, cuda:<index>, mps"
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise config_error("device", device, f"not a device; {valid}") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise config_error("device", device,
                               "CUDA is not available (CPU-only torch or no GPU); use device=cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            n = torch.cuda.device_count()
            raise config_error("device", device, f"this machine has {n} CUDA device(s)")
    elif dev.type == "mps":
        if not torch.backends.mps.is_available():
            raise config_error("device", device, "MPS is not available on this machine; use device=cpu")
    elif dev.type != "cpu":
        raise config_error("device", device, f"unsupported device type; {valid}")


def check_env_config(e: Any, prefix: str = "env.") -> None:
    """Checks the env settings (those of :class:`EnvConfig`) of a run or of a demo collection.

    Args:
        e: an :class:`EnvConfig`, or settings with its fields (``recipes/collect_demos.py``).
        prefix: how the keys are written on the command line (``"env."`` in a run).

    Raises:
        ConfigError: the first invalid setting.
    """
    from ppl_rl.envs import list_suites, suite_unavailable, valid_lighting

    check_choice(f"{prefix}suite", e.suite, list_suites())
    missing = suite_unavailable(e.suite)  # an optional install (metaworld) not in this environment
    if missing:
        raise config_error(f"{prefix}suite", e.suite, missing)
    # 8: the smallest image the tabletop renderer and the flow backends accept.
    check_int(f"{prefix}image_size", e.image_size, 8)
    if getattr(e, "max_episode_steps", None) is not None:
        check_int(f"{prefix}max_episode_steps", e.max_episode_steps, 1)
    check_choice(f"{prefix}lighting", e.lighting, valid_lighting())


def check_demo_settings(d: Any, prefix: str = "data.") -> None:
    """Checks the :class:`DataConfig` settings a demo collection shares with a run: its seed and
    its flow backend.

    Args:
        d: a :class:`DataConfig`, or settings with those fields (``recipes/collect_demos.py``).
        prefix: how the keys are written on the command line (``"data."`` in a run).

    Raises:
        ConfigError: the first invalid setting.
    """
    from ppl_rl.modules.flow import FLOW_BACKENDS

    check_int(f"{prefix}seed", d.seed, 0)
    check_choice(f"{prefix}flow_backend", d.flow_backend, FLOW_BACKENDS, what="flow backend")


def resolve_skills(d: DataConfig, suite: Any) -> tuple[list[str], list[str]]:
    """The run's pre-training and lifelong skills: ``data.*_skills``, else the suite's split.

    The one resolver of the skill lists (:func:`validate_config` and the stage loop, through
    :func:`ppl_rl.lifelong.data.run_skills`).

    Args:
        d: the run's :class:`DataConfig`.
        suite: a :class:`~ppl_rl.envs.Suite`.

    Raises:
        ConfigError: an unknown or repeated skill, or a skill in both lists.
    """
    check_skills("data.pretrain_skills", suite, list(d.pretrain_skills))
    check_skills("data.lifelong_skills", suite, list(d.lifelong_skills))
    # An empty list means the suite's split, so the overlap is between the lists actually used.
    pre = list(d.pretrain_skills) or list(suite.pretrain_skills)
    life = list(d.lifelong_skills) or list(suite.lifelong_skills)
    overlap = sorted(set(pre) & set(life))
    if overlap:
        # Name the list the user gave (the other may be the suite's split).
        if d.lifelong_skills:
            raise config_error("data.lifelong_skills", life, f"skills {overlap} are also pre-training skills")
        raise config_error("data.pretrain_skills", pre,
                           f"skills {overlap} are also lifelong skills of the suite")
    return pre, life


def resolve_lifelong_lr(cfg: Config) -> float:
    """The learning rate of what a lifelong stage trains: ``train.lr_lifelong`` if set, else the
    method's :data:`LIFELONG_LR`, else :data:`FINE_TUNE_LR`.

    The one resolver of it: :func:`load_config` stores its value (so that a run's ``config.json``
    names the rate it used) and the strategies read it through here.
    """
    lr = cfg.train.lr_lifelong
    return LIFELONG_LR.get(cfg.method, FINE_TUNE_LR) if lr is None else lr


def resolve_state_encoder(cfg: Config) -> str:
    """``policy.state_encoder`` if set, else ``entity`` where the suite names its state entities
    and the policy reads the privileged state, else ``flat``."""
    if cfg.policy.state_encoder is not None:
        return cfg.policy.state_encoder
    from ppl_rl.envs.entities import state_entities

    readable = cfg.policy.state == "privileged" and state_entities(cfg.env.suite) is not None
    return "entity" if readable else "flat"


#: Rank of the weight deltas a PPL lifelong stage's components carry when ``prompt.delta_rank`` is
#: not given (docs/PPL.md, section 5: rank 2, mixed by ``1 / n``, at ``prompt.delta_lr=1e-2``).
DEFAULT_DELTA_RANK = 2
#: Learning rate of the weight deltas when ``prompt.delta_lr`` is not given (docs/PPL.md, section 5:
#: 1e-2 against 1e-3, FWT 0.92 against 0.87 on the decomposition's three skills).
DEFAULT_DELTA_LR = 1e-2


def delta_methods(method: str) -> bool:
    """Whether ``method`` reads weight deltas: the PPL methods with pre-trained prompts."""
    return str(method).startswith("ppl") and method != "ppl_no_pretrain_prompts"


def resolve_delta_rank(cfg: Config) -> int:
    """``prompt.delta_rank`` if set, else :data:`DEFAULT_DELTA_RANK` for the methods that read
    weight deltas (:func:`delta_methods`) and 0 for the others."""
    if cfg.prompt.delta_rank is not None:
        return cfg.prompt.delta_rank
    return DEFAULT_DELTA_RANK if delta_methods(cfg.method) else 0


def resolve_delta_mix(cfg: Config) -> str:
    """``prompt.delta_mix`` if set, else ``mean`` with weight deltas and ``alpha`` (what a pool
    without deltas holds) without."""
    if cfg.prompt.delta_mix is not None:
        return cfg.prompt.delta_mix
    return "mean" if resolve_delta_rank(cfg) else "alpha"


def resolve_delta_lr(cfg: Config) -> float:
    """``prompt.delta_lr`` if set, else :data:`DEFAULT_DELTA_LR` with weight deltas and 1e-3 (not
    read) without."""
    if cfg.prompt.delta_lr is not None:
        return cfg.prompt.delta_lr
    return DEFAULT_DELTA_LR if resolve_delta_rank(cfg) else 1e-3


def resolve_state_map(cfg: Config) -> bool:
    """``prompt.state_map`` if set, else true for the PPL methods (their lifelong components carry
    state maps) and false for the others."""
    if cfg.prompt.state_map is not None:
        return bool(cfg.prompt.state_map)
    return str(cfg.method).startswith("ppl")


def validate_config(cfg: Config) -> None:
    """Checks every setting of ``cfg``: choices, ranges, consistency, and what this machine offers.

    Run by :func:`load_config`, so that a bad value is refused before any work (no run folder, no
    demos, no training), not deep inside a library call hours later. One check per section, in
    the order of :class:`Config`.

    Args:
        cfg: a merged configuration (``train.lr_lifelong`` may still be ``None``).

    Raises:
        ConfigError: the first invalid setting, as ``key=value: what is valid``.

    Example:
        >>> validate_config(load_config(["profile=smoke"]))
    """
    # Each list of valid values comes from the module that acts on the value; they are imported
    # in the section checks, not at the top, because this module is imported by everything and
    # they are not light.
    from ppl_rl.envs import get_suite

    check_run_settings(cfg)
    check_env_config(cfg.env)
    suite = get_suite(cfg.env.suite)
    check_data_config(cfg.data, suite)
    check_policy_config(cfg.policy, suite, cfg.env.suite)
    check_prompt_config(cfg.prompt, cfg.method)
    check_baseline_config(cfg.baseline)
    check_train_config(cfg.train)
    check_eval_config(cfg.eval)
    if cfg.policy.n_cond_layers and cfg.method == "ppl_xattn":
        raise config_error("policy.n_cond_layers", cfg.policy.n_cond_layers,
                           "method=ppl_xattn prefixes the cross-attention, which a condition layer has not; "
                           "give policy.n_cond_layers=0 or another method")


def check_run_settings(cfg: Config) -> None:
    """Checks the top-level settings of a run (method, profile, logger, text encoder, seed, device)."""
    from ppl_rl.loggers import LOGGER_KINDS, _WANDB_MODES
    from ppl_rl.modules.text import TEXT_ENCODERS

    check_choice("method", cfg.method, METHODS)
    check_choice("profile", cfg.profile, PROFILES)
    check_choice("logger", cfg.logger, LOGGER_KINDS)
    check_choice("wandb_mode", cfg.wandb_mode, (*_WANDB_MODES, "dryrun"), what="wandb mode")
    check_choice("text_encoder", cfg.text_encoder, TEXT_ENCODERS, what="text encoder")
    check_int("seed", cfg.seed, 0)
    if cfg.device != "cpu":
        _check_device(cfg.device)


def check_data_config(d: DataConfig, suite: Any) -> None:
    """Checks ``data.*`` of a run on ``suite``: episode counts, demo settings, labels, skills."""
    from ppl_rl.data.dataset import ACTION_LABELS

    check_int("data.pretrain_episodes", d.pretrain_episodes, 1)
    check_int("data.lifelong_episodes", d.lifelong_episodes, 1)
    check_demo_settings(d)
    check_choice("data.action_label", d.action_label, list(ACTION_LABELS), what="action label")
    resolve_skills(d, suite)


def check_policy_config(p: PolicyConfig, suite: Any, suite_name: str) -> None:
    """Checks ``policy.*``: the module's own checks, then the settings the data and the trainer read."""
    from ppl_rl.modules.actor import check_policy_settings

    check_policy_settings(p, prefix="policy.")
    check_choice("policy.state_bounds", p.state_bounds, ("data_or_env", "data", "env"),
                 what="state normalisation range")
    if p.state_bounds != "data" and suite.state_bounds is None:
        raise config_error("policy.state_bounds", p.state_bounds,
                           f"suite {suite_name!r} gives no state ranges; normalise by the demos' (policy.state_bounds=data)")
    check_float("policy.ema_decay", p.ema_decay, 0.0, 1.0, hi_open=True)
    check_choice("policy.state", p.state, POLICY_STATES, what="policy state")
    if p.state == "proprio" and suite.proprio_dims is None:
        raise config_error("policy.state", p.state, f"suite {suite_name!r} does not name its proprioceptive dimensions")
    if p.image_shift and not p.use_image:
        raise config_error("policy.image_shift", p.image_shift, "shifts the image history; set policy.use_image=true "
                           "as well, or leave it at 0")
    check_choice("policy.state_encoder", p.state_encoder, STATE_ENCODERS, what="state encoder")
    if p.state_encoder == "entity":
        from ppl_rl.envs.entities import state_entities

        if p.state != "privileged":
            raise config_error("policy.state_encoder", p.state_encoder,
                               f"reads the privileged state's entities, not policy.state={p.state}")
        if state_entities(suite_name) is None:
            raise config_error("policy.state_encoder", p.state_encoder, f"suite {suite_name!r} names no state entities")


def check_prompt_config(q: PromptConfig, method: str) -> None:
    """Checks ``prompt.*`` (``method``: the run's, which ``prompt.unfreeze`` must apply to)."""
    from ppl_rl.modules.attention import PROMPT_PLACEMENTS
    from ppl_rl.modules.prompt_pool import DELTA_MIXES, NEW_COMPONENT_INITS, POOL_MODES, STATE_MAP_MIXES
    from ppl_rl.modules.query import QUERY_TYPES

    if not (isinstance(q.prompt_length, int) and q.prompt_length >= 2 and q.prompt_length % 2 == 0):
        raise config_error("prompt.prompt_length", q.prompt_length,
                           "must be an even integer >= 2 (key and value halves)")
    check_int("prompt.m_pre", q.m_pre, 1)
    check_int("prompt.m_new", q.m_new, 1)
    check_choice("prompt.query", q.query, QUERY_TYPES)
    check_choice("prompt.placement", q.placement, PROMPT_PLACEMENTS, what="prompt placement")
    check_choice("prompt.new_init", q.new_init, NEW_COMPONENT_INITS, what="initialisation")
    check_int("prompt.query_dim", q.query_dim, 1)
    for part in q.unfreeze:
        if part not in UNFREEZE_PARTS:
            raise config_error("prompt.unfreeze", q.unfreeze,
                               f"unknown part {part!r}; valid: {', '.join(UNFREEZE_PARTS)}")
    if not isinstance(q.state_map, bool):
        raise config_error("prompt.state_map", q.state_map, "must be true or false")
    check_choice("prompt.state_map_mix", q.state_map_mix, STATE_MAP_MIXES, what="state map mix")
    if not isinstance(q.token_map, bool):
        raise config_error("prompt.token_map", q.token_map, "must be true or false")
    check_float("prompt.token_map_lr", q.token_map_lr, 0.0, lo_open=True)
    check_int("prompt.delta_rank", q.delta_rank, 0)
    check_float("prompt.delta_lr", q.delta_lr, 0.0, lo_open=True)
    check_choice("prompt.delta_mix", q.delta_mix, DELTA_MIXES, what="weight-delta mix")
    if q.delta_mix != "alpha" and not q.delta_rank:
        raise config_error("prompt.delta_mix", q.delta_mix,
                           "mixes weight deltas; set prompt.delta_rank > 0 as well, or leave it at alpha")
    if q.delta_rank and not delta_methods(method):
        raise config_error("prompt.delta_rank", q.delta_rank,
                           "weight deltas belong to the prompt components that lifelong stages add; only the PPL "
                           f"methods with pre-trained prompts read it, not method={method}")
    if q.token_map and not method.startswith("ppl"):
        raise config_error("prompt.token_map", q.token_map,
                           f"maps belong to prompt components; only the PPL methods read it, not method={method}")
    if q.state_map and not method.startswith("ppl"):
        raise config_error("prompt.state_map", q.state_map,
                           f"maps belong to prompt components; only the PPL methods read it, not method={method}")
    if q.unfreeze and (not method.startswith("ppl") or method == "ppl_alg1"):
        raise config_error("prompt.unfreeze", q.unfreeze,
                           f"only the PPL methods that freeze the backbone read it, not method={method}")
    modes = ", ".join(POOL_MODES)
    if not q.modes:
        raise config_error("prompt.modes", q.modes, f"must name at least one of {modes}")
    for mode in q.modes:
        if mode not in POOL_MODES:
            raise config_error("prompt.modes", q.modes, f"unknown mode {mode!r}; valid: {modes}")


def check_baseline_config(b: BaselineConfig) -> None:
    """Checks ``baseline.*``."""
    check_int("baseline.lora_rank", b.lora_rank, 1)
    check_choice("baseline.lora_targets", b.lora_targets, LORA_TARGETS, what="LoRA target set")
    check_int("baseline.moe_experts", b.moe_experts, 1)
    check_int("baseline.moe_top_k", b.moe_top_k, 1, b.moe_experts, f"baseline.moe_experts={b.moe_experts}")
    check_int("baseline.er_episodes_per_skill", b.er_episodes_per_skill, 1)
    check_float("baseline.er_replay_fraction", b.er_replay_fraction, 0.0, 1.0)


def check_train_config(t: TrainConfig) -> None:
    """Checks ``train.*`` (``train.lr_lifelong`` may be ``None``: the method's own)."""
    check_int("train.batch_size", t.batch_size, 1)
    check_int("train.pretrain_steps", t.pretrain_steps, 1)
    check_int("train.lifelong_steps", t.lifelong_steps, 1)
    check_float("train.lr_backbone", t.lr_backbone, 0.0, lo_open=True)
    check_float("train.lr_prompt", t.lr_prompt, 0.0, lo_open=True)
    if t.lr_lifelong is not None:
        check_float("train.lr_lifelong", t.lr_lifelong, 0.0, lo_open=True)
    check_float("train.lr_lifelong_backbone", t.lr_lifelong_backbone, 0.0, lo_open=True)
    check_float("train.weight_decay", t.weight_decay, 0.0)
    check_int("train.warmup_steps", t.warmup_steps, 0)
    # Above half a cycle the rate would rise again within the stage.
    check_float("train.lifelong_cosine_cycles", t.lifelong_cosine_cycles, 0.0, 0.5, lo_open=True)
    # 0 would not switch clipping off: clip_grad_norm_ would scale every gradient to zero.
    check_float("train.grad_clip", t.grad_clip, 0.0, lo_open=True)


def check_eval_config(v: EvalConfig) -> None:
    """Checks ``eval.*``."""
    check_int("eval.episodes", v.episodes, 1)
    check_int("eval.seed", v.seed, 0)
    check_int("eval.checkpoints_per_stage", v.checkpoints_per_stage, 1)
    check_int("eval.videos", v.videos, 0, v.episodes, f"eval.episodes={v.episodes}")
    check_int("eval.n_envs", v.n_envs, 1)
    check_int("eval.workers", v.workers, 1)
    check_int("eval.test_episodes", v.test_episodes, 0)
    check_int("eval.test_seed", v.test_seed, 0)
    if v.test_episodes and v.test_seed == v.seed:
        raise config_error("eval.test_seed", v.test_seed, f"must differ from eval.seed={v.seed} "
                           "(the test episodes are other initial states than the checkpoint-choosing ones)")


#: Settings added after runs were made with earlier versions of this package, each with the value
#: that computes what the code before it computed. A run folder whose ``config.json`` lacks one
#: resumes (and its pre-training can be shared) when the setting has that value
#: (:func:`ppl_rl.rundir.config_diff`); any other value is a difference.
ADDED_SETTINGS: dict[str, Any] = {
    "eval.test_episodes": 0,  # no test episodes
    "eval.test_seed": 200000,  # read only with test episodes
    "eval.workers": 1,  # results do not depend on it
    "policy.state": "privileged",
    "prompt.placement": "pre_proj_raw",
    "prompt.new_init": "random",
    "train.lr_lifelong_backbone": 1e-4,  # read only by ppl_alg1, added with it
    "prompt.unfreeze": [],  # the decomposition diagnostic; nothing unfrozen before it
    "prompt.state_map": False,
    "prompt.state_map_mix": "pool",
    "prompt.token_map": False,
    "prompt.token_map_lr": 1e-2,  # read only with token maps
    "prompt.delta_rank": 0,
    "prompt.delta_lr": 1e-3,  # read only with weight deltas
    "prompt.delta_mix": "alpha",  # read only with weight deltas
    "policy.state_encoder": "flat",
    "baseline.lora_targets": "attention",
    "env.libero_suite": "libero_goal",  # read only with env.suite=libero, resolved at load
    "env.max_episode_steps": None,
    "policy.image_encoder": "dp",
    "policy.image_shift": 0,
    "train.lifelong_cosine_cycles": 0.5,
}


def load_run_config(run_dir) -> Config:
    """The configuration a run folder was made with (its ``config.json``), validated.

    Settings added to the package after the run was made (:data:`ADDED_SETTINGS`) take the value
    that reproduces the code that made it.

    Raises:
        ConfigError: no ``config.json`` there, or it holds a setting this package does not know.
    """
    import json
    from pathlib import Path

    cfg_file = Path(run_dir) / "config.json"
    if not cfg_file.exists():
        raise config_error("run_dir", str(run_dir), "no run there (missing config.json)")
    stored = json.loads(cfg_file.read_text())
    # The folder is where it is now, wherever it was made (a run folder may be moved or copied).
    stored["run_dir"] = str(run_dir)
    for key, value in ADDED_SETTINGS.items():
        node = stored
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node.setdefault(leaf, value)
    return load_config([], **stored)


def lifelong_only_keys(cls: type = Config, prefix: str = "") -> tuple[str, ...]:
    """The dotted keys of the settings marked :data:`LIFELONG_ONLY`, in declaration order.

    Args:
        cls: the config dataclass to walk (its nested config dataclasses included).
        prefix: prepended to every key (used by the recursion).

    Example:
        >>> keys = lifelong_only_keys()
        >>> "train.lifelong_steps" in keys, "train.pretrain_steps" in keys
        (True, False)
    """
    keys: list[str] = []
    for f in dataclasses.fields(cls):
        if f.metadata.get("lifelong_only"):
            keys.append(prefix + f.name)
        elif dataclasses.is_dataclass(f.default_factory):
            keys += lifelong_only_keys(f.default_factory, f"{prefix}{f.name}.")
    return tuple(keys)


def policy_state_dims(cfg: Config) -> list[int] | None:
    """The stored state's dimensions the policy reads (``policy.state``): ``None`` for all of them
    (``privileged``), the suite's ``proprio_dims`` for ``proprio``."""
    if cfg.policy.state == "privileged":
        return None
    from ppl_rl.envs import get_suite

    return list(get_suite(cfg.env.suite).proprio_dims)


def policy_module_settings(policy: PolicyConfig) -> dict[str, Any]:
    """The ``policy.*`` settings that are :class:`~ppl_rl.modules.actor.DiffusionPolicyConfig`
    fields, by name: those of :class:`~ppl_rl.policy_config.DiffusionSettings` (all but those
    marked :data:`OUTSIDE_POLICY_MODULE`).

    ``DiffusionPolicyConfig(state_dim=..., action_dim=..., text_dim=..., **policy_module_settings(p))``
    builds the run's policy config; a ``policy.*`` setting that is neither marked nor a module
    field is a ``TypeError`` there, not silently dropped.

    Example:
        >>> settings = policy_module_settings(load_config(["profile=smoke"]).policy)
        >>> settings["d_model"], "ema_decay" in settings
        (64, False)
    """
    return {f.name: getattr(policy, f.name) for f in dataclasses.fields(DiffusionSettings)}


def _override_key(item: str) -> str:
    return item.partition("=")[0].lstrip("+~")


def _merge_error(err: Exception, overrides: Sequence[str]) -> ConfigError:
    """A one-line :class:`ConfigError` from an OmegaConf merge error, naming the override."""
    key = getattr(err, "full_key", None)
    msg = getattr(err, "msg", None) or str(err)
    msg = msg.splitlines()[0] if msg else type(err).__name__
    if "is not a ListConfig" in msg:  # OmegaConf's words for a scalar given to a list field
        msg = "must be a list, written [a,b]"
    for item in overrides:
        name = _override_key(item)
        if key and (name == key or name.startswith(key + ".")):
            return config_error(name, item.partition("=")[2], msg)
    return ConfigError(f"{key}: {msg}" if key else f"invalid configuration override: {msg}")


def load_config(overrides: Sequence[str] | None = None, **kwargs: Any) -> Config:
    """Builds a validated :class:`Config` from ``key=value`` overrides.

    Args:
        overrides: dot-list strings such as ``["profile=smoke", "train.batch_size=8"]``.
            ``profile`` is read first and its preset applied beneath the other overrides.
        **kwargs: more overrides as a nested dict (``train={"batch_size": 8}``).

    Returns:
        The merged configuration as a :class:`Config` (an OmegaConf structured object).

    Raises:
        ConfigError: an override is malformed, names no setting, or gives an invalid value
            (:func:`validate_config`); one line naming the key, the value and what is valid.

    Example:
        >>> cfg = load_config(["profile=smoke", "method=lora"])
        >>> cfg.train.pretrain_steps
        40
    """
    overrides = list(overrides or [])
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"{item}: not of the form key=value")
    try:
        cli = OmegaConf.from_dotlist(overrides)
    except Exception:  # a YAML syntax error: find the item that has it, for the message
        for item in overrides:
            try:
                OmegaConf.from_dotlist([item])
            except Exception as err:
                first = (str(err).splitlines() or [type(err).__name__])[0]
                raise ConfigError(f"{item}: cannot be parsed ({first})") from None
        raise
    extra = OmegaConf.create(kwargs)
    profile = OmegaConf.select(cli, "profile", default=None) or extra.get("profile", "default")
    check_choice("profile", profile, PROFILES)
    base = OmegaConf.structured(Config)
    profile_settings = PROFILE_OVERRIDES[profile]
    if profile == "smoke":  # the smoke skills of the run's suite (the tabletop's otherwise)
        try:
            given = OmegaConf.merge(base, extra, cli).env
            suite = resolve_suite(given)
        except Exception:  # noqa: BLE001  (a bad setting: the merge below or validation names it)
            suite = "tabletop"
        if suite != "tabletop":
            pre, life = SMOKE_SKILLS.get(suite, ([], []))
            profile_settings = OmegaConf.merge(profile_settings, {
                "data": {"pretrain_skills": pre, "lifelong_skills": life},
                "env": {"max_episode_steps": SMOKE_MAX_EPISODE_STEPS.get(suite)}})
            if suite in SMOKE_DATA_BOUNDS:
                profile_settings = OmegaConf.merge(profile_settings, {"policy": {"state_bounds": "data"}})
    try:
        cfg = OmegaConf.merge(base, profile_settings, {"profile": profile}, extra, cli)
    except Exception as err:  # omegaconf raises ConfigKeyError / ValidationError subclasses
        raise _merge_error(err, overrides) from err
    cfg.env.suite = resolve_suite(cfg.env)
    if cfg.train.lr_lifelong is None:
        # Stored resolved, so that a run's config.json names the learning rate it used.
        cfg.train.lr_lifelong = resolve_lifelong_lr(cfg)  # type: ignore[arg-type]
    # The same for the state encoder and the state maps (an unknown suite or method resolves to
    # flat / no maps, then validate_config names it).
    cfg.policy.state_encoder = resolve_state_encoder(cfg)  # type: ignore[arg-type]
    cfg.prompt.state_map = resolve_state_map(cfg)  # type: ignore[arg-type]
    cfg.prompt.delta_rank = resolve_delta_rank(cfg)  # type: ignore[arg-type]
    cfg.prompt.delta_mix = resolve_delta_mix(cfg)  # type: ignore[arg-type]
    cfg.prompt.delta_lr = resolve_delta_lr(cfg)  # type: ignore[arg-type]
    validate_config(cfg)  # type: ignore[arg-type]
    return cfg  # type: ignore[return-value]


def to_dict(cfg: Config) -> dict[str, Any]:
    """Plain-dict view of a config (for ``config.json`` and ``results.json``)."""
    if dataclasses.is_dataclass(cfg) and not OmegaConf.is_config(cfg):
        return dataclasses.asdict(cfg)
    return OmegaConf.to_container(cfg, resolve=True)  # type: ignore[return-value]
