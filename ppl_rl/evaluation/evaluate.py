"""Collector-driven evaluation over a fixed, seeded set of initial states.

Episode ``e`` of skill ``j`` always starts from the initial state drawn by the env after
``env.set_seed(episode_seeds(seed, j, n)[e])``, whatever the policy, the method or the order of
evaluation, so every entry of a success matrix is measured on the same initial states.

How it runs: one :class:`torchrl.collectors.Collector` over the env wrapped with
:class:`EpisodeSeeder`, a TorchRL transform that re-seeds the env before every reset and stamps
the episode's seed into every step (:data:`ppl_rl.keys.EPISODE_SEED`); torch's global generator is
seeded with the same seed before the episode's first action, for stochastic policies such as
diffusion samplers. The collector yields complete
trajectories (``trajs_per_batch``), and each is matched to its initial state through that stamp,
not through the order of resets. One collector for all episodes avoids rebuilding one per episode.
"""

from __future__ import annotations

import collections
import hashlib
import itertools
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.collectors import Collector
from torchrl.data import Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, StepCounter, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from ppl_rl import keys
from ppl_rl.evaluation.video import write_video
from ppl_rl.seeds import EVAL_STREAM

__all__ = [
    "EpisodeSeeder",
    "EvalResult",
    "episode_seeds",
    "evaluate_policy",
    "evaluate_skills",
    "wilson_interval",
]

Policy = Callable[[TensorDictBase], TensorDictBase]



