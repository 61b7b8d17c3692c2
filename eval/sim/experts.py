"""Scripted policies for every task: a force-aware expert and a `blind` counterpart.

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
"""

from __future__ import annotations

import abc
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

    def begin(self, observation):
        self.phase = "approach"
        self.settle = 0
        self.hover_z = float(self.cmd.pos["right"][2])
        self.tip_history: list[float] = []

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
                floor = np.array([*p.socket_xy, p.socket_top - p.hole_depth - self.blind_push])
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
    blind_scrub_time: float = 4.0  # s
    blind_push: float = 0.003  # m below the nominal surface

    def begin(self, observation):
        self.phase = "wiping"
        self.arm_phase = {"left": "approach", "right": "approach"}
        self.settle = {"left": 0, "right": 0}
        self.scrub_t = {"left": 0, "right": 0}
        self.rubbed = {"left": 0.0, "right": 0.0}
        self.prev_tip: dict[str, np.ndarray | None] = {"left": None, "right": None}
        self.hover_z = {side: float(self.cmd.pos[side][2]) for side in ("left", "right")}

    def control(self, obs):
        for i, side in enumerate(("left", "right")):
            self._arm(obs, side, self.perception.marks_xy[i])
        if all(p == "done" for p in self.arm_phase.values()):
            self.phase = "done"

    def _arm(self, obs, side, mark_xy):
        p, c, phase = self.perception, self.cmd, self.arm_phase[side]
        lo, hi = p.force_band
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
                self.arm_phase[side] = "scrub"
            else:
                c.pos[side][2] -= self.descend_speed * DT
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
                done = self.rubbed[side] >= self.progress_margin * p.scrub_length or k * DT >= self.max_scrub_time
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
        self.push = self.align_force
        self.xy_history: list[np.ndarray] = []
        self.press_start = np.nan
        self.moving_force = 0.0  # the largest push the bushing has moved under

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
                self.phase, self.press_start = "press", tip_z
        elif self.phase == "press":
            # Moving: the tip descends under a real push (not the shoulder settling back after a lift).
            moving = len(recent) == 5 and recent[0] - recent[-1] > 1e-3 and f[2] > self.align_force + self.press_margin
            travelled = self.press_start - tip_z
            if moving:
                self.moving_force = max(self.moving_force, float(f[2]))
                self.push = min(self.push, f[2] + self.press_margin)
            else:
                self.push = min(self.push + self.ramp_rate * DT, self.max_press)
            self.regulate_normal_force(side, f[2], self.push)
            # The seat: a stall under clearly more than any push the bushing moved under.
            at_seat = travelled > 0.002 and stalled and f[2] > min(self.moving_force + self.seat_excess, self.max_press - 1)
            if at_seat:
                self.phase = "seated"
        elif self.phase == "seated":
            self.regulate_normal_force(side, f[2], self.hold_force)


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
POLICY_KINDS: tuple[str, ...] = ("scripted", "blind", "hold")


def make_scripted_policy(task: str, kind: str, kinematics: ArmKinematics, action_space: str = "joint") -> ScriptedPolicy:
    """The force-aware expert (`kind="scripted"`), its `blind` twin, or `hold` (stay at the start pose)
    for `task`, acting in `action_space`."""
    if task not in _SCRIPTS:
        raise ValueError(f"no scripted policy for task {task!r}; expected one of {sorted(_SCRIPTS)}")
    if kind not in POLICY_KINDS:
        raise ValueError(f"scripted policy kind {kind!r}: expected one of {POLICY_KINDS}")
    if kind == "hold":
        return HoldScript(kinematics, force_feedback=False, action_space=action_space)
    return _SCRIPTS[task](kinematics, force_feedback=kind == "scripted", action_space=action_space)
