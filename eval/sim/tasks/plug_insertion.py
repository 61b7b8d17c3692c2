"""`plug_insertion`: seat a plug held in the right hand in a socket with sub-millimetre clearance.

Stands in for the paper's Two-/Three-Hole Plug Insertion (Sec. IV: "a fully seated, stable fit without
looseness or partial insertion"). The plug is a round-tipped shaft (radius 9.6 mm); the socket hole
is 0.4 mm wider (radial clearance, 0.8 mm diametral) and 25 mm deep.

Randomization (a pure function of the seed): socket x/y over a 12 x 16 cm area in front of the right
arm, socket height +/-12 mm; the robot's initial pose. A camera-based estimate (`perceive`) knows the
socket x/y only to ~1.5 mm (clipped at 4 mm: a 128 px head camera resolves ~4 mm per pixel here) and
the height not at all (it reports the nominal height). So the plug must find the hole and the seat
by touch: a position-only plan either stops short or drives into the socket floor.

Success: the plug tip within `seat_tolerance` of the socket floor for `hold_steps` consecutive
control steps, while the peak contact force between plug and socket never exceeded `force_limit` (a
violation ends the episode as a failure). The force is the mean over each 33 ms control step of the
contact-force magnitude at every physics substep, as a load cell sampled at 30 Hz would report it: the
millisecond spikes of rigid-body impacts are simulation artefacts and are averaged out.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
from psr_eval.sim.robot import ToolSpec
from psr_eval.sim.scene import TaskScene
from psr_eval.sim.tasks.base import Monitor, Status, Task, clipped_normal, polygon_ring_xml, sensor_slice


@dataclasses.dataclass(frozen=True)
class PlugParams:
    """Hidden per-episode parameters."""

    socket_xy: tuple[float, float]  # socket axis, world metres
    socket_top: float  # height of the socket's top face above the table, metres


@dataclasses.dataclass(frozen=True)
class PlugPerception:
    """What a scripted policy is told: a noisy socket position and the nominal geometry."""

    socket_xy: np.ndarray  # float64[2], estimate with a few mm of error
    socket_top: float  # the nominal height (the true one is hidden)
    hole_depth: float
    hole_radius: float
    plug_radius: float
    force_limit: float


@dataclasses.dataclass(frozen=True)
class PlugInsertion(Task):
    name: str = "plug_insertion"
    max_steps: int = 300  # 10 s at 30 Hz
    # The paper's Two-Hole Plug Insertion is easy, Three-Hole medium; one round shaft has fewer simultaneous
    # alignments than either (no yaw to match), so it sits with the easier plug.
    difficulty: str = "easy"
    plug_radius: float = 0.0096
    plug_length: float = 0.04  # flange to tip
    clearance: float = 0.0004  # radial
    hole_depth: float = 0.025
    nominal_top: float = 0.05
    height_range: float = 0.012  # +/- around nominal_top
    x_range: tuple[float, float] = (0.02, 0.14)
    y_range: tuple[float, float] = (-0.28, -0.12)
    perception_std: float = 0.0015
    perception_clip: float = 0.004
    force_limit: float = 20.0  # N, peak plug-socket contact force
    seat_tolerance: float = 0.001
    hold_steps: int = 30  # 1 s: a stable fit, not a transient touch of the floor

    @property
    def hole_radius(self) -> float:
        return self.plug_radius + self.clearance

    def scene(self) -> TaskScene:
        r, length = self.plug_radius, self.plug_length
        flange = 0.106
        plug = ToolSpec(
            geoms=(
                f'<geom class="visual" type="cylinder" fromto="0.1 0 0 {flange:g} 0 0" size="0.016" rgba="0.1 0.1 0.12 1"/>'
                f'<geom name="{{side}}_plug" class="tool" type="capsule" fromto="{flange:g} 0 0 {flange + length - r:g} 0 0" '
                f'size="{r:g}" mass="0.04" rgba="0.95 0.62 0.1 1"/>'
            ),
            tcp=flange + length,
        )
        hr, depth, wall = self.hole_radius, self.hole_depth, 0.008
        outer, inner = 0.03, 0.017
        frame_h = depth + 0.01
        frame = "\n".join(
            [
                f'<geom class="scene" type="box" pos="{sx * (inner + outer) / 2:g} 0 {-frame_h / 2:g}" '
                f'size="{(outer - inner) / 2:g} {outer:g} {frame_h / 2:g}" group="3"/>'
                for sx in (-1, 1)
            ]
            + [
                f'<geom class="scene" type="box" pos="0 {sy * (inner + outer) / 2:g} {-frame_h / 2:g}" '
                f'size="{inner:g} {(outer - inner) / 2:g} {frame_h / 2:g}" group="3"/>'
                for sy in (-1, 1)
            ]
        )
        ring = polygon_ring_xml(name="socket_wall", cls="scene", inner_radius=hr, thickness=wall, depth=depth, sides=16)
        worldbody = f"""
    <body name="socket" mocap="true" pos="0.08 -0.2 {self.nominal_top:g}">
      {ring}
      {frame}
      <geom name="socket_floor" class="scene" type="box" pos="0 0 {-depth - 0.005:g}" size="{inner:g} {inner:g} 0.005"
            group="3"/>
      <geom class="visual" type="box" pos="0 0 {-(frame_h + 0.12) / 2:g}" size="{outer:g} {outer:g} {(frame_h + 0.12) / 2:g}"
            rgba="0.25 0.3 0.38 1"/>
      <geom class="visual" type="cylinder" pos="0 0 0.0003" size="{hr:g} 0.0003" rgba="0.05 0.05 0.07 1"/>
    </body>"""
        sensors = '<contact name="plug_contact" body1="socket" subtree2="right_hand" data="force" reduce="netforce"/>'
        return TaskScene(tools={"left": None, "right": plug}, worldbody=worldbody, sensors=sensors)

    def sample(self, seed: int) -> PlugParams:
        rng = np.random.default_rng([seed, 0])
        return PlugParams(
            socket_xy=(float(rng.uniform(*self.x_range)), float(rng.uniform(*self.y_range))),
            socket_top=float(self.nominal_top + rng.uniform(-self.height_range, self.height_range)),
        )

    def instruction(self, params: PlugParams) -> str:
        del params
        return "insert the plug into the socket"

    def perceive(self, params: PlugParams, rng: np.random.Generator) -> PlugPerception:
        est = np.asarray(params.socket_xy) + clipped_normal(rng, self.perception_std, self.perception_clip, 2)
        return PlugPerception(
            socket_xy=est,
            socket_top=self.nominal_top,
            hole_depth=self.hole_depth,
            hole_radius=self.hole_radius,
            plug_radius=self.plug_radius,
            force_limit=self.force_limit,
        )

    def apply(self, model: mujoco.MjModel, data: mujoco.MjData, params: PlugParams) -> None:
        mocap = model.body("socket").mocapid[0]
        data.mocap_pos[mocap] = (*params.socket_xy, params.socket_top)
        data.mocap_quat[mocap] = (1.0, 0.0, 0.0, 0.0)

    def initial_tcp(self, params: PlugParams, rng: np.random.Generator) -> dict[str, np.ndarray]:
        del params
        right = np.array([0.0, -0.20, 0.17]) + rng.uniform(-1, 1, 3) * np.array([0.03, 0.03, 0.02])
        left = np.array([-0.02, 0.22, 0.15]) + rng.uniform(-1, 1, 3) * 0.01
        return {"left": left, "right": right}

    def monitor(self, model: mujoco.MjModel, params: PlugParams) -> Monitor:
        return _PlugMonitor(self, model, params)


class _PlugMonitor(Monitor):
    def __init__(self, task: PlugInsertion, model: mujoco.MjModel, params: PlugParams):
        self.task = task
        self.params = params
        self.force = sensor_slice(model, "plug_contact")
        self.tcp = model.site("right_tcp").id
        self.peak = 0.0
        self._force_sum = 0.0
        self._substeps = 0
        self.seated_steps = 0
        self.max_depth = 0.0

    def update(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self._force_sum += float(np.linalg.norm(data.sensordata[self.force]))
        self._substeps += 1

    def end_control_step(self, model: mujoco.MjModel, data: mujoco.MjData) -> Status:
        t = self.task
        self.peak = max(self.peak, self._force_sum / max(self._substeps, 1))
        self._force_sum, self._substeps = 0.0, 0
        tip = data.site_xpos[self.tcp]
        depth = self.params.socket_top - float(tip[2])
        radial = float(np.linalg.norm(tip[:2] - np.asarray(self.params.socket_xy)))
        self.max_depth = max(self.max_depth, depth)
        seated = depth >= t.hole_depth - t.seat_tolerance and radial < t.hole_radius
        self.seated_steps = self.seated_steps + 1 if seated else 0
        failure = f"peak force {self.peak:.1f} N > limit {t.force_limit:g} N" if self.peak > t.force_limit else None
        metrics = {"peak_force": self.peak, "depth": depth, "max_depth": self.max_depth, "radial_error": radial}
        return Status(success=failure is None and self.seated_steps >= t.hold_steps, failure=failure, metrics=metrics)