def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (95% by default).

    ``p_hat = k/n``, centre ``(p_hat + z^2/2n) / (1 + z^2/n)``, half width
    ``z sqrt(p_hat (1 - p_hat)/n + z^2/4n^2) / (1 + z^2/n)`` (Wilson, 1927). Unlike the normal
    approximation it stays inside ``[0, 1]`` and is not degenerate at 0 or n successes.

    Args:
        successes: number of successes ``k``.
        n: number of trials (``> 0``).
        z: standard-normal quantile (1.96 for 95%).

    Returns:
        ``(low, high)``.
    """
    if n <= 0:
        raise ValueError(f"wilson_interval needs n > 0, got {n}.")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must lie in [0, n={n}], got {successes}.")
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def _skill_code(skill: int | str) -> int:
    if isinstance(skill, (bool, np.bool_)):
        raise TypeError("skill must be an int index or a str name, not a bool.")
    if isinstance(skill, (int, np.integer)):
        if skill < 0:
            raise ValueError(f"skill index must be >= 0, got {skill}.")
        return int(skill)
    if isinstance(skill, str):
        # A stable (process-independent, unlike hash()) code for a skill name, above the
        # range of indices so names and indices never collide.
        return (1 << 32) + int.from_bytes(hashlib.sha256(skill.encode()).digest()[:4], "little")
    raise TypeError(f"skill must be an int index or a str name, got {type(skill).__name__}.")


def episode_seeds(seed: int, skill: int | str, n_episodes: int) -> list[int]:
    """The env seeds of the ``n_episodes`` evaluation initial states of ``skill``.

    Episode ``e`` gets ``SeedSequence([EVAL_STREAM, seed, skill, e]).generate_state(1)[0]`` (a
    32-bit seed): the list for ``n`` episodes is a prefix of the list for ``n + 1``, and seeds of
    different skills and evaluation seeds are unrelated. ``EVAL_STREAM`` separates these seeds
    from the demonstration-collection seeds (``ppl_rl.data.demo_episode_seeds``), so evaluation never
    replays the initial states of the training demos, even with the same ``seed``.

    Args:
        seed: the evaluation seed (e.g. the run's seed).
        skill: the skill's index in its suite, or its name.
        n_episodes: how many episodes.

    Returns:
        A list of ``n_episodes`` ints.
    """
    if n_episodes <= 0:
        raise ValueError(f"n_episodes must be > 0, got {n_episodes}.")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}.")
    code = _skill_code(skill)
    return [
        int(np.random.SeedSequence([EVAL_STREAM, int(seed), code, e]).generate_state(1)[0])
        for e in range(n_episodes)
    ]


class EpisodeSeeder(Transform):
    """Re-seeds the env before each reset from a fixed list of seeds, and stamps the seed.

    Before the ``i``-th reset it calls ``set_seed(seeds[i])`` on the env it wraps, so the reset
    draws the ``i``-th fixed initial state. Resets past the end of the list reuse the list
    cyclically (a collector may start one more episode than it needs; such episodes are
    discarded). The seed is written to :data:`ppl_rl.keys.EPISODE_SEED` (int64 ``[1]``) at reset
    and on every step, so each collected trajectory names its initial state.

    Args:
        seeds: the seeds, one per episode.

    Example:
        >>> from torchrl.envs import TransformedEnv
        >>> env = TransformedEnv(base_env, EpisodeSeeder([3, 4, 5]))  # doctest: +SKIP
        >>> env.reset()[EPISODE_SEED]  # doctest: +SKIP
        tensor([3])
    """

    def __init__(self, seeds: Sequence[int]) -> None:
        super().__init__(in_keys=[], out_keys=[keys.EPISODE_SEED])
        if len(seeds) == 0:
            raise ValueError("EpisodeSeeder needs at least one seed.")
        self.seeds = [int(s) for s in seeds]
        self.n_resets = 0
        self._current: int | None = None

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        # Runs before the wrapped env's own reset (TransformedEnv._reset), so the new seed
        # governs the initial state drawn by that reset.
        seed = self.seeds[self.n_resets % len(self.seeds)]
        parent = self.parent
        if parent is None:
            raise RuntimeError("EpisodeSeeder must be used inside a TransformedEnv.")
        parent.set_seed(seed)
        self._current = seed
        self.n_resets += 1
        return tensordict

    def _stamp(self, td: TensorDictBase) -> TensorDictBase:
        if self._current is None:
            raise RuntimeError("EpisodeSeeder: step before the first reset.")
        td.set(
            keys.EPISODE_SEED,
            torch.full((*td.batch_size, 1), self._current, dtype=torch.int64, device=td.device),
        )
        return td

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._stamp(tensordict_reset)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._stamp(next_tensordict)

    def transform_observation_spec(self, observation_spec):
        observation_spec[keys.EPISODE_SEED] = Unbounded(
            shape=(*observation_spec.shape, 1), dtype=torch.int64, device=observation_spec.device
        )
        return observation_spec


@dataclass
class EvalResult:
    """Outcome of :func:`evaluate_policy` on one skill.

    Attributes:
        success_rate: fraction of successful episodes.
        ci_low, ci_high: Wilson 95% interval of the success rate.
        n: number of episodes.
        successes: per-episode success, in episode order.
        episode_lengths: per-episode number of control steps.
        seeds: per-episode env seed (the initial state).
        wall_time_s: wall time of the whole evaluation.
        videos: paths of the videos written.
        action_digests: per-episode sha256 of the executed actions (float32 bytes, in order):
            two evaluations acted alike on an episode exactly when its digests are equal.
    """

    success_rate: float
    ci_low: float
    ci_high: float
    n: int
    successes: list[bool]
    episode_lengths: list[int]
    seeds: list[int]
    wall_time_s: float
    videos: list[str] = field(default_factory=list)
    action_digests: list[str] = field(default_factory=list)

    @property
    def episodes_per_s(self) -> float:
        return self.n / self.wall_time_s if self.wall_time_s > 0 else float("inf")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the per-skill entry of ``results.json``)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> EvalResult:
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


class _EpisodeSeededPolicy:
    """Seeds torch's global generator with the episode's seed before its first action.

    Stochastic policies (diffusion samplers) then act the same on an initial state whatever ran
    before. Done at the first policy call of an episode (``is_init``) rather than at reset,
    because the collector may call the policy once between a reset and the first real step
    (to probe its outputs), which would shift the random stream.
    """

    def __init__(self, policy: Policy) -> None:
        self.policy = policy

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        if bool(td.get("is_init").any()):
            torch.manual_seed(int(td.get(keys.EPISODE_SEED).reshape(-1)[0]))
        return self.policy(td)


def _has_key(spec, key) -> bool:
    return key in spec.keys(True, True)


def _wrap_env(env: EnvBase, seeds: Sequence[int], max_steps: int | None) -> TransformedEnv:
    transforms: list[Transform] = [EpisodeSeeder(seeds)]
    # Policies with internal state (the diffusion actor's action queue) reset it on "is_init";
    # without an InitTracker one episode's queue would leak into the next.
    if not _has_key(env.observation_spec, "is_init"):
        transforms.append(InitTracker())
    if max_steps is not None:
        if max_steps <= 0:
            raise ValueError(f"max_steps must be > 0, got {max_steps}.")
        transforms.append(StepCounter(max_steps=max_steps, step_count_key="eval_step_count"))
    # auto_unwrap=False: never move the caller's own transforms into this wrapper (their
    # container would then point at it once evaluation is over).
    return TransformedEnv(env, Compose(*transforms), auto_unwrap=False)


def _actions_digest(actions: torch.Tensor) -> str:
    return hashlib.sha256(actions.detach().to(torch.float32).contiguous().numpy().tobytes()).hexdigest()


def _split_trajectories(batch: TensorDictBase) -> list[TensorDictBase]:
    # traj_format="cat": trajectories are contiguous along time, delimited by traj_ids.
    ids = batch.get(("collector", "traj_ids"))
    change = torch.nonzero(ids[1:] != ids[:-1]).flatten() + 1
    bounds = [0, *change.tolist(), ids.shape[0]]
    return [batch[a:b] for a, b in itertools.pairwise(bounds)]


def evaluate_policy(
    policy: Policy,
    env_fn: Callable[[], EnvBase] | EnvBase,
    n_episodes: int,
    seed: int,
    max_steps: int | None = None,
    video_dir: str | os.PathLike | None = None,
    n_video: int = 0,
    skill: int | str = 0,
    frames_per_batch: int = 64,
    progress: bool = True,
    video_fps: int = 20,
    desc: str | None = None,
    episodes: range | None = None,
) -> EvalResult:
    """Success rate of ``policy`` over a fixed, seeded set of initial states.

    Args:
        policy: ``td -> td`` writing :data:`ppl_rl.keys.ACTION` (a TensorDictModule, a
            ``TensorDictSequential``, the scripted expert...). Run under
            ``ExplorationType.DETERMINISTIC`` and, if it is an ``nn.Module``, in eval mode (its
            training flag is restored afterwards).
        env_fn: a callable building the env (a fresh one is built and closed), or an env
            instance (reused and left open; its generator is left seeded by the last episode).
            An env instance of batch size ``[N]`` over a
            :class:`~ppl_rl.envs.TabletopBatchEnv` runs N episodes at a time (same seeds, same
            per-episode sampling noise, same results as one at a time).
        n_episodes: number of episodes (initial states).
        seed: evaluation seed; episode ``e`` uses ``episode_seeds(seed, skill, n)[e]``.
        max_steps: cap on control steps per episode (``None``: the env's own horizon).
        video_dir: where to write videos (``<video_dir>/<skill>_ep<e>_seed<s>_<ok|fail>.mp4``).
        n_video: how many of the first episodes to write (needs :data:`ppl_rl.keys.IMAGE`).
        skill: the skill's index or name, for the seeds (and video names).
        frames_per_batch: the collector's internal polling granularity.
        progress: show a tqdm bar over episodes.
        video_fps: frames per second of the videos.
        desc: progress-bar label.
        episodes: which of the ``n_episodes`` episodes to run, a ``range`` with step 1 inside
            ``[0, n_episodes)`` (default: all). Episode ``e`` keeps its seed and its video name
            whichever others run, so the results of the parts of a split list put end to end are
            the result of the whole (:mod:`ppl_rl.evaluation.workers`); the result holds these
            episodes only.

    Returns:
        An :class:`EvalResult`. An episode succeeds if any step of it reports
        :data:`ppl_rl.keys.SUCCESS`.

    Raises:
        ValueError: bad counts, or an env without a ``success`` entry, or ``n_video > 0`` without
            ``video_dir`` or without images.

    Example:
        >>> res = evaluate_policy(expert, lambda: make_env(skill="grasp_cube"), 20, seed=0)  # doctest: +SKIP
        >>> res.success_rate, (res.ci_low, res.ci_high)  # doctest: +SKIP
    """
    if n_episodes <= 0:
        raise ValueError(f"n_episodes must be > 0, got {n_episodes}.")
    if n_video < 0 or n_video > n_episodes:
        raise ValueError(f"n_video must lie in [0, n_episodes={n_episodes}], got {n_video}.")
    if n_video and video_dir is None:
        raise ValueError("n_video > 0 needs a video_dir.")
    episodes = range(n_episodes) if episodes is None else episodes
    if not (isinstance(episodes, range) and episodes.step == 1
            and 0 <= episodes.start < episodes.stop <= n_episodes):
        raise ValueError(f"episodes must be a non-empty range with step 1 inside [0, {n_episodes}), "
                         f"got {episodes!r}.")
    first = episodes.start
    seeds = episode_seeds(seed, skill, episodes.stop)[first:]
    n = len(seeds)
    own_env = not isinstance(env_fn, EnvBase)
    if not own_env and env_fn.batch_size:
        return _evaluate_batched(policy, env_fn, seeds, max_steps=max_steps, video_dir=video_dir, n_video=n_video,
                                 skill=skill, progress=progress, video_fps=video_fps, desc=desc, first=first)
    base_env = env_fn() if own_env else env_fn
    if not isinstance(base_env, EnvBase):
        raise TypeError(f"env_fn must build a torchrl EnvBase, got {type(base_env).__name__}.")
    try:
        if not _has_key(base_env.full_observation_spec, keys.SUCCESS) and not _has_key(
            base_env.full_done_spec, keys.SUCCESS
        ):
            raise ValueError(
                f"The env has no '{keys.SUCCESS}' entry in its specs; observation keys: "
                f"{list(base_env.observation_spec.keys(True, True))}."
            )
        if n_video and not _has_key(base_env.observation_spec, keys.IMAGE):
            raise ValueError(f"n_video > 0 needs {keys.IMAGE} in the env's observations (render=True).")
        env = _wrap_env(base_env, seeds, max_steps)
    except BaseException:
        if own_env:
            base_env.close()
        raise

    # Trajectories per seed; a list so that a (vanishingly unlikely) repeated seed still gets
    # as many episodes as it appears in ``seeds``.
    needed = collections.Counter(seeds)
    by_seed: dict[int, list[TensorDictBase]] = collections.defaultdict(list)
    n_done = 0
    was_training = policy.training if isinstance(policy, torch.nn.Module) else None
    if was_training:
        policy.eval()
    t0 = time.perf_counter()
    bar = tqdm(total=n, desc=desc or f"eval {skill}", disable=not progress, leave=False)
    collector = None
    # fork_rng: torch's global generator is re-seeded per episode; the caller's RNG state
    # (training) must come out of evaluation untouched.
    with (
        torch.random.fork_rng(devices=[]),
        torch.no_grad(),
        set_exploration_type(ExplorationType.DETERMINISTIC),
    ):
        try:
            collector = Collector(
                env,
                _EpisodeSeededPolicy(policy),
                frames_per_batch=frames_per_batch,
                total_frames=-1,
                trajs_per_batch=1,
                traj_format="cat",
                exploration_type=ExplorationType.DETERMINISTIC,
                reset_at_each_iter=False,
                trust_policy=True,
            )
            # One trajectory per yield: with a single env, trajectories complete in the order of
            # their resets; each is keyed by its stamped seed, so order does not matter anyway.
            for batch in collector:
                for traj in _split_trajectories(batch):
                    s = int(traj[0].get(keys.EPISODE_SEED).item())
                    if len(by_seed[s]) < needed[s]:
                        by_seed[s].append(traj)
                        n_done += 1
                        bar.update(1)
                if n_done >= n:
                    break
        finally:
            bar.close()
            if collector is not None:
                collector.shutdown(close_env=False)
            if own_env:
                base_env.close()
            if was_training:
                policy.train()
    wall = time.perf_counter() - t0

    successes: list[bool] = []
    lengths: list[int] = []
    videos: list[str] = []
    digests: list[str] = []
    for e, s in enumerate(seeds, start=first):
        traj = by_seed[s].pop(0)
        ok = bool(traj.get(("next", keys.SUCCESS)).any())
        successes.append(ok)
        lengths.append(int(traj.shape[0]))
        digests.append(_actions_digest(traj.get(keys.ACTION)))
        if e < n_video:
            frames = torch.cat([traj.get(keys.IMAGE), traj.get(("next", keys.IMAGE))[-1:]], dim=0)
            name = f"{skill}_ep{e:03d}_seed{s}_{'ok' if ok else 'fail'}.mp4"
            videos.append(str(write_video(frames, Path(video_dir) / name, fps=video_fps)))
    k = int(sum(successes))
    lo, hi = wilson_interval(k, n)
    return EvalResult(
        success_rate=k / n,
        ci_low=lo,
        ci_high=hi,
        n=n,
        successes=successes,
        episode_lengths=lengths,
        seeds=seeds,
        wall_time_s=wall,
        videos=videos,
        action_digests=digests,
    )


def _batched_base(env: EnvBase):
    base = env
    while not hasattr(base, "set_seeds") and hasattr(base, "base_env"):
        base = base.base_env
    if not hasattr(base, "set_seeds") or len(env.batch_size) != 1:
        raise TypeError(
            f"batched evaluation needs an env of batch size [N] over a base env with set_seeds() "
            f"(ppl_rl.envs.TabletopBatchEnv); got {type(base).__name__} with batch size {tuple(env.batch_size)}."
        )
    return base


def _set_episode_seeds(policy: Policy, seeds: Sequence[int]) -> None:
    # Every sub-module that samples (the diffusion actor) gets one generator per batch row.
    modules = policy.modules() if isinstance(policy, torch.nn.Module) else [policy]
    for m in modules:
        if hasattr(m, "set_episode_seeds"):
            m.set_episode_seeds(seeds)


def _evaluate_batched(policy: Policy, env: EnvBase, seeds: list[int], max_steps: int | None, video_dir, n_video: int,
                      skill, progress: bool, video_fps: int, desc: str | None, first: int = 0) -> EvalResult:
    """:func:`evaluate_policy` over an env of batch size ``[N]``: N episodes at a time, in lock step.

    Round ``r`` seeds element ``i`` with ``seeds[r * N + i]`` (the last round repeats its last
    seed in unused elements, whose episodes are discarded) and rolls out with TorchRL's partial
    steps (``break_when_all_done``): a finished element is no longer stepped. Each element's
    sampling noise comes from its own generator seeded with its episode seed, the same stream a
    one-at-a-time evaluation seeds, so an episode does not depend on which episodes run beside it.

    Why not a :class:`~torchrl.collectors.Collector`: it resets finished elements at once and so
    starts episodes past the fixed list; the lock-step rollout runs exactly the seeded ones.
    """
    base = _batched_base(env)
    n_envs = env.batch_size[0]
    horizon = getattr(getattr(base, "skill", None), "horizon", None)
    steps = max_steps or horizon
    if steps is None:
        raise ValueError("batched evaluation needs max_steps when the env has no skill horizon.")
    if max_steps is not None and max_steps <= 0:
        raise ValueError(f"max_steps must be > 0, got {max_steps}.")
    if not _has_key(env.full_observation_spec, keys.SUCCESS):
        raise ValueError(f"The env has no '{keys.SUCCESS}' entry in its observation spec.")
    if n_video and not _has_key(env.observation_spec, keys.IMAGE):
        raise ValueError(f"n_video > 0 needs {keys.IMAGE} in the env's observations (render=True).")
    if not _has_key(env.observation_spec, "is_init"):
        env = TransformedEnv(env, InitTracker(), auto_unwrap=False)
    was_training = policy.training if isinstance(policy, torch.nn.Module) else None
    if was_training:
        policy.eval()
    successes: list[bool] = []
    lengths: list[int] = []
    videos: list[str] = []
    digests: list[str] = []
    t0 = time.perf_counter()
    bar = tqdm(total=len(seeds), desc=desc or f"eval {skill}", disable=not progress, leave=False)
    try:
        with (torch.random.fork_rng(devices=[]), torch.no_grad(),
              set_exploration_type(ExplorationType.DETERMINISTIC)):
            for start in range(0, len(seeds), n_envs):
                chunk = seeds[start:start + n_envs]
                run = chunk + [chunk[-1]] * (n_envs - len(chunk))
                base.set_seeds(run)
                _set_episode_seeds(policy, run)
                td = env.rollout(steps, policy, break_when_any_done=False, break_when_all_done=True)
                done = td.get(("next", keys.DONE)).reshape(n_envs, td.shape[1])
                ok = td.get(("next", keys.SUCCESS)).reshape(n_envs, td.shape[1]).any(-1)
                for i, s in enumerate(chunk):
                    e = first + start + i  # the episode's index in the whole list (video names)
                    length = int(done[i].int().argmax()) + 1 if bool(done[i].any()) else td.shape[1]
                    successes.append(bool(ok[i]))
                    lengths.append(length)
                    digests.append(_actions_digest(td[i, :length].get(keys.ACTION)))
                    if e < n_video:
                        frames = torch.cat([td[i, :length].get(keys.IMAGE), td[i, length - 1:length].get(
                            ("next", keys.IMAGE))], dim=0)
                        name = f"{skill}_ep{e:03d}_seed{s}_{'ok' if successes[-1] else 'fail'}.mp4"
                        videos.append(str(write_video(frames, Path(video_dir) / name, fps=video_fps)))
                bar.update(len(chunk))
    finally:
        bar.close()
        if was_training:
            policy.train()
        _set_episode_seeds(policy, None)
    wall = time.perf_counter() - t0
    k = int(sum(successes))
    lo, hi = wilson_interval(k, len(seeds))
    return EvalResult(success_rate=k / len(seeds), ci_low=lo, ci_high=hi, n=len(seeds), successes=successes,
                      episode_lengths=lengths, seeds=seeds, wall_time_s=wall, videos=videos,
                      action_digests=digests)


def evaluate_skills(
    policy_fn: Callable[[str, EnvBase], Policy],
    skills: Sequence[str] | Mapping[str, int],
    env_fn: Callable[[str], EnvBase],
    n_episodes: int,
    seed: int,
    **kwargs: Any,
) -> dict[str, EvalResult]:
    """Evaluates a policy on several skills, one env per skill.

    Args:
        policy_fn: ``(skill name, env) -> policy``: the same actor for every skill, a scoped
            PPL actor, or ``lambda name, env: make_expert(env)`` (the expert reads the env's
            simulator state, hence the env argument).
        skills: skill names, or ``{name: index}`` (the index then seeds the initial states;
            otherwise the name does, so a skill gets the same states in any list).
        env_fn: ``skill name -> env``; each env is closed after its evaluation.
        n_episodes: episodes per skill.
        seed: evaluation seed.
        **kwargs: passed to :func:`evaluate_policy` (``max_steps``, ``video_dir``, ``n_video``...).

    Returns:
        ``{skill: EvalResult}`` in the order of ``skills``.

    Example:
        >>> res = evaluate_skills(lambda n, env: make_expert(env), ["grasp_cube"],
        ...                       lambda n: make_env(skill=n), 10, seed=0)  # doctest: +SKIP
    """
    items = list(skills.items()) if isinstance(skills, Mapping) else [(s, s) for s in skills]
    if not items:
        raise ValueError("evaluate_skills needs at least one skill.")
    desc = kwargs.pop("desc", None)
    out: dict[str, EvalResult] = {}
    for name, code in items:
        env = env_fn(name)
        try:
            out[name] = evaluate_policy(
                policy_fn(name, env), env, n_episodes, seed, skill=code, desc=desc or f"eval {name}", **kwargs
            )
        finally:
            env.close()
    return out
