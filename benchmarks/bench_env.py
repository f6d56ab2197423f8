"""Speed of the tabletop env on one core.

Prints:
  * env steps/s with 64x64 rendering (``env.rollout`` with random actions: TorchRL's own loop),
  * env steps/s with ``render=False``,
  * rendering speed inside the env (the env's per-step render path, lights included) as a ratio
    to a bare ``mujoco.Renderer`` loop on the same scene, measured in the same run,
  * raw physics: control steps/s of the simulator alone.

Usage::

    python benchmarks/bench_env.py [--steps 2000] [--skill grasp_cube] [--size 64]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from ppl_rl.envs import make_env  # noqa: E402


def _rollout_rate(env, steps: int) -> float:
    env.rollout(50, break_when_any_done=False)  # warm-up
    t0 = time.perf_counter()
    done = 0
    while done < steps:
        # break_when_any_done=False: TorchRL resets finished episodes itself, as a collector does.
        td = env.rollout(min(500, steps - done), break_when_any_done=False)
        done += td.shape[0]
    return done / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description="Tabletop env speed")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--skill", default="grasp_cube")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--renders", type=int, default=1000)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)

    env = make_env(skill=args.skill, image_size=args.size, seed=0)
    rate_render = _rollout_rate(env, args.steps)
    env_nr = make_env(skill=args.skill, render=False, seed=0)
    rate_norender = _rollout_rate(env_nr, args.steps)

    # Render-only comparison on the same scene and state, interleaved to share machine load.
    env.reset()
    bare = mujoco.Renderer(env.sim.model, args.size, args.size)
    frame = np.empty((args.size, args.size, 3), dtype=np.uint8)
    t_bare = t_env = 0.0
    for _ in range(5):
        n = args.renders // 5
        t0 = time.perf_counter()
        for _ in range(n):
            bare.update_scene(env.sim.data, camera="agentview")
            bare.render(out=frame)
        t_bare += time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(n):
            env._render_image()
        t_env += time.perf_counter() - t0
    bare.close()

    # Physics alone: control steps (n_substeps mj_steps + action bookkeeping) per second.
    sim = env_nr.sim
    action = np.zeros(4)
    t0 = time.perf_counter()
    for _ in range(args.steps):
        sim.apply_action(action)
    rate_physics = args.steps / (time.perf_counter() - t0)

    print(f"skill={args.skill} image={args.size}x{args.size} n_substeps={env.n_substeps} "
          f"(control {1 / (env.n_substeps * env.sim.model.opt.timestep):.0f} Hz)")
    print(f"env steps/s, render {args.size}px (rollout)  : {rate_render:8.0f}   (goal >= 1000)")
    print(f"env steps/s, render=False (rollout)     : {rate_norender:8.0f}")
    print(f"sim control steps/s (physics only)      : {rate_physics:8.0f}")
    print(f"bare mujoco.Renderer renders/s          : {args.renders / t_bare:8.0f}")
    print(f"env render path renders/s               : {args.renders / t_env:8.0f}")
    print(f"render ratio env/bare                   : {t_bare / t_env:8.2f}   (goal >= 0.7)")


if __name__ == "__main__":
    main()
