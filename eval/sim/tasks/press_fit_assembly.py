"""`press_fit_assembly`: a two-stage assembly: align a pin with a bushing's bore, then press the bushing
into its housing until it seats.

Stands in for the paper's LEGO and Three-Way Interlocking Joint Assembly (Sec. IV: "require every stage
to succeed"). The right hand holds a stepped pin: a 6 mm-radius round-tipped shaft, 18 mm long, below a
12 mm-radius shoulder. The bushing sits in the housing's bore on a vertical slide, protruding 12 mm;
its bore is 0.4 mm wider than the shaft (radial), with a 3 mm 45-degree lead-in chamfer. Its press-fit is a Coulomb friction on the slide
(`frictionloss`, with `solimpfriction` at 0.9999 so that it is Coulomb-like: below the press-fit force
the bushing creeps < 0.1 mm/s, MuJoCo's default soft friction lets it flow like a damper): the bushing
does not move until the push exceeds it, then moves at that force until it hits its seat (the slide's
lower limit).

Stage 1 (align): the shaft is inside the bushing's bore, at least `insert_depth` deep.
Stage 2 (press): the bushing is within `seat_tolerance` of its seat, while stage 1 holds (pressing the
bushing down with the shaft's tip on its rim, unaligned, does not count).
Success: both stages hold for `hold_steps` (1 s) consecutive control steps, while the contact force on
the pin (mean per 33 ms control step, as in `plug_insertion`) never exceeded `force_limit` (45 N) and its
mean over any `sustain_steps` (0.5 s) window never exceeded `sustained_limit` (35 N): the press may peak
above the press-fit, but a pin rammed onto a seated bushing is a steady overload.

Randomization (by seed): housing height +/-`height_range` (24 mm) and the press-fit force 12-28 N in every
trial; the housing's x/y follows the paper's schedule within every block of 20 seeds: seeds 0-9 at the
nominal place, 10-19 anywhere in a 10 x 12 cm area. Vision need only be coarse: the pin starts hovering
above a noisy estimate of the housing (~2 mm, clipped at 5 mm: the lead-in chamfer captures that), above
the highest place the bushing can be; the camera-level estimate knows x/y to ~2 mm, the height only as its
range and the press-fit force not at all. A position-only stroke either stalls before the seat (too
little overdrive for this press-fit, or a housing lower than nominal) or rams the seated bushing.

Tasks v3 (`version=3`, docs/sim_tasks.md): the housing is clamped in a fixture (a breakaway mount) that gives
way a hidden 5-7 N above the bushing's press fit, itself hidden over 8-40 N (`BreakawayWindow`): a push under
the press fit stalls, one over the fixture's force pushes the housing out of it (`mount_tolerance`, a
failure). The start hovers 15-30 mm from the housing, and the cameras see a plate at a fixed height with the
bore's opening, not the housing's hidden height or the bushing.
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
class PressFitParams:
    housing_xy: tuple[float, float]
    housing_top: float  # height of the housing's top face (the bushing's top when seated)
    press_force: float  # N, the bushing's press-fit (slide friction)
    fixture_force: float | None = None  # N, v3: the push that moves the housing out of its fixture


@dataclasses.dataclass(frozen=True)
class PressFitPerception:
    housing_xy: np.ndarray  # float64[2], estimate with a few mm of error
    housing_top: float  # nominal
    height_range: float  # the true housing top lies within housing_top +/- this
    protrusion: float  # bushing top above the housing top before pressing (= the travel to the seat)
    shaft_length: float  # pin tip below the shoulder
    bore_radius: float
    force_limit: float
    sustained_limit: float
    max_press: float | None = None  # N, v3: the most a press needs (the hidden windows' top)


@dataclasses.dataclass(frozen=True)
class PressFitAssembly(Task):
    name: str = "press_fit_assembly"
    max_steps: int = 450  # 15 s
    active_sides: ClassVar[tuple[str, ...]] = ("right",)  # the left arm only holds its pose
    # The paper's LEGO Assembly is medium, Three-Way Interlocking Joint Assembly hard; two parts and two
    # stages (align, then press) make it the LEGO kind of assembly.
    difficulty: str = "medium"
    shaft_radius: float = 0.006
    shaft_length: float = 0.018
    shoulder_radius: float = 0.012
    clearance: float = 0.0004  # radial, shaft in bushing bore
    bushing_height: float = 0.02
    chamfer: float = 0.003  # 45-degree lead-in at the top of the bushing's bore
    travel: float = 0.012  # bushing protrusion = travel to the seat
    nominal_xy: tuple[float, float] = (0.08, -0.2)
    x_range: tuple[float, float] = (0.03, 0.13)
    y_range: tuple[float, float] = (-0.26, -0.14)
    nominal_top: float = 0.05
    height_range: float = 0.024
    press_force_range: tuple[float, float] = (12.0, 28.0)
    start_std: float = 0.002  # the start hovers above the housing with this x/y error ...
    start_clip: float = 0.005
    start_clearance: float = 0.015  # ... this high above the highest possible bushing top
    perception_std: float = 0.002
    perception_clip: float = 0.005
    force_limit: float = 45.0  # N, peak (33 ms mean) pin contact force
    sustained_limit: float = 35.0  # N, mean over sustain_steps
    sustain_steps: int = 15  # 0.5 s
    insert_depth: float = 0.015  # stage 1: shaft this deep in the bore
    seat_tolerance: float = 0.0005
    hold_steps: int = 30  # 1 s: a stable fit, not a bushing passing through its seat
    version: int = 2  # the task design (tasks v3 below; docs/sim_tasks.md)
    press_window: BreakawayWindow = BreakawayWindow(work=(8.0, 40.0), gap=(5.0, 7.0))  # v3
    mount_damping: float = 1000.0  # N s/m, v3: the fixture, once it slips (a brief overload moves it little)
    mount_tolerance: float = 0.002  # v3: the housing pushed this far out of its fixture fails the trial
    start_radius: tuple[float, float] = (0.015, 0.03)  # v3: the start hovers this far from the housing

    @classmethod
    def version3(cls) -> PressFitAssembly:
        """Tasks v3: the press fit and the fixture decide; the absolute limits only catch a ram."""
        return cls(version=3, force_limit=70.0, sustained_limit=60.0)

    @property
    def bore_radius(self) -> float:
        return self.shaft_radius + self.clearance

    def scene(self) -> TaskScene:
        r, length, shoulder = self.shaft_radius, self.shaft_length, 0.108
        pin = ToolSpec(
            geoms=(
                f'<geom name="{{side}}_shoulder" class="tool" type="cylinder" fromto="0.1 0 0 {shoulder:g} 0 0" '
                f'size="{self.shoulder_radius:g}" mass="0.03" rgba="0.55 0.58 0.62 1"/>'
                f'<geom name="{{side}}_shaft" class="tool" type="capsule" fromto="{shoulder:g} 0 0 {shoulder + length - r:g} 0 0" '
                f'size="{r:g}" mass="0.01" rgba="0.8 0.82 0.85 1"/>'
            ),
            tcp=shoulder + length,
        )
        wall, lead = 0.007, self.chamfer
        bushing = "\n".join(
            [
                polygon_ring_xml(
                    name="bushing_wall", cls="moving", inner_radius=self.bore_radius, thickness=wall,
                    depth=self.bushing_height - lead, sides=16, top=-lead,
                ),
                chamfer_ring_xml(
                    name="bushing_lead", cls="moving", inner_radius=self.bore_radius, chamfer=lead, thickness=0.003,
                    sides=16,
                ),
                polygon_ring_xml(
                    name="bushing_face", cls="moving", inner_radius=self.bore_radius + lead + 0.001,
                    thickness=wall - lead - 0.001, depth=lead, sides=16,
                ),
            ]
        )
        v3 = self.version == 3
        housing_ring = polygon_ring_xml(
            name="housing_wall", cls="moving" if v3 else "scene", inner_radius=self.bore_radius + wall + 0.002,
            thickness=0.02, depth=0.04, sides=16,
        )
        outer = self.bore_radius + wall  # the bushing's outer radius
        # v3 hides what would show the hidden height (the cameras see the cover plate instead)
        hide = ' group="3"' if v3 else ""
        bushing_body = f"""<body name="bushing" pos="0 0 {self.travel:g}">
        <joint name="bushing_slide" type="slide" axis="0 0 1" range="{-self.travel:g} 0" frictionloss="20"
               damping="5" armature="0.02" solreffriction="0.004 1" solimpfriction="0.9999 0.9999 0.001"
               solreflimit="0.004 1"/>
        {bushing}
        <geom class="visual" type="cylinder" pos="0 0 {-self.bushing_height / 2:g}" size="{outer:g} {self.bushing_height / 2:g}"
              mass="0.05" rgba="0.85 0.55 0.15 1"{hide}/>
        <geom class="visual" type="cylinder" pos="0 0 0.0003" size="{self.bore_radius + lead:g} 0.0003" rgba="0.25 0.15 0.05 1"{hide}/>
      </body>"""
        drawn = "" if v3 else f"""<geom class="visual" type="box" pos="0 0 -0.08" size="0.034 0.034 0.08" rgba="0.3 0.34 0.42 1"/>
      <geom class="visual" type="cylinder" pos="0 0 0.0003" size="{outer + 0.002:g} 0.0003" rgba="0.08 0.08 0.1 1"/>"""
        inner = f"{housing_ring}\n      {drawn}\n      {bushing_body}"
        if v3:  # the housing in a fixture: a breakaway mount between the placed frame and the housing
            joint = breakaway_joint_xml("housing_mount", low=-0.01, high=0.0005, damping=self.mount_damping)
            inner = f"""<body name="housing_part" gravcomp="1">{joint}
        <inertial pos="0 0 -0.02" mass="0.1" diaginertia="2e-5 2e-5 2e-5"/>
        {inner}
      </body>"""
        cover = cover_plate_xml("housing_cover", half_size=0.034, hole_radius=self.bore_radius + lead,
                                rgba="0.3 0.34 0.42 1") if v3 else ""
        worldbody = f"""
    <body name="housing" mocap="true" pos="{self.nominal_xy[0]:g} {self.nominal_xy[1]:g} {self.nominal_top:g}">
      {inner}
    </body>{cover}"""
        housing_body = "housing_part" if v3 else "housing"
        sensors = (
            '<contact name="pin_bushing" body1="bushing" subtree2="right_hand" data="force" reduce="netforce"/>\n    '
            f'<contact name="pin_housing" body1="{housing_body}" subtree2="right_hand" data="force" reduce="netforce"/>'
        )
        return TaskScene(tools={"left": None, "right": pin}, worldbody=worldbody, sensors=sensors)

    def sample(self, seed: int) -> PressFitParams:
        rng = np.random.default_rng([seed, 0])
        x, y = float(rng.uniform(*self.x_range)), float(rng.uniform(*self.y_range))
        if seed % 20 < 10:  # the first half of each block of 20 keeps the housing's place fixed
            x, y = self.nominal_xy
        params = PressFitParams(
            housing_xy=(x, y),
            housing_top=float(self.nominal_top + rng.uniform(-self.height_range, self.height_range)),
            press_force=float(rng.uniform(*self.press_force_range)),
        )
        if self.version == 3:  # its own stream: v2's draws stay as they were
            press, fixture = self.press_window.sample(np.random.default_rng([seed, 0, 3]))
            params = dataclasses.replace(params, press_force=press, fixture_force=fixture)
        return params

    def instruction(self, params: PressFitParams) -> str:
        del params
        return "align the pin with the bushing and press the bushing until it is seated"

    def perceive(self, params: PressFitParams, rng: np.random.Generator) -> PressFitPerception:
        est = np.asarray(params.housing_xy) + clipped_normal(rng, self.perception_std, self.perception_clip, 2)
        return PressFitPerception(
            housing_xy=est,
            housing_top=self.nominal_top,
            height_range=self.height_range,
            protrusion=self.travel,
            shaft_length=self.shaft_length,
            bore_radius=self.bore_radius,
            force_limit=self.force_limit,
            sustained_limit=self.sustained_limit,
            max_press=self.press_window.work[1] + 6.0 if self.version == 3 else None,
        )

    def apply(self, model: mujoco.MjModel, data: mujoco.MjData, params: PressFitParams) -> None:
        mocap = model.body("housing").mocapid[0]
        data.mocap_pos[mocap] = (*params.housing_xy, params.housing_top)
        data.mocap_quat[mocap] = (1.0, 0.0, 0.0, 0.0)
        set_breakaway(model, "bushing_slide", params.press_force)
        if self.version == 3:
            set_breakaway(model, "housing_mount", params.fixture_force)
            top = self.nominal_top + self.height_range + self.travel + 0.002
            place_cover(model, data, "housing_cover", params.housing_xy, top)

    def initial_tcp(self, params: PressFitParams, rng: np.random.Generator) -> dict[str, np.ndarray]:
        xy = np.asarray(params.housing_xy) + clipped_normal(rng, self.start_std, self.start_clip, 2)
        if self.version == 3:
            xy = spread_start(rng, params.housing_xy, self.start_radius)
        z = self.nominal_top + self.height_range + self.travel + self.start_clearance + rng.uniform(0.0, 0.01)
        right = np.array([*xy, z])
        left = np.array([-0.02, 0.22, 0.15]) + rng.uniform(-1, 1, 3) * 0.01
        return {"left": left, "right": right}

    def monitor(self, model: mujoco.MjModel, params: PressFitParams) -> Monitor:
        return _PressFitMonitor(self, model, params)


class _PressFitMonitor(Monitor):
    def __init__(self, task: PressFitAssembly, model: mujoco.MjModel, params: PressFitParams):
        self.task, self.params = task, params
        self.forces = [sensor_slice(model, "pin_bushing"), sensor_slice(model, "pin_housing")]
        self.slide = model.jnt_qposadr[model.joint("bushing_slide").id]
        self.tcp = model.site("right_tcp").id
        self.bushing = model.body("bushing").id
        self.gauge = ForceGauge(task.sustain_steps)
        self.held = 0
        self.stage1_ever = False
        v3 = task.version == 3
        self.mount_watch = MountWatch(model, "housing_mount", task.mount_tolerance, "the housing") if v3 else None

    def update(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.gauge.add(float(np.linalg.norm(sum(data.sensordata[s] for s in self.forces))))

    def end_control_step(self, model: mujoco.MjModel, data: mujoco.MjData) -> Status:
        t = self.task
        self.gauge.end_step()
        tip = data.site_xpos[self.tcp]
        bushing_top = float(data.xpos[self.bushing][2])
        depth = bushing_top - float(tip[2])
        radial = float(np.linalg.norm(tip[:2] - np.asarray(self.params.housing_xy)))
        aligned = depth >= t.insert_depth and radial < t.bore_radius
        self.stage1_ever |= aligned
        press = -float(data.qpos[self.slide])  # 0 at the start, travel when seated
        seated = press >= t.travel - t.seat_tolerance
        self.held = self.held + 1 if aligned and seated else 0
        failure = self.gauge.failure(t.force_limit, t.sustained_limit, 1.0 / CONTROL_HZ)
        metrics = {}
        if self.mount_watch is not None:
            failure = failure or self.mount_watch.failure(data)
            metrics["mount_displacement"] = self.mount_watch.displacement
        metrics |= {
            "peak_force": self.gauge.peak,
            "sustained_force": self.gauge.sustained,
            "stage_align": float(aligned),
            "stage_press": float(seated),
            "press_travel": press,
            "insert_depth": depth,
            "radial_error": radial,
        }
        return Status(success=failure is None and self.held >= t.hold_steps, failure=failure, metrics=metrics)
