"""Registry of skill suites: one :class:`SuiteEntry` per suite (its skills, env and batched-env
factories, expert, proprioceptive state slice, state bounds and install requirement)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any

import numpy as np
import torch

from ppl_rl.envs.skills import SkillSpec


@dataclass
class Suite:
    """An ordered set of skills sharing one scene and one state layout.

    Args:
        name: suite name, e.g. ``"tabletop"``.
        skills: the skills, pre-training skills first; their ``index`` is set here.

    Example:
        >>> suite = get_suite("tabletop")
        >>> suite.skill("grasp_cube").instruction
        'grasp the cube'
    """

    name: str
    skills: list[SkillSpec] = field(default_factory=list)
    #: ``() -> (low, high)``: the range of every state dimension in the suite's scene.
    state_bounds: Callable[[], tuple[np.ndarray, np.ndarray]] | None = None
    #: The state dimensions that are proprioception (the robot's own; no object pose), read by a
    #: policy with ``policy.state=proprio``; ``None``: the suite does not say.
    proprio_dims: tuple[int, ...] | None = None
    #: Width of the action every skill of the suite takes.
    action_dim: int = 4
    #: Fixed initial states per skill (:attr:`SuiteEntry.fixed_initial_states`); 0: none.
    fixed_initial_states: int = 0

    def __post_init__(self) -> None:
        for i, s in enumerate(self.skills):
            s.index = i
        self._by_name = {s.name: s for s in self.skills}

    @property
    def skill_names(self) -> list[str]:
        return [s.name for s in self.skills]

    @property
    def pretrain_skills(self) -> list[str]:
        return [s.name for s in self.skills if s.stage == "pretrain"]

    @property
    def lifelong_skills(self) -> list[str]:
        return [s.name for s in self.skills if s.stage == "lifelong"]

    def skill(self, name: str) -> SkillSpec:
        """Returns the skill called ``name``.

        Raises:
            KeyError: for an unknown name; the message lists the valid ones.
        """
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(
                f"Unknown skill {name!r} in suite {self.name!r}; valid skills are {self.skill_names}."
            ) from None


@dataclass(frozen=True)
class SuiteEntry:
    """What the registry knows of a suite: how to build its skills, envs and expert.

    A suite is one module that defines an entry and one :func:`register_suite` call (the
    built-in suites: :data:`_BUILTIN`).

    Args:
        name: suite name (``env.suite=``).
        skills: ``() -> [SkillSpec]``, pre-training skills first.
        make_env: ``(skill, *, image_size, lighting, render, seed, device, suite_name) -> SkillEnv``.
        make_expert: ``(env, seed, noise) -> expert`` (a ``td -> td`` writing ``ACTION`` and
            ``EXPERT_ACTION``); ``env`` may be a ``TransformedEnv`` around the suite's env.
        make_batch_env: ``(skill, n_envs, *, image_size, lighting, render, seed, device, suite_name)
            -> env of batch size [n_envs]``; default: a :class:`~ppl_rl.envs.batched.SkillBatchEnv`
            of ``make_env`` elements.
        state_bounds: ``() -> (low, high)``, the range of every state dimension; ``None``: unknown.
        proprio_dims: the state dimensions that are proprioception (``policy.state=proprio``);
            ``None``: the suite does not say.
        missing: ``() -> why the suite cannot run here (one line, naming the install) or None``;
            ``None``: the suite needs no optional install.
        action_dim: width of the suite's action. Default 4 (``(dx, dy, dz, gripper)``).
        has_expert: ``skill name -> whether make_expert can build its expert`` (demonstration
            collection checks it before any work); ``None``: every skill has one.
        fixed_initial_states: ``n > 0``: every skill has ``n`` fixed initial states, env seeds
            ``0 .. n-1``, and its evaluation episodes start from them in order (LIBERO's protocol;
            test episodes and demonstrations keep seeded sampled states). Default 0: none.
    """

    name: str
    skills: Callable[[], list[SkillSpec]]
    make_env: Callable[..., Any]
    make_expert: Callable[..., Any]
    make_batch_env: Callable[..., Any] | None = None
    state_bounds: Callable[[], tuple[np.ndarray, np.ndarray]] | None = None
    proprio_dims: tuple[int, ...] | None = None
    missing: Callable[[], str | None] | None = None
    action_dim: int = 4
    fixed_initial_states: int = 0
    has_expert: Callable[[str], bool] | None = None

    def build_batch_env(self, skill: SkillSpec, n_envs: int, *, render: bool = True, seed: int | None = None,
                        device: str | torch.device = "cpu", **env_kwargs: Any):
        """The batched env of ``n_envs`` episodes of ``skill`` (``make_batch_env``, else a
        :class:`~ppl_rl.envs.batched.SkillBatchEnv` of ``make_env`` elements on the CPU)."""
        if self.make_batch_env is not None:
            return self.make_batch_env(skill, n_envs, render=render, seed=seed, device=device, **env_kwargs)
        from ppl_rl.envs.batched import SkillBatchEnv

        element = partial(self.make_env, skill, render=False, seed=None, device="cpu", **env_kwargs)
        return SkillBatchEnv(element, n_envs, render=render, seed=seed, device=device)


_REGISTRY: dict[str, SuiteEntry] = {}


def register_suite(entry: SuiteEntry) -> SuiteEntry:
    """Adds ``entry`` to the registry (replacing a suite of the same name); returns it."""
    _REGISTRY[entry.name] = entry
    return entry


def suite_entry(name: str) -> SuiteEntry:
    """The registry entry of suite ``name``.

    Raises:
        KeyError: for an unknown suite; the message lists the valid ones.
    """
    _load_builtin()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"Unknown suite {name!r}; valid suites are {list_suites()}.") from None


#: The built-in suites: ``(name, module)``; the module registers the suite's entry when imported
#: (Meta-World's module imports Meta-World itself only when one of its envs or skills is built).
_BUILTIN = (("tabletop", "ppl_rl.envs.tabletop"), ("metaworld", "ppl_rl.envs.metaworld"),
            *((name, "ppl_rl.envs.libero") for name in ("libero_goal", "libero_object", "libero_spatial", "libero_10")))


def _load_builtin() -> None:
    import importlib

    for name, module in _BUILTIN:
        if name not in _REGISTRY:
            importlib.import_module(module)


def list_suites() -> list[str]:
    """Returns the names of the registered suites (installed or not, see :func:`suite_unavailable`)."""
    _load_builtin()
    return list(_REGISTRY)


def suite_unavailable(name: str) -> str | None:
    """Why suite ``name`` cannot run in this environment (a missing optional install), or ``None``.

    Example:
        >>> suite_unavailable("tabletop") is None
        True
    """
    _load_builtin()
    entry = _REGISTRY.get(name)
    return entry.missing() if entry is not None and entry.missing is not None else None


def get_suite(name: str) -> Suite:
    """Returns a fresh :class:`Suite` by name.

    Raises:
        KeyError: for an unknown suite; the message lists the valid ones.
        ModuleNotFoundError: the suite needs an optional install that is missing here (the
            message names the install command).
    """
    entry = suite_entry(name)
    missing = suite_unavailable(name)
    if missing:
        raise ModuleNotFoundError(missing)
    return Suite(name, entry.skills(), state_bounds=entry.state_bounds, proprio_dims=entry.proprio_dims,
                 action_dim=entry.action_dim, fixed_initial_states=entry.fixed_initial_states)
