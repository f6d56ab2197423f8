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
    from ppl_rl.study import write_study_report

    argv = list(sys.argv[1:] if argv is None else argv)
    study_keys = {"methods", "seeds", "out", "tag", "pretrain_dirs", "share_pretraining"}
    rest = [a for a in argv if a.split("=", 1)[0] not in study_keys]
    with user_errors():
        study = OmegaConf.from_dotlist([a for a in argv if a.split("=", 1)[0] in study_keys])
        methods = list(study.get("methods", ["multitask", "moe", "sequential", "er", "lora", "ppl"]))
        try:
            seeds = [int(s) for s in study.get("seeds", [0])]
        except (TypeError, ValueError):
            raise config_error("seeds", study.get("seeds"),
                               "must be a list of integers, written [0,1,2]") from None
    out = Path(study.get("out", "runs/study"))
    share = bool(study.get("share_pretraining", True))
    search = [out, *[Path(d) for d in study.get("pretrain_dirs", [])]]
    # Every run's configuration and paths are checked before the first run starts: a typo in the
    # last method must not surface hours later. pretrain_from is left out here: it names runs of
    # this study that do not exist yet; the loop below checks it again with the real value. The
    # text encoder depends on settings common to all runs, so it is loaded once.
    for i, (method, seed) in enumerate((m, s) for m in methods for s in seeds):
        run_dir = out / f"{method}_seed{seed}"
        _common.parse_args([*rest, f"method={method}", f"seed={seed}", f"run_dir={run_dir}"],
                           text_encoder=(i == 0))
    runs = []
    for method in methods:
        for seed in seeds:
            run_dir = out / f"{method}_seed{seed}"
            extra = []
            source = _pretraining_source(run_dir, method, seed, search) if share else None
            if source is not None:
                extra.append(f"pretrain_from={source}")
            cfg, flags = _common.parse_args([*rest, f"method={method}", f"seed={seed}", f"run_dir={run_dir}",
                                             *extra], text_encoder=False)
            exp = LifelongExperiment(cfg, resume=flags["resume"], overwrite=flags["overwrite"],
                                     progress=not flags["quiet"])
            runs.append(exp.run_all())
            print(f"finished {method} seed {seed}: {exp.path}", flush=True)
    report = write_study_report(runs, out, command="python recipes/study.py " + " ".join(argv))
    print(report.read_text())
    (out / "runs.json").write_text(json.dumps([str(out / f"{r['method']}_seed{r['config']['seed']}")
                                               for r in runs], indent=1))
    return report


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
