"""Evaluation over a fixed, seeded set of initial states: the one evaluation engine.

Episode ``e`` of skill ``j`` always starts from the initial state drawn by the env after
``env.set_seed(episode_seeds(seed, j, n)[e])``, whatever the policy, the method or the order of
evaluation, so every entry of a success matrix is measured on the same initial states.

How it runs (:func:`evaluate_policy`): lock-step TorchRL rollouts of ``N`` episodes at a time,
``N`` being the env's batch size (an env of batch size ``[]`` is a batch of one). The env is
wrapped with :class:`EpisodeSeeder`, a TorchRL transform that seeds each element before the
round's reset and stamps the element's episode seed into every step
(:data:`ppl_rl.keys.EPISODE_SEED`), and a ``StepCounter`` (:data:`ppl_rl.keys.EPISODE_STEP`):
with both, a sampling policy (:class:`~ppl_rl.modules.actor.DiffusionChunkPlanner`) draws each
episode's noise from that episode's own stream, so an episode's success and actions do not depend
on the episodes beside it (any ``N``, any worker process: :mod:`ppl_rl.evaluation.workers` runs
this same engine on each part). torch's global generator is also seeded with the round's first
episode seed before its first action, for other stochastic policies.

Why not a :class:`torchrl.collectors.Collector`: it resets finished elements at once and so starts
episodes past the fixed list, and collects in frames, not episodes; a rollout runs exactly the
seeded episodes, a finished element is no longer stepped (TorchRL's partial steps,
``break_when_all_done``).
"""

from __future__ import annotations

import hashlib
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
from torchrl.data import Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, StepCounter, Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm.auto import tqdm

from ppl_rl import keys
from ppl_rl.evaluation.video import write_video
from ppl_rl.seeds import EVAL_STREAM

__all__ = [
    "Episode",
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


#: The evaluation seed that means "the suite's fixed initial states, in order" (LIBERO's
#: protocol: episode ``e`` starts from fixed state ``e``; :attr:`SuiteEntry.fixed_initial_states`).
FIXED_STATES_SEED = -1


def episode_seeds(seed: int, skill: int | str, n_episodes: int) -> list[int]:
    """The env seeds of the ``n_episodes`` evaluation initial states of ``skill``.

    With ``seed`` :data:`FIXED_STATES_SEED`, the seeds are ``0 .. n_episodes - 1``: on a suite
    with fixed initial states (LIBERO), seed ``e`` is fixed state ``e``.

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
    if seed == FIXED_STATES_SEED:
        return list(range(n_episodes))
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}.")
    code = _skill_code(skill)
    return [
        int(np.random.SeedSequence([EVAL_STREAM, int(seed), code, e]).generate_state(1)[0])
        for e in range(n_episodes)
    ]


class EpisodeSeeder(Transform):
    """Re-seeds the env before each reset from a fixed list of seeds, and stamps the seeds.

    Before each reset of an env of batch size ``[]`` it calls ``set_seed(seeds[i])`` (the
    ``i``-th reset), so the reset draws the ``i``-th fixed initial state. Over a batched env of
    batch size ``[N]`` (a base env with ``set_seeds``, e.g. :class:`~ppl_rl.envs.SkillBatchEnv`),
    reset ``i`` seeds element ``j`` with ``seeds[i * N + j]``. Resets past the end of the list reuse
    it cyclically. The seeds are written to :data:`ppl_rl.keys.EPISODE_SEED` (int64 ``[*B, 1]``) at
    reset and on every step, so every step names its episode's initial state (and, with the step
    count, the draw of its noise stream: :class:`~ppl_rl.modules.actor.DiffusionChunkPlanner`).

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
        self._current: torch.Tensor | None = None

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        # Runs before the wrapped env's own reset (TransformedEnv._reset), so the new seeds
        # govern the initial states drawn by that reset.
        parent = self.parent
        if parent is None:
            raise RuntimeError("EpisodeSeeder must be used inside a TransformedEnv.")
        if tensordict is not None and "_reset" in tensordict.keys() and not bool(tensordict.get("_reset").all()):
            raise NotImplementedError("EpisodeSeeder seeds whole resets: every element resets together.")
        n = int(math.prod(parent.batch_size))
        seeds = [self.seeds[(self.n_resets * n + j) % len(self.seeds)] for j in range(n)]
        if parent.batch_size:
            base = parent
            while not hasattr(base, "set_seeds") and hasattr(base, "base_env"):
                base = base.base_env
            if not hasattr(base, "set_seeds"):
                raise TypeError(f"EpisodeSeeder over a batched env needs a base env with set_seeds(); got "
                                f"{type(base).__name__}.")
            base.set_seeds(seeds)
        else:
            parent.set_seed(seeds[0])
        self._current = torch.tensor(seeds, dtype=torch.int64).reshape(*parent.batch_size, 1)
        self.n_resets += 1
        return tensordict

    def _stamp(self, td: TensorDictBase) -> TensorDictBase:
        if self._current is None:
            raise RuntimeError("EpisodeSeeder: step before the first reset.")
        td.set(keys.EPISODE_SEED, self._current.to(td.device).expand(*td.batch_size, 1).clone())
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


