"""Untrained strategies for measurements, tests and examples: weights that have seen no data."""

from __future__ import annotations

import torch

from ppl_rl import keys
from ppl_rl.config import Config
from ppl_rl.lifelong.strategies.base import Strategy
from ppl_rl.lifelong.strategies.registry import make_strategy


def unit_stats(state_dim: int, action_dim: int) -> dict:
    """Normalisation statistics of range [-1, 1], mean 0 and std 1: for a policy that has not seen
    data (its initial weights), in benchmarks, tests and composition examples."""
    ones = {"min": -torch.ones(state_dim), "max": torch.ones(state_dim), "mean": torch.zeros(state_dim),
            "std": torch.ones(state_dim)}
    return {keys.STATE: ones, keys.ACTION: {k: v[:action_dim] for k, v in ones.items()}}


def initial_strategy(cfg: Config, text_dim: int, skills: dict[str, int], state_dim: int, action_dim: int) -> Strategy:
    """The strategy of ``cfg.method`` with its initial weights (:func:`unit_stats`), ``skills``
    (``{name: index}``) registered after pre-training, in eval mode.

    What the measurements of evaluation cost need: that cost does not depend on the weights.
    """
    strategy = make_strategy(cfg, state_dim, action_dim, text_dim, unit_stats(state_dim, action_dim))
    strategy.setup_pretrain()
    for name, index in skills.items():
        strategy.register_skill(name, index)
    strategy.modules.eval()
    return strategy
