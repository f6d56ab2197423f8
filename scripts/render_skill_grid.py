"""Renders every skill of a suite (initial frame and a mid-episode expert frame) into one figure.

Usage::

    python scripts/render_skill_grid.py [--suite tabletop] [--size 128] [--out docs/skills.png]
"""

from __future__ import annotations

import argparse
import math
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

from ppl_rl import keys
from ppl_rl.envs import get_suite, make_env, make_expert


def main() -> None:
    parser = argparse.ArgumentParser(description="Grid of skill frames")
    parser.add_argument("--suite", default="tabletop")
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--lighting", default="warm")
    parser.add_argument("--out", default=str(Path(__file__).resolve().parents[1] / "docs" / "skills.png"))
    args = parser.parse_args()
    torch.set_num_threads(1)

    suite = get_suite(args.suite)
    n_cols_skills = 3
    n_rows = math.ceil(len(suite.skills) / n_cols_skills)
    fig, axes = plt.subplots(n_rows, 2 * n_cols_skills, figsize=(2.2 * 2 * n_cols_skills, 2.5 * n_rows))
    for ax in axes.flat:
        ax.axis("off")
    for i, skill in enumerate(suite.skills):
        env = make_env(suite=args.suite, skill=skill.name, image_size=args.size, lighting=args.lighting,
                       seed=args.seed)
        td = env.rollout(skill.horizon, policy=make_expert(env, seed=args.seed), break_when_any_done=True)
        frames = td[("next", *keys.IMAGE)]
        first = td[keys.IMAGE][0]
        mid = frames[len(frames) // 2]
        r, c = divmod(i, n_cols_skills)
        for j, (img, label) in enumerate(((first, "start"), (mid, f"step {len(frames) // 2}"))):
            ax = axes[r, 2 * c + j]
            ax.imshow(img.permute(1, 2, 0).numpy())
            ax.set_title(f"{skill.instruction}\n({skill.stage}, {label})", fontsize=7)
        env.close()
    fig.suptitle(f"{args.suite} suite: initial and mid-episode expert frames ({args.size}px agentview)")
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=100)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
