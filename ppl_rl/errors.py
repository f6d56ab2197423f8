"""Configuration errors and the checks that raise them: a leaf module, importing nothing of the package.

Every layer refuses a bad setting with the same one-line :class:`ConfigError` (``key=value: what is
valid``): the run configuration (:mod:`ppl_rl.config`), the policy's own settings
(:mod:`ppl_rl.policy_config`), the recipes and the data import. Because this module imports
nothing of ``ppl_rl``, any of them may import it without forming an import cycle
(``tests/test_import_structure.py``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from omegaconf import OmegaConf

__all__ = ["ConfigError", "check_choice", "check_float", "check_int", "config_error"]

class ConfigError(ValueError):
    """A setting the user gave is invalid: its message is one line, ``key=value: what is valid``.

    A ``ValueError`` so that callers that caught the old errors keep working; the recipes report
    it as ``error: <message>`` and exit with status 2 (:func:`ppl_rl.cli.run_cli`).
    """


def _show(value: Any) -> str:
    """A value as it would be written on the command line (``[a,b]``, ``null``)."""
    if OmegaConf.is_config(value):
        value = OmegaConf.to_container(value)
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(_show(v) for v in value) + "]"
    return "null" if value is None else str(value)


def config_error(key: str, value: Any, what: str) -> ConfigError:
    """The :class:`ConfigError` for ``key=value``; ``what`` says what is valid (one line).

    Example:
        >>> str(config_error("train.batch_size", 0, "must be an integer >= 1"))
        'train.batch_size=0: must be an integer >= 1'
    """
    # One line whatever ``what`` holds: a message spread over lines would be cut by the caller.
    what = " ".join(str(what).split())
    return ConfigError(f"{key}={_show(value)}: {what}")


def check_choice(key: str, value: Any, valid: Sequence[str], what: str | None = None) -> None:
    """Raises :class:`ConfigError` unless ``value`` is one of ``valid``.

    Args:
        key: the dotted key, for the message.
        value: the value given.
        valid: the accepted values.
        what: the noun in the message (default: the last part of ``key``).
    """
    if value not in valid:
        noun = what or key.rsplit(".", 1)[-1]
        raise config_error(key, value, f"unknown {noun}; valid: {', '.join(map(str, valid))}")


def check_int(key: str, value: Any, lo: int, hi: int | None = None, hi_name: str | None = None) -> None:
    """Raises :class:`ConfigError` unless ``value`` is an integer in ``[lo, hi]``.

    Args:
        key: the dotted key, for the message.
        value: the value given.
        lo: the smallest valid value.
        hi: the largest valid value (``None``: no bound).
        hi_name: how to name ``hi`` in the message (``"eval.episodes=2"``; default: the number).
    """
    ok = isinstance(value, int) and not isinstance(value, bool)
    ok = ok and value >= lo and (hi is None or value <= hi)
    if not ok:
        bound = f">= {lo}" if hi is None else f"in [{lo}, {hi_name or hi}]"
        raise config_error(key, value, f"must be an integer {bound}")


def check_float(key: str, value: Any, lo: float, hi: float | None = None, lo_open: bool = False,
                hi_open: bool = False) -> None:
    """Raises :class:`ConfigError` unless ``value`` is a finite number in the given interval.

    Args:
        key: the dotted key, for the message.
        value: the value given.
        lo: the lower bound.
        hi: the upper bound (``None``: none).
        lo_open: exclude ``lo`` itself (a learning rate must be > 0).
        hi_open: exclude ``hi`` itself (an EMA decay of 1 never moves).
    """
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > lo if lo_open else value >= lo)
    if hi is not None:
        ok = ok and (value < hi if hi_open else value <= hi)
    if not ok:
        if hi is None:
            bound = f"{'>' if lo_open else '>='} {lo:g}"
        else:
            bound = f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        raise config_error(key, value, f"must be a number {bound}")
