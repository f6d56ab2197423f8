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

Modules: :mod:`~ppl_rl.lifelong.strategies.base` (the abstract :class:`Strategy`, the
:class:`TrainingData` a stage gets, :class:`MultitaskStrategy`), :mod:`~ppl_rl.lifelong.strategies.baselines`
(MoE, sequential, ER, LoRA), :mod:`~ppl_rl.lifelong.strategies.ppl` (PPL, its ablations and
variants), :mod:`~ppl_rl.lifelong.strategies.prompt_init` (initialisation maths of the prompt pool),
:mod:`~ppl_rl.lifelong.strategies.fingerprint` (what a skill's policy reads, hashed),
:mod:`~ppl_rl.lifelong.strategies.registry` (:data:`STRATEGIES`, :func:`make_strategy`) and
:mod:`~ppl_rl.lifelong.strategies.fixtures` (untrained strategies: :func:`unit_stats`,
:func:`initial_strategy`).
"""

from __future__ import annotations

from ppl_rl.lifelong.strategies.base import MultitaskStrategy, ParamGroups, Strategy, TrainingData
from ppl_rl.lifelong.strategies.baselines import (
    ERStrategy,
    LoRAStrategy,
    MoEStrategy,
    SequentialStrategy,
    lora_adapters,
)
from ppl_rl.lifelong.strategies.fixtures import initial_strategy, unit_stats
from ppl_rl.lifelong.strategies.ppl import (
    PPLAlg1Strategy,
    PPLCrossStrategy,
    PPLNoPretrainStrategy,
    PPLStrategy,
    PPLTextStrategy,
)
from ppl_rl.lifelong.strategies.prompt_init import initial_prompt_std
from ppl_rl.lifelong.strategies.registry import STRATEGIES, make_strategy, pretraining_kin, strategy_class

__all__ = [
    "STRATEGIES", "ERStrategy", "LoRAStrategy", "MoEStrategy", "MultitaskStrategy", "PPLAlg1Strategy",
    "PPLCrossStrategy", "PPLNoPretrainStrategy", "PPLStrategy", "PPLTextStrategy", "ParamGroups",
    "SequentialStrategy", "Strategy", "TrainingData", "initial_prompt_std", "initial_strategy",
    "lora_adapters", "make_strategy", "pretraining_kin", "strategy_class", "unit_stats",
]
