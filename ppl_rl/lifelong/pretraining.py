"""Sharing one pre-training between runs: which runs pre-train alike, and the copy itself.

Methods of one pre-training family (:attr:`~ppl_rl.lifelong.strategies.Strategy.pretrain_family`)
pre-train with the same computation; two runs of such methods whose settings agree outside
:data:`LIFELONG_ONLY_KEYS` compute the same pre-training, so the second may take the first's
(``pretrain_from``) instead of computing it again.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from ppl_rl.config import ADDED_SETTINGS, lifelong_only_keys
from ppl_rl.lifelong.strategies import STRATEGIES
from ppl_rl.rundir import CONFIG_FILE, RunDir, config_diff, flatten_config

log = logging.getLogger(__name__)

#: Settings that only lifelong stages read (or that name the run): they may differ between a
#: run and the run whose pre-training it copies (``pretrain_from``). Marked where they are
#: declared (:data:`ppl_rl.config.LIFELONG_ONLY`).
LIFELONG_ONLY_KEYS = lifelong_only_keys()


def pretraining_settings(config: dict) -> dict:
    """The settings a run's pre-training depends on, flattened, with its pre-training family."""
    flat = {k: v for k, v in flatten_config(config).items() if k not in LIFELONG_ONLY_KEYS}
    method = config.get("method")
    # A method this package no longer has is its own family (it matches only itself).
    flat["pretraining"] = STRATEGIES[method].pretrain_family if method in STRATEGIES else method
    return flat


def pretraining_finished(run: RunDir) -> bool:
    """Whether ``run`` has finished its pre-training (done mark and final checkpoint)."""
    return run.is_done("pretrain/train") and run.has_checkpoint("pretrain_final")


def finished_pretraining_at(folder: Path) -> bool:
    """Whether the run folder ``folder`` holds a finished pre-training; creates nothing."""
    cfg_file = Path(folder) / CONFIG_FILE
    if not cfg_file.exists():
        return False
    return pretraining_finished(RunDir(folder, json.loads(cfg_file.read_text()), resume=True))


def copy_pretraining(source: Path, run: RunDir, config: dict) -> list[dict]:
    """Takes the finished pre-training of the run folder ``source`` as ``run``'s own.

    Allowed when the two runs pre-train the same way: the same pre-training family and equal
    values of every setting outside :data:`LIFELONG_ONLY_KEYS`. The checkpoint is verified
    (sha256) and copied, with the journal entry of its training (its ``train_s`` counts as this
    run's pre-training cost).

    Args:
        source: the run folder to copy from.
        run: this run's folder.
        config: this run's configuration (``to_dict(cfg)``).

    Returns:
        The source's pre-training evaluation entries (empty when it has none), for the caller's
        evaluation cache: they stand for this run's where the policy is the very same.

    Raises:
        FileNotFoundError: ``source`` is not a run folder with a finished pre-training.
        ValueError: the runs pre-train differently; the message lists the differing keys.
    """
    cfg_file = source / CONFIG_FILE
    if not cfg_file.exists():
        raise FileNotFoundError(f"pretrain_from={source}: no run folder there (missing {cfg_file})")
    theirs = json.loads(cfg_file.read_text())
    diff = config_diff(pretraining_settings(theirs), pretraining_settings(config), added=ADDED_SETTINGS)
    if diff:
        raise ValueError(f"pretrain_from={source} pre-trains differently from this run "
                         "(key: theirs -> ours):\n  " + "\n  ".join(diff))
    src = RunDir(source, theirs, resume=True)
    if not pretraining_finished(src):
        raise FileNotFoundError(f"pretrain_from={source}: its pre-training has not finished "
                                "(no journal step pretrain/train with checkpoints/pretrain_final.pt)")
    ck = src.load_checkpoint("pretrain_final")
    entries = list(src.payload("pretrain/eval").values()) if src.is_done("pretrain/eval") else []
    run.save_checkpoint("pretrain_final", ck)
    run.mark_done("pretrain/train", {**src.payload("pretrain/train"), "copied_from": str(source)})
    log.info("pre-training copied from %s", source)
    return entries
