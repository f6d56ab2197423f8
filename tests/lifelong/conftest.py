"""The fast lifelong configuration on which policies succeed on some episodes, and its runs.

The ``smoke`` profile trains too little for any episode to succeed: every success rate is 0.0, so
a wrong resume (``best_segment`` always 0), or an old skill that acts differently, is invisible in
its results. :data:`FAST` adds, by overrides only, easy skills, more steps and evaluation episodes
so that success rates are neither all 0 nor all 1 and the kept FWT checkpoint is not always the
first. The runs are made once per test session (the ``fast`` fixture) and shared by
``test_resume.py``, ``test_retention.py``, ``test_replay_old_skills.py``, ``test_study_parallel.py``
and ``test_ddp_resume.py`` (its demos). One finished smoke-profile LoRA run (``smoke_lora``) is
shared by ``test_loop.py`` and ``test_run_folders.py``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

#: The fast configuration: the smoke model and budget scale, on the skills it learns in seconds
#: (press_button, close_drawer: fixed or nearly fixed targets) at a higher backbone learning rate,
#: with more steps, checkpoints and evaluation episodes. Measured with one torch thread (as the
#: tests run it; seed 0; successes out of 8 episodes per checkpoint; ``runs/fastprobe``-style: each
#: method's fast run with the demos collected, 8 + 6 episodes per skill):
#:
#: ====== ==================================  ==============================  ==============
#: method pre-training close/press             FWT push_pot_handle (seg)       FWT open_drawer
#: ====== ==================================  ==============================  ==============
#: lora   3 / 8, 0 / 8 (backbone, shared/er)   0, 0, 0                         0, 0, 0
#: er     (copied from lora: pretrain_from)    0, 0, 3 (best segment 2)        0, 0, 0
#: ppl    2 / 8, 1 / 8 (scoped)                2, 4, 3 (best segment 1)        0, 0, 0
#: ====== ==================================  ==============================  ==============
#:
#: 100 lifelong steps in 2 checkpoints kept the first checkpoint in every stage of the three runs
#: (ppl 1, 1 on push_pot_handle, the others 0): nothing for a wrong resume of ``best_segment`` to
#: change, and a margin of one episode had kept it informative before. 200 steps in 2 checkpoints
#: left ppl at 3, 3 (er 0, 3). With 3 checkpoints two of the runs keep a later one.
#: ``test_resume.test_fast_config_is_informative`` checks that these runs stay informative.
FAST = [
    "profile=smoke",
    "data.pretrain_skills=[press_button,close_drawer]",
    "data.lifelong_skills=[push_pot_handle,open_drawer]",
    "data.pretrain_episodes=8",
    "data.lifelong_episodes=6",
    "train.batch_size=16",
    "train.pretrain_steps=300",
    "train.lifelong_steps=200",
    "train.lr_backbone=3e-3",
    "train.lr_prompt=1e-3",
    "train.warmup_steps=20",
    "eval.episodes=8",
    "eval.checkpoints_per_stage=3",
    "text_encoder=tiny-clip",
]
#: Methods whose fast runs copy the pre-training of another's (same pre-training family): it
#: is the same computation, run once.
PRETRAIN_FROM = {"er": "lora", "ppl_delta": "ppl", "ppl_prefix": "ppl"}
#: Fast runs of a method with other lifelong settings, by name: (method, overrides). ``ppl`` is the
#: default (weight deltas mixed by ``1 / n``); ``ppl_delta`` mixes them by the components' weights,
#: ``ppl_prefix`` has none (the prompts and state maps of the earlier default).
VARIANTS = {"ppl_delta": ("ppl", ["prompt.delta_mix=alpha"]),
            "ppl_prefix": ("ppl", ["prompt.delta_rank=0"])}


def comparable(results: dict) -> dict:
    """Results without what legitimately differs between two runs: wall times and the folder."""

    def strip(obj):
        if isinstance(obj, dict):
            return {k: strip(v) for k, v in obj.items()
                    if k not in ("wall_time_s", "train_s", "run_dir", "videos")}
        if isinstance(obj, list):
            return [strip(v) for v in obj]
        return obj

    return strip(json.loads(json.dumps(results)))


def journal(run_dir: Path) -> dict:
    """The ``done`` mapping of the run's ``state.json`` (``{}`` before it exists)."""
    state = Path(run_dir) / "state.json"
    for _ in range(20):
        try:
            return json.loads(state.read_text())["done"]
        except FileNotFoundError:
            return {}
        except json.JSONDecodeError:  # never a torn file (atomic replace), but be safe
            time.sleep(0.01)
    raise RuntimeError(f"{state} does not parse")


def recipe_env() -> dict:
    """The subprocess environment: this checkout first, and this process's thread count (CPU
    reductions, hence the bits, depend on it)."""
    import torch

    return dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
                OMP_NUM_THREADS=str(torch.get_num_threads()), MKL_NUM_THREADS=str(torch.get_num_threads()))


def recipe(args: list[str], nproc: int = 1) -> list[str]:
    """The main job's command; with ``nproc > 1`` launched by torchrun (DDP over gloo)."""
    script = [str(ROOT / "recipes" / "ppl_continual.py"), *args, "quiet=true"]
    if nproc > 1:
        return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}", *script]
    return [sys.executable, *script]


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # the process ended meanwhile
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def _kill_tree(proc: subprocess.Popen) -> None:
    """SIGKILLs ``proc`` and every process below it, and waits until they are gone. torchrun starts
    each rank in a session of its own, so killing the launcher's process group would leave the
    ranks running (and writing the run folder while the test resumes it)."""
    pids = [proc.pid, *_descendants(proc.pid)]
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait(timeout=60)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and any(Path(f"/proc/{pid}").exists() and
                                              "Z" not in _state(pid) for pid in pids[1:]):
        time.sleep(0.05)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "Z"


