"""Loggers: csv writes namespaced scalars, none is silent, wandb offline writes a local run."""

from __future__ import annotations

import time

import pytest
from torchrl.record.loggers import Logger

from ppl_rl.loggers import NullLogger, make_logger


def test_csv_logger_writes_namespaced_scalars(tmp_path):
    logger = make_logger("csv", tmp_path, "exp", config={"lr": 0.001, "seed": 0})
    assert isinstance(logger, Logger)
    logger.log_scalar("train/loss", 0.5, step=1)
    logger.log_scalar("train/loss", 0.25, step=2)
    logger.log_metrics({"eval/success": 0.8, "time/eval_s": 1.5}, step=2)
    scalars = tmp_path / "logs" / "exp" / "scalars"
    assert (scalars / "train" / "loss.csv").read_text().splitlines() == ["1,0.5", "2,0.25"]
    assert (scalars / "eval" / "success.csv").read_text().strip() == "2,0.8"
    assert (scalars / "time" / "eval_s.csv").exists()
    hparams = list((tmp_path / "logs" / "exp" / "texts").iterdir())
    assert hparams and "lr: 0.001" in hparams[0].read_text()


def test_none_logger_writes_nothing(tmp_path):
    logger = make_logger("none", tmp_path, "exp", config={"a": 1})
    assert isinstance(logger, NullLogger)
    logger.log_scalar("train/loss", 0.5, step=1)
    logger.log_metrics({"eval/success": 1.0}, step=1)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises((TypeError, ValueError)):
        logger.log_scalar("train/loss", "not a number", step=1)


def test_unknown_kind_and_mode(tmp_path):
    with pytest.raises(ValueError, match="valid: \\('wandb', 'csv', 'none'\\)"):
        make_logger("tensorboard", tmp_path, "exp")
    with pytest.raises(ValueError, match="Unknown wandb mode"):
        make_logger("wandb", tmp_path, "exp", wandb_mode="cloud")


def test_wandb_offline_writes_local_run(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.delenv("WANDB_MODE", raising=False)
    t0 = time.perf_counter()
    logger = make_logger("wandb", tmp_path, "exp", config={"lr": 0.1}, wandb_mode="offline")
    logger.log_scalar("train/loss", 0.5, step=1)
    logger.experiment.finish()
    assert time.perf_counter() - t0 < 30
    runs = list((tmp_path / "logs" / "wandb").glob("offline-run-*"))
    assert runs, list((tmp_path / "logs").rglob("*"))
