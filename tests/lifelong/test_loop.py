"""End-to-end runs of the smoke profile: PPL and a baseline, scoped BWT, resume after a kill between a
phase's final checkpoint and its done mark (kills mid-phase: test_resume.py, on the fast configuration)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
from conftest import SMOKE_PPL

from ppl_rl.config import ConfigError, load_config
from ppl_rl.envs.sim import STATE_DIM
from ppl_rl.lifelong.loop import LifelongExperiment
from ppl_rl.results import load_results, validate_results

ROOT = Path(__file__).resolve().parents[2]
SMOKE = ["profile=smoke", "eval.episodes=2"]

pytestmark = pytest.mark.slow


def _run(cfg, stop_after: str | None = None) -> dict:
    return LifelongExperiment(cfg, progress=False).run_all(stop_after=stop_after)


def _comparable(results: dict) -> dict:
    """Results without what legitimately differs between two runs: wall times and the folder."""

    def strip(obj):
        if isinstance(obj, dict):
            return {k: strip(v) for k, v in obj.items()
                    if k not in ("wall_time_s", "train_s", "run_dir", "videos")}
        if isinstance(obj, list):
            return [strip(v) for v in obj]
        return obj

    return strip(results)


@pytest.fixture(scope="module")
def workdir(smoke_ppl) -> Path:
    """The folder of the session's smoke PPL run (``<workdir>/ppl``, ``conftest.smoke_ppl``)."""
    assert SMOKE_PPL == [*SMOKE, "method=ppl"] and smoke_ppl[0].name == "ppl"
    return smoke_ppl[0].parent


@pytest.fixture(scope="module")
def ppl_results(smoke_ppl) -> dict:
    """The results ``run_all`` returned for it."""
    return smoke_ppl[1]


def test_ppl_smoke_results_follow_schema(ppl_results, workdir):
    validate_results(ppl_results)
    on_disk = load_results(workdir / "ppl" / "results.json")
    assert _comparable(on_disk) == _comparable(json.loads(json.dumps(ppl_results)))
    assert (workdir / "ppl" / "results.md").read_text().count("|") > 4
    assert set(ppl_results["lifelong"]) == {"scoped", "open"}
    assert (workdir / "ppl" / "success_matrix_scoped.png").stat().st_size > 1000
    weights = json.loads((workdir / "ppl" / "prompt_weights.json").read_text())
    m_total = ppl_results["structure"]["components"]
    assert set(weights) == set(ppl_results["skills"]["pretrain"] + ppl_results["skills"]["lifelong"])
    assert all(len(w[0]) == m_total for w in weights.values())
    assert (workdir / "ppl" / "prompt_weights.png").stat().st_size > 1000
    n_life = len(ppl_results["skills"]["lifelong"])
    assert len(ppl_results["stages"]) == 1 + n_life


def test_ppl_scoped_bwt_is_exactly_zero(ppl_results):
    scoped = ppl_results["lifelong"]["scoped"]
    # Exactly, not approximately: old skills run on the very components and weights they had.
    assert scoped["bwt"]["mean"] == 0.0
    assert all(v == 0.0 for v in scoped["bwt"]["per_stage"].values() if v is not None)
    assert scoped["bwt_pretrain"] == 0.0


def test_ppl_lifelong_trains_only_new_components(ppl_results):
    stages = ppl_results["stages"]
    m_new, prompt = 2, load_config(SMOKE).prompt  # smoke profile: m_new = 2
    # Prompt, key and attention vector, the state map over the tabletop's state (prompt.state_map)
    # and the rank-r factors of the four self-attention projections of every layer (prompt.delta_rank).
    n_layers = load_config(SMOKE).policy.n_layers
    per_component = (2 * prompt.query_dim + n_layers * prompt.prompt_length * 64 + STATE_DIM**2
                     + n_layers * 4 * 2 * prompt.delta_rank * 64)
    assert prompt.m_new == m_new
    for stage in stages[1:]:
        assert stage["trainable_parameters"] == m_new * per_component
    assert stages[0]["trainable_parameters"] > 10 * stages[1]["trainable_parameters"]


def test_baseline_smoke_end_to_end(smoke_lora):
    run_dir, results = smoke_lora  # made by LifelongExperiment.run_all: conftest.SMOKE_LORA
    validate_results(results)
    assert list((run_dir / "videos" / "pretrain" / "open").glob("*.mp4"))
    for png in ("learning_curves.png", "transfer_bars.png", "success_matrix_open.png"):
        assert (run_dir / png).stat().st_size > 1000
    assert results["method"] == "lora"
    assert set(results["lifelong"]) == {"open"}
    # Task-specific adapters leave earlier skills untouched as well.
    assert results["lifelong"]["open"]["bwt"]["mean"] == 0.0
    _check_digests(results, "open", expect_equal=True)


