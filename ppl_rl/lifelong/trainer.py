"""Training of one phase (pre-training or a lifelong stage) in checkpointed, resumable segments.

Files of a phase ``<name>`` (``pretrain``, ``stage<k>``) in the :class:`~ppl_rl.rundir.RunDir`:

- ``checkpoints/<name>_last.pt``: after every segment, all a resumed run needs to go on as if it
  had not stopped (modules, EMA, optimiser, schedule, sampler, RNG, history, best so far);
- ``checkpoints/<name>_best.pt``: lifelong phases, the weights of the best FWT checkpoint so far;
- ``checkpoints/<name>_final.pt``: the phase's result (the best checkpoint, or the final EMA
  weights of pre-training);
- journal steps ``<name>/seg<j>`` after each segment and ``<name>/train`` (the phase's payload)
  once it is final.

A phase is finished when ``<name>/train`` is in the journal, never because ``<name>_final.pt``
exists: the mark is written after the checkpoint, so a kill between the two leaves a phase whose
every segment is done. Training it again then runs no step (it resumes from ``<name>_last``) and
recomputes the same payload and final weights.

Under ``torchrun`` (:mod:`ppl_rl.distributed`) every process trains its shard of each global
batch through DDP, and rank 0 alone evaluates and writes; the others wait for it at the end of
every segment.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch
from tqdm.auto import tqdm

from ppl_rl import distributed
from ppl_rl.builders import make_optimizer, segment_bounds
from ppl_rl.config import Config
from ppl_rl.lifelong.strategies import ParamGroups, Strategy, TrainingData
from ppl_rl.rundir import RunDir


class PhaseTrainer:
    """Trains a strategy's phases with the run's optimiser, EMA and checkpoints.

    Args:
        cfg: the experiment configuration (``train.*``, ``policy.ema_decay``,
            ``eval.checkpoints_per_stage``).
        run: the run folder (checkpoints and journal).
        logger: a :mod:`ppl_rl.loggers` logger (``train/``, ``eval/``, ``time/`` scalars).
        progress: show a progress bar.
        log_every: steps between two logged training losses.
        ctx: the process group (:func:`ppl_rl.distributed.context` by default; one process
            unless the run was started by ``torchrun``).

    Example:
        >>> trainer = PhaseTrainer(cfg, run, logger)  # doctest: +SKIP
        >>> if not trainer.finished("pretrain"):  # doctest: +SKIP
        ...     phase = trainer.train("pretrain", strategy, strategy.setup_pretrain(), sampler, 1000)
        ...     trainer.finish("pretrain", strategy, phase)
    """

    def __init__(self, cfg: Config, run: RunDir, logger: Any, progress: bool = True, log_every: int = 50,
                 ctx: distributed.DistContext | None = None) -> None:
        self.cfg = cfg
        self.run = run
        self.logger = logger
        self.ctx = ctx or distributed.context()
        self.progress = progress and self.ctx.is_main
        self.log_every = log_every

    # ------------------------------------------------------------------ finished phases
    def finished(self, name: str) -> bool:
        """Whether phase ``name`` is finished (its done mark ``<name>/train`` is recorded), as rank 0
        reads the journal."""
        return self.ctx.broadcast(self.run.is_done(f"{name}/train") if self.ctx.is_main else None)

    def load_final(self, name: str, strategy: Strategy) -> dict:
        """Loads the final weights of the finished phase ``name``; returns its payload (rank 0; the
        other ranks, which write no results, get ``{}``)."""
        strategy.modules.load_state_dict(self.run.load_checkpoint(f"{name}_final")["modules"])
        return self.run.payload(f"{name}/train") if self.ctx.is_main else {}

    def finish(self, name: str, strategy: Strategy, phase: dict) -> None:
        """Saves the phase's final weights, then marks it finished with its payload ``phase`` (rank 0;
        the other ranks wait for it)."""
        if self.ctx.is_main:
            self.run.save_checkpoint(f"{name}_final", {"modules": strategy.modules.state_dict()})
            self.run.mark_done(f"{name}/train", phase)
        self.ctx.barrier()

    # ------------------------------------------------------------------ training
    def train(self, name: str, strategy: Strategy, groups: ParamGroups, sampler: TrainingData, total_steps: int,
              eval_skill: str | None = None, evaluate: Callable[[str], dict] | None = None) -> dict:
        """Trains phase ``name`` in ``eval.checkpoints_per_stage`` segments, resuming a stopped one.

        Args:
            name: the phase (``pretrain``, ``stage<k>``): checkpoint and journal names.
            strategy: the method (its modules and loss).
            groups: the optimiser's parameter groups (``setup_pretrain``/``setup_stage``).
            sampler: the training data (``sample(batch_size)``, ``state_dict``).
            total_steps: optimiser steps of the phase.
            eval_skill: the skill learned (lifelong phases): after every segment ``evaluate``
                scores it with the EMA weights, and the best segment's weights are kept.
                ``None`` (pre-training): the phase ends with the final EMA weights.
            evaluate: ``evaluate(tag)`` -> the results entry of ``eval_skill``.

        Returns:
            ``{"history", "best_segment", "best_success", "train_s"}``; the strategy's modules
            hold the phase's result, in eval mode. With several processes the losses of the
            history are averages over the ranks (the global batch's), and only rank 0's history
            holds the evaluations.
        """
        from ppl_rl.modules.actor import EMA

        cfg, s, ctx = self.cfg, strategy, self.ctx
        cycles = 0.5 if eval_skill is None else cfg.train.lifelong_cosine_cycles  # pre-training decays to 0
        optimizer, scheduler = make_optimizer(groups, cfg, total_steps, cycles=cycles)
        step_loss = s.loss
        if ctx.enabled:  # DDP over what the phase trains; this rank's shard of every batch
            trainable = [p for g in optimizer.param_groups for p in g["params"]]
            ddp = distributed.wrap_trainable(s.modules, s.loss, trainable, ctx, device=str(cfg.device),
                                             find_unused=s.ffn == "moe")
            sampler = distributed.ShardedSampler(sampler, ctx)
            pc = s.policy.config

            def step_loss(batch):
                batch = distributed.draw_diffusion_noise(batch, pc.horizon, pc.action_dim, pc.num_train_timesteps,
                                                         cfg.train.batch_size, ctx)
                return ddp(batch)
        ema = EMA(s.modules, decay=cfg.policy.ema_decay)
        bounds = segment_bounds(total_steps, cfg.eval.checkpoints_per_stage)
        history: list[dict] = []
        best = (-1.0, -1)
        start_seg = 0
        last = f"{name}_last"
        if ctx.broadcast(self.run.has_checkpoint(last) if ctx.is_main else None):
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
                out = step_loss(batch)
                loss = sum(v for k, v in out.items() if k.startswith("loss_"))
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                params = [p for g in optimizer.param_groups for p in g["params"]]
                torch.nn.utils.clip_grad_norm_(params, cfg.train.grad_clip)
                optimizer.step()
                scheduler.step()
                ema.update()
                bar.update(1)
                if step % self.log_every == 0 or step == total_steps - 1:
                    value = ctx.mean(loss.detach()).item()
                    self.logger.log_scalar(f"train/{name}/loss", value, step=step)  # a null logger off rank 0
                    bar.set_postfix(loss=f"{value:.4f}")
            record: dict[str, Any] = {"segment": seg, "step": bounds[seg][1], "train_s": time.perf_counter() - t0,
                                      "loss": ctx.mean(loss.detach()).item()}
            if eval_skill is not None:
                if ctx.is_main:
                    with ema.average_parameters(s.modules):
                        res = evaluate(f"{name}_seg{seg}")
                        if res["success_rate"] > best[0]:
                            best = (res["success_rate"], seg)
                            self.run.save_checkpoint(f"{name}_best", {"modules": s.modules.state_dict()})
                    record["eval"] = res
                    self.logger.log_scalar(f"eval/{name}/{eval_skill}", res["success_rate"], step=bounds[seg][1])
                best = tuple(ctx.broadcast(best))
            history.append(record)
            if ctx.is_main:
                self.logger.log_scalar(f"time/{name}/segment_s", record["train_s"], step=bounds[seg][1])
                self.run.save_checkpoint(last, {
                    "modules": s.modules.state_dict(), "ema": ema.state_dict(), "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(), "sampler": sampler.state_dict(),
                    "rng": torch.get_rng_state(), "history": history, "best": list(best), "segment": seg,
                })
                self.run.mark_done(f"{name}/seg{seg}", record)
            ctx.barrier()  # the other ranks go on once rank 0 has written the segment
        bar.close()
        # The phase's result: the best FWT checkpoint, or the final EMA weights for pre-training.
        if eval_skill is not None:
            s.modules.load_state_dict(self.run.load_checkpoint(f"{name}_best")["modules"])
        else:
            ema.copy_to(s.modules)
        s.modules.eval()
        return {"history": history, "best_segment": best[1], "best_success": best[0],
                "train_s": sum(h["train_s"] for h in history)}
