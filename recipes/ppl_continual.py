"""The main job: demos, multi-skill pre-training, the lifelong sequence, evaluation, results.

Usage::

    python recipes/ppl_continual.py                       # PPL, default profile
    python recipes/ppl_continual.py profile=smoke         # about a minute end to end
    python recipes/ppl_continual.py method=lora run_dir=runs/lora_s0 logger=wandb
    torchrun --nproc_per_node=2 recipes/ppl_continual.py profile=smoke   # data-parallel (DDP)

Any config field can be overridden as ``key=value`` (see ``ppl_rl/config.py``); run flags:
``overwrite=true`` (start a run folder afresh), ``resume=false`` (refuse an existing folder),
``quiet=true``. Running the same command again resumes an interrupted run.
"""

from __future__ import annotations

import _common


def main(argv: list[str] | None = None) -> dict:
    from ppl_rl.lifelong.loop import LifelongExperiment
    from ppl_rl.results import results_to_markdown

    cfg, flags = _common.parse_args(argv)
    exp = LifelongExperiment(cfg, resume=flags["resume"], overwrite=flags["overwrite"],
                             progress=not flags["quiet"])
    results = exp.run_all()
    if results is not None:  # None on the ranks other than 0 of a torchrun launch
        print(results_to_markdown([results]))
        print(f"\nresults: {exp.path / 'results.json'}")
    return results


if __name__ == "__main__":
    from ppl_rl.cli import run_cli

    run_cli(main)
