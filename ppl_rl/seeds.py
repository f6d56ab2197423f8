"""The constants every seed of a run is derived with, in one place.

A run has three seeds of its own (``seed``, ``data.seed``, ``eval.seed``); every random stream it
uses is derived from one of them with a constant below, so that two streams never coincide by
accident. The values are part of every result (changing one changes every number a run gives,
and no longer reproduces the stored runs), so they are constants, not settings.

Streams without a constant of their own: the demonstration attempts of skill ``k``
(``SeedSequence([data.seed, k])``, :func:`ppl_rl.data.demo_episode_seeds`), the sampling of the
pre-training mixture and the prompt pool (the run's ``seed`` itself).
"""

from __future__ import annotations

__all__ = [
    "DATASET_SEED_FACTOR",
    "EVAL_STREAM",
    "PHASE_SEED_FACTOR",
    "PHASE_SEED_STEP",
    "POOL_SEED_FACTOR",
    "PROBE_SEED",
    "REPLAY_SEED_FACTOR",
]

#: Domain separation of the evaluation initial states (ASCII "EVAL"): episode ``e`` of skill
#: ``k`` starts from ``SeedSequence([EVAL_STREAM, eval.seed, k, e])``, never from the state of a
#: demonstration (whose seed sequences have no such first word), even with the same seeds
#: (:func:`ppl_rl.evaluation.episode_seeds`).
EVAL_STREAM = 0x4556414C

#: The global RNG at the start of phase ``p`` (0: pre-training, ``k``: lifelong stage ``k``) is
#: seeded ``seed * PHASE_SEED_FACTOR + p * PHASE_SEED_STEP + salt`` (both primes), so that each
#: phase is independent of how the ones before it were computed
#: (:func:`phase_seed`).
PHASE_SEED_FACTOR = 1_000_003
PHASE_SEED_STEP = 7_919

#: The window sampler of skill ``i``'s training dataset is seeded ``seed * DATASET_SEED_FACTOR + i``
#: (:meth:`ppl_rl.lifelong.data.SkillData.dataset`).
DATASET_SEED_FACTOR = 7919

#: ER's mixture of the current skill and the replay buffers in stage ``k`` is seeded
#: ``seed * REPLAY_SEED_FACTOR + k`` (:class:`ppl_rl.lifelong.strategies.ERStrategy`).
REPLAY_SEED_FACTOR = 1000

#: The components a prompt pool adds when it holds ``n`` are drawn from the generator seeded
#: ``pool seed * POOL_SEED_FACTOR + n``, so that expanding a reloaded pool draws what expanding
#: the original drew (:class:`ppl_rl.modules.prompt_pool.PrimitivePromptPool`).
POOL_SEED_FACTOR = 1_000_003

#: The fixed demonstration windows the action digests are computed on: one seed whatever the
#: run's, so that the digests of runs with different seeds are computed on the same windows.
PROBE_SEED = 12345


def phase_seed(seed: int, phase: int, salt: int = 0) -> int:
    """Seed of the global RNG at the start of a phase (0: pre-training, k: lifelong stage k).

    Reseeding at every phase boundary makes each phase independent of how the previous ones were
    computed (in this process, or loaded from a checkpoint by a resumed run).
    """
    return (seed * PHASE_SEED_FACTOR + phase * PHASE_SEED_STEP + salt) % (2**63)