def _folder_snapshot(run_dir: Path) -> dict[str, tuple[int, bytes]]:
    """Every file of ``run_dir``: modification time (ns) and contents."""
    return {str(p.relative_to(run_dir)): (p.stat().st_mtime_ns, p.read_bytes())
            for p in sorted(run_dir.rglob("*")) if p.is_file()}


def test_finished_run_is_returned_not_recomputed(ppl_results, workdir):
    cfg = load_config([*SMOKE, "method=ppl", f"run_dir={workdir / 'ppl'}"])
    before = _folder_snapshot(workdir / "ppl")
    again = _run(cfg)
    # Nothing was recomputed: no journal entry, checkpoint or output was written again.
    assert _folder_snapshot(workdir / "ppl") == before
    assert _comparable(again) == _comparable(json.loads(json.dumps(ppl_results)))


def test_run_folder_of_another_config_is_refused(ppl_results, workdir):
    from ppl_rl.rundir import ConfigMismatchError

    cfg = load_config([*SMOKE, "method=ppl", "train.lifelong_steps=7", f"run_dir={workdir / 'ppl'}"])
    with pytest.raises(ConfigMismatchError, match="lifelong_steps"):
        LifelongExperiment(cfg, progress=False)


def test_pretraining_copied_from_another_run(ppl_results, workdir):
    # A lifelong-only setting may differ; the copied pre-training acts exactly as the original.
    cfg = load_config([*SMOKE, "method=ppl", "train.lr_lifelong=5e-3", f"pretrain_from={workdir / 'ppl'}",
                       f"run_dir={workdir / 'ppl_copy'}"])
    copied = _run(cfg, stop_after="pretrain")
    assert copied["stages"][0]["copied_from"] == str(workdir / "ppl")
    assert copied["stages"][0]["train_s"] == ppl_results["stages"][0]["train_s"]
    for skill, entry in copied["pretrain"]["per_skill"].items():
        original = ppl_results["pretrain"]["per_skill"][skill]
        assert entry["action_digest"] == original["action_digest"]
        assert entry["successes"] == original["successes"]
        assert entry["reused_from"] == f"{workdir / 'ppl'}:pretrain"  # same method: same policy


def test_an_adopted_evaluation_that_this_code_does_not_reproduce_is_made_again(ppl_results, workdir):
    # The source's pre-training evaluation as another version of the package, whose arithmetic
    # differs in the last bits, would have left it: same tensors (fingerprint), other action digests.
    import shutil

    source = workdir / "ppl_other_code"
    shutil.copytree(workdir / "ppl", source)
    state = json.loads((source / "state.json").read_text())
    for entry in state["done"]["pretrain/eval"]["payload"].values():
        entry["action_digest"] = "0" * 64
    (source / "state.json").write_text(json.dumps(state))
    cfg = load_config([*SMOKE, "method=ppl", f"pretrain_from={source}", f"run_dir={workdir / 'ppl_adopt'}"])
    copied = _run(cfg, stop_after="pretrain")
    for skill, entry in copied["pretrain"]["per_skill"].items():
        original = ppl_results["pretrain"]["per_skill"][skill]
        assert "reused_from" not in entry, skill  # evaluated again, not taken over
        assert entry["action_digest"] == original["action_digest"]
        assert entry["action_digests"] == original["action_digests"]


@pytest.mark.parametrize(("override", "key"), [("seed=1", "seed"), ("method=ppl_text", "pretraining"),
                                                ("train.pretrain_steps=41", "train.pretrain_steps")])
def test_pretraining_of_another_kind_is_not_copied(ppl_results, workdir, override, key):
    cfg = load_config([*SMOKE, "method=ppl", override, f"pretrain_from={workdir / 'ppl'}",
                       f"run_dir={workdir / ('refused_' + key)}"])
    with pytest.raises(ValueError, match=f"pre-trains differently(.|\n)*{key}"):
        _run(cfg, stop_after="pretrain")
    cfg = load_config([*SMOKE, f"pretrain_from={workdir / 'nowhere'}", f"run_dir={workdir / 'refused_missing'}"])
    with pytest.raises(ConfigError, match="pretrain_from=.*nowhere: no run folder there"):
        _run(cfg, stop_after="pretrain")


