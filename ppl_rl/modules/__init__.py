"""TensorDict modules and transforms of PPL, usable one by one in any TorchRL agent.

Chain: :class:`OpticalFlowTransform` (env or replay-buffer transform) -> :class:`TextEmbedding`
-> :class:`MotionAwareQuery` -> :class:`PrimitivePromptPool` -> :class:`ChunkDiffusionActor`
(a :class:`DiffusionPolicy` whose :class:`PromptDiT` prefixes every self-attention layer with
the pool's prompt).
"""

from __future__ import annotations

from ppl_rl.modules.actor import EMA, ChunkDiffusionActor, DiffusionChunkPlanner, DiffusionPolicy, DiffusionPolicyConfig
from ppl_rl.modules.attention import CrossAttention, PrefixSelfAttention, prefix_causal_mask
from ppl_rl.modules.flow import (
    FLOW_BACKENDS,
    DeferredFlow,
    OpticalFlowTransform,
    RaftFlow,
    compute_flow,
    deferred_flow_keys,
    make_flow_estimator,
)
from ppl_rl.modules.lora import TaskLoRA
from ppl_rl.modules.moe import MoEFeedForward
from ppl_rl.modules.prompt_pool import POOL_MODES, PrimitivePromptPool, orthogonal_rows, split_prompt
from ppl_rl.modules.query import QUERY_TYPES, FlowEncoder, MotionAwareQuery
from ppl_rl.modules.text import TEXT_ENCODERS, TextEmbedding
from ppl_rl.modules.transformer import PromptDiT

__all__ = [
    "EMA",
    "FLOW_BACKENDS",
    "POOL_MODES",
    "QUERY_TYPES",
    "TEXT_ENCODERS",
    "CrossAttention",
    "ChunkDiffusionActor",
    "DeferredFlow",
    "DiffusionChunkPlanner",
    "DiffusionPolicy",
    "DiffusionPolicyConfig",
    "FlowEncoder",
    "MoEFeedForward",
    "MotionAwareQuery",
    "OpticalFlowTransform",
    "PrefixSelfAttention",
    "PrimitivePromptPool",
    "PromptDiT",
    "RaftFlow",
    "TaskLoRA",
    "TextEmbedding",
    "compute_flow",
    "deferred_flow_keys",
    "make_flow_estimator",
    "orthogonal_rows",
    "prefix_causal_mask",
    "split_prompt",
]
