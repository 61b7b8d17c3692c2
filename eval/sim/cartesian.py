"""Tool-tip (TCP) space commanding for scripted policies: desired poses -> joint targets, and the
contact wrench in the world frame from the (noisy) wrist F/T.

Contact force from the wrist sensor. MuJoCo's force sensor reports the force f_s the forearm exerts
on the hand subtree, in the sensor frame. With the hand quasi-static, f_s + f_contact + m g = 0, so
after taring in free space (f_s0 = -m g, same tool orientation)
    f_contact (world) = -(R f_s - R0 f_s0),
where R is the sensor rotation from forward kinematics of the *measured* joint state. The tare also
removes the sensor's per-episode bias (as the paper's zero-bias calibration does).

Action spaces (`ACTION_SPACES`; the env's `SimConfig.action_space`, `psr sim generate/eval --action-space`). Both
use the J = 14 layout of `joint_state` (per side: six arm channels, then the gripper), so datasets, norm stats
and the training pipeline are the same for either:
    joint       the arm channels are absolute joint-position targets (radians).
    tcp_delta   the arm channels of each side are [dx, dy, dz, 0, 0, 0]: the tool tip's target position
                minus its *measured* position, in the world frame, in metres. "Measured" is forward kinematics
                of the `joint_state` of the observation the env returned before this step (the reading a
                policy acting on that observation sees; sensor noise included), so a delta is predictable
                from an observation, as openpi's delta actions are. The reference moves every step: in a
                chunk executed open loop, action i is relative to the TCP measured at the step it runs at
                (the convention the expert's labels follow). Channels 3..5 of each arm are padding (the
                expert writes 0; the env ignores them). Orientation is not commanded: the env holds each
                tool at the orientation it had at reset (tool down, up to the start pose noise). The
                gripper channel is the absolute opening target, as in `joint`. The env turns the target
                position into joint targets by damped least squares IK (`ArmKinematics.ik`, warm-started
                from the previous step's solution) at every control step (`TcpDeltaSolver`).
The expert's label in `tcp_delta` is its commanded TCP position minus the measured one: executing it
reproduces the joint-space expert's TCP target exactly (the env and the expert use the same reading).
"""

from __future__ import annotations

import numpy as np
from psr_eval.sim.kinematics import ArmKinematics
from psr_eval.sim.robot import ARM_DOF, NUM_JOINTS, SIDES

from openpi_bridge.errors import ConfigError

ACTION_SPACES: tuple[str, ...] = ("joint", "tcp_delta")
TCP_DELTA_CHANNELS: tuple[int, ...] = tuple(i * (ARM_DOF + 1) + k for i in range(len(SIDES)) for k in range(3))
"""The channels of the J = 14 layout that carry the tool-tip deltas in `tcp_delta` (dx, dy, dz per side)."""
IK_ITERATIONS = 8  # per control step, warm-started: consecutive targets a few mm apart converge in 1-3


def check_action_space(space: str, what: str = "action space") -> str:
    """`space` if it is one of `ACTION_SPACES`, else ConfigError (one line)."""
    if space not in ACTION_SPACES:
        raise ConfigError(f"{what}: expected one of {'|'.join(ACTION_SPACES)}, got {space!r}")
    return space


def require_same_space(policy: object, env_space: str, name: str) -> None:
    """ConfigError (one line) unless `policy` acts in `env_space` (policies without `.action_space` act in joint)."""
    space = getattr(policy, "action_space", "joint")
    if space != env_space:
        raise ConfigError(f"policy {name} acts in the {space!r} action space, but the env runs {env_space!r} "
                          f"(--action-space must match the policy's)")


def _arm(side: str) -> slice:
    i = SIDES.index(side)
    return slice(i * (ARM_DOF + 1), i * (ARM_DOF + 1) + ARM_DOF)


def _grip(side: str) -> int:
    return SIDES.index(side) * (ARM_DOF + 1) + ARM_DOF


def _tcp(side: str) -> slice:
    i = SIDES.index(side) * (ARM_DOF + 1)
    return slice(i, i + 3)


class TcpDeltaSolver:
    """The env's side of `tcp_delta`: an action and the measured joint state -> J-dim joint-position targets."""

    def __init__(self, kinematics: ArmKinematics):
        self.kin = kinematics
        self.rot: dict[str, np.ndarray] = {}
        self.q: dict[str, np.ndarray] = {}

    def reset(self, q_true: np.ndarray) -> None:
        """Hold each tool's orientation at reset; warm-start IK from the true start pose (float64[J])."""
        for side in SIDES:
            self.q[side] = np.asarray(q_true, np.float64)[_arm(side)].copy()
            _, self.rot[side] = self.kin.fk(side, self.q[side])

    def targets(self, action: np.ndarray, q_measured: np.ndarray) -> np.ndarray:
        """float64[J]: IK of (measured TCP + delta) per arm, the grippers passed through."""
        if not self.q:
            raise RuntimeError("TcpDeltaSolver.targets before reset")
        out = np.asarray(action, np.float64).copy()
        for side in SIDES:
            pos, _ = self.kin.fk(side, np.asarray(q_measured, np.float64)[_arm(side)])
            self.q[side] = self.kin.ik(side, pos + out[_tcp(side)], self.rot[side], self.q[side], iterations=IK_ITERATIONS)
            out[_arm(side)] = self.q[side]
        return out


class TcpCommander:
    """Holds a desired TCP pose per arm and turns it into the J-dim action of `action_space`."""

    def __init__(self, kinematics: ArmKinematics, action_space: str = "joint"):
        self.kin = kinematics
        self.action_space = check_action_space(action_space)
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

    def action(self, observation: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """float32[J] in `action_space`: joint, IK of each desired pose (warm-started); tcp_delta, each
        desired position minus the one measured in `observation` (the desired orientation is the env's to
        hold, see the module docstring). The gripper targets in both."""
        act = np.zeros(NUM_JOINTS)
        for side in SIDES:
            if self.action_space == "joint":
                self.q_target[side] = self.kin.ik(side, self.pos[side], self.rot[side], self.q_target[side],
                                                  iterations=IK_ITERATIONS)
                act[_arm(side)] = self.q_target[side]
            else:
                if observation is None:
                    raise ValueError("TcpCommander.action: tcp_delta needs the observation (its measured TCP)")
                act[_tcp(side)] = self.pos[side] - self.measured_tcp(side, observation)[0]
            act[_grip(side)] = self.gripper[side]
        return act.astype(np.float32)
