"""Every figure is written as a non-trivial PNG."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from ppl_rl.metrics import SuccessMatrix
from ppl_rl.plotting import plot_learning_curves, plot_prompt_weights, plot_success_matrix, plot_transfer_bars

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def check_png(path, min_side=100):
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    img = np.asarray(Image.open(path).convert("RGB"))
    assert min(img.shape[:2]) >= min_side
    # Non-trivial: many distinct colours, not a blank canvas.
    packed = (img[..., 0].astype(np.uint32) << 16) | (img[..., 1].astype(np.uint32) << 8) | img[..., 2]
    assert len(np.unique(packed)) > 20
    assert not list(path.parent.glob(".*.tmp"))


def test_success_matrix_from_object_dicts_and_plain_values(tmp_path):
    m = SuccessMatrix(["a", "b", "c"], [[0.8, None, None], [0.6, 0.9, 0.1], [0.4, 0.5, 0.7]])
    check_png(plot_success_matrix(m, path=tmp_path / "m.png", title="PPL"))
    check_png(plot_success_matrix(m.to_dict(), path=tmp_path / "sub" / "m2.png"))
    full = {"rows": ["pretrain", "after a"], "cols": ["p", "a"], "values": [[1.0, None], [0.9, 0.8]]}
    check_png(plot_success_matrix(full, path=tmp_path / "full.png"))
    # The positional form the stage loop uses: values, rows, cols, path.
    check_png(
        plot_success_matrix(full["values"], full["rows"], full["cols"], tmp_path / "pos.png", title="t")
    )
    with pytest.raises(ValueError, match="does not match"):
        plot_success_matrix([[0.1]], ["a"], ["a", "b"], tmp_path / "bad.png")
    with pytest.raises(ValueError, match="needs a path"):
        plot_success_matrix(m)
    with pytest.raises(ValueError, match="labels"):
        plot_success_matrix([[0.1]], path=tmp_path / "bad.png")


def test_transfer_bars(tmp_path):
    def res(method, modes):
        return {
            "method": method,
            "lifelong": {m: {"fwt": {"mean": f}, "bwt": {"mean": b}} for m, (f, b) in modes.items()},
        }

    rs = [
        res("ppl", {"scoped": (0.8, 0.0), "open": (0.8, -0.2)}),
        res("sequential", {"open": (0.7, -0.5)}),
        res("single", {"open": (0.6, None)}),
        {"method": "dit", "lifelong": {}},
    ]
    check_png(plot_transfer_bars(rs, tmp_path / "bars.png"))
    with pytest.raises(ValueError, match="No result"):
        plot_transfer_bars(rs[-1:], tmp_path / "none.png")


def test_prompt_weights_two_variants(tmp_path):
    rng = np.random.default_rng(0)
    a = {s: rng.uniform(-1, 1, size=(30, 25)) for s in ["grasp_cube", "open_drawer", "press_button"]}
    b = {s: rng.uniform(-1, 1, size=(30, 25)) for s in a}
    check_png(plot_prompt_weights(a, b, tmp_path / "w.png", time_skill="open_drawer"))
    check_png(plot_prompt_weights(a, None, tmp_path / "w1.png"))
    with pytest.raises(ValueError, match=r"\[T, M\]"):
        plot_prompt_weights({"x": np.zeros((2, 3, 4))}, None, tmp_path / "bad.png")
    with pytest.raises(ValueError, match="same skills"):
        plot_prompt_weights(a, {"other": b["grasp_cube"]}, tmp_path / "bad.png")


def test_learning_curves(tmp_path):
    curves = {
        "stage 1": ([0, 100, 200], [0.1, 0.5, 0.8]),
        "stage 2": {"steps": [0, 100], "success": [0.2, 0.6]},
    }
    check_png(plot_learning_curves(curves, tmp_path / "lc.png", title="FWT checkpoints"))
    with pytest.raises(ValueError, match="2 steps but 3"):
        plot_learning_curves({"x": ([0, 1], [0.1, 0.2, 0.3])}, tmp_path / "bad.png")


def test_study_bars_with_seeds(tmp_path):
    from ppl_rl.plotting import plot_study_bars

    check_png(plot_study_bars({"ppl (scoped)": ([0.2, 0.3, 0.25], [0.0, 0.0, 0.0]), "sequential": ([0.4], [-0.25])},
                              tmp_path / "bars.png"))
    with pytest.raises(ValueError, match="no FWT"):
        plot_study_bars({"x": ([], [])}, tmp_path / "empty.png")
