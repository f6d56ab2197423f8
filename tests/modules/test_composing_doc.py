"""Runs the example of docs/COMPOSING.md: PPL parts inside an agent made of stock TorchRL parts."""

from __future__ import annotations

import re
from pathlib import Path

DOC = Path(__file__).resolve().parents[2] / "docs" / "COMPOSING.md"


def test_composing_example_runs_and_trains_the_pool(capsys):
    code = re.search(r"```python\n(.*?)```", DOC.read_text(), re.DOTALL).group(1)
    namespace: dict = {}
    exec(compile(code, str(DOC), "exec"), namespace)
    assert "torch.Size([20, 6])" in capsys.readouterr().out
    pool = namespace["pool"]
    # The optimiser moved the pool's parameters: prompts were part of the trained graph.
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in pool.parameters())
