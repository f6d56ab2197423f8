"""The nine skills of the ``tabletop`` suite: initial states, success predicates, expert plans.

Every skill shares one scene (all objects are always present, each in its own randomised
region) and differs in its instruction, its initial articulation (drawer opening), its success
predicate and its scripted expert. The expert is a list of waypoint :class:`Phase` objects whose
targets are computed from privileged simulator state when the phase starts, with randomised
offsets drawn once per episode, so demonstrations vary.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from ppl_rl.envs import scene
from ppl_rl.envs.sim import TabletopSim

OPEN, CLOSE = -1.0, 1.0

#: Randomisation region of every object: (x_low, x_high), (y_low, y_high), (yaw_low, yaw_high).
OBJECT_REGIONS: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "cube": ((-0.12, -0.03), (-0.06, 0.02), (-0.5, 0.5)),
    # The mug's handle (local +x) points towards the camera, away from the drawer.
    "mug": ((-0.12, -0.05), (0.10, 0.18), (math.pi - 0.5, math.pi + 0.5)),
    "banana": ((-0.16, -0.08), (-0.26, -0.17), (-0.3, 0.3)),
    "plate": ((0.06, 0.12), (-0.06, 0.03), (-math.pi, math.pi)),
    "pot": ((0.28, 0.33), (-0.26, -0.20), (-0.25, 0.25)),
}
#: Resting height of each object's body origin.
OBJECT_Z = {
    "cube": scene.CUBE_HALF,
    "mug": scene.MUG_HALF_HEIGHT,
    "banana": scene.BANANA_RADIUS,
    "plate": scene.PLATE_HALF_HEIGHT,
    "pot": scene.POT_HALF_HEIGHT,
}


@dataclass
class Phase:
    """One waypoint phase of a scripted expert.

    Args:
        name: primitive name (``reach``, ``grasp``, ``lift``, ``move``, ``place``, ``release``,
            ``hook``, ``pull``, ``push``, ``press``).
        target: ``f(sim) -> xyz`` evaluated once when the phase starts; ``None`` holds the
            position the gripper has at the start of the phase.
        grip: gripper command during the phase.
        tol: distance (metres) to the target at which the phase is done.
        wait: minimum number of control steps in the phase (lets the fingers close/open).
        max_steps: the phase ends after this many steps even if the target is not reached.
        speed: action scale in ``(0, 1]`` for slow, careful motions.
    """

    name: str
    target: Callable[[TabletopSim], np.ndarray] | None
    grip: float
    tol: float = 0.008
    wait: int = 0
    max_steps: int = 40
    speed: float = 1.0


@dataclass
class SkillSpec:
    """A skill of a suite.

    Args:
        name: identifier, e.g. ``"grasp_cube"``.
        instruction: natural-language instruction, e.g. ``"grasp the cube"``.
        horizon: maximum number of control steps of an episode.
        stage: ``"pretrain"`` or ``"lifelong"``.
        primitives: motion primitives the skill is made of (documentation and analysis).
        index: position of the skill in its suite (set by the suite).
    """

    name: str
    instruction: str
    horizon: int
    stage: str
    primitives: tuple[str, ...]
    index: int = -1
    init_fn: Callable[[TabletopSim, np.random.Generator], dict] = field(default=None, repr=False)
    success_fn: Callable[[TabletopSim, dict], bool] = field(default=None, repr=False)
    plan_fn: Callable[[TabletopSim, np.random.Generator], list[Phase]] = field(default=None, repr=False)


# --- initial states --------------------------------------------------------------------------
def _place_all(sim: TabletopSim, rng: np.random.Generator, drawer_opening: float = 0.0) -> dict:
    sim.reset_pose(rng)
    for name in scene.OBJECTS:
        (xl, xh), (yl, yh), (al, ah) = OBJECT_REGIONS[name]
        sim.place_object(name, rng.uniform(xl, xh), rng.uniform(yl, yh), rng.uniform(al, ah),
                         OBJECT_Z[name])
    sim.set_drawer(drawer_opening)
    sim.settle()
    return {"pot_handle_tip": sim.pot_handle_tip()}


def _init_default(sim: TabletopSim, rng: np.random.Generator) -> dict:
    return _place_all(sim, rng)


def _init_drawer_open(lo: float, hi: float) -> Callable[[TabletopSim, np.random.Generator], dict]:
    def init(sim: TabletopSim, rng: np.random.Generator) -> dict:
        return _place_all(sim, rng, drawer_opening=float(rng.uniform(lo, hi)))

    return init


# --- success predicates ----------------------------------------------------------------------
def _lifted(obj: str, height: float) -> Callable[[TabletopSim, dict], bool]:
    def success(sim: TabletopSim, info: dict) -> bool:
        if sim.obj_pos(obj)[2] < OBJECT_Z[obj] + height:
            return False
        return all(sim.fingers_touching(obj))

    return success


def _on_plate(obj: str, margin: float = 0.02) -> Callable[[TabletopSim, dict], bool]:
    def success(sim: TabletopSim, info: dict) -> bool:
        p, plate = sim.obj_pos(obj), sim.obj_pos("plate")
        if math.hypot(p[0] - plate[0], p[1] - plate[1]) > scene.PLATE_RADIUS - margin:
            return False
        bottom = p[2] - OBJECT_Z[obj]
        plate_top = plate[2] + scene.PLATE_HALF_HEIGHT
        if not (plate_top - 0.006 < bottom < plate_top + 0.012):
            return False
        return sim.obj_up_z(obj) > 0.9 and not any(sim.fingers_touching(obj))

    return success


def _drawer_at_least(opening: float) -> Callable[[TabletopSim, dict], bool]:
    return lambda sim, info: sim.drawer_opening() >= opening


def _drawer_at_most(opening: float) -> Callable[[TabletopSim, dict], bool]:
    return lambda sim, info: sim.drawer_opening() <= opening


def _button_pressed(sim: TabletopSim, info: dict) -> bool:
    return sim.button_pos() <= -0.009


def _pot_pushed(sim: TabletopSim, info: dict) -> bool:
    # "Aside" = the handle tip moved sideways (towards -y) by at least 5 cm.
    return info["pot_handle_tip"][1] - sim.pot_handle_tip()[1] >= 0.05


def _mug_in_drawer(sim: TabletopSim, info: dict) -> bool:
    p = sim.obj_pos("mug")
    # Centre of the tray in the world: the drawer body moves along -x by its opening.
    cx = scene.CABINET_POS[0] - sim.drawer_opening()
    cy = scene.CABINET_POS[1]
    hx, hy = scene.DRAWER_INNER_HALF
    if abs(p[0] - cx) > hx - 0.01 or abs(p[1] - cy) > hy - 0.01:
        return False
    if p[2] - scene.MUG_HALF_HEIGHT > scene.DRAWER_BOTTOM_Z + 0.012:
        return False
    return sim.obj_up_z("mug") > 0.9 and not any(sim.fingers_touching("mug"))


# --- expert plans ----------------------------------------------------------------------------
#: Pre-grasp gripper command per object: small objects are approached half open, so that the
#: fingers stay clear of neighbouring objects; the mug needs the full opening.
PRE_GRASP_OPEN = {"cube": (-0.5, -0.3), "banana": (-0.5, -0.3), "mug": (-1.0, -1.0)}


def _grasp_phases(obj: str, rng: np.random.Generator, grasp_dz: float = 0.0) -> list[Phase]:
    """Reach above ``obj``, descend, close the fingers."""
    pre = float(rng.uniform(*PRE_GRASP_OPEN[obj]))
    jx, jy = rng.uniform(-0.004, 0.004, size=2)
    above = rng.uniform(0.07, 0.1)
    dz = grasp_dz + rng.uniform(-0.003, 0.003)

    def over(sim: TabletopSim) -> np.ndarray:
        p = sim.obj_pos(obj)
        return np.array([p[0] + jx, p[1] + jy, p[2] + above])

    def at(sim: TabletopSim) -> np.ndarray:
        p = sim.obj_pos(obj)
        return np.array([p[0] + jx, p[1] + jy, max(p[2] + dz, scene.WORKSPACE_LOW[2])])

    return [
        Phase("reach", over, pre, tol=0.012, max_steps=40),
        Phase("reach", at, pre, tol=0.005, max_steps=25, speed=0.6),
        Phase("grasp", None, CLOSE, tol=1.0, wait=6, max_steps=6),
    ]


def _lift_phase(rng: np.random.Generator, height: tuple[float, float] = (0.15, 0.2)) -> Phase:
    z = rng.uniform(*height)
    return Phase("lift", lambda sim: np.array([*sim.tcp()[:2], z]), CLOSE, tol=0.01, max_steps=30)


def _carry_phases(obj: str, goal: Callable[[TabletopSim], np.ndarray], rng: np.random.Generator,
                  carry_z: float) -> list[Phase]:
    """Move the held ``obj`` above ``goal(sim)`` (its desired body position), lower, release."""
    offset: dict[str, np.ndarray] = {}

    def above(sim: TabletopSim) -> np.ndarray:
        # Held-object offset from the TCP, measured once the object is lifted.
        offset["d"] = sim.obj_pos(obj) - sim.tcp()
        g = goal(sim) - offset["d"]
        return np.array([g[0], g[1], carry_z])

    def down(sim: TabletopSim) -> np.ndarray:
        return goal(sim) - offset["d"]

    return [
        Phase("move", above, CLOSE, tol=0.01, max_steps=60, speed=0.7),
        Phase("place", down, CLOSE, tol=0.006, max_steps=30, speed=0.6),
        Phase("release", None, OPEN, tol=1.0, wait=6, max_steps=6),
        Phase("lift", lambda sim: sim.tcp() + np.array([0.0, 0.0, 0.08]), OPEN, tol=0.01, max_steps=30),
    ]


def _plan_grasp(obj: str) -> Callable[[TabletopSim, np.random.Generator], list[Phase]]:
    def plan(sim: TabletopSim, rng: np.random.Generator) -> list[Phase]:
        return [*_grasp_phases(obj, rng), _lift_phase(rng)]

    return plan


def _plan_place_on_plate(obj: str) -> Callable[[TabletopSim, np.random.Generator], list[Phase]]:
    def plan(sim: TabletopSim, rng: np.random.Generator) -> list[Phase]:
        jx, jy = rng.uniform(-0.012, 0.012, size=2)
        drop = rng.uniform(0.003, 0.007)

        def goal(s: TabletopSim) -> np.ndarray:
            plate = s.obj_pos("plate")
            z = plate[2] + scene.PLATE_HALF_HEIGHT + OBJECT_Z[obj] + drop
            return np.array([plate[0] + jx, plate[1] + jy, z])

        return [*_grasp_phases(obj, rng), _lift_phase(rng, (0.13, 0.17)),
                *_carry_phases(obj, goal, rng, carry_z=float(rng.uniform(0.13, 0.17)))]

    return plan


def _plan_put_mug_in_drawer(sim: TabletopSim, rng: np.random.Generator) -> list[Phase]:
    # Far enough from the front wall for the handle (towards -x) to clear it, and clear of the
    # cabinet front (x = DRAWER_FRONT_X) at the back.
    ux = rng.uniform(0.068, 0.08)
    jy = rng.uniform(-0.02, 0.02)
    drop = rng.uniform(0.004, 0.008)

    def goal(s: TabletopSim) -> np.ndarray:
        front = scene.DRAWER_FRONT_X - s.drawer_opening()
        z = scene.DRAWER_BOTTOM_Z + scene.MUG_HALF_HEIGHT + drop
        x = min(front + ux, scene.DRAWER_FRONT_X - scene.MUG_RADIUS - 0.008)
        return np.array([x, scene.CABINET_POS[1] + jy, z])

    return [*_grasp_phases("mug", rng, grasp_dz=0.005), _lift_phase(rng, (0.17, 0.2)),
            *_carry_phases("mug", goal, rng, carry_z=float(rng.uniform(0.17, 0.2)))]


def _plan_open_drawer(sim: TabletopSim, rng: np.random.Generator) -> list[Phase]:
    # Hook: drop the closed fingers into the gap between the handle bar and the drawer front.
    jy = rng.uniform(-0.025, 0.025)
    gap_x = 0.006 + 0.5 * (scene.DRAWER_HANDLE_OFFSET - 0.006)  # bar centre -> gap centre
    hook_z = rng.uniform(0.03, 0.036)
    pull = rng.uniform(0.145, 0.155)
    start: dict[str, float] = {}

    def over(s: TabletopSim) -> np.ndarray:
        h = s.drawer_handle()
        return np.array([h[0] + gap_x, h[1] + jy, 0.11])

    def hook(s: TabletopSim) -> np.ndarray:
        h = s.drawer_handle()
        start["x"] = h[0] + gap_x
        return np.array([h[0] + gap_x, h[1] + jy, hook_z])

    def pulled(s: TabletopSim) -> np.ndarray:
        return np.array([start["x"] - pull, scene.CABINET_POS[1] + jy, hook_z])

    return [
        Phase("reach", over, CLOSE, tol=0.006, max_steps=40),
        Phase("hook", hook, CLOSE, tol=0.006, max_steps=25, speed=0.6),
        Phase("pull", pulled, CLOSE, tol=0.008, max_steps=40, speed=0.7),
    ]


def _plan_close_drawer(sim: TabletopSim, rng: np.random.Generator) -> list[Phase]:
    jy = rng.uniform(-0.025, 0.025)
    push_z = rng.uniform(0.04, 0.05)
    standoff = rng.uniform(0.035, 0.05)
    bar_closed = scene.DRAWER_FRONT_X - scene.DRAWER_HANDLE_OFFSET

    def over(s: TabletopSim) -> np.ndarray:
        h = s.drawer_handle()
        return np.array([h[0] - standoff, h[1] + jy, 0.11])

    def down(s: TabletopSim) -> np.ndarray:
        h = s.drawer_handle()
        return np.array([h[0] - standoff, h[1] + jy, push_z])

    def pushed(s: TabletopSim) -> np.ndarray:
        # Fingers against the bar's front face (bar half depth 6 mm) when the drawer is shut, plus
        # 1 cm further so the drawer reaches its stop.
        x = bar_closed - 0.006 - scene.FINGER_HALF_X + 0.01
        return np.array([x, s.drawer_handle()[1] + jy, push_z])

    return [
        Phase("reach", over, CLOSE, tol=0.01, max_steps=40),
        Phase("reach", down, CLOSE, tol=0.008, max_steps=25),
        Phase("push", pushed, CLOSE, tol=0.006, max_steps=50, speed=0.8),
    ]


def _plan_press_button(sim: TabletopSim, rng: np.random.Generator) -> list[Phase]:
    jx, jy = rng.uniform(-0.006, 0.006, size=2)
    over_z = rng.uniform(0.09, 0.12)
    bx, by = scene.BUTTON_POS
    # TCP height at which the fingertips (1.2 cm below the TCP) are past the full travel.
    press_z = scene.BUTTON_TOP_Z - scene.BUTTON_TRAVEL + 0.012 - 0.006
    return [
        Phase("reach", lambda s: np.array([bx + jx, by + jy, over_z]), CLOSE, tol=0.008, max_steps=40),
        Phase("press", lambda s: np.array([bx + jx, by + jy, press_z]), CLOSE, tol=0.004, max_steps=25,
              speed=0.7),
        Phase("lift", lambda s: np.array([bx + jx, by + jy, over_z]), CLOSE, tol=0.01, max_steps=20),
    ]


def _plan_push_pot_handle(sim: TabletopSim, rng: np.random.Generator) -> list[Phase]:
    # Push the handle towards -y from its +y side, at a point along the handle.
    along = rng.uniform(0.085, 0.11)
    side = rng.uniform(0.045, 0.06)
    push = rng.uniform(0.09, 0.11)
    push_z = rng.uniform(0.028, 0.034)
    start: dict[str, np.ndarray] = {}

    def point(s: TabletopSim) -> np.ndarray:
        yaw = s.obj_yaw("pot")
        p = s.obj_pos("pot")
        return np.array([p[0] - along * math.cos(yaw), p[1] - along * math.sin(yaw)])

    def over(s: TabletopSim) -> np.ndarray:
        x, y = point(s)
        return np.array([x, y + side, 0.1])

    def down(s: TabletopSim) -> np.ndarray:
        x, y = point(s)
        start["p"] = np.array([x, y + side, push_z])
        return start["p"]

    def pushed(s: TabletopSim) -> np.ndarray:
        return start["p"] - np.array([0.0, side + push, 0.0])

    return [
        Phase("reach", over, CLOSE, tol=0.01, max_steps=40),
        Phase("reach", down, CLOSE, tol=0.008, max_steps=25),
        Phase("push", pushed, CLOSE, tol=0.008, max_steps=40, speed=0.8),
    ]


def tabletop_skills() -> list[SkillSpec]:
    """Returns the nine skills of the ``tabletop`` suite, pre-training skills first."""
    return [
        SkillSpec("grasp_cube", "grasp the cube", 80, "pretrain", ("reach", "grasp", "lift"),
                  init_fn=_init_default, success_fn=_lifted("cube", 0.05), plan_fn=_plan_grasp("cube")),
        SkillSpec("place_mug_on_plate", "place the mug on the plate", 150, "pretrain",
                  ("reach", "grasp", "lift", "move", "place"), init_fn=_init_default,
                  success_fn=_on_plate("mug"), plan_fn=_plan_place_on_plate("mug")),
        SkillSpec("open_drawer", "open the drawer", 100, "pretrain", ("reach", "hook", "pull"),
                  init_fn=_init_default, success_fn=_drawer_at_least(0.12), plan_fn=_plan_open_drawer),
        SkillSpec("push_pot_handle", "push the pot handle aside", 90, "pretrain", ("reach", "push"),
                  init_fn=_init_default, success_fn=_pot_pushed, plan_fn=_plan_push_pot_handle),
        SkillSpec("grasp_banana", "grasp the banana", 80, "lifelong", ("reach", "grasp", "lift"),
                  init_fn=_init_default, success_fn=_lifted("banana", 0.05), plan_fn=_plan_grasp("banana")),
        SkillSpec("place_cube_on_plate", "place the cube on the plate", 150, "lifelong",
                  ("reach", "grasp", "lift", "move", "place"), init_fn=_init_default,
                  success_fn=_on_plate("cube"), plan_fn=_plan_place_on_plate("cube")),
        SkillSpec("close_drawer", "close the drawer", 90, "lifelong", ("reach", "push"),
                  init_fn=_init_drawer_open(0.08, 0.15), success_fn=_drawer_at_most(0.01),
                  plan_fn=_plan_close_drawer),
        SkillSpec("press_button", "press the button", 80, "lifelong", ("reach", "press"),
                  init_fn=_init_default, success_fn=_button_pressed, plan_fn=_plan_press_button),
        SkillSpec("put_mug_in_drawer", "put the mug in the drawer", 150, "lifelong",
                  ("reach", "grasp", "lift", "move", "place"), init_fn=_init_drawer_open(0.13, 0.15),
                  success_fn=_mug_in_drawer, plan_fn=_plan_put_mug_in_drawer),
    ]
