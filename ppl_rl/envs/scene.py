"""The tabletop scene shared by every skill of the ``tabletop`` suite, as MJCF.

World frame: the table top is the plane ``z = 0``; ``+x`` points away from the camera (the robot
side is ``-x``), ``+y`` to the left as seen from the camera.

The gripper is a Cartesian parallel-jaw gripper: three slide joints (x, y, z) driven by stiff
position actuators, and two finger slide joints (along ``y``) driven by position actuators. Its
bodies are gravity-compensated, so the position actuators only fight contacts and held objects.
Grasping relies on real finger contacts (elliptic friction cones, torsional friction); nothing is
welded to the gripper.

Objects (free joints): cube, mug, banana, plate, pot with a handle. Articulated furniture: a
cabinet whose drawer slides along ``-x`` (open direction), and a spring-loaded button sliding
along ``-z``.
"""

from __future__ import annotations

#: Free-jointed objects, in the order of their state slots.
OBJECTS: tuple[str, ...] = ("cube", "mug", "banana", "plate", "pot")

#: Geometry constants the skills, experts and predicates rely on (metres).
CUBE_HALF = 0.02
MUG_RADIUS = 0.026
MUG_HALF_HEIGHT = 0.035
BANANA_RADIUS = 0.016
BANANA_HALF_LENGTH = 0.05
PLATE_RADIUS = 0.065
PLATE_HALF_HEIGHT = 0.006
POT_RADIUS = 0.05
POT_HALF_HEIGHT = 0.035
#: Handle of the pot, along the pot's local ``-x`` axis: from the rim to ``POT_HANDLE_TIP``.
POT_HANDLE_TIP = 0.12
POT_HANDLE_HALF_LEN = 0.035
POT_HANDLE_Z = 0.025  # height of the handle centre above the table
#: Cabinet (fixed) and drawer. The drawer front face is at ``x = DRAWER_FRONT_X - opening``.
CABINET_POS = (0.30, 0.30)
DRAWER_FRONT_X = 0.20
DRAWER_INNER_HALF = (0.085, 0.085)  # inner tray half size (x, y)
DRAWER_BOTTOM_Z = 0.012  # top face of the tray floor
DRAWER_MAX_OPEN = 0.16
#: Handle bar of the drawer: ``x = DRAWER_FRONT_X - DRAWER_HANDLE_OFFSET - opening``.
DRAWER_HANDLE_OFFSET = 0.055
DRAWER_HANDLE_Z = 0.045
DRAWER_HANDLE_HALF_Y = 0.05
#: Button (fixed base), its cap slides down by up to ``BUTTON_TRAVEL``.
BUTTON_POS = (0.02, -0.31)
BUTTON_TOP_Z = 0.05
BUTTON_TRAVEL = 0.014
#: Gripper: finger half opening range, workspace box of the tool centre point (TCP).
FINGER_MAX = 0.05
FINGER_HALF_X = 0.015  # half depth of a finger pad along x
WORKSPACE_LOW = (-0.28, -0.40, 0.012)
WORKSPACE_HIGH = (0.45, 0.40, 0.35)
GRIPPER_HOME = (-0.17, 0.0, 0.2)

