"""Running a study's grid of runs K at a time, each pinned to its own cores or GPU.

Every run of the grid is an ordinary main-job process (``recipes/ppl_continual.py``) in its own
run folder, so a study stopped anywhere resumes run by run, as a one-at-a-time study does. Runs
that share a pre-training (:func:`~ppl_rl.lifelong.strategies.pretraining_kin`) are ordered: a run
whose pre-training comes from another run of the grid starts once that run's pre-training has
finished (``pretrain_from``), not before, and not after the whole source run.

Pinning (:func:`slot_environment`): on the CPU the machine's cores are split into K equal sets,
each run gets one (``sched_setaffinity`` and as many torch threads); with ``device=cuda`` run
slot ``i`` sees GPU ``i`` alone (``CUDA_VISIBLE_DEVICES``). A run's numbers depend on its thread
count (CPU reductions), so a study at ``study.parallel=2`` on 2 cores is not bit-identical to one
at ``study.parallel=1``, which gives each run both cores.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from tqdm.auto import tqdm

from ppl_rl.lifelong.pretraining import finished_pretraining_at

__all__ = ["PlannedRun", "run_grid", "slot_environment"]


@dataclass
class PlannedRun:
    """One run of a study's grid.

    Attributes:
        method: the method.
        seed: the seed.
        run_dir: its run folder.
        args: its overrides for the main job (method, seed, run folder and the study's own).
        pretrain_from: the run folder whose finished pre-training it copies, or ``None``.
        waits_for: the run of this grid that pre-trains for it (it starts once that run's
            pre-training has finished), or ``None``.
    """

    method: str
    seed: int
    run_dir: Path
    args: list[str]
    pretrain_from: Path | None = None
    waits_for: PlannedRun | None = None
    log: Path | None = field(default=None, repr=False)

    @property
    def name(self) -> str:
        return self.run_dir.name

    def command(self, script: Path) -> list[str]:
        extra = [f"pretrain_from={self.pretrain_from}"] if self.pretrain_from else []
        return [sys.executable, str(script), *self.args, *extra, "quiet=true"]


def slot_environment(slot: int, parallel: int, device: str, cores: list[int] | None = None) -> tuple[dict, list[int]]:
    """The environment variables and CPU cores of run slot ``slot`` out of ``parallel``.

    Args:
        slot: the slot (``0 <= slot < parallel``).
        parallel: runs at a time.
        device: the runs' ``device`` setting (``cpu`` or ``cuda``).
        cores: the cores to share (default: this process's affinity).

    Returns:
        ``(env, cores)``: the variables to set (thread counts; ``CUDA_VISIBLE_DEVICES`` on GPUs)
        and the cores the run is pinned to.

    Raises:
        ValueError: more slots than cores (CPU) or than GPUs (``cuda``).
    """
    cores = sorted(os.sched_getaffinity(0)) if cores is None else sorted(cores)
    if str(device).startswith("cuda"):
        import torch

        n = torch.cuda.device_count()
        if parallel > n:
            raise ValueError(f"study.parallel={parallel} with device={device}: this machine has {n} GPU(s); "
                             "one run per GPU")
        per = max(1, len(cores) // parallel)
        mine = cores[slot * per:(slot + 1) * per]
        return {"CUDA_VISIBLE_DEVICES": str(slot), "OMP_NUM_THREADS": str(len(mine))}, mine
    if parallel > len(cores):
        raise ValueError(f"study.parallel={parallel}: this process may use {len(cores)} core(s); "
                         "at most one run per core")
    per = len(cores) // parallel
    mine = cores[slot * per:(slot + 1) * per]
    return {"OMP_NUM_THREADS": str(len(mine)), "MKL_NUM_THREADS": str(len(mine))}, mine


def run_grid(planned: list[PlannedRun], parallel: int, device: str, script: Path, log_dir: Path,
             poll_s: float = 0.25, progress: bool = True) -> list[PlannedRun]:
    """Runs ``planned`` as subprocesses, ``parallel`` at a time, in order as they become ready.

    A run is ready when it waits for nothing, or when the run it waits for has finished its
    pre-training. Each run's output goes to ``<log_dir>/<run name>.log``. A finished run
    (``results.json`` present) is started too: the main job returns its results at once.

    ``poll_s``: seconds between two looks at the runs (a few ``poll``/``stat`` calls, so short: a
    run that is ready starts, and the grid ends, at most that long after it could).

    Returns:
        The runs, in the order given.

    Raises:
        RuntimeError: some runs failed (or could not start because the run they wait for
            failed); the message names each with its log. The other runs are finished first.
    """
    log_dir.mkdir(parents=True, exist_ok=True)
    pending = list(planned)
    running: dict[int, tuple[PlannedRun, subprocess.Popen]] = {}
    failed: dict[str, str] = {}
    bar = tqdm(total=len(planned), desc="study runs", disable=not progress)
    try:
        while pending or running:
            for slot, (run, proc) in list(running.items()):
                if proc.poll() is not None:
                    del running[slot]
                    bar.update(1)
                    if proc.returncode:
                        failed[run.name] = f"exit status {proc.returncode}, log {run.log}"
            for run in list(pending):
                if run.waits_for is not None and run.waits_for.name in failed:
                    pending.remove(run)
                    bar.update(1)
                    failed[run.name] = f"not started: {run.waits_for.name} failed"
            free = [i for i in range(parallel) if i not in running]
            for run in list(pending):
                if not free:
                    break
                if run.waits_for is not None and not finished_pretraining_at(run.waits_for.run_dir):
                    continue
                slot = free.pop(0)
                env, cores = slot_environment(slot, parallel, device)
                run.log = log_dir / f"{run.name}.log"
                with open(run.log, "ab") as log:
                    proc = subprocess.Popen(run.command(script), env={**os.environ, **env}, stdout=log,
                                            stderr=subprocess.STDOUT)
                # Pinned before the child has imported torch (its threads inherit the affinity).
                os.sched_setaffinity(proc.pid, cores)
                running[slot] = (run, proc)
                pending.remove(run)
                bar.set_postfix_str(", ".join(r.name for r, _ in running.values()))
            if pending or running:
                time.sleep(poll_s)
    finally:
        bar.close()
        for _, proc in running.values():  # interrupted: the runs resume when the study is run again
            proc.terminate()
    if failed:
        raise RuntimeError("study runs failed:\n  " + "\n  ".join(f"{k}: {v}" for k, v in failed.items()))
    return planned
