"""Checks of a configuration that only trying can make: paths on disk, a loadable text encoder.

:func:`ppl_rl.config.validate_config` checks what the values say; :func:`preflight` checks what
this machine holds, before an experiment creates its run folder or collects a demo, so that a
typo in a path or a missing model costs a one-line error, not a traceback after the work.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from ppl_rl.config import Config, config_error

if TYPE_CHECKING:
    from ppl_rl.modules.text import TextEmbedding

__all__ = ["check_folder", "preflight"]


def check_folder(key: str, value: str, path: Path | None = None) -> None:
    """Refuses a folder-to-be when it, or the nearest of its parents that exists, is not a folder.

    A file there would make the later ``mkdir`` fail with a pathlib traceback.

    Args:
        key: the setting, for the message.
        value: its value, for the message.
        path: the folder (default: ``Path(value)``).

    Raises:
        ConfigError: ``path`` or its nearest existing parent is a file.
    """
    path = Path(value) if path is None else path
    if path.exists():
        if not path.is_dir():
            raise config_error(key, value, "exists and is not a directory")
        return
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise config_error(key, value, f"{parent} is a file, not a directory")
            return


def preflight(cfg: Config, text_encoder: bool = True) -> TextEmbedding | None:
    """Checks the paths of ``cfg`` and that its text encoder loads, building nothing else.

    Call it after :func:`~ppl_rl.config.load_config` and before
    :class:`~ppl_rl.lifelong.loop.LifelongExperiment` (which creates the run folder).

    Args:
        cfg: a validated configuration.
        text_encoder: also build the text encoder (default). A caller checking several runs
            that share one encoder setting builds it once.

    Returns:
        The text encoder it built (the caller may reuse it), or ``None`` when not asked.

    Raises:
        ConfigError: ``run_dir`` or ``data.root`` is (or lies under) a file, ``pretrain_from``
            is not an existing folder, or the text encoder cannot be loaded (the first line of
            the loader's message: what to install or where to point ``text_model``).

    Example:
        >>> from ppl_rl.config import load_config
        >>> text = preflight(load_config(["profile=smoke", "run_dir=/tmp/ppl_smoke"]))
        >>> text.encoder_name
        'tiny-clip'
    """
    from ppl_rl.builders import make_text_encoder
    from ppl_rl.rundir import default_run_dir

    if cfg.run_dir:
        check_folder("run_dir", cfg.run_dir, Path(cfg.run_dir))
    else:  # the default folder can be blocked by a file as well
        check_folder("run_dir", str(default_run_dir(cfg)), default_run_dir(cfg))
    if cfg.data.root:
        check_folder("data.root", cfg.data.root, Path(cfg.data.root))
    if cfg.pretrain_from and not Path(cfg.pretrain_from).is_dir():
        what = "is not a directory" if Path(cfg.pretrain_from).exists() else "does not exist"
        raise config_error("pretrain_from", cfg.pretrain_from,
                           f"{what}; give a run folder with a finished pre-training")
    if not text_encoder:
        return None
    try:
        return make_text_encoder(cfg)
    except RuntimeError as err:  # the encoder's files or package are missing
        first = (str(err).splitlines() or [type(err).__name__])[0]
        # A model folder given by the user is the likelier culprit than the encoder's name.
        if cfg.text_model:
            raise config_error("text_model", cfg.text_model, first) from err
        raise config_error("text_encoder", cfg.text_encoder, first) from err

