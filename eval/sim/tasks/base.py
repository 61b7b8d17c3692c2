"""What every task provides, and the per-episode monitor that judges success.

A task is a frozen dataclass (its fields are the task's tolerances and randomization ranges) with:
    scene()                     tools held in each hand + task objects (MJCF), built once per env
    sample(seed)                the episode's hidden parameters; a pure function of the seed, so the
                                variation schedule is fixed before evaluation (paper Sec. IV)
    perceive(params, rng)       what a camera-based estimate would report: object poses with noise of a
                                few millimetres, and only *nominal* values for what cameras can't resolve
                                (heights, tilts, press-fit tightness); scripted policies get this
    apply(model, data, params)  place the objects for this episode (mocap poses, joint friction, marks)
    initial_tcp(params, rng)    where each arm's tool tip starts
    monitor(model, params)      a fresh `Monitor` whose `update(...)` is called after every physics
                                substep and whose `status()` says success / failure / progress

Success criteria use ground-truth contact forces from the simulator (not the noisy sensors).
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any, ClassVar

import mujoco
import numpy as np
from psr_eval.sim.mjcf import mat_to_quat, rot_xyz, vec
from psr_eval.sim.scene import TaskScene

TOOL_DOWN = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
"""TCP rotation with the tool pointing straight down (hand x -> world -z, hand y -> world y)."""


@dataclasses.dataclass(frozen=True)
class Status:
    """A task's verdict after a control step."""

    success: bool  # every success condition holds (and has held for the task's hold time)
    failure: str | None  # why the episode failed irrecoverably (e.g. "peak force 41.2 N > 30 N"), else None
    metrics: dict[str, float]  # task-specific numbers for reports (peak force, depth, marks cleared, ...)


class Monitor(abc.ABC):
    """Per-episode success bookkeeping; `update` runs after every physics substep."""

    @abc.abstractmethod
    def update(self, model: mujoco.MjModel, data: mujoco.MjData) -> None: ...

    @abc.abstractmethod
    def end_control_step(self, model: mujoco.MjModel, data: mujoco.MjData) -> Status:
        """Called once per 30 Hz control step, after its substeps."""


DIFFICULTIES: tuple[str, ...] = ("easy", "medium", "hard")