def _journal_up_to(run_dir: Path, phase: str) -> None:
    """Leaves ``run_dir`` as a kill right after ``checkpoints/<phase>_final.pt`` was saved does:
    the journal up to the phase's last segment, no later checkpoint, no outputs."""
    n_segments = load_config(SMOKE).eval.checkpoints_per_stage
    keep = {"demos", *[f"pretrain/seg{j}" for j in range(n_segments)]}
    if phase != "pretrain":
        keep |= {"pretrain/train", "pretrain/eval", *[f"{phase}/seg{j}" for j in range(n_segments)]}
    state_file = run_dir / "state.json"
    state = json.loads(state_file.read_text())
    assert f"{phase}/train" in state["done"] and keep <= set(state["done"])
    state["done"] = {k: v for k, v in state["done"].items() if k in keep}
    state_file.write_text(json.dumps(state))
    later = ("stage",) if phase == "pretrain" else tuple(f"stage{k}_" for k in range(int(phase[5:]) + 1, 10))
    for ck in (run_dir / "checkpoints").iterdir():
        if ck.name.startswith(later):
            ck.unlink()
    assert (run_dir / "checkpoints" / f"{phase}_final.pt").exists()
    for out in {*run_dir.glob("*.png"), *run_dir.glob("results.*"), *run_dir.glob("prompt_weights.*")}:
        out.unlink()


@pytest.mark.parametrize("phase", ["pretrain", "stage1"])
def test_kill_between_final_checkpoint_and_done_mark_resumes(ppl_results, workdir, phase):
    # The final checkpoint is saved before the phase's done mark: a kill between the two must
    # resume (the phase is finished again, running no step) to the uninterrupted results.
    run_dir = workdir / f"ppl_final_{phase}"
    shutil.copytree(workdir / "ppl", run_dir)
    config = json.loads((run_dir / "config.json").read_text())
    (run_dir / "config.json").write_text(json.dumps(dict(config, run_dir=str(run_dir))))
    _journal_up_to(run_dir, phase)
    resumed = _run(load_config([*SMOKE, "method=ppl", f"run_dir={run_dir}"]))
    for key in ("pretrain", "stages", "lifelong", "structure"):
        assert _comparable(resumed)[key] == _comparable(json.loads(json.dumps(ppl_results)))[key], key
    assert json.loads((run_dir / "prompt_weights.json").read_text()) == json.loads(
        (workdir / "ppl" / "prompt_weights.json").read_text())


