"""Shared command-line handling of the recipes: ``key=value`` overrides plus run flags."""

from __future__ import annotations

import logging
import os
import sys

# Headless rendering and an offline hub unless the user says otherwise; set before any import of
# mujoco or transformers.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

#: Flags that steer a run but are not part of its configuration (so not compared on resume).
RUN_FLAGS = {"overwrite": False, "resume": True, "quiet": False}


def split_args(argv: list[str], keys) -> tuple[list[str], list[str]]:
    """Splits ``key=value`` arguments into those whose key is one of ``keys`` and the others.

    Returns:
        ``(own, rest)``, each in the order given: a recipe's own arguments and those it passes on
        (to :func:`parse_args`, or from there to :func:`~ppl_rl.config.load_config`).
    """
    own = [a for a in argv if a.partition("=")[0] in keys]
    return own, [a for a in argv if a.partition("=")[0] not in keys]


def parse_args(argv: list[str] | None = None, text_encoder: bool = True):
    """Splits ``argv`` into (config, run flags), refusing bad input before anything is created.

    The configuration is validated (:func:`~ppl_rl.config.load_config`) and checked against this
    machine (:func:`~ppl_rl.preflight.preflight`: paths, the text encoder) here, so that a
    mistake is reported by :func:`~ppl_rl.cli.run_cli` as one line before a run folder exists.

    Args:
        argv: the arguments (``None``: ``sys.argv[1:]``).
        text_encoder: also check that the text encoder loads (a caller that checked it already
            for the same settings skips the second load).

    Raises:
        ConfigError: a bad override, run flag or path, or an encoder that cannot be loaded.
    """
    from ppl_rl import distributed
    from ppl_rl.cli import user_errors
    from ppl_rl.config import config_error, load_config
    from ppl_rl.preflight import preflight

    argv = list(sys.argv[1:] if argv is None else argv)
    flags = dict(RUN_FLAGS)
    given, rest = split_args(argv, flags)
    with user_errors():
        for item in given:
            key, _, value = item.partition("=")
            if value.lower() not in ("true", "false", "1", "0"):
                raise config_error(key, value, "takes true or false")
            flags[key] = value.lower() in ("true", "1")
        cfg = load_config(rest)
        # Before logging is configured, so that the encoder's load is logged once: by the run.
        preflight(cfg, text_encoder=text_encoder)
    # Under torchrun: join the process group (gloo on the CPU, nccl with device=cuda). A plain
    # run initialises nothing.
    ctx = distributed.init_from_env(cfg.device)
    logging.basicConfig(level=logging.WARNING if flags["quiet"] or not ctx.is_main else logging.INFO,
                        format=f"%(levelname)s {f'rank {ctx.rank} ' if ctx.enabled else ''}%(name)s: %(message)s")
    return cfg, flags
