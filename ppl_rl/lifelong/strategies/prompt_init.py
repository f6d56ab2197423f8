"""Initialisation maths of the prompt pool: the initial prompts' scale and a stage's new components."""

from __future__ import annotations

import torch

from torch import nn

from ppl_rl import keys
from ppl_rl.config import Config
from ppl_rl.modules.actor import DiffusionPolicy
from ppl_rl.modules.attention import projection_rms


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



def new_component_std(policy: DiffusionPolicy, prompt_targets: str) -> float:
    """Per-entry std of a stage's new components with ``prompt.placement=post_proj``: the RMS of
    the projected keys and values the prompts sit beside (every self-attention's, and with
    ``prompt_targets=self_cross`` every cross-attention's too), as trained so far."""
    attn = [layer.self_attn for layer in policy.model.cond_layers]
    attn += [m for layer in policy.model.layers for m in (layer.self_attn, layer.cross_attn)
             if prompt_targets == "self_cross" or m is layer.self_attn]
    return projection_rms(*(lin for a in attn for lin in (a.k_proj, a.v_proj)))


def mean_query(query: nn.Module, data, n: int = 256) -> torch.Tensor:
    """Mean prompt query ``[Dq]`` of ``query`` over ``n`` training windows of ``data`` (a
    :class:`~ppl_rl.lifelong.strategies.base.TrainingData`); the data's sampling state is left as it
    was (the stage's batches do not change)."""
    state = data.state_dict()
    batch = data.sample(n)
    data.load_state_dict(state)
    with torch.no_grad():
        return query(batch)[keys.PROMPT_QUERY].mean(0)
