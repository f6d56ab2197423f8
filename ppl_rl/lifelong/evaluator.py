"""Evaluation of a run's policy: seeded success rates, fingerprints, action digests, prompt weights.

Every evaluation of the stage loop goes through :class:`StageEvaluator`. A result is keyed by the
policy's fingerprint (:meth:`~ppl_rl.lifelong.strategies.Strategy.fingerprint`: every tensor it
computes with, bit for bit): a policy already evaluated on the same seeded episodes is not run
again, its earlier result is reused and the entry says where it comes from (``reused_from``).
With ``eval.workers > 1`` an evaluation's episodes are spread over worker processes that start at
the first evaluation and serve the run (:mod:`ppl_rl.evaluation.workers`; the same results).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from functools import partial
from pathlib import Path
from typing import Any

import torch

from ppl_rl import keys
from ppl_rl.builders import make_policy_env
from ppl_rl.config import Config
from ppl_rl.lifelong.data import SkillData
from ppl_rl.lifelong.strategies import Strategy


class StageEvaluator:
    """Evaluates one strategy's policies on the run's skills.

    Args:
        cfg: the experiment configuration (``eval.*``: episodes, seed, videos, batched envs,
            worker processes).
        strategy: the method, with its current weights.
        data: the run's data (the text encoder, the probe windows of the action digests).
        suite: the skill suite (skill horizons).
        video_root: folder of the evaluation videos (``<run>/videos``).
        progress: show progress bars.

    Example:
        >>> ev = StageEvaluator(cfg, strategy, data, suite, run_path / "videos")  # doctest: +SKIP
        >>> entry = ev.entry("grasp_cube", "open", tag="pretrain")  # doctest: +SKIP
        >>> entry["success_rate"], entry["fingerprint"]  # doctest: +SKIP
        >>> ev.close()  # the worker processes, with eval.workers > 1  # doctest: +SKIP
    """

    def __init__(self, cfg: Config, strategy: Strategy, data: SkillData, suite: Any, video_root: Path,
                 progress: bool = True) -> None:
        self.cfg = cfg
        self.strategy = strategy
        self.data = data
        self.suite = suite
        self.video_root = Path(video_root)
        self.progress = progress
        self._cache: dict[tuple, dict] = {}
        self._workers = None  # the EvalWorkers pool, started at the first parallel evaluation

    def close(self) -> None:
        """Stops the evaluation worker processes, if any (the next evaluation starts new ones)."""
        if self._workers is not None:
            self._workers.close()
            self._workers = None

    def _key(self, skill: str, fingerprint: str, episodes: int | None = None, seed: int | None = None) -> tuple:
        return (skill, fingerprint, episodes or self.cfg.eval.episodes,
                self.cfg.eval.seed if seed is None else seed)

    def _entry_key(self, entry: dict) -> tuple:
        """The cache key of a results entry: its skill, fingerprint, episodes and seed."""
        return self._key(entry["skill"], entry["fingerprint"], entry.get("n"), entry.get("eval_seed"))

    def _policy(self, skill: str, mode: str, seed: int | None):
        sid = self.data.skill_ids[skill]
        return self.strategy.eval_policy(self.data.text, skill, sid, mode=mode, seed=seed)

    # ------------------------------------------------------------------ success rates
    def evaluate(self, skill: str, mode: str, episodes: int | None = None, lighting: str | None = None,
                 tag: str = "eval", seed: int | None = None):
        """Runs the seeded evaluation episodes of ``skill`` (``eval.episodes`` from ``eval.seed``,
        unless given); returns the ``EvalResult``. With ``eval.workers > 1`` the episodes are split
        over that many worker processes (the same result, bit for bit)."""
        from ppl_rl.evaluation import EvalWorkers, evaluate_policy, evaluate_policy_parallel
        from ppl_rl.evaluation.evaluate import FIXED_STATES_SEED

        cfg = self.cfg
        # seed=None: the evaluator reseeds the global generator at every episode, so each episode
        # is reproducible on its own whatever the order of evaluation.
        policy = self._policy(skill, mode, seed=None)
        n = episodes or cfg.eval.episodes
        videos = min(cfg.eval.videos, n)
        if seed is None:  # the scored episodes: on LIBERO, its fixed initial states in order
            fixed = self.suite.fixed_initial_states
            if fixed and n > fixed:
                raise ValueError(f"eval.episodes={n}: {cfg.env.suite} has {fixed} fixed initial states per task")
            seed = FIXED_STATES_SEED if fixed else cfg.eval.seed
        run = {"skill": self.data.skill_ids[skill], "progress": self.progress,
               "desc": f"eval {skill} ({mode})", "n_video": videos,
               "video_dir": self.video_root / tag / mode if videos else None}
        # Images only where something reads them (flow, videos): rendering is most of an env step.
        # The flow is deferred to the policy, which computes it once per planned chunk, and only
        # the frames it reads then are rendered (all of them for videos).
        make_env = partial(make_policy_env, cfg, skill, lighting=lighting, with_flow=self.data.with_flow,
                           render=bool(videos), defer_flow=True, lazy_render=not videos)
        if cfg.eval.workers > 1:
            if self._workers is None:
                self._workers = EvalWorkers(cfg.eval.workers)
            return evaluate_policy_parallel(policy, make_env, n, seed, workers=self._workers,
                                            n_envs=cfg.eval.n_envs,
                                            instructions=[self.suite.skill(skill).instruction], **run)
        env = make_env(n_envs=min(cfg.eval.n_envs, n))
        try:
            return evaluate_policy(policy, env, n, seed=seed, **run)
        finally:
            env.close()

    def entry(self, skill: str, mode: str, tag: str, episodes: int | None = None, seed: int | None = None) -> dict:
        """Evaluation of ``skill`` as a results entry, with the policy's fingerprint and digest.

        When a policy with the same fingerprint (every tensor it computes with, bit for bit, and
        the same arithmetic) was already evaluated on the same seeded episodes, its result is
        reused and the entry says so (``reused_from``): the evaluation would repeat it exactly.
        The fingerprint names the tensors, not the code path that computes with them, so an entry
        is reused only when its action digest (the chunks predicted on fixed demo windows) is also
        the one computed now: an entry whose arithmetic differed in the last bits (made by another
        version of the package, as one adopted with a ``pretrain_from`` pre-training can be, or by
        a kernel that torch chose differently) is evaluated again.
        """
        fp = self.strategy.fingerprint(skill, self.data.skill_ids[skill], mode)
        key = self._key(skill, fp, episodes, seed)
        digest = self.action_digest(skill, mode)
        cached = self._cache.get(key)
        if cached is not None and cached.get("action_digest") == digest:
            entry = dict(cached)
            entry["reused_from"] = entry.get("reused_from", entry["tag"])
        else:
            entry = self.evaluate(skill, mode, episodes=episodes, tag=tag, seed=seed).to_dict()
            if seed is not None:
                entry["eval_seed"] = seed
            cached = None
        entry.update(skill=skill, mode=mode, tag=tag, fingerprint=fp, action_digest=digest)
        if cached is None:
            self._cache[key] = entry
        return entry

    # ------------------------------------------------------------------ the cache
    def rebuild_cache(self, payloads: Iterable[Any]) -> None:
        """Refills the cache from the journal payloads of a resumed run (every entry found in them)."""

        def walk(obj):
            if isinstance(obj, dict):
                if "fingerprint" in obj and "skill" in obj:
                    self._cache.setdefault(self._entry_key(obj), obj)
                else:
                    for v in obj.values():
                        walk(v)
            elif isinstance(obj, list):
                for v in obj:
                    walk(v)

        for payload in payloads:
            walk(payload)

    def adopt(self, entries: Iterable[dict], source: str) -> None:
        """Takes another run's entries into the cache, marked as coming from ``source``.

        They stand for this run's evaluations only where the policy is the same to the bit (same
        fingerprint: same method, same tensors); the reused entries then say where they come from.
        """
        for entry in entries:
            self._cache.setdefault(self._entry_key(entry),
                                   {**entry, "reused_from": f"{source}:{entry['tag']}"})

    # ------------------------------------------------------------------ how the policy acts
    def action_digest(self, skill: str, mode: str) -> str:
        """sha256 of the action chunks the policy predicts for fixed demo windows of ``skill``.

        The same digest at two stages means the policy acts on that skill bit for bit the same
        (how ``scoped`` PPL and task-specific adapters keep old skills exactly).
        """
        planner = self._policy(skill, mode, seed=0).module[-1].planner
        with torch.no_grad():
            chunk = planner(self.data.probe(skill))[keys.ACTION_CHUNK]
        return hashlib.sha256(chunk.contiguous().numpy().tobytes()).hexdigest()

    def prompt_weights(self, skills: list[str]) -> dict[str, list[list[float]]]:
        """Pool weights ``alpha`` at every step of one seeded episode per skill (``open`` mode).

        The paper's weight-response figure: with a text-flow query, skills that share motions
        respond alike even when their instructions differ. The strategy computes the weights
        (:meth:`~ppl_rl.lifelong.strategies.Strategy.prompt_weights`).
        """
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        cfg = self.cfg
        out = {}
        for skill in skills:
            sid = self.data.skill_ids[skill]
            env = make_policy_env(cfg, skill, with_flow=self.data.with_flow)
            try:
                env.set_seed(cfg.eval.seed + sid)
                policy = self._policy(skill, "open", seed=0)
                with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                    td = env.rollout(self.suite.skill(skill).horizon, policy, break_when_any_done=True)
                    weights = self.strategy.prompt_weights(td)
            finally:
                env.close()
            if weights is None:
                raise ValueError(f"method {self.strategy.name!r} has no prompt weights to record")
            out[skill] = weights.tolist()
        return out
