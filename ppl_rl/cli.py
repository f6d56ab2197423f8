"""The recipes' entry wrapper: a user's mistake is one ``error:`` line and exit status 2.

A bad override or path is the user's to fix, and a traceback only hides the one line that says
how; a bug is ours, and keeps its traceback. The line between them is drawn where the input is
read: :func:`user_errors` marks what goes wrong there, :func:`run_cli` reports it. Damaged or
mismatched files the user brings (a run folder's journal or checkpoint, a demo folder) are the
user's as well, wherever they are found: :func:`run_cli` reports those errors the same way.

Example (a recipe's last lines)::

    if __name__ == "__main__":
        run_cli(main)
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import NoReturn

from ppl_rl.config import ConfigError

__all__ = ["run_cli", "user_errors"]

#: Exit status of a usage error (argparse's and the shell builtins' convention).
USAGE_STATUS = 2


@contextmanager
def user_errors() -> Iterator[None]:
    """Marks the errors raised inside as the user's: they become :class:`ConfigError` (first line).

    Wrap reading the input (``load_config``, ``preflight``, a recipe's own options), not the work:
    a ``ValueError`` from deep inside training is a bug and must keep its traceback.
    """
    try:
        yield
    except ConfigError:
        raise
    except (KeyError, ValueError, FileNotFoundError, FileExistsError) as err:
        # args[0], not str(): str() of a KeyError is the repr of its message, quotes included.
        text = str(err.args[0]) if err.args else type(err).__name__
        line = (text.splitlines() or [type(err).__name__])[0]
        # OmegaConf's errors name the key on a later line; keep it on the one line shown.
        key, msg = getattr(err, "full_key", None), getattr(err, "msg", None)
        if key and msg:
            line = f"{key}: {msg.splitlines()[0]}"
        raise ConfigError(line) from err


def _file_errors() -> tuple[type[BaseException], ...]:
    """The error classes of damaged user files, from the modules that define them, once loaded
    (an error of a module never imported cannot have been raised)."""
    found = []
    for module, name in (("ppl_rl.rundir", "RunFolderError"), ("ppl_rl.data.storage", "DemoDatasetError")):
        cls = getattr(sys.modules.get(module), name, None)
        if cls is not None:
            found.append(cls)
    return tuple(found)


def _debug() -> bool:
    return os.environ.get("PPL_DEBUG", "").strip().lower() not in ("", "0", "false", "no")


def run_cli(main: Callable[[list[str] | None], object], argv: list[str] | None = None) -> NoReturn:
    """Runs ``main(argv)`` and exits: ``error: <one line>`` and status 2 on a :class:`ConfigError`.

    Args:
        main: the recipe's ``main``. An ``int`` it returns is the exit status; anything else (the
            recipes return their results, for callers that import them) means success.
        argv: the arguments (``None``: ``main`` reads ``sys.argv[1:]``).

    A damaged run or demo folder (:class:`~ppl_rl.rundir.RunFolderError`, e.g. a checkpoint whose
    digest does not match; :class:`~ppl_rl.data.storage.DemoDatasetError`, e.g. a truncated memmap)
    is reported the same way. Other exceptions propagate unchanged (a traceback: a bug, not a
    usage error). With ``PPL_DEBUG=1`` in the environment those errors propagate as well, to show
    where they were raised.
    """
    try:
        status = main(argv)
    except Exception as err:
        if not isinstance(err, (ConfigError, *_file_errors())) or _debug():
            raise
        line = (str(err).splitlines() or [type(err).__name__])[0]
        print(f"error: {line}", file=sys.stderr)
        sys.exit(USAGE_STATUS)
    sys.exit(status if isinstance(status, int) and not isinstance(status, bool) else 0)
