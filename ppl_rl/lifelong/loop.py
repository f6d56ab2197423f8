"""The experiment: demonstrations, multi-skill pre-training, the lifelong sequence, evaluation.

Every method runs through :class:`LifelongExperiment` with the same data, step budget and
evaluation protocol; only the :class:`~ppl_rl.lifelong.strategies.Strategy` differs. This module
is the stage sequence; its parts are :mod:`~ppl_rl.lifelong.data`, :mod:`~ppl_rl.lifelong.trainer`,
:mod:`~ppl_rl.lifelong.evaluator`, :mod:`~ppl_rl.lifelong.pretraining` and :mod:`~ppl_rl.lifelong.report`.

Steps of the journal (``state.json`` of the :class:`~ppl_rl.rundir.RunDir`): ``demos``; ``pretrain/seg<j>``
and ``pretrain/train`` (:mod:`~ppl_rl.lifelong.trainer`), ``pretrain/eval`` (the pre-training skills
with the final EMA weights); per lifelong stage ``k``: ``stage<k>/seg<j>`` (the stage's skill is
evaluated after each segment, the best checkpoint kept), ``stage<k>/train``, ``stage<k>/eval`` (every
earlier skill with the kept weights, in each prompt mode); ``prompt_weights`` (prompt methods).

A run stopped anywhere (``kill -9`` included) resumes from the last finished segment and computes
the same numbers as an uninterrupted one on the same machine.

Started by ``torchrun`` (:mod:`ppl_rl.distributed`), every process trains its shard of each batch
and rank 0 alone collects demonstrations, evaluates and writes the run folder; :meth:`run_all`
returns the results on rank 0 and ``None`` on the others.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import torch

from ppl_rl import distributed
from ppl_rl.builders import demo_root, make_text_encoder
from ppl_rl.config import ADDED_SETTINGS, Config, config_error, to_dict
from ppl_rl.lifelong import report
from ppl_rl.lifelong.data import SkillData, run_skills
from ppl_rl.lifelong.evaluator import StageEvaluator
from ppl_rl.lifelong.pretraining import copy_pretraining
from ppl_rl.lifelong.strategies import ParamGroups, Strategy, TrainingData, make_strategy, strategy_class
from ppl_rl.lifelong.trainer import PhaseTrainer
from ppl_rl.rundir import default_run_dir
from ppl_rl.seeds import phase_seed

log = logging.getLogger(__name__)


class LifelongExperiment:
    """One method's full run, resumable.

    Args:
        cfg: the experiment configuration (``load_config``).
        resume: continue an existing run folder with the same configuration (default).
        overwrite: delete an existing run folder first. Never implied.
        progress: show progress bars.

    Example:
        >>> from ppl_rl.config import load_config
        >>> exp = LifelongExperiment(load_config(["profile=smoke", "run_dir=/tmp/ppl_smoke"]))  # doctest: +SKIP
        >>> results = exp.run_all()  # doctest: +SKIP
    """

    def __init__(self, cfg: Config, resume: bool = True, overwrite: bool = False, progress: bool = True) -> None:
        from ppl_rl.envs import get_suite
        from ppl_rl.loggers import make_logger
        from ppl_rl.rundir import RunDir

        ctx = self.ctx = distributed.context()
        if cfg.train.batch_size % ctx.world_size:
            raise config_error("train.batch_size", cfg.train.batch_size,
                               f"must be a multiple of the number of processes ({ctx.world_size})")
        self.cfg = cfg
        self.progress = progress = progress and ctx.is_main
        self.path = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
        self.suite = get_suite(cfg.env.suite)
        self.pretrain_skills, self.lifelong_skills = run_skills(cfg, self.suite)
        self.skill_ids = {s: self.suite.skill(s).index for s in self.pretrain_skills + self.lifelong_skills}
        config = to_dict(cfg)
        # Rank 0 creates (or checks) the folder; the other ranks then open it to read checkpoints.
        self.run = ctx.on_main(lambda: RunDir(self.path, config, resume=resume, overwrite=overwrite,
                                              added_settings=ADDED_SETTINGS))
        if not ctx.is_main:
            self.run = RunDir(self.path, config, resume=True, added_settings=ADDED_SETTINGS)
        self.logger = make_logger(cfg.logger if ctx.is_main else "none", self.path, self.path.name, config,
                                  wandb_mode=cfg.wandb_mode)
        self.data = SkillData(cfg, demo_root(cfg, self.path), self.skill_ids,
                              with_flow=strategy_class(cfg.method).reads_flow(cfg), progress=progress)
        self.trainer = PhaseTrainer(cfg, self.run, self.logger, progress=progress, ctx=ctx)
        self.text = None
        self.strategy: Strategy | None = None
        self.evaluator: StageEvaluator | None = None

    def _dataset(self, skill: str):
        """The training dataset of ``skill`` (``docs/study/prompt_share.py`` samples it)."""
        return self.data.dataset(skill)

    def _open(self) -> Strategy:
        """Builds the run's text encoder, strategy (initial weights) and evaluator, seeded."""
        torch.manual_seed(self.cfg.seed)
        self.text = self.data.text = make_text_encoder(self.cfg)
        self.ctx.on_main(self._demos)
        pre_ds = [self.data.dataset(sk) for sk in self.pretrain_skills]
        stats = self.data.normalization_stats(pre_ds, self.suite)
        dims = (pre_ds[0].state_dim, pre_ds[0].action_dim, self.text.embed_dim)
        self.strategy = make_strategy(self.cfg, *dims, stats)
        self.evaluator = StageEvaluator(self.cfg, self.strategy, self.data, self.suite, self.path / "videos",
                                        progress=self.progress)
        return self.strategy

    def _demos(self) -> None:
        episodes = {s: self.cfg.data.pretrain_episodes for s in self.pretrain_skills}
        episodes.update({s: self.cfg.data.lifelong_episodes for s in self.lifelong_skills})
        # Also when the journal has them: a run folder moved or copied away from the shared demo
        # root finds none there, and collects them again (seeded: the same demonstrations).
        self.data.ensure_demos(episodes)
        if not self.run.is_done("demos"):
            self.run.mark_done("demos", {"root": str(self.data.root)})

    # ------------------------------------------------------------------ the run
    def run_all(self, stop_after: str | None = None) -> dict:
        """Runs (or resumes) every stage and writes ``results.json``; returns the results.

        Args:
            stop_after: ``"pretrain"`` stops after pre-training and its evaluation (the run folder
                can then be continued by the same command without it). ``None`` runs everything.

        A finished run (``results.json`` present) is not recomputed: its results are returned.
        """
        from ppl_rl.results import load_results

        if stop_after not in (None, "pretrain"):
            raise ValueError(f"stop_after must be None or 'pretrain', got {stop_after!r}")
        ctx = self.ctx
        if ctx.broadcast((self.path / "results.json").exists() if ctx.is_main else None):
            log.info("%s is a finished run; returning its results", self.path)
            return load_results(self.path / "results.json") if ctx.is_main else None
        t_start = time.perf_counter()
        self._open()
        try:
            return self._run_all(stop_after, t_start)
        finally:
            self.evaluator.close()  # its worker processes (eval.workers > 1), if any

    def _run_all(self, stop_after: str | None, t_start: float) -> dict | None:
        from ppl_rl.data.dataset import MultiSkillDataset

        cfg, run, trainer, ctx, s = self.cfg, self.run, self.trainer, self.ctx, self.strategy
        ev = self.evaluator
        if ctx.is_main:
            ev.rebuild_cache(run.payload(step) for step in run.done_steps())

        # --- pre-training
        torch.manual_seed(phase_seed(cfg.seed, 0))
        groups = s.setup_pretrain()
        n_params = s.trainable_parameters()
        if not trainer.finished("pretrain") and cfg.pretrain_from:
            source = Path(cfg.pretrain_from)
            ctx.on_main(lambda: ev.adopt(copy_pretraining(source, run, to_dict(cfg)), source=str(source)))
        pre_ds = [self.data.dataset(sk) for sk in self.pretrain_skills]
        if trainer.finished("pretrain"):
            phase = trainer.load_final("pretrain", s)
        else:
            sampler = MultiSkillDataset.from_datasets(pre_ds, seed=cfg.seed)
            torch.manual_seed(phase_seed(cfg.seed, 0, salt=1))
            phase = trainer.train("pretrain", s, groups, sampler, cfg.train.pretrain_steps)
            trainer.finish("pretrain", s, phase)
        for sk in self.pretrain_skills:
            s.register_skill(sk, self.skill_ids[sk])
        pre_eval = ctx.on_main(lambda: run.journaled("pretrain/eval", lambda: {
            sk: ev.entry(sk, s.learn_mode, "pretrain") for sk in self.pretrain_skills}))
        stages = [report.stage_entry(0, self.pretrain_skills, n_params, phase)] if ctx.is_main else []

        # --- lifelong stages
        stage_evals: list[dict] = []
        if stop_after == "pretrain":
            return self._results(pre_eval, stages, stage_evals, t_start) if ctx.is_main else None
        if s.lifelong:
            s.learned(pre_ds)
        for k, skill, groups, current in self._lifelong_stages(s, with_data=True):
            name = f"stage{k}"
            n_params = s.trainable_parameters()
            if trainer.finished(name):
                phase = trainer.load_final(name, s)
            else:
                phase = self._train_stage(k, skill, groups, current)
            s.learned([current])
            earlier = self.pretrain_skills + self.lifelong_skills[: k - 1]
            stage_evals.append(ctx.on_main(lambda name=name, earlier=earlier: run.journaled(
                f"{name}/eval", lambda: {m: {sk: ev.entry(sk, m, name) for sk in earlier} for m in s.eval_modes()})))
            if ctx.is_main:
                stages.append(report.stage_entry(k, [skill], n_params, phase, s.stage_facts()))

        if not ctx.is_main:
            return None
        weights = None
        if s.uses_prompts and s.lifelong:
            weights = run.journaled("prompt_weights",
                                      lambda: ev.prompt_weights(self.pretrain_skills + self.lifelong_skills))
        results = self._results(pre_eval, stages, stage_evals, t_start)
        report.write_outputs(self.path, results, self.logger, prompt_weights=weights,
                             prompt_query_type=s.prompt_query_type)
        return results

    def _lifelong_stages(self, s: Strategy, with_data: bool, until: Callable[[int], bool] | None = None
                         ) -> Iterator[tuple[int, str, ParamGroups, TrainingData | None]]:
        """The lifelong stage sequence, the one copy of it (:meth:`run_all` and :meth:`restore`):
        each stage ``k`` (1-based) with its skill, prepared for its weights, as
        ``(k, skill, parameter groups, the skill's dataset or None)``.

        Each stage's structure is set up (:meth:`~ppl_rl.lifelong.strategies.Strategy.setup_stage`)
        and its skill registered before it is yielded; none for a method without lifelong stages.

        Args:
            s: the run's strategy, its pre-training skills registered.
            with_data: the stage's training data, for training: the stage is seeded first
                (``phase_seed(seed, k)``) and ``setup_stage`` reads the data. ``False``: structure
                only (the weights are loaded next), no data, no seeding.
            until: a stage ``k`` for which it is false ends the sequence before it is set up.
        """
        if not s.lifelong:
            return
        for k, skill in enumerate(self.lifelong_skills, start=1):
            if until is not None and not until(k):
                return
            sid = self.skill_ids[skill]
            current = None
            if with_data:
                torch.manual_seed(phase_seed(self.cfg.seed, k))
                current = self.data.dataset(skill)
            groups = s.setup_stage(k, skill, sid, data=current)
            s.register_skill(skill, sid)
            yield k, skill, groups, current

    def _results(self, pre_eval: dict, stages: list[dict], stage_evals: list[dict], t_start: float) -> dict:
        return report.run_results(self.cfg, self.text, self.strategy, self.pretrain_skills,
                                  self.lifelong_skills, pre_eval, stages, stage_evals, time.perf_counter() - t_start)

    def _train_stage(self, k: int, skill: str, groups, current) -> dict:
        """Trains lifelong stage ``k``, keeps its best checkpoint and marks the stage finished."""
        s, name = self.strategy, f"stage{k}"
        sampler = s.train_data(k, skill, current)
        cached = self._cache_image_features(s, name, sampler, current)
        torch.manual_seed(phase_seed(self.cfg.seed, k, salt=1))
        try:
            phase = self.trainer.train(name, s, groups, sampler, self.cfg.train.lifelong_steps, eval_skill=skill,
                                       evaluate=lambda tag: self.evaluator.entry(skill, s.learn_mode, tag=tag))
        finally:
            if cached:
                current.clear_image_features()

        def kept() -> dict:  # rank 0: the kept checkpoint's digest and test episodes
            best_eval = phase["history"][phase["best_segment"]]["eval"]
            phase["action_digest"] = self.evaluator.action_digest(skill, s.learn_mode)
            if best_eval["fingerprint"] != s.fingerprint(skill, self.skill_ids[skill], s.learn_mode):
                raise RuntimeError(f"{name}: the kept weights are not those of the best checkpoint "
                                   f"(segment {phase['best_segment']})")
            if self.cfg.eval.test_episodes:  # the kept checkpoint on initial states that did not choose it
                phase["test"] = self.evaluator.entry(skill, s.learn_mode, tag=f"{name}_test",
                                                     episodes=self.cfg.eval.test_episodes,
                                                     seed=self.cfg.eval.test_seed)
            return phase

        phase = self.ctx.on_main(kept)
        self.trainer.finish(name, s, phase)
        return phase

    def _cache_image_features(self, s: Strategy, name: str, sampler, current) -> bool:
        """A stage that trains nothing of the image encoder (PPL's, LoRA's on its default targets)
        and samples the current skill's demos only reads each frame's features, encoded once
        (:meth:`~ppl_rl.data.dataset.DemoDataset.cache_image_features`), instead of running the
        encoder on every batch. The features are of the stored frames: a random shift
        (``policy.image_shift``) is not applied in such a stage. Returns whether it did."""
        encoder = s.policy.image_encoder
        if (encoder is None or sampler is not current or self.trainer.finished(name)
                or any(p.requires_grad for p in encoder.parameters())):
            return False
        n = current.cache_image_features(encoder, progress=self.progress)
        log.info("%s: the frozen image encoder's features of %d frames cached for the stage", name, n)
        if encoder.shift:  # the features are of the frames as stored: no shift in this stage
            log.info("%s: policy.image_shift=%d applies where the image encoder trains; this stage reads the "
                     "features of unshifted frames", name, encoder.shift)
        return True

    # ------------------------------------------------------------------ a finished run's policy
    def restore(self, upto_stage: int | None = None) -> tuple[Strategy, list[str]]:
        """Rebuilds the run's policy as it stands after its last finished phase.

        Args:
            upto_stage: stop after this lifelong stage (0: after pre-training); ``None``: the last.

        Returns:
            The strategy (weights loaded, structure replayed) and the skills learned so far.

        Raises:
            FileNotFoundError: the run has not finished pre-training.
        """
        if not self.trainer.finished("pretrain"):
            raise FileNotFoundError(f"{self.path} has no finished pre-training (checkpoints/pretrain_final.pt)")
        s = self._open()
        s.setup_pretrain()
        self.trainer.load_final("pretrain", s)
        learned = list(self.pretrain_skills)
        for sk in learned:
            s.register_skill(sk, self.skill_ids[sk])
        ready = lambda k: self.trainer.finished(f"stage{k}") and (upto_stage is None or k <= upto_stage)  # noqa: E731
        for k, skill, _, _ in self._lifelong_stages(s, with_data=False, until=ready):
            self.trainer.load_final(f"stage{k}", s)
            learned.append(skill)
        s.modules.eval()
        return s, learned

    def evaluate_lighting(self, lightings: list[str], episodes: int | None = None, upto_stage: int | None = None,
                          skills: list[str] | None = None, modes: list[str] | None = None) -> dict:
        """Success of the run's policy on learned skills under each lighting.

        Args:
            lightings: lighting presets or schedules (``"warm->cold"``).
            episodes: episodes per skill and lighting (default ``eval.episodes``).
            upto_stage: the policy after this lifelong stage (0: the pre-trained policy);
                ``None``: the latest.
            skills: a subset of the learned skills (default: all of them).
            modes: prompt modes (default: the run's; ``open`` for methods without prompts).

        Returns ``{mode: {lighting: {skill: EvalResult dict}}}``.
        """
        s, learned = self.restore(upto_stage)
        if skills:
            unknown = [sk for sk in skills if sk not in learned]
            if unknown:
                raise ValueError(f"skills {unknown} are not learned by {self.path} at that stage; learned: {learned}")
            learned = list(skills)
        valid = s.eval_modes()
        modes = list(modes) if modes else valid
        bad = [m for m in modes if m not in valid]
        if bad:
            raise ValueError(f"modes {bad} do not apply to method {self.cfg.method!r}; valid: {valid}")
        return {mode: {light: {sk: self.evaluator.evaluate(sk, mode, episodes=episodes, lighting=light,
                                                           tag=f"lighting_{light}").to_dict() for sk in learned}
                       for light in lightings} for mode in modes}
