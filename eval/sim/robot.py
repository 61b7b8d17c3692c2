"""The bimanual robot: two jointed 6-DoF arms with parallel grippers, wrist F/T sensors and cameras.

Why jointed arms: on a gantry the joint efforts equal the contact force, so they would add nothing
to the wrist wrench. Here each arm is a serial chain (shoulder yaw, shoulder pitch, elbow, wrist
pitch, wrist yaw, wrist roll) driven by a joint-space impedance controller (MuJoCo `position`
actuators with stiffness `kp` and damping `kv`, gravity compensation routed through the actuators),
so a joint's effort is `kp (q* - q) - kv dq + g(q)`: it carries the configuration-dependent gravity
load, the commanded offset and joint friction, not just `J^T f` (paper Sec. III-A, the `e` stream).

Channel layout (J = 14, the order of `joint_state`, `joint_effort` and the action):
    0..5   left arm joints (radians)        6   left gripper opening (metres, 0 = closed)
    7..12  right arm joints (radians)       13  right gripper opening (metres)
F/T (12): left force xyz (N), left torque xyz (N m), right force xyz, right torque xyz, each in its
wrist sensor frame (MuJoCo's convention: the wrench the forearm exerts on the hand subtree, so a
hanging hand reads its own weight upwards and a contact push reduces it).

Frames: world z is up, the table top is z = 0, the robot faces +x. In a hand frame, x points along
the tool (away from the wrist), y is the finger-opening direction.
"""

from __future__ import annotations

import dataclasses

from psr_eval.sim.mjcf import look_at_xyaxes, vec

SIDES: tuple[str, ...] = ("left", "right")
ARM_JOINTS: tuple[str, ...] = ("shoulder_yaw", "shoulder_pitch", "elbow", "wrist_pitch", "wrist_yaw", "wrist_roll")
CAMERAS: tuple[str, ...] = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
ARM_DOF = len(ARM_JOINTS)
NUM_JOINTS = len(SIDES) * (ARM_DOF + 1)  # J = 14: six arm joints + one gripper per side
NUM_FT = 12


def joint_names() -> tuple[str, ...]:
    """The J channel names in observation/action order (left arm, left gripper, right arm, right gripper)."""
    names: list[str] = []
    for side in SIDES:
        names += [f"{side}_{j}" for j in ARM_JOINTS] + [f"{side}_gripper"]
    return tuple(names)


@dataclasses.dataclass(frozen=True)
class ToolSpec:
    """A tool held in a hand, described in the hand frame (x along the tool).

    The tool is held in a fixed grasp: it is rigidly part of the hand subtree (so the wrist F/T sees
    every contact on it) and the fingers close on its handle (so the gripper effort reads the grip).
    """

    geoms: str  # MJCF <geom .../> elements placed in the hand frame; "{side}" is substituted
    tcp: float  # x of the tool-centre point (the working tip) in the hand frame, metres
    handle_half_width: float = 0.012  # half-width of the handle the fingers close on, metres


