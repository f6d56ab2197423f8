"""Speed of the tabletop env on one core.

Prints:
  * env steps/s with 64x64 rendering (``env.rollout`` with random actions: TorchRL's own loop),
  * env steps/s with ``render=False``,
  * rendering speed inside the env (the env's per-step render path, lights included) as a ratio
    to a bare ``mujoco.Renderer`` loop on the same scene, measured in the same run,
  * raw physics: control steps/s of the simulator alone.

Usage::

    python benchmarks/bench_env.py [--steps 500] [--rounds 5] [--skill grasp_cube] [--size 64]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import torch

from ppl_rl.envs import make_env


def _rollout_rate(env, steps: int) -> float:
    t0 = time.perf_counter()
    # break_when_any_done=False: TorchRL resets finished episodes itself, as a collector does.
    td = env.rollout(steps, break_when_any_done=False)
    return td.shape[0] / (time.perf_counter() - t0)


def _step_rate(env, steps: int) -> float:
    """``env.step`` alone (no rollout bookkeeping, fixed action), resetting at episode ends."""
    td = env.reset()
    td.set("action", torch.zeros(env.action_dim))
    t0 = time.perf_counter()
    for _ in range(steps):
        out = env.step(td)
        if out["next", "done"].item():
            env.reset()
    return steps / (time.perf_counter() - t0)


def _render_rates(env, bare: mujoco.Renderer, frame: np.ndarray, n: int) -> tuple[float, float]:
    t0 = time.perf_counter()
    for _ in range(n):
        bare.update_scene(env.sim.data, camera="agentview")
        bare.render(out=frame)
    t_bare = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(n):
        env._render_image()
    t_env = time.perf_counter() - t0
    return n / t_bare, n / t_env


def main() -> None:
    parser = argparse.ArgumentParser(description="Tabletop env speed")
    parser.add_argument("--steps", type=int, default=500, help="env steps per round and setting")
    parser.add_argument("--renders", type=int, default=300, help="renders per round and setting")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--skill", default="grasp_cube")
    parser.add_argument("--size", type=int, default=64)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)

    env = make_env(skill=args.skill, image_size=args.size, seed=0)
    env_nr = make_env(skill=args.skill, render=False, seed=0)
    bare = mujoco.Renderer(env.sim.model, args.size, args.size)
    frame = np.empty((args.size, args.size, 3), dtype=np.uint8)
    env.rollout(50), env_nr.rollout(50)  # warm-up
    # The machine is shared: settings are interleaved in rounds and the best round is kept for
    # each, so that every figure is measured under the same (least) interference.
    best = {"render": 0.0, "norender": 0.0, "step_render": 0.0, "bare": 0.0, "env_render": 0.0, "ratio": 0.0, "physics": 0.0}
    action = np.zeros(4)
    for _ in range(args.rounds):
        best["render"] = max(best["render"], _rollout_rate(env, args.steps))
        best["norender"] = max(best["norender"], _rollout_rate(env_nr, args.steps))
        best["step_render"] = max(best["step_render"], _step_rate(env, args.steps))
        env.reset()
        r_bare, r_env = _render_rates(env, bare, frame, args.renders)
        best["bare"], best["env_render"] = max(best["bare"], r_bare), max(best["env_render"], r_env)
        best["ratio"] = max(best["ratio"], r_env / r_bare)
        t0 = time.perf_counter()
        for _ in range(args.steps):
            env_nr.sim.apply_action(action)
        best["physics"] = max(best["physics"], args.steps / (time.perf_counter() - t0))
    bare.close()

    print(f"skill={args.skill} image={args.size}x{args.size} n_substeps={env.n_substeps} "
          f"(control {1 / (env.n_substeps * env.sim.model.opt.timestep):.0f} Hz), "
          f"best of {args.rounds} rounds, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"env steps/s, render {args.size}px (rollout)  : {best['render']:8.0f}   (goal >= 1000)")
    print(f"env steps/s, render {args.size}px (env.step)  : {best['step_render']:8.0f}")
    print(f"env steps/s, render=False (rollout)     : {best['norender']:8.0f}")
    print(f"sim control steps/s (physics only)      : {best['physics']:8.0f}")
    print(f"bare mujoco.Renderer renders/s          : {best['bare']:8.0f}")
    print(f"env render path renders/s               : {best['env_render']:8.0f}")
    print(f"render ratio env/bare (same round)      : {best['ratio']:8.2f}   (goal >= 0.7)")


if __name__ == "__main__":
    main()
