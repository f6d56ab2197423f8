"""Pre-training loss traces from recipe logs (the tqdm bar's ``loss=`` postfix), and their figure.

    python docs/learning/pretrain_loss.py extract out.json label=run.log [label=run.log ...]
    python docs/learning/pretrain_loss.py plot out.json figure.png

The bar shows a running loss at each refresh; the traces keep the last value shown per 50 steps.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

BAR = re.compile(r"train pretrain:.*?\|\s*(\d+)/(\d+) .*?loss=([0-9.eE+-]+)")


def trace(log: Path, every: int = 50) -> dict[int, float]:
    out: dict[int, float] = {}
    for line in log.read_text(errors="replace").replace("\r", "\n").splitlines():
        m = BAR.search(line)
        if m:
            out[int(m.group(1)) // every * every] = float(m.group(3))
    return out


def main(argv: list[str]) -> None:
    if argv[:1] == ["extract"]:
        traces = {}
        for item in argv[2:]:
            label, path = item.split("=", 1)
            traces[label] = trace(Path(path))
        Path(argv[1]).write_text(json.dumps(traces, indent=1))
    elif argv[:1] == ["plot"]:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        traces = json.loads(Path(argv[1]).read_text())
        fig, ax = plt.subplots(figsize=(6, 3.2))
        for label, t in traces.items():
            steps = sorted(int(s) for s in t)
            ax.plot(steps, [t[str(s)] for s in steps], label=label)
        ax.set_xlabel("pre-training step")
        ax.set_ylabel("training loss (running)")
        ax.set_yscale("log")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(argv[2], dpi=120)
    else:
        raise SystemExit(__doc__)


if __name__ == "__main__":
    main(sys.argv[1:])
