"""`board_wiping`: both arms rub marks off a board; a mark clears only under a normal force in a band.

Stands in for the paper's Blackboard Wiping (Sec. IV: "every mark completely removed"; six
colour-controlled trials, two each for blue, red and black, plus trials with two marks at random
locations). Each hand holds an eraser with a domed pad; the board carries one mark on each half, so the
left arm wipes the left mark and the right arm the right one, at the same time.

Wiping model: at every control step, a mark gains progress equal to the distance the eraser's contact
point (the pad's tip projected on the board) slid across the board while (a) that point is within
`footprint` of the mark's centre and (b) the eraser's normal force (its mean over the step) is inside the
ink's band (`FORCE_BANDS`: blue 3-10 N, red 5-13 N, black 7-16 N). A mark is cleared at `scrub_length` of
progress; its colour fades towards the board's as it clears (the cameras see it). Too light a touch
leaves the mark; too hard a press smears it (no progress).

Randomization (by seed): board centre +/-2 cm, height +/-`height_range` (20 mm), tilt (roll, pitch)
+/-4 degrees, mark positions and colour (so the force band), following the paper's schedule within
every block of 20 seeds: seeds 0-5 are the colour-controlled trials (marks at fixed places), 6-19 random
places and colours. Vision need only be coarse: each pad starts hovering above a noisy estimate of its
mark (~2 mm, clipped at 5 mm), above the highest place the board can be; the camera-level estimate knows
the marks' positions to ~2 mm and the colour (the instruction names it), the board's height and tilt
not at all (it reports the nominal flat board). The force a press makes is the arm's spring times an
offset from a surface it cannot see, so only a force-regulated touch keeps the force inside the band.

Success: every mark cleared before the step limit (an over-limit press, `force_limit`, fails at once).

Tasks v3 (`version=3`, docs/sim_tasks.md): each half of the board is a panel clipped into the frame (a
breakaway mount along the board's normal, `panel_slip` of travel to a stop), and a mark clears only under a
normal force in the band just below its panel's clip force: [hold - width, hold], the band's lower edge hidden
per panel over 3-15 N and its width over 6-7 N (`BreakawayWindow`); the ink's colour no longer sets it. So no
single push fits both panels of most episodes; a force-regulated touch finds the clip force as the push at
which its panel gives way (once, `panel_slip` deep) and rubs just below it. The start hovers 15-30 mm from each
mark (beyond where a pad would find it unseen).
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
from psr_eval.sim.mjcf import mat_to_quat, rot_xyz
from psr_eval.sim.robot import SIDES, ToolSpec
from psr_eval.sim.scene import TaskScene
from psr_eval.sim.tasks.base import (
    BreakawayWindow,
    Monitor,
    Status,
    Task,
    breakaway_joint_xml,
    clipped_normal,
    sensor_slice,
    set_breakaway,
    spread_start,
)

COLORS: dict[str, tuple[float, float, float]] = {
    "blue": (0.1, 0.25, 0.85),
    "red": (0.85, 0.12, 0.1),
    "black": (0.05, 0.05, 0.05),
}
BOARD_RGB = (0.93, 0.93, 0.9)
FORCE_BANDS: dict[str, tuple[float, float]] = {"blue": (3.0, 10.0), "red": (5.0, 13.0), "black": (7.0, 16.0)}
"""N, the normal force that clears a mark, by ink: the harder inks need a firmer rub (the colour is what a
camera sees and what the instruction names; the board's height, tilt and the force a press makes are not)."""


@dataclasses.dataclass(frozen=True)
class WipeParams:
    board_center: tuple[float, float]  # world x, y of the board centre
    board_top: float  # height of the board surface at its centre
    tilt: tuple[float, float]  # roll, pitch (radians)
    marks_uv: tuple[tuple[float, float], ...]  # mark centres in the board frame, one per side (left, right)
    color: str
    panel_bands: tuple[tuple[float, float], ...] | None = None  # v3: per side (left, right), N; hi = clip force

    @property
    def force_band(self) -> tuple[float, float]:
        return FORCE_BANDS[self.color]

    def band(self, side: int) -> tuple[float, float]:
        """The normal force (N) that clears the mark of side `side` (0 left, 1 right)."""
        return self.force_band if self.panel_bands is None else self.panel_bands[side]


@dataclasses.dataclass(frozen=True)
class WipePerception:
    marks_xy: np.ndarray  # float64[2, 2]: world x, y of the (left, right) marks, with a few mm of error
    board_top: float  # nominal (the true height and tilt are hidden)
    height_range: float  # the true height lies within board_top +/- this
    force_band: tuple[float, float]
    color: str  # the ink (the instruction names it; it sets the band)
    footprint: float
    scrub_length: float
    band_width: float | None = None  # N, v3: the narrowest band below a panel's clip force (the force is hidden)


@dataclasses.dataclass(frozen=True)
class BoardWiping(Task):
    name: str = "board_wiping"
    max_steps: int = 450  # 15 s
    difficulty: str = "easy"  # the paper's Blackboard Wiping is easy
    board_half: tuple[float, float] = (0.14, 0.27)
    nominal_top: float = 0.04
    height_range: float = 0.02
    tilt_range: float = 0.07  # rad, ~4 degrees
    center_range: float = 0.02
    nominal_center: tuple[float, float] = (0.08, 0.0)
    mark_radius: float = 0.014
    mark_u_range: tuple[float, float] = (-0.08, 0.08)
    mark_v_range: tuple[float, float] = (0.07, 0.2)  # |v| of a mark, on its side of the board
    force_limit: float = 40.0  # N: pressing this hard fails the trial
    footprint: float = 0.02  # m: contact point to mark centre for the pad to cover the mark
    scrub_length: float = 0.08  # m of in-band rubbing to clear a mark
    perception_std: float = 0.002
    perception_clip: float = 0.005
    start_std: float = 0.002  # each pad starts hovering above its mark with this x/y error ...
    start_clip: float = 0.005
    start_clearance: float = 0.015  # ... this high above the highest possible board
    version: int = 2  # the task design (tasks v3 below; docs/sim_tasks.md)
    panel_window: BreakawayWindow = BreakawayWindow(work=(3.0, 15.0), gap=(6.0, 7.0))  # v3: band lo, width
    panel_slip: float = 0.002  # m, v3: a panel's travel to its stop once its clip gives way
    panel_damping: float = 100.0  # N s/m, v3
    pad_friction: float = 0.4  # the felt on the board (v3: 0.15, so that the pad slides under the firmer bands)
    start_radius: tuple[float, float] = (0.015, 0.03)  # v3: each pad starts this far from its mark

    @classmethod
    def version3(cls) -> BoardWiping:
        """Tasks v3; 20 s: each arm first finds its panel's clip force, then rubs inside a narrower band."""
        return cls(version=3, pad_friction=0.15, force_limit=60.0, max_steps=600)

    def scene(self) -> TaskScene:
        # The pad's working face is the cap of a 4 cm sphere (invisible; analytic sphere-box contact),
        # the visible pad a flattened ellipsoid around that cap. The felt is soft (solref 50 ms; priority 1
        # makes the pad's contact parameters win over the board's, with the board's friction 0.4 written on
        # the pad): with a stiff contact, the sliding pad hops at ~100 Hz (friction couples through the
        # joint-space stiffness). Priority, not solmix: MuJoCo 4 removed the solmix attribute.
        eraser = ToolSpec(
            geoms=(
                '<geom class="visual" type="box" pos="0.108 0 0" size="0.006 0.032 0.032" rgba="0.15 0.2 0.45 1"/>'
                '<geom class="visual" type="ellipsoid" pos="0.12 0 0" size="0.01 0.03 0.03" rgba="0.9 0.9 0.8 1"/>'
                '<geom name="{side}_pad" class="tool" type="sphere" pos="0.09 0 0" size="0.04" mass="0.03" group="3" '
                f'rgba="0.9 0.9 0.8 0" friction="{self.pad_friction:g} 0.005 0.0001" solref="0.05 1" priority="1"/>'
            ),
            tcp=0.130,
        )
        bx, by = self.board_half
        marks = "\n".join(
            f'<geom name="mark_{i}" class="visual" type="cylinder" pos="0 0 0.0006" size="{self.mark_radius:g} 0.0005" '
            f'rgba="0 0 0 1"/>'
            for i in range(len(SIDES))
        )
        rgba = f'rgba="{BOARD_RGB[0]:g} {BOARD_RGB[1]:g} {BOARD_RGB[2]:g} 1" friction="0.4 0.005 0.0001"'
        surface = f'<geom name="board_surface" class="scene" type="box" pos="0 0 -0.006" size="{bx:g} {by:g} 0.006" {rgba}/>'
        if self.version == 3:  # two panels (left: +y), each clipped in by a breakaway mount along the normal
            joint = {s: breakaway_joint_xml(f"panel_{s}", low=-self.panel_slip, high=0.0, damping=self.panel_damping)
                     for s in SIDES}
            surface = "\n".join(
                f'<body name="panel_{s}" pos="0 {sy * by / 2:g} 0" gravcomp="1">{joint[s]}'
                f'<geom name="panel_{s}_surface" class="moving" type="box" pos="0 0 -0.006" size="{bx:g} {by / 2:g} 0.006" '
                f'{rgba} mass="0.3"/></body>'
                for s, sy in zip(SIDES, (1, -1), strict=True)
            )
        worldbody = f"""
    <body name="board" mocap="true" pos="{self.nominal_center[0]:g} {self.nominal_center[1]:g} {self.nominal_top:g}">
      {surface}
      <geom class="visual" type="box" pos="0 0 -0.008" size="{bx + 0.012:g} {by + 0.012:g} 0.006" rgba="0.55 0.55 0.58 1"/>
      <geom class="visual" type="box" pos="0 0 -0.09" size="{bx - 0.03:g} {by - 0.05:g} 0.075" rgba="0.4 0.42 0.45 1"/>
      {marks}
    </body>"""
        sensors = "\n    ".join(
            f'<contact name="{s}_wipe" body1="{"panel_" + s if self.version == 3 else "board"}" subtree2="{s}_hand" '
            f'data="found force pos" reduce="netforce"/>' for s in SIDES
        )
        return TaskScene(tools={s: eraser for s in SIDES}, worldbody=worldbody, sensors=sensors)

    def sample(self, seed: int) -> WipeParams:
        rng = np.random.default_rng([seed, 0])
        k = seed % 20
        center = np.asarray(self.nominal_center) + rng.uniform(-self.center_range, self.center_range, 2)
        top = self.nominal_top + rng.uniform(-self.height_range, self.height_range)
        tilt = rng.uniform(-self.tilt_range, self.tilt_range, 2)
        if k < 6:  # colour-controlled trials: fixed places, colour by trial
            color = ("blue", "red", "black")[k // 2]
            uv = ((0.0, 0.14), (0.0, -0.14))
        else:
            color = ("blue", "red", "black")[int(rng.integers(3))]
            u = rng.uniform(*self.mark_u_range, 2)
            v = rng.uniform(*self.mark_v_range, 2)
            uv = ((float(u[0]), float(v[0])), (float(u[1]), -float(v[1])))
        params = WipeParams(
            board_center=(float(center[0]), float(center[1])),
            board_top=float(top),
            tilt=(float(tilt[0]), float(tilt[1])),
            marks_uv=uv,
            color=color,
        )
        if self.version == 3:  # its own stream: v2's draws stay as they were
            band_rng = np.random.default_rng([seed, 0, 3])
            params = dataclasses.replace(params, panel_bands=tuple(self.panel_window.sample(band_rng) for _ in SIDES))
        return params

    def instruction(self, params: WipeParams) -> str:
        return f"wipe the {params.color} marks off the board"

    def board_rotation(self, params: WipeParams) -> np.ndarray:
        return rot_xyz(params.tilt[0], params.tilt[1], 0.0)

    def mark_world(self, params: WipeParams) -> np.ndarray:
        """float64[2, 3] world positions of the mark centres (on the board surface)."""
        rot = self.board_rotation(params)
        origin = np.array([*params.board_center, params.board_top])
        return np.stack([origin + rot @ np.array([u, v, 0.0]) for u, v in params.marks_uv])

    def perceive(self, params: WipeParams, rng: np.random.Generator) -> WipePerception:
        xy = self.mark_world(params)[:, :2] + clipped_normal(rng, self.perception_std, self.perception_clip, 4).reshape(2, 2)
        return WipePerception(
            marks_xy=xy,
            board_top=self.nominal_top,
            height_range=self.height_range,
            force_band=params.force_band,
            color=params.color,
            footprint=self.footprint,
            scrub_length=self.scrub_length,
            band_width=self.panel_window.gap[0] if self.version == 3 else None,
        )

    def apply(self, model: mujoco.MjModel, data: mujoco.MjData, params: WipeParams) -> None:
        mocap = model.body("board").mocapid[0]
        data.mocap_pos[mocap] = (*params.board_center, params.board_top)
        data.mocap_quat[mocap] = mat_to_quat(self.board_rotation(params))
        for i, (u, v) in enumerate(params.marks_uv):
            gid = model.geom(f"mark_{i}").id
            model.geom_pos[gid] = (u, v, 0.0006)
            model.geom_rgba[gid] = (*COLORS[params.color], 1.0)
        if self.version == 3:
            for side, (_, hold) in zip(SIDES, params.panel_bands, strict=True):
                set_breakaway(model, f"panel_{side}", hold)

    def initial_tcp(self, params: WipeParams, rng: np.random.Generator) -> dict[str, np.ndarray]:
        xy = self.mark_world(params)[:, :2] + clipped_normal(rng, self.start_std, self.start_clip, 4).reshape(2, 2)
        if self.version == 3:
            xy = np.stack([spread_start(rng, m, self.start_radius) for m in self.mark_world(params)[:, :2]])
        z = self.nominal_top + self.height_range + self.start_clearance + rng.uniform(0.0, 0.01, 2)
        return {side: np.array([*xy[i], z[i]]) for i, side in enumerate(SIDES)}

    def monitor(self, model: mujoco.MjModel, params: WipeParams) -> Monitor:
        return _WipeMonitor(self, model, params)


class _WipeMonitor(Monitor):
    def __init__(self, task: BoardWiping, model: mujoco.MjModel, params: WipeParams):
        self.task, self.params = task, params
        self.sensors = [sensor_slice(model, f"{s}_wipe") for s in SIDES]
        self.tcp = [model.site(f"{s}_tcp").id for s in SIDES]
        self.mark_geoms = [model.geom(f"mark_{i}").id for i in range(len(SIDES))]
        self.rot = task.board_rotation(params)
        self.normal = self.rot[:, 2]
        self.marks = task.mark_world(params)
        self.bands = [params.band(side) for side in range(len(SIDES))]
        self.progress = np.zeros(len(SIDES))
        self.prev_point: list[np.ndarray | None] = [None] * len(SIDES)
        self.peak = 0.0
        self.in_band_steps = np.zeros(len(SIDES), dtype=int)
        self._force_sum = np.zeros(len(SIDES))
        self._substeps = 0

    def update(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        for side in range(len(SIDES)):
            reading = data.sensordata[self.sensors[side]]
            if reading[0] > 0:
                self._force_sum[side] += float(reading[1:4] @ self.normal)
        self._substeps += 1

    def end_control_step(self, model: mujoco.MjModel, data: mujoco.MjData) -> Status:
        t = self.task
        mean_force = self._force_sum / max(self._substeps, 1)
        self._force_sum[:] = 0.0
        self._substeps = 0
        self.peak = max(self.peak, float(mean_force.max()))
        for side in range(len(SIDES)):
            # Where the pad rubs: the tool tip projected onto the board plane. (The net-force contact
            # point jumps whenever the contact set changes, which would count as sliding.)
            tip = data.site_xpos[self.tcp[side]]
            point = tip - ((tip - self.marks[0]) @ self.normal) * self.normal
            prev, self.prev_point[side] = self.prev_point[side], point.copy()
            if prev is None or not self.bands[side][0] <= mean_force[side] <= self.bands[side][1]:
                continue
            self.in_band_steps[side] += 1
            slide = float(np.linalg.norm(point - prev))
            for m in range(len(self.marks)):
                if np.linalg.norm(point - self.marks[m]) <= t.footprint:
                    self.progress[m] += slide
        frac = np.clip(self.progress / t.scrub_length, 0.0, 1.0)
        base, board = np.asarray(COLORS[self.params.color]), np.asarray(BOARD_RGB)
        for m, gid in enumerate(self.mark_geoms):  # the mark fades as it is rubbed off
            model.geom_rgba[gid, :3] = (1 - frac[m]) * base + frac[m] * board
        cleared = int((frac >= 1.0).sum())
        failure = f"peak force {self.peak:.1f} N > limit {t.force_limit:g} N" if self.peak > t.force_limit else None
        metrics = {
            "peak_force": self.peak,
            "marks_cleared": float(cleared),
            "mean_progress": float(frac.mean()),
            "normal_force_left": float(mean_force[0]),
            "normal_force_right": float(mean_force[1]),
        }
        return Status(success=failure is None and cleared == len(self.marks), failure=failure, metrics=metrics)

