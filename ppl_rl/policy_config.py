"""The diffusion policy's settings that a run sets, defined once.

:class:`DiffusionSettings` holds them with the policy module's own defaults (Diffusion Policy's,
Chi et al., RSS 2023). Two dataclasses derive from it, as LeRobot's policy configurations derive
from ``PreTrainedConfig`` and are held by its ``TrainPipelineConfig``:

- :class:`ppl_rl.modules.actor.DiffusionPolicyConfig`, the module's configuration, adds what the
  builder derives from the data and the method (widths, image shape, feed-forward type, ...);
- :class:`ppl_rl.config.PolicyConfig`, the run's ``policy`` section, adds what the data pipeline
  and the trainer read and sets the recipe's defaults.

A run's policy is then ``DiffusionPolicyConfig(state_dim=..., ...,
**policy_module_settings(cfg.policy))`` (:func:`ppl_rl.config.policy_module_settings`): every field
of this class, under its name. Their checks are
:func:`ppl_rl.modules.actor.check_policy_settings`, next to the lists of valid values.

This module imports nothing of the package (neither the run configuration nor torch), so that both
sides may import it (``tests/test_import_structure.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DiffusionSettings"]


@dataclass
class DiffusionSettings:
    """Settings of :class:`~ppl_rl.modules.actor.DiffusionPolicy` that a run sets (``policy.*``).

    Args:
        n_obs_steps: observation steps in the condition. Defaults to 2.
        horizon: actions per predicted chunk. Defaults to 16.
        n_action_steps: actions executed per chunk before re-planning. Defaults to 8.
        n_layers: transformer layers. Defaults to 4.
        n_cond_layers: encoder layers over the condition tokens after their MLP
            (:class:`~ppl_rl.modules.transformer.ConditionEncoderLayer`, Diffusion Policy's
            ``n_cond_layers``); prompt methods prefix their self-attention too. Defaults to 0.
        n_heads: attention heads. Defaults to 4.
        d_model: transformer width ``D``. Defaults to 128.
        dropout: attention/residual dropout. Defaults to 0.1.
        num_train_timesteps: DDPM steps. Defaults to 100.
        num_inference_steps: DDIM steps. Defaults to 10.
        prediction_type: ``"epsilon"`` or ``"sample"``
            (:data:`~ppl_rl.modules.actor.PREDICTION_TYPES`). Defaults to ``"epsilon"``.
        image_encoder: the conv stack of the image encoder
            (:data:`~ppl_rl.modules.encoders.IMAGE_STEMS`): ``"dp"`` (32/64/64 channels, the first
            layer at stride 2) or ``"small"`` (32/32/64, the first two at stride 2: a stem sized
            for 64 px, about 7x fewer FLOPs). Defaults to ``"dp"``.
        image_shift: random-shift augmentation of the image history in training, in pixels
            (:func:`~ppl_rl.modules.encoders.random_shift`: pad and crop back, one offset per
            sample). Defaults to 0: none.

    Example:
        >>> DiffusionSettings(d_model=64).n_heads
        4
    """

    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    n_layers: int = 4
    n_cond_layers: int = 0
    n_heads: int = 4
    d_model: int = 128
    dropout: float = 0.1
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    prediction_type: str = "epsilon"
    image_encoder: str = "dp"
    image_shift: int = 0
