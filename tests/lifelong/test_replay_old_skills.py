"""``recipes/replay_old_skills.py``: a finished run's old skills, re-run without the cache, act as reported."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT, recipe_env


@pytest.mark.parametrize("method", ["ppl", "lora"])
def test_replayed_old_skills_match_the_reported_and_the_learned_episodes(request, method, monkeypatch):
    # A copy of the session's finished smoke run (conftest.smoke_ppl, smoke_lora) beside it, with
    # its demos: the recipe writes into the run folder. Compared: each episode's executed-action
    # digest and success.
    src, results = request.getfixturevalue(f"smoke_{method}")
    run_dir = src.with_name(f"{method}_replayed")
    shutil.copytree(src, run_dir)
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
    # Run again, it refuses to replace the file (in this process: a SystemExit with a message is
    # exit status 1 for the interpreter; the entry point itself ran above).
    monkeypatch.syspath_prepend(str(ROOT / "recipes"))
    spec = importlib.util.spec_from_file_location("replay_old_skills_recipe", ROOT / "recipes" / "replay_old_skills.py")
    recipe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(recipe)
    before = (run_dir / "replay_old_skills.json").read_bytes()
    with pytest.raises(SystemExit, match="overwrite_replay=true") as again:
        recipe.main([f"run_dir={run_dir}", "quiet=true"])
    assert isinstance(again.value.code, str)  # the interpreter's exit status 1
    assert (run_dir / "replay_old_skills.json").read_bytes() == before
