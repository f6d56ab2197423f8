"""results.json: builder, schema validation, atomic write, markdown table."""

from __future__ import annotations

import copy
import json

import pytest

import ppl_rl.rundir as rundir_mod
from ppl_rl.evaluation import EvalResult, wilson_interval
from ppl_rl.results import (
    RESULTS_SCHEMA,
    RESULTS_SCHEMA_VERSION,
    build_results,
    load_results,
    results_to_markdown,
    validate_results,
    write_results,
)

jsonschema = pytest.importorskip("jsonschema")


def er(rate: float, n: int = 10) -> EvalResult:
    k = round(rate * n)
    lo, hi = wilson_interval(k, n)
    return EvalResult(k / n, lo, hi, n, [True] * k + [False] * (n - k), [5] * n, list(range(n)), 0.5)


def make(method="ppl", mode="scoped", n_stages=3):
    # Stage evals reproduce the hand-made matrix of tests/lifelong/test_metrics.py:
    #   R = [[0.8, -, -], [0.6, 0.9, 0.1], [0.4, 0.5, 0.7]]
    stage_evals = [
        {"a": er(0.8), "p1": er(1.0)},
        {"a": er(0.6), "b": er(0.9), "c": er(0.1)},
        {"a": er(0.4), "b": er(0.5), "c": er(0.7)},
    ][:n_stages]
    return build_results(
        method=method,
        config={"seed": 0, "lr": 1e-3},
        suite="tabletop",
        pretrain_skills=["p1", "p2"],
        lifelong_skills=["a", "b", "c"],
        eval_settings={"n_episodes": 10, "seed": 0, "max_steps": None},
        pretrain_eval={"p1": er(1.0), "p2": er(0.5)},
        stage_evals=stage_evals,
        stage_wall_times=[1.0, 2.0, 3.0][:n_stages],
        stage_trainable_params=[640, 640, 640][:n_stages],
        text_encoder={"encoder": "tiny-clip", "dim": 32},
        mode=mode,
    )


def test_schema_is_valid_json_schema():
    jsonschema.Draft202012Validator.check_schema(RESULTS_SCHEMA)


def test_build_computes_matrix_and_metrics():
    r = make()
    assert r["schema_version"] == RESULTS_SCHEMA_VERSION
    assert r["success_matrix"]["rows"] == ["a", "b", "c"]
    assert r["success_matrix"]["matrix"] == [[0.8, None, None], [0.6, 0.9, 0.1], [0.4, 0.5, 0.7]]
    # Values worked out in tests/lifelong/test_metrics.py.
    assert r["fwt"]["mean"] == pytest.approx(0.8)
    assert r["bwt"]["per_stage"] == pytest.approx({"b": -0.2, "c": -0.4})
    assert r["bwt"]["mean"] == pytest.approx(-0.3)
    assert r["nbt"]["mean"] == pytest.approx(0.35)
    assert r["nbt"]["per_skill"]["c"] is None  # undefined -> null, not NaN
    assert r["auc"]["mean"] == pytest.approx(2 / 3)
    assert r["pretrain"]["mean"] == pytest.approx(0.75)
    assert r["stages"][0]["eval"]["p1"]["success_rate"] == 1.0
    assert r["stages"][2]["trainable_params"] == 640
    validate_results(r)
    json.dumps(r, allow_nan=False)


def test_single_stage_and_no_stage():
    one = make(n_stages=1)
    assert one["bwt"]["mean"] is None and one["fwt"]["mean"] == pytest.approx(0.8)
    validate_results(one)
    mtl = make(method="dit_mtl", mode=None, n_stages=0)
    assert mtl["success_matrix"] is None and mtl["fwt"] is None
    validate_results(mtl)


def test_build_rejects_bad_input():
    with pytest.raises(ValueError, match="lacks its own skill"):
        build_results("x", {}, "s", [], ["a"], {"n_episodes": 1, "seed": 0}, stage_evals=[{"b": er(1.0)}])
    with pytest.raises(ValueError, match=r"stage 2 'b', skill 'a'"):
        build_results("x", {}, "s", [], ["a", "b"], {"n_episodes": 1, "seed": 0},
                      stage_evals=[{"a": er(1.0)}, {"b": er(1.0)}])
    with pytest.raises(ValueError, match="mode"):
        build_results("x", {}, "s", [], [], {"n_episodes": 1, "seed": 0}, mode="closed")
    with pytest.raises(ValueError, match="stage_wall_times"):
        build_results("x", {}, "s", [], ["a"], {"n_episodes": 1, "seed": 0},
                      stage_evals=[{"a": er(1.0)}], stage_wall_times=[1.0, 2.0])


@pytest.mark.parametrize(
    "mutate, where",
    [
        (lambda r: r.__setitem__("schema_version", 2), "schema_version"),
        (lambda r: r["stages"][1]["eval"]["a"].__setitem__("success_rate", 1.5), "stages/1/eval/a/success_rate"),
        (lambda r: r.pop("method"), "'method' is a required property"),
        (lambda r: r.__setitem__("mode", "closed"), "mode"),
        (lambda r: r["success_matrix"]["matrix"][0].__setitem__(0, "x"), "success_matrix"),
    ],
)
def test_validation_errors_name_the_entry(mutate, where):
    r = copy.deepcopy(make())
    mutate(r)
    with pytest.raises(ValueError, match=where):
        validate_results(r)


def test_write_is_atomic_refuses_overwrite_and_round_trips(tmp_path, monkeypatch):
    r = make()
    path = write_results(tmp_path / "results.json", r)
    assert load_results(path) == r
    with pytest.raises(FileExistsError, match="overwrite=True"):
        write_results(path, make(method="other"))
    # A crash before the rename leaves the old file intact.
    monkeypatch.setattr(rundir_mod.os, "replace", lambda *a: (_ for _ in ()).throw(OSError("crash")))
    with pytest.raises(OSError):
        write_results(path, make(method="other"), overwrite=True)
    monkeypatch.undo()
    assert load_results(path)["method"] == "ppl"
    write_results(path, make(method="other"), overwrite=True)
    assert load_results(path)["method"] == "other"


def test_load_rejects_invalid_file(tmp_path):
    bad = make()
    bad["eval"]["n_episodes"] = 0
    (tmp_path / "r.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match=r"r\.json.*eval/n_episodes"):
        load_results(tmp_path / "r.json")
    assert load_results(tmp_path / "r.json", validate=False)["eval"]["n_episodes"] == 0


def test_markdown_table():
    md = results_to_markdown([make(), make(method="dit_mtl", mode=None, n_stages=0)])
    lines = md.strip().splitlines()
    assert lines[0] == "| method | pretrain avg | FWT a | FWT b | FWT c | FWT avg | BWT | NBT | AUC |"
    assert lines[2] == "| ppl (scoped) | 0.75 | 0.80 | 0.90 | 0.70 | 0.80 | -0.30 | 0.35 | 0.67 |"
    assert lines[3] == "| dit_mtl | 0.75 | – | – | – | – | – | – | – |"
    with pytest.raises(ValueError):
        results_to_markdown([])