@dataclasses.dataclass(frozen=True)
class RobotConfig:
    """Geometry, dynamics and camera placement of the bimanual robot (SI units)."""

    shoulder_x: float = -0.38  # shoulders sit behind the table's work area ...
    shoulder_y: float = 0.22  # ... at y = +/-shoulder_y (left arm at +y) ...
    shoulder_z: float = 0.42  # ... and this high above the table top
    upper_arm: float = 0.36  # shoulder pitch axis to elbow axis
    forearm: float = 0.33  # elbow axis to wrist pitch axis
    wrist_link: float = 0.04  # wrist pitch -> wrist yaw and wrist yaw -> wrist roll offsets
    hand_offset: float = 0.03  # wrist roll axis origin -> F/T sensor (hand frame origin)
    link_mass: tuple[float, ...] = (1.2, 2.0, 1.5, 0.45, 0.35, 0.25)
    hand_mass: float = 0.45
    finger_mass: float = 0.04
    # Joint-space impedance gains (N m / rad, N m s / rad); the tool-tip stiffness they give is
    # ~0.4-1.5 kN/m (vertical ~1.4 kN/m over the work area), so a 1 cm error in the commanded contact
    # height is a ~15 N force error. Compliant on purpose: a stiffer arm turns every error of a learned
    # policy's chunk into a force spike (with twice these gains, 10 mrad of chunked joint noise failed
    # every plug insertion), and damping scales with sqrt(kp) to keep the damping ratio.
    kp: tuple[float, ...] = (300.0, 300.0, 200.0, 60.0, 60.0, 30.0)
    kv: tuple[float, ...] = (21.0, 21.0, 14.0, 2.8, 2.8, 1.4)
    armature: tuple[float, ...] = (0.10, 0.10, 0.08, 0.03, 0.03, 0.02)  # reflected rotor inertia
    joint_friction: tuple[float, ...] = (0.3, 0.3, 0.2, 0.05, 0.05, 0.03)  # gearbox Coulomb friction, N m
    torque_limit: tuple[float, ...] = (80.0, 80.0, 60.0, 20.0, 20.0, 10.0)
    joint_range: tuple[tuple[float, float], ...] = (
        (-1.6, 1.6),
        (-1.0, 2.0),
        (-0.3, 2.8),
        (-2.6, 2.6),
        (-1.6, 1.6),
        (-3.0, 3.0),
    )
    gripper_kp: float = 1500.0  # N/m on the finger opening
    gripper_kv: float = 20.0
    gripper_force_limit: float = 30.0
    gripper_max_opening: float = 0.04
    head_camera_pos: tuple[float, float, float] = (-0.42, 0.0, 0.74)
    head_camera_target: tuple[float, float, float] = (0.12, 0.0, 0.0)
    head_camera_fovy: float = 50.0
    wrist_camera_pos: tuple[float, float, float] = (0.02, 0.0, -0.075)  # hand frame
    wrist_camera_target: tuple[float, float, float] = (0.22, 0.0, 0.0)  # hand frame
    wrist_camera_fovy: float = 70.0

    def __post_init__(self):
        for name in ("link_mass", "kp", "kv", "armature", "joint_friction", "torque_limit", "joint_range"):
            if len(getattr(self, name)) != ARM_DOF:
                raise ValueError(f"RobotConfig.{name}: expected {ARM_DOF} entries, got {len(getattr(self, name))}")


