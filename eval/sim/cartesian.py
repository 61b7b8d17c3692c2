"""Tool-tip (TCP) space commanding for scripted policies: desired poses -> joint targets, and the
contact wrench in the world frame from the (noisy) wrist F/T.

Contact force from the wrist sensor. MuJoCo's force sensor reports the force f_s the forearm exerts
on the hand subtree, in the sensor frame. With the hand quasi-static, f_s + f_contact + m g = 0, so
after taring in free space (f_s0 = -m g, same tool orientation)
    f_contact (world) = -(R f_s - R0 f_s0),
where R is the sensor rotation from forward kinematics of the *measured* joint state. The tare also
removes the sensor's per-episode bias (as the paper's zero-bias calibration does).
"""

from __future__ import annotations

import numpy as np
from psr_eval.sim.kinematics import ArmKinematics
from psr_eval.sim.robot import ARM_DOF, NUM_JOINTS, SIDES


def _arm(side: str) -> slice:
    i = SIDES.index(side)
    return slice(i * (ARM_DOF + 1), i * (ARM_DOF + 1) + ARM_DOF)


def _grip(side: str) -> int:
    return SIDES.index(side) * (ARM_DOF + 1) + ARM_DOF


class TcpCommander:
    """Holds a desired TCP pose per arm and turns it into the J-dim joint-target action."""

    def __init__(self, kinematics: ArmKinematics):
        self.kin = kinematics
        self.pos: dict[str, np.ndarray] = {}
        self.rot: dict[str, np.ndarray] = {}
        self.q_target: dict[str, np.ndarray] = {}
        self.gripper = {side: 0.0 for side in SIDES}
        self._tare: dict[str, np.ndarray] = {}

    def reset(self, observation: dict[str, np.ndarray]) -> None:
        """Desired pose := the measured pose (so the first action holds still)."""
        q = observation["joint_state"].astype(np.float64)
        for side in SIDES:
            self.q_target[side] = q[_arm(side)].copy()
            self.pos[side], self.rot[side] = self.kin.fk(side, self.q_target[side])
        self._tare = {}

    def measured_tcp(self, side: str, observation: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """TCP position and rotation from forward kinematics of the measured joint state."""
        return self.kin.fk(side, observation["joint_state"][_arm(side)].astype(np.float64))

    def _sensor_force_world(self, side: str, observation: dict[str, np.ndarray]) -> np.ndarray:
        i = SIDES.index(side)
        f_sensor = observation["ft"][6 * i : 6 * i + 3].astype(np.float64)
        _, rot = self.measured_tcp(side, observation)  # the TCP site shares the sensor's orientation
        return rot @ f_sensor

    def tare(self, observation: dict[str, np.ndarray], sides: tuple[str, ...] = SIDES) -> None:
        """Zero the contact-force estimate (call in free space, at rest)."""
        for side in sides:
            self._tare[side] = self._sensor_force_world(side, observation)

    def contact_force(self, side: str, observation: dict[str, np.ndarray]) -> np.ndarray:
        """float64[3] world-frame force the environment exerts on the tool (after `tare`)."""
        if side not in self._tare:
            raise RuntimeError(f"contact_force({side!r}) before tare()")
        return -(self._sensor_force_world(side, observation) - self._tare[side])

    def move_towards(self, side: str, target: np.ndarray, max_speed: float, dt: float) -> float:
        """Step the desired position towards `target` by at most max_speed * dt; returns the remaining distance."""
        delta = np.asarray(target, dtype=np.float64) - self.pos[side]
        dist = float(np.linalg.norm(delta))
        step = max_speed * dt
        self.pos[side] = self.pos[side] + (delta if dist <= step else delta * (step / dist))
        return max(0.0, dist - step)

    def action(self) -> np.ndarray:
        """float32[J]: IK of each desired pose (warm-started) and the gripper targets."""
        act = np.zeros(NUM_JOINTS)
        for side in SIDES:
            self.q_target[side] = self.kin.ik(side, self.pos[side], self.rot[side], self.q_target[side], iterations=8)
            act[_arm(side)] = self.q_target[side]
            act[_grip(side)] = self.gripper[side]
        return act.astype(np.float32)
