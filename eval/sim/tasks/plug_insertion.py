"""`plug_insertion`: seat a plug held in the right hand in a spring-mounted socket with sub-millimetre
clearance, by touch.

Stands in for the paper's Two-/Three-Hole Plug Insertion (Sec. IV: "a fully seated, stable fit without
looseness or partial insertion"). The plug is a round-tipped shaft (radius 9.6 mm); the socket hole
is 0.4 mm wider (radial clearance, 0.8 mm diametral), 25 mm deep, with a 4 mm 45-degree lead-in. The
socket insert floats on a vertical spring in a rigid frame (as panel connectors do): pushing on it
deflects it until it bottoms out 12 mm down.

What vision must do is coarse, what touch must do decides the trial. The plug starts hovering above a
noisy estimate of the socket (~2 mm, clipped at 5 mm: the lead-in and the round tip capture that), above
the highest place the socket can be. Randomization (a pure function of the seed): socket x/y over a
12 x 16 cm area in front of the right arm, its height +/-`height_range` (24 mm) around the nominal, and
the mount's stiffness (log-uniform over `mount_stiffness_range`), which neither cameras nor
proprioception see before contact. A camera-level estimate (`perceive`) knows x/y to ~2 mm, the height
only as its range and the stiffness not at all. So a position-only plan either stops short of the floor
or presses on it with a load it cannot know: the force for a given overdrive is the arm's and the mount's
springs in series.

Success: the plug tip within `seat_tolerance` of the socket floor (measured on the insert, so a deflected
mount still counts) for `hold_steps` consecutive control steps, while the plug-socket contact force (the
mean over each 33 ms control step of its magnitude at every physics substep, as a 30 Hz load cell reports
it) never exceeded `force_limit` and its mean over any `sustain_steps` window never exceeded
`sustained_limit` (either violation ends the episode as a failure). The two limits are what a socket
tolerates: a brief impact (e.g. a correction after a jump in the commanded pose) more than a steady load
(ramming a plug at a floor it did not expect).

Tasks v3 (`version=3`, docs/sim_tasks.md): the socket is clipped into a panel (a breakaway mount, no spring)
and the plug seats only when it pushes the socket's latch home (a breakaway floor, `latch_travel` deep). The
latch force (10-40 N) and the clip's margin above it (5-7 N) are hidden per episode (`BreakawayWindow`): a
push under the latch force never seats, one over the clip's force pushes the socket out of its panel
(`mount_tolerance`, a failure). The start hovers 15-30 mm from the socket (beyond the lead-in's capture), and
the cameras see a panel at a fixed height with the socket's opening, not the socket's hidden height.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar

import mujoco
import numpy as np
from psr_eval.sim.robot import ToolSpec
from psr_eval.sim.scene import CONTROL_HZ, TaskScene
from psr_eval.sim.tasks.base import (
    BreakawayWindow,
    ForceGauge,
    Monitor,
    MountWatch,
    Status,
    Task,
    breakaway_joint_xml,
    chamfer_ring_xml,
    clipped_normal,
    cover_plate_xml,
    place_cover,
    polygon_ring_xml,
    sensor_slice,
    set_breakaway,
    spread_start,
)


@dataclasses.dataclass(frozen=True)
class PlugParams:
    """Hidden per-episode parameters."""

    socket_xy: tuple[float, float]  # socket axis, world metres
    socket_top: float  # height of the socket's top face above the table (mount at rest), metres
    mount_stiffness: float = 2000.0  # N/m, the socket insert's spring (v2)
    latch_force: float | None = None  # N, v3: the push that moves the latch home
    clip_force: float | None = None  # N, v3: the push that moves the socket out of its panel clip


@dataclasses.dataclass(frozen=True)
class PlugPerception:
    """What a scripted policy is told: a noisy socket position and the nominal geometry."""

    socket_xy: np.ndarray  # float64[2], estimate with a few mm of error
    socket_top: float  # the nominal height (the true one is hidden)
    height_range: float  # the true top lies within socket_top +/- this
    hole_depth: float
    hole_radius: float
    plug_radius: float
    force_limit: float
    sustained_limit: float
    latch_travel: float | None = None  # v3: the socket's latch (known geometry; its force is hidden)


@dataclasses.dataclass(frozen=True)
class PlugInsertion(Task):
    name: str = "plug_insertion"
    max_steps: int = 300  # 10 s at 30 Hz
    active_sides: ClassVar[tuple[str, ...]] = ("right",)  # the left arm only holds its pose
    # The paper's Two-Hole Plug Insertion is easy, Three-Hole medium; one round shaft has fewer simultaneous
    # alignments than either (no yaw to match), so it sits with the easier plug.
    difficulty: str = "easy"
    plug_radius: float = 0.0096
    plug_length: float = 0.04  # flange to tip
    clearance: float = 0.0004  # radial
    hole_depth: float = 0.025
    chamfer: float = 0.004  # 45-degree lead-in at the top of the hole
    nominal_top: float = 0.07
    height_range: float = 0.024  # +/- around nominal_top
    x_range: tuple[float, float] = (0.02, 0.14)
    y_range: tuple[float, float] = (-0.28, -0.12)
    mount_stiffness_range: tuple[float, float] = (1000.0, 5000.0)  # N/m, log-uniform
    mount_travel: float = 0.012  # the insert bottoms out this far below its rest height
    start_std: float = 0.002  # the start hovers above the socket with this x/y error ...
    start_clip: float = 0.005
    start_clearance: float = 0.015  # ... this high above the highest possible socket top
    perception_std: float = 0.002
    perception_clip: float = 0.005
    force_limit: float = 30.0  # N, peak (33 ms mean) plug-socket contact force
    sustained_limit: float = 10.0  # N, mean over sustain_steps
    sustain_steps: int = 15  # 0.5 s
    seat_tolerance: float = 0.001
    hold_steps: int = 30  # 1 s: a stable fit, not a transient touch of the floor
    version: int = 2  # the task design (tasks v3 below; docs/sim_tasks.md)
    latch_window: BreakawayWindow = BreakawayWindow(work=(10.0, 40.0), gap=(5.0, 7.0))  # v3
    latch_travel: float = 0.004  # v3: the latch is home this far below its rest
    latch_damping: float = 30.0  # N s/m, v3
    mount_damping: float = 2000.0  # N s/m, v3: the panel clip, once it slips (a brief overload moves it little)
    mount_tolerance: float = 0.003  # v3: the socket pushed this far out of its clip fails the trial
    start_radius: tuple[float, float] = (0.015, 0.03)  # v3: the start hovers this far from the socket

    @classmethod
    def version3(cls) -> PlugInsertion:
        """Tasks v3: the latch and the panel clip decide; the socket's absolute limits only catch a ram. 15 s:
        the start is further away and the latch may need a 2 s ramp."""
        return cls(version=3, force_limit=70.0, sustained_limit=60.0, max_steps=450)

    @property
    def hole_radius(self) -> float:
        return self.plug_radius + self.clearance

    @property
    def insert_radius(self) -> float:
        return self.hole_radius + self.chamfer + 0.004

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
        hr, depth, lead, outer = self.hole_radius, self.hole_depth, self.chamfer, self.insert_radius
        # The rigid frame around the insert (2 mm of gap), flush with the insert's top at rest.
        f_in, f_out, frame_h = outer + 0.002, 0.04, depth + 0.012
        frame = "\n".join(
            [
                f'<geom class="scene" type="box" pos="{sx * (f_in + f_out) / 2:g} 0 {-frame_h / 2:g}" '
                f'size="{(f_out - f_in) / 2:g} {f_out:g} {frame_h / 2:g}" group="3"/>'
                for sx in (-1, 1)
            ]
            + [
                f'<geom class="scene" type="box" pos="0 {sy * (f_in + f_out) / 2:g} {-frame_h / 2:g}" '
                f'size="{f_in:g} {(f_out - f_in) / 2:g} {frame_h / 2:g}" group="3"/>'
                for sy in (-1, 1)
            ]
        )
        v3 = self.version == 3
        insert = "\n".join(
            [
                polygon_ring_xml(name="socket_wall", cls="moving", inner_radius=hr, thickness=outer - hr,
                                 depth=depth - lead, sides=16, top=-lead),
                chamfer_ring_xml(name="socket_lead", cls="moving", inner_radius=hr, chamfer=lead, thickness=0.003,
                                 sides=16),
                polygon_ring_xml(name="socket_face", cls="moving", inner_radius=hr + lead + 0.001,
                                 thickness=outer - hr - lead - 0.001, depth=lead, sides=16),
            ]
        )
        floor = (f'<geom name="socket_floor" class="moving" type="box" pos="0 0 {-depth - 0.005:g}" '
                 f'size="{outer:g} {outer:g} 0.005" group="3"/>')
        if v3:  # a panel clip (breakaway, no spring) and a latch floor (breakaway, latch_travel deep)
            mount = breakaway_joint_xml("socket_mount", low=-self.mount_travel, high=0.0005, damping=self.mount_damping)
            floor = (f'<body name="socket_latch" gravcomp="1">{breakaway_joint_xml("socket_latch", low=-self.latch_travel, high=0.0, damping=self.latch_damping)}'
                     f'<inertial pos="0 0 {-depth - 0.005:g}" mass="0.01" diaginertia="1e-6 1e-6 1e-6"/>{floor}</body>')
            drawn = ""  # the cameras see the cover plate (below), not the socket's hidden height
        else:
            mount = (f'<joint name="socket_mount" type="slide" axis="0 0 1" range="{-self.mount_travel:g} 0.002" '
                     f'stiffness="2000" damping="8" solreflimit="0.004 1"/>')
            drawn = f"""<geom class="visual" type="cylinder" pos="0 0 0.0004" size="{outer:g} 0.0004" rgba="0.55 0.58 0.62 1"/>
        <geom class="visual" type="cylinder" pos="0 0 0.0006" size="{hr + lead:g} 0.0004" rgba="0.05 0.05 0.07 1"/>"""
        body = "" if v3 else (f'<geom class="visual" type="box" pos="0 0 {-(frame_h + 0.14) / 2:g}" '
                              f'size="{f_out:g} {f_out:g} {(frame_h + 0.14) / 2:g}" rgba="0.25 0.3 0.38 1"/>')
        cover = cover_plate_xml("socket_cover", half_size=f_out, hole_radius=hr + lead, rgba="0.25 0.3 0.38 1") if v3 else ""
        worldbody = f"""
    <body name="socket" mocap="true" pos="0.08 -0.2 {self.nominal_top:g}">
      {frame}
      {body}
      <body name="socket_insert" gravcomp="1">
        {mount}
        <inertial pos="0 0 {-depth / 2:g}" mass="0.08" diaginertia="2e-5 2e-5 2e-5"/>
        {insert}
        {floor}
        {drawn}
      </body>
    </body>{cover}"""
        sensors = '<contact name="plug_contact" subtree1="socket" subtree2="right_hand" data="force" reduce="netforce"/>'
        return TaskScene(tools={"left": None, "right": plug}, worldbody=worldbody, sensors=sensors)

    def sample(self, seed: int) -> PlugParams:
        rng = np.random.default_rng([seed, 0])
        xy = (float(rng.uniform(*self.x_range)), float(rng.uniform(*self.y_range)))
        top = float(self.nominal_top + rng.uniform(-self.height_range, self.height_range))
        lo, hi = np.log(self.mount_stiffness_range)
        params = PlugParams(socket_xy=xy, socket_top=top, mount_stiffness=float(np.exp(rng.uniform(lo, hi))))
        if self.version == 3:  # its own stream: v2's draws stay as they were
            latch, clip = self.latch_window.sample(np.random.default_rng([seed, 0, 3]))
            params = dataclasses.replace(params, latch_force=latch, clip_force=clip)
        return params

    def instruction(self, params: PlugParams) -> str:
        del params
        return "insert the plug into the socket"

    def perceive(self, params: PlugParams, rng: np.random.Generator) -> PlugPerception:
        est = np.asarray(params.socket_xy) + clipped_normal(rng, self.perception_std, self.perception_clip, 2)
        return PlugPerception(
            socket_xy=est,
            socket_top=self.nominal_top,
            height_range=self.height_range,
            hole_depth=self.hole_depth,
            hole_radius=self.hole_radius,
            plug_radius=self.plug_radius,
            force_limit=self.force_limit,
            sustained_limit=self.sustained_limit,
            latch_travel=self.latch_travel if self.version == 3 else None,
        )

    def apply(self, model: mujoco.MjModel, data: mujoco.MjData, params: PlugParams) -> None:
        mocap = model.body("socket").mocapid[0]
        data.mocap_pos[mocap] = (*params.socket_xy, params.socket_top)
        data.mocap_quat[mocap] = (1.0, 0.0, 0.0, 0.0)
        if self.version == 3:
            set_breakaway(model, "socket_mount", params.clip_force)
            set_breakaway(model, "socket_latch", params.latch_force)
            place_cover(model, data, "socket_cover", params.socket_xy, self.nominal_top + self.height_range + 0.002)
        else:
            model.jnt_stiffness[model.joint("socket_mount").id] = params.mount_stiffness

    def initial_tcp(self, params: PlugParams, rng: np.random.Generator) -> dict[str, np.ndarray]:
        xy = np.asarray(params.socket_xy) + clipped_normal(rng, self.start_std, self.start_clip, 2)
        if self.version == 3:
            xy = spread_start(rng, params.socket_xy, self.start_radius)
        z = self.nominal_top + self.height_range + self.start_clearance + rng.uniform(0.0, 0.01)
        left = np.array([-0.02, 0.22, 0.15]) + rng.uniform(-1, 1, 3) * 0.01
        return {"left": left, "right": np.array([*xy, z])}

    def monitor(self, model: mujoco.MjModel, params: PlugParams) -> Monitor:
        return _PlugMonitor(self, model, params)


class _PlugMonitor(Monitor):
    def __init__(self, task: PlugInsertion, model: mujoco.MjModel, params: PlugParams):
        self.task = task
        self.params = params
        self.force = sensor_slice(model, "plug_contact")
        self.tcp = model.site("right_tcp").id
        self.insert = model.body("socket_insert").id
        self.mount = model.jnt_qposadr[model.joint("socket_mount").id]
        self.gauge = ForceGauge(task.sustain_steps)
        self.seated_steps = 0
        self.max_depth = 0.0
        v3 = task.version == 3
        self.mount_watch = MountWatch(model, "socket_mount", task.mount_tolerance, "the socket") if v3 else None
        self.latch = model.jnt_qposadr[model.joint("socket_latch").id] if v3 else None

    def update(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.gauge.add(float(np.linalg.norm(data.sensordata[self.force])))

    def end_control_step(self, model: mujoco.MjModel, data: mujoco.MjData) -> Status:
        t = self.task
        self.gauge.end_step()
        tip = data.site_xpos[self.tcp]
        depth = float(data.xpos[self.insert][2]) - float(tip[2])  # below the insert's (moving) top
        radial = float(np.linalg.norm(tip[:2] - np.asarray(self.params.socket_xy)))
        self.max_depth = max(self.max_depth, depth)
        seated = depth >= t.hole_depth - t.seat_tolerance and radial < t.hole_radius
        metrics = {}
        if self.latch is not None:  # v3: seated means the latch is home
            latched = -float(data.qpos[self.latch])
            seated = seated and latched >= t.latch_travel - 0.0005
            metrics["latch_travel"] = latched
        self.seated_steps = self.seated_steps + 1 if seated else 0
        failure = self.gauge.failure(t.force_limit, t.sustained_limit, 1.0 / CONTROL_HZ)
        if self.mount_watch is not None:
            failure = failure or self.mount_watch.failure(data)
            metrics["mount_displacement"] = self.mount_watch.displacement
        metrics |= {
            "peak_force": self.gauge.peak,
            "sustained_force": self.gauge.sustained,
            "depth": depth,
            "max_depth": self.max_depth,
            "radial_error": radial,
            "mount_deflection": -float(data.qpos[self.mount]),
        }
        return Status(success=failure is None and self.seated_steps >= t.hold_steps, failure=failure, metrics=metrics)
