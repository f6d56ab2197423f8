"""One evaluation spread over worker processes, with the one-process result bit for bit.

Episode ``e`` of an evaluation starts from its own seeded initial state and draws its diffusion
noise from a generator seeded with its episode seed (:func:`~ppl_rl.evaluation.evaluate_policy`),
so its success, length and actions depend neither on the episodes beside it nor on the process
that runs it. :func:`evaluate_policy_parallel` splits the episode list into contiguous parts, runs
each part in a worker process through the same engine (``evaluate_policy(..., episodes=part)``
over that worker's own batched env) and puts the parts' episodes end to end
(:meth:`~ppl_rl.evaluation.EvalResult.from_episodes`).

What travels to a worker, per part: the policy, pickled once per evaluation (a few MB for the
default profile), with every :class:`~ppl_rl.modules.text.TextEmbedding` in it replaced by a
table of the embeddings of the instructions it will see
(:meth:`~ppl_rl.modules.text.TextEmbedding.frozen_table`, the same tensors bit for bit): the
encoder is a transformer of up to ~90 MB. The env does not travel: a worker builds it from
``env_fn`` (a picklable factory, e.g. ``functools.partial(make_policy_env, cfg, skill)``) and
closes it after its part.

The processes (:class:`EvalWorkers`) are spawned, not forked (a fork would copy the training
process's threads mid-flight), once: a process start with its imports takes seconds, so a pool
is started at its first evaluation and serves every later one until :meth:`EvalWorkers.close`
(or interpreter exit). Each worker runs ``cores // workers`` torch threads, with ``MUJOCO_GL``
(the parent's, else ``egl``) and ``HF_HUB_OFFLINE=1`` in its environment from its first
instruction: they are set in the environment the process is spawned with, because unpickling
anything of ``ppl_rl`` imports ``torchrl.envs``, which imports MuJoCo, which reads ``MUJOCO_GL``
at import.

Example:
    >>> from functools import partial
    >>> env_fn = partial(make_policy_env, cfg, "press_button")  # doctest: +SKIP
    >>> with EvalWorkers(2) as pool:  # doctest: +SKIP
    ...     res = evaluate_policy_parallel(policy, env_fn, 50, seed=0, skill=3, workers=pool,
    ...                                    instructions=["press the button"])
"""

from __future__ import annotations

import atexit
import concurrent.futures
import contextlib
import copy
import multiprocessing
import os
import pickle
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures.process import BrokenProcessPool
from typing import Any

import torch
from torch import nn
from torchrl.envs import EnvBase
from tqdm.auto import tqdm

from ppl_rl.evaluation.evaluate import EvalResult, Policy, evaluate_policy

__all__ = [
    "EvalWorkers",
    "UnpicklablePolicyError",
    "evaluate_policy_parallel",
    "portable_policy",
    "split_episodes",
]

#: Environment of the worker processes (``MUJOCO_GL`` is added: the parent's, else ``egl``).
WORKER_ENVIRON = {"HF_HUB_OFFLINE": "1"}
#: How long a starting worker waits for the others before it serves alone.
_READY_TIMEOUT_S = 300.0


class UnpicklablePolicyError(TypeError):
    """The policy cannot be sent to worker processes; the message names the part that does not pickle."""


def split_episodes(n_episodes: int, parts: int) -> list[range]:
    """``range(n_episodes)`` in ``min(parts, n_episodes)`` contiguous parts, sizes within one.

    Example:
        >>> split_episodes(7, 3)
        [range(0, 3), range(3, 5), range(5, 7)]
    """
    if n_episodes <= 0 or parts <= 0:
        raise ValueError(f"split_episodes needs n_episodes > 0 and parts > 0, got {n_episodes}, {parts}.")
    parts = min(parts, n_episodes)
    size, extra = divmod(n_episodes, parts)
    bounds = [0]
    for i in range(parts):
        bounds.append(bounds[-1] + size + (i < extra))
    return [range(a, b) for a, b in zip(bounds[:-1], bounds[1:])]


