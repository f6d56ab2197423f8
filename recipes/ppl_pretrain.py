"""Multi-skill pre-training only (demos are collected first when missing).

Usage::

    python recipes/ppl_pretrain.py profile=smoke run_dir=runs/ppl_smoke

The same run folder is then continued by ``recipes/ppl_continual.py`` with the same overrides.
"""

from __future__ import annotations

import _common


def main(argv: list[str] | None = None) -> dict:
    from ppl_rl.lifelong.loop import LifelongExperiment

    cfg, flags = _common.parse_args(argv)
    exp = LifelongExperiment(cfg, resume=flags["resume"], overwrite=flags["overwrite"],
                             progress=not flags["quiet"])
    results = exp.run_all(stop_after="pretrain")
    if results is None:  # a rank other than 0 of a torchrun launch
        return None
    print("pre-training success:")
    for skill, rate in results["pretrain"]["success"].items():
        print(f"  {skill:28s} {rate:.2f}")
    print(f"  {'mean':28s} {results['pretrain']['mean']:.2f}")
    return results


if __name__ == "__main__":
    from ppl_rl.cli import run_cli

    run_cli(main)
