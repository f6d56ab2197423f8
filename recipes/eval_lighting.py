"""Lighting robustness of a trained run: every learned skill under static and scheduled lighting.

Usage (the same overrides as the run, plus the lightings)::

    python recipes/eval_lighting.py method=ppl run_dir=runs/default/ppl_seed0
    python recipes/eval_lighting.py method=ppl_text run_dir=runs/study/ppl_text_seed0 \\
        lightings=[warm,cold,dark,warm->cold,warm->cold->dark] episodes=20
    # the pre-trained policy on the pre-training skills, prompt mode scoped only, own file name
    python recipes/eval_lighting.py method=ppl run_dir=runs/study/ppl_seed0 upto_stage=0 \\
        skills=[grasp_cube,open_drawer] modes=[scoped] out=lighting_pretrain.json

Writes ``<run_dir>/lighting.json`` (or ``out=<name>``; refusing to replace an existing one unless
``overwrite_lighting=true``) and prints a table: rows are skills, columns the lightings
(L1 = ``warm``, L2 = ``warm->cold``, L3 = ``warm->cold->dark`` are the in-episode schedules).
"""

from __future__ import annotations

import sys
from pathlib import Path

import _common  # first: sets MUJOCO_GL before mujoco is imported

DEFAULT_LIGHTINGS = ["warm", "cold", "dark", "warm->cold", "warm->cold->dark"]


def main(argv: list[str] | None = None) -> dict:
    from omegaconf import OmegaConf

    from ppl_rl.cli import user_errors
    from ppl_rl.config import check_int, config_error
    from ppl_rl.envs import valid_lighting
    from ppl_rl.lifelong.loop import LifelongExperiment
    from ppl_rl.rundir import default_run_dir
    from ppl_rl.fileio import atomic_write_json
    from ppl_rl.rundir import CONFIG_FILE

    argv = list(sys.argv[1:] if argv is None else argv)
    own = {"lightings", "episodes", "overwrite_lighting", "upto_stage", "skills", "modes", "out"}
    mine, rest = _common.split_args(argv, own)
    with user_errors():
        extra = OmegaConf.from_dotlist(mine)
    cfg, flags = _common.parse_args(rest)
    lightings = list(extra.get("lightings", DEFAULT_LIGHTINGS))
    # Checked before the experiment is opened: opening a missing run folder would create it, and a
    # bad lighting would only be found after the policy was restored.
    bad = [light for light in lightings if light not in valid_lighting()]
    if bad:
        raise config_error("lightings", lightings,
                           f"unknown lighting {bad[0]!r}; valid: {', '.join(valid_lighting())}")
    if extra.get("episodes", None) is not None:
        check_int("episodes", extra.episodes, 1)
    path = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
    if not (path / CONFIG_FILE).exists():
        raise config_error("run_dir", path, f"no run there (missing {CONFIG_FILE})")
    exp = LifelongExperiment(cfg, resume=True, progress=not flags["quiet"])
    target = exp.path / str(extra.get("out", "lighting.json"))
    if target.exists() and not extra.get("overwrite_lighting", False):
        raise SystemExit(f"{target} exists; pass overwrite_lighting=true to replace it")
    upto = extra.get("upto_stage", None)
    skills = list(extra.get("skills", [])) or None
    modes = list(extra.get("modes", [])) or None
    try:
        results = exp.evaluate_lighting(lightings, episodes=extra.get("episodes", None), upto_stage=upto,
                                        skills=skills, modes=modes)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    atomic_write_json(target, {"method": cfg.method, "lightings": lightings, "upto_stage": upto,
                               "episodes": extra.get("episodes", None) or cfg.eval.episodes,
                               "results": results})
    for mode, by_light in results.items():
        skills = list(next(iter(by_light.values())))
        print(f"\n{cfg.method} ({mode})\n| skill | " + " | ".join(lightings) + " |")
        print("|---|" + "---:|" * len(lightings))
        for sk in skills + ["mean"]:
            if sk == "mean":
                cells = [sum(r["success_rate"] for r in by_light[li].values()) / len(skills) for li in lightings]
            else:
                cells = [by_light[li][sk]["success_rate"] for li in lightings]
            print(f"| {sk} | " + " | ".join(f"{c:.2f}" for c in cells) + " |")
    return results


if __name__ == "__main__":
    from ppl_rl.cli import run_cli

    run_cli(main)
