"""Assemble the full MJCF model: physics options, lighting, table, robot and one task's objects.

Rendering (software OpenGL, llvmpipe, on these CPUs): shadows are off everywhere (`castshadow="false"`, `shadowsize="0"`) and there is no
offscreen multisampling (`offsamples="0"`); one shadow-casting light costs ~6x in frame rate on these
CPUs (../shared/design/STACK.md, "Simulation on these CPUs"). There are no textures, and collision-only
geometry (the many boxes that make up round holes) is in group 3, which the cameras do not draw: frame
time grows with the number of drawn geoms.

Time: a 1/600 s physics step with 20 substeps per control step gives exactly 30 Hz control.

Collision bits (a pair collides when `contype_a & conaffinity_b` or `contype_b & conaffinity_a`):
    class    contype conaffinity  collides with
    scene        1        1       tools (static objects never collide with each other)
    tool         2        1       scene, moving parts
    moving      16        2       tools only (e.g. a press-fit bushing sliding in its housing)
    finger       4        8       handles only (the grip on the held tool) ...
    handle       8        4       fingers only (... via explicit `<pair>`s, `robot_contact_xml`: the
                                  parent filter drops the dynamic finger-handle contacts)
    link         0        0       nothing (arm links are visual)
Contacts are stiff (`solref` 4 ms, `solimp` up to 0.99) so that sub-millimetre clearances are
resolved: at 30 N a contact penetrates ~0.2 mm instead of the several millimetres of the defaults.
"""

from __future__ import annotations

import dataclasses

import mujoco
from psr_eval.sim.robot import (
    RobotConfig,
    ToolSpec,
    robot_actuator_xml,
    robot_contact_xml,
    robot_defaults_xml,
    robot_equality_xml,
    robot_sensor_xml,
    robot_worldbody_xml,
)

CONTROL_HZ = 30
SUBSTEPS = 20
TIMESTEP = 1.0 / (CONTROL_HZ * SUBSTEPS)


@dataclasses.dataclass(frozen=True)
class TaskScene:
    """What a task adds to the robot's world: the tools held in each hand and the task objects."""

    tools: dict[str, ToolSpec | None]  # side -> tool (None: empty gripper)
    worldbody: str  # MJCF bodies placed in <worldbody> (mocap bodies for randomized poses)
    defaults: str = ""  # extra <default> classes
    equality: str = ""
    sensors: str = ""


def build_mjcf(robot: RobotConfig, scene: TaskScene, *, offscreen_size: int = 640, model_name: str = "psr_sim") -> str:
    """The full MJCF document as text."""
    return f"""<mujoco model="{model_name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP:.10g}" integrator="implicitfast" cone="elliptic" iterations="60" ls_iterations="20"/>
  <size memory="20M"/>
  <visual>
    <quality offsamples="0" shadowsize="0"/>
    <global offwidth="{offscreen_size}" offheight="{offscreen_size}"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.55 0.55 0.55" specular="0 0 0"/>
  </visual>
  <default>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001 0.5 2"/>
    <default class="scene"><geom contype="1" conaffinity="1" friction="0.3 0.005 0.0001"/></default>
    <default class="moving"><geom contype="16" conaffinity="2" friction="0.3 0.005 0.0001"/></default>
    <default class="visual"><geom contype="0" conaffinity="0" group="1"/></default>
    {robot_defaults_xml(robot)}
    {scene.defaults}
  </default>
  <worldbody>
    <light name="key" pos="0.2 -0.4 1.6" dir="-0.1 0.25 -1" castshadow="false" diffuse="0.6 0.6 0.6"/>
    <light name="fill" pos="-0.4 0.6 1.2" dir="0.3 -0.4 -1" castshadow="false" diffuse="0.3 0.3 0.3"/>
    <geom name="floor" class="visual" type="plane" pos="0 0 -0.75" size="2 2 0.1" rgba="0.4 0.4 0.43 1"/>
    <geom name="table" class="scene" type="box" pos="0.08 0 -0.02" size="0.42 0.6 0.02" rgba="0.62 0.5 0.36 1"/>
    {robot_worldbody_xml(robot, scene.tools)}
    {scene.worldbody}
  </worldbody>
  <contact>
    {robot_contact_xml(scene.tools)}
  </contact>
  <equality>
    {robot_equality_xml()}
    {scene.equality}
  </equality>
  <actuator>
    {robot_actuator_xml(robot)}
  </actuator>
  <sensor>
    {robot_sensor_xml()}
    {scene.sensors}
  </sensor>
</mujoco>
"""


def build_model(robot: RobotConfig, scene: TaskScene, *, offscreen_size: int = 640) -> mujoco.MjModel:
    """Compile the scene; a compile error is re-raised with the MJCF line it points at."""
    xml = build_mjcf(robot, scene, offscreen_size=offscreen_size)
    try:
        return mujoco.MjModel.from_xml_string(xml)
    except ValueError as err:
        numbered = "\n".join(f"{i + 1:4d} {line}" for i, line in enumerate(xml.splitlines()))
        raise ValueError(f"MJCF for the simulation scene failed to compile: {err}\n{numbered}") from err
