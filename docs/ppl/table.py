"""The PPL probe table (docs/PPL.md) from the run folders of ``docs/ppl/run_probes.sh``.

    python docs/ppl/table.py runs/ppl12 [--out docs/ppl/probes.md]

One row per finished probe: its method and settings, pre-training mean success, FWT of each
lifelong skill (best of the stage's checkpoints, 50 episodes each) with its mean, the mean of the
kept checkpoints on the test episodes (``fwt_test``), scoped BWT, the
last-batch training loss of each stage, and the training seconds of the lifelong stages. A probe
still running is listed as such. The journal (``state.json``) carries the per-segment losses.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

#: The probes' lifelong skills (columns).
SKILLS = ["grasp_banana", "place_cube_on_plate"]
ORDER = ["base", "query_init", "alg1", "alg1_query_init", "query_init_lr1e-2",
         "place_pre_proj_raw", "place_pre_proj", "place_post_proj", "xattn"]


def _fmt(x: float | None) -> str:
    return "–" if x is None else f"{x:.2f}"


def _row(run: Path) -> str | None:
    results = run / "results.json"
    if not results.exists():
        return f"| {run.name} | (not finished) |" if (run / "state.json").exists() else None
    r = json.loads(results.read_text())
    cfg = r["config"]
    done = json.loads((run / "state.json").read_text())["done"]
    # Runs made before a setting existed had its only behaviour then.
    prompt = {"placement": "pre_proj_raw", "new_init": "random", **cfg["prompt"]}
    settings = (f"{r['method']}, {prompt['placement']}, init {prompt['new_init']}, "
                f"lr {cfg['train']['lr_lifelong']:g}, pre-train {cfg['train']['pretrain_steps']} steps")
    scoped = r["lifelong"]["scoped"]
    fwt = scoped["fwt"]["per_skill"]
    skills = r["skills"]["lifelong"]
    losses = []
    train_s = 0.0
    for k in range(1, len(skills) + 1):
        history = done[f"stage{k}/train"]["payload"]["history"]
        losses.append(f"{history[-1]['loss']:.4f}")
        train_s += sum(h["train_s"] for h in history)
    cells = [run.name, settings, f"{r['pretrain']['mean']:.2f}",
             *(f"{fwt[s]:.2f}" if s in fwt else "" for s in SKILLS), f"**{scoped['fwt']['mean']:.2f}**",
             f"{r['fwt_test']['mean']:.2f}" if r.get("fwt_test") else "–",
             _fmt(scoped["bwt"]["mean"]), " / ".join(losses), f"{train_s:.0f}"]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", type=Path, help="folder of the probe runs (runs/ppl12)")
    parser.add_argument("--out", type=Path, help="write the table there too")
    args = parser.parse_args()
    runs = [args.root / n for n in ORDER if (args.root / n).is_dir()]
    rows = [row for row in map(_row, runs) if row]
    if not rows:
        raise SystemExit(f"error: no probe run under {args.root} (expected folders named {ORDER})")
    header = ("| probe | settings | pre-training mean | FWT grasp_banana | FWT place_cube_on_plate | FWT mean "
              "| FWT test mean | BWT (scoped) | last-batch loss per stage | lifelong train s |\n"
              "|---|---|---:|---:|---:|---:|---:|---:|---|---:|")
    table = "\n".join([header, *rows])
    print(table)
    if args.out:
        args.out.write_text(table + "\n")


if __name__ == "__main__":
    main()
