"""Tables and figures of the study from finished run folders, without running anything.

Usage::

    python recipes/study_report.py out=runs/report runs/study/ppl_seed0 runs/study/ppl_seed1 \\
        "ppl (lr_lifelong 1e-2)=runs/study_lrl1e-2/ppl_seed0"

Each positional argument is a run folder holding ``results.json``, optionally prefixed with
``<row label>=`` (runs of one method under different settings get separate rows; runs that share
a label are aggregated over seeds). A labelled row of one method is compared with that method's
plain row in the differences table (default minus variant, paired bootstrap). Writes ``<out>/RESULTS.md`` and the figures, as
``recipes/study.py`` does at the end of a study.

``lighting=<file name>`` (for example ``lighting=lighting_pretrain.json``) adds the lighting tables
of every run folder that holds a file of that name (written by ``recipes/eval_lighting.py``),
one row per row label, aggregated over seeds. ``compare=<row>:<other>`` (repeatable) adds the
differences of two rows the default comparisons do not name (row labels, e.g.
``compare=ppl_text:sequential``)::

    python recipes/study_report.py out=runs/report lighting=lighting_pretrain.json \
        runs/study/ppl_seed1 runs/study/ppl_seed2 runs/study/ppl_text_seed1 runs/study/ppl_text_seed2
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def parse(argv: list[str]) -> tuple[Path, list[tuple[str | None, Path]], str | None, list[tuple[str, str]]]:
    out = Path("runs/report")
    lighting = None
    folders: list[tuple[str | None, Path]] = []
    compare: list[tuple[str, str]] = []
    for arg in argv:
        if arg.startswith("out="):
            out = Path(arg[4:])
            continue
        if arg.startswith("compare="):
            row, sep, other = arg[len("compare="):].partition(":")
            if not sep or not row or not other:
                raise SystemExit(f"error: {arg!r}: expected compare=<row label>:<other row label>")
            compare.append((row, other))
            continue
        if arg.startswith("lighting="):
            lighting = arg[len("lighting="):]
            if not lighting or "/" in lighting:
                raise SystemExit(f"error: lighting={lighting!r}: expected a file name inside each run folder, "
                                 "such as lighting_pretrain.json")
            continue
        label, sep, path = arg.rpartition("=")
        folders.append((label if sep else None, Path(path)))
    if not folders:
        raise SystemExit("usage: study_report.py [out=DIR] [lighting=FILE] [compare=ROW:OTHER ...] [LABEL=]RUN_DIR ...")
    return out, folders, lighting, compare


def main(argv: list[str] | None = None) -> Path:
    from ppl_rl.results import load_results
    from ppl_rl.study import write_study_report

    argv = list(sys.argv[1:] if argv is None else argv)
    out, folders, lighting_file, compare = parse(argv)
    runs = []
    lighting: dict[str, list[dict]] = {}
    for label, folder in folders:
        path = folder / "results.json"
        if not path.exists():
            raise SystemExit(f"error: {folder} has no results.json (unfinished run?)")
        r = load_results(path)
        if label:
            r["label"] = label
        runs.append(r)
        if lighting_file and (folder / lighting_file).exists():
            lighting.setdefault(label or r["method"], []).append(json.loads((folder / lighting_file).read_text()))
    if lighting_file and not lighting:
        raise SystemExit(f"error: lighting={lighting_file}: no run folder given holds that file")
    try:  # write_study_report checks the compare rows before it writes anything
        report = write_study_report(runs, out, command="python recipes/study_report.py " + " ".join(argv),
                                    lighting=lighting, compare=compare)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    print(report.read_text())
    return report


if __name__ == "__main__":
    from ppl_rl.cli import run_cli

    run_cli(main)
