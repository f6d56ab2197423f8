"""Diffusion policy over action chunks, its chunk planner and rollout actor, and EMA weights.

- :class:`DiffusionPolicyConfig`: validated settings (LeRobot-style configuration dataclass).
- :class:`DiffusionPolicy`: observation encoders + :class:`~ppl_rl.modules.transformer.PromptDiT` +
  :class:`~ppl_rl.modules.normalize.Normalizer` + diffusers schedulers (``DDPMScheduler`` for
  training, ``DDIMScheduler`` for inference). A pure ``nn.Module``: ``compute_loss`` and
  ``predict_chunk``.
- :class:`DiffusionChunkPlanner`: a stateless TensorDict module that plans one chunk of
  ``horizon`` actions per row, starting at the current observation step. An optional
  ``prompt_module`` (the query network + prompt pool) runs with it, so the prompt is computed once
  per chunk.
- :class:`ChunkDiffusionActor`: the rollout actor, TorchRL's ``MultiStepActorWrapper`` over the
  planner: it executes a chunk's first ``n_action_steps`` actions, then plans again; rows whose
  ``"is_init"`` flag (TorchRL ``InitTracker``) is set re-plan at once. The queue lives in the
  TensorDict.
- :class:`EMA`: exponential moving average of the weights, on ``torch.optim.swa_utils``.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from dataclasses import KW_ONLY, asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor, nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from torchrl.modules import MultiStepActorWrapper

from ppl_rl.errors import ConfigError, check_choice, check_float, check_int, config_error
from ppl_rl.keys import (
    ACTION,
    ACTION_CHUNK,
    DIFFUSION_NOISE,
    DIFFUSION_TIMESTEP,
    EPISODE_SEED,
    EPISODE_STEP,
    IMAGE_FEATURES,
    IMAGE_HISTORY,
    IS_INIT,
    PROMPT,
    PROMPT_STATE_MAP,
    PROMPT_DELTA_DOWN,
    PROMPT_DELTA_UP,
    PROMPT_TOKEN_MAP,
    STATE,
    STATE_HISTORY,
    TEXT_EMBEDDING,
)
from ppl_rl.modules.attention import PROMPT_PLACEMENTS
from ppl_rl.modules.encoders import IMAGE_STEMS, EntityStateEncoder, ImageEncoder, StateEncoder, TextProjection
from ppl_rl.modules.normalize import Normalizer
from ppl_rl.modules.transformer import PROMPT_TARGETS, PromptDiT
from ppl_rl.policy_config import DiffusionSettings

__all__ = ["EMA", "PREDICTION_TYPES", "ChunkDiffusionActor", "DiffusionChunkPlanner", "DiffusionPolicy",
           "DiffusionPolicyConfig", "check_policy_settings"]

#: What the denoiser may predict: the clean action chunk or the noise (diffusers' names).
PREDICTION_TYPES = ("sample", "epsilon")
FFN_TYPES = ("mlp", "moe")
STATE_NORMS = ("min_max", "mean_std")


def check_policy_settings(c: Any, prefix: str = "") -> None:
    """Checks the policy settings an experiment sets (``policy.*``): the one copy of these checks.

    Run by :class:`DiffusionPolicyConfig` on itself and by :func:`ppl_rl.config.validate_config`
    on the experiment's ``policy`` settings: both are :class:`~ppl_rl.policy_config.DiffusionSettings`.

    Args:
        c: a :class:`DiffusionPolicyConfig` or a :class:`ppl_rl.config.PolicyConfig`.
        prefix: how the keys are named in the message (``"policy."`` on the command line).

    Raises:
        ConfigError: the first invalid setting, as ``key=value: what is valid``.

    Example:
        >>> check_policy_settings(DiffusionPolicyConfig(state_dim=2, action_dim=2))
    """
    check_int(f"{prefix}n_obs_steps", c.n_obs_steps, 1)
    check_int(f"{prefix}horizon", c.horizon, 1)
    check_int(f"{prefix}n_action_steps", c.n_action_steps, 1, c.horizon, f"{prefix}horizon={c.horizon}")
    check_int(f"{prefix}n_layers", c.n_layers, 1)
    check_int(f"{prefix}n_cond_layers", c.n_cond_layers, 0)
    check_int(f"{prefix}n_heads", c.n_heads, 1)
    check_int(f"{prefix}d_model", c.d_model, 1)
    if c.d_model % c.n_heads:
        raise config_error(f"{prefix}d_model", c.d_model, f"must be divisible by {prefix}n_heads={c.n_heads}")
    check_float(f"{prefix}dropout", c.dropout, 0.0, 1.0, hi_open=True)
    check_int(f"{prefix}num_train_timesteps", c.num_train_timesteps, 1)
    check_int(f"{prefix}num_inference_steps", c.num_inference_steps, 1, c.num_train_timesteps,
              f"{prefix}num_train_timesteps={c.num_train_timesteps}")
    check_choice(f"{prefix}prediction_type", c.prediction_type, PREDICTION_TYPES, what="prediction type")
    check_choice(f"{prefix}image_encoder", c.image_encoder, tuple(IMAGE_STEMS), what="image encoder")
    check_int(f"{prefix}image_shift", c.image_shift, 0)


@dataclass
class DiffusionPolicyConfig(DiffusionSettings):
    """Settings of :class:`DiffusionPolicy`.

    The defaults are Diffusion Policy's transformer recipe (Chi et al., RSS 2023: 2 observation
    steps, chunks of 16 with 8 executed, 100 DDPM steps, squared-cosine betas, epsilon
    prediction, dropout 0.1) at a CPU-sized width. The fields an experiment sets (``n_obs_steps``,
    ``horizon``, ``n_action_steps``, ``d_model``, ``n_layers``, ``n_heads``, ``dropout``,
    ``num_train_timesteps``, ``num_inference_steps``, ``prediction_type``) are inherited from
    :class:`~ppl_rl.policy_config.DiffusionSettings`, which the run's ``policy`` section
    (:class:`ppl_rl.config.PolicyConfig`) derives from too; checked by
    :func:`check_policy_settings`. A run takes the experiment's defaults, two of which differ from
    these: dropout 0.0 and ``sample`` prediction (chosen by measurement, docs/LEARNING.md). The
    fields added here are keyword-only.

    Args:
        state_dim: state width ``S``.
        action_dim: action width ``A``.
        text_dim: text-embedding width ``Dt``; 0 drops the text token.
        n_obs_steps: observation steps in the condition. Defaults to 2.
        horizon: actions per predicted chunk. Defaults to 16.
        n_action_steps: actions executed per chunk before re-planning. Defaults to 8.
        d_model: transformer width ``D``. Defaults to 128.
        n_layers: transformer layers. Defaults to 4.
        n_heads: attention heads. Defaults to 4.
        dropout: attention/residual dropout. Defaults to 0.1.
        causal: causal self-attention over action tokens. Defaults to ``True``.
        ffn: ``"mlp"`` or ``"moe"`` (MoE baseline). Defaults to ``"mlp"``.
        n_experts: MoE experts. Defaults to 8.
        moe_top_k: experts per token. Defaults to 2.
        image_shape: ``(C, H, W)`` to add image tokens from :data:`~ppl_rl.keys.IMAGE_HISTORY`
            (``[B, n_obs_steps, C, H, W]``), or ``None`` (state only). Defaults to ``None``.
        n_keypoints: spatial-softmax keypoints of the image encoder. Defaults to 32.
        state_norm: ``"min_max"`` or ``"mean_std"`` for the state (actions are always
            min-max to ``[-1, 1]``). Defaults to ``"min_max"``.
        num_train_timesteps: DDPM steps. Defaults to 100.
        num_inference_steps: DDIM steps. Defaults to 10.
        beta_schedule: diffusers beta schedule. Defaults to ``"squaredcos_cap_v2"``.
        prediction_type: ``"epsilon"`` or ``"sample"`` (:data:`PREDICTION_TYPES`). Defaults to
            ``"epsilon"``.
        clip_sample: clip predicted clean samples to ``[-1, 1]``. Defaults to ``True``.
        prompt_placement: where prefix prompts join the attention, one of
            :data:`~ppl_rl.modules.attention.PROMPT_PLACEMENTS`. Defaults to ``pre_proj``.
        prompt_targets: ``self`` or ``self_cross``
            (:data:`~ppl_rl.modules.transformer.PROMPT_TARGETS`). Defaults to ``self``.
        state_entities: the state dimensions of each entity (gripper, objects, articulations): the
            state is then read by :class:`~ppl_rl.modules.encoders.EntityStateEncoder`, one token
            per entity and observation step; ``None`` (default): one token per step
            (:class:`~ppl_rl.modules.encoders.StateEncoder`).

    Example:
        >>> cfg = DiffusionPolicyConfig(state_dim=10, action_dim=4, text_dim=384)
        >>> cfg.n_cond_tokens
        3
    """

    _: KW_ONLY
    state_dim: int
    action_dim: int
    text_dim: int = 0
    causal: bool = True
    ffn: str = "mlp"
    n_experts: int = 8
    moe_top_k: int = 2
    image_shape: tuple[int, int, int] | None = None
    n_keypoints: int = 32
    state_norm: str = "min_max"
    beta_schedule: str = "squaredcos_cap_v2"
    clip_sample: bool = True
    prompt_placement: str = "pre_proj"
    prompt_targets: str = "self"
    state_entities: tuple[tuple[int, ...], ...] | None = None

    def __post_init__(self) -> None:
        try:
            check_int("state_dim", self.state_dim, 1)
            check_int("action_dim", self.action_dim, 1)
            check_int("text_dim", self.text_dim, 0)
            check_policy_settings(self)
            check_choice("ffn", self.ffn, FFN_TYPES)
            check_choice("state_norm", self.state_norm, STATE_NORMS)
            check_choice("prompt_placement", self.prompt_placement, PROMPT_PLACEMENTS)
            check_choice("prompt_targets", self.prompt_targets, PROMPT_TARGETS)
        except ConfigError as err:
            # A plain ValueError: a bad module setting is the caller's bug (a user's bad setting
            # is refused earlier, by validate_config), so it must keep its traceback (ppl_rl.cli).
            raise ValueError(f"DiffusionPolicyConfig: {err}") from None
        if self.image_shape is not None:
            self.image_shape = tuple(int(s) for s in self.image_shape)
            if len(self.image_shape) != 3:
                raise ValueError(f"image_shape must be (C, H, W), got {self.image_shape}")
        if self.state_entities is not None:
            self.state_entities = tuple(tuple(int(i) for i in e) for e in self.state_entities)

    @property
    def n_cond_tokens(self) -> int:
        """Observation/text condition tokens (without the diffusion-step token)."""
        per_step = len(self.state_entities) if self.state_entities is not None else 1
        n = self.n_obs_steps * (per_step + (1 if self.image_shape is not None else 0))
        return n + (1 if self.text_dim > 0 else 0)

    def to_dict(self) -> dict:
        """Plain-dict form for checkpoints and results files."""
        return asdict(self)


def draw_training_noise(batch_size: int, horizon: int, action_dim: int, num_train_timesteps: int,
                        device: torch.device | str = "cpu") -> tuple[Tensor, Tensor]:
    """The diffusion noise ``[B, horizon, A]`` and timesteps ``[B]`` of a training batch, drawn from
    torch's global generator (``randn`` then ``randint``): the one draw of the loss, which
    data-parallel training makes for the global batch and shards (:mod:`ppl_rl.distributed`)."""
    noise = torch.randn(batch_size, horizon, action_dim, device=device)
    return noise, torch.randint(0, num_train_timesteps, (batch_size,), device=device)


def prompt_delta(td: Mapping | TensorDictBase) -> tuple[Tensor, Tensor] | None:
    """A prompt pool's weight deltas ``(PROMPT_DELTA_DOWN, PROMPT_DELTA_UP)`` in ``td``, or ``None``
    where it holds none."""
    down, up = _given(td, PROMPT_DELTA_DOWN), _given(td, PROMPT_DELTA_UP)
    if (down is None) != (up is None):
        raise KeyError(f"give both {PROMPT_DELTA_DOWN!r} and {PROMPT_DELTA_UP!r}, or neither")
    return None if down is None else (down, up)


def _given(batch: Mapping | TensorDictBase, key) -> Tensor | None:
    return batch.get(key, None) if isinstance(batch, TensorDictBase) else batch.get(key)


def _get(obs: Mapping | TensorDictBase, key, expected: str) -> Tensor:
    try:
        return obs[key]
    except KeyError:
        raise KeyError(f"missing key {key!r} (expected {expected}) in the observation") from None


class DiffusionPolicy(nn.Module):
    """Diffusion policy over action chunks with optional prefix prompts.

    Args:
        config: a :class:`DiffusionPolicyConfig`; or ``None`` and the config fields as keywords.
        **overrides: config fields (override those of ``config``).

    Example:
        >>> policy = DiffusionPolicy(state_dim=10, action_dim=4, text_dim=32, d_model=32, n_layers=2)
        >>> policy.set_normalization_stats({
        ...     STATE: dict(min=-torch.ones(10), max=torch.ones(10)),
        ...     ACTION: dict(min=-torch.ones(4), max=torch.ones(4))})
        >>> obs = {STATE_HISTORY: torch.randn(3, 2, 10), TEXT_EMBEDDING: torch.randn(3, 32)}
        >>> policy.predict_chunk(obs).shape
        torch.Size([3, 16, 4])
    """

    def __init__(self, config: DiffusionPolicyConfig | None = None, **overrides) -> None:
        super().__init__()
        # diffusers is imported here, not at module import, because it takes seconds to import.
        from diffusers import DDIMScheduler, DDPMScheduler

        if config is None:
            config = DiffusionPolicyConfig(**overrides)
        elif overrides:
            config = DiffusionPolicyConfig(**{**config.to_dict(), **overrides})
        self.config = config
        c = config
        self.normalizer = Normalizer(
            {"state": c.state_norm, "action": "min_max"}, {"state": [c.state_dim], "action": [c.action_dim]}
        )
        self.state_encoder = (
            StateEncoder(c.state_dim, c.d_model) if c.state_entities is None
            else EntityStateEncoder(c.state_dim, c.state_entities, c.d_model)
        )
        self.image_encoder = (
            ImageEncoder(c.d_model, in_channels=c.image_shape[0], n_keypoints=c.n_keypoints,
                         channels=IMAGE_STEMS[c.image_encoder][0], strides=IMAGE_STEMS[c.image_encoder][1],
                         shift=c.image_shift)
            if c.image_shape is not None
            else None
        )
        self.text_proj = TextProjection(c.text_dim, c.d_model) if c.text_dim > 0 else None
        self.model = PromptDiT(
            action_dim=c.action_dim,
            horizon=c.horizon,
            n_cond_tokens=c.n_cond_tokens,
            embed_dim=c.d_model,
            n_layers=c.n_layers,
            n_cond_layers=c.n_cond_layers,
            n_heads=c.n_heads,
            dropout=c.dropout,
            causal=c.causal,
            ffn=c.ffn,
            n_experts=c.n_experts,
            moe_top_k=c.moe_top_k,
            prompt_placement=c.prompt_placement,
            prompt_targets=c.prompt_targets,
        )
        self.noise_scheduler = DDPMScheduler(
            num_train_timesteps=c.num_train_timesteps,
            beta_schedule=c.beta_schedule,
            prediction_type=c.prediction_type,
            clip_sample=c.clip_sample,
        )
        self.inference_scheduler = DDIMScheduler.from_config(self.noise_scheduler.config)
        self.inference_scheduler.set_timesteps(c.num_inference_steps)

    # ------------------------------------------------------------------ helpers
    @property
    def device(self) -> torch.device:
        return self.model.pos_emb.device

    @property
    def obs_keys(self) -> list:
        """TensorDict keys the policy reads from an observation."""
        keys = [STATE_HISTORY]
        if self.text_proj is not None:
            keys.append(TEXT_EMBEDDING)
        if self.image_encoder is not None:
            keys.append(IMAGE_HISTORY)
        return keys

    def set_normalization_stats(self, stats: Mapping) -> None:
        """Set state/action statistics from ``DemoDataset.stats()``.

        Args:
            stats: ``{STATE: dict(min, max, mean, std), ACTION: dict(...)}`` (keys may also be the
                names ``"state"`` / ``"action"``).
        """
        named = {}
        for name, key in (("state", STATE), ("action", ACTION)):
            if key in stats:
                named[name] = stats[key]
            elif name in stats:
                named[name] = stats[name]
            else:
                raise KeyError(f"normalisation stats need {key!r} (or {name!r}); got {list(stats)}")
        self.normalizer.set_stats(named)

    def encode_obs(
        self, obs: Mapping | TensorDictBase, state_map: Tensor | None = None, token_map: Tensor | None = None
    ) -> Tensor:
        """Condition tokens ``[B, Tc, D]`` from an observation batch.

        ``state_map`` ``[B, S, S]`` (a prompt pool's :data:`~ppl_rl.keys.PROMPT_STATE_MAP`): the
        state encoder reads ``s + W s`` of the normalised state ``s`` instead of ``s``.
        ``token_map`` ``[B, D, D]`` (:data:`~ppl_rl.keys.PROMPT_TOKEN_MAP`): every token ``c``
        returned is ``c + W c`` instead of ``c``. Given
        :data:`~ppl_rl.keys.IMAGE_FEATURES` ``[B, n_obs, D]`` (the image history through this
        policy's image encoder, computed earlier), they are the image tokens.
        """
        c = self.config
        state = _get(obs, STATE_HISTORY, f"[B, {c.n_obs_steps}, {c.state_dim}]")
        if state.dim() != 3 or state.shape[1:] != (c.n_obs_steps, c.state_dim):
            raise ValueError(
                f"{STATE_HISTORY!r} must be [B, {c.n_obs_steps}, {c.state_dim}], got {tuple(state.shape)}"
            )
        state = self.normalizer.normalize("state", state.to(self.device).float())
        if state_map is not None:
            if state_map.shape != (state.shape[0], c.state_dim, c.state_dim):
                raise ValueError(f"state_map must be [{state.shape[0]}, {c.state_dim}, {c.state_dim}], "
                                 f"got {tuple(state_map.shape)}")
            state = state + torch.einsum("bij,btj->bti", state_map.to(state), state)
        tokens = [self.state_encoder(state)]
        features = None if self.image_encoder is None else _given(obs, IMAGE_FEATURES)
        if self.image_encoder is not None and features is None:
            img = _get(obs, IMAGE_HISTORY, f"[B, {c.n_obs_steps}, *{c.image_shape}]")
            if img.shape[1:] != (c.n_obs_steps, *c.image_shape):
                raise ValueError(
                    f"{IMAGE_HISTORY!r} must be [B, {c.n_obs_steps}, *{c.image_shape}], got {tuple(img.shape)}"
                )
            tokens.append(self.image_encoder(img.to(self.device)))
        elif self.image_encoder is not None:  # frozen-encoder features (IMAGE_FEATURES)
            want = (state.shape[0], c.n_obs_steps, c.d_model)
            if tuple(features.shape) != want:
                raise ValueError(f"{IMAGE_FEATURES!r} must be {list(want)}, got {tuple(features.shape)}")
            tokens.append(features.to(self.device).float())
        if self.text_proj is not None:
            text = _get(obs, TEXT_EMBEDDING, f"[B, {c.text_dim}]")
            tokens.append(self.text_proj(text.to(self.device).float()))
        cond = torch.cat(tokens, dim=1)
        if token_map is not None:
            if token_map.shape != (cond.shape[0], c.d_model, c.d_model):
                raise ValueError(f"token_map must be [{cond.shape[0]}, {c.d_model}, {c.d_model}], "
                                 f"got {tuple(token_map.shape)}")
            cond = cond + torch.einsum("bij,btj->bti", token_map.to(cond), cond)
        return cond

    # ------------------------------------------------------------------ training
    def compute_loss(
        self,
        batch: Mapping | TensorDictBase,
        prompt: Tensor | None = None,
        state_map: Tensor | None = None,
        token_map: Tensor | None = None,
        delta: tuple[Tensor, Tensor] | None = None,
    ) -> dict[str, Tensor]:
        """Denoising loss on a batch of demonstration windows.

        Args:
            batch: holds ``ACTION [B, horizon, A]`` and the observation keys (:attr:`obs_keys`);
                optionally the noise and timesteps to train with (``DIFFUSION_NOISE``
                ``[B, horizon, A]``, ``DIFFUSION_TIMESTEP`` ``[B]``), else they are drawn here
                (``randn_like`` then ``randint`` from torch's global generator).
            prompt: prefix prompts ``[B, n_cond_layers + n_layers, Lp, D]`` or ``None``.
            state_map: ``[B, S, S]`` or ``None`` (:meth:`encode_obs`).
            token_map: ``[B, D, D]`` or ``None`` (:meth:`encode_obs`).
            delta: the self-attention weight deltas ``(down, up)``
                (:meth:`~ppl_rl.modules.transformer.PromptDiT.forward`) or ``None``.

        Returns:
            ``{"loss": scalar mse, "mse_per_sample": [B] (detached), "timesteps": [B],
            "moe_balance": scalar or absent}``.
        """
        c = self.config
        action = _get(batch, ACTION, f"[B, {c.horizon}, {c.action_dim}]")
        if action.dim() != 3 or action.shape[1:] != (c.horizon, c.action_dim):
            raise ValueError(
                f"{ACTION!r} must be [B, {c.horizon}, {c.action_dim}], got {tuple(action.shape)}"
            )
        x0 = self.normalizer.normalize("action", action.to(self.device).float())
        cond = self.encode_obs(batch, state_map, token_map)
        b = x0.shape[0]
        noise, t = _given(batch, DIFFUSION_NOISE), _given(batch, DIFFUSION_TIMESTEP)
        if (noise is None) != (t is None):
            raise KeyError(f"give both {DIFFUSION_NOISE!r} and {DIFFUSION_TIMESTEP!r}, or neither")
        if noise is None:
            noise, t = draw_training_noise(b, c.horizon, c.action_dim, c.num_train_timesteps, x0.device)
        elif noise.shape != x0.shape or t.shape != (b,):
            raise ValueError(f"{DIFFUSION_NOISE!r} must be {tuple(x0.shape)} and {DIFFUSION_TIMESTEP!r} ({b},), "
                             f"got {tuple(noise.shape)} and {tuple(t.shape)}")
        else:
            noise, t = noise.to(x0), t.to(x0.device)
        noisy = self.noise_scheduler.add_noise(x0, noise, t)
        pred = self.model(noisy, t, cond, prompt, delta=delta)
        target = noise if c.prediction_type == "epsilon" else x0
        mse = F.mse_loss(pred, target, reduction="none").mean(dim=(1, 2))
        out = {"loss": mse.mean(), "mse_per_sample": mse.detach(), "timesteps": t}
        balance = self.model.moe_balance_loss()
        if balance is not None:
            out["moe_balance"] = balance
        return out

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def predict_chunk(
        self,
        obs: Mapping | TensorDictBase,
        prompt: Tensor | None = None,
        generator: torch.Generator | None = None,
        noise: Tensor | None = None,
        state_map: Tensor | None = None,
        token_map: Tensor | None = None,
        delta: tuple[Tensor, Tensor] | None = None,
    ) -> Tensor:
        """Sample an action chunk with DDIM, reusing the condition cache across steps.

        Args:
            obs: observation batch with the keys of :attr:`obs_keys`.
            prompt: prefix prompts ``[B, n_cond_layers + n_layers, Lp, D]`` or ``None``.
            generator: seeded ``torch.Generator`` for the initial noise (deterministic sampling).
            noise: the initial noise ``[B, horizon, A]`` itself (then ``generator`` is unused:
                DDIM with ``eta = 0`` draws nothing after it).
            state_map: ``[B, S, S]`` or ``None`` (:meth:`encode_obs`).
            token_map: ``[B, D, D]`` or ``None`` (:meth:`encode_obs`).
            delta: the self-attention weight deltas ``(down, up)`` or ``None`` (:meth:`compute_loss`).

        Returns:
            Unnormalised actions ``[B, horizon, A]``; the chunk starts at the last observation step.
        """
        c = self.config
        cond = self.encode_obs(obs, state_map, token_map)
        scheduler = self.inference_scheduler
        cache = self.model.precompute_steps(self.model.encode_condition(cond, prompt, delta), scheduler.timesteps)
        shape = (cond.shape[0], c.horizon, c.action_dim)
        if noise is not None:
            if tuple(noise.shape) != shape:
                raise ValueError(f"noise must be {list(shape)}, got {list(noise.shape)}")
            sample = noise.to(device=self.device, dtype=cond.dtype)
        else:
            sample = torch.randn(shape, generator=generator, device=self.device, dtype=cond.dtype)
        for t in scheduler.timesteps:
            model_out = self.model.denoise(sample, t, cache)
            sample = scheduler.step(model_out, t, sample, generator=generator, return_dict=False)[0]
        return self.normalizer.unnormalize("action", sample)


class DiffusionChunkPlanner(TensorDictModuleBase):
    """Plans one action chunk of :class:`DiffusionPolicy` per row of its input (no state kept).

    Reads :data:`~ppl_rl.keys.STATE_HISTORY`, :data:`~ppl_rl.keys.TEXT_EMBEDDING` (when the
    policy uses text), :data:`~ppl_rl.keys.IMAGE_HISTORY` (when it uses images) and, without a
    ``prompt_module``, an optional :data:`~ppl_rl.keys.PROMPT`; writes
    :data:`~ppl_rl.keys.ACTION_CHUNK` ``[*B, horizon, A]``, the chunk starting at the current
    observation step. :class:`ChunkDiffusionActor` (TorchRL's ``MultiStepActorWrapper``) executes
    the chunks; this module is what it calls on the rows that re-plan.

    Sampling noise, per row:

    - with :data:`~ppl_rl.keys.EPISODE_SEED` and :data:`~ppl_rl.keys.EPISODE_STEP` in the input
      (the evaluation engine stamps them), the chunk planned at step ``t`` of an episode takes draw
      number ``t // n_action_steps`` of a generator seeded with the episode seed: each episode has
      its own noise stream, whatever rows are planned beside it and whichever process runs it;
    - otherwise one draw ``[rows, horizon, A]`` from the module's generator (``seed``), or from
      torch's global generator when ``seed`` is ``None``.

    Args:
        policy: the :class:`DiffusionPolicy`.
        prompt_module: optional TensorDict module writing ``PROMPT`` (query network + pool); it is
            run on the rows being planned, once per chunk.
        n_action_steps: executed actions per chunk (the episode-stream draw index is
            ``step // n_action_steps``); defaults to ``policy.config.n_action_steps``.
        use_prompt: read ``PROMPT`` from the input when no ``prompt_module`` is given.
            Defaults to ``True``.
        seed: seed of the module's own ``torch.Generator`` (``None``: the global RNG).
        observation_module: optional TensorDict module run first on the rows being planned, before
            the prompt module: what computes an observation only where it is read, such as
            :class:`~ppl_rl.modules.flow.DeferredFlow` (the flow of a deferred
            :class:`~ppl_rl.modules.flow.OpticalFlowTransform`, once per chunk).
        min_plan_rows: a planning call with fewer rows is padded (copies of its first row, with
            zero noise, discarded) to this many. MKL's float32 GEMM takes another path, with other
            rounding, for very small row counts (measured here: ``M < 16`` rows for 384-wide
            inputs), so without padding a chunk planned alone would differ in the last bits from
            the same chunk planned beside others, and a batched evaluation would not reproduce a
            one-at-a-time one. Defaults to 16; 1 disables it.

    Example:
        >>> policy = DiffusionPolicy(state_dim=10, action_dim=4, d_model=32, n_layers=1)
        >>> policy.normalizer.set_stats({"state": dict(min=-torch.ones(10), max=torch.ones(10)),
        ...                              "action": dict(min=-torch.ones(4), max=torch.ones(4))})
        >>> from tensordict import TensorDict
        >>> planner = DiffusionChunkPlanner(policy, seed=0)
        >>> td = TensorDict({STATE_HISTORY: torch.zeros(2, 2, 10)}, batch_size=[2])
        >>> planner(td)[ACTION_CHUNK].shape
        torch.Size([2, 16, 4])
    """

    def __init__(
        self,
        policy: DiffusionPolicy,
        prompt_module: nn.Module | None = None,
        n_action_steps: int | None = None,
        use_prompt: bool = True,
        seed: int | None = None,
        min_plan_rows: int = 16,
        observation_module: nn.Module | None = None,
    ) -> None:
        super().__init__()
        if min_plan_rows < 1:
            raise ValueError(f"min_plan_rows must be >= 1, got {min_plan_rows}")
        self.min_plan_rows = int(min_plan_rows)
        self.policy = policy
        self.prompt_module = prompt_module
        self.n_action_steps = n_action_steps or policy.config.n_action_steps
        if not 1 <= self.n_action_steps <= policy.config.horizon:
            raise ValueError(f"need 1 <= n_action_steps <= horizon, got {self.n_action_steps}")
        self.use_prompt = use_prompt
        self.observation_module = observation_module
        in_keys = list(policy.obs_keys)
        if observation_module is not None:
            in_keys += [k for k in getattr(observation_module, "in_keys", []) if k not in in_keys]
        if prompt_module is not None:
            in_keys += [k for k in getattr(prompt_module, "in_keys", []) if k not in in_keys]
        elif use_prompt:
            in_keys += [PROMPT, PROMPT_STATE_MAP, PROMPT_TOKEN_MAP,  # optional: used when present
                        PROMPT_DELTA_DOWN, PROMPT_DELTA_UP]
        self.in_keys = in_keys + [EPISODE_SEED, EPISODE_STEP]  # optional: the episodes' noise streams
        self.out_keys = [ACTION_CHUNK]
        self.generator = None if seed is None else torch.Generator(device=policy.device).manual_seed(seed)

    def _episode_noise(self, seeds: Tensor, steps: Tensor) -> list[Tensor]:
        c = self.policy.config
        shape, out = (c.horizon, c.action_dim), []
        for s, t in zip(seeds.reshape(-1).tolist(), steps.reshape(-1).tolist()):
            g = torch.Generator(device=self.policy.device).manual_seed(int(s))
            for _ in range(int(t) // self.n_action_steps):  # the stream's earlier draws
                torch.randn(shape, generator=g, device=self.policy.device)
            out.append(torch.randn(shape, generator=g, device=self.policy.device))
        return out

    def _noise(self, flat: TensorDictBase) -> list[Tensor]:
        c = self.policy.config
        seeds = flat.get(EPISODE_SEED, None)
        if seeds is not None:
            steps = flat.get(EPISODE_STEP, None)
            if steps is None:
                raise KeyError(f"{EPISODE_SEED!r} without {EPISODE_STEP!r}: an episode's noise stream needs "
                               "the step of the episode (torchrl.envs.StepCounter)")
            return self._episode_noise(seeds, steps)
        n = flat.batch_size[0]
        return list(torch.randn((n, c.horizon, c.action_dim), generator=self.generator, device=self.policy.device))

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch_shape = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch_shape) else tensordict.unsqueeze(0)
        n = flat.batch_size[0]
        c = self.policy.config
        noise = self._noise(flat)
        # Padding rows (copies of the first, zero noise: they draw nothing) up to `min_plan_rows`.
        pad = max(self.min_plan_rows - n, 0)
        noise = torch.stack(noise + [torch.zeros(c.horizon, c.action_dim, device=self.policy.device)] * pad)
        # The whole input is passed on (not only `in_keys`): the prompt module may read keys
        # decided after construction (the skill id once the pool is switched to "scoped").
        sub = flat.exclude("next")
        if self.observation_module is not None:  # before the padding: computed for real rows only
            sub = self.observation_module(sub)
        if pad:
            sub = sub[torch.cat([torch.arange(n), torch.zeros(pad, dtype=torch.long)])]
        sub = sub.clone(False)
        maps = {"prompt": None, "state_map": None, "token_map": None}
        if self.prompt_module is not None:
            sub = self.prompt_module(sub)
        if self.prompt_module is not None or self.use_prompt:
            # A prompt module may legitimately write no prompt (a skill learned without prompts).
            maps = {"prompt": sub.get(PROMPT, None), "state_map": sub.get(PROMPT_STATE_MAP, None),
                    "token_map": sub.get(PROMPT_TOKEN_MAP, None)}
            delta = prompt_delta(sub)
            if delta is not None:  # passed only when present: a policy without weight deltas need not take it
                maps["delta"] = delta
        chunk = self.policy.predict_chunk(sub, noise=noise, **maps)[:n]
        tensordict.set(ACTION_CHUNK, chunk.reshape(*batch_shape, c.horizon, c.action_dim))
        return tensordict


class ChunkDiffusionActor(MultiStepActorWrapper):
    """The rollout actor: TorchRL's ``MultiStepActorWrapper`` over a :class:`DiffusionChunkPlanner`.

    It plans a chunk of ``horizon`` actions, executes its first ``n_action_steps``, then plans
    again; rows whose ``"is_init"`` flag (TorchRL ``InitTracker``) is set re-plan at once. The
    action queue lives in the TensorDict (the chunk under :data:`~ppl_rl.keys.ACTION_CHUNK`, the
    actions taken from it under the wrapper's ``"counter"``), not in the module, so one actor
    serves any number of envs and batch sizes. Writes :data:`~ppl_rl.keys.ACTION` ``[*B, A]``.
    The planner (with its optional prompt module) runs only on the rows that re-plan. A step without
    ``IS_INIT`` is a first step when it carries no queue yet (a batch of demo windows, an env without
    ``InitTracker``).

    Args: those of :class:`DiffusionChunkPlanner`.

    Example:
        >>> policy = DiffusionPolicy(state_dim=10, action_dim=4, d_model=32, n_layers=1)
        >>> policy.normalizer.set_stats({"state": dict(min=-torch.ones(10), max=torch.ones(10)),
        ...                              "action": dict(min=-torch.ones(4), max=torch.ones(4))})
        >>> from tensordict import TensorDict
        >>> actor = ChunkDiffusionActor(policy, seed=0)
        >>> td = TensorDict({STATE_HISTORY: torch.zeros(2, 2, 10), IS_INIT: torch.ones(2, 1, dtype=torch.bool)},
        ...                 batch_size=[2])
        >>> actor(td)[ACTION].shape
        torch.Size([2, 4])
    """

    def __init__(
        self,
        policy: DiffusionPolicy,
        prompt_module: nn.Module | None = None,
        n_action_steps: int | None = None,
        use_prompt: bool = True,
        seed: int | None = None,
        min_plan_rows: int = 16,
        observation_module: nn.Module | None = None,
    ) -> None:
        planner = DiffusionChunkPlanner(policy, prompt_module=prompt_module, n_action_steps=n_action_steps,
                                        use_prompt=use_prompt, seed=seed, min_plan_rows=min_plan_rows,
                                        observation_module=observation_module)
        super().__init__(planner, n_steps=policy.config.horizon, action_keys=[ACTION], chunk_keys=[ACTION_CHUNK],
                         init_key=IS_INIT, replan_interval=planner.n_action_steps)

    @property
    def planner(self) -> DiffusionChunkPlanner:
        """The wrapped :class:`DiffusionChunkPlanner`."""
        return self.actor

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if IS_INIT not in tensordict.keys():
            # No InitTracker (a batch of demo windows, a bare env): a step that carries no queue
            # yet is a first step; one that carries the queue goes on with it.
            first = self.counter_key not in tensordict.keys()
            tensordict.set(IS_INIT, torch.full((*tensordict.batch_size, 1), first, dtype=torch.bool,
                                               device=tensordict.device))
        if tensordict.batch_dims:
            return super().forward(tensordict)
        # The wrapper selects the re-planning rows with a mask over the batch dimensions, which
        # gives an unbatched step (an env of batch size []) a leading dimension its cache keeps:
        # such a step runs as a batch of one.
        out = super().forward(tensordict.unsqueeze(0))
        return tensordict.update(out.select(*self.out_keys, strict=False).squeeze(0))


class EMA:
    """Exponential moving average of a model's parameters (``torch.optim.swa_utils``).

    Parameters are averaged; buffers (normalisation statistics) are copied as they are, since
    they are set, not learned. Rebuild the EMA when the parameter set changes (a new LoRA adapter,
    an expanded prompt pool).

    Args:
        model: the trained module.
        decay: EMA decay. Defaults to 0.999.

    Example:
        >>> net = nn.Linear(2, 2)
        >>> ema = EMA(net, decay=0.9)
        >>> ema.update()
        >>> with ema.average_parameters():
        ...     y = net(torch.zeros(1, 2))  # evaluated with the averaged weights
    """

    def __init__(self, model: nn.Module, decay: float = 0.999) -> None:
        self.model = model
        self.decay = decay
        self.averaged = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=False)
        self.averaged.requires_grad_(False)

    def _pairs(self, model: nn.Module) -> Iterator[tuple[Tensor, Tensor]]:
        ema_params, params = list(self.averaged.module.parameters()), list(model.parameters())
        if len(ema_params) != len(params):
            raise RuntimeError(
                f"EMA holds {len(ema_params)} parameters but the model has {len(params)}: "
                "the model changed (adapter added, pool expanded); build a new EMA"
            )
        return zip(ema_params, params)

    @torch.no_grad()
    def update(self, model: nn.Module | None = None) -> None:
        """One EMA step towards ``model`` (default: the model given at construction)."""
        model = self.model if model is None else model
        self._pairs(model)
        self.averaged.update_parameters(model)

    @torch.no_grad()
    def copy_to(self, model: nn.Module | None = None) -> None:
        """Overwrite ``model``'s parameters with the averaged ones."""
        model = self.model if model is None else model
        for ema_p, p in self._pairs(model):
            p.copy_(ema_p)

    @contextlib.contextmanager
    def average_parameters(self, model: nn.Module | None = None) -> Iterator[nn.Module]:
        """Context manager: evaluate ``model`` with averaged weights, then restore its own."""
        model = self.model if model is None else model
        backup = [p.detach().clone() for p in model.parameters()]
        self.copy_to(model)
        try:
            yield model
        finally:
            with torch.no_grad():
                for p, b in zip(model.parameters(), backup):
                    p.copy_(b)

    def state_dict(self) -> dict:
        return {"decay": self.decay, "averaged": self.averaged.state_dict()}

    def load_state_dict(self, state: Mapping) -> None:
        self.averaged.load_state_dict(state["averaged"])
