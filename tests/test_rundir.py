"""Run folders: config guard, checkpoint integrity, atomicity, resumable journal."""

from __future__ import annotations

import json
import os

import pytest
import torch

import ppl_rl.fileio as fileio_mod
import ppl_rl.rundir as rundir_mod
from ppl_rl.fileio import atomic_write_json
from ppl_rl.rundir import CheckpointError, ConfigMismatchError, RunDir, config_diff

CFG = {"seed": 0, "optim": {"lr": 1e-4, "betas": [0.9, 0.95]}, "method": "ppl"}


def test_new_run_writes_config(tmp_path):
    run = RunDir(tmp_path / "run", CFG)
    assert json.loads((run.path / "config.json").read_text()) == CFG
    assert run.done_steps() == []


def test_reopen_same_config_resumes(tmp_path):
    RunDir(tmp_path / "run", CFG).mark_done("demos", {"n": 3})
    run = RunDir(tmp_path / "run", dict(CFG))
    assert run.is_done("demos") and run.payload("demos") == {"n": 3}


def test_config_diff_message_lists_changes(tmp_path):
    RunDir(tmp_path / "run", CFG)
    new = {"seed": 1, "optim": {"lr": 1e-4, "betas": [0.9, 0.99]}, "extra": True, "method": "ppl"}
    with pytest.raises(ConfigMismatchError) as e:
        RunDir(tmp_path / "run", new)
    msg = str(e.value)
    assert "seed: 0 -> 1" in msg
    assert "optim.betas: [0.9, 0.95] -> [0.9, 0.99]" in msg
    assert "extra: '<missing>' -> True" in msg
    assert "method" not in msg  # unchanged keys are not listed
    assert config_diff(CFG, CFG) == []


def test_setting_added_later_at_its_neutral_default_is_no_difference(tmp_path):
    RunDir(tmp_path / "run", CFG).mark_done("demos", {"n": 3})
    newer = {**CFG, "optim": {**CFG["optim"], "lr_later": None}, "added": None}
    assert RunDir(tmp_path / "run", newer).payload("demos") == {"n": 3}
    with pytest.raises(ConfigMismatchError, match="added: '<missing>' -> 0.1"):
        RunDir(tmp_path / "run", {**CFG, "added": 0.1})


def test_existing_run_without_resume_refuses_unless_overwrite(tmp_path):
    run = RunDir(tmp_path / "run", CFG)
    run.mark_done("demos")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        RunDir(tmp_path / "run", CFG, resume=False)
    fresh = RunDir(tmp_path / "run", {"seed": 5}, overwrite=True)
    assert not fresh.is_done("demos")
    assert json.loads((fresh.path / "config.json").read_text()) == {"seed": 5}


def test_checkpoint_round_trip(tmp_path):
    run = RunDir(tmp_path / "run", CFG)
    state = {"w": torch.arange(6.0).reshape(2, 3), "step": 7}
    path = run.save_checkpoint("stage1", state)
    assert path.name == "stage1.pt" and run.has_checkpoint("stage1")
    loaded = run.load_checkpoint("stage1")
    assert loaded["step"] == 7 and torch.equal(loaded["w"], state["w"])
    # The sidecar holds exactly one digest once the save is complete.
    assert len((path.parent / "stage1.pt.sha256").read_text().split()) == 1


def test_truncated_checkpoint_detected_and_named(tmp_path):
    run = RunDir(tmp_path / "run", CFG)
    path = run.save_checkpoint("ckpt", {"w": torch.randn(100)})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match=r"ckpt\.pt is corrupted or truncated"):
        run.load_checkpoint("ckpt")


def test_flipped_byte_detected(tmp_path):
    run = RunDir(tmp_path / "run", CFG)
    path = run.save_checkpoint("ckpt", {"w": torch.randn(100)})
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="corrupted"):
        run.load_checkpoint("ckpt")


def test_missing_checkpoint_and_digest(tmp_path):
    run = RunDir(tmp_path / "run", CFG)
    with pytest.raises(CheckpointError, match="does not exist"):
        run.load_checkpoint("nope")
    path = run.save_checkpoint("ckpt", {"a": 1})
    os.unlink(str(path) + ".sha256")
    with pytest.raises(CheckpointError, match="no digest"):
        run.load_checkpoint("ckpt")
    with pytest.raises(ValueError, match="Invalid checkpoint name"):
        run.checkpoint_path("../evil")


def test_crash_before_replace_keeps_old_checkpoint(tmp_path, monkeypatch):
    run = RunDir(tmp_path / "run", CFG)
    run.save_checkpoint("ckpt", {"version": 1})
    real_replace = os.replace

    def crash(src, dst):
        if str(dst).endswith("ckpt.pt"):
            raise OSError("simulated crash")
        return real_replace(src, dst)

    monkeypatch.setattr(rundir_mod.os, "replace", crash)
    with pytest.raises(OSError, match="simulated crash"):
        run.save_checkpoint("ckpt", {"version": 2})
    monkeypatch.setattr(rundir_mod.os, "replace", real_replace)
    # The previous good checkpoint still loads (its digest is still accepted) and no temp file is left.
    assert run.load_checkpoint("ckpt") == {"version": 1}
    leftovers = [p.name for p in (run.path / "checkpoints").iterdir() if p.name.endswith(".tmp")]
    assert leftovers == []


