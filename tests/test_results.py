"""results.json: builder, schema validation, atomic write, markdown table."""

from __future__ import annotations

import copy
import json

import pytest

import ppl_rl.fileio as fileio_mod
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


def make(method="ppl", modes=("scoped", "open"), n_stages=3, test=None):
    # FWT (best checkpoint) a=0.8, b=0.9, c=0.7; off-diagonal evaluations in "open" reproduce the
    # hand-made matrix of tests/test_metrics.py:
    #   R = [[0.8, -, -], [0.6, 0.9, -], [0.4, 0.5, 0.7]]
    # and "scoped" forgets nothing (R[i][j] = F_j).
    stages = [
        {"stage": 0, "name": "pretrain", "skills": ["p1", "p2"], "trainable_parameters": 1000, "train_s": 5.0}
    ]
    curves = {"a": [0.2, 0.8, 0.5], "b": [0.9, 0.9], "c": [0.1, 0.7]}
    best = {"a": 1, "b": 0, "c": 1}
    for k, sk in enumerate(["a", "b", "c"][:n_stages], start=1):
        stages.append(
            {
                "stage": k,
                "name": f"stage{k}",
                "skills": [sk],
                "trainable_parameters": 640,
                "train_s": 1.0,
                "best_segment": best[sk],
                "checkpoints": [er(v) for v in curves[sk]],
                **({"test": {**er(test[sk]).to_dict(), "eval_seed": 7}} if test else {}),
            }
        )
    open_evals = [
        {"p1": er(1.0), "p2": er(0.5)},
        {"p1": er(0.9), "p2": er(0.5), "a": er(0.6)},
        {"p1": er(0.8), "p2": er(0.3), "a": er(0.4), "b": er(0.5)},
    ]
    scoped_evals = [
        {"p1": er(1.0), "p2": er(0.5)},
        {"p1": er(1.0), "p2": er(0.5), "a": er(0.8)},
        {"p1": er(1.0), "p2": er(0.5), "a": er(0.8), "b": er(0.9)},
    ]
    all_modes = {"open": open_evals, "scoped": scoped_evals}
    stage_evals = [{m: all_modes[m][k] for m in modes} for k in range(n_stages)] if modes else []
    return build_results(
        method=method,
        config={"seed": 0, "lr": 1e-3},
        suite="tabletop",
        pretrain_skills=["p1", "p2"],
        lifelong_skills=["a", "b", "c"],
        eval_settings={"episodes": 10, "seed": 0, "checkpoints_per_stage": 2},
        pretrain_eval={"p1": er(1.0), "p2": er(0.5)},
        stages=stages if modes else stages[:1],
        stage_evals=stage_evals,
        text_encoder={"encoder": "tiny-clip", "dim": 32},
        structure={"components": 35},
        wall_time_s=12.0,
    )


def test_schema_is_valid_json_schema():
    jsonschema.Draft202012Validator.check_schema(RESULTS_SCHEMA)


def test_build_computes_matrix_and_metrics():
    r = make()
    assert r["schema_version"] == RESULTS_SCHEMA_VERSION
    op = r["lifelong"]["open"]
    assert op["success_matrix"]["skills"] == ["a", "b", "c"]
    assert op["success_matrix"]["matrix"] == [[0.8, None, None], [0.6, 0.9, None], [0.4, 0.5, 0.7]]
    # Values worked out in tests/test_metrics.py.
    assert op["fwt"]["mean"] == pytest.approx(0.8)
    assert op["bwt"]["per_stage"] == pytest.approx({"b": -0.2, "c": -0.4})
    assert op["bwt"]["mean"] == pytest.approx(-0.3)
    assert op["nbt"]["mean"] == pytest.approx(0.35)
    assert op["nbt"]["per_skill"]["c"] is None  # undefined -> null, not NaN
    assert op["auc"]["mean"] == pytest.approx(2 / 3)
    # Pre-training skills: p1 1.0 -> 1.0, 0.9, 0.8 (diffs 0, -0.1, -0.2); p2 0.5 -> 0.5, 0.5, 0.3
    # (0, 0, -0.2): mean = -0.5 / 6
    assert op["bwt_pretrain"] == pytest.approx(-0.5 / 6)
    assert op["full_matrix"]["rows"] == ["pretrain", "after a", "after b", "after c"]
    assert op["full_matrix"]["cols"] == ["p1", "p2", "a", "b", "c"]
    assert op["full_matrix"]["values"][2] == [0.9, 0.5, 0.6, 0.9, None]
    sc = r["lifelong"]["scoped"]
    assert sc["bwt"]["mean"] == 0.0 and sc["nbt"]["mean"] == 0.0 and sc["bwt_pretrain"] == 0.0
    assert r["pretrain"]["mean"] == pytest.approx(0.75)
    assert r["stages"][1]["checkpoints"][1]["success_rate"] == 0.8
    validate_results(r)
    json.dumps(r, allow_nan=False)


