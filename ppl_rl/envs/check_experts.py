"""Measures the scripted experts' success rate per skill.

Usage::

    python -m ppl_rl.envs.check_experts --episodes 100 [--suite tabletop|metaworld] [--skills a b]
        [--noise 0.1] [--render]

Checks the skills of the suite's split (pre-training and lifelong skills) unless ``--skills``
names others. Prints one line per skill: success rate, mean/max episode length, horizon. Exits
with status 1 when a skill's rate is below ``--min-success`` (default 0.95), with status 2 when
the suite cannot run here (``--suite metaworld`` without Meta-World installed).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")


def check_skill(suite: str, skill: str, episodes: int, noise: float, render: bool, seed: int = 0
                ) -> dict:
    """Runs ``episodes`` seeded expert episodes of one skill.

    Args:
        suite: suite name.
        skill: skill name.
        episodes: number of episodes (initial states from ``env.set_seed(seed)``).
        noise: expert action noise.
        render: whether the env renders images (slower; success does not depend on it).
        seed: env and expert seed.

    Returns:
        A dict with ``success_rate``, ``mean_len``, ``max_len``, ``horizon``, ``seconds``.
    """
    import torch

    from ppl_rl import keys
    from ppl_rl.envs import make_env, make_expert

    env = make_env(suite=suite, skill=skill, render=render, seed=seed)
    expert = make_expert(env, seed=seed, noise=noise)
    successes, lengths, failed = [], [], []
    t0 = time.perf_counter()
    with torch.no_grad():
        for _ in range(episodes):
            td = env.rollout(env.skill.horizon, policy=expert, break_when_any_done=True)
            successes.append(bool(td["next", keys.SUCCESS].any()))
            if not successes[-1]:
                failed.append(len(successes) - 1)
            lengths.append(td.shape[0])
    env.close()
    return {
        "success_rate": sum(successes) / episodes,
        "mean_len": sum(lengths) / episodes,
        "max_len": max(lengths),
        "horizon": env.skill.horizon,
        "seconds": time.perf_counter() - t0,
        "failed_episodes": failed,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="tabletop", help="a suite, or libero (then --libero-suite)")
    parser.add_argument("--libero-suite", default="libero_goal", help="the LIBERO benchmark of --suite libero")
    parser.add_argument("--skills", nargs="*", default=None, help="default: the suite's split")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--noise", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--render", action="store_true")
    parser.add_argument("--min-success", type=float, default=0.95)
    args = parser.parse_args(argv)

    import torch

    from ppl_rl.envs import get_suite, suite_entry
    from ppl_rl.errors import ConfigError

    torch.set_num_threads(1)
    try:
        if args.suite == "libero":  # as env.suite=libero: the benchmark env.libero_suite names
            from ppl_rl.config import resolve_suite

            args.suite = resolve_suite(argparse.Namespace(suite="libero", libero_suite=args.libero_suite), "--")
        suite = get_suite(args.suite)
        names = args.skills or [*suite.pretrain_skills, *suite.lifelong_skills]
        for name in names:
            suite.skill(name)
    except (KeyError, ModuleNotFoundError) as err:  # their messages say what is valid / what to install
        print(f"error: {err.args[0]}", file=sys.stderr)
        return 2
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    has_expert = suite_entry(args.suite).has_expert
    without = [n for n in names if has_expert is not None and not has_expert(n)]
    if without:  # nothing to measure: say so, once, rather than fail on each
        print(f"error: {args.suite} has no scripted expert for {without}; its demonstrations are imported "
              f"(recipes/import_hdf5.py)", file=sys.stderr)
        return 2
    ok = True
    width = max(22, *(len(n) for n in names))
    print(f"{'skill':<{width}} {'stage':<9} {'success':>8} {'mean_len':>9} {'max_len':>8} {'horizon':>8}")
    for name in names:
        r = check_skill(args.suite, name, args.episodes, args.noise, args.render, args.seed)
        ok &= r["success_rate"] >= args.min_success
        print(f"{name:<{width}} {suite.skill(name).stage:<9} {r['success_rate']:>8.2f} {r['mean_len']:>9.1f} "
              f"{r['max_len']:>8d} {r['horizon']:>8d}   ({r['seconds']:.0f} s)"
              + (f"  failed episodes: {r['failed_episodes']}" if r["failed_episodes"] else ""), flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
