"""One evaluation in the training process against the same evaluation spread over worker processes.

Prints, for one skill and ``--episodes`` seeded episodes of the default profile's PPL policy:
  * episodes/s, timed end to end (env builds included), of the one-process evaluation
    (:func:`ppl_rl.evaluation.evaluate_policy` over a batched env of ``min(--n-envs, episodes)``
    simulators, as ``eval.workers=1``) and of :func:`ppl_rl.evaluation.evaluate_policy_parallel`
    over each worker count of ``--workers`` (each process with its own batched env and
    ``cores // workers`` torch threads), side by side, with the speed-up over one process;
  * each pool's start (spawn and imports, paid once per run, not per evaluation; not in the
    episodes/s), and the size of the pickled policy sent per part;
  * whether every episode's success and action digest equal the one-process ones.

The policy has its initial weights (untrained: evaluation cost does not depend on the weights,
and its episodes run to the skill's horizon, the slowest case), with PPL's text-flow prompt
query, so the envs render 64 px images and compute DIS flow at every step.

Usage::

    python benchmarks/bench_eval_workers.py [--skill grasp_cube] [--episodes 20] [--workers 1,2,3]
        [--n-envs 25]

On a machine with other jobs running, the one-process figure with several torch threads suffers
most (its threads wait on each other while the cores are taken): set ``OMP_NUM_THREADS=1`` to see
the difference, and compare on an idle machine.
"""

from __future__ import annotations

import argparse
import functools
import os
import pickle
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch

from ppl_rl.builders import make_policy_env, make_text_encoder
from ppl_rl.config import load_config
from ppl_rl.envs import get_suite
from ppl_rl.evaluation import EvalWorkers, evaluate_policy, evaluate_policy_parallel, portable_policy
from ppl_rl.lifelong.strategies import initial_strategy


def _policy(skill: str, sid: int):
    cfg = load_config(["method=ppl", "text_encoder=tiny-clip"])
    torch.manual_seed(0)
    text = make_text_encoder(cfg)
    strategy = initial_strategy(cfg, text.embed_dim, {skill: sid}, state_dim=31, action_dim=4)
    assert strategy.reads_flow(cfg), "the benchmark measures PPL's text-flow query"
    return cfg, (lambda: strategy.eval_policy(text, skill, sid, mode="scoped"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--skill", default="grasp_cube")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--workers", default="1,2", help="comma-separated worker counts; 1: in this process")
    parser.add_argument("--n-envs", type=int, default=25, help="simulators per batched env, at most")
    args = parser.parse_args()
    counts = [int(w) for w in args.workers.split(",")]

    spec = get_suite("tabletop").skill(args.skill)
    cfg, make_policy = _policy(args.skill, spec.index)
    env_fn = functools.partial(make_policy_env, cfg, args.skill, with_flow=True)
    payload = len(pickle.dumps(portable_policy(make_policy(), [spec.instruction])))
    print(f"skill {args.skill} (horizon {spec.horizon}); {args.episodes} episodes; at most {args.n_envs} "
          f"simulators per env; {os.cpu_count()} cores, {torch.get_num_threads()} torch threads here")
    print(f"default-profile PPL policy (4 layers, width 128, text-flow query: 64 px rendering + DIS flow), "
          f"UNTRAINED initial weights; {payload / 1e6:.1f} MB pickled per part")

    # Timed end to end, env builds included: the workers build theirs inside the evaluation.
    t0 = time.perf_counter()
    env = env_fn(n_envs=min(args.n_envs, args.episodes))
    try:
        base = evaluate_policy(make_policy(), env, args.episodes, seed=0, skill=spec.index, progress=False)
    finally:
        env.close()
    rows = {1: (base, time.perf_counter() - t0, 0.0, torch.get_num_threads())}
    for w in counts:
        if w == 1:
            continue
        with EvalWorkers(w) as pool:
            pool.start()
            t0 = time.perf_counter()
            res = evaluate_policy_parallel(make_policy(), env_fn, args.episodes, seed=0, skill=spec.index,
                                           workers=pool, n_envs=args.n_envs, instructions=[spec.instruction],
                                           progress=False)
            rows[w] = (res, time.perf_counter() - t0, pool.start_s, pool.threads)
    print(f"{'workers':>8} {'threads':>8} {'episodes/s':>11} {'wall s':>8} {'speed-up':>9} {'start s':>8}"
          "  same")
    for w, (r, wall, start, threads) in rows.items():
        if w not in counts:
            continue
        same = r.successes == base.successes and r.action_digests == base.action_digests
        label = "1 (here)" if w == 1 else str(w)
        print(f"{label:>8} {threads:>8} {args.episodes / wall:11.2f} {wall:8.1f} "
              f"{rows[1][1] / wall:8.2f}x {start:8.1f}  {same}")


if __name__ == "__main__":
    main()
