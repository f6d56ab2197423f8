"""The comparison: several methods and seeds on the same data and budget, then the tables.

Usage::

    python recipes/study.py profile=default methods=[multitask,moe,sequential,er,lora,ppl] seeds=[0,1,2]
    python recipes/study.py profile=smoke methods=[ppl,ppl_text] seeds=[0] out=runs/study_smoke

Every (method, seed) is an ordinary resumable run folder ``<out>/<method>_seed<seed>``; a run
that finished is read back, not recomputed, so the study can be stopped and restarted at will.
Extra ``key=value`` overrides (``train.lifelong_steps=500``, ``prompt.m_pre=10``...) apply to every
run. Methods that pre-train alike (``multitask``, ``sequential``, ``er``, ``lora``; or one method under
different lifelong settings) share one pre-training per seed: a run starts from the finished
pre-training of ``<dir>/<method>_seed<seed>`` for a method of its family, searched in ``out`` and in
``pretrain_dirs=[...]`` (``share_pretraining=false`` turns this off). At the end the script writes ``<out>/RESULTS.md`` (mean and spread over seeds), the FWT/BWT
bars and, when both PPL query variants ran, the prompt-weight figure (text vs text-flow).

``study.parallel=K`` runs K runs at a time, each a main-job process pinned to its share of the
cores (or to its own GPU with ``device=cuda``), its output in ``<out>/logs/<run>.log``; a run
that shares another's pre-training starts once that pre-training has finished
(:mod:`ppl_rl.launch`). A run's numbers depend on its thread count, so ``K`` is part of what makes
a study reproducible to the bit.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import _common  # first: sets MUJOCO_GL before mujoco is imported


def main(argv: list[str] | None = None) -> Path:
    from omegaconf import OmegaConf

    from ppl_rl.cli import user_errors
    from ppl_rl.config import config_error
    from ppl_rl.lifelong.loop import LifelongExperiment

    argv = list(sys.argv[1:] if argv is None else argv)
    study_keys = {"methods", "seeds", "out", "tag", "pretrain_dirs", "share_pretraining", "study.parallel"}
    mine, rest = _common.split_args(argv, study_keys)
    with user_errors():
        study = OmegaConf.from_dotlist(mine)
        methods = list(study.get("methods", ["multitask", "moe", "sequential", "er", "lora", "ppl"]))
        try:
            seeds = [int(s) for s in study.get("seeds", [0])]
        except (TypeError, ValueError):
            raise config_error("seeds", study.get("seeds"),
                               "must be a list of integers, written [0,1,2]") from None
        parallel = OmegaConf.select(study, "study.parallel", default=1)
        if not isinstance(parallel, int) or isinstance(parallel, bool) or parallel < 1:
            raise config_error("study.parallel", parallel, "must be an integer >= 1 (runs at a time)")
    out = Path(study.get("out", "runs/study"))
    share = bool(study.get("share_pretraining", True))
    search = [out, *[Path(d) for d in study.get("pretrain_dirs", [])]]
    # The grid, planned once: every (method, seed) and its run folder, in the order they run.
    grid = [(method, seed, out / f"{method}_seed{seed}") for method in methods for seed in seeds]
    # Every run's configuration and paths are checked before the first run starts: a typo in the
    # last method must not surface hours later. pretrain_from is left out here: it names runs of
    # this study that do not exist yet; the loop below checks it again with the real value. The
    # text encoder depends on settings common to all runs, so it is loaded once.
    for i, (method, seed, run_dir) in enumerate(grid):
        cfg, _ = _common.parse_args(_run_args(rest, method, seed, run_dir), text_encoder=(i == 0))
    if parallel > 1:
        with user_errors():
            from ppl_rl.launch import slot_environment

            for slot in range(parallel):  # more runs at a time than cores or GPUs: refused now
                slot_environment(slot, parallel, cfg.device)
        runs = _run_parallel(grid, rest, out, search if share else None, parallel, cfg.device)
        return _report(runs, out, argv)
    runs = []
    for method, seed, run_dir in grid:
        extra = []
        source = _pretraining_source(run_dir, method, seed, search) if share else None
        if source is not None:
            extra.append(f"pretrain_from={source}")
        cfg, flags = _common.parse_args([*_run_args(rest, method, seed, run_dir), *extra], text_encoder=False)
        exp = LifelongExperiment(cfg, resume=flags["resume"], overwrite=flags["overwrite"],
                                 progress=not flags["quiet"])
        runs.append(exp.run_all())
        print(f"finished {method} seed {seed}: {exp.path}", flush=True)
    return _report(runs, out, argv)


def _run_args(rest: list[str], method: str, seed: int, run_dir: Path) -> list[str]:
    """The overrides of one run of the grid: the study's shared ones, then its method, seed and folder."""
    return [*rest, f"method={method}", f"seed={seed}", f"run_dir={run_dir}"]


def _report(runs: list[dict], out: Path, argv: list[str]) -> Path:
    from ppl_rl.study import write_study_report

    report = write_study_report(runs, out, command="python recipes/study.py " + " ".join(argv))
    print(report.read_text())
    (out / "runs.json").write_text(json.dumps([str(out / f"{r['method']}_seed{r['config']['seed']}")
                                               for r in runs], indent=1))
    return report


def _run_parallel(grid: list[tuple[str, int, Path]], rest: list[str], out: Path, search: list[Path] | None,
                  parallel: int, device: str) -> list[dict]:
    """The grid as subprocesses, ``parallel`` at a time (:func:`ppl_rl.launch.run_grid`)."""
    from ppl_rl.launch import PlannedRun, run_grid
    from ppl_rl.lifelong.strategies import pretraining_kin
    from ppl_rl.results import load_results

    planned: list[PlannedRun] = []
    for method, seed, run_dir in grid:
        run = PlannedRun(method, seed, run_dir, _run_args(rest, method, seed, run_dir))
        if search is not None:
            run.pretrain_from = _pretraining_source(run_dir, method, seed, search)
            if run.pretrain_from is None:  # a run of this grid, earlier in it, that pre-trains alike
                run.waits_for = next((q for q in planned if q.seed == seed and q.method in pretraining_kin(method)
                                      and q.pretrain_from is None), None)
                run.pretrain_from = run.waits_for.run_dir if run.waits_for else None
            else:  # the source may be a run of this grid that is not finished yet
                run.waits_for = next((q for q in planned if q.run_dir == run.pretrain_from), None)
        planned.append(run)
    run_grid(planned, parallel, device, script=Path(__file__).with_name("ppl_continual.py"), log_dir=out / "logs")
    return [load_results(r.run_dir / "results.json") for r in planned]


def _pretraining_source(run_dir: Path, method: str, seed: int, search: list[Path]) -> Path | None:
    """A finished run to take the pre-training of ``run_dir`` from, or ``None``.

    A run folder that exists keeps the choice it was created with (its ``config.json``), so a
    restarted study resumes every run with the configuration it began with.
    """
    from ppl_rl.lifelong.pretraining import finished_pretraining_at
    from ppl_rl.lifelong.strategies import pretraining_kin
    from ppl_rl.rundir import CONFIG_FILE

    if (run_dir / CONFIG_FILE).exists():
        value = json.loads((run_dir / CONFIG_FILE).read_text()).get("pretrain_from")
        return Path(value) if value else None
    for folder in search:
        for m in pretraining_kin(method):
            candidate = folder / f"{m}_seed{seed}"
            if candidate != run_dir and finished_pretraining_at(candidate):
                return candidate
    return None


if __name__ == "__main__":
    from ppl_rl.cli import run_cli

    run_cli(main)
