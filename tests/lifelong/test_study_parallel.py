"""``recipes/study.py study.parallel=2``: two runs at a time, a shared pre-training waited for.

ER copies LoRA's pre-training (one pre-training family): in the parallel grid it starts once
LoRA's pre-training has finished, and both runs compute what they compute alone (each runs on one
core, one thread, as the runs made in this process: ``conftest.recipe_env``), bit for bit: every
action digest and fingerprint of the session's smoke LoRA run (``conftest.smoke_lora``) and of an
ER run that copies its pre-training.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from conftest import ROOT, SMOKE_LORA, comparable, recipe_env


def _without_config(results: dict) -> dict:
    """Results without the configuration and the names of the run a pre-training was copied from."""

    def strip(obj):
        if isinstance(obj, dict):
            return {k: strip(v) for k, v in obj.items() if k not in ("copied_from", "reused_from")}
        return [strip(v) for v in obj] if isinstance(obj, list) else obj

    return strip({k: v for k, v in comparable(results).items() if k != "config"})


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs 2 cores for 2 runs at a time")
def test_parallel_study_runs_two_at_a_time_and_waits_for_the_shared_pretraining(smoke_lora):
    from ppl_rl.config import load_config
    from ppl_rl.lifelong.loop import LifelongExperiment

    lora_dir, lora = smoke_lora
    args = [a for a in SMOKE_LORA if not a.startswith("method=")]
    er = LifelongExperiment(load_config([*args, "method=er", f"pretrain_from={lora_dir}",
                                         f"run_dir={lora_dir.with_name('er')}"]), progress=False).run_all()
    out = lora_dir.parents[1] / "study_parallel"
    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "study.py"), *args, "methods=[lora,er]",
                           "seeds=[0]", f"out={out}", "study.parallel=2"],
                          env=recipe_env(), capture_output=True, text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ours = {m: json.loads((out / f"{m}_seed0" / "results.json").read_text()) for m in ("lora", "er")}
    assert ours["er"]["config"]["pretrain_from"] == str(out / "lora_seed0")
    copied = json.loads((out / "er_seed0" / "state.json").read_text())["done"]["pretrain/train"]["payload"]
    assert copied["copied_from"] == str(out / "lora_seed0")
    assert _without_config(ours["lora"]) == _without_config(lora)
    assert _without_config(ours["er"]) == _without_config(er)
    assert sorted(p.name for p in (out / "logs").iterdir()) == ["er_seed0.log", "lora_seed0.log"]
    assert (out / "RESULTS.md").exists()


def test_more_runs_at_a_time_than_cores_is_refused_before_any_run(tmp_path):
    from ppl_rl.launch import slot_environment

    with pytest.raises(ValueError, match="study.parallel=3: this process may use 2 core"):
        slot_environment(0, 3, "cpu", cores=[0, 1])
    env, cores = slot_environment(1, 2, "cpu", cores=[0, 1, 2, 3])
    assert cores == [2, 3] and env["OMP_NUM_THREADS"] == "2"
    proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "study.py"), "profile=smoke", "methods=[ppl]",
                           f"out={tmp_path / 's'}", "study.parallel=0"], env=recipe_env(), capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 2 and "study.parallel" in proc.stderr and not (tmp_path / "s").exists()