@dataclass(frozen=True)
class Episode:
    """One evaluated episode: its seed (initial state), success, length, action digest, video."""

    seed: int
    success: bool
    length: int
    action_digest: str
    video: str | None = None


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

    @classmethod
    def from_episodes(cls, episodes: Sequence[Episode], wall_time_s: float) -> EvalResult:
        """The result of ``episodes`` (in episode order; the one place a result is built)."""
        if not episodes:
            raise ValueError("EvalResult.from_episodes needs at least one episode.")
        successes = [bool(e.success) for e in episodes]
        n, k = len(successes), int(sum(successes))
        lo, hi = wilson_interval(k, n)
        return cls(success_rate=k / n, ci_low=lo, ci_high=hi, n=n, successes=successes,
                   episode_lengths=[int(e.length) for e in episodes], seeds=[int(e.seed) for e in episodes],
                   wall_time_s=wall_time_s, videos=[e.video for e in episodes if e.video is not None],
                   action_digests=[e.action_digest for e in episodes])

    def episodes(self) -> list[Episode]:
        """The result's episodes (videos belong to the first ``len(videos)`` episodes)."""
        videos = list(self.videos) + [None] * (self.n - len(self.videos))
        return [Episode(s, ok, length, d, v) for s, ok, length, d, v in
                zip(self.seeds, self.successes, self.episode_lengths, self.action_digests, videos)]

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
    """Seeds torch's global generator with the episode seed (row 0's) before a round's first action.

    Stochastic policies that draw from it then act the same on an initial state whatever ran
    before (one episode at a time). Done at the first policy call of a round (``IS_INIT``), after
    the reset.
    """

    def __init__(self, policy: Policy) -> None:
        self.policy = policy

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        if bool(td.get(keys.IS_INIT).all()):
            torch.manual_seed(int(td.get(keys.EPISODE_SEED).reshape(-1)[0]))
        return self.policy(td)


def _has_key(spec, key) -> bool:
    return key in spec.keys(True, True)


def _actions_digest(actions: torch.Tensor) -> str:
    return hashlib.sha256(actions.detach().to(torch.float32).contiguous().numpy().tobytes()).hexdigest()


def _horizon(env: EnvBase) -> int | None:
    base = env
    while not hasattr(base, "skill") and hasattr(base, "base_env"):
        base = base.base_env
    return getattr(getattr(base, "skill", None), "horizon", None)


def _check_env(env: EnvBase, n_video: int) -> None:
    if len(env.batch_size) > 1:
        raise TypeError(f"evaluation needs an env of batch size [] or [N], got {tuple(env.batch_size)}.")
    if not _has_key(env.full_observation_spec, keys.SUCCESS) and not _has_key(env.full_done_spec, keys.SUCCESS):
        raise ValueError(f"The env has no '{keys.SUCCESS}' entry in its specs; observation keys: "
                         f"{list(env.observation_spec.keys(True, True))}.")
    if n_video and not _has_key(env.observation_spec, keys.IMAGE):
        raise ValueError(f"n_video > 0 needs {keys.IMAGE} in the env's observations (render=True).")


def _rounds(seeds: list[int], n_envs: int) -> list[list[int]]:
    """``seeds`` in rounds of ``n_envs``; the last round repeats its last seed in unused elements."""
    rounds = [seeds[i:i + n_envs] for i in range(0, len(seeds), n_envs)]
    return [r + [r[-1]] * (n_envs - len(r)) for r in rounds]


def _run_episodes(policy: Policy, env: EnvBase, seeds: list[int], max_steps: int | None, video_dir, n_video: int,
                  skill, progress: bool, video_fps: int, desc: str | None, first: int) -> list[Episode]:
    """The engine: ``seeds`` run in lock-step rounds of the env's batch size (``[]``: one at a time)."""
    batched = bool(env.batch_size)
    n_envs = env.batch_size[0] if batched else 1
    steps = max_steps or _horizon(env) or _UNBOUNDED_STEPS
    rounds = _rounds(seeds, n_envs)
    transforms: list[Transform] = [EpisodeSeeder([s for r in rounds for s in r]),
                                   StepCounter(step_count_key=keys.EPISODE_STEP)]
    # The rollout actor re-plans on IS_INIT (TorchRL's MultiStepActorWrapper needs it).
    if not _has_key(env.observation_spec, keys.IS_INIT):
        transforms.append(InitTracker())
    # auto_unwrap=False: never move the caller's own transforms into this wrapper (their
    # container would then point at it once evaluation is over).
    env = TransformedEnv(env, Compose(*transforms), auto_unwrap=False)
    seeded = _EpisodeSeededPolicy(policy)
    episodes: list[Episode] = []
    bar = tqdm(total=len(seeds), desc=desc or f"eval {skill}", disable=not progress, leave=False)
    try:
        for r, run in enumerate(rounds):
            if batched:
                td = env.rollout(steps, seeded, break_when_any_done=False, break_when_all_done=True)
            else:
                td = env.rollout(steps, seeded, break_when_any_done=True).unsqueeze(0)
            done = td.get(("next", keys.DONE)).reshape(n_envs, td.shape[1])
            success = td.get(("next", keys.SUCCESS)).reshape(n_envs, td.shape[1])
            real = min(n_envs, len(seeds) - r * n_envs)  # the last round's padding is discarded
            for i, s in enumerate(run[:real]):
                e = first + r * n_envs + i  # the episode's index in the whole list (video names)
                length = int(done[i].int().argmax()) + 1 if bool(done[i].any()) else td.shape[1]
                ok = bool(success[i, :length].any())
                video = None
                if e < n_video:
                    frames = torch.cat([td[i, :length].get(keys.IMAGE),
                                        td[i, length - 1:length].get(("next", keys.IMAGE))], dim=0)
                    name = f"{skill}_ep{e:03d}_seed{s}_{'ok' if ok else 'fail'}.mp4"
                    video = str(write_video(frames, Path(video_dir) / name, fps=video_fps))
                episodes.append(Episode(s, ok, length, _actions_digest(td[i, :length].get(keys.ACTION)), video))
            bar.update(real)
    finally:
        bar.close()
    return episodes


