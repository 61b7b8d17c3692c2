"""Scripted policies for every task: a force-aware expert and a `blind` counterpart.

Both are openpi-style policies, `infer(observation) -> {"actions": float32[1, J]}` (one-step chunks:
they close the loop every control step), with `reset(episode)` taking the episode's camera-level
`perception` (noisy object positions, nominal heights). They share one script per task; the
difference is what they may read:
    expert   joint_state, ft (tared at the start), joint_effort is not needed
    blind    joint_state only: `ft` and `joint_effort` are removed from its observations before the
             script sees them, so it follows the nominal plan by position control alone.
The expert finds contact, regulates the normal force by admittance on the commanded tool height
(dz = gain (f_des - f_z) / k_est per step, f the tared wrist force in the world frame) and lets lateral
contact forces steer the tool; the blind policy commands the same phases at the nominal geometry.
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
K_EST = 2000.0  # N/m, a rough TCP stiffness of the impedance controller (the admittance gain's scale)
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
    def regulate_normal_force(self, side: str, force_z: float, target: float, *, gain: float = 0.5, max_step: float = 5e-4):
        """Admittance on the commanded height: lower the tool while the contact force is below target."""
        dz = np.clip(gain * (target - force_z) / K_EST, -max_step, max_step)
        self.cmd.pos[side][2] -= dz


class PlugInsertionScript(ScriptedPolicy):
    """Hover over the estimated socket, touch down, centre on the rim by the lateral force, insert
    under a regulated push, stop at the floor. Blind: the same path to the nominal floor depth."""

    hover: float = 0.035  # m above the nominal socket top
    descend_speed: float = 0.02  # m/s
    touch_force: float = 2.5  # N: contact detected
    insert_force: float = 7.0  # N: push while inserting, well under the limit
    seat_force: float = 3.0  # N: hold once seated
    lateral_gain: float = 4e-5  # m per N per step: follow the rim's lateral push into the hole
    blind_push: float = 0.003  # m: the blind target below the nominal floor

    def begin(self, observation):
        self.phase = "approach"
        self.settle = 0
        self.z_contact = np.nan
        self.tip_history: list[float] = []

    def control(self, obs):
        p, c, side = self.perception, self.cmd, "right"
        if self.phase == "approach":
            hover = np.array([*p.socket_xy, p.socket_top + self.hover])
            if c.move_towards(side, hover, 0.12, DT) == 0.0:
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
                self.z_contact = c.measured_tcp(side, obs)[0][2]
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
    """Each arm (in parallel): hover over its mark, touch down, scrub back and forth across the mark
    while holding the normal force mid-band, lift. Blind: the same strokes at the nominal board height."""

    hover: float = 0.035  # m above the nominal board
    descend_speed: float = 0.02
    touch_force: float = 2.0
    wipe_force: float = 8.0  # N, inside the clearing band
    stroke: float = 0.015  # m, half-amplitude of the scrub along x
    period: float = 1.0  # s per back-and-forth
    scrub_time: float = 2.5  # s
    blind_push: float = 0.003  # m below the nominal surface

    def begin(self, observation):
        self.phase = "wiping"
        self.arm_phase = {"left": "approach", "right": "approach"}
        self.settle = {"left": 0, "right": 0}
        self.scrub_t = {"left": 0, "right": 0}

    def control(self, obs):
        for i, side in enumerate(("left", "right")):
            self._arm(obs, side, self.perception.marks_xy[i])
        if all(p == "done" for p in self.arm_phase.values()):
            self.phase = "done"

    def _arm(self, obs, side, mark_xy):
        p, c, phase = self.perception, self.cmd, self.arm_phase[side]
        if phase == "approach":
            if c.move_towards(side, np.array([*mark_xy, p.board_top + self.hover]), 0.12, DT) == 0.0:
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
                self.regulate_normal_force(side, c.contact_force(side, obs)[2], self.wipe_force)
            if k * DT >= self.scrub_time:
                self.arm_phase[side] = "lift"
        elif phase == "lift":
            if c.move_towards(side, np.array([*mark_xy, p.board_top + self.hover]), 0.05, DT) == 0.0:
                self.arm_phase[side] = "done"


class PressFitScript(ScriptedPolicy):
    """Stage 1: hover, touch down, let the rim's lateral push centre the shaft, slide in under a light
    push (below any press-fit force) until the shoulder lands on the bushing. Stage 2: ramp the push
    until the bushing breaks loose, keep it just above that while the bushing moves, and stop pushing
    once it has travelled its nominal stroke and stalled (the seat). Blind: one position-controlled
    stroke to the nominal seated height plus a fixed overdrive."""

    hover: float = 0.03  # m above the nominal bushing top
    descend_speed: float = 0.02
    touch_force: float = 2.5
    align_force: float = 5.0  # N, below the lightest press-fit: stage 1 never moves the bushing
    ramp_rate: float = 15.0  # N/s while looking for breakaway
    press_margin: float = 3.0  # N above the breakaway push while the bushing moves
    max_press: float = 38.0  # N, under the force limit
    hold_force: float = 4.0
    lateral_gain: float = 4e-5
    blind_overdrive: float = 0.008  # m past the nominal seated height

    def begin(self, observation):
        self.phase = "approach"
        self.settle = 0
        self.tip_history: list[float] = []
        self.push = self.align_force
        self.press_start = np.nan

    def control(self, obs):
        p, c, side = self.perception, self.cmd, "right"
        top = p.housing_top + p.protrusion  # nominal bushing top before pressing
        if self.phase == "approach":
            if c.move_towards(side, np.array([*p.housing_xy, top + self.hover]), 0.12, DT) == 0.0:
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
        tip_z = float(c.measured_tcp(side, obs)[0][2])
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
            self.regulate_normal_force(side, f[2], self.align_force)
            if stalled and abs(f[2] - self.align_force) < 1.5 and np.linalg.norm(f[:2]) < 1.5:
                self.phase, self.press_start = "press", tip_z
        elif self.phase == "press":
            moving = len(recent) == 5 and recent[0] - recent[-1] > 1e-3
            travelled = self.press_start - tip_z
            if moving:
                self.push = min(self.push, f[2] + self.press_margin)
            else:
                self.push = min(self.push + self.ramp_rate * DT, self.max_press)
            self.regulate_normal_force(side, f[2], self.push)
            if travelled > p.protrusion - 0.0015 and stalled:
                self.phase = "seated"
        elif self.phase == "seated":
            self.regulate_normal_force(side, f[2], self.hold_force)


_SCRIPTS: dict[str, type[ScriptedPolicy]] = {
    "plug_insertion": PlugInsertionScript,
    "board_wiping": BoardWipingScript,
    "press_fit_assembly": PressFitScript,
}
POLICY_KINDS: tuple[str, ...] = ("scripted", "blind")


def make_scripted_policy(task: str, kind: str, kinematics: ArmKinematics, action_space: str = "joint") -> ScriptedPolicy:
    """The force-aware expert (`kind="scripted"`) or its `blind` twin for `task`, acting in `action_space`."""
    if task not in _SCRIPTS:
        raise ValueError(f"no scripted policy for task {task!r}; expected one of {sorted(_SCRIPTS)}")
    if kind not in POLICY_KINDS:
        raise ValueError(f"scripted policy kind {kind!r}: expected one of {POLICY_KINDS}")
    return _SCRIPTS[task](kinematics, force_feedback=kind == "scripted", action_space=action_space)
