"""Paired bootstrap of differences between methods, over training seeds and episodes."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from ppl_rl.study import difference_table, episode_successes, paired_bootstrap


def test_identical_methods_differ_by_exactly_zero():
    a = [np.random.default_rng(i).integers(0, 2, (5, 50)).astype(float) for i in range(3)]
    res = paired_bootstrap(a, a, n_boot=500)
    assert res["diff"] == res["low"] == res["high"] == 0.0 and res["p_gt_0"] == 0.0


def test_always_against_never_is_one():
    res = paired_bootstrap([np.ones((2, 10))], [np.zeros((2, 10))], n_boot=200)
    assert (res["diff"], res["low"], res["high"], res["p_gt_0"]) == (1.0, 1.0, 1.0, 1.0)
    assert (res["seeds"], res["episodes"]) == (1, 10)


def test_interval_covers_the_true_difference_at_the_binomial_width():
    rng = np.random.default_rng(0)
    a = [(rng.random((5, 50)) < 0.6).astype(float) for _ in range(3)]
    b = [(rng.random((5, 50)) < 0.5).astype(float) for _ in range(3)]
    res = paired_bootstrap(a, b, n_boot=2000)
    assert res["low"] < 0.1 < res["high"]
    # Two independent proportions over 750 episodes each: sd of the difference about 0.026.
    assert 0.06 < res["high"] - res["low"] < 0.16


def test_pairing_removes_the_shared_variation_of_initial_states():
    rng = np.random.default_rng(1)
    a = (rng.random((5, 50)) < 0.5).astype(float)
    b = a.copy()
    b[0, :5] = 1 - b[0, :5]  # the methods disagree on 5 of 250 episodes
    res = paired_bootstrap([a], [b], n_boot=2000)
    assert res["high"] - res["low"] < 0.04  # unpaired, it would be about 0.17


def _run(method: str, seed: int, fwt: list[list[int]], test: list[list[int]] | None = None, states=None):
    states = states or [list(range(len(fwt[0])))] * len(fwt)
    stages = [{"checkpoints": [{"successes": [0] * len(s), "seeds": st}, {"successes": s, "seeds": st}],
               "best_segment": 1, **({"test": {"successes": test[k], "seeds": st}} if test else {})}
              for k, (s, st) in enumerate(zip(fwt, states))]
    return {"method": method, "config": {"seed": seed}, "lifelong": {"open": {}},
            "skills": {"pretrain": ["p"], "lifelong": [f"s{k}" for k in range(len(fwt))]},
            "pretrain": {"per_skill": {"p": {"successes": [1, 0], "seeds": [7, 8]}}},
            "stages": [{}, *stages]}


def test_table_reads_the_kept_checkpoints_and_refuses_other_initial_states():
    ppl = _run("ppl", 0, [[1, 1, 0, 1]], test=[[1, 0, 0, 1]])
    lora = _run("lora", 0, [[0, 1, 0, 0]], test=[[0, 0, 0, 1]])
    succ, seeds = episode_successes(ppl, "fwt")
    assert succ.tolist() == [[1, 1, 0, 1]] and seeds == [[0, 1, 2, 3]]
    table = difference_table([ppl, lora], n_boot=200)
    assert "| ppl - lora | fwt | 1 | 4 | +0.500 |" in table
    assert "| ppl - lora | fwt_test | 1 | 4 | +0.250 |" in table
    other = copy.deepcopy(lora)
    other["stages"][1]["checkpoints"][1]["seeds"] = [9, 9, 9, 9]
    assert "| fwt |" not in difference_table([ppl, other], n_boot=200)
    with pytest.raises(ValueError, match="unknown quantity"):
        episode_successes(ppl, "bwt")


def test_auc_and_final_success_read_each_skill_after_every_later_stage():
    # Two lifelong skills s0, s1 and one pre-training skill p, 2 episodes each, scoped checkpoints.
    def run(method, kept, later_s0, final_p):
        r = _run(method, 0, kept, states=[[5, 6], [5, 6]])
        for k, st in enumerate(r["stages"][1:]):
            st["skills"] = [f"s{k}"]
            for c in st["checkpoints"]:
                c["mode"] = "scoped"
        ev = lambda s: {"successes": s, "seeds": [5, 6]}  # noqa: E731
        per_stage = [{"p": ev([1, 1])}, {"p": ev(final_p), "s0": ev(later_s0)}]
        r["lifelong"] = {"open": {}, "scoped": {"per_stage": per_stage}}
        return r

    a = run("ppl", [[1, 1], [1, 0]], later_s0=[1, 0], final_p=[1, 1])
    b = run("er", [[1, 1], [0, 0]], later_s0=[0, 0], final_p=[0, 1])
    auc, seeds = episode_successes(a, "auc")
    # s0: the mean of its kept checkpoint and its evaluation after s1; s1: its kept checkpoint.
    assert auc.tolist() == [[1.0, 0.5], [1.0, 0.0]] and seeds == [[5, 6], [5, 6]]
    final, _ = episode_successes(a, "final")
    assert final.tolist() == [[1, 1], [1, 0], [1, 0]]  # p and s0 after the last stage, then s1
    table = difference_table([a, b], n_boot=200)
    assert "| ppl - er | auc | 1 | 2 | +0.375 |" in table
    assert "| ppl - er | final | 1 | 2 | +0.500 |" in table
    b["lifelong"]["scoped"]["per_stage"][1]["s0"]["seeds"] = [7, 8]
    with pytest.raises(ValueError, match="different states"):
        episode_successes(b, "auc")


def test_a_labelled_variant_is_compared_with_its_method_row():
    from ppl_rl.study import variant_comparisons

    ppl = _run("ppl", 0, [[1, 1, 0, 1]], test=[[1, 0, 0, 1]])
    small = {**_run("ppl", 0, [[0, 1, 0, 0]], test=[[1, 0, 0, 0]]), "label": "ppl (m_pre=5)"}
    odd = {**_run("lora", 0, [[0, 0, 0, 0]]), "label": "lora (rank 2)"}  # its method has no plain row
    assert [c[:2] for c in variant_comparisons([ppl, small, odd])] == [("ppl", "ppl (m_pre=5)")]
    table = difference_table([ppl, small, odd], n_boot=200)
    assert "| ppl - ppl (m_pre=5) | fwt | 1 | 4 | +0.500 |" in table
    assert "| ppl - ppl (m_pre=5) | fwt_test | 1 | 4 | +0.250 |" in table
    assert "| ppl - ppl (m_pre=5) | pretrain | 1 | 2 | +0.000 |" in table
    assert "lora (rank 2)" not in table
    assert difference_table([ppl, small], comparisons=[], n_boot=200) == ""


def test_the_prompt_weight_figure_pairs_both_queries_at_one_seed(tmp_path):
    from ppl_rl.study import prompt_weight_files

    def run(method, seed, label=None, has_file=True):
        folder = tmp_path / f"{label or method}_{seed}"
        folder.mkdir()
        if has_file:
            (folder / "prompt_weights.json").write_text("{}")
        return {"method": method, "config": {"seed": seed, "run_dir": str(folder)}, **({"label": label} if label else {})}

    runs = [run("ppl", 0), run("ppl", 1), run("ppl_text", 1), run("ppl", 2, label="ppl (m_pre=5)")]
    files = prompt_weight_files(runs, tmp_path / "report")
    assert files == {"ppl": tmp_path / "ppl_1" / "prompt_weights.json",
                     "ppl_text": tmp_path / "ppl_text_1" / "prompt_weights.json"}
    # A variant stands in only for a method without plain rows; a run without the file is skipped.
    files = prompt_weight_files([run("ppl", 3, label="v"), run("ppl_text", 4, has_file=False)], tmp_path / "r")
    assert files == {"ppl": tmp_path / "v_3" / "prompt_weights.json"}


def _lighting_file(successes: dict[str, dict[str, list[int]]]) -> dict:
    """A lighting file as ``recipes/eval_lighting.py`` writes it: ``{lighting: {skill: successes}}``."""
    lights = list(successes)
    return {"method": "ppl", "lightings": lights, "upto_stage": 0, "episodes": 4,
            "results": {"scoped": {li: {sk: {"successes": s, "success_rate": sum(s) / len(s), "seeds": list(range(len(s)))}
                                        for sk, s in by_skill.items()} for li, by_skill in successes.items()}}}


def test_lighting_table_gives_means_and_differences_from_the_training_light():
    from ppl_rl.study import lighting_table

    flat = _lighting_file({"warm": {"a": [1, 0, 1, 1], "b": [0, 0, 1, 0]}, "dark": {"a": [1, 0, 1, 1], "b": [0, 0, 1, 0]}})
    hurt = _lighting_file({"warm": {"a": [1, 1, 1, 1], "b": [1, 1, 1, 1]}, "dark": {"a": [0, 0, 0, 0], "b": [0, 0, 0, 0]}})
    table = lighting_table({"state policy": [flat, flat], "flow policy": [hurt]}, n_boot=200)
    lines = table.splitlines()
    assert lines[0] == "| policy | seeds | L1 warm | static dark |"
    assert lines[2] == "| state policy | 2 | 0.50 ± 0.00 | 0.50 ± 0.00 |"
    assert lines[3] == "| flow policy | 1 | 1.00 | 0.00 |"
    assert "| state policy | 2 | 4 | +0.000 [+0.000, +0.000] |" in lines
    assert "| flow policy | 1 | 4 | -1.000 [-1.000, -1.000] |" in lines


def test_lighting_table_refuses_files_of_other_lightings_or_initial_states():
    from ppl_rl.study import lighting_table

    warm_dark = _lighting_file({"warm": {"a": [1, 0]}, "dark": {"a": [1, 1]}})
    warm_cold = _lighting_file({"warm": {"a": [1, 0]}, "cold": {"a": [1, 1]}})
    with pytest.raises(ValueError, match="row 'p' has lightings"):
        lighting_table({"p": [warm_dark, warm_cold]}, n_boot=10)
    with pytest.raises(ValueError, match="reference lighting 'warm->cold'"):
        lighting_table({"p": [warm_dark]}, reference="warm->cold", n_boot=10)
    moved = copy.deepcopy(warm_dark)
    moved["results"]["scoped"]["dark"]["a"]["seeds"] = [5, 6]
    with pytest.raises(ValueError, match="other initial states"):
        lighting_table({"p": [moved]}, n_boot=10)
    longer = _lighting_file({"warm": {"a": [1, 0, 1]}, "dark": {"a": [1, 1, 0]}})
    with pytest.raises(ValueError, match="mixes files of other skills or episode counts"):
        lighting_table({"p": [warm_dark, longer]}, n_boot=10)