class Task(abc.ABC):
    """Base of the task presets (see the module docstring for the contract)."""

    name: str
    max_steps: int
    version: int  # the task design (`psr_eval.sim.tasks.TASK_VERSIONS`); `version3()` builds a task's v3 preset
    # The arms the task works with; the others only hold their pose, so their channels (joint state,
    # effort, F/T) only fingerprint an episode and are masked as inputs (`psr_eval.sim.generate`).
    active_sides: ClassVar[tuple[str, ...]] = ("left", "right")
    # The paper's difficulty group of the real task(s) it stands in for (Sec. IV, "Real-World Tasks": hard,
    # medium, easy); it sets the Stage-2 budget (30k updates on hard and medium tasks, 10k on easy ones).
    difficulty: str

    @abc.abstractmethod
    def scene(self) -> TaskScene: ...

    @abc.abstractmethod
    def sample(self, seed: int) -> Any: ...

    @abc.abstractmethod
    def instruction(self, params: Any) -> str: ...

    @abc.abstractmethod
    def perceive(self, params: Any, rng: np.random.Generator) -> Any: ...

    @abc.abstractmethod
    def apply(self, model: mujoco.MjModel, data: mujoco.MjData, params: Any) -> None: ...

    @abc.abstractmethod
    def initial_tcp(self, params: Any, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """side -> TCP start position float64[3] (the tool starts pointing down)."""

    @abc.abstractmethod
    def monitor(self, model: mujoco.MjModel, params: Any) -> Monitor: ...


def sensor_slice(model: mujoco.MjModel, name: str) -> slice:
    """The `sensordata` slice of a named sensor."""
    sensor = model.sensor(name)
    return slice(int(sensor.adr[0]), int(sensor.adr[0] + sensor.dim[0]))


def polygon_ring_xml(
    *, name: str, cls: str, inner_radius: float, thickness: float, depth: float, sides: int, top: float = 0.0
) -> str:
    """A ring (hole) of `sides` boxes whose inner faces are at `inner_radius` from the axis.

    The boxes are collision geometry only (group 3, which the cameras do not draw): the software
    renderer's cost grows with the number of geoms, so each task draws a few visual stand-ins instead.

    MuJoCo collides convex shapes only, so a round hole is built from boxes: box i is centred at
    angle 2 pi i / sides, its inner face a chord of the inscribed circle (the clearance a cylinder sees
    is then exactly inner_radius - r, at the chord midpoints; at the box corners it is larger by
    inner_radius (1/cos(pi/sides) - 1), 0.02 mm for 16 sides at 1 cm).
    """
    half_chord = (inner_radius + thickness) * np.tan(np.pi / sides) + 1e-4
    lines = []
    for i in range(sides):
        ang = 2 * np.pi * i / sides
        r = inner_radius + thickness / 2
        lines.append(
            f'<geom name="{name}_{i}" class="{cls}" type="box" pos="{r * np.cos(ang):.6f} {r * np.sin(ang):.6f} '
            f'{top - depth / 2:.6f}" size="{thickness / 2:.6f} {half_chord:.6f} {depth / 2:.6f}" '
            f'euler="0 0 {ang:.6f}" group="3"/>'
        )
    return "\n".join(lines)


def chamfer_ring_xml(
    *, name: str, cls: str, inner_radius: float, chamfer: float, thickness: float, sides: int
) -> str:
    """A 45-degree lead-in cone of `sides` tilted boxes: from `inner_radius` at depth `chamfer` below the
    top (z = 0) out to `inner_radius + chamfer` at the top. Pair it with a `polygon_ring_xml` whose top is
    at -chamfer.

    Box i is rotated Rz(2 pi i / sides) Ry(45 deg): its local x then points radially out and down (the
    outward normal of the cone face), its local z up the slope; its inner face is the cone's chord.
    """
    half_slope = chamfer * np.sqrt(0.5)
    half_chord = (inner_radius + chamfer + thickness) * np.tan(np.pi / sides) + 1e-4
    off = thickness / 2 * np.sqrt(0.5)
    lines = []
    for i in range(sides):
        ang = 2 * np.pi * i / sides
        r = inner_radius + chamfer / 2 + off
        quat = mat_to_quat(rot_xyz(0.0, 0.0, ang) @ rot_xyz(0.0, np.pi / 4, 0.0))
        lines.append(
            f'<geom name="{name}_{i}" class="{cls}" type="box" pos="{r * np.cos(ang):.6f} {r * np.sin(ang):.6f} '
            f'{-chamfer / 2 - off:.6f}" size="{thickness / 2:.6f} {half_chord:.6f} {half_slope:.6f}" '
            f'quat="{vec(quat)}" group="3"/>'
        )
    return "\n".join(lines)


class ForceGauge:
    """A contact force as the task judges it: a load cell sampled at 30 Hz, and its sustained level.

    `add(f)` takes the force magnitude at every physics substep; `end_step()` closes a control step and
    returns its mean (the millisecond spikes of rigid-body impacts are simulation artefacts and average
    out). `peak` is the largest step mean so far, `sustained` the largest mean over `window` consecutive
    control steps: a socket or a mount carries a brief impact better than a steady load, so tasks bound the
    two separately (a steady overload is what a position-only plan produces; a force-regulated policy
    corrects a transient within a few steps).
    """

    def __init__(self, window: int):
        if window < 1:
            raise ValueError(f"ForceGauge window must be >= 1 control steps, got {window}")
        self.window = window
        self.peak = 0.0
        self.sustained = 0.0
        self.last = 0.0
        self._sum, self._n = 0.0, 0
        self._recent: list[float] = []

    def add(self, force: float) -> None:
        self._sum += force
        self._n += 1

    def end_step(self) -> float:
        self.last = self._sum / max(self._n, 1)
        self._sum, self._n = 0.0, 0
        self.peak = max(self.peak, self.last)
        self._recent = [*self._recent[-(self.window - 1) :], self.last] if self.window > 1 else [self.last]
        if len(self._recent) == self.window:
            self.sustained = max(self.sustained, sum(self._recent) / self.window)
        return self.last

    def failure(self, peak_limit: float, sustained_limit: float, dt: float) -> str | None:
        """Why the force failed the trial (peak first), or None."""
        if self.peak > peak_limit:
            return f"peak force {self.peak:.1f} N > limit {peak_limit:g} N"
        if self.sustained > sustained_limit:
            return f"sustained force {self.sustained:.1f} N over {self.window * dt:.2g} s > limit {sustained_limit:g} N"
        return None


def clipped_normal(rng: np.random.Generator, std: float, clip: float, size: int) -> np.ndarray:
    """Gaussian noise clipped to +/-clip (a perception error that is never wildly off)."""
    return np.clip(rng.normal(0.0, std, size=size), -clip, clip)


# -- tasks v3 (docs/sim_tasks.md): what the three tasks share ---------------------------------------------


def breakaway_joint_xml(name: str, *, low: float, high: float, damping: float, axis: str = "0 0 1") -> str:
    """A slide joint that holds until the push along it exceeds a Coulomb force (`set_breakaway`), then
    moves against `damping` (N s/m) until a limit: a press fit, a latch, a part clipped into its fixture.

    `frictionloss` is the force (set per episode); `solimpfriction` at 0.9999 makes it Coulomb-like (below the
    force the part creeps < 0.1 mm/s; MuJoCo's default soft friction lets it flow like a damper)."""
    return (
        f'<joint name="{name}" type="slide" axis="{axis}" range="{low:g} {high:g}" frictionloss="10" '
        f'damping="{damping:g}" armature="0.02" solreffriction="0.004 1" solimpfriction="0.9999 0.9999 0.001" '
        f'solreflimit="0.004 1"/>'
    )


def set_breakaway(model: mujoco.MjModel, joint: str, force: float) -> None:
    """The force (N) a `breakaway_joint_xml` joint holds before it moves."""
    model.dof_frictionloss[model.joint(joint).dofadr[0]] = force


@dataclasses.dataclass(frozen=True)
class BreakawayWindow:
    """A hidden working force and the hidden force a little above it at which the part's mount gives way.

    Tasks v3 make touch decide with it: the work (a latch, a press fit, ink) needs a push above `work`, the
    mount (a panel clip, a fixture) slips above `work + gap`, both hidden per episode and spread wider than
    the gap, so no single push (a constant offset below the measured tip: a constant spring force) fits every
    episode; a force-regulated touch finds `work` as the push the part moves at, and stays under it + gap."""

    work: tuple[float, float]  # N, the range of the working force (uniform)
    gap: tuple[float, float]  # N, the range of the mount's margin above it (uniform)

    def sample(self, rng: np.random.Generator) -> tuple[float, float]:
        """(work, hold) forces of one episode."""
        work = float(rng.uniform(*self.work))
        return work, work + float(rng.uniform(*self.gap))


class MountWatch:
    """Fails a trial when a breakaway mount has been pushed more than `tolerance` (m) from where it started."""

    def __init__(self, model: mujoco.MjModel, joint: str, tolerance: float, what: str):
        self.adr = model.jnt_qposadr[model.joint(joint).id]
        self.tolerance, self.what = tolerance, what
        self.start: float | None = None
        self.displacement = 0.0

    def failure(self, data: mujoco.MjData) -> str | None:
        q = float(data.qpos[self.adr])
        self.start = q if self.start is None else self.start
        self.displacement = max(self.displacement, abs(q - self.start))
        if self.displacement > self.tolerance:
            return f"{self.what} pushed {self.displacement * 1e3:.1f} mm out of its mount (> {self.tolerance * 1e3:g} mm)"
        return None


def spread_start(rng: np.random.Generator, xy: np.ndarray, radius: tuple[float, float]) -> np.ndarray:
    """float64[2]: a start x/y at a uniform distance in `radius` (m) from `xy`, in a uniform direction. Tasks
    v3 start the tool beyond the capture radius of the lead-ins, so only a camera finds the target."""
    r, ang = rng.uniform(*radius), rng.uniform(0.0, 2 * np.pi)
    return np.asarray(xy, np.float64) + r * np.array([np.cos(ang), np.sin(ang)])


def cover_plate_xml(name: str, *, half_size: float, hole_radius: float, rgba: str) -> str:
    """A drawn plate with a dark hole (visual only, a mocap body placed by `place_cover`): tasks v3 draw the
    target at a fixed height, so the cameras show where it is but not its hidden height below the plate."""
    return f"""
    <body name="{name}" mocap="true" pos="0 0 0.1">
      <geom class="visual" type="box" pos="0 0 -0.002" size="{half_size:g} {half_size:g} 0.002" rgba="{rgba}"/>
      <geom class="visual" type="cylinder" pos="0 0 0.0003" size="{hole_radius:g} 0.0003" rgba="0.04 0.04 0.05 1"/>
    </body>"""


def place_cover(model: mujoco.MjModel, data: mujoco.MjData, name: str, xy: tuple[float, float], z: float) -> None:
    mocap = model.body(name).mocapid[0]
    data.mocap_pos[mocap] = (*xy, z)
    data.mocap_quat[mocap] = (1.0, 0.0, 0.0, 0.0)
