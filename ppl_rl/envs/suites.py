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


_SUITES = {"tabletop": (tabletop_skills, tabletop_state_bounds)}
#: Proprioceptive state dimensions per suite (tabletop: gripper position and width).
_PROPRIO_DIMS = {"tabletop": TABLETOP_PROPRIO_DIMS}


def list_suites() -> list[str]:
    """Returns the names of the registered suites."""
    return list(_SUITES)


def get_suite(name: str) -> Suite:
    """Returns a fresh :class:`Suite` by name.

    Raises:
        KeyError: for an unknown suite; the message lists the valid ones.
    """
    if name not in _SUITES:
        raise KeyError(f"Unknown suite {name!r}; valid suites are {list_suites()}.")
    skills, bounds = _SUITES[name]
    return Suite(name, skills(), state_bounds=bounds, proprio_dims=_PROPRIO_DIMS.get(name))
