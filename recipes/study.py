"""The comparison: several methods and seeds on the same data and budget, then the tables.

Usage::

    python recipes/study.py profile=default methods=[multitask,moe,sequential,er,lora,ppl] seeds=[0,1,2]
    python recipes/study.py profile=smoke methods=[ppl,ppl_text] seeds=[0] out=runs/study_smoke

Every (method, seed) is an ordinary resumable run folder ``<out>/<method>_seed<seed>``; a run
that finished is read back, not recomputed, so the study can be stopped and restarted at will.
Extra ``key=value`` overrides (``train.lifelong_steps=500``, ``prompt.m_pre=10``...) apply to every
run. At the end the script writes ``<out>/RESULTS.md`` (mean and spread over seeds), the FWT/BWT
bars and, when both PPL query variants ran, the prompt-weight figure (text vs text-flow).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import _common  # first: sets MUJOCO_GL before mujoco is imported


def main(argv: list[str] | None = None) -> Path:
    from omegaconf import OmegaConf

    from ppl_rl.lifelong.loop import LifelongExperiment
    from ppl_rl.study import write_study_report

    argv = list(sys.argv[1:] if argv is None else argv)
    study_keys = {"methods", "seeds", "out", "tag"}
    study = OmegaConf.from_dotlist([a for a in argv if a.split("=", 1)[0] in study_keys])
    rest = [a for a in argv if a.split("=", 1)[0] not in study_keys]
    methods = list(study.get("methods", ["multitask", "moe", "sequential", "er", "lora", "ppl"]))
    seeds = [int(s) for s in study.get("seeds", [0])]
    out = Path(study.get("out", "runs/study"))
    runs = []
    for method in methods:
        for seed in seeds:
            cfg, flags = _common.parse_args([*rest, f"method={method}", f"seed={seed}",
                                             f"run_dir={out / f'{method}_seed{seed}'}"])
            exp = LifelongExperiment(cfg, resume=flags["resume"], overwrite=flags["overwrite"],
                                     progress=not flags["quiet"])
            runs.append(exp.run_all())
            print(f"finished {method} seed {seed}: {exp.path}", flush=True)
    report = write_study_report(runs, out, command="python recipes/study.py " + " ".join(argv))
    print(report.read_text())
    (out / "runs.json").write_text(json.dumps([str(out / f"{r['method']}_seed{r['config']['seed']}")
                                               for r in runs], indent=1))
    return report


if __name__ == "__main__":
    main()
