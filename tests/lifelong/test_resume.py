"""A run killed (SIGKILL) anywhere resumes to the very results of an uninterrupted one.

On the fast configuration (``conftest.FAST``), where success rates are neither all 0 nor all 1
and the kept FWT checkpoint is not always the first, so a wrong resume shows: the run is made
as a subprocess, killed right after a chosen journal step (deterministic kill points: the step is
done, its phase is not), and resumed by running the same command again (a subprocess when it
is killed again, else in this process, as the uninterrupted run). The resumed
``results.json`` must equal the uninterrupted one in everything but wall times and the folder:
every FWT checkpoint with its fingerprint, the action digests, the per-episode successes and
action digests, the success matrices. What was done before a kill must not be done again: its
journal entries (which record their own training wall time) are unchanged after the resume.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from ppl_rl.config import load_config
from ppl_rl.lifelong.loop import LifelongExperiment

pytestmark = pytest.mark.slow


def _killed_and_resumed(fast, method: str, kill_after: list[str]) -> tuple[dict, list[dict], Path]:
    """Runs ``method`` as a subprocess killed after each step of ``kill_after`` in turn (each time
    by the same command, which resumes the previous kill), then resumes it to its end; returns the
    results, the journal as each kill left it, and the run folder."""
    run_dir = fast.root / f"{method}_killed_{'_'.join(s.replace('/', '-') for s in kill_after)}"
    args = fast.args(method, run_dir)
    at_kill = [fast.run_until_killed(args, run_dir, after=step, timeout=1800) for step in kill_after]
    # The last resume in this process (what the recipe's main does): a subprocess start less.
    LifelongExperiment(load_config(args), progress=False).run_all()
    return json.loads((run_dir / "results.json").read_text()), at_kill, run_dir


def _check_resumed(fast, resumed: dict, uninterrupted: dict, at_kill: list[dict], run_dir: Path) -> None:
    a, b = fast.comparable(resumed), fast.comparable(uninterrupted)
    for key in sorted(set(a) | set(b)):  # one key at a time: a readable failure
        assert a.get(key) == b.get(key), key
    # Post-resume FWT checkpoints (with fingerprints) and kept segments: the part of a lifelong
    # stage trained after a kill shows here even when its checkpoint is not the kept one.
    for got, want in zip(resumed["stages"], uninterrupted["stages"], strict=True):
        assert [c["fingerprint"] for c in got.get("checkpoints", [])] == [
            c["fingerprint"] for c in want.get("checkpoints", [])]
        assert got.get("best_segment") == want.get("best_segment")
    # Nothing done before a kill was done again (a step redone rewrites its entry: other wall times).
    done = fast.journal(run_dir)
    for before in at_kill:
        for step, entry in before.items():
            assert done[step] == entry, f"{step} was recomputed after the kill"


def test_fast_config_is_informative(fast):
    # What makes the resume and retention tests able to fail: successes neither all 0 nor all 1
    # (pre-training and FWT checkpoints), and a kept FWT checkpoint that is not always the first.
    runs = {m: fast.run(m)[1] for m in ("lora", "er", "ppl")}
    for method in ("lora", "ppl"):
        pre = [ok for e in runs[method]["pretrain"]["per_skill"].values() for ok in e["successes"]]
        assert any(pre) and not all(pre), (method, pre)
    fwt = [ok for r in runs.values() for st in r["stages"][1:] for c in st["checkpoints"] for ok in c["successes"]]
    assert any(fwt) and not all(fwt), fwt
    best = [st["best_segment"] for r in runs.values() for st in r["stages"][1:]]
    assert any(b != 0 for b in best), best


def test_lora_killed_in_pretraining_then_in_a_stage_resumes_identically(fast):
    _, uninterrupted = fast.run("lora")
    resumed, at_kill, run_dir = _killed_and_resumed(fast, "lora", ["pretrain/seg0", "stage1/seg0"])
    _check_resumed(fast, resumed, uninterrupted, at_kill, run_dir)


def test_er_killed_in_a_stage_with_replay_resumes_identically(fast):
    # Stage 2 replays the pre-training skills and stage 1's: the resumed run rebuilds the
    # buffers and the replay sampler's state.
    _, uninterrupted = fast.run("er")
    resumed, at_kill, run_dir = _killed_and_resumed(fast, "er", ["stage2/seg0"])
    _check_resumed(fast, resumed, uninterrupted, at_kill, run_dir)


def test_ppl_killed_in_a_stage_resumes_identically(fast):
    _, uninterrupted = fast.run("ppl")
    resumed, at_kill, run_dir = _killed_and_resumed(fast, "ppl", ["stage1/seg0"])
    _check_resumed(fast, resumed, uninterrupted, at_kill, run_dir)
    assert json.loads((run_dir / "prompt_weights.json").read_text()) == json.loads(
        (fast.root / "ppl" / "prompt_weights.json").read_text())


def _stopped_after(src: Path, dst: Path, done: list[str], later_phases: tuple[str, ...]) -> None:
    """Leaves in ``dst`` the finished run ``src`` as a kill right after the journal steps ``done``
    leaves it: those steps only, no checkpoint of ``later_phases``, no outputs."""
    import shutil

    shutil.copytree(src, dst)
    config = json.loads((dst / "config.json").read_text())
    (dst / "config.json").write_text(json.dumps(dict(config, run_dir=str(dst))))
    state = json.loads((dst / "state.json").read_text())
    assert set(done) <= set(state["done"])
    state["done"] = {k: v for k, v in state["done"].items() if k in done}
    (dst / "state.json").write_text(json.dumps(state))
    for ck in (dst / "checkpoints").iterdir():
        if ck.name.startswith(tuple(f"{p}_" for p in later_phases)):
            ck.unlink()
    for out in [*dst.glob("*.png"), *dst.glob("results.*")]:
        out.unlink()


def test_er_stopped_between_two_stages_resumes_identically(fast):
    # A kill right after stage1/train (emulated exactly from the uninterrupted run's folder, as
    # test_loop's kill between a final checkpoint and its done mark): stage 2 has not started, and
    # its replay buffers (used in stage 1 too) must sample as in the uninterrupted run.
    src, uninterrupted = fast.run("er")
    dst = fast.root / "er_stopped_after_stage1"
    segments = [f"stage1/seg{k}" for k in range(fast.config("er").eval.checkpoints_per_stage)]
    _stopped_after(src, dst, ["demos", "pretrain/eval", "pretrain/train", *segments, "stage1/train"],
                   later_phases=("stage2",))
    resumed = LifelongExperiment(load_config(fast.args("er", dst)), progress=False).run_all()
    a, b = fast.comparable(resumed), fast.comparable(uninterrupted)
    for key in sorted(set(a) | set(b)):
        assert a.get(key) == b.get(key), key
