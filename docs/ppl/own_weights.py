"""The weights of each lifelong skill's own components along its episodes (docs/PPL.md, section 5).

A PPL run's ``prompt_weights.json`` records, per skill, the pool's weights ``alpha`` at every
planning step of an evaluation episode. A lifelong stage's weight deltas are scaled by the weights
of the components that stage added; this prints, per lifelong skill, the mean of each of those
weights over the recorded steps and its standard deviation (how much the scale of the skill's
weight change moves within an episode).

    python docs/ppl/own_weights.py docs/results/defaults_s0/ppl_delta
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def own_weights(run: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{lifelong skill: (mean, std)}`` of its own stage's components' weights, in stage order."""
    results = json.loads((run / "results.json").read_text())
    weights = json.loads((run / "prompt_weights.json").read_text())
    prompt = results["config"]["prompt"]
    start, out = prompt["m_pre"], {}
    for stage in results["stages"][1:]:
        skill = stage["skills"][0]
        alpha = np.asarray(weights[skill])[:, start: start + prompt["m_new"]]
        out[skill] = (alpha.mean(0), alpha.std(0))
        start += prompt["m_new"]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (results.json, prompt_weights.json)")
    for run in parser.parse_args().runs:
        print(run)
        for skill, (mean, std) in own_weights(run).items():
            print(f"  {skill:22s} mean {np.array2string(mean, precision=2)}  std {np.array2string(std, precision=2)}")


if __name__ == "__main__":
    main()
