"""The experiment: demonstrations, multi-skill pre-training, the lifelong sequence, evaluation.

Every method runs through :class:`LifelongExperiment` with the same data, step budget and
evaluation protocol; only the :class:`~ppl_rl.lifelong.strategies.Strategy` differs.

Stages and the journal (``state.json`` of the :class:`~ppl_rl.rundir.RunDir`):

- ``demos``: demonstrations of every skill (collected when missing, shared across runs);
- ``pretrain/seg<j>``: pre-training in ``eval.checkpoints_per_stage`` segments, a checkpoint
  after each; ``pretrain/eval``: the pre-training skills evaluated with the final (EMA) weights;
- ``stage<k>/seg<j>``: lifelong stage ``k``; after each segment the stage's skill is evaluated
  (the FWT checkpoints) and the best checkpoint is kept; ``stage<k>/eval``: with the best
  checkpoint, every earlier skill is evaluated (BWT), in each prompt mode.

A run stopped anywhere (``kill -9`` included) resumes from the last finished segment: model,
EMA, optimiser, schedule, sampler and RNG states are in the segment checkpoint, so the resumed
run computes the same numbers as an uninterrupted one on the same machine.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from ppl_rl import __version__, keys
from ppl_rl.builders import demo_root, make_optimizer, make_policy_env, make_text_encoder, segment_bounds
from ppl_rl.config import Config, to_dict
from ppl_rl.lifelong.strategies import Strategy, make_strategy

log = logging.getLogger(__name__)


def phase_seed(seed: int, phase: int, salt: int = 0) -> int:
    """Seed of the global RNG at the start of a phase (0: pre-training, k: lifelong stage k).

    Reseeding at every phase boundary makes each phase independent of how the previous ones were
    computed (in this process, or loaded from a checkpoint by a resumed run).
    """
    return (seed * 1_000_003 + phase * 7_919 + salt) % (2**63)


#: Methods whose pre-training is the same computation (same modules, loss and parameters).
PRETRAIN_FAMILY = {"multitask": "multitask", "sequential": "multitask", "er": "multitask", "lora": "multitask"}
#: Settings that only lifelong stages read (or that name the run): they may differ between a
#: run and the run whose pre-training it copies (``pretrain_from``).
LIFELONG_ONLY_KEYS = (
    "method", "profile", "run_dir", "pretrain_from", "logger", "wandb_mode",
    "data.lifelong_episodes", "data.lifelong_skills",
    "prompt.m_new", "prompt.modes",
    "baseline.lora_rank", "baseline.er_episodes_per_skill", "baseline.er_replay_fraction",
    "train.lifelong_steps", "train.lr_lifelong",
    "eval.videos", "eval.n_envs",
)


def pretraining_settings(config: dict) -> dict:
    """The settings a run's pre-training depends on, flattened, with its pre-training family."""
    from ppl_rl.rundir import flatten_config

    flat = {k: v for k, v in flatten_config(config).items() if k not in LIFELONG_ONLY_KEYS}
    flat["pretraining"] = PRETRAIN_FAMILY.get(config.get("method"), config.get("method"))
    return flat


