"""Tables and figures of the study from finished run folders, without running anything.

Usage::

    python recipes/study_report.py out=runs/report runs/study/ppl_seed0 runs/study/ppl_seed1 \\
        "ppl (lr_lifelong 1e-2)=runs/study_lrl1e-2/ppl_seed0"

Each positional argument is a run folder holding ``results.json``, optionally prefixed with
``<row label>=`` (runs of one method under different settings get separate rows; runs that share
a label are aggregated over seeds). Writes ``<out>/RESULTS.md`` and the figures, as
``recipes/study.py`` does at the end of a study.
"""

from __future__ import annotations

import sys
from pathlib import Path


def parse(argv: list[str]) -> tuple[Path, list[tuple[str | None, Path]]]:
    out = Path("runs/report")
    folders: list[tuple[str | None, Path]] = []
    for arg in argv:
        if arg.startswith("out="):
            out = Path(arg[4:])
            continue
        label, sep, path = arg.rpartition("=")
        folders.append((label if sep else None, Path(path)))
    if not folders:
        raise SystemExit("usage: study_report.py [out=DIR] [LABEL=]RUN_DIR ...")
    return out, folders


def main(argv: list[str] | None = None) -> Path:
    from ppl_rl.results import load_results
    from ppl_rl.study import write_study_report

    argv = list(sys.argv[1:] if argv is None else argv)
    out, folders = parse(argv)
    runs = []
    for label, folder in folders:
        path = folder / "results.json"
        if not path.exists():
            raise SystemExit(f"error: {folder} has no results.json (unfinished run?)")
        r = load_results(path)
        if label:
            r["label"] = label
        runs.append(r)
    report = write_study_report(runs, out, command="python recipes/study_report.py " + " ".join(argv))
    print(report.read_text())
    return report


if __name__ == "__main__":
    from ppl_rl.cli import run_cli

    run_cli(main)