# ---------------------------------------------------------------------------- the policy's trip
def portable_policy(policy: Policy, instructions: Sequence[str] | None) -> Policy:
    """``policy`` with each :class:`~ppl_rl.modules.text.TextEmbedding` in it replaced by a table.

    The table (:meth:`~ppl_rl.modules.text.TextEmbedding.frozen_table`) holds the embeddings of
    ``instructions`` only, the tensors the encoder returns for them, so the policy computes the
    same bits; an instruction outside it is an error when the policy meets it. The modules on the
    way to a replaced one are shallow copies: ``policy`` itself is left as it is.

    Args:
        policy: a TensorDict policy (``TensorDictSequential(text, actor)``), or any callable.
        instructions: every instruction the policy will be given (the env's, for one skill);
            ``None`` when it holds no text encoder.

    Returns:
        The policy to pickle (``policy`` itself when it holds no encoder).

    Raises:
        ValueError: the policy holds a text encoder and ``instructions`` is ``None``.
    """
    from ppl_rl.modules.text import TextEmbedding

    if not isinstance(policy, nn.Module):
        return policy

    def swap(module: nn.Module, path: str) -> nn.Module:
        if isinstance(module, TextEmbedding):
            if instructions is None:
                raise ValueError(f"the policy holds a text encoder ({path}: {module.extra_repr()}); pass "
                                 "the instructions it will see (instructions=[...]) so that it travels as a "
                                 "table of their embeddings instead of a transformer")
            return module.frozen_table(instructions)
        changed = {}
        for name, child in module._modules.items():
            if child is not None:
                new = swap(child, f"{path}.{name}")
                if new is not child:
                    changed[name] = new
        if not changed:
            return module
        out = copy.copy(module)
        # A new children dict: the copy's children change, the original's stay.
        out._modules = {**module._modules, **changed}
        return out

    return swap(policy, "policy")


def _children(obj: Any) -> Iterator[tuple[str, Any]]:
    if isinstance(obj, nn.Module):
        yield from ((name, m) for name, m in obj._modules.items() if m is not None)
        skip = {"_modules", "_parameters", "_buffers"}
        yield from ((k, v) for k, v in vars(obj).items() if k not in skip)
    elif isinstance(obj, Mapping):
        yield from ((str(k), v) for k, v in obj.items())
    elif isinstance(obj, (list, tuple)):
        yield from ((str(i), v) for i, v in enumerate(obj))
    elif hasattr(obj, "__dict__") and not isinstance(obj, type):
        yield from vars(obj).items()


def _unpicklable(obj: Any, path: str, above: frozenset[int] = frozenset()) -> str | None:
    """The deepest attribute path under ``obj`` (named from ``path``) that does not pickle, with
    why; ``None`` when ``obj`` pickles. Only called once pickling has failed (it re-pickles
    subtrees); ``above`` holds the ids on the path, so that a cycle is not walked round."""
    try:
        pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        return None
    except Exception as err:  # pickle raises PicklingError, TypeError, AttributeError...
        reason = f"{type(err).__name__}: {err}"
    if len(above) < 16:
        above = above | {id(obj)}
        for name, child in _children(obj):
            if id(child) not in above:
                found = _unpicklable(child, f"{path}.{name}", above)
                if found is not None:
                    return found
    return f"{path} ({type(obj).__name__}; {reason})"


def _pickled(policy: Policy) -> bytes:
    try:
        return pickle.dumps(policy, protocol=pickle.HIGHEST_PROTOCOL)
    except Exception as err:
        what = _unpicklable(policy, "policy") or f"policy ({type(err).__name__}: {err})"
        raise UnpicklablePolicyError(
            f"cannot send the policy to the evaluation workers: {what} does not pickle; make it picklable "
            "or evaluate in one process (eval.workers=1)") from err


# ---------------------------------------------------------------------------- in a worker
#: The start-up barrier of this worker's pool (a process-shared object: passed at spawn only).
_ready: Any = None


def _init_worker(threads: int, environ: dict[str, str], ready: Any) -> None:
    # The spawn already gave the process this environment (see the module docstring); set again
    # for code that reads os.environ later.
    os.environ.update(environ)
    torch.set_num_threads(threads)
    global _ready
    _ready = ready


def _worker_info() -> dict[str, Any]:
    # Each worker's first task waits for the others' (one task per worker): the first worker
    # ready would otherwise take them all, and EvalWorkers.start return with others still importing.
    if _ready is not None:
        with contextlib.suppress(threading.BrokenBarrierError):
            _ready.wait(timeout=_READY_TIMEOUT_S)
    return {"pid": os.getpid(), "threads": torch.get_num_threads(), "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
            "HF_HUB_OFFLINE": os.environ.get("HF_HUB_OFFLINE")}