def _arm_xml(cfg: RobotConfig, side: str, tool: ToolSpec | None) -> str:
    """One arm as nested bodies, from the shoulder mount to the tool tip."""
    y = cfg.shoulder_y if side == "left" else -cfg.shoulder_y
    m = cfg.link_mass
    handle_w = tool.handle_half_width if tool is not None else 0.0
    tcp = tool.tcp if tool is not None else 0.105
    tool_geoms = tool.geoms.format(side=side) if tool is not None else ""
    finger_w = 0.004

    def joint(i: int) -> str:
        axis = {0: "0 0 1", 1: "0 1 0", 2: "0 1 0", 3: "0 1 0", 4: "0 0 1", 5: "1 0 0"}[i]
        lo, hi = cfg.joint_range[i]
        return (
            f'<joint name="{side}_{ARM_JOINTS[i]}" axis="{axis}" range="{lo:g} {hi:g}" armature="{cfg.armature[i]:g}" '
            f'frictionloss="{cfg.joint_friction[i]:g}" damping="0.2" actuatorgravcomp="true"/>'
        )

    wl = cfg.wrist_link
    # Link geoms are visual only (class "link"); the hand, fingers and tool collide.
    return f"""
    <body name="{side}_mount" pos="{vec((cfg.shoulder_x, y, cfg.shoulder_z))}">
      <geom class="link" type="cylinder" size="0.055 0.05" pos="0 0 -0.05" rgba="0.25 0.27 0.30 1"/>
      <body name="{side}_link1" gravcomp="1">
        {joint(0)}
        <geom class="link" type="cylinder" size="0.045 0.04" mass="{m[0]:g}"/>
        <body name="{side}_link2" gravcomp="1">
          {joint(1)}
          <geom class="link" type="capsule" fromto="0 0 0 {cfg.upper_arm:g} 0 0" size="0.04" mass="{m[1]:g}"/>
          <body name="{side}_link3" pos="{cfg.upper_arm:g} 0 0" gravcomp="1">
            {joint(2)}
            <geom class="link" type="capsule" fromto="0 0 0 {cfg.forearm:g} 0 0" size="0.033" mass="{m[2]:g}"
                  rgba="0.85 0.86 0.88 1"/>
            <body name="{side}_link4" pos="{cfg.forearm:g} 0 0" gravcomp="1">
              {joint(3)}
              <geom class="link" type="capsule" fromto="0 0 0 {wl:g} 0 0" size="0.028" mass="{m[3]:g}"/>
              <body name="{side}_link5" pos="{wl:g} 0 0" gravcomp="1">
                {joint(4)}
                <geom class="link" type="sphere" size="0.027" mass="{m[4]:g}"/>
                <body name="{side}_link6" pos="{wl:g} 0 0" gravcomp="1">
                  {joint(5)}
                  <geom class="link" type="cylinder" fromto="0 0 0 {cfg.hand_offset:g} 0 0" size="0.03" mass="{m[5]:g}"/>
                  <body name="{side}_hand" pos="{cfg.hand_offset:g} 0 0" gravcomp="1">
                    <site name="{side}_ft" size="0.01" rgba="1 0 0 0.3"/>
                    <geom class="hand" type="box" pos="0.025 0 0" size="0.025 0.035 0.022" mass="{cfg.hand_mass:g}"
                          rgba="0.2 0.2 0.22 1"/>
                    <camera name="{side}_wrist_0_rgb" pos="{vec(cfg.wrist_camera_pos)}"
                            xyaxes="{look_at_xyaxes(cfg.wrist_camera_pos, cfg.wrist_camera_target, (-1, 0, 0))}"
                            fovy="{cfg.wrist_camera_fovy:g}"/>
                    <geom class="hand" type="box" pos="0.02 0 -0.07" size="0.012 0.015 0.008" rgba="0.1 0.1 0.1 1"
                          mass="0.01"/>
                    <body name="{side}_finger_a" gravcomp="1">
                      <joint name="{side}_finger_a" type="slide" axis="0 1 0" range="0 {cfg.gripper_max_opening:g}"
                             armature="0.01" damping="2" actuatorgravcomp="true"/>
                      <geom name="{side}_finger_a_pad" class="finger" type="box" pos="0.075 {finger_w:g} 0"
                            size="0.025 {finger_w:g} 0.012"
                            mass="{cfg.finger_mass:g}"/>
                    </body>
                    <body name="{side}_finger_b" gravcomp="1">
                      <joint name="{side}_finger_b" type="slide" axis="0 -1 0" range="0 {cfg.gripper_max_opening:g}"
                             armature="0.01" damping="2" actuatorgravcomp="true"/>
                      <geom name="{side}_finger_b_pad" class="finger" type="box" pos="0.075 {-finger_w:g} 0"
                            size="0.025 {finger_w:g} 0.012"
                            mass="{cfg.finger_mass:g}"/>
                    </body>
                    {_handle_xml(side, handle_w) if tool is not None else ""}
                    {tool_geoms}
                    <site name="{side}_tcp" pos="{tcp:g} 0 0" size="0.004" rgba="0 1 0 0.5"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def _handle_xml(side: str, half_width: float) -> str:
    return (
        f'<geom name="{side}_handle" class="handle" type="box" pos="0.075 0 0" '
        f'size="0.026 {half_width:g} 0.011" mass="0.03" rgba="0.35 0.35 0.38 1"/>'
    )


def robot_defaults_xml(cfg: RobotConfig) -> str:
    """Default classes the robot's geoms use (collision bits documented in `scene.py`)."""
    del cfg
    return """
    <default class="link"><geom contype="0" conaffinity="0" group="1" rgba="0.75 0.76 0.78 1"/></default>
    <default class="hand"><geom contype="0" conaffinity="0" group="1"/></default>
    <default class="finger"><geom contype="4" conaffinity="8" friction="1 0.01 0.001" rgba="0.15 0.15 0.15 1"/></default>
    <default class="handle"><geom contype="8" conaffinity="4"/></default>
    <default class="tool"><geom contype="2" conaffinity="1" friction="0.3 0.005 0.0001" group="2"/></default>"""


