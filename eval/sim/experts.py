"""Scripted policies for every task: a force-aware expert, its `blind` counterpart, `proprio` and `hold`.

Both are openpi-style policies, `infer(observation) -> {"actions": float32[1, J]}` (one-step chunks:
they close the loop every control step), with `reset(episode)` taking the episode's camera-level
`perception` (noisy object positions, nominal heights). They share one script per task; the
difference is what they may read:
    expert   joint_state, ft (tared at the start), joint_effort is not needed
    blind    joint_state only: `ft` and `joint_effort` are removed from its observations before the
             script sees them, so it follows the nominal plan by position control alone.
The expert finds contact, regulates the normal force by admittance on the commanded tool height
(dz = gain (f_des - f_z) / k_est per step, f the tared wrist force in the world frame; pressing slowly,
backing off an excess fast) and lets lateral contact forces steer the tool; the blind policy commands the
same phases at the nominal geometry. Every decision the expert takes from touch (contact, the floor, the
seat, enough in-band rubbing) is a force or a measured tool-tip motion, so it also holds when the
commanded pose is off by a chunked policy's error (`psr_eval.sim.action_noise`).

`proprio` (`ProprioScript`) is the strongest reference without touch: it reads the joint state (so the
measured tool tip, by forward kinematics) and the same coarse perception, never `ft` or `joint_effort`
(removed from its observations, as for `blind`). After the expert's approach it commands a constant offset
below the *measured* tip (a delta command relative to the measured TCP): on the compliant arm that is a
constant spring force, ~1.4 kN/m x offset, whatever the hidden height below (the arm's own deflection
carries it), which is what a delta-action learner can do without touch. Contact is a stall of the measured
tip; from then on the task's contact offset applies. Its offsets are the best
constant offsets of a sweep on design seeds (`python bench/offset_sweep.py`; docs/sim_tasks.md).
"""

from __future__ import annotations

import abc
import dataclasses
from typing import Any

import numpy as np
from psr_eval.sim.cartesian import TcpCommander
from psr_eval.sim.env import EpisodeInfo
from psr_eval.sim.kinematics import ArmKinematics
from psr_eval.sim.scene import CONTROL_HZ

DT = 1.0 / CONTROL_HZ
K_EST = 1000.0  # N/m, a rough contact stiffness (the arm's ~1.4 kN/m in series with a compliant mount)
BLIND_HIDDEN_KEYS = ("ft", "joint_effort")


