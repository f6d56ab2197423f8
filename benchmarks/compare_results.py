"""Compares two runs' ``results.json`` field by field, timing fields aside.

Prints ``equal`` when every field is the same (success rates, per-episode successes and lengths,
seeds, action digests, fingerprints, metrics...), else the paths of the fields that differ with
both values. Ignored: fields whose key ends in ``_s`` (wall times, training seconds) and the
run folder itself (``config.run_dir``). Exit status 0 when equal, 1 otherwise.

Usage:
    python benchmarks/compare_results.py RUN_A RUN_B [RUN_A2 RUN_B2 ...]

where a run is a run folder or its ``results.json``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

IGNORED_PATHS = {("config", "run_dir")}


def _load(path: str) -> Any:
    p = Path(path)
    return json.loads((p / "results.json" if p.is_dir() else p).read_text())


def _ignored(path: tuple) -> bool:
    key = path[-1] if path else ""
    return (isinstance(key, str) and key.endswith("_s")) or path in IGNORED_PATHS


def differences(a: Any, b: Any, path: tuple = ()) -> list[tuple[tuple, Any, Any]]:
    """``(path, value in a, value in b)`` for every field that differs (timing fields aside)."""
    if _ignored(path):
        return []
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b), key=str):
            if k not in a or k not in b:
                if not _ignored((*path, k)):
                    out.append(((*path, k), a.get(k, "<absent>"), b.get(k, "<absent>")))
            else:
                out += differences(a[k], b[k], (*path, k))
        return out
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, (*path, i))]
    return [] if a == b else [(path, a, b)]


def main(argv: list[str]) -> int:
    if len(argv) < 2 or len(argv) % 2:
        print(__doc__.strip().splitlines()[-3], file=sys.stderr)
        return 2
    status = 0
    for run_a, run_b in zip(argv[::2], argv[1::2]):
        diffs = differences(_load(run_a), _load(run_b))
        if not diffs:
            print(f"{run_a} vs {run_b}: equal")
            continue
        status = 1
        print(f"{run_a} vs {run_b}: {len(diffs)} differing fields")
        for path, x, y in diffs:
            print(f"  {'.'.join(map(str, path))}: {x!r} != {y!r}")
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
