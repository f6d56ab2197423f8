"""The entities of each suite's privileged state: which state dimensions belong to the gripper, to
each object and to each articulation.

:class:`~ppl_rl.modules.encoders.EntityStateEncoder` (``policy.state_encoder=entity``) reads each
entity as a token through one shared encoder, so that the pose of an object no pre-training skill
acts on is read by weights that pre-training trained on the other objects.
"""

from __future__ import annotations

#: Meta-World v3's 39-d observation (goal visible): hand position (3) and gripper opening (1), two
#: objects' position and quaternion (7 each), the same 18 values one step earlier, and the goal (3).
#: An entity holds its current and its previous values.
METAWORLD_ENTITIES: tuple[tuple[int, ...], ...] = (
    (0, 1, 2, 3, 18, 19, 20, 21),  # hand and gripper
    tuple(range(4, 11)) + tuple(range(22, 29)),  # first object
    tuple(range(11, 18)) + tuple(range(29, 36)),  # second object
    (36, 37, 38),  # goal
)


#: LIBERO-GOAL's 40-d state (:class:`~ppl_rl.envs.libero.LiberoEnv`; every task of the suite has
#: the same scene): the proprioception (end-effector position and axis-angle, the two finger joints;
#: 8), the four movable objects in the BDDL's order (akita_black_bowl_1, cream_cheese_1,
#: wine_bottle_1, plate_1; position and quaternion, 7 each), then the four fixture joints sorted by
#: name (the stove's button, the cabinet's bottom, middle and top drawers; 1 each).
#: ``tests/envs/test_libero.py`` checks it against every task's env.
LIBERO_GOAL_ENTITIES: tuple[tuple[int, ...], ...] = (
    tuple(range(8)),
    *(tuple(range(8 + 7 * k, 15 + 7 * k)) for k in range(4)),
    *((36 + j,) for j in range(4)),
)


def tabletop_entities() -> tuple[tuple[int, ...], ...]:
    """The tabletop state's entities (:data:`ppl_rl.envs.sim.STATE_DIM`): the gripper (position,
    width), each object of ``scene.OBJECTS`` (position, yaw sin/cos), the drawer, the button."""
    from ppl_rl.envs import scene

    objects = tuple(tuple(range(4 + 5 * k, 9 + 5 * k)) for k in range(len(scene.OBJECTS)))
    end = 4 + 5 * len(scene.OBJECTS)
    return ((0, 1, 2, 3), *objects, (end,), (end + 1,))


def state_entities(suite: str) -> tuple[tuple[int, ...], ...] | None:
    """The entity layout of ``suite``'s privileged state, or ``None`` where the suite names none."""
    if suite == "tabletop":
        return tabletop_entities()
    if suite == "metaworld":
        return METAWORLD_ENTITIES
    if suite == "libero_goal":
        return LIBERO_GOAL_ENTITIES
    return None
