"""Thin, allocation-light accessors over the MuJoCo model and data of the tabletop scene.

The environment, the skills (initial states, success predicates) and the scripted experts all
read privileged state through :class:`TabletopSim`, so that names and addresses are resolved
once, at construction.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np

from ppl_rl.envs import scene

#: Largest gripper displacement per control step for an action of 1 (metres).
MAX_DELTA = 0.01
#: How far the position target may lead the gripper (metres). Bounds the push force when the
#: gripper is blocked, instead of letting the target run away.
MAX_LEAD = 0.03

#: Size of the state vector: gripper pos (3), width (1), 5 objects x (pos 3 + yaw sin/cos 2),
#: drawer opening (1), button displacement (1).
STATE_DIM = 4 + 5 * len(scene.OBJECTS) + 2
#: The proprioceptive part of the state: gripper position (3) and width (1).
PROPRIO_DIMS = (0, 1, 2, 3)


def state_bounds() -> tuple[np.ndarray, np.ndarray]:
    """The range of every state dimension in this scene, float32 ``[STATE_DIM]`` each.

    Positions lie in the gripper's workspace (objects rest on or above the table, from
    ``scene.WORKSPACE_LOW`` z down to 0), the width in ``[0, 2 FINGER_MAX]``, yaw sin/cos in
    ``[-1, 1]``, the drawer and the button within their joint ranges. Policies normalise the state
    with these bounds rather than with one data set's range: a dimension that does not vary in the
    pre-training demos (the banana's height, the button) would otherwise be mapped to a constant
    and stay invisible to every later skill.
    """
    lo = np.empty(STATE_DIM, dtype=np.float32)
    hi = np.empty(STATE_DIM, dtype=np.float32)
    ws_lo, ws_hi = np.array(scene.WORKSPACE_LOW), np.array(scene.WORKSPACE_HIGH)
    lo[0:3], hi[0:3] = ws_lo, ws_hi
    lo[3], hi[3] = 0.0, 2 * scene.FINGER_MAX
    for k in range(len(scene.OBJECTS)):
        o = 4 + 5 * k
        lo[o:o + 3], hi[o:o + 3] = (ws_lo[0], ws_lo[1], 0.0), ws_hi
        lo[o + 3:o + 5], hi[o + 3:o + 5] = -1.0, 1.0
    lo[-2], hi[-2] = 0.0, scene.DRAWER_MAX_OPEN
    lo[-1], hi[-1] = -scene.BUTTON_TRAVEL, 0.002  # at rest the spring holds it 0.5 mm above 0
    return lo, hi


def yaw_of_quat(q: np.ndarray) -> float:
    """Returns the yaw (rotation about world ``z``) of a ``(w, x, y, z)`` quaternion."""
    w, x, y, z = q
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_of_yaw(yaw: float) -> np.ndarray:
    """Returns the ``(w, x, y, z)`` quaternion of a rotation by ``yaw`` about world ``z``."""
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


class TabletopSim:
    """MuJoCo model + data of the tabletop scene with named accessors.

    Args:
        timestep: physics time step in seconds.
        n_substeps: physics steps per control step.
        offscreen_size: offscreen framebuffer size (at least the rendered image size).

    Example:
        >>> sim = TabletopSim()
        >>> sim.reset_pose(rng=np.random.default_rng(0))
        >>> sim.state().shape
        (31,)
    """

    def __init__(self, timestep: float = 0.005, n_substeps: int = 10, offscreen_size: int = 128) -> None:
        self.model = mujoco.MjModel.from_xml_string(scene.scene_xml(timestep, offscreen_size))
        self.data = mujoco.MjData(self.model)
        self.n_substeps = int(n_substeps)
        m = self.model
        jid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)
        bid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, n)
        gid = lambda n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
        self._grip_qadr = np.array([m.jnt_qposadr[jid(n)] for n in ("grip_x", "grip_y", "grip_z")])
        self._finger_qadr = np.array([m.jnt_qposadr[jid(n)] for n in ("finger_left", "finger_right")])
        self._home = np.array(scene.GRIPPER_HOME)
        self._obj_qadr = {n: int(m.jnt_qposadr[jid(n)]) for n in scene.OBJECTS}
        self._obj_dadr = {n: int(m.jnt_dofadr[jid(n)]) for n in scene.OBJECTS}
        self._obj_bid = {n: bid(n) for n in scene.OBJECTS}
        self._drawer_qadr = int(m.jnt_qposadr[jid("drawer")])
        self._button_qadr = int(m.jnt_qposadr[jid("button")])
        self._gripper_bid = bid("gripper")
        self._finger_gid = (gid("finger_left"), gid("finger_right"))
        # geom ids per object body, for contact queries.
        self._obj_geoms = {
            n: set(np.flatnonzero(m.geom_bodyid == self._obj_bid[n]).tolist()) for n in scene.OBJECTS
        }
        self._drawer_bid = bid("drawer")
        self._ws_low = np.array(scene.WORKSPACE_LOW)
        self._ws_high = np.array(scene.WORKSPACE_HIGH)
        self._target = self._home.copy()
        self._light_key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_LIGHT, "key")
        self._light_fill = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_LIGHT, "fill")
        qadr = np.array([self._obj_qadr[n] for n in scene.OBJECTS])
        self._obj_pos_idx = qadr[:, None] + np.arange(3)
        self._obj_quat_idx = qadr[:, None] + np.arange(3, 7)

    # --- reading ------------------------------------------------------------------------
    def tcp(self) -> np.ndarray:
        """Tool centre point (between the fingers), world frame, ``[3]`` (a copy)."""
        return self._home + self.data.qpos[self._grip_qadr]

    def obj_pos(self, name: str) -> np.ndarray:
        """World position of an object's body origin, ``[3]`` (a copy)."""
        a = self._obj_qadr[name]
        return self.data.qpos[a : a + 3].copy()

    def obj_quat(self, name: str) -> np.ndarray:
        a = self._obj_qadr[name] + 3
        return self.data.qpos[a : a + 4].copy()

    def obj_yaw(self, name: str) -> float:
        return yaw_of_quat(self.obj_quat(name))

    def obj_up_z(self, name: str) -> float:
        """``z`` component of the object's local ``z`` axis (1 when upright)."""
        return float(self.data.xmat[self._obj_bid[name]][8])

    def drawer_opening(self) -> float:
        return float(self.data.qpos[self._drawer_qadr])

    def button_pos(self) -> float:
        """Button displacement (0 at rest, negative when pressed)."""
        return float(self.data.qpos[self._button_qadr])

    def pot_handle_tip(self) -> np.ndarray:
        """World position of the tip of the pot handle, ``[3]``."""
        yaw = self.obj_yaw("pot")
        p = self.obj_pos("pot")
        p[0] -= scene.POT_HANDLE_TIP * math.cos(yaw)
        p[1] -= scene.POT_HANDLE_TIP * math.sin(yaw)
        p[2] = scene.POT_HANDLE_Z
        return p

    def drawer_handle(self) -> np.ndarray:
        """World position of the centre of the drawer's handle bar, ``[3]``."""
        x = scene.DRAWER_FRONT_X - scene.DRAWER_HANDLE_OFFSET - self.drawer_opening()
        return np.array([x, scene.CABINET_POS[1], scene.DRAWER_HANDLE_Z])

    def fingers_touching(self, name: str) -> tuple[bool, bool]:
        """Whether the left/right finger is in contact with object ``name``."""
        geoms = self._obj_geoms[name]
        fl, fr = self._finger_gid
        left = right = False
        d = self.data
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if g1 in geoms or g2 in geoms:
                other = g2 if g1 in geoms else g1
                left |= other == fl
                right |= other == fr
        return left, right

    def state(self) -> np.ndarray:
        """The suite's state vector, float32 ``[STATE_DIM]`` (a fresh array)."""
        q = self.data.qpos
        s = np.empty(STATE_DIM, dtype=np.float32)
        s[0:3] = self._home + q[self._grip_qadr]
        s[3] = q[self._finger_qadr].sum()
        slots = s[4 : 4 + 5 * len(scene.OBJECTS)].reshape(len(scene.OBJECTS), 5)
        slots[:, 0:3] = q[self._obj_pos_idx]
        w, x, y, z = q[self._obj_quat_idx].T
        # sin/cos of the yaw straight from the quaternion: yaw = atan2(a, b).
        a = 2.0 * (w * z + x * y)
        b = 1.0 - 2.0 * (y * y + z * z)
        n = np.sqrt(a * a + b * b) + 1e-12
        slots[:, 3] = a / n
        slots[:, 4] = b / n
        s[-2] = q[self._drawer_qadr]
        s[-1] = q[self._button_qadr]
        return s

    # --- writing ------------------------------------------------------------------------
    def reset_pose(self, rng: np.random.Generator) -> None:
        """Resets physics and puts the gripper at a randomised home pose, fingers open."""
        mujoco.mj_resetData(self.model, self.data)
        start = self._home + rng.uniform([-0.03, -0.05, -0.03], [0.03, 0.05, 0.03])
        self.data.qpos[self._grip_qadr] = start - self._home
        self.data.qpos[self._finger_qadr] = scene.FINGER_MAX
        self._target = start.copy()
        self.data.ctrl[:3] = start - self._home
        self.data.ctrl[3:5] = scene.FINGER_MAX

    def place_object(self, name: str, x: float, y: float, yaw: float, z: float) -> None:
        a = self._obj_qadr[name]
        self.data.qpos[a : a + 3] = (x, y, z)
        self.data.qpos[a + 3 : a + 7] = quat_of_yaw(yaw)
        d = self._obj_dadr[name]
        self.data.qvel[d : d + 6] = 0.0

    def set_drawer(self, opening: float) -> None:
        self.data.qpos[self._drawer_qadr] = opening

    def settle(self, n: int = 20) -> None:
        """Steps physics with the current controls so that objects come to rest."""
        mujoco.mj_step(self.model, self.data, nstep=n)

    def apply_action(self, action: np.ndarray) -> None:
        """Sets actuator controls from a ``[4]`` action in ``[-1, 1]`` and steps physics.

        ``action[:3]`` moves the gripper's position target by up to :data:`MAX_DELTA` per axis;
        ``action[3]`` is the gripper command (+1 closes, -1 opens, linear in between).
        """
        a = np.clip(action, -1.0, 1.0)
        tcp = self.tcp()
        target = self._target + a[:3] * MAX_DELTA
        target = np.clip(target, tcp - MAX_LEAD, tcp + MAX_LEAD)
        target = np.clip(target, self._ws_low, self._ws_high)
        self._target = target
        ctrl = self.data.ctrl
        ctrl[:3] = target - self._home
        ctrl[3:5] = scene.FINGER_MAX * 0.5 * (1.0 - a[3])
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)

    def set_lights(self, colours: np.ndarray) -> None:
        """Sets light colours from a ``[4, 3]`` array (key, fill, ambient, head)."""
        m = self.model
        m.light_diffuse[self._light_key] = colours[0]
        m.light_diffuse[self._light_fill] = colours[1]
        m.vis.headlight.ambient[:] = colours[2]
        m.vis.headlight.diffuse[:] = colours[3]