def run_until_killed(args: list[str], run_dir: Path, after: str, timeout: float = 600, nproc: int = 1) -> dict:
    """Runs the recipe with ``args`` as a subprocess and kills it (SIGKILL) as soon as the journal
    step ``after`` is done; returns the journal as the kill left it. ``nproc > 1``: a torchrun
    launch, every process of which is killed.

    The kill point is chosen by the journal, not by time: the step is done, and the phase it
    belongs to is not (asserted), so the resumed run has to go on from that step's checkpoint.
    """
    log = open(run_dir.parent / f"{run_dir.name}.stderr", "ab")  # a file: a full pipe would block the run
    proc = subprocess.Popen(recipe(args, nproc), env=recipe_env(), stdout=subprocess.DEVNULL, stderr=log,
                            start_new_session=True)
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if after in journal(run_dir):
                break
            time.sleep(0.02)
        if proc.poll() is not None:
            log.flush()
            err = (run_dir.parent / f"{run_dir.name}.stderr").read_text(errors="replace")[-3000:]
            raise AssertionError(f"the run ended (rc {proc.returncode}) before {after} could be killed:\n{err}")
        _kill_tree(proc)
    finally:
        if proc.poll() is None:
            _kill_tree(proc)
        log.close()
    done = journal(run_dir)
    assert after in done, f"killed before {after}"
    phase = after.split("/")[0]
    assert f"{phase}/train" not in done, f"the run finished {phase} before it could be killed"
    assert not (run_dir / "results.json").exists()
    return done


class FastRuns:
    """The session's fast runs and the helpers of the tests that use them (the ``fast`` fixture).

    Attributes:
        root: folder of the runs; their demonstrations are shared (``<root>/demos``).
        overrides: :data:`FAST`.
    """

    overrides = FAST
    comparable = staticmethod(comparable)
    journal = staticmethod(journal)
    run_until_killed = staticmethod(run_until_killed)

    def __init__(self, root: Path) -> None:
        self.root = root
        self._made: dict[str, dict] = {}

    def args(self, method: str, run_dir: Path | None = None) -> list[str]:
        """The overrides of a fast run of ``method`` in ``run_dir`` (default ``<root>/<method>``)."""
        base, extra = VARIANTS.get(method, (method, []))
        args = [*FAST, f"method={base}", *extra, f"run_dir={run_dir or self.root / method}"]
        if method in PRETRAIN_FROM:
            args.append(f"pretrain_from={self.root / PRETRAIN_FROM[method]}")
        return args

    def config(self, method: str, run_dir: Path | None = None):
        from ppl_rl.config import load_config

        return load_config(self.args(method, run_dir))

    def run(self, method: str) -> tuple[Path, dict]:
        """``(run_dir, results)`` of the uninterrupted fast run of ``method``, made once per session
        in this process (one thread, as the subprocesses: :func:`recipe_env`)."""
        from ppl_rl.lifelong.loop import LifelongExperiment

        run_dir = self.root / method
        if method not in self._made:
            if method in PRETRAIN_FROM:
                self.run(PRETRAIN_FROM[method])
            LifelongExperiment(self.config(method), progress=False).run_all()
            self._made[method] = json.loads((run_dir / "results.json").read_text())
        return run_dir, self._made[method]


@pytest.fixture(scope="session")
def fast(tmp_path_factory) -> FastRuns:
    return FastRuns(tmp_path_factory.mktemp("fast"))



#: The smoke runs made once per session: PPL (``test_loop.py``, ``test_replay_old_skills.py``) and
#: LoRA with one video per entry (``test_loop.py``, ``test_run_folders.py``,
#: ``test_replay_old_skills.py``, and the reference of ``test_study_parallel.py``).
SMOKE_PPL = ["profile=smoke", "eval.episodes=2", "method=ppl"]
SMOKE_LORA = ["profile=smoke", "eval.episodes=2", "method=lora", "eval.videos=1"]


def _smoke_run(tmp_path_factory, name: str, args: list[str]) -> tuple[Path, dict]:
    from ppl_rl.config import load_config
    from ppl_rl.lifelong.loop import LifelongExperiment

    run_dir = tmp_path_factory.mktemp(f"smoke_{name}") / "runs" / name
    return run_dir, LifelongExperiment(load_config([*args, f"run_dir={run_dir}"]), progress=False).run_all()


@pytest.fixture(scope="session")
def smoke_ppl(tmp_path_factory) -> tuple[Path, dict]:
    """``(run_dir, results)`` of a finished :data:`SMOKE_PPL` run in ``<tmp>/runs/ppl`` (its demos in
    ``<tmp>/runs/demos``); ``results`` as ``run_all`` returned them. Tests read it, or copy it
    before they change it (``test_loop.py`` restores what it damages)."""
    return _smoke_run(tmp_path_factory, "ppl", SMOKE_PPL)


@pytest.fixture(scope="session")
def smoke_lora(tmp_path_factory) -> tuple[Path, dict]:
    """``(run_dir, results)`` of a finished :data:`SMOKE_LORA` run, as :func:`smoke_ppl`."""
    return _smoke_run(tmp_path_factory, "lora", SMOKE_LORA)
