"""What a finished run writes: ``results.json`` (through :func:`ppl_rl.results.build_results`, its
only builder), ``results.md``, the figures and the logger's summary scalars.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ppl_rl.config import Config, to_dict
from ppl_rl.results import build_results


def run_results(cfg: Config, text_encoder: Any, strategy: Any, pretrain_skills: Sequence[str],
                lifelong_skills: Sequence[str], pretrain_eval: dict, stages: list[dict],
                stage_evals: list[dict], wall_time_s: float) -> dict:
    """The results dict of a run, from what the stage loop recorded.

    Args:
        cfg: the run's configuration.
        text_encoder: the run's :class:`~ppl_rl.modules.text.TextEmbedding` (``describe()``).
        strategy: the method (``structure()``).
        pretrain_skills: pre-training skills, in order.
        lifelong_skills: lifelong skills, in learning order.
        pretrain_eval: ``{skill: entry}`` after pre-training.
        stages: the ``stages`` entries, pre-training first.
        stage_evals: per finished lifelong stage, ``{mode: {earlier skill: entry}}``.
        wall_time_s: duration of this process's part of the run.

    Returns:
        The schema-valid results (see :mod:`ppl_rl.results`).
    """
    return build_results(
        method=cfg.method,
        config=to_dict(cfg),
        suite=cfg.env.suite,
        pretrain_skills=pretrain_skills,
        lifelong_skills=lifelong_skills,
        eval_settings={"episodes": cfg.eval.episodes, "seed": cfg.eval.seed,
                       "checkpoints_per_stage": cfg.eval.checkpoints_per_stage},
        pretrain_eval=pretrain_eval,
        stages=stages,
        stage_evals=stage_evals,
        text_encoder=text_encoder.describe(),
        structure=strategy.structure(),
        wall_time_s=wall_time_s,
    )


def stage_entry(stage: int, skills: Sequence[str], trainable_parameters: int, phase: dict,
                facts: dict | None = None) -> dict:
    """The ``stages`` entry of a phase (0: pre-training), from its journal payload ``phase``.

    Args:
        stage: 0 for pre-training, ``k`` for lifelong stage ``k``.
        skills: the skills the phase learns.
        trainable_parameters: parameters the phase trains.
        phase: the payload of ``<phase>/train`` (:meth:`~ppl_rl.lifelong.trainer.PhaseTrainer.train`,
            plus ``action_digest`` for lifelong stages, ``copied_from`` for a copied pre-training).
        facts: method-specific facts (:meth:`~ppl_rl.lifelong.strategies.Strategy.stage_facts`).
    """
    entry: dict[str, Any] = {"stage": stage, "name": "pretrain" if stage == 0 else f"stage{stage}",
                             "skills": list(skills), "trainable_parameters": trainable_parameters,
                             "train_s": phase["train_s"]}
    if stage == 0:
        if phase.get("copied_from"):
            entry["copied_from"] = phase["copied_from"]
    else:
        entry.update(best_segment=phase["best_segment"], action_digest=phase["action_digest"],
                     checkpoints=[h["eval"] for h in phase["history"]])
        if "test" in phase:
            entry["test"] = phase["test"]
    entry.update(facts or {})
    return entry


def write_outputs(folder: Path, results: dict, logger: Any, prompt_weights: dict | None = None,
                  prompt_query_type: str | None = None) -> None:
    """Writes a finished run's files into ``folder`` and logs its summary scalars.

    Files: ``results.json``, ``results.md``, ``learning_curves.png`` and ``transfer_bars.png``
    (lifelong runs), ``success_matrix_<mode>.png`` per mode, and with ``prompt_weights``
    (``{skill: [[alpha per component] per step]}``) ``prompt_weights.json`` and ``.png``.

    Args:
        folder: the run folder.
        results: the run's results (:func:`run_results`).
        logger: a :mod:`ppl_rl.loggers` logger (``eval/`` scalars at step 0).
        prompt_weights: the recorded prompt weights, or ``None``.
        prompt_query_type: what the prompt query reads, for the figure's label.
    """
    from ppl_rl import plotting
    from ppl_rl.fileio import atomic_write_json, atomic_write_text
    from ppl_rl.results import results_to_markdown, write_results

    folder = Path(folder)
    method = results["method"]
    write_results(folder / "results.json", results)
    atomic_write_text(folder / "results.md", results_to_markdown([results]))
    if prompt_weights is not None:
        atomic_write_json(folder / "prompt_weights.json", prompt_weights)
        plotting.plot_prompt_weights(prompt_weights, None, folder / "prompt_weights.png",
                                     labels=(f"{method} ({prompt_query_type} query)", ""))
    life = results["stages"][1:]
    if life:
        steps = results["config"]["train"]["lifelong_steps"]
        n = max(len(life[0]["checkpoints"]), 1)
        curves = {st["skills"][0]: ([round(steps * (j + 1) / n) for j in range(len(st["checkpoints"]))],
                                    [c["success_rate"] for c in st["checkpoints"]]) for st in life}
        plotting.plot_learning_curves(curves, folder / "learning_curves.png",
                                      title=f"{method}: FWT checkpoints ({steps} steps per skill)")
        plotting.plot_transfer_bars([results], folder / "transfer_bars.png")
    for mode, lr in results["lifelong"].items():
        fm = lr["full_matrix"]
        plotting.plot_success_matrix(fm["values"], fm["rows"], fm["cols"],
                                     folder / f"success_matrix_{mode}.png", title=f"{method} ({mode})")
    log_summary(logger, results)


def log_summary(logger: Any, results: dict) -> None:
    """Logs ``eval/pretrain_mean`` and ``eval/<mode>/{fwt,bwt,nbt,auc}`` (defined ones) at step 0."""
    logger.log_scalar("eval/pretrain_mean", results["pretrain"]["mean"], step=0)
    for mode, lr in results["lifelong"].items():
        for key in ("fwt", "bwt", "nbt", "auc"):
            value = lr[key]["mean"]
            if value is not None:
                logger.log_scalar(f"eval/{mode}/{key}", float(value), step=0)
