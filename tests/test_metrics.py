"""Metrics on hand-made matrices, with the arithmetic worked out in the comments."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ppl_rl.metrics import SuccessMatrix

SKILLS = ["a", "b", "c"]
#            a     b     c       (skill)
R = [
    [0.8, None, None],  # after stage 1 (learned a)
    [0.6, 0.9, 0.1],  # after stage 2 (learned b)
    [0.4, 0.5, 0.7],  # after stage 3 (learned c)
]


def test_fwt_diagonal():
    m = SuccessMatrix(SKILLS, R)
    # F = diag = (0.8, 0.9, 0.7); mean = 2.4 / 3 = 0.8
    assert m.fwt_per_skill() == pytest.approx({"a": 0.8, "b": 0.9, "c": 0.7})
    assert m.fwt() == pytest.approx(0.8)


def test_bwt_paper_definition():
    m = SuccessMatrix(SKILLS, R)
    # B_2 = (R[2][a] - F_a) / 1 = 0.6 - 0.8 = -0.2
    # B_3 = ((0.4 - 0.8) + (0.5 - 0.9)) / 2 = (-0.4 - 0.4) / 2 = -0.4
    # BWT = (-0.2 - 0.4) / 2 = -0.3
    assert m.bwt_per_stage() == pytest.approx({"b": -0.2, "c": -0.4})
    assert m.bwt() == pytest.approx(-0.3)


def test_nbt_libero_definition():
    m = SuccessMatrix(SKILLS, R)
    # NBT_a = ((0.8 - 0.6) + (0.8 - 0.4)) / 2 = (0.2 + 0.4) / 2 = 0.3
    # NBT_b = (0.9 - 0.5) / 1 = 0.4
    # NBT_c: empty sum -> NaN; NBT = (0.3 + 0.4) / 2 = 0.35
    per = m.nbt_per_skill()
    assert per["a"] == pytest.approx(0.3)
    assert per["b"] == pytest.approx(0.4)
    assert math.isnan(per["c"])
    assert m.nbt() == pytest.approx(0.35)


def test_auc_libero_definition_max_fwt():
    m = SuccessMatrix(SKILLS, R)
    # AUC_a = (0.8 + 0.6 + 0.4) / 3 = 0.6
    # AUC_b = (0.9 + 0.5) / 2 = 0.7
    # AUC_c = 0.7 / 1 = 0.7
    # AUC = 2.0 / 3
    assert m.auc_per_skill() == pytest.approx({"a": 0.6, "b": 0.7, "c": 0.7})
    assert m.auc() == pytest.approx(2.0 / 3.0)


def test_checkpoint_curves_max_and_mean_variants():
    curves = {"a": [0.2, 0.8, 0.5], "b": [0.9, 0.9], "c": [0.1, 0.3, 0.5, 0.7]}
    m = SuccessMatrix(SKILLS, R, checkpoint_success=curves)
    # max: (0.8, 0.9, 0.7) (same as the diagonal here)
    assert m.fwt_per_skill("max") == pytest.approx({"a": 0.8, "b": 0.9, "c": 0.7})
    # mean (LIBERO): a = 1.5/3 = 0.5, b = 0.9, c = 1.6/4 = 0.4; FWT = 1.8/3 = 0.6
    assert m.fwt_per_skill("mean") == pytest.approx({"a": 0.5, "b": 0.9, "c": 0.4})
    assert m.fwt("mean") == pytest.approx(0.6)
    # AUC with LIBERO's mean FWT: a = (0.5+0.6+0.4)/3 = 0.5, b = (0.9+0.5)/2 = 0.7, c = 0.4
    assert m.auc_per_skill("mean") == pytest.approx({"a": 0.5, "b": 0.7, "c": 0.4})
    assert m.auc("mean") == pytest.approx(1.6 / 3.0)


def test_max_curve_overrides_diagonal_for_bwt():
    # A curve whose best is 1.0 while the kept R[a][a] is 0.8: F_a = 1.0, so
    # B_2 = 0.6 - 1.0 = -0.4
    m = SuccessMatrix(SKILLS, R, checkpoint_success={"a": [0.3, 1.0]})
    assert m.bwt_per_stage()["b"] == pytest.approx(-0.4)


def test_mean_variant_needs_curves():
    m = SuccessMatrix(SKILLS, R)
    with pytest.raises(ValueError, match="checkpoint_success for skill 'a'"):
        m.fwt("mean")
    with pytest.raises(ValueError, match="Unknown FWT variant"):
        m.fwt("median")


def test_no_forgetting_gives_zero_bwt_and_nbt():
    m = SuccessMatrix(SKILLS, [[0.5, 0, 0], [0.5, 1.0, 0], [0.5, 1.0, 0.25]])
    assert m.bwt() == 0.0
    assert m.nbt() == 0.0


def test_single_stage_bwt_undefined():
    m = SuccessMatrix(["a"], [[0.7]])
    assert m.bwt_per_stage() == {}
    assert math.isnan(m.bwt())
    assert math.isnan(m.nbt())
    assert m.fwt() == pytest.approx(0.7)
    assert m.auc() == pytest.approx(0.7)
    assert m.summary()["bwt"]["mean"] is None


def test_missing_entry_is_named():
    bad = [[0.8, None, None], [None, 0.9, None], [0.4, 0.5, 0.7]]
    with pytest.raises(ValueError, match=r"stage 2 'b', skill 'a'"):
        SuccessMatrix(SKILLS, bad)


@pytest.mark.parametrize(
    "skills, matrix, match",
    [
        (SKILLS, [[0.1, 0.2], [0.3, 0.4]], "expected shape"),
        (["a", "a"], [[0.1, 0.0], [0.3, 0.4]], "Duplicate"),
        (["a", "b"], [[1.5, 0.0], [0.3, 0.4]], r"\[0, 1\]"),
    ],
)
def test_bad_input(skills, matrix, match):
    with pytest.raises(ValueError, match=match):
        SuccessMatrix(skills, matrix)


def test_unknown_checkpoint_skill():
    with pytest.raises(ValueError, match="unknown skill 'z'"):
        SuccessMatrix(SKILLS, R, checkpoint_success={"z": [0.1]})


def test_dict_round_trip_through_json():
    m = SuccessMatrix(SKILLS, R, checkpoint_success={"a": [0.2, 0.8]})
    d = json.loads(json.dumps(m.to_dict()))
    assert d["matrix"][0][1] is None
    m2 = SuccessMatrix.from_dict(d)
    np.testing.assert_array_equal(np.isnan(m2.matrix), np.isnan(m.matrix))
    assert m2.bwt() == pytest.approx(m.bwt())
    assert m2.checkpoint_success == {"a": [0.2, 0.8]}
    with pytest.raises(ValueError, match="lacks 'matrix'"):
        SuccessMatrix.from_dict({"skills": SKILLS})
