"""Test-wide settings: headless rendering, offline hub, one thread, fixed seeds."""

from __future__ import annotations

import os

# Must be set before mujoco or transformers are imported anywhere.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("WANDB_MODE", "disabled")

import random

import numpy as np
import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(autouse=True)
def _seed_everything():
    random.seed(0)
    np.random.seed(0)
    torch.manual_seed(0)
    yield


#: Session fixtures that each make finished runs (tests/lifelong/conftest.py): the tests that read
#: one run in the same worker, so that its runs are made once.
_RUN_FIXTURES = {"fast": "fast_runs", "smoke_ppl": "smoke_runs", "smoke_lora": "smoke_runs"}


def pytest_collection_modifyitems(config, items):
    """Work groups for pytest-xdist's ``--dist loadgroup`` (the README's command runs one worker
    per core): a test that reads a session's finished runs goes with the others that read them;
    every other test goes with its module (its module-scoped fixtures are built once)."""
    for item in items:
        names = item.fixturenames
        group = next((g for f, g in _RUN_FIXTURES.items() if f in names), None)
        item.add_marker(pytest.mark.xdist_group(group or item.nodeid.split("::")[0]))


@pytest.fixture
def recipe_main(monkeypatch):
    """``recipe_main(name)``: the ``main`` of ``recipes/<name>.py``, imported as the recipes import
    each other (``recipes/`` on the path, the module registered for the test only)."""
    import importlib.util
    import sys
    from pathlib import Path

    recipes = Path(__file__).resolve().parents[1] / "recipes"

    def load(name: str):
        monkeypatch.syspath_prepend(str(recipes))
        spec = importlib.util.spec_from_file_location(f"{name}_recipe", recipes / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        monkeypatch.setitem(sys.modules, spec.name, module)
        spec.loader.exec_module(module)
        return module.main

    return load