def _evaluate_part(payload: bytes, env_fn: Callable[..., EnvBase], n_envs: int, n_episodes: int, seed: int,
                   skill: int | str, episodes: range, kwargs: dict[str, Any]) -> EvalResult:
    policy = pickle.loads(payload)
    env = env_fn(n_envs=min(n_envs, len(episodes)))
    try:
        return evaluate_policy(policy, env, n_episodes, seed, skill=skill, episodes=episodes, progress=False,
                               **kwargs)
    finally:
        env.close()


# ---------------------------------------------------------------------------- the pool
@contextlib.contextmanager
def _environ(values: Mapping[str, str]) -> Iterator[None]:
    """``os.environ`` with ``values`` for the duration (what a process spawned meanwhile inherits)."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class EvalWorkers:
    """A persistent pool of evaluation worker processes (spawned at the first use).

    Args:
        workers: number of processes (the parts of one evaluation).
        threads: torch threads per process. Default ``max(1, cores // workers)``.
        mujoco_gl: the workers' ``MUJOCO_GL``. Default: this process's, else ``egl``.

    Example:
        >>> pool = EvalWorkers(2)
        >>> pool.started
        False
        >>> pool.close()
    """

    def __init__(self, workers: int, threads: int | None = None, mujoco_gl: str | None = None) -> None:
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
        if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
            raise ValueError(f"threads must be an integer >= 1 or None, got {threads!r}")
        self.workers = workers
        self.threads = max(1, _cores() // workers) if threads is None else threads
        self.environ = {"MUJOCO_GL": mujoco_gl or os.environ.get("MUJOCO_GL") or "egl", **WORKER_ENVIRON}
        #: What each worker reported at start (pid, threads, environment); empty before.
        self.info: list[dict[str, Any]] = []
        #: Seconds the last start took (spawn and imports of every worker).
        self.start_s = 0.0
        self._executor: concurrent.futures.ProcessPoolExecutor | None = None

    @property
    def started(self) -> bool:
        return self._executor is not None

    def start(self) -> list[dict[str, Any]]:
        """Starts the processes (once) and waits until each is ready; returns their :attr:`info`."""
        if self._executor is not None:
            return self.info
        t0 = time.perf_counter()
        ctx = multiprocessing.get_context("spawn")
        self._executor = concurrent.futures.ProcessPoolExecutor(
            self.workers, mp_context=ctx, initializer=_init_worker,
            initargs=(self.threads, self.environ, ctx.Barrier(self.workers)))
        atexit.register(self.close)
        try:
            # One task per worker, submitted together: the pool spawns a process per waiting task.
            futures = [self.submit(_worker_info) for _ in range(self.workers)]
            self.info = [f.result() for f in futures]
        except BaseException:
            self.close()
            raise
        self.start_s = time.perf_counter() - t0
        return self.info

    def submit(self, fn: Callable[..., Any], *args: Any) -> concurrent.futures.Future:
        """Runs ``fn(*args)`` (picklable) in a worker; the pool starts first if it has not."""
        if self._executor is None:
            self.start()
        with _environ(self.environ):  # whatever process the pool spawns now inherits it
            return self._executor.submit(fn, *args)

    def close(self) -> None:
        """Stops the processes (waiting for running tasks); the next use starts new ones."""
        executor, self._executor = self._executor, None
        atexit.unregister(self.close)
        if executor is not None:
            executor.shutdown(wait=True, cancel_futures=True)

    def terminate(self) -> None:
        """Kills the processes at once (an interrupted evaluation); the next use starts new ones."""
        executor, self._executor = self._executor, None
        atexit.unregister(self.close)
        if executor is not None:
            for p in list(getattr(executor, "_processes", {}).values()):
                p.terminate()
            executor.shutdown(wait=False, cancel_futures=True)

    def __enter__(self) -> EvalWorkers:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"EvalWorkers(workers={self.workers}, threads={self.threads}, started={self.started})"


def evaluate_policy_parallel(
    policy: Policy,
    env_fn: Callable[..., EnvBase],
    n_episodes: int,
    seed: int,
    skill: int | str = 0,
    workers: int | EvalWorkers = 2,
    n_envs: int = 25,
    instructions: Sequence[str] | None = None,
    max_steps: int | None = None,
    video_dir: str | os.PathLike | None = None,
    n_video: int = 0,
    progress: bool = True,
    video_fps: int = 20,
    desc: str | None = None,
    parts: int | None = None,
) -> EvalResult:
    """:func:`~ppl_rl.evaluation.evaluate_policy` with the episodes spread over worker processes.

    The episode list is split into one contiguous part per worker (:func:`split_episodes`); each
    part runs in its own process over ``env_fn(n_envs=min(n_envs, len(part)))``. The result is the
    one a single process gives, bit for bit (same successes, lengths, seeds and action digests, in
    episode order); only the wall time differs (the whole evaluation's, from the pickling of the
    policy to the last part, the workers' env builds included, the pool's start excluded:
    :attr:`EvalWorkers.start_s`).

    Args:
        policy: as for ``evaluate_policy``; it is pickled (after :func:`portable_policy`).
        env_fn: picklable env factory called in the workers as ``env_fn(n_envs=k)``, e.g.
            ``functools.partial(make_policy_env, cfg, skill, with_flow=True)``.
        n_episodes: number of episodes (initial states).
        seed: evaluation seed; episode ``e`` uses ``episode_seeds(seed, skill, n)[e]``.
        skill: the skill's index or name, for the seeds (and video names). Default 0.
        workers: a pool (kept running after; its size is the default number of parts), or a
            number of processes to start for this call only (then stopped). Default 2.
        n_envs: simulators per worker's batched env, at most. Default 25.
        instructions: the instructions the policy will see (the skill's); required when the policy
            holds a text encoder.
        max_steps: cap on control steps per episode (``None``: the env's horizon).
        video_dir: where the workers write videos (names as ``evaluate_policy``'s).
        n_video: how many of the first episodes to film (by the workers that own them).
        progress: a progress bar over episodes, advanced as parts finish.
        video_fps: frames per second of the videos.
        desc: progress-bar label.
        parts: number of contiguous parts (default: one per worker process; more parts than
            processes queue, fewer leave processes idle).

    Returns:
        An :class:`~ppl_rl.evaluation.EvalResult` over all ``n_episodes`` episodes.

    Raises:
        UnpicklablePolicyError: the policy cannot be pickled; nothing was sent or started.
        ValueError: bad counts, or a text encoder without ``instructions``.

    Example:
        >>> env_fn = functools.partial(make_policy_env, cfg, "press_button", n_envs=None)  # doctest: +SKIP
        >>> res = evaluate_policy_parallel(policy, env_fn, 20, seed=0, skill=3, workers=2,
        ...                                instructions=["press the button"])  # doctest: +SKIP
    """
    if n_episodes <= 0:
        raise ValueError(f"n_episodes must be > 0, got {n_episodes}.")
    if n_envs < 1:
        raise ValueError(f"n_envs must be >= 1, got {n_envs}.")
    if parts is not None and parts < 1:
        raise ValueError(f"parts must be >= 1, got {parts}.")
    if n_video < 0 or n_video > n_episodes:
        raise ValueError(f"n_video must lie in [0, n_episodes={n_episodes}], got {n_video}.")
    if n_video and video_dir is None:
        raise ValueError("n_video > 0 needs a video_dir.")
    # Pickled before any process starts: an unpicklable policy fails here, with nothing to undo.
    payload = _pickled(portable_policy(policy, instructions))
    if isinstance(workers, EvalWorkers):
        pool, own = workers, False
    else:
        pool, own = EvalWorkers(workers), True
    kwargs = {"max_steps": max_steps, "video_dir": video_dir, "n_video": n_video, "video_fps": video_fps}
    chunks = split_episodes(n_episodes, parts or pool.workers)
    try:
        pool.start()
        t0 = time.perf_counter()
        futures = {pool.submit(_evaluate_part, payload, env_fn, n_envs, n_episodes, seed, skill, chunk,
                               kwargs): i for i, chunk in enumerate(chunks)}
        results: list[EvalResult | None] = [None] * len(chunks)
        with tqdm(total=n_episodes, desc=desc or f"eval {skill}", disable=not progress, leave=False) as bar:
            try:
                for f in concurrent.futures.as_completed(futures):
                    results[futures[f]] = f.result()
                    bar.update(len(chunks[futures[f]]))
            except BrokenProcessPool:
                pool.terminate()
                raise
            except Exception:
                # A part failed: the others finish (the pool stays usable), then its error is raised.
                concurrent.futures.wait(futures)
                raise
            except BaseException:  # interrupted: stop the parts still running
                pool.terminate()
                raise
        wall = time.perf_counter() - t0
    finally:
        if own:
            pool.close()
    return _assemble(results, wall)


def _assemble(parts: Sequence[EvalResult], wall: float) -> EvalResult:
    """The parts' results end to end, as one evaluation of all their episodes."""
    return EvalResult.from_episodes([e for r in parts for e in r.episodes()], wall)