def test_corrupt_checkpoint_is_named_and_results_kept(ppl_results, workdir):
    from ppl_rl.rundir import CheckpointError

    run_dir = workdir / "ppl"
    ck = next(run_dir.rglob("stage1_final*.pt"))
    original = ck.read_bytes()
    data = bytearray(original)
    data[len(data) // 2] ^= 0xFF
    ck.write_bytes(bytes(data))
    (run_dir / "results.json").rename(run_dir / "results.keep.json")
    try:
        cfg = load_config([*SMOKE, "method=ppl", f"run_dir={run_dir}"])
        with pytest.raises(CheckpointError, match="stage1_final"):
            _run(cfg)
    finally:
        (run_dir / "results.keep.json").rename(run_dir / "results.json")
        ck.write_bytes(original)
    assert load_results(run_dir / "results.json")["method"] == "ppl"


def test_unknown_names_list_the_valid_ones(workdir):
    with pytest.raises(ValueError, match="valid: .*ppl"):
        load_config(["method=nope"])
    with pytest.raises(ValueError, match="valid: smoke"):
        load_config(["profile=huge"])
    # Refused by load_config itself now (validate_config), before any experiment exists.
    with pytest.raises((KeyError, ValueError), match="grasp_banana"):
        cfg = load_config([*SMOKE, "data.lifelong_skills=[grasp_bananas]", f"run_dir={workdir / 'bad'}"])
        LifelongExperiment(cfg, progress=False)
    assert not (workdir / "bad").exists()


def _check_digests(results: dict, mode: str, expect_equal: bool) -> None:
    """Every old skill's action digest against the one it had when it was learned."""
    learned = {sk: r["action_digest"] for sk, r in results["pretrain"]["per_skill"].items()}
    same = []
    for k, stage in enumerate(results["stages"][1:]):
        for sk, r in results["lifelong"][mode]["per_stage"][k].items():
            same.append(r["action_digest"] == learned[sk])
        learned[stage["skills"][0]] = stage["action_digest"]
    assert same, "no old skill was evaluated"
    assert all(same) if expect_equal else not all(same)


def test_scoped_ppl_acts_bit_identically_on_old_skills(ppl_results):
    _check_digests(ppl_results, "scoped", expect_equal=True)
    # Bit-identical policies (same fingerprint) reuse their earlier evaluation, and say so;
    # open mode changed the old skills' prompts, so they were evaluated again.
    for stage in ppl_results["lifelong"]["scoped"]["per_stage"]:
        assert all(r["reused_from"] for r in stage.values())
    for stage in ppl_results["lifelong"]["open"]["per_stage"]:
        assert not any("reused_from" in r for r in stage.values())
    # In open mode the new components take part for old skills too: their actions change.
    _check_digests(ppl_results, "open", expect_equal=False)


def test_lighting_evaluation_of_a_finished_run(ppl_results, workdir):
    sys.path.insert(0, str(ROOT / "recipes"))
    import eval_lighting

    args = [*SMOKE, "method=ppl", f"run_dir={workdir / 'ppl'}", "lightings=[dark,warm->cold]", "episodes=1",
            "quiet=true"]
    out = eval_lighting.main(args)
    assert set(out) == {"scoped", "open"}
    learned = ppl_results["skills"]["pretrain"] + ppl_results["skills"]["lifelong"]
    assert set(out["scoped"]["dark"]) == set(learned)
    saved = json.loads((workdir / "ppl" / "lighting.json").read_text())
    assert saved["lightings"] == ["dark", "warm->cold"]
    with pytest.raises(SystemExit, match="overwrite_lighting"):
        eval_lighting.main(args)
    # The pre-trained policy, a subset of skills, one mode, another file.
    skill = ppl_results["skills"]["pretrain"][0]
    sub = eval_lighting.main([*args[:-3], "lightings=[dark]", "episodes=1", "upto_stage=0", f"skills=[{skill}]",
                              "modes=[scoped]", "out=lighting_pre.json", "quiet=true"])
    assert list(sub) == ["scoped"] and list(sub["scoped"]["dark"]) == [skill]
    assert json.loads((workdir / "ppl" / "lighting_pre.json").read_text())["upto_stage"] == 0
    with pytest.raises(SystemExit, match="not learned"):
        eval_lighting.main([*args[:-3], "lightings=[dark]", "episodes=1", "upto_stage=0",
                            f"skills=[{ppl_results['skills']['lifelong'][0]}]", "out=x.json", "quiet=true"])
    # The study report's lighting tables read such files: means, and differences from the warm light.
    eval_lighting.main([*args[:-3], "lightings=[warm,dark]", "episodes=1", "upto_stage=0", f"skills=[{skill}]",
                        "modes=[scoped]", "out=lighting_pair.json", "quiet=true"])
    import study_report

    text = study_report.main([f"out={workdir / 'report_light'}", "lighting=lighting_pair.json",
                              str(workdir / "ppl")]).read_text()
    assert "| policy | seeds | L1 warm | static dark |" in text
    assert "| ppl | 1 | 1 | " in text  # one seed, one episode per skill
    with pytest.raises(SystemExit, match="no run folder given holds that file"):
        study_report.main([f"out={workdir / 'report_light2'}", "lighting=nothing.json", str(workdir / "ppl")])


def test_study_report_from_finished_folders(ppl_results, workdir):
    sys.path.insert(0, str(ROOT / "recipes"))
    import study_report

    report = study_report.main([f"out={workdir / 'report'}", f"ppl (variant)={workdir / 'ppl'}"])
    text = report.read_text()
    assert "| ppl (variant) (scoped) | 1 |" in text and "| ppl (variant) | 1 |" in text
    assert (workdir / "report" / "prompt_weights.png").exists()
    with pytest.raises(SystemExit, match="no results.json"):
        study_report.main([f"out={workdir / 'report2'}", str(workdir / "nowhere")])
    # compare=<row>:<other>: two rows the default comparisons do not name (here the same run
    # twice, so every difference is 0), and one line naming an unknown row.
    text = study_report.main([f"out={workdir / 'report3'}", "compare=ppl (a):ppl (b)", f"ppl (a)={workdir / 'ppl'}",
                              f"ppl (b)={workdir / 'ppl'}"]).read_text()
    assert "| ppl (a) - ppl (b) | fwt | 1 | 2 | +0.000 |" in text
    with pytest.raises(SystemExit, match="no row labelled 'lora'"):
        study_report.main([f"out={workdir / 'report4'}", "compare=ppl:lora", str(workdir / "ppl")])


def test_constant_state_dimensions_take_the_scene_range(workdir, ppl_results):
    import torch

    from ppl_rl.envs import get_suite

    cfg = load_config([*SMOKE, "method=ppl", f"run_dir={workdir / 'ppl'}"])
    assert cfg.policy.state_bounds == "data_or_env"
    exp = LifelongExperiment(cfg, progress=False)
    strategy, _ = exp.restore()
    lo, hi = (torch.from_numpy(b) for b in get_suite("tabletop").state_bounds())
    norm = strategy.policy.normalizer
    # The button (last dimension) never moves in the smoke pre-training demos (grasp_cube,
    # open_drawer): it takes the scene's range, so the scene's ends map to -1 and 1...
    ends = torch.stack([lo, hi])
    assert torch.allclose(norm.normalize("state", ends)[:, -1], torch.tensor([-1.0, 1.0]), atol=1e-5)
    # ...while the gripper x, which the demos move, keeps the demos' narrower range (the scene's
    # ends then lie beyond [-1, 1]).
    assert norm.normalize("state", ends)[:, 0].abs().min() > 1.0
