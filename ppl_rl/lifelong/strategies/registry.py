"""The methods by name: their strategy classes, pre-training families and the factory."""

from __future__ import annotations

from ppl_rl.config import METHODS, Config
from ppl_rl.lifelong.strategies.base import MultitaskStrategy, Strategy
from ppl_rl.lifelong.strategies.baselines import ERStrategy, LoRAStrategy, MoEStrategy, SequentialStrategy
from ppl_rl.lifelong.strategies.ppl import (
    PPLAlg1Strategy,
    PPLCrossStrategy,
    PPLNoPretrainStrategy,
    PPLStrategy,
    PPLTextStrategy,
)

STRATEGIES: dict[str, type[Strategy]] = {
    "multitask": MultitaskStrategy,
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

