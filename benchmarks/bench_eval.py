"""Batched evaluation against one episode at a time, same policy, in one run.

Prints:
  * episodes/s of :func:`ppl_rl.evaluation.evaluate_policy` over ``--episodes`` seeded episodes,
    one at a time (one ``TabletopEnv``, a batch of one) and batched (``SkillBatchEnv`` of
    ``--n-envs`` simulators, one policy call per chunk for all of them), with their ratio, and
    whether every episode's success and action digest agree between the two. For a policy that
    reads the flow, both with the flow computed by the env at every step (``eager``) and by the
    policy when it plans a chunk (``deferred``, ``make_policy_env(defer_flow=True)``), and the
    same with only the frames read when the policy plans rendered (``deferred+lazy``,
    ``lazy_render=True``: what the evaluator runs), each row's ratio to the eager one-at-a-time
    row too;
  * env steps/s with 64 px rendering and random actions: ``TabletopEnv.rollout``, TorchRL's
    ``SerialEnv`` of N ``TabletopEnv`` and ``SkillBatchEnv`` (steps of all elements counted),
    per core used (``torch.get_num_threads()``).

The policies are the default profile's PPL policy (4 layers, width 128, text-flow prompt query:
64 px rendering and DIS flow every step, or once per chunk) and multitask diffusion transformer (no images) with
their initial weights: evaluation cost does not depend on what the weights are, and episodes then
run to the skill's horizon (the slowest case).

Usage::

    python benchmarks/bench_eval.py [--episodes 20] [--n-envs 20] [--skill grasp_cube] [--method ppl,multitask]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
from torchrl.envs import SerialEnv

from ppl_rl.builders import make_policy_env, make_text_encoder
from ppl_rl.config import load_config
from ppl_rl.envs import make_env
from ppl_rl.evaluation import evaluate_policy
from ppl_rl.lifelong.strategies import initial_strategy


def _policy(method: str, skill: str):
    cfg = load_config([f"method={method}", "text_encoder=tiny-clip"])
    torch.manual_seed(0)
    text = make_text_encoder(cfg)
    strategy = initial_strategy(cfg, text.embed_dim, {skill: 0}, state_dim=31, action_dim=4)
    mode = "scoped" if strategy.uses_prompts else "open"
    flow = getattr(strategy, "query", None) is not None and strategy.query.uses_flow
    return cfg, (lambda: strategy.eval_policy(text, skill, 0, mode=mode)), flow


def _timed_rollout(env, steps: int) -> tuple[float, float]:
    """(env steps per wall second, env steps per CPU second of this process)."""
    env.rollout(2)
    w0, c0 = time.perf_counter(), time.process_time()
    td = env.rollout(steps, break_when_any_done=False)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    return td.numel() / wall, td.numel() / cpu


def _env_rates(skill: str, n_envs: int, steps: int) -> dict[str, tuple[float, float]]:
    out = {}
    env = make_env(skill=skill, image_size=64)
    out["TabletopEnv.rollout"] = _timed_rollout(env, steps)
    env.close()
    serial = SerialEnv(n_envs, lambda: make_env(skill=skill, image_size=64))
    out[f"SerialEnv x{n_envs}"] = _timed_rollout(serial, max(steps // n_envs, 10))
    serial.close()
    batch = make_env(skill=skill, image_size=64, n_envs=n_envs)
    out[f"SkillBatchEnv x{n_envs}"] = _timed_rollout(batch, max(steps // n_envs, 10))
    batch.close()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--n-envs", type=int, default=20)
    parser.add_argument("--skill", default="grasp_cube")
    parser.add_argument("--method", default="ppl,multitask", help="comma-separated methods")
    parser.add_argument("--env-steps", type=int, default=2000)
    args = parser.parse_args()

    threads = torch.get_num_threads()
    print(f"skill {args.skill}; {args.episodes} episodes; {threads} torch threads; default-profile policy "
          "(4 layers, width 128), initial weights")
    for method in args.method.split(","):
        cfg, make_policy, flow = _policy(method, args.skill)
        rows = {}
        ways = ((("eager", False, False), ("deferred", True, False), ("deferred+lazy", True, True)) if flow
                else (("", False, False),))
        for way, defer, lazy in ways:
            for label, n_envs in (("one at a time", None), (f"batched, N={args.n_envs}", args.n_envs)):
                # Images only where the policy reads them (the flow of a text-flow query), every way.
                env = make_policy_env(cfg, args.skill, with_flow=flow, render=flow, n_envs=n_envs, defer_flow=defer,
                                      lazy_render=lazy)
                rows[f"{way} {label}".strip()] = evaluate_policy(make_policy(), env, args.episodes, seed=0, skill=0,
                                                                 progress=False)
                env.close()
        print(f"{method} ({'flow: 64 px rendering + DIS flow' if flow else 'no images'}):")
        base_label, base = next(iter(rows.items()))
        for label, r in rows.items():
            print(f"  {label:>34}: {r.episodes_per_s:7.2f} episodes/s  ({r.wall_time_s:6.1f} s, "
                  f"{sum(r.episode_lengths)} env steps)  {r.episodes_per_s / base.episodes_per_s:5.1f}x {base_label}")
        labels = list(rows)
        for one, batched in zip(labels[::2], labels[1::2]):
            print(f"  ratio {batched} / {one}: {rows[batched].episodes_per_s / rows[one].episodes_per_s:.1f}x")
        same = all(r.successes == base.successes and r.action_digests == base.action_digests for r in rows.values())
        print(f"  every episode's success and action digest equal across the {len(rows)} rows: {same}")
    print("env steps with 64 px rendering, random actions (the env loop runs on one core):")
    for label, (wall, cpu) in _env_rates(args.skill, args.n_envs, args.env_steps).items():
        print(f"  {label:>24}: {wall:8.0f} steps/s wall, {cpu:8.0f} steps per CPU second")


if __name__ == "__main__":
    main()
