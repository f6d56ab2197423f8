"""A 2-process run (torchrun, DDP over gloo) writes its results once, and resumes after a kill.

The run is the fast LoRA configuration (``conftest.FAST``, its demos) at the smoke profile's steps
and evaluation episodes: what is compared is bits (action digests, fingerprints), which a wrong
resume or a second writer changes whatever the success rates. A 2-process run is
compared with itself uninterrupted, not with one process: averaging the ranks' gradients sums in
another order than one process does, so its weights differ in the last bits
(``tests/test_distributed.py`` compares the two within float tolerance).
"""

from __future__ import annotations

import json
import subprocess

from conftest import comparable, recipe, recipe_env
from test_retention import _evaluate_afresh

from ppl_rl.config import load_config
from ppl_rl.lifelong.loop import LifelongExperiment
from ppl_rl.results import entries_when_learned

#: Still a kill in the middle of stage 1: after ``stage1/seg0`` come segment 1's steps, its
#: evaluation and the kept checkpoint's test episodes before ``stage1/train``.
SHORTER = ["train.pretrain_steps=40", "train.lifelong_steps=20", "eval.episodes=2"]


def _args(fast, run_dir):
    return [*fast.args("lora", run_dir), *SHORTER]


def _run(fast, run_dir) -> str:
    out = subprocess.run(recipe(_args(fast, run_dir), nproc=2), env=recipe_env(), capture_output=True, text=True,
                         timeout=1200)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


def test_two_process_run_writes_once_and_resumes_after_a_kill(fast):
    full = fast.root / "lora_ddp"
    stdout = _run(fast, full)
    # Rank 0 alone prints and writes the results.
    assert stdout.count("results: ") == 1 and stdout.count("| lora (open) |") == 1, stdout
    uninterrupted = json.loads((full / "results.json").read_text())
    assert [p.name for p in full.glob("results*.json")] == ["results.json"]

    killed = fast.root / "lora_ddp_killed"
    at_kill = fast.run_until_killed(_args(fast, killed), killed, after="stage1/seg0", timeout=1200, nproc=2)
    _run(fast, killed)
    resumed = json.loads((killed / "results.json").read_text())
    assert comparable(resumed) == comparable(uninterrupted)
    done = fast.journal(killed)
    for step, entry in at_kill.items():
        assert done[step] == entry, f"{step} was recomputed after the kill"

    # The old skills of the 2-process run, re-run afresh (no cache) in this process, act as learned.
    exp = LifelongExperiment(load_config(_args(fast, full)), progress=False)
    strategy, _ = exp.restore()
    for skill, then in entries_when_learned(uninterrupted).items():
        now = _evaluate_afresh(exp, strategy, skill, "open")
        assert (now["action_digests"], now["successes"]) == (then["action_digests"], then["successes"]), skill
