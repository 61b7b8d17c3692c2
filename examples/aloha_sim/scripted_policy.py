"""Scripted bimanual demonstrators in end-effector space, the way ACT made its sim demonstrations.

ACT (Zhao et al. 2023, Sec. V) scripted each task as a time-indexed list of waypoints per arm (gripper
position, orientation and opening at given control steps, placed from the objects' start poses) and moved
the mocap bodies along the straight interpolation between consecutive waypoints. The waypoints below are
this example's own plan for gym-aloha's scenes (50 Hz, 400 steps); `generate.py` runs it in the mocap
variant and replays the resulting joint trajectory in the joint-controlled env.

Pure numpy: a waypoint is (step, xyz, quaternion wxyz, gripper in [0 closed, 1 open]).
"""

from __future__ import annotations

import dataclasses

import numpy as np


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The Hamilton product a b of two wxyz quaternions."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def axis_angle(axis: tuple[float, float, float], degrees: float) -> np.ndarray:
    """The wxyz quaternion of a rotation by `degrees` about `axis`."""
    half = np.deg2rad(degrees) / 2
    u = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    return np.concatenate([[np.cos(half)], np.sin(half) * u])


@dataclasses.dataclass(frozen=True)
class Waypoint:
    t: int
    xyz: np.ndarray
    quat: np.ndarray
    gripper: float


def interpolate(plan: list[Waypoint], t: int) -> np.ndarray:
    """float[8] (xyz, wxyz, gripper) at step t: straight-line interpolation between the waypoints around t
    (position and opening linearly, the orientation by normalized linear interpolation)."""
    if t <= plan[0].t:
        a = b = plan[0]
    elif t >= plan[-1].t:
        a = b = plan[-1]
    else:
        i = next(i for i in range(1, len(plan)) if plan[i].t >= t)
        a, b = plan[i - 1], plan[i]
    f = 0.0 if b.t == a.t else (t - a.t) / (b.t - a.t)
    q = (1 - f) * a.quat + f * (b.quat if np.dot(a.quat, b.quat) >= 0 else -b.quat)
    return np.concatenate([(1 - f) * a.xyz + f * b.xyz, q / np.linalg.norm(q), [(1 - f) * a.gripper + f * b.gripper]])


