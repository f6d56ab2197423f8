"""Registry of skill suites."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ppl_rl.envs.sim import PROPRIO_DIMS as TABLETOP_PROPRIO_DIMS
from ppl_rl.envs.sim import state_bounds as tabletop_state_bounds
from ppl_rl.envs.skills import SkillSpec, tabletop_skills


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


def _metaworld_skills() -> list[SkillSpec]:
    from ppl_rl.envs.metaworld import metaworld_skills  # imports Meta-World: only when asked for

    return metaworld_skills()


def _metaworld_state_bounds() -> tuple[np.ndarray, np.ndarray]:
    from ppl_rl.envs.metaworld import state_bounds

    return state_bounds()


def _metaworld_missing() -> str | None:
    from ppl_rl.envs.metaworld import metaworld_missing

    return metaworld_missing()


_SUITES = {"tabletop": (tabletop_skills, tabletop_state_bounds),
           "metaworld": (_metaworld_skills, _metaworld_state_bounds)}
#: Proprioceptive state dimensions per suite (tabletop: gripper position and width; metaworld:
#: hand position and gripper opening).
_PROPRIO_DIMS = {"tabletop": TABLETOP_PROPRIO_DIMS, "metaworld": (0, 1, 2, 3)}
#: Suites that need an optional install: ``() -> why the suite cannot run here (one line) or None``.
_REQUIREMENTS = {"metaworld": _metaworld_missing}


def list_suites() -> list[str]:
    """Returns the names of the registered suites (installed or not, see :func:`suite_unavailable`)."""
    return list(_SUITES)


def suite_unavailable(name: str) -> str | None:
    """Why suite ``name`` cannot run in this environment (a missing optional install), or ``None``.

    Example:
        >>> suite_unavailable("tabletop") is None
        True
    """
    check = _REQUIREMENTS.get(name)
    return check() if check is not None else None


def get_suite(name: str) -> Suite:
    """Returns a fresh :class:`Suite` by name.

    Raises:
        KeyError: for an unknown suite; the message lists the valid ones.
        ModuleNotFoundError: the suite needs an optional install that is missing here (the
            message names the install command).
    """
    if name not in _SUITES:
        raise KeyError(f"Unknown suite {name!r}; valid suites are {list_suites()}.")
    missing = suite_unavailable(name)
    if missing:
        raise ModuleNotFoundError(missing)
    skills, bounds = _SUITES[name]
    return Suite(name, skills(), state_bounds=bounds, proprio_dims=_PROPRIO_DIMS.get(name))
