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


def parse_args(argv: list[str] | None = None):
    """Splits ``argv`` into (config, run flags)."""
    from ppl_rl.config import load_config

    argv = list(sys.argv[1:] if argv is None else argv)
    flags = dict(RUN_FLAGS)
    rest = []
    for item in argv:
        key, _, value = item.partition("=")
        if key in flags:
            if value.lower() not in ("true", "false", "1", "0"):
                raise SystemExit(f"{key} takes true or false, got {value!r}")
            flags[key] = value.lower() in ("true", "1")
        else:
            rest.append(item)
    try:
        cfg = load_config(rest)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    logging.basicConfig(level=logging.WARNING if flags["quiet"] else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    return cfg, flags