def test_fwt_on_test_episodes():
    # The kept checkpoints scored on other episodes than those that chose them.
    r = make(test={"a": 0.6, "b": 0.9, "c": 0.3})
    assert r["fwt_test"]["per_skill"] == {"a": 0.6, "b": 0.9, "c": 0.3}
    assert r["fwt_test"]["mean"] == pytest.approx(0.6) and r["fwt_test"]["seed"] == 7
    assert r["lifelong"]["open"]["fwt"]["mean"] == pytest.approx(0.8)  # the paper's FWT, unchanged
    assert "| 0.60 |" in results_to_markdown([r])
    assert "fwt_test" not in make()


def test_single_stage_and_no_stage():
    one = make(n_stages=1, modes=("open",))
    assert one["lifelong"]["open"]["bwt"]["mean"] is None
    assert one["lifelong"]["open"]["fwt"]["mean"] == pytest.approx(0.8)
    validate_results(one)
    mtl = make(method="multitask", modes=())
    assert mtl["lifelong"] == {}
    validate_results(mtl)


def test_build_rejects_bad_input():
    base = {
        "method": "x",
        "config": {},
        "suite": "s",
        "pretrain_skills": ["p"],
        "lifelong_skills": ["a"],
        "eval_settings": {"episodes": 1, "seed": 0},
        "pretrain_eval": {"p": er(1.0)},
    }
    st0 = {"stage": 0, "name": "pretrain", "skills": ["p"], "trainable_parameters": 1, "train_s": 0.0}
    st1 = {
        "stage": 1,
        "name": "stage1",
        "skills": ["a"],
        "trainable_parameters": 1,
        "train_s": 0.0,
        "best_segment": 0,
        "checkpoints": [er(1.0)],
    }
    with pytest.raises(ValueError, match="1 lifelong stages but 0"):
        build_results(**base, stages=[st0, st1])
    with pytest.raises(ValueError, match="Unknown mode 'closed'"):
        build_results(**base, stages=[st0, st1], stage_evals=[{"closed": {"p": er(1.0)}}])
    with pytest.raises(ValueError, match="unknown skill 'z'"):
        build_results(**base, stages=[st0, st1], stage_evals=[{"open": {"z": er(1.0)}}])
    with pytest.raises(ValueError, match="lacks 'checkpoints'"):
        build_results(
            **base, stages=[st0, {**st1, "checkpoints": []}], stage_evals=[{"open": {"p": er(1.0)}}]
        )


@pytest.mark.parametrize(
    "mutate, where",
    [
        (lambda r: r.__setitem__("schema_version", 2), "schema_version"),
        (
            lambda r: r["lifelong"]["open"]["per_stage"][1]["a"].__setitem__("success_rate", 1.5),
            "lifelong/open/per_stage/1/a/success_rate",
        ),
        (lambda r: r.pop("method"), "'method' is a required property"),
        (lambda r: r["lifelong"].__setitem__("closed", r["lifelong"]["open"]), "closed"),
        (
            lambda r: r["lifelong"]["open"]["success_matrix"]["matrix"][0].__setitem__(0, "x"),
            "success_matrix",
        ),
        (lambda r: r["stages"][1].pop("train_s"), "stages/1"),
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
    monkeypatch.setattr(fileio_mod.os, "replace", lambda *a: (_ for _ in ()).throw(OSError("crash")))
    with pytest.raises(OSError):
        write_results(path, make(method="other"), overwrite=True)
    monkeypatch.undo()
    assert load_results(path)["method"] == "ppl"
    write_results(path, make(method="other"), overwrite=True)
    assert load_results(path)["method"] == "other"


def test_load_rejects_invalid_file(tmp_path):
    bad = make()
    bad["eval"]["episodes"] = 0
    (tmp_path / "r.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match=r"(?s)r\.json.*eval/episodes"):
        load_results(tmp_path / "r.json")
    assert load_results(tmp_path / "r.json", validate=False)["eval"]["episodes"] == 0


def test_markdown_table():
    md = results_to_markdown([make(), make(method="multitask", modes=())])
    lines = md.strip().splitlines()
    assert lines[0] == (
        "| method | pretrain avg | FWT a | FWT b | FWT c | FWT avg | FWT test avg | BWT | NBT | AUC | BWT pretrain |"
    )
    assert lines[2] == "| ppl (scoped) | 0.75 | 0.80 | 0.90 | 0.70 | 0.80 | – | 0.00 | 0.00 | 0.80 | 0.00 |"
    assert lines[3] == "| ppl (open) | 0.75 | 0.80 | 0.90 | 0.70 | 0.80 | – | -0.30 | 0.35 | 0.67 | -0.08 |"
    assert lines[4] == "| multitask | 0.75 | – | – | – | – | – | – | – | – | – |"
    with pytest.raises(ValueError):
        results_to_markdown([])