class ScriptedPolicy:
    """`plan(first_observation)` fixes both arms' waypoints; `__call__(t, obs)` -> float[16] mocap action
    (left tool point xyz, wxyz, gripper; right the same) for `AlohaSim(variant="mocap")`; `obs` is the
    observation before step t (insertion re-aims its last waypoints once, when both objects are lifted)."""

    def __init__(self, task: str):
        self.task = task
        self.left: list[Waypoint] = []
        self.right: list[Waypoint] = []

    def plan(self, obs: dict) -> None:
        left0, right0 = np.asarray(obs["mocap_pose_left"]), np.asarray(obs["mocap_pose_right"])
        state = np.asarray(obs["env_state"])
        make = self._insertion if self.task == "insertion" else self._transfer_cube
        self.left, self.right = make(left0, right0, state)

    def __call__(self, t: int, obs: dict | None = None) -> np.ndarray:
        if obs is not None and t == AIM_STEP[self.task]:
            (self._aim_insertion if self.task == "insertion" else self._aim_handover)(obs)
        return np.concatenate([interpolate(self.left, t), interpolate(self.right, t)])

    @staticmethod
    def _transfer_cube(left0, right0, state):
        """The right arm picks the cube from above (tilted 45 degrees), lifts it to a meeting point over the
        table's centre; the left arm, its gripper rolled 90 degrees so that its fingers close vertically,
        takes it from the side; the right arm lets go and backs off."""
        cube = np.array([state[0], state[1], CUBE_HALF])  # resting on the table
        down = quat_mul(axis_angle((0, 1, 0), -45), right0[3:])
        side = quat_mul(axis_angle((1, 0, 0), 90), left0[3:])
        meet = np.array([0.0, 0.5, 0.25])
        W = Waypoint  # noqa: N806
        right = [W(0, right0[:3], right0[3:], 0), W(90, cube + [0, 0, 0.1], down, 1),
                 W(130, cube + [0, 0, 0.01], down, 1), W(165, cube + [0, 0, 0.01], down, 0),
                 W(175, cube + [0, 0, 0.02], down, 0), W(220, meet, down, 0), W(315, meet, down, 0),
                 W(335, meet, down, 1), W(370, meet + [0.1, 0, 0.05], down, 1), W(400, meet + [0.1, 0, 0.05], down, 1)]
        left = [W(0, left0[:3], left0[3:], 0), W(120, meet + [-0.15, 0, 0], side, 1),
                W(AIM_STEP["transfer_cube"], meet + [-0.15, 0, 0], side, 1)]  # the rest: _aim_handover
        return left, right

    def _aim_handover(self, obs: dict) -> None:
        """Where the right fingers hold the cube is only known once it is up: the left tool point goes to
        the cube's centre as it is now, closes, and pulls the cube away once the right has let go."""
        cube = np.asarray(obs["env_state"])[:3]
        q, t0 = self.left[-1].quat, AIM_STEP["transfer_cube"]
        W = Waypoint  # noqa: N806
        self.left = [w for w in self.left if w.t <= t0] + [
            W(t0 + 20, cube + [-0.08, 0, 0], q, 1), W(t0 + 50, cube + [-0.005, 0, 0], q, 1),
            W(t0 + 80, cube + [-0.005, 0, 0], q, 0), W(340, cube + [-0.005, 0, 0], q, 0),
            W(380, cube + [-0.1, 0, 0], q, 0), W(400, cube + [-0.1, 0, 0], q, 0)]

    @staticmethod
    def _insertion(left0, right0, state):
        """Each arm grasps its object from straight above (the right the peg, the left the socket), lifts it to a
        meeting point; once both are up (`_aim_insertion`) the peg is aimed at the socket's axis and both
        move together along x until the peg enters the socket and touches its pin."""
        peg, socket = np.array([*state[0:2], PEG_GRASP_Z]), np.array([*state[7:9], SOCKET_GRASP_Z])
        right_q = quat_mul(axis_angle((0, 1, 0), -INSERT_TILT), right0[3:])
        left_q = quat_mul(axis_angle((0, 1, 0), INSERT_TILT), left0[3:])
        meet = np.array([0.0, 0.5, 0.15])
        W = Waypoint  # noqa: N806
        right = [W(0, right0[:3], right0[3:], 0), W(100, peg + [0, 0, 0.08], right_q, 1),
                 W(140, peg, right_q, 1), W(175, peg, right_q, 0),
                 W(230, meet + [0.15, 0, 0], right_q, 0), W(AIM_STEP["insertion"], meet + [0.15, 0, 0], right_q, 0),
                 W(400, meet + [0.15, 0, 0], right_q, 0)]
        left = [W(0, left0[:3], left0[3:], 0), W(100, socket + [0, 0, 0.08], left_q, 1),
                W(140, socket, left_q, 1), W(175, socket, left_q, 0),
                W(230, meet + [-0.05, 0, 0], left_q, 0), W(AIM_STEP["insertion"], meet + [-0.05, 0, 0], left_q, 0),
                W(400, meet + [-0.05, 0, 0], left_q, 0)]
        return left, right

    def _aim_insertion(self, obs: dict) -> None:
        """The grasps leave each object somewhere (and somewhat tilted) in its fingers: from the objects'
        poses now, the right tool point is placed so that the peg's tip runs along the socket's axis, from
        4 cm outside the socket's mouth to 1 cm past the end of its pin (the peg touches the pin there)."""
        state = np.asarray(obs["env_state"])
        peg_c, peg_q, sock_c, sock_q = state[0:3], state[3:7], state[7:10], state[10:14]
        target_r, tool_l = np.asarray(obs["mocap_pose_right"])[:3], np.asarray(obs["mocap_pose_left"])[:3]
        tool_r = np.asarray(obs["tool_right"])  # the actual right tool point: the target minus the weld's sag
        tip_held = peg_c + rotate(peg_q, [-PEG_HALF, 0, 0]) - tool_r  # the peg's inner tip from the right tool point
        sag = target_r - tool_r
        axis = rotate(sock_q, [1, 0, 0])  # the socket's axis (its mouth faces +x, towards the peg)

        def tip_at(d: float) -> np.ndarray:  # the tool point that puts the tip d along the axis from the socket centre
            return sock_c + d * axis - tip_held + sag

        q, t0 = self.right[-1].quat, AIM_STEP["insertion"]
        W = Waypoint  # noqa: N806
        self.right = [w for w in self.right if w.t <= t0] + [
            W(t0 + 40, tip_at(SOCKET_HALF + 0.04), q, 0), W(t0 + 100, tip_at(PIN_HALF - PUSH_PAST), q, 0),
            W(400, tip_at(PIN_HALF - PUSH_PAST), q, 0)]
        self.left = [w for w in self.left if w.t <= t0] + [W(400, tool_l, self.left[-1].quat, 0)]


def rotate(q: np.ndarray, v) -> np.ndarray:
    """The vector v turned by the wxyz quaternion q."""
    qv = quat_mul(quat_mul(np.asarray(q, np.float64), np.concatenate([[0.0], v])), np.asarray(q) * [1, -1, -1, -1])
    return qv[1:] / np.dot(q, q)


CUBE_HALF = 0.02  # the cube's half size: its centre height at rest
INSERT_TILT = 89  # degrees down from horizontal for the insertion grasps: from straight above, the fingers
# straddle the peg's full height (60 degrees, ACT's angle, held the 2 cm peg by its top edge: it slipped out)
PEG_GRASP_Z, SOCKET_GRASP_Z = 0.015, 0.03  # tool point heights of the grasps (deep, fingertips clear of the table)
PEG_HALF, PIN_HALF, SOCKET_HALF = 0.06, 0.04, 0.06  # half lengths along x: peg, the socket's pin, socket
PUSH_PAST = 0.01  # how far past the pin's end the plan pushes the peg's tip (m)
AIM_STEP = {"insertion": 260, "transfer_cube": 230}  # the step whose observation re-aims the plan
