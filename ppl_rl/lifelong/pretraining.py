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

from ppl_rl.config import ADDED_SETTINGS, config_error, lifelong_only_keys
from ppl_rl.lifelong.strategies import STRATEGIES
from ppl_rl.rundir import CONFIG_FILE, RunDir, config_diff, flatten_config

log = logging.getLogger(__name__)

#: Settings that only lifelong stages read (or that name the run): they may differ between a
#: run and the run whose pre-training it copies (``pretrain_from``). Marked where they are
#: declared (:data:`ppl_rl.config.LIFELONG_ONLY`).
LIFELONG_ONLY_KEYS = lifelong_only_keys()


def pretraining_settings(config: dict) -> dict:
    """The settings a run's pre-training depends on, flattened, with its pre-training family
    (without those the family never reads, :attr:`~ppl_rl.lifelong.strategies.Strategy.pretrain_unread`)."""
    method = config.get("method")
    unread = set(STRATEGIES[method].pretrain_unread) if method in STRATEGIES else set()
    flat = {k: v for k, v in flatten_config(config).items() if k not in LIFELONG_ONLY_KEYS and k not in unread}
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


def check_pretraining_source(source: Path, config: dict) -> None:
    """Refuses ``pretrain_from=source`` unless it is a run folder with a finished pre-training
    computed as this run's would be (read only: nothing is created).

    Run before the run folder is created (:func:`~ppl_rl.preflight.preflight`) and again by
    :func:`copy_pretraining`.

    Raises:
        ConfigError: one line naming ``pretrain_from`` and what is wrong: no run folder there, a
            pre-training computed differently (every differing key, ``theirs -> ours``), or one
            that has not finished.
    """
    source = Path(source)
    cfg_file = source / CONFIG_FILE
    if not cfg_file.exists():
        raise config_error("pretrain_from", str(source), f"no run folder there (missing {cfg_file})")
    try:
        theirs = json.loads(cfg_file.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise config_error("pretrain_from", str(source), f"{cfg_file} is unreadable ({err})") from None
    diff = config_diff(pretraining_settings(theirs), pretraining_settings(config), added=ADDED_SETTINGS)
    if diff:
        raise config_error("pretrain_from", str(source), "pre-trains differently from this run (key: theirs -> "
                           f"ours): {'; '.join(diff)}")
    if not pretraining_finished(RunDir(source, theirs, resume=True)):
        raise config_error("pretrain_from", str(source), "its pre-training has not finished (no journal step "
                           "pretrain/train with checkpoints/pretrain_final.pt)")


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
        ConfigError: ``source`` is not a run folder with a finished pre-training, or the runs
            pre-train differently (the one-line message lists the differing keys); see
            :func:`check_pretraining_source`.
        CheckpointError: the source's checkpoint is damaged (its digest does not match).
    """
    check_pretraining_source(source, config)
    src = RunDir(source, json.loads((source / CONFIG_FILE).read_text()), resume=True)
    ck = src.load_checkpoint("pretrain_final")
    entries = list(src.payload("pretrain/eval").values()) if src.is_done("pretrain/eval") else []
    run.save_checkpoint("pretrain_final", ck)
    run.mark_done("pretrain/train", {**src.payload("pretrain/train"), "copied_from": str(source)})
    log.info("pre-training copied from %s", source)
    return entries
