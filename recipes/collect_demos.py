"""Collect scripted-expert demonstrations of a skill suite into memory-mapped demo folders.

Usage (``key=value`` overrides, OmegaConf syntax)::

    python recipes/collect_demos.py                                  # every skill, defaults below
    python recipes/collect_demos.py skills=pretrain episodes=100
    python recipes/collect_demos.py skills=[grasp_cube,open_drawer] episodes=5 image_size=32 out=/tmp/demos
    python recipes/collect_demos.py skills=lifelong episodes=50 overwrite=true
    python recipes/collect_demos.py suite=libero_goal skills=pretrain episodes=50 images=false

Each skill lands in ``<out>/<suite>/<skill>/`` (``meta.json`` + ``storage/``); a per-skill summary
is printed at the end. ``suite``, ``image_size``, ``lighting``, ``seed`` and ``flow_backend`` are a
run's ``env.*`` and ``data.*`` settings of the same names: same defaults, same checks.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede any mujoco import

from dataclasses import dataclass
from typing import Any

import torch
from omegaconf import OmegaConf

from ppl_rl.config import DataConfig, EnvConfig
from ppl_rl.data import collect_demos


@dataclass
class CollectConfig(EnvConfig):
    """Settings of a demo collection (every field can be overridden as ``key=value``).

    The env settings (``suite``, ``image_size``, ``lighting``) are :class:`~ppl_rl.config.EnvConfig`'s;
    ``seed`` and ``flow_backend`` are :class:`~ppl_rl.config.DataConfig`'s (their defaults are read
    from it), so that the two cannot drift apart.
    """

    #: a list of skill names, or "all", "pretrain", "lifelong"
    skills: Any = "all"
    episodes: int = 100
    seed: int = DataConfig.seed
    out: str = "runs/demos"
    overwrite: bool = False
    flow_backend: str = DataConfig.flow_backend
    max_attempts_factor: float = 3.0
    progress: bool = True
    threads: int = 1
    #: render and store images and flow; false: state-only folders (the env does not render), for
    #: policies that read neither (``policy.use_image=false``, ``method=ppl_text``)
    images: bool = True


def validate(cfg: CollectConfig, skills: str | list[str]) -> None:
    """Refuses a bad setting before any demo is collected (one :class:`ConfigError` line).

    Args:
        cfg: the merged settings.
        skills: the skill selection (a name group or a list).

    Raises:
        ConfigError: the first invalid setting, or an existing demo folder without ``overwrite``.
    """
    from ppl_rl.config import check_demo_settings, check_env_config, check_float, check_int, config_error
    from ppl_rl.data.collect import resolve_skills
    from ppl_rl.data.storage import check_target, skill_dir
    from ppl_rl.envs import get_suite
    from ppl_rl.preflight import check_folder

    check_env_config(cfg, prefix="")  # a run's env.* checks, on the same keys without "env."
    check_int("episodes", cfg.episodes, 1)
    check_demo_settings(cfg, prefix="")  # a run's data.seed and data.flow_backend checks
    check_float("max_attempts_factor", cfg.max_attempts_factor, 1.0)
    check_int("threads", cfg.threads, 1)
    try:
        names = resolve_skills(get_suite(cfg.suite), skills)
    except ValueError as err:  # its message lists the valid names
        raise config_error("skills", skills, err.args[0]) from None
    from ppl_rl.envs import suite_entry

    entry = suite_entry(cfg.suite)
    if entry.has_expert is not None:
        missing = [n for n in names if not entry.has_expert(n)]
        if missing:
            raise config_error("skills", skills, f"{cfg.suite} has no scripted expert for {missing}; "
                                                 f"import demonstrations instead (recipes/import_hdf5.py)")
    check_folder("out", cfg.out)
    for name in names:
        try:
            check_target(skill_dir(cfg.out, cfg.suite, name), cfg.overwrite)
        except FileExistsError as err:
            raise config_error("out", cfg.out, err.args[0]) from None


def main(argv: list[str] | None = None) -> dict:
    from ppl_rl.cli import user_errors

    with user_errors():  # an unknown key or a value of the wrong type
        cli = OmegaConf.from_cli(argv) if argv is not None else OmegaConf.from_cli()
        cfg = OmegaConf.merge(OmegaConf.structured(CollectConfig), cli)
    skills = cfg.skills if isinstance(cfg.skills, str) else list(cfg.skills)
    validate(cfg, skills)
    torch.set_num_threads(cfg.threads)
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
        images=cfg.images,
    )
    print(f"{'skill':<24}{'episodes':>9}{'steps':>8}{'attempts':>9}{'success':>9}{'seconds':>9}")
    for s in summaries.values():
        print(f"{s.skill:<24}{s.n_episodes:>9}{s.n_steps:>8}{s.attempts:>9}"
              f"{s.expert_success_rate:>9.2f}{s.seconds:>9.1f}")
    print(f"demos in {os.path.join(cfg.out, cfg.suite)}")
    return summaries


if __name__ == "__main__":
    from ppl_rl.cli import run_cli

    run_cli(main)
