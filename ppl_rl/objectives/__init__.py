"""Training objectives (TorchRL ``LossModule`` subclasses)."""

from __future__ import annotations

from ppl_rl.objectives.diffusion import DiffusionLoss

__all__ = ["DiffusionLoss"]
