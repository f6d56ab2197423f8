"""``recipes/replay_old_skills.py``: a finished run's old skills, re-run without the cache, act as reported."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import ROOT, recipe_env


@pytest.mark.parametrize("method", ["ppl", "lora"])
def test_replayed_old_skills_match_the_reported_and_the_learned_episodes(fast, method):
    run_dir, results = fast.run(method)
    cmd = [sys.executable, str(ROOT / "recipes" / "replay_old_skills.py"), f"run_dir={run_dir}", "quiet=true"]
    proc = subprocess.run(cmd, env=recipe_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    rows = json.loads((run_dir / "replay_old_skills.json").read_text())["rows"]
    old = results["skills"]["pretrain"] + results["skills"]["lifelong"][:-1]
    modes = ["scoped", "open"] if method == "ppl" else ["open"]
    assert sorted((r["skill"], r["mode"]) for r in rows) == sorted((s, m) for s in old for m in modes)
    assert all(r["same_episodes_as_reported"] for r in rows)
    # Scoped PPL and LoRA's own adapters keep every old skill as learned; reused entries say so.
    kept = [r for r in rows if r["mode"] == ("scoped" if method == "ppl" else "open")]
    assert all(r["same_episodes_as_learned"] and r["reused_from"] for r in kept)
    again = subprocess.run(cmd, env=recipe_env(), capture_output=True, text=True, timeout=600)
    assert again.returncode == 1 and "overwrite_replay=true" in again.stdout + again.stderr