def robot_worldbody_xml(cfg: RobotConfig, tools: dict[str, ToolSpec | None]) -> str:
    """Torso, both arms (with their tools) and the head camera."""
    torso = f"""
    <body name="torso" pos="{cfg.shoulder_x - 0.06:g} 0 0">
      <geom class="link" type="box" pos="0 0 {cfg.shoulder_z / 2:g}" size="0.08 0.15 {cfg.shoulder_z / 2:g}"
            rgba="0.3 0.32 0.36 1"/>
      <geom class="link" type="box" pos="0 0 {cfg.shoulder_z + 0.02:g}" size="0.06 {cfg.shoulder_y + 0.03:g} 0.03"
            rgba="0.3 0.32 0.36 1"/>
    </body>
    <camera name="base_0_rgb" pos="{vec(cfg.head_camera_pos)}"
            xyaxes="{look_at_xyaxes(cfg.head_camera_pos, cfg.head_camera_target)}" fovy="{cfg.head_camera_fovy:g}"/>"""
    return torso + "".join(_arm_xml(cfg, side, tools.get(side)) for side in SIDES)


def robot_actuator_xml(cfg: RobotConfig) -> str:
    """Joint-space impedance (position actuators with kp/kv) in the J channel order."""
    lines = []
    for side in SIDES:
        for i, j in enumerate(ARM_JOINTS):
            lo, hi = cfg.joint_range[i]
            lim = cfg.torque_limit[i]
            lines.append(
                f'<position name="{side}_{j}" joint="{side}_{j}" kp="{cfg.kp[i]:g}" kv="{cfg.kv[i]:g}" '
                f'ctrlrange="{lo:g} {hi:g}" forcerange="{-lim:g} {lim:g}"/>'
            )
        lines.append(
            f'<position name="{side}_gripper" joint="{side}_finger_a" kp="{cfg.gripper_kp:g}" kv="{cfg.gripper_kv:g}" '
            f'ctrlrange="0 {cfg.gripper_max_opening:g}" '
            f'forcerange="{-cfg.gripper_force_limit:g} {cfg.gripper_force_limit:g}"/>'
        )
    return "\n    ".join(lines)


def robot_sensor_xml() -> str:
    """Wrist F/T (force then torque, left then right): the 12 F/T channels."""
    return "\n    ".join(f'<force name="{s}_force" site="{s}_ft"/>\n    <torque name="{s}_torque" site="{s}_ft"/>' for s in SIDES)


def robot_contact_xml(tools: dict[str, ToolSpec | None]) -> str:
    """Explicit finger-pad/handle contact pairs, one per finger of each hand that holds a tool.

    Why explicit: the finger bodies are children of the hand body that carries the handle, and
    MuJoCo's parent filter drops every dynamic contact between a body and its parent, so without
    these pairs the fingers would close to 0 through the handle and the gripper effort would read
    nothing. A `<pair>` bypasses that filter; its solver parameters match the scene's stiff contacts.
    """
    return "\n    ".join(
        f'<pair geom1="{side}_finger_{f}_pad" geom2="{side}_handle" condim="3" friction="1 1 0.01 0.001 0.001" '
        f'solref="0.004 1" solimp="0.95 0.99 0.001 0.5 2"/>'
        for side in SIDES
        if tools.get(side) is not None
        for f in ("a", "b")
    )


def robot_equality_xml() -> str:
    """Finger b mirrors finger a (one actuated gripper joint per hand)."""
    return "\n    ".join(
        f'<joint joint1="{s}_finger_b" joint2="{s}_finger_a" polycoef="0 1 0 0 0" solref="0.005 1"/>' for s in SIDES
    )
