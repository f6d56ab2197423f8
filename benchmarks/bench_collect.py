"""Demo-collection throughput (render + flow + storage) and dataset sampling time.

Usage::

    python benchmarks/bench_collect.py                       # grasp_cube, 5 episodes, 64x64
    python benchmarks/bench_collect.py skill=open_drawer episodes=10 image_size=84 batch_size=64

Prints steps/s of the whole collection, the share spent in the env rollout and in optical flow,
and the time per ``DemoDataset.sample(batch_size)`` (with and without images).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import tempfile
import time

import torch
from omegaconf import OmegaConf

from ppl_rl.data import DemoDataset, collect_demos, flow_of_episode
from ppl_rl.data.collect import rollout_episode
from ppl_rl.keys import IMAGE


def main() -> None:
    cfg = OmegaConf.merge(
        OmegaConf.create({"suite": "tabletop", "skill": "grasp_cube", "episodes": 5, "image_size": 64, "seed": 0,
                          "batch_size": 64, "n_obs_steps": 2, "horizon": 16, "repeats": 200, "flow_backend": "dis"}),
        OmegaConf.from_cli(),
    )
    torch.set_num_threads(1)
    from ppl_rl.envs import get_suite, make_env, make_expert

    with tempfile.TemporaryDirectory() as out:
        t0 = time.perf_counter()
        summary = collect_demos(cfg.suite, [cfg.skill], cfg.episodes, cfg.image_size, cfg.seed, out,
                                flow_backend=cfg.flow_backend, progress=False)[cfg.skill]
        total = time.perf_counter() - t0
        print(f"collect {cfg.skill} {cfg.image_size}x{cfg.image_size}: {summary.n_episodes} episodes, "
              f"{summary.n_steps} steps, {summary.attempts} attempts in {total:.2f} s -> "
              f"{summary.n_steps / total:.0f} stored steps/s (env build, rollout, flow, storage, checksum)")

        # Breakdown on one episode: rollout (physics + rendering) vs optical flow.
        spec = get_suite(cfg.suite).skill(cfg.skill)
        env = make_env(suite=cfg.suite, skill=cfg.skill, image_size=cfg.image_size, render=True)
        t0 = time.perf_counter()
        td = rollout_episode(env, make_expert(env, seed=1), 1, spec.horizon)
        t_roll = time.perf_counter() - t0
        t0 = time.perf_counter()
        flow_of_episode(td.get(IMAGE), cfg.flow_backend)
        t_flow = time.perf_counter() - t0
        n = td.batch_size[0]
        print(f"  rollout with rendering: {n / t_roll:.0f} steps/s; flow ({cfg.flow_backend}): "
              f"{n / t_flow:.0f} frames/s ({1e3 * t_flow / n:.2f} ms/frame)")
        env.close()

        for with_image in (False, True):
            ds = DemoDataset(out, cfg.skill, n_obs_steps=cfg.n_obs_steps, horizon=cfg.horizon, suite=cfg.suite,
                             seed=0, with_image=with_image)
            ds.sample(cfg.batch_size)  # warm-up (sampler caches the trajectory bounds)
            t0 = time.perf_counter()
            for _ in range(cfg.repeats):
                ds.sample(cfg.batch_size)
            dt = (time.perf_counter() - t0) / cfg.repeats
            print(f"sample batch {cfg.batch_size} (n_obs={cfg.n_obs_steps}, horizon={cfg.horizon}, "
                  f"images={with_image}): {1e3 * dt:.2f} ms/batch")


if __name__ == "__main__":
    main()
