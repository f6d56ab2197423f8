"""Import structure: the leaf modules import nothing of the package, and ``ppl_rl.config`` imports
no module that imports it back (directly or through others), so no import cycle can form there.

The imports are read from the source (``ast``), those inside functions included: a lazy import is
still an edge of the graph, only a later one.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path

import pytest

import ppl_rl

PACKAGE = "ppl_rl"
ROOT = Path(ppl_rl.__file__).resolve().parent.parent


def _source(module: str) -> Path | None:
    """The file of a module of the package (found on disk: nothing is imported), or ``None``."""
    if module != PACKAGE and not module.startswith(PACKAGE + "."):
        return None
    path = ROOT.joinpath(*module.split("."))
    for candidate in (path.with_suffix(".py"), path / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def _with_parents(module: str) -> list[str]:
    """``a.b.c`` runs ``a/__init__``, ``a/b/__init__`` and ``a/b/c``."""
    parts = module.split(".")
    return [".".join(parts[: i + 1]) for i in range(len(parts))]


@cache
def direct_imports(module: str) -> frozenset[str]:
    """The modules of the package that importing ``module`` runs, read from its source."""
    path = _source(module)
    if path is None:
        return frozenset()
    is_package = path.name == "__init__.py"
    base = module if is_package else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                anchor = base.rsplit(".", node.level - 1)[0] if node.level > 1 else base
                target = f"{anchor}.{node.module}" if node.module else anchor
            else:
                target = node.module or ""
            names = [target]
            # ``from pkg import sub`` imports the submodule ``pkg.sub`` where there is one.
            names += [f"{target}.{a.name}" for a in node.names if _source(f"{target}.{a.name}") is not None]
        for name in names:
            if _source(name) is not None or _source(name.rpartition(".")[0]) is not None:
                found.update(m for m in _with_parents(name) if m != module and _source(m) is not None)
    return frozenset(found)


def closure(module: str) -> set[str]:
    """Every module of the package that importing ``module`` may run (transitively)."""
    seen: set[str] = set()
    todo = [m for m in _with_parents(module) if m != module] + list(direct_imports(module))
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        todo += direct_imports(m)
    return seen


def test_errors_is_a_leaf():
    assert direct_imports("ppl_rl.errors") <= {PACKAGE}, direct_imports("ppl_rl.errors")


def test_policy_settings_import_only_the_errors():
    assert direct_imports("ppl_rl.policy_config") <= {PACKAGE, "ppl_rl.errors"}


def test_config_imports_no_module_that_imports_config():
    offenders = {m: sorted(closure(m) & {"ppl_rl.config"}) for m in direct_imports("ppl_rl.config")}
    offenders = {m: c for m, c in offenders.items() if c}
    assert not offenders, f"modules imported by ppl_rl.config that import it back: {sorted(offenders)}"


@pytest.mark.parametrize("module", ["ppl_rl.modules.actor", "ppl_rl.modules"])
def test_the_policy_module_does_not_import_the_run_config(module):
    assert "ppl_rl.config" not in closure(module)


def test_the_hdf5_import_falls_back_to_the_run_default_flow_backend():
    # hdf5.py keeps its own copy so as not to import the run configuration: they must agree.
    from ppl_rl.config import DataConfig
    from ppl_rl.data.hdf5 import DEFAULT_FLOW_BACKEND

    assert DEFAULT_FLOW_BACKEND == DataConfig.flow_backend