def default_run_dir(cfg: Config) -> Path:
    return Path("runs") / f"{cfg.method}_{cfg.profile}_seed{cfg.seed}"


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
        >>> results = exp.run()  # doctest: +SKIP
    """

    def __init__(self, cfg: Config, resume: bool = True, overwrite: bool = False, progress: bool = True) -> None:
        from ppl_rl.envs import get_suite
        from ppl_rl.loggers import make_logger
        from ppl_rl.rundir import RunDir

        self.cfg = cfg
        self.progress = progress
        self.path = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
        self.suite = get_suite(cfg.env.suite)
        self.pretrain_skills = list(cfg.data.pretrain_skills) or list(self.suite.pretrain_skills)
        self.lifelong_skills = list(cfg.data.lifelong_skills) or list(self.suite.lifelong_skills)
        for name in self.pretrain_skills + self.lifelong_skills:
            self.suite.skill(name)  # unknown skill: error listing the valid ones
        overlap = set(self.pretrain_skills) & set(self.lifelong_skills)
        if overlap:
            raise ValueError(f"skills {sorted(overlap)} are both pre-training and lifelong skills")
        self.skill_ids = {s: self.suite.skill(s).index for s in self.pretrain_skills + self.lifelong_skills}
        self.run = RunDir(self.path, to_dict(cfg), resume=resume, overwrite=overwrite)
        self.logger = make_logger(cfg.logger, self.path, self.path.name, to_dict(cfg), wandb_mode=cfg.wandb_mode)
        self.demo_root = demo_root(cfg, self.path)
        self.text = None
        self.strategy: Strategy | None = None
        self.datasets: dict[str, Any] = {}
        self._probes: dict[str, Any] = {}
        self._eval_cache: dict[tuple, dict] = {}

    # ------------------------------------------------------------------ data
    def _ensure_demos(self) -> None:
        from ppl_rl.data.collect import collect_demos
        from ppl_rl.data.storage import read_meta, skill_dir

        cfg = self.cfg
        wanted = [(s, cfg.data.pretrain_episodes) for s in self.pretrain_skills]
        wanted += [(s, cfg.data.lifelong_episodes) for s in self.lifelong_skills]
        for skill, n in wanted:
            folder = skill_dir(self.demo_root, cfg.env.suite, skill)
            if (folder / "meta.json").exists():
                meta = read_meta(folder)
                if int(meta["n_episodes"]) != n:
                    raise ValueError(f"{folder} holds {meta['n_episodes']} episodes, the config asks for {n}; "
                                     "point data.root elsewhere or remove the folder")
                continue
            collect_demos(suite=cfg.env.suite, skills=[skill], episodes=n, image_size=cfg.env.image_size,
                          seed=cfg.data.seed, out=self.demo_root, lighting=cfg.env.lighting,
                          flow_backend=cfg.data.flow_backend, overwrite=False, progress=self.progress)
        self.run.mark_done("demos", {"root": str(self.demo_root)})

    def _dataset(self, skill: str):
        from ppl_rl.data.dataset import DemoDataset

        if skill not in self.datasets:
            self.datasets[skill] = DemoDataset(
                self.demo_root, skill, n_obs_steps=self.cfg.policy.n_obs_steps, horizon=self.cfg.policy.horizon,
                text_encoder=self.text, suite=self.cfg.env.suite, seed=self.cfg.seed * 7919 + self.skill_ids[skill],
                with_flow=self._reads_flow, action_label=self.cfg.data.action_label,
            )
        return self.datasets[skill]

    # ------------------------------------------------------------------ evaluation
    def _evaluate(self, skill: str, mode: str, episodes: int | None = None, lighting: str | None = None,
                  tag: str = "eval"):
        from ppl_rl.evaluation import evaluate_policy

        cfg = self.cfg
        sid = self.skill_ids[skill]
        # seed=None: the evaluator reseeds the global generator at every episode, so each episode
        # is reproducible on its own whatever the order of evaluation.
        policy = self.strategy.eval_policy(self.text, skill, sid, mode=mode, seed=None)
        n = episodes or cfg.eval.episodes
        videos = min(cfg.eval.videos, n)
        # Images only where something reads them (flow, videos): rendering is most of an env step.
        env = make_policy_env(cfg, skill, lighting=lighting, with_flow=self._reads_flow,
                              render=bool(videos), n_envs=min(cfg.eval.n_envs, n))
        try:
            return evaluate_policy(policy, env, n, seed=cfg.eval.seed, skill=sid, progress=self.progress,
                                   desc=f"eval {skill} ({mode})", n_video=videos,
                                   video_dir=self.path / "videos" / tag / mode if videos else None)
        finally:
            env.close()

    def _eval_entry(self, skill: str, mode: str, tag: str) -> dict:
        """Evaluation of ``skill`` as a results entry, with the policy's fingerprint and digest.

        When a policy with the same fingerprint (every tensor it computes with, bit for bit, and
        the same arithmetic) was already evaluated on the same seeded episodes, its result is
        reused and the entry says so (``reused_from``): the evaluation would repeat it exactly.
        """
        cfg = self.cfg
        fp = self.strategy.fingerprint(skill, self.skill_ids[skill], mode)
        key = (skill, fp, cfg.eval.episodes, cfg.eval.seed)
        if key in self._eval_cache:
            entry = dict(self._eval_cache[key])
            entry["reused_from"] = entry.get("reused_from", entry["tag"])
        else:
            entry = self._evaluate(skill, mode, tag=tag).to_dict()
        entry.update(skill=skill, mode=mode, tag=tag, fingerprint=fp,
                     action_digest=self._action_digest(skill, mode))
        self._eval_cache.setdefault(key, entry)
        return entry

    def _rebuild_eval_cache(self) -> None:
        """Refills the evaluation cache from the journal of a resumed run."""

        def walk(obj):
            if isinstance(obj, dict):
                if "fingerprint" in obj and "skill" in obj:
                    key = (obj["skill"], obj["fingerprint"], self.cfg.eval.episodes, self.cfg.eval.seed)
                    self._eval_cache.setdefault(key, obj)
                else:
                    for v in obj.values():
                        walk(v)
            elif isinstance(obj, list):
                for v in obj:
                    walk(v)

        for step in self.run.done_steps():
            walk(self.run.payload(step))

    def _action_digest(self, skill: str, mode: str) -> str:
        """sha256 of the action chunks the policy predicts for fixed demo windows of ``skill``.

        The same digest at two stages means the policy acts on that skill bit for bit the same
        (how ``scoped`` PPL and task-specific adapters keep old skills exactly).
        """
        import hashlib

        if skill not in self._probes:
            from ppl_rl.data.dataset import DemoDataset

            ds = DemoDataset(self.demo_root, skill, n_obs_steps=self.cfg.policy.n_obs_steps,
                             horizon=self.cfg.policy.horizon, text_encoder=self.text, suite=self.cfg.env.suite,
                             seed=12345, verify=False, with_flow=self._reads_flow)
            self._probes[skill] = ds.sample(8)
        sid = self.skill_ids[skill]
        policy = self.strategy.eval_policy(self.text, skill, sid, mode=mode, seed=0)
        actor = policy.module[-1]
        with torch.no_grad():
            chunk = actor(self._probes[skill].clone())[keys.ACTION_CHUNK]
        return hashlib.sha256(chunk.contiguous().numpy().tobytes()).hexdigest()

    def _record_prompt_weights(self) -> dict[str, list[list[float]]]:
        """Pool weights ``alpha`` at every step of one seeded episode per skill (``open`` mode).

        The paper's weight-response figure: with a text-flow query, skills that share motions
        respond alike even when their instructions differ.
        """
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        s, cfg = self.strategy, self.cfg
        out = {}
        for skill in self.pretrain_skills + self.lifelong_skills:
            sid = self.skill_ids[skill]
            env = make_policy_env(cfg, skill, with_flow=self._reads_flow)
            try:
                env.set_seed(cfg.eval.seed + sid)
                policy = s.eval_policy(self.text, skill, sid, mode="open", seed=0)
                with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
                    td = env.rollout(self.suite.skill(skill).horizon, policy, break_when_any_done=True)
                    _, weights = s.pool.compute(s.query(td)[keys.PROMPT_QUERY])
            finally:
                env.close()
            out[skill] = weights.tolist()
        return out

    @property
    def _reads_flow(self) -> bool:
        from ppl_rl.lifelong.strategies import STRATEGIES

        return STRATEGIES[self.cfg.method].reads_flow(self.cfg)

    @property
    def _learn_mode(self) -> str:
        """Mode of the evaluations made while a skill is learned (FWT checkpoints, digests).

        ``scoped`` for prompt methods: a skill is registered with the pool when its stage starts,
        so its scope is every component and the later ``scoped`` evaluations of that skill repeat
        the very same arithmetic (BWT exactly 0). Other methods have one mode, ``open``.
        """
        return "scoped" if self.strategy.uses_prompts else "open"

    def _modes(self) -> list[str]:
        return list(self.cfg.prompt.modes) if self.strategy.uses_prompts else ["open"]

    # ------------------------------------------------------------------ training
    def _train_phase(self, name: str, groups, sampler, total_steps: int, eval_skill: str | None) -> dict:
        """Trains one phase in checkpointed segments; returns ``{"history", "best_segment"}``."""
        from ppl_rl.modules.actor import EMA

        cfg, s = self.cfg, self.strategy
        optimizer, scheduler = make_optimizer(groups, cfg, total_steps)
        ema = EMA(s.modules, decay=cfg.policy.ema_decay)
        bounds = segment_bounds(total_steps, cfg.eval.checkpoints_per_stage)
        history: list[dict] = []
        best = (-1.0, -1)
        start_seg = 0
        last = f"{name}_last"
        if self.run.has_checkpoint(last):
            ck = self.run.load_checkpoint(last)
            s.modules.load_state_dict(ck["modules"])
            ema.load_state_dict(ck["ema"])
            optimizer.load_state_dict(ck["optimizer"])
            scheduler.load_state_dict(ck["scheduler"])
            sampler.load_state_dict(ck["sampler"])
            torch.set_rng_state(ck["rng"])
            history, best, start_seg = ck["history"], tuple(ck["best"]), ck["segment"] + 1
        s.modules.train()
        bar = tqdm(total=total_steps, initial=bounds[start_seg][0] if start_seg < len(bounds) else total_steps,
                   desc=f"train {name}", disable=not self.progress, leave=False)
        for seg in range(start_seg, len(bounds)):
            t0 = time.perf_counter()
            for step in range(*bounds[seg]):
                batch = sampler.sample(cfg.train.batch_size)
                out = s.loss(batch)
                loss = sum(v for k, v in out.items() if k.startswith("loss_"))
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                params = [p for g in optimizer.param_groups for p in g["params"]]
                torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
                optimizer.step()
                scheduler.step()
                ema.update()
                bar.update(1)
                if step % 50 == 0 or step == total_steps - 1:
                    value = loss.detach().item()
                    self.logger.log_scalar(f"train/{name}/loss", value, step=step)
                    bar.set_postfix(loss=f"{value:.4f}")
            record: dict[str, Any] = {"segment": seg, "step": bounds[seg][1], "train_s": time.perf_counter() - t0,
                                      "loss": loss.detach().item()}
            if eval_skill is not None:
                with ema.average_parameters(s.modules):
                    res = self._eval_entry(eval_skill, self._learn_mode, tag=f"{name}_seg{seg}")
                    if res["success_rate"] > best[0]:
                        best = (res["success_rate"], seg)
                        self.run.save_checkpoint(f"{name}_best", {"modules": s.modules.state_dict()})
                record["eval"] = res
                self.logger.log_scalar(f"eval/{name}/{eval_skill}", res["success_rate"], step=bounds[seg][1])
            history.append(record)
            self.logger.log_scalar(f"time/{name}/segment_s", record["train_s"], step=bounds[seg][1])
            self.run.save_checkpoint(last, {
                "modules": s.modules.state_dict(), "ema": ema.state_dict(), "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(), "sampler": sampler.state_dict(), "rng": torch.get_rng_state(),
                "history": history, "best": list(best), "segment": seg,
            })
            self.run.mark_done(f"{name}/seg{seg}", record)
        bar.close()
        # The phase's result: the best FWT checkpoint, or the final EMA weights for pre-training.
        if eval_skill is not None:
            s.modules.load_state_dict(self.run.load_checkpoint(f"{name}_best")["modules"])
        else:
            ema.copy_to(s.modules)
        s.modules.eval()
        return {"history": history, "best_segment": best[1], "best_success": best[0],
                "train_s": sum(h["train_s"] for h in history)}

    # ------------------------------------------------------------------ the run
    def run_all(self, stop_after: str | None = None) -> dict:
        """Runs (or resumes) every stage and writes ``results.json``; returns the results.

        Args:
            stop_after: ``"pretrain"`` stops after pre-training and its evaluation (the run folder
                can then be continued by the same command without it). ``None`` runs everything.

        A finished run (``results.json`` present) is not recomputed: its results are returned.
        """
        from ppl_rl.data.dataset import MultiSkillDataset, make_replay_subset
        from ppl_rl.results import load_results

        if stop_after not in (None, "pretrain"):
            raise ValueError(f"stop_after must be None or 'pretrain', got {stop_after!r}")
        if (self.path / "results.json").exists():
            log.info("%s is a finished run; returning its results", self.path)
            return load_results(self.path / "results.json")
        cfg = self.cfg
        t_start = time.perf_counter()
        torch.manual_seed(cfg.seed)
        self.text = make_text_encoder(cfg)
        self._rebuild_eval_cache()
        if not self.run.is_done("demos"):
            self._ensure_demos()
        pre_ds = [self._dataset(sk) for sk in self.pretrain_skills]
        s = self._build_strategy(pre_ds)
        stage_info: list[dict] = []

        # --- pre-training
        torch.manual_seed(phase_seed(cfg.seed, 0))
        groups = s.setup_pretrain()
        params_pre = s.trainable_parameters()
        if not self.run.has_checkpoint("pretrain_final") and cfg.pretrain_from:
            self._copy_pretraining(Path(cfg.pretrain_from))
        if self.run.has_checkpoint("pretrain_final"):
            s.modules.load_state_dict(self.run.load_checkpoint("pretrain_final")["modules"])
            phase = self.run.payload("pretrain/train")
        else:
            sampler = MultiSkillDataset.from_datasets(pre_ds, seed=cfg.seed)
            torch.manual_seed(phase_seed(cfg.seed, 0, salt=1))
            phase = self._train_phase("pretrain", groups, sampler, cfg.train.pretrain_steps, None)
            self.run.save_checkpoint("pretrain_final", {"modules": s.modules.state_dict()})
            self.run.mark_done("pretrain/train", phase)
        for sk in self.pretrain_skills:
            s.register_skill(sk, self.skill_ids[sk])
        if self.run.is_done("pretrain/eval"):
            pre_eval = self.run.payload("pretrain/eval")
        else:
            pre_eval = {sk: self._eval_entry(sk, self._learn_mode, "pretrain") for sk in self.pretrain_skills}
            self.run.mark_done("pretrain/eval", pre_eval)
        stage_info.append({"stage": 0, "name": "pretrain", "skills": self.pretrain_skills,
                           "trainable_parameters": params_pre, "train_s": phase["train_s"]})
        if phase.get("copied_from"):
            stage_info[0]["copied_from"] = phase["copied_from"]

        # --- lifelong stages
        stage_evals: list[dict] = []
        if stop_after == "pretrain":
            return self._results(pre_eval, stage_info, stage_evals, time.perf_counter() - t_start)
        if s.lifelong:
            replay = []
            if cfg.method == "er":
                replay = [make_replay_subset(d, cfg.baseline.er_episodes_per_skill, seed=cfg.seed) for d in pre_ds]
            for k, skill in enumerate(self.lifelong_skills, start=1):
                sid = self.skill_ids[skill]
                name = f"stage{k}"
                torch.manual_seed(phase_seed(cfg.seed, k))
                groups = s.setup_stage(k, skill, sid)
                s.register_skill(skill, sid)
                n_params = s.trainable_parameters()
                current = self._dataset(skill)
                if self.run.has_checkpoint(f"{name}_final"):
                    s.modules.load_state_dict(self.run.load_checkpoint(f"{name}_final")["modules"])
                    phase = self.run.payload(f"{name}/train")
                else:
                    sampler = s.train_data(k, skill, current, replay)
                    torch.manual_seed(phase_seed(cfg.seed, k, salt=1))
                    phase = self._train_phase(name, groups, sampler, cfg.train.lifelong_steps, skill)
                    best_eval = phase["history"][phase["best_segment"]]["eval"]
                    phase["action_digest"] = self._action_digest(skill, self._learn_mode)
                    if best_eval["fingerprint"] != s.fingerprint(skill, sid, self._learn_mode):
                        raise RuntimeError(f"{name}: the kept weights are not those of the best checkpoint "
                                           f"(segment {phase['best_segment']})")
                    self.run.save_checkpoint(f"{name}_final", {"modules": s.modules.state_dict()})
                    self.run.mark_done(f"{name}/train", phase)
                if cfg.method == "er":
                    replay.append(make_replay_subset(current, cfg.baseline.er_episodes_per_skill, seed=cfg.seed))
                if self.run.is_done(f"{name}/eval"):
                    ev = self.run.payload(f"{name}/eval")
                else:
                    earlier = self.pretrain_skills + self.lifelong_skills[: k - 1]
                    ev = {m: {sk: self._eval_entry(sk, m, name) for sk in earlier} for m in self._modes()}
                    self.run.mark_done(f"{name}/eval", ev)
                stage_evals.append(ev)
                info = {"stage": k, "name": name, "skills": [skill], "trainable_parameters": n_params,
                        "train_s": phase["train_s"], "best_segment": phase["best_segment"],
                        "action_digest": phase["action_digest"],
                        "checkpoints": [h["eval"] for h in phase["history"]]}
                if cfg.method == "er":
                    info["replay_bytes"] = int(sum(r.nbytes() for r in replay))
                stage_info.append(info)

        if s.uses_prompts and s.lifelong and not self.run.is_done("prompt_weights"):
            self.run.mark_done("prompt_weights", self._record_prompt_weights())
        results = self._results(pre_eval, stage_info, stage_evals, time.perf_counter() - t_start)
        self._write_outputs(results)
        return results

    def _copy_pretraining(self, source: Path) -> None:
        """Takes the finished pre-training of the run folder ``source`` as this run's own.

        Allowed when the two runs pre-train the same way: the same pre-training family of
        methods (:data:`PRETRAIN_FAMILY`) and equal values of every setting outside
        :data:`LIFELONG_ONLY_KEYS`. The checkpoint is verified (sha256) and copied, with the
        journal entry of its training (its ``train_s`` counts as this run's pre-training cost);
        the pre-training skills are evaluated again by this run unless the source evaluated the
        very same policy (equal fingerprints: same method and weights), whose entries are reused.

        Raises:
            FileNotFoundError: ``source`` is not a run folder with a finished pre-training.
            ValueError: the runs pre-train differently; the message lists the differing keys.
        """
        import json

        from ppl_rl.rundir import CONFIG_FILE, RunDir, config_diff

        cfg_file = source / CONFIG_FILE
        if not cfg_file.exists():
            raise FileNotFoundError(f"pretrain_from={source}: no run folder there (missing {cfg_file})")
        theirs = json.loads(cfg_file.read_text())
        diff = config_diff(pretraining_settings(theirs), pretraining_settings(to_dict(self.cfg)))
        if diff:
            raise ValueError(f"pretrain_from={source} pre-trains differently from this run "
                             "(key: theirs -> ours):\n  " + "\n  ".join(diff))
        src = RunDir(source, theirs, resume=True)
        if not (src.has_checkpoint("pretrain_final") and src.is_done("pretrain/train")):
            raise FileNotFoundError(f"pretrain_from={source}: its pre-training has not finished "
                                    "(no checkpoints/pretrain_final.pt)")
        ck = src.load_checkpoint("pretrain_final")
        if src.is_done("pretrain/eval"):
            # Its evaluations stand for ours where the policy is the same to the bit (same
            # fingerprint: same method, same tensors); the entries then say where they come from.
            for entry in src.payload("pretrain/eval").values():
                key = (entry["skill"], entry["fingerprint"], self.cfg.eval.episodes, self.cfg.eval.seed)
                self._eval_cache.setdefault(key, {**entry, "reused_from": f"{source}:{entry['tag']}"})
        self.run.save_checkpoint("pretrain_final", ck)
        self.run.mark_done("pretrain/train", {**src.payload("pretrain/train"), "copied_from": str(source)})
        log.info("pre-training copied from %s", source)

    def _build_strategy(self, pre_ds: list) -> Strategy:
        from ppl_rl.data.dataset import compute_stats

        stats = compute_stats(pre_ds)
        adim = pre_ds[0].action_dim
        # Actions are bounded by the env's action spec: normalise with those bounds (not the
        # pre-training data's range), so that later skills' actions are never out of range.
        stats[keys.ACTION] = dict(stats[keys.ACTION], min=-torch.ones(adim), max=torch.ones(adim))
        if self.cfg.policy.state_bounds == "env":
            # The scene's ranges, not the pre-training data's: see ``ppl_rl.envs.sim.state_bounds``.
            lo, hi = self.suite.state_bounds()
            stats[keys.STATE] = dict(stats[keys.STATE], min=torch.from_numpy(lo), max=torch.from_numpy(hi))
        self.strategy = make_strategy(self.cfg, pre_ds[0].state_dim, adim, self.text.embed_dim, stats)
        return self.strategy

    def restore(self, upto_stage: int | None = None) -> tuple[Strategy, list[str]]:
        """Rebuilds the run's policy as it stands after its last finished phase.

        Args:
            upto_stage: stop after this lifelong stage (0: after pre-training); ``None``: the last.

        Returns:
            The strategy (weights loaded, structure replayed) and the skills learned so far.

        Raises:
            FileNotFoundError: the run has not finished pre-training.
        """
        cfg = self.cfg
        if not self.run.has_checkpoint("pretrain_final"):
            raise FileNotFoundError(f"{self.path} has no finished pre-training (checkpoints/pretrain_final.pt)")
        torch.manual_seed(cfg.seed)
        self.text = make_text_encoder(cfg)
        s = self._build_strategy([self._dataset(sk) for sk in self.pretrain_skills])
        s.setup_pretrain()
        s.modules.load_state_dict(self.run.load_checkpoint("pretrain_final")["modules"])
        learned = list(self.pretrain_skills)
        for sk in learned:
            s.register_skill(sk, self.skill_ids[sk])
        for k, skill in enumerate(self.lifelong_skills if s.lifelong else [], start=1):
            if not self.run.has_checkpoint(f"stage{k}_final") or (upto_stage is not None and k > upto_stage):
                break
            s.setup_stage(k, skill, self.skill_ids[skill])
            s.register_skill(skill, self.skill_ids[skill])
            s.modules.load_state_dict(self.run.load_checkpoint(f"stage{k}_final")["modules"])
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
        _, learned = self.restore(upto_stage)
        if skills:
            unknown = [sk for sk in skills if sk not in learned]
            if unknown:
                raise ValueError(f"skills {unknown} are not learned by {self.path} at that stage; learned: {learned}")
            learned = list(skills)
        modes = list(modes) if modes else self._modes()
        bad = [m for m in modes if m not in self._modes()]
        if bad:
            raise ValueError(f"modes {bad} do not apply to method {self.cfg.method!r}; valid: {self._modes()}")
        out: dict[str, dict] = {}
        for mode in modes:
            out[mode] = {}
            for light in lightings:
                out[mode][light] = {sk: self._evaluate(sk, mode, episodes=episodes, lighting=light,
                                                       tag=f"lighting_{light}").to_dict() for sk in learned}
        return out

    # ------------------------------------------------------------------ results
    def _results(self, pre_eval: dict, stage_info: list[dict], stage_evals: list[dict], wall_s: float) -> dict:
        from ppl_rl.lifelong.metrics import SuccessMatrix
        from ppl_rl.results import RESULTS_SCHEMA_VERSION

        cfg, s = self.cfg, self.strategy
        pre_success = {sk: pre_eval[sk]["success_rate"] for sk in self.pretrain_skills}
        out: dict[str, Any] = {
            "schema_version": RESULTS_SCHEMA_VERSION,
            "package_version": __version__,
            "method": cfg.method,
            "config": to_dict(cfg),
            "text_encoder": self.text.describe(),
            "suite": cfg.env.suite,
            "skills": {"pretrain": self.pretrain_skills, "lifelong": self.lifelong_skills},
            "pretrain": {"per_skill": pre_eval, "success": pre_success,
                         "mean": float(sum(pre_success.values()) / len(pre_success))},
            "stages": stage_info,
            "structure": s.structure(),
            "eval": {"episodes": cfg.eval.episodes, "seed": cfg.eval.seed,
                     "checkpoints_per_stage": cfg.eval.checkpoints_per_stage},
            "wall_time_s": wall_s,
            "lifelong": {},
        }
        if not stage_evals:
            return out
        life = self.lifelong_skills
        fwt = {sk: stage_info[k + 1]["checkpoints"][stage_info[k + 1]["best_segment"]]["success_rate"]
               for k, sk in enumerate(life)}
        ckpts = {sk: [c["success_rate"] for c in stage_info[k + 1]["checkpoints"]] for k, sk in enumerate(life)}
        for mode in stage_evals[0]:
            n = len(life)
            mat = [[None] * n for _ in range(n)]
            full = [[None] * (len(self.pretrain_skills) + n) for _ in range(n + 1)]
            cols = self.pretrain_skills + life
            for j, sk in enumerate(self.pretrain_skills):
                full[0][j] = pre_success[sk]
            for i in range(n):
                mat[i][i] = fwt[life[i]]
                full[i + 1][len(self.pretrain_skills) + i] = fwt[life[i]]
                for sk, r in stage_evals[i][mode].items():
                    full[i + 1][cols.index(sk)] = r["success_rate"]
                    if sk in life:
                        mat[i][life.index(sk)] = r["success_rate"]
            sm = SuccessMatrix(life, mat, checkpoint_success=ckpts)
            # Retention of the pre-training skills: mean over lifelong stages of (S - F).
            drops = [full[i + 1][j] - full[0][j] for i in range(n) for j in range(len(self.pretrain_skills))]
            out["lifelong"][mode] = {
                **sm.summary(),
                "success_matrix": sm.to_dict(),
                "full_matrix": {"rows": ["pretrain"] + [f"after {sk}" for sk in life], "cols": cols,
                                "values": full},
                "bwt_pretrain": float(sum(drops) / len(drops)),
                "per_stage": stage_evals and [ev[mode] for ev in stage_evals],
            }
        return out

    def _write_outputs(self, results: dict) -> None:
        from ppl_rl import plotting
        from ppl_rl.results import results_to_markdown, write_results
        from ppl_rl.rundir import atomic_write_json, atomic_write_text

        path = self.path / "results.json"
        write_results(path, results)
        atomic_write_text(self.path / "results.md", results_to_markdown([results]))
        if self.run.is_done("prompt_weights"):
            weights = self.run.payload("prompt_weights")
            atomic_write_json(self.path / "prompt_weights.json", weights)
            plotting.plot_prompt_weights(weights, None, self.path / "prompt_weights.png",
                                         labels=(f"{results['method']} ({self.strategy.query.query_type} query)", ""))
        life = results["stages"][1:]
        if life:
            steps = results["config"]["train"]["lifelong_steps"]
            n = max(len(life[0]["checkpoints"]), 1)
            curves = {st["skills"][0]: ([round(steps * (j + 1) / n) for j in range(len(st["checkpoints"]))],
                                        [c["success_rate"] for c in st["checkpoints"]]) for st in life}
            plotting.plot_learning_curves(curves, self.path / "learning_curves.png",
                                          title=f"{results['method']}: FWT checkpoints ({steps} steps per skill)")
            plotting.plot_transfer_bars([results], self.path / "transfer_bars.png")
        for mode, lr in results["lifelong"].items():
            fm = lr["full_matrix"]
            plotting.plot_success_matrix(fm["values"], fm["rows"], fm["cols"],
                                         self.path / f"success_matrix_{mode}.png",
                                         title=f"{results['method']} ({mode})")
        self.logger.log_scalar("eval/pretrain_mean", results["pretrain"]["mean"], step=0)
        for mode, lr in results["lifelong"].items():
            for key in ("fwt", "bwt", "nbt", "auc"):
                value = lr[key]["mean"]
                if value is not None:
                    self.logger.log_scalar(f"eval/{mode}/{key}", float(value), step=0)


def run_experiment(cfg: Config, resume: bool = True, overwrite: bool = False, progress: bool = True,
                   stop_after: str | None = None) -> dict:
    """Builds and runs a :class:`LifelongExperiment`; returns its results dict."""
    exp = LifelongExperiment(cfg, resume=resume, overwrite=overwrite, progress=progress)
    return exp.run_all(stop_after=stop_after)
