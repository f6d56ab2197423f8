"""Data-parallel training (DDP, gloo on the CPU) against one process at the same global batch.

Prints, for ``--steps`` pre-training steps of the default profile's policy (``--method``) on the
same demonstrations from the same seeds:
  * the loss of every step for 1 and ``--nproc`` processes side by side (with N processes, the
    average of the ranks' losses: the global batch's), and the largest relative difference;
  * the largest difference between the parameters after the last step;
  * milliseconds per step for each, with ``--threads`` torch threads per process (a 2-process run
    on 2 cores gives each process one core: compare with ``--threads 1`` for one process too).

Usage::

    python benchmarks/bench_ddp.py [--steps 30] [--batch 64] [--nproc 2] [--threads 1] [--method multitask]
"""

from __future__ import annotations

import argparse
import os
import socket
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import torch
import torch.multiprocessing as mp

SKILLS = ["press_button", "close_drawer"]


def _overrides(args, demos: Path, run_dir: Path) -> list[str]:
    return [f"method={args.method}", "text_encoder=tiny-clip", f"data.pretrain_skills=[{','.join(SKILLS)}]",
            "data.lifelong_skills=[push_pot_handle]", f"train.batch_size={args.batch}",
            f"train.pretrain_steps={args.steps}", "eval.checkpoints_per_stage=1", f"data.root={demos}",
            f"data.pretrain_episodes={args.episodes}", f"data.lifelong_episodes={args.episodes}",
            f"run_dir={run_dir}"]


class _Losses:
    def __init__(self) -> None:
        self.values: list[float] = []

    def log_scalar(self, name: str, value: float, step: int | None = None) -> None:
        if name.startswith("train/"):
            self.values.append(value)


def _worker(rank: int, world: int, port: int, args, demos: str, out: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world), LOCAL_RANK=str(rank), MASTER_ADDR="127.0.0.1",
                      MASTER_PORT=str(port))
    torch.set_num_threads(args.threads)
    from ppl_rl import distributed
    from ppl_rl.config import load_config
    from ppl_rl.data.dataset import MultiSkillDataset
    from ppl_rl.lifelong.loop import LifelongExperiment
    from ppl_rl.lifelong.trainer import PhaseTrainer

    ctx = distributed.init_from_env("cpu")
    cfg = load_config(_overrides(args, Path(demos), Path(out) / f"run{world}"))
    exp = LifelongExperiment(cfg, progress=False)
    s = exp._open()
    losses = _Losses()
    trainer = PhaseTrainer(cfg, exp.run, losses, progress=False, log_every=1, ctx=ctx)
    sampler = MultiSkillDataset.from_datasets([exp.data.dataset(sk) for sk in SKILLS], seed=0)
    torch.manual_seed(1)
    groups = s.setup_pretrain()
    ctx.barrier()
    t0 = time.perf_counter()
    trainer.train("pretrain", s, groups, sampler, args.steps)
    seconds = time.perf_counter() - t0
    if ctx.is_main:
        torch.save({"losses": losses.values, "seconds": seconds,
                    "params": {n: p.detach().clone() for n, p in s.modules.named_parameters()}},
                   Path(out) / f"world{world}.pt")
    distributed.shutdown()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--nproc", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per process")
    parser.add_argument("--method", default="multitask")
    parser.add_argument("--episodes", type=int, default=5, help="demonstrations per skill")
    args = parser.parse_args()

    from ppl_rl.data.collect import collect_demos

    with tempfile.TemporaryDirectory() as tmp:
        demos = Path(tmp) / "demos"
        collect_demos(suite="tabletop", skills=SKILLS + ["push_pot_handle"], episodes=args.episodes, image_size=64,
                      seed=0, out=demos, progress=False)
        for world in (1, args.nproc):
            mp.start_processes(_worker, args=(world, _free_port(), args, str(demos), tmp), nprocs=world,
                               start_method="spawn")
        one, many = (torch.load(Path(tmp) / f"world{w}.pt", weights_only=False) for w in (1, args.nproc))
    l1, ln = torch.tensor(one["losses"]), torch.tensor(many["losses"])
    print(f"{args.method}, default profile, global batch {args.batch}, {args.threads} thread(s) per process")
    print(f"{'step':>5} {'1 process':>12} {f'{args.nproc} processes':>14}")
    for i, (a, b) in enumerate(zip(l1.tolist(), ln.tolist())):
        print(f"{i:>5} {a:>12.6f} {b:>14.6f}")
    rel = ((ln - l1).abs() / l1.abs().clamp_min(1e-12)).max().item()
    dparam = max((many["params"][n] - p).abs().max().item() for n, p in one["params"].items())
    print(f"largest relative loss difference: {rel:.2e}; largest parameter difference after "
          f"{args.steps} steps: {dparam:.2e}")
    ms1, msn = 1000 * one["seconds"] / args.steps, 1000 * many["seconds"] / args.steps
    print(f"ms/step: 1 process {ms1:.1f}, {args.nproc} processes {msn:.1f} (ratio {ms1 / msn:.2f}x)")


if __name__ == "__main__":
    main()