_SCENE_XML = """
<mujoco model="ppl_tabletop">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{timestep}" cone="elliptic" impratio="5" integrator="implicitfast">
    {sleep_flag}
  </option>
  <visual>
    <!-- No shadow map and no multisampling: software rendering is about 100x faster. -->
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="4" numquads="1"/>
    <global offwidth="{offwidth}" offheight="{offheight}"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
  </visual>
  <default>
    <geom condim="4" friction="1.2 0.02 0.0005" solref="0.02 1" solimp="0.95 0.99 0.001"/>
    <default class="static">
      <geom contype="2" conaffinity="1"/>
    </default>
    <default class="drawer">
      <!-- The drawer never collides with its cabinet (the slide joint guides it). -->
      <geom contype="4" conaffinity="1" rgba="0.62 0.42 0.25 1" mass="0.05"/>
    </default>
    <default class="finger">
      <geom condim="6" friction="2.0 0.05 0.001" rgba="0.15 0.15 0.15 1" mass="0.02"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1"/>
    </default>
  </default>

  <worldbody>
    <light name="key" pos="-0.3 0.2 1.2" dir="0.3 -0.2 -1" directional="true"
           diffuse="0.8 0.8 0.8" specular="0.1 0.1 0.1" castshadow="false"/>
    <light name="fill" pos="0.4 -0.4 1.0" dir="-0.4 0.4 -1" directional="true"
           diffuse="0.3 0.3 0.3" specular="0 0 0" castshadow="false"/>
    <camera name="agentview" pos="-0.46 0 0.62" xyaxes="0 -1 0 0.72 0 0.69" fovy="55"/>
    <geom name="table" class="static" type="box" pos="0.25 0 -0.02" size="0.8 0.9 0.02"
          rgba="0.55 0.5 0.45 1"/>
    <geom name="backdrop" class="visual" type="box" pos="1.0 0 0.3" size="0.02 1.5 0.6"
          rgba="0.6 0.62 0.65 1"/>

    <!-- Gripper: TCP is the body origin, between the fingertips' centres. -->
    <body name="gripper" pos="{home}" gravcomp="1">
      <joint name="grip_x" type="slide" axis="1 0 0" damping="60" range="{rx}"/>
      <joint name="grip_y" type="slide" axis="0 1 0" damping="60" range="{ry}"/>
      <joint name="grip_z" type="slide" axis="0 0 1" damping="60" range="{rz}"/>
      <geom name="palm" type="box" pos="0 0 0.075" size="0.02 0.065 0.012" rgba="0.2 0.2 0.22 1"
            mass="0.4"/>
      <geom name="wrist" class="visual" type="cylinder" pos="0 0 0.105" size="0.013 0.02"
            rgba="0.3 0.3 0.32 1"/>
      <site name="tcp" pos="0 0 0" size="0.004" rgba="1 0 0 0"/>
      <body name="finger_left" pos="0 0 0" gravcomp="1">
        <joint name="finger_left" type="slide" axis="0 1 0" range="0 {fmax}" damping="60"
               armature="0.2"/>
        <geom name="finger_left" class="finger" type="box" pos="0 0.009 0.028"
              size="{fhx} 0.009 0.04"/>
      </body>
      <body name="finger_right" pos="0 0 0" gravcomp="1">
        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {fmax}" damping="60"
               armature="0.2"/>
        <geom name="finger_right" class="finger" type="box" pos="0 -0.009 0.028"
              size="{fhx} 0.009 0.04"/>
      </body>
    </body>

    <body name="cube" pos="-0.08 0 {cube_z}">
      <freejoint name="cube"/>
      <geom name="cube" type="box" size="{cube} {cube} {cube}" rgba="0.85 0.12 0.1 1" mass="0.05"/>
    </body>

    <body name="mug" pos="-0.08 0.18 {mug_z}">
      <freejoint name="mug"/>
      <geom name="mug" type="cylinder" size="{mug_r} {mug_h}" rgba="0.1 0.35 0.85 1" mass="0.08"/>
      <geom name="mug_handle" type="box" pos="{mug_hx} 0 0" size="0.012 0.006 0.022"
            rgba="0.1 0.35 0.85 1" mass="0.005"/>
    </body>

    <body name="banana" pos="-0.12 -0.2 {banana_r}">
      <freejoint name="banana"/>
      <geom name="banana" type="capsule" fromto="-{banana_l} 0 0 {banana_l} 0 0" size="{banana_r}"
            rgba="0.95 0.85 0.1 1" mass="0.05" condim="6"
            friction="1.2 0.02 0.002"/>
      <geom name="banana_tip" class="visual" type="sphere" pos="{banana_tip} 0 0" size="0.008"
            rgba="0.35 0.25 0.05 1"/>
    </body>

    <body name="plate" pos="0.12 -0.02 {plate_h}">
      <freejoint name="plate"/>
      <geom name="plate" type="cylinder" size="{plate_r} {plate_h}" rgba="0.95 0.95 0.95 1"
            mass="0.25"/>
    </body>

    <body name="pot" pos="0.31 -0.18 {pot_h}">
      <freejoint name="pot"/>
      <geom name="pot" type="cylinder" size="{pot_r} {pot_h}" rgba="0.25 0.6 0.3 1" mass="0.35"/>
      <geom name="pot_handle" type="box" pos="{pot_hx} 0 {pot_hz}" size="{pot_hl} 0.012 0.01"
            rgba="0.1 0.1 0.1 1" mass="0.03"/>
    </body>

    <!-- Cabinet: open towards -x. Walls only, so the drawer can slide in. -->
    <body name="cabinet" pos="{cab_x} {cab_y} 0">
      <geom class="static" type="box" pos="0 0 0.1" size="0.1 0.11 0.008" rgba="0.45 0.3 0.18 1"/>
      <geom class="static" type="box" pos="0 0.104 0.05" size="0.1 0.006 0.05"
            rgba="0.45 0.3 0.18 1"/>
      <geom class="static" type="box" pos="0 -0.104 0.05" size="0.1 0.006 0.05"
            rgba="0.45 0.3 0.18 1"/>
      <geom class="static" type="box" pos="0.094 0 0.05" size="0.006 0.11 0.05"
            rgba="0.45 0.3 0.18 1"/>
      <body name="drawer" pos="0 0 0">
        <joint name="drawer" type="slide" axis="-1 0 0" range="0 {dmax}" damping="8"
               frictionloss="0.3"/>
        <geom class="drawer" name="drawer_bottom" type="box" pos="0 0 0.006" size="0.095 0.095 0.006"/>
        <geom class="drawer" name="drawer_front" type="box" pos="-0.095 0 0.041" size="0.005 0.095 0.029"
              rgba="0.7 0.5 0.3 1"/>
        <geom class="drawer" name="drawer_back" type="box" pos="0.09 0 0.041" size="0.005 0.095 0.029"/>
        <geom class="drawer" name="drawer_left" type="box" pos="0 0.09 0.041" size="0.095 0.005 0.029"/>
        <geom class="drawer" name="drawer_right" type="box" pos="0 -0.09 0.041" size="0.095 0.005 0.029"/>
        <geom class="drawer" name="drawer_post_l" type="box" pos="-0.125 0.045 {dh_z}" size="0.03 0.006 0.006"
              rgba="0.85 0.85 0.85 1"/>
        <geom class="drawer" name="drawer_post_r" type="box" pos="-0.125 -0.045 {dh_z}" size="0.03 0.006 0.006"
              rgba="0.85 0.85 0.85 1"/>
        <geom class="drawer" name="drawer_handle" type="box" pos="-0.155 0 {dh_z}" size="0.006 {dh_y} 0.008"
              rgba="0.85 0.85 0.85 1"/>
      </body>
    </body>

    <body name="button_base" pos="{btn_x} {btn_y} 0">
      <geom class="static" type="cylinder" pos="0 0 0.015" size="0.035 0.015" rgba="0.3 0.3 0.3 1"/>
      <body name="button" pos="0 0 0">
        <joint name="button" type="slide" axis="0 0 1" range="-{btn_travel} 0" stiffness="60"
               springref="0.01" damping="2"/>
        <geom name="button" class="drawer" type="cylinder" pos="0 0 0.04" size="0.022 0.01" rgba="0.9 0.1 0.6 1"
              mass="0.02"/>
      </body>
    </body>
  </worldbody>

  <contact>
    <exclude body1="finger_left" body2="finger_right"/>
  </contact>

  <actuator>
    <position name="act_x" joint="grip_x" kp="2500" forcerange="-60 60" ctrlrange="{rx}"/>
    <position name="act_y" joint="grip_y" kp="2500" forcerange="-60 60" ctrlrange="{ry}"/>
    <position name="act_z" joint="grip_z" kp="2500" forcerange="-60 60" ctrlrange="{rz}"/>
    <position name="act_finger_left" joint="finger_left" kp="1000" forcerange="-25 25"
              ctrlrange="0 {fmax}"/>
    <position name="act_finger_right" joint="finger_right" kp="1000" forcerange="-25 25"
              ctrlrange="0 {fmax}"/>
  </actuator>
</mujoco>
"""


