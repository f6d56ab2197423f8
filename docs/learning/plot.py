"""Learning curves of the probe runs: success against training samples and against wall-clock.

Reads every ``<root>/<probe>/state.json`` journal written by ``docs/learning/run_probes.sh`` (each
FWT checkpoint of lifelong stage 1: its success over 50 seeded episodes, its segment's training
time and last-batch loss), and writes ``docs/learning/curves.png`` (with 95% Wilson intervals) and
``docs/learning/curves.md`` (the same numbers as a table).

Usage::

    python docs/learning/plot.py runs/learning [--out docs/learning]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ppl_rl.rundir import atomic_write_text  # noqa: E402


def load_probe(folder: Path) -> dict | None:
    state = folder / "state.json"
    cfg_file = folder / "config.json"
    if not state.exists() or not cfg_file.exists():
        return None
    done = json.loads(state.read_text())["done"]
    cfg = json.loads(cfg_file.read_text())
    cfg = cfg.get("config", cfg)
    segs = sorted((int(k.split("seg")[1]), v["payload"]) for k, v in done.items() if k.startswith("stage1/seg"))
    if not segs:
        return None
    batch = cfg["train"]["batch_size"]
    rows, wall = [], 0.0
    for _, p in segs:
        wall += p["train_s"] + p["eval"]["wall_time_s"]
        rows.append({"step": p["step"], "samples": p["step"] * batch, "success": p["eval"]["success_rate"],
                     "lo": p["eval"]["ci_low"], "hi": p["eval"]["ci_high"], "loss": p["loss"], "wall_s": wall,
                     "train_s": p["train_s"]})
    return {"name": folder.name, "rows": rows, "steps": cfg["train"]["lifelong_steps"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("root")
    parser.add_argument("--out", default=str(Path(__file__).parent))
    args = parser.parse_args()
    probes = [p for f in sorted(Path(args.root).iterdir()) if f.is_dir() and (p := load_probe(f))]
    if not probes:
        raise SystemExit(f"no probe run folders with finished checkpoints under {args.root}")
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    lines = ["| probe | step | samples | success (50 episodes) | 95% interval | last-batch loss | wall s (train + eval) |",
             "|---|---:|---:|---:|---|---:|---:|"]
    for p in probes:
        r = p["rows"]
        for ax, x in zip(axes, ("samples", "wall_s")):
            xs = [row[x] for row in r]
            ys = [row["success"] for row in r]
            err = [[row["success"] - row["lo"] for row in r], [row["hi"] - row["success"] for row in r]]
            ax.errorbar(xs, ys, yerr=err, marker="o", capsize=3, label=p["name"])
        for row in r:
            lines.append(f"| {p['name']} | {row['step']} | {row['samples']} | {row['success']:.2f} | "
                         f"[{row['lo']:.2f}, {row['hi']:.2f}] | {row['loss']:.4f} | {row['wall_s']:.0f} |")
    axes[0].set_xlabel("training samples (steps x batch)")
    axes[1].set_xlabel("wall-clock seconds (training + checkpoint evaluations)")
    axes[0].set_ylabel("success, place_cube_on_plate")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.set_ylim(-0.02, 1.02)
    axes[1].legend(fontsize=7, loc="upper left")
    fig.suptitle("Learning one skill from a near-blank backbone (50 demos, sequential fine-tuning)")
    fig.tight_layout()
    out = Path(args.out)
    fig.savefig(out / "curves.png", dpi=110)
    atomic_write_text(out / "curves.md", "\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {out / 'curves.png'} and {out / 'curves.md'}")


if __name__ == "__main__":
    main()
