"""Evaluation of policies over fixed, seeded initial states: one engine (lock-step rollouts of a
batched env; an unbatched env is a batch of one), in one process or spread over worker processes
that run the same engine (:mod:`ppl_rl.evaluation.workers`)."""

from __future__ import annotations

from ppl_rl.evaluation.evaluate import (
    Episode,
    EpisodeSeeder,
    EvalResult,
    episode_seeds,
    evaluate_policy,
    evaluate_skills,
    wilson_interval,
)
from ppl_rl.evaluation.video import write_video
from ppl_rl.evaluation.workers import (
    EvalWorkers,
    UnpicklablePolicyError,
    evaluate_policy_parallel,
    portable_policy,
    split_episodes,
)

__all__ = [
    "Episode",
    "EpisodeSeeder",
    "EvalResult",
    "EvalWorkers",
    "UnpicklablePolicyError",
    "episode_seeds",
    "evaluate_policy",
    "evaluate_policy_parallel",
    "evaluate_skills",
    "portable_policy",
    "split_episodes",
    "wilson_interval",
    "write_video",
]