class ScriptedPolicy(abc.ABC):
    """Shared plumbing: commander init on the first observation, the blind observation filter."""

    def __init__(self, kinematics: ArmKinematics, *, force_feedback: bool, action_space: str = "joint"):
        self.cmd = TcpCommander(kinematics, action_space)
        self.action_space = action_space  # the env's `SimConfig.action_space` it must run in
        self.force_feedback = force_feedback
        self.perception: Any = None
        self.phase = "start"
        self.t = 0

    @property
    def name(self) -> str:
        return "scripted" if self.force_feedback else "blind"

    def reset(self, episode: EpisodeInfo) -> None:
        self.perception = episode.perception
        self.phase = "start"
        self.t = 0

    def infer(self, observation: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        if self.perception is None:
            raise RuntimeError(f"{type(self).__name__}.infer called before reset(episode)")
        if not self.force_feedback:
            observation = {k: v for k, v in observation.items() if k not in BLIND_HIDDEN_KEYS}
        if self.phase == "start":
            self.cmd.reset(observation)
            self.begin(observation)
        self.control(observation)
        self.t += 1
        return {"actions": self.cmd.action(observation)[None]}

    @abc.abstractmethod
    def begin(self, observation: dict[str, np.ndarray]) -> None:
        """Set the first phase (the commander already holds the measured pose)."""

    @abc.abstractmethod
    def control(self, observation: dict[str, np.ndarray]) -> None:
        """Advance the desired TCP poses by one control step."""

    # -- shared force primitives (expert only) ------------------------------------------------
    def regulate_normal_force(
        self, side: str, force_z: float, target: float, *, gain: float = 0.5, max_step: float = 5e-4,
        max_retreat: float = 2e-3,
    ):
        """Admittance on the commanded height: lower the tool while the contact force is below target,
        slowly (`max_step` per control step), and back off an excess fast (`max_retreat`): an overload,
        e.g. after a jump in the commanded pose, is corrected within a few steps."""
        dz = np.clip(gain * (target - force_z) / K_EST, -max_retreat, max_step)
        self.cmd.pos[side][2] -= dz


class BreakawayPress:
    """Push a part that holds until a hidden force: ramp the push until the part moves, keep it just above
    the force it moves at (`margin`), and report the seat once the tip has moved and then stalls: against a
    clearly larger resistance (`seat_excess`; the press fit's stage 2), or, with `seat_travel` (lo, hi: a part
    of known travel, tasks v3's, docs/sim_tasks.md), once the tip has gone more than lo since the part moved
    (more than hi is the tool sliding, not the part: the press starts again). With `hold_when_moving`
    the push grows only while the tip is still (tasks v3: the fixture gives way a little above the part's
    force, so the push must not run ahead of the part)."""

    def __init__(self, start_force: float, tip_z: float, *, ramp_rate: float, margin: float, seat_excess: float,
                 max_press: float, travel: float = 0.002, seat_travel: tuple[float, float] | None = None,
                 hold_when_moving: bool = False):
        self.start_force, self.start_z = start_force, tip_z
        self.ramp_rate, self.margin, self.seat_excess = ramp_rate, margin, seat_excess
        self.max_press, self.travel, self.seat_travel = max_press, travel, seat_travel
        self.hold_when_moving = hold_when_moving
        self.push = start_force
        self.moving_force = 0.0  # the largest push the part has moved under
        self.move_z: float | None = None  # the tip's height when the part first moved

    def step(self, script: ScriptedPolicy, side: str, force_z: float, tip_history: list[float]) -> bool:
        """Regulate the push one step; True at the seat."""
        recent = tip_history[-5:]
        stalled = len(recent) == 5 and max(recent) - min(recent) < 2e-4
        # Moving: the tip descends under a real push (not the tool settling back after a lift).
        moving = len(recent) == 5 and recent[0] - recent[-1] > 1e-3 and force_z > self.start_force + self.margin
        if moving:
            self.move_z = recent[0] if self.move_z is None else self.move_z
            self.moving_force = max(self.moving_force, force_z)
            self.push = min(self.push, force_z + self.margin)
        elif not self.hold_when_moving:
            self.push = min(self.push + self.ramp_rate * DT, self.max_press)
        elif len(recent) == 5 and max(recent) - min(recent) < 5e-4:
            # the ramp grows only while nothing moves: a tool still sliding in is not yet on the part, and a
            # part that stopped short of its travel (a push set low during a disturbance) needs more
            self.push = min(self.push + self.ramp_rate * DT, self.max_press)
        script.regulate_normal_force(side, force_z, self.push)
        travelled = self.start_z - tip_history[-1]
        if self.seat_travel is not None:  # home: the part moved under a push, about its travel, and stopped
            if self.move_z is None or not stalled:
                return False
            lo, hi = self.seat_travel
            moved = self.move_z - tip_history[-1]
            if moved > hi:  # far more than the part's travel: the tool slid (e.g. a jam let go); start again
                self.move_z, self.moving_force, self.push = None, 0.0, self.start_force
                return False
            return moved > lo
        # The seat: a stall under clearly more than any push the part moved under.
        return travelled > self.travel and stalled and force_z > min(self.moving_force + self.seat_excess, self.max_press - 1)


class PlugInsertionScript(ScriptedPolicy):
    """From the start hover, centre over the estimated socket, descend until touch, insert under a
    regulated push while the lead-in's and the rim's lateral forces steer the plug into the hole, and
    hold lightly once it stalls on the floor. Blind: the same path to the nominal floor depth."""

    descend_speed: float = 0.025  # m/s
    touch_force: float = 2.5  # N: contact detected
    insert_force: float = 6.0  # N: push while inserting, under the sustained limit
    seat_force: float = 2.5  # N: hold once seated
    lateral_gain: float = 4e-5  # m per N per step: follow the rim's lateral push into the hole
    blind_push: float = 0.003  # m: the blind target below the nominal floor
    latch_ramp: float = 15.0  # N/s, v3: looking for the latch's force
    latch_margin: float = 2.0  # N above the force the latch moves at
    latch_max: float = 50.0  # N

    def begin(self, observation):
        self.phase = "approach"
        self.settle = 0
        self.hover_z = float(self.cmd.pos["right"][2])
        self.tip_history: list[float] = []
        self.press: BreakawayPress | None = None

    def control(self, obs):
        p, c, side = self.perception, self.cmd, "right"
        if self.phase == "approach":
            hover = np.array([*p.socket_xy, self.hover_z])
            if c.move_towards(side, hover, 0.05, DT) == 0.0:
                self.settle += 1
                if self.settle >= 8:
                    if self.force_feedback:
                        c.tare(obs)
                    self.phase = "descend"
        elif self.phase == "descend":
            if not self.force_feedback:
                floor = np.array([*p.socket_xy, p.socket_top - p.hole_depth - (p.latch_travel or 0.0) - self.blind_push])
                c.move_towards(side, floor, self.descend_speed, DT)
                return
            f = c.contact_force(side, obs)
            if f[2] > self.touch_force:
                self.phase = "insert"
            else:
                c.pos[side][2] -= self.descend_speed * DT
        elif self.phase in ("insert", "seated"):
            f = c.contact_force(side, obs)
            tip = c.measured_tcp(side, obs)[0]
            self.tip_history.append(float(tip[2]))
            target = self.insert_force if self.phase == "insert" else self.seat_force
            self.regulate_normal_force(side, f[2], target)
            c.pos[side][:2] += np.clip(self.lateral_gain * f[:2], -3e-4, 3e-4)
            recent = self.tip_history[-6:]
            stalled = len(recent) == 6 and max(recent) - min(recent) < 2e-4
            if self.phase == "insert" and stalled and f[2] > 0.6 * self.insert_force:
                self.phase = "seated"
                if p.latch_travel is not None:  # v3: on the latch; push it home
                    self.phase = "latch"
                    self.press = BreakawayPress(self.insert_force, float(tip[2]), ramp_rate=self.latch_ramp,
                                                margin=self.latch_margin, seat_excess=0.0, max_press=self.latch_max,
                                                seat_travel=(0.75 * p.latch_travel, 1.5 * p.latch_travel + 0.002),
                                                hold_when_moving=True)
        elif self.phase == "latch":
            f = c.contact_force(side, obs)
            tip = c.measured_tcp(side, obs)[0]
            self.tip_history.append(float(tip[2]))
            c.pos[side][:2] += np.clip(self.lateral_gain * f[:2], -3e-4, 3e-4)
            if self.press.step(self, side, float(f[2]), self.tip_history):
                self.phase = "seated"


class BoardWipingScript(ScriptedPolicy):
    """Each arm (in parallel): from its start hover, centre over its mark, touch down, scrub back and
    forth across the mark while holding the normal force mid-band, and keep scrubbing until its own
    count of in-band rubbing over the mark (measured tool-tip travel while the tared force is inside the
    band) covers the mark with a margin; lift. Blind: the same strokes at the nominal board height, for
    the time an in-band scrub takes."""

    descend_speed: float = 0.025
    touch_force: float = 2.0
    stroke: float = 0.02  # m, half-amplitude of the scrub along x
    period: float = 1.0  # s per back-and-forth
    band_margin: float = 1.0  # N inside each end of the band before a step counts
    progress_margin: float = 1.3  # scrub until the counted rubbing is this many scrub lengths
    max_scrub_time: float = 10.0  # s
    max_scrub_time_v3: float = 16.0  # s
    blind_scrub_time: float = 4.0  # s
    blind_push: float = 0.003  # m below the nominal surface
    probe_rate: float = 10.0  # N/s, v3: the push grows until the panel's clip gives way ...
    slip_drop: float = 1e-3  # m ... seen as the tip dropping this much in 5 steps under a steady push
    probe_max: float = 35.0  # N

    def begin(self, observation):
        self.phase = "wiping"
        self.arm_phase = {"left": "approach", "right": "approach"}
        self.settle = {"left": 0, "right": 0}
        self.scrub_t = {"left": 0, "right": 0}
        self.rubbed = {"left": 0.0, "right": 0.0}
        self.prev_tip: dict[str, np.ndarray | None] = {"left": None, "right": None}
        self.hover_z = {side: float(self.cmd.pos[side][2]) for side in ("left", "right")}
        self.band = {side: tuple(self.perception.force_band) for side in ("left", "right")}  # v3: found by probing
        self.probe_push = {"left": 0.0, "right": 0.0}
        self.probe_z: dict[str, list[float]] = {"left": [], "right": []}
        self.probe_f: dict[str, list[float]] = {"left": [], "right": []}

    def control(self, obs):
        for i, side in enumerate(("left", "right")):
            self._arm(obs, side, self.perception.marks_xy[i])
        if all(p == "done" for p in self.arm_phase.values()):
            self.phase = "done"

    def _arm(self, obs, side, mark_xy):
        p, c, phase = self.perception, self.cmd, self.arm_phase[side]
        lo, hi = self.band[side]
        hover = np.array([*mark_xy, self.hover_z[side]])
        if phase == "approach":
            if c.move_towards(side, hover, 0.05, DT) == 0.0:
                self.settle[side] += 1
                if self.settle[side] >= 8:
                    if self.force_feedback:
                        c.tare(obs, (side,))
                    self.arm_phase[side] = "descend"
        elif phase == "descend":
            if not self.force_feedback:
                surface = np.array([*mark_xy, p.board_top - self.blind_push])
                if c.move_towards(side, surface, self.descend_speed, DT) == 0.0:
                    self.arm_phase[side] = "scrub"
            elif c.contact_force(side, obs)[2] > self.touch_force:
                # v3: find the panel's clip force first (the band lies just below it)
                self.arm_phase[side] = "scrub" if p.band_width is None else "probe"
                self.probe_push[side] = self.touch_force
            else:
                c.pos[side][2] -= self.descend_speed * DT
        elif phase == "probe":
            f = c.contact_force(side, obs)[2]
            self.probe_z[side].append(float(c.measured_tcp(side, obs)[0][2]))
            self.probe_f[side].append(float(f))
            self.probe_push[side] = min(self.probe_push[side] + self.probe_rate * DT, self.probe_max)
            self.regulate_normal_force(side, f, self.probe_push[side], max_step=1e-3)
            z, fs = self.probe_z[side][-5:], self.probe_f[side][-5:]
            # The clip gave way: the tip dropped (further than a push into a held panel moves it) under a push.
            slipped = len(z) == 5 and z[0] - z[-1] > self.slip_drop and min(fs) > self.touch_force + 1.0
            if slipped or self.probe_push[side] >= self.probe_max:
                hold = max(fs)
                self.band[side] = (hold - p.band_width, hold)
                self.arm_phase[side] = "scrub"
        elif phase == "scrub":
            k = self.scrub_t[side]
            self.scrub_t[side] += 1
            offset = self.stroke * np.sin(2 * np.pi * k * DT / self.period)
            c.pos[side][:2] = mark_xy + np.array([offset, 0.0])
            if self.force_feedback:
                f = c.contact_force(side, obs)[2]
                self.regulate_normal_force(side, f, (lo + hi) / 2, max_step=1e-3)
                tip = c.measured_tcp(side, obs)[0][:2]
                prev, self.prev_tip[side] = self.prev_tip[side], tip.copy()
                over = np.linalg.norm(tip - mark_xy) < p.footprint - 0.005
                if prev is not None and over and lo + self.band_margin <= f <= hi - self.band_margin:
                    self.rubbed[side] += float(np.linalg.norm(tip - prev))
                max_time = self.max_scrub_time if p.band_width is None else self.max_scrub_time_v3
                done = self.rubbed[side] >= self.progress_margin * p.scrub_length or k * DT >= max_time
            else:
                done = k * DT >= self.blind_scrub_time
            if done:
                self.arm_phase[side] = "lift"
        elif phase == "lift":
            if c.move_towards(side, hover, 0.05, DT) == 0.0:
                self.arm_phase[side] = "done"


class PressFitScript(ScriptedPolicy):
    """Stage 1: from the start hover, centre over the estimated housing, touch down, let the lead-in's
    lateral push centre the shaft and slide it in under a light push (below any press-fit force) until
    the shoulder lands on the bushing (the tip stalls a shaft's length below the first touch). Stage 2:
    ramp the push until the bushing breaks loose, keep it just above the force it moves at, and stop
    pushing once it has moved and then stalls against a clearly larger resistance (the seat). Blind: one
    position-controlled stroke to the nominal seated height plus the nominal press-fit's deflection."""

    descend_speed: float = 0.025
    touch_force: float = 2.5
    align_force: float = 5.0  # N, below the lightest press-fit: stage 1 never moves the bushing
    ramp_rate: float = 15.0  # N/s while looking for breakaway
    press_margin: float = 3.0  # N above the force the bushing moves at
    seat_excess: float = 4.0  # N above the largest force it moved under, at a stall: the seat
    max_press: float = 33.0  # N, under the sustained limit
    hold_force: float = 4.0
    dwell: int = 15  # control steps the tip must rest before the press starts
    lateral_gain: float = 4e-5
    blind_overdrive: float = 0.014  # m past the nominal seated height (~20 N through the arm's spring)

    def begin(self, observation):
        self.phase = "approach"
        self.settle = 0
        self.hover_z = float(self.cmd.pos["right"][2])
        self.tip_history: list[float] = []
        self.xy_history: list[np.ndarray] = []
        self.press: BreakawayPress | None = None
        if self.perception.max_press is not None:
            self.max_press = self.perception.max_press  # v3: the fixture, not the housing's limit, bounds the push

    def control(self, obs):
        p, c, side = self.perception, self.cmd, "right"
        if self.phase == "approach":
            if c.move_towards(side, np.array([*p.housing_xy, self.hover_z]), 0.05, DT) == 0.0:
                self.settle += 1
                if self.settle >= 8:
                    if self.force_feedback:
                        c.tare(obs)
                    self.phase = "descend"
            return
        if not self.force_feedback:  # blind: straight to the nominal seat plus overdrive
            seat = np.array([*p.housing_xy, p.housing_top - p.shaft_length - self.blind_overdrive])
            c.move_towards(side, seat, self.descend_speed, DT)
            return
        f = c.contact_force(side, obs)
        tip = c.measured_tcp(side, obs)[0]
        tip_z = float(tip[2])
        self.xy_history.append(tip[:2].copy())
        self.tip_history.append(tip_z)
        recent = self.tip_history[-5:]
        stalled = len(recent) == 5 and max(recent) - min(recent) < 2e-4
        if self.phase == "descend":
            if f[2] > self.touch_force:
                self.phase = "align"
            else:
                c.pos[side][2] -= self.descend_speed * DT
            return
        c.pos[side][:2] += np.clip(self.lateral_gain * f[:2], -3e-4, 3e-4)
        if self.phase == "align":
            # The shoulder is on the bushing when the tip has been still for `dwell` steps, laterally too:
            # a tip resting on the bushing's face (not in its bore) slides sideways at the next disturbance.
            self.regulate_normal_force(side, f[2], self.align_force)
            window = np.array(self.xy_history[-self.dwell :])
            still = len(window) == self.dwell and np.ptp(window, axis=0).max() < 1.2e-3
            if stalled and still and abs(f[2] - self.align_force) < 1.5:
                self.phase = "press"
                v3 = p.max_press is not None  # tasks v3: the fixture gives way a little above the press fit
                self.press = BreakawayPress(self.align_force, tip_z, ramp_rate=self.ramp_rate, margin=self.press_margin,
                                            seat_excess=self.seat_excess, max_press=self.max_press,
                                            seat_travel=(0.8 * p.protrusion, 1.5 * p.protrusion) if v3 else None,
                                            hold_when_moving=v3)
        elif self.phase == "press":
            if self.press.step(self, side, float(f[2]), self.tip_history):
                self.phase = "seated"
        elif self.phase == "seated":
            self.regulate_normal_force(side, f[2], self.hold_force)


@dataclasses.dataclass(frozen=True)
class ProprioPlan:
    """A task's constant-offset plan for `ProprioScript` (metres below the measured tool tip)."""

    descend_offset: float  # from the hover until the measured tip stalls (contact)
    contact_offset: float  # after contact
    ramp_rate: float = 0.0  # m/s: the offset grows from descend_offset to the contact offset at this rate (0: a step)
    stroke: float = 0.0  # m, half-amplitude of a scrub along x after contact (0: none)
    period: float = 1.0  # s per back-and-forth of the scrub
    # A seat seen by position: once the measured tip has gone this far below where contact stalled it and
    # stalls again, the offset drops back to descend_offset (a light hold). None: no seat phase.
    seat_travel: float | None = None


PROPRIO_PLANS: dict[tuple[str, int], ProprioPlan] = {
    # (task, task version) -> plan; the contact offsets are the best of the offset sweep on design seeds
    # 20000+i (docs/sim_tasks.md, "proprio"); the press and the latch ramp to theirs and back off at a seat
    # the tip's travel shows.
    ("plug_insertion", 2): ProprioPlan(descend_offset=0.003, contact_offset=0.003),
    ("board_wiping", 2): ProprioPlan(descend_offset=0.003, contact_offset=0.0055, stroke=0.02),
    ("press_fit_assembly", 2): ProprioPlan(descend_offset=0.003, contact_offset=0.016, ramp_rate=0.01, seat_travel=0.008),
    ("plug_insertion", 3): ProprioPlan(descend_offset=0.003, contact_offset=0.012, ramp_rate=0.01, seat_travel=0.003),
    ("board_wiping", 3): ProprioPlan(descend_offset=0.003, contact_offset=0.009, stroke=0.02),
    ("press_fit_assembly", 3): ProprioPlan(descend_offset=0.003, contact_offset=0.012, ramp_rate=0.01, seat_travel=0.008),
}


def proprio_targets(task: str, perception: Any) -> dict[str, np.ndarray]:
    """side -> the x/y the task's perception puts the tool's target at (the active arms only)."""
    if task == "board_wiping":
        return {"left": np.asarray(perception.marks_xy[0]), "right": np.asarray(perception.marks_xy[1])}
    xy = perception.socket_xy if task == "plug_insertion" else perception.housing_xy
    return {"right": np.asarray(xy)}


class ProprioScript(ScriptedPolicy):
    """Approach as the expert does, then per active arm: x/y at the perceived target (plus the scrub), z
    a constant offset below the measured tip; `plan.descend_offset` until the tip stalls, then the contact
    offset. Never reads F/T or efforts (see the module docstring)."""

    stall_steps: int = 6
    stall_range: float = 2e-4  # m of measured-tip travel over stall_steps: a stall

    def __init__(self, kinematics: ArmKinematics, task: str, plan: ProprioPlan | None = None,
                 action_space: str = "joint", task_version: int = 2):
        super().__init__(kinematics, force_feedback=False, action_space=action_space)
        self.task = task
        self.plan = PROPRIO_PLANS[task, task_version] if plan is None else plan

    @property
    def name(self) -> str:
        return "proprio"

    def begin(self, observation):
        self.phase = "working"
        self.targets = proprio_targets(self.task, self.perception)
        self.arm_phase = {side: "approach" for side in self.targets}
        self.settle = {side: 0 for side in self.targets}
        self.tip_z: dict[str, list[float]] = {side: [] for side in self.targets}
        self.scrub_t = {side: 0 for side in self.targets}
        self.contact_t = {side: 0 for side in self.targets}
        self.contact_z = {side: np.nan for side in self.targets}
        self.hover_z = {side: float(self.cmd.pos[side][2]) for side in self.targets}

    def control(self, obs):
        c = self.cmd
        for side, xy in self.targets.items():
            phase = self.arm_phase[side]
            if phase == "approach":
                if c.move_towards(side, np.array([*xy, self.hover_z[side]]), 0.05, DT) == 0.0:
                    self.settle[side] += 1
                    if self.settle[side] >= 8:
                        self.arm_phase[side] = "descend"
                continue
            tip = c.measured_tcp(side, obs)[0]
            history = self.tip_z[side]
            history.append(float(tip[2]))
            recent = history[-self.stall_steps :]
            stalled = len(recent) == self.stall_steps and max(recent) - min(recent) < self.stall_range
            if phase == "descend" and stalled:
                phase = self.arm_phase[side] = "contact"
                self.contact_z[side] = float(tip[2])
            elif phase == "contact" and self.plan.seat_travel is not None and stalled \
                    and self.contact_z[side] - float(tip[2]) > self.plan.seat_travel:
                self.arm_phase[side] = phase = "seated"
            target_xy = np.asarray(xy, np.float64)
            offset = self.plan.descend_offset
            if phase == "contact":
                k = self.contact_t[side]
                self.contact_t[side] += 1
                offset = self.plan.contact_offset
                if self.plan.ramp_rate > 0:  # a ramp, not a jump, from the touch to the contact offset
                    offset = min(offset, self.plan.descend_offset + self.plan.ramp_rate * k * DT)
                if self.plan.stroke:
                    k = self.scrub_t[side]
                    self.scrub_t[side] += 1
                    target_xy = target_xy + np.array([self.plan.stroke * np.sin(2 * np.pi * k * DT / self.plan.period), 0.0])
            c.pos[side] = np.array([*target_xy, tip[2] - offset])


class HoldScript(ScriptedPolicy):
    """The floor of every table: command the pose measured at the episode's first step for the whole
    episode (zero delta actions, grippers as they were). A learned policy that only learnt to stay where
    it is scores this."""

    @property
    def name(self) -> str:
        return "hold"

    def begin(self, observation):
        self.phase = "hold"

    def control(self, obs):
        pass


_SCRIPTS: dict[str, type[ScriptedPolicy]] = {
    "plug_insertion": PlugInsertionScript,
    "board_wiping": BoardWipingScript,
    "press_fit_assembly": PressFitScript,
}
POLICY_KINDS: tuple[str, ...] = ("scripted", "blind", "proprio", "hold")


def make_scripted_policy(task: str, kind: str, kinematics: ArmKinematics, action_space: str = "joint",
                         task_version: int = 2) -> ScriptedPolicy:
    """The force-aware expert (`kind="scripted"`), its `blind` twin, `proprio` (constant offsets below the
    measured tip, no touch) or `hold` (stay at the start pose) for `task` (of design `task_version`; only
    `proprio`'s offsets depend on it, the others read what differs from their perception), in `action_space`."""
    if task not in _SCRIPTS:
        raise ValueError(f"no scripted policy for task {task!r}; expected one of {sorted(_SCRIPTS)}")
    if kind not in POLICY_KINDS:
        raise ValueError(f"scripted policy kind {kind!r}: expected one of {POLICY_KINDS}")
    if kind == "hold":
        return HoldScript(kinematics, force_feedback=False, action_space=action_space)
    if kind == "proprio":
        return ProprioScript(kinematics, task, action_space=action_space, task_version=task_version)
    return _SCRIPTS[task](kinematics, force_feedback=kind == "scripted", action_space=action_space)
