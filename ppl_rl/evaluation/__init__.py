"""Collector-driven evaluation of policies over fixed, seeded initial states."""

from __future__ import annotations

from ppl_rl.evaluation.evaluate import (
    EpisodeSeeder,
    EvalResult,
    episode_seeds,
    evaluate_policy,
    evaluate_skills,
    wilson_interval,
)
from ppl_rl.evaluation.video import write_video

__all__ = [
    "EpisodeSeeder",
    "EvalResult",
    "episode_seeds",
    "evaluate_policy",
    "evaluate_skills",
    "wilson_interval",
    "write_video",
]