def _has_sleep() -> bool:
    """Whether this MuJoCo knows the ``sleep`` option flag (island sleeping, MuJoCo 3.4 on)."""
    import mujoco

    major, minor = (int(x) for x in mujoco.__version__.split(".")[:2])
    return (major, minor) >= (3, 4)


def scene_xml(timestep: float = 0.005, offscreen_size: int = 128) -> str:
    """Returns the MJCF text of the tabletop scene.

    Args:
        timestep: physics time step in seconds. Defaults to ``0.005``.
        offscreen_size: size of the offscreen framebuffer (must be at least the rendered image
            size). Defaults to ``128``.

    Returns:
        The MJCF document as a string, ready for ``mujoco.MjModel.from_xml_string``.

    Example:
        >>> import mujoco
        >>> model = mujoco.MjModel.from_xml_string(scene_xml())
    """
    home = GRIPPER_HOME
    # Resting objects sleep (their islands are skipped) until a contact wakes them: a speed-up of
    # the MuJoCo versions that have island sleeping (3.4 on); older ones (the Meta-World install's
    # 3.3.0) do not know the flag, and simulate every body at every step.
    sleep_flag = '<flag sleep="enable"/>' if _has_sleep() else ""
    rng = [f"{lo - h:.4f} {hi - h:.4f}" for lo, hi, h in zip(WORKSPACE_LOW, WORKSPACE_HIGH, home)]
    return _SCENE_XML.format(
        sleep_flag=sleep_flag,
        timestep=timestep,
        offwidth=offscreen_size,
        offheight=offscreen_size,
        home=" ".join(str(v) for v in home),
        rx=rng[0],
        ry=rng[1],
        rz=rng[2],
        fmax=FINGER_MAX,
        fhx=FINGER_HALF_X,
        cube=CUBE_HALF,
        cube_z=CUBE_HALF,
        mug_r=MUG_RADIUS,
        mug_h=MUG_HALF_HEIGHT,
        mug_z=MUG_HALF_HEIGHT,
        mug_hx=MUG_RADIUS + 0.01,
        banana_l=BANANA_HALF_LENGTH,
        banana_r=BANANA_RADIUS,
        banana_tip=BANANA_HALF_LENGTH + BANANA_RADIUS,
        plate_r=PLATE_RADIUS,
        plate_h=PLATE_HALF_HEIGHT,
        pot_r=POT_RADIUS,
        pot_h=POT_HALF_HEIGHT,
        pot_hx=-(POT_HANDLE_TIP - POT_HANDLE_HALF_LEN),
        pot_hz=POT_HANDLE_Z - POT_HALF_HEIGHT,
        pot_hl=POT_HANDLE_HALF_LEN,
        cab_x=CABINET_POS[0],
        cab_y=CABINET_POS[1],
        dmax=DRAWER_MAX_OPEN,
        dh_z=DRAWER_HANDLE_Z,
        dh_y=DRAWER_HANDLE_HALF_Y,
        btn_x=BUTTON_POS[0],
        btn_y=BUTTON_POS[1],
        btn_travel=BUTTON_TRAVEL,
    )
