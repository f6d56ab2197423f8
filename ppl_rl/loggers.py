"""Loggers chosen by configuration: Weights & Biases, CSV, or none.

All of them are TorchRL loggers (:class:`torchrl.record.loggers.Logger`), so recipes call
``logger.log_scalar(name, value, step)`` / ``logger.log_metrics(dict, step)`` whatever the backend.
Names are namespaced by the caller: ``train/...``, ``eval/...``, ``time/...``. Library code never
imports wandb; it goes through :func:`make_logger`.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from torchrl.record.loggers import Logger
from torchrl.record.loggers.csv import CSVLogger

__all__ = ["LOGGER_KINDS", "NullLogger", "make_logger"]

LOGGER_KINDS = ("wandb", "csv", "none")
_WANDB_MODES = ("online", "offline", "disabled")


class _NullExperiment:
    def __repr__(self) -> str:
        return "NullExperiment()"


class NullLogger(Logger):
    """A TorchRL logger that records nothing (``logger: none``), with the same interface.

    Example:
        >>> logger = NullLogger("run")
        >>> logger.log_scalar("train/loss", 0.5, step=1)
    """

    def __init__(self, exp_name: str = "none", log_dir: str | None = None) -> None:
        super().__init__(exp_name=exp_name, log_dir=log_dir)

    def _create_experiment(self) -> _NullExperiment:
        return _NullExperiment()

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        float(value)  # same contract as the real loggers: a scalar, or an error

    def log_video(self, name: str, video: Any, step: int | None = None, **kwargs) -> None:
        pass

    def log_hparams(self, cfg: Mapping[str, Any]) -> None:
        pass

    def log_histogram(self, name: str, data: Sequence, **kwargs) -> None:
        pass

    def __repr__(self) -> str:
        return f"NullLogger(exp_name={self.exp_name!r})"


def _resolve_wandb_mode(wandb_mode: str | None) -> str:
    mode = wandb_mode or os.environ.get("WANDB_MODE") or "offline"
    if mode == "dryrun":  # wandb's old name for offline
        mode = "offline"
    if mode not in _WANDB_MODES:
        raise ValueError(f"Unknown wandb mode {mode!r}; valid: {_WANDB_MODES}.")
    return mode


def make_logger(
    kind: Literal["wandb", "csv", "none"],
    run_dir: str | os.PathLike,
    exp_name: str,
    config: Mapping[str, Any] | None = None,
    project: str = "ppl_rl",
    wandb_mode: str | None = None,
) -> Logger:
    """Builds the logger named by ``kind``, writing under ``<run_dir>/logs``.

    Args:
        kind: ``"wandb"`` (:class:`torchrl.record.loggers.WandbLogger`), ``"csv"``
            (:class:`torchrl.record.loggers.CSVLogger`: ``<run_dir>/logs/<exp_name>/scalars/<name>.csv``)
            or ``"none"`` (:class:`NullLogger`).
        run_dir: the run folder.
        exp_name: experiment name (wandb run name, CSV sub-folder).
        config: hyper-parameters, logged with ``log_hparams`` when given.
        project: wandb project.
        wandb_mode: ``"online"``, ``"offline"`` or ``"disabled"``; default: the ``WANDB_MODE``
            environment variable, else ``"offline"`` (never online unless asked for).

    Returns:
        A TorchRL ``Logger``.

    Raises:
        ValueError: unknown ``kind`` or wandb mode.
        ImportError: ``kind="wandb"`` without wandb installed.

    Example:
        >>> import tempfile
        >>> logger = make_logger("csv", tempfile.mkdtemp(), "demo")
        >>> logger.log_scalar("train/loss", 0.1, step=0)
    """
    if kind not in LOGGER_KINDS:
        raise ValueError(f"Unknown logger kind {kind!r}; valid: {LOGGER_KINDS}.")
    log_dir = Path(run_dir) / "logs"
    if kind == "none":
        logger: Logger = NullLogger(exp_name)
    elif kind == "csv":
        log_dir.mkdir(parents=True, exist_ok=True)
        logger = CSVLogger(exp_name=exp_name, log_dir=str(log_dir))
    else:
        mode = _resolve_wandb_mode(wandb_mode)  # before the (slow) wandb import
        try:
            import wandb  # noqa: F401  (only to give a clear error before TorchRL's)
        except ImportError as e:
            raise ImportError("logger 'wandb' needs the wandb package: pip install wandb") from e
        from torchrl.record.loggers.wandb import WandbLogger

        log_dir.mkdir(parents=True, exist_ok=True)
        # ``offline=False`` on purpose: TorchRL's ``offline=True`` rewrites the process-wide
        # WANDB_MODE; the mode is passed to ``wandb.init`` instead.
        logger = WandbLogger(
            exp_name=exp_name,
            save_dir=str(log_dir),
            project=project,
            mode=mode,
            log_env_packages=False,
        )
    if config:
        logger.log_hparams(dict(config))
    return logger
