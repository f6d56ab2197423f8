"""Collect scripted-expert demonstrations of a skill suite into memory-mapped demo folders.

Usage (``key=value`` overrides, OmegaConf syntax)::

    python recipes/collect_demos.py                                  # every skill, defaults below
    python recipes/collect_demos.py skills=pretrain episodes=100
    python recipes/collect_demos.py skills=[grasp_cube,open_drawer] episodes=5 image_size=32 out=/tmp/demos
    python recipes/collect_demos.py skills=lifelong episodes=50 overwrite=true

Each skill lands in ``<out>/<suite>/<skill>/`` (``meta.json`` + ``storage/``); a per-skill summary
is printed at the end.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede any mujoco import

from dataclasses import dataclass
from typing import Any

import torch
from omegaconf import OmegaConf

from ppl_rl.data import collect_demos


@dataclass
class CollectConfig:
    """Settings of a demo collection (every field can be overridden as ``key=value``)."""

    suite: str = "tabletop"
    #: a list of skill names, or "all", "pretrain", "lifelong"
    skills: Any = "all"
    episodes: int = 100
    image_size: int = 64
    seed: int = 0
    out: str = "runs/demos"
    lighting: str = "warm"
    overwrite: bool = False
    flow_backend: str = "dis"
    max_attempts_factor: float = 3.0
    progress: bool = True
    threads: int = 1


def main(argv: list[str] | None = None) -> dict:
    cli = OmegaConf.from_cli(argv) if argv is not None else OmegaConf.from_cli()
    cfg = OmegaConf.merge(OmegaConf.structured(CollectConfig), cli)
    torch.set_num_threads(cfg.threads)
    skills = cfg.skills if isinstance(cfg.skills, str) else list(cfg.skills)
    summaries = collect_demos(
        suite=cfg.suite,
        skills=skills,
        episodes=cfg.episodes,
        image_size=cfg.image_size,
        seed=cfg.seed,
        out=cfg.out,
        lighting=cfg.lighting,
        overwrite=cfg.overwrite,
        flow_backend=cfg.flow_backend,
        max_attempts_factor=cfg.max_attempts_factor,
        progress=cfg.progress,
    )
    print(f"{'skill':<24}{'episodes':>9}{'steps':>8}{'attempts':>9}{'success':>9}{'seconds':>9}")
    for s in summaries.values():
        print(f"{s.skill:<24}{s.n_episodes:>9}{s.n_steps:>8}{s.attempts:>9}"
              f"{s.expert_success_rate:>9.2f}{s.seconds:>9.1f}")
    print(f"demos in {os.path.join(cfg.out, cfg.suite)}")
    return summaries


if __name__ == "__main__":
    main()