def test_crash_after_replace_before_sidecar_rewrite_loads_new(tmp_path, monkeypatch):
    run = RunDir(tmp_path / "run", CFG)
    run.save_checkpoint("ckpt", {"version": 1})
    real_write = rundir_mod.atomic_write_text
    calls = {"n": 0}

    def crash_on_second_sidecar_write(path, text):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError("simulated crash")
        return real_write(path, text)

    monkeypatch.setattr(rundir_mod, "atomic_write_text", crash_on_second_sidecar_write)
    with pytest.raises(OSError, match="simulated crash"):
        run.save_checkpoint("ckpt", {"version": 2})
    monkeypatch.setattr(rundir_mod, "atomic_write_text", real_write)
    assert run.load_checkpoint("ckpt") == {"version": 2}


def test_atomic_json_crash_leaves_old_file(tmp_path, monkeypatch):
    target = tmp_path / "state.json"
    atomic_write_json(target, {"a": 1})
    monkeypatch.setattr(fileio_mod.os, "replace", lambda *a: (_ for _ in ()).throw(OSError("crash")))
    with pytest.raises(OSError):
        atomic_write_json(target, {"a": 2})
    assert json.loads(target.read_text()) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


def test_writers_are_still_importable_from_rundir():
    # Code outside the package's own files imports them from their former home.
    assert rundir_mod.atomic_write_json is fileio_mod.atomic_write_json
    assert rundir_mod.atomic_write_text is fileio_mod.atomic_write_text
    assert rundir_mod.atomic_write_bytes is fileio_mod.atomic_write_bytes


def test_journal_resume_and_errors(tmp_path):
    run = RunDir(tmp_path / "run", CFG)
    run.mark_done("demos", {"skills": ["a"]})
    run.mark_done("pretrain", {"ckpt": "pretrain.pt"})
    run.mark_done("stage/1/train")
    again = RunDir(tmp_path / "run", CFG)
    assert again.done_steps() == ["demos", "pretrain", "stage/1/train"]
    assert not again.is_done("stage/1/eval")
    assert again.payload("stage/1/train") is None
    with pytest.raises(KeyError, match="not done"):
        again.payload("stage/1/eval")
    with pytest.raises(ValueError):
        again.mark_done("bad", {"x": float("nan")})
    assert not RunDir(tmp_path / "run", CFG).is_done("bad")


def test_journaled_step_is_computed_once(tmp_path):
    calls = []

    def compute():
        calls.append(1)
        return {"n": len(calls)}

    run = RunDir(tmp_path / "run", CFG)
    assert run.journaled("eval", compute) == {"n": 1}
    assert run.journaled("eval", compute) == {"n": 1}
    assert RunDir(tmp_path / "run", CFG).journaled("eval", compute) == {"n": 1}
    assert calls == [1]
    with pytest.raises(ZeroDivisionError):
        run.journaled("failing", lambda: 1 / 0)
    assert not run.is_done("failing")


def test_corrupt_journal_is_reported(tmp_path):
    run = RunDir(tmp_path / "run", CFG)
    (run.path / "state.json").write_text("{not json")
    with pytest.raises(RuntimeError, match="state.json is not valid JSON"):
        RunDir(tmp_path / "run", CFG)


def test_two_crashed_saves_in_a_row_keep_old_checkpoint(tmp_path, monkeypatch):
    run = RunDir(tmp_path / "run", CFG)
    run.save_checkpoint("ckpt", {"version": 1})
    real_replace = os.replace

    def crash(src, dst):
        if str(dst).endswith("ckpt.pt"):
            raise OSError("simulated crash")
        return real_replace(src, dst)

    monkeypatch.setattr(rundir_mod.os, "replace", crash)
    for version in (2, 3):
        with pytest.raises(OSError):
            run.save_checkpoint("ckpt", {"version": version})
    monkeypatch.setattr(rundir_mod.os, "replace", real_replace)
    assert run.load_checkpoint("ckpt") == {"version": 1}
    run.save_checkpoint("ckpt", {"version": 4})
    assert run.load_checkpoint("ckpt") == {"version": 4}


def test_a_run_made_before_a_setting_was_added_resumes_at_the_value_of_the_earlier_code(tmp_path):
    from ppl_rl.config import ADDED_SETTINGS, load_config, to_dict
    from ppl_rl.rundir import flatten_config

    new = to_dict(load_config(["profile=smoke"]))
    old = json.loads(json.dumps(new))
    del old["eval"]["workers"], old["eval"]["test_episodes"]
    RunDir(tmp_path / "run", old)
    with pytest.raises(ConfigMismatchError, match="eval.workers"):  # without the list: a difference
        RunDir(tmp_path / "run", {**new, "eval": {**new["eval"], "workers": 1, "test_episodes": 0}})
    at_earlier = json.loads(json.dumps(new))
    at_earlier["eval"].update(workers=1, test_episodes=0)
    RunDir(tmp_path / "run", at_earlier, added_settings=ADDED_SETTINGS)  # what the earlier code computed: resumes
    with pytest.raises(ConfigMismatchError, match=r"eval.test_episodes: '<missing>' -> 50"):
        RunDir(tmp_path / "run", dict(at_earlier, eval={**at_earlier["eval"], "test_episodes": 50}),
               added_settings=ADDED_SETTINGS)
    with pytest.raises(ConfigMismatchError, match="eval.workers"):
        RunDir(tmp_path / "run", dict(at_earlier, eval={**at_earlier["eval"], "workers": 2}),
               added_settings=ADDED_SETTINGS)
    # Every added setting is a setting.
    assert set(ADDED_SETTINGS) <= set(flatten_config(new))