#: Step cap of an episode when neither ``max_steps`` nor the env's skill gives one: the env's own
#: done flags end it.
_UNBOUNDED_STEPS = 1_000_000


def evaluate_policy(
    policy: Policy,
    env_fn: Callable[[], EnvBase] | EnvBase,
    n_episodes: int,
    seed: int,
    max_steps: int | None = None,
    video_dir: str | os.PathLike | None = None,
    n_video: int = 0,
    skill: int | str = 0,
    progress: bool = True,
    video_fps: int = 20,
    desc: str | None = None,
    episodes: range | None = None,
) -> EvalResult:
    """Success rate of ``policy`` over a fixed, seeded set of initial states.

    Args:
        policy: ``td -> td`` writing :data:`ppl_rl.keys.ACTION` (a TensorDictModule, a
            ``TensorDictSequential``, the scripted expert...). Run under
            ``ExplorationType.DETERMINISTIC`` and ``torch.no_grad``, and, if it is an ``nn.Module``,
            in eval mode (its training flag is restored afterwards).
        env_fn: a callable building the env (a fresh one is built and closed), or an env
            instance (reused and left open; its generator is left seeded by the last episode).
            An env of batch size ``[N]`` (a :class:`~ppl_rl.envs.SkillBatchEnv`, or any base env
            with ``set_seeds``) runs N episodes at a time (same seeds, same per-episode sampling
            noise, same results as one at a time); an env of batch size ``[]`` runs one at a time.
        n_episodes: number of episodes (initial states).
        seed: evaluation seed; episode ``e`` uses ``episode_seeds(seed, skill, n)[e]``.
        max_steps: cap on control steps per episode (``None``: the env's skill horizon, else the
            env's own done flags).
        video_dir: where to write videos (``<video_dir>/<skill>_ep<e>_seed<s>_<ok|fail>.mp4``).
        n_video: how many of the first episodes to write (needs :data:`ppl_rl.keys.IMAGE`).
        skill: the skill's index or name, for the seeds (and video names).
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
    if max_steps is not None and max_steps <= 0:
        raise ValueError(f"max_steps must be > 0, got {max_steps}.")
    episodes = range(n_episodes) if episodes is None else episodes
    if not (isinstance(episodes, range) and episodes.step == 1
            and 0 <= episodes.start < episodes.stop <= n_episodes):
        raise ValueError(f"episodes must be a non-empty range with step 1 inside [0, {n_episodes}), "
                         f"got {episodes!r}.")
    seeds = episode_seeds(seed, skill, episodes.stop)[episodes.start:]
    own_env = not isinstance(env_fn, EnvBase)
    env = env_fn() if own_env else env_fn
    if not isinstance(env, EnvBase):
        raise TypeError(f"env_fn must build a torchrl EnvBase, got {type(env).__name__}.")
    was_training = policy.training if isinstance(policy, torch.nn.Module) else None
    try:
        _check_env(env, n_video)
        if was_training:
            policy.eval()
        t0 = time.perf_counter()
        # fork_rng: torch's global generator is re-seeded per round; the caller's RNG state
        # (training) must come out of evaluation untouched.
        with (torch.random.fork_rng(devices=[]), torch.no_grad(),
              set_exploration_type(ExplorationType.DETERMINISTIC)):
            done = _run_episodes(policy, env, seeds, max_steps=max_steps, video_dir=video_dir, n_video=n_video,
                                 skill=skill, progress=progress, video_fps=video_fps, desc=desc,
                                 first=episodes.start)
        return EvalResult.from_episodes(done, time.perf_counter() - t0)
    finally:
        if was_training:
            policy.train()
        if own_env:
            env.close()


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
