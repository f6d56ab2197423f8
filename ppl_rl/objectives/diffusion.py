"""Denoising (diffusion) loss of the chunked diffusion policy, as a TorchRL ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from ppl_rl.keys import (
    ACTION,
    DIFFUSION_NOISE,
    DIFFUSION_TIMESTEP,
    IMAGE_FEATURES,
    IMAGE_HISTORY,
    PROMPT,
    PROMPT_STATE_MAP,
    PROMPT_TOKEN_MAP,
    STATE_HISTORY,
    TEXT_EMBEDDING,
)
from ppl_rl.modules.actor import DiffusionPolicy, prompt_delta

__all__ = ["DiffusionLoss"]


class DiffusionLoss(LossModule):
    """Denoising loss of :class:`~ppl_rl.modules.actor.DiffusionPolicy` on demo windows.

    The denoiser's target is the policy's ``prediction_type``: the clean action chunk
    (``"sample"``, the experiments' default) or the noise (``"epsilon"``). (TorchRL's own
    diffusion behaviour-cloning loss is ``torchrl.objectives.DiffusionBCLoss``; this one is named
    apart from it.)

    ``forward(td)`` returns a TensorDict with ``loss_diffusion`` (and ``loss_moe_balance``, the
    weighted router balance loss, when the policy uses the MoE feed-forward); diagnostics are
    stored under names that do not start with ``loss``: ``mse_t<lo>_<hi>`` (mean denoising error of
    the samples whose diffusion step fell in ``[lo, hi)``, NaN when none did) and
    ``moe_balance`` (unweighted).

    With a ``prompt_module`` (any TensorDict module writing ``PROMPT`` from the batch, e.g. the
    motion-aware query followed by the prompt pool), the prompt is computed inside the loss so that
    gradients reach the pool; otherwise ``PROMPT`` is read from the batch when present.

    The policy and prompt module are held as plain sub-modules (not converted to functional
    parameters as in TorchRL's actor-critic losses) so that their parameters remain the objects
    the optimiser, the LoRA adapters, the EMA and the freezing logic of the lifelong stage hold.

    Args:
        policy: the diffusion policy.
        prompt_module: optional TensorDict module producing ``PROMPT``. Defaults to ``None``.
        moe_balance_coef: weight of the MoE balance loss. Defaults to 0.01.
        n_timestep_buckets: buckets of the per-step error diagnostics. Defaults to 4.

    Example:
        >>> from ppl_rl.keys import ACTION, STATE, STATE_HISTORY
        >>> policy = DiffusionPolicy(state_dim=6, action_dim=4, d_model=32, n_layers=1)
        >>> policy.set_normalization_stats({STATE: dict(min=-torch.ones(6), max=torch.ones(6)),
        ...                                 ACTION: dict(min=-torch.ones(4), max=torch.ones(4))})
        >>> loss = DiffusionLoss(policy)
        >>> td = TensorDict({STATE_HISTORY: torch.randn(8, 2, 6), ACTION: torch.rand(8, 16, 4)}, [8])
        >>> loss(td)["loss_diffusion"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            action: clean demonstration action chunk ``[B, horizon, A]``.
            state_history: observation history ``[B, n_obs_steps, S]``.
            text_embedding: instruction embedding ``[B, Dt]``.
            image: optional image history ``[B, n_obs_steps, C, H, W]``.
            prompt: prefix prompts ``[B, n_layers, Lp, D]`` (read, or written by the prompt module).
        """

        action: NestedKey = ACTION
        state_history: NestedKey = STATE_HISTORY
        text_embedding: NestedKey = TEXT_EMBEDDING
        image: NestedKey = IMAGE_HISTORY
        prompt: NestedKey = PROMPT

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        policy: DiffusionPolicy,
        prompt_module: TensorDictModuleBase | nn.Module | None = None,
        *,
        moe_balance_coef: float = 0.01,
        n_timestep_buckets: int = 4,
    ) -> None:
        super().__init__()
        self.policy = policy
        self.prompt_module = prompt_module
        self.moe_balance_coef = moe_balance_coef
        n_steps = policy.config.num_train_timesteps
        if not 1 <= n_timestep_buckets <= n_steps:
            raise ValueError(f"need 1 <= n_timestep_buckets <= {n_steps}, got {n_timestep_buckets}")
        self.bucket_edges = torch.linspace(0, n_steps, n_timestep_buckets + 1).round().long().tolist()

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # No value estimator: nothing to forward.
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        out = [keys.action, keys.state_history]
        if self.policy.text_proj is not None:
            out.append(keys.text_embedding)
        if self.policy.image_encoder is not None:
            out.append(keys.image)
        if self.prompt_module is not None:
            out += [k for k in getattr(self.prompt_module, "in_keys", []) if k not in out]
        else:
            out.append(keys.prompt)
        return out

    @property
    def out_keys(self) -> list[str]:
        out = ["loss_diffusion"]
        if self.policy.config.ffn == "moe":
            out += ["loss_moe_balance", "moe_balance"]
        return out + [f"mse_t{lo}_{hi}" for lo, hi in zip(self.bucket_edges[:-1], self.bucket_edges[1:])]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Compute the loss terms on a batch of demo windows.

        Args:
            tensordict: batch with the keys of :attr:`in_keys`.

        Returns:
            A TensorDict with batch size ``[]`` holding the loss terms and diagnostics.
        """
        keys = self.tensor_keys
        prompt = None
        if self.prompt_module is not None:
            tensordict = self.prompt_module(tensordict.copy())
            prompt = tensordict.get(keys.prompt, None)
            if prompt is None:
                raise KeyError(f"the prompt module did not write {keys.prompt!r}")
        else:
            prompt = tensordict.get(keys.prompt, None)
        # Map the configured keys onto the policy's canonical observation keys.
        batch: dict = {ACTION: tensordict.get(keys.action), STATE_HISTORY: tensordict.get(keys.state_history)}
        if self.policy.text_proj is not None:
            batch[TEXT_EMBEDDING] = tensordict.get(keys.text_embedding)
        if self.policy.image_encoder is not None:
            if IMAGE_FEATURES in tensordict.keys(True):  # a frozen encoder's cached features
                batch[IMAGE_FEATURES] = tensordict.get(IMAGE_FEATURES)
            else:
                batch[IMAGE_HISTORY] = tensordict.get(keys.image)
        for key in (DIFFUSION_NOISE, DIFFUSION_TIMESTEP):  # drawn by the caller (data-parallel training)
            if key in tensordict.keys(True):
                batch[key] = tensordict.get(key)
        # A prompt pool with maps writes them beside the prompt (prompt.state_map, prompt.token_map,
        # prompt.delta_rank).
        out = self.policy.compute_loss(batch, prompt=prompt, state_map=tensordict.get(PROMPT_STATE_MAP, None),
                                       token_map=tensordict.get(PROMPT_TOKEN_MAP, None),
                                       delta=prompt_delta(tensordict))

        result = {"loss_diffusion": out["loss"]}
        if "moe_balance" in out:
            result["loss_moe_balance"] = self.moe_balance_coef * out["moe_balance"]
            result["moe_balance"] = out["moe_balance"].detach()
        mse, t = out["mse_per_sample"], out["timesteps"]
        for lo, hi in zip(self.bucket_edges[:-1], self.bucket_edges[1:]):
            sel = (t >= lo) & (t < hi)
            result[f"mse_t{lo}_{hi}"] = mse[sel].mean() if sel.any() else mse.new_tensor(float("nan"))
        return TensorDict(result, batch_size=[])
