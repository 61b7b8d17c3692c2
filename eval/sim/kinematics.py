"""Forward and inverse kinematics of one arm's tool-centre point (TCP), on a scratch `MjData`.

Used by the scripted policies (and available to any user policy) to turn a desired TCP pose into the
joint-position targets the `joint` action space takes, and by the env itself to solve `tcp_delta` actions
(`psr_eval.sim.cartesian.TcpDeltaSolver`). Only the arm's own joints are touched; the scratch
data never feeds back into the simulation.

IK is damped least squares (Levenberg-Marquardt) on the 6-D pose error
    e = [p* - p ; 1/2 sum_i r_i x r*_i]   (position, small-angle orientation error from the columns
                                            r_i of the current and desired rotation matrices)
    dq = J^T (J J^T + lambda^2 I)^-1 W e, clipped to the joint range,
warm-started from the previous solution, so consecutive control steps converge in 1-3 iterations.
"""

from __future__ import annotations

import mujoco
import numpy as np
from psr_eval.sim.robot import ARM_JOINTS, SIDES


class ArmKinematics:
    """FK/IK for the TCP sites `{side}_tcp` of a compiled model."""

    def __init__(self, model: mujoco.MjModel):
        self.model = model
        self.data = mujoco.MjData(model)
        self._qadr: dict[str, np.ndarray] = {}
        self._dadr: dict[str, np.ndarray] = {}
        self._range: dict[str, np.ndarray] = {}
        self._site: dict[str, int] = {}
        for side in SIDES:
            jids = [model.joint(f"{side}_{j}").id for j in ARM_JOINTS]
            self._qadr[side] = np.array([model.jnt_qposadr[j] for j in jids])
            self._dadr[side] = np.array([model.jnt_dofadr[j] for j in jids])
            self._range[side] = np.array([model.jnt_range[j] for j in jids])
            self._site[side] = model.site(f"{side}_tcp").id
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))

    def joint_range(self, side: str) -> np.ndarray:
        """float64[6, 2] lower/upper limits of the arm's joints."""
        return self._range[side].copy()

    def fk(self, side: str, q_arm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position float64[3] and rotation float64[3, 3] (world frame) for arm joints q_arm[6]."""
        self.data.qpos[self._qadr[side]] = q_arm
        mujoco.mj_kinematics(self.model, self.data)
        sid = self._site[side]
        return self.data.site_xpos[sid].copy(), self.data.site_xmat[sid].reshape(3, 3).copy()

    def jacobian(self, side: str, q_arm: np.ndarray) -> np.ndarray:
        """float64[6, 6]: d[p; omega]/dq of the TCP with respect to the arm's joints."""
        self.data.qpos[self._qadr[side]] = q_arm
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self._site[side])
        cols = self._dadr[side]
        return np.concatenate([self._jacp[:, cols], self._jacr[:, cols]], axis=0)

    def ik(
        self,
        side: str,
        pos: np.ndarray,
        rot: np.ndarray,
        q_init: np.ndarray,
        *,
        iterations: int = 30,
        tol: float = 1e-5,
        damping: float = 1e-3,
        rot_weight: float = 0.3,
        max_step: float = 0.2,
    ) -> np.ndarray:
        """Arm joints float64[6] that put the TCP at (pos, rot), starting from q_init[6].

        `rot_weight` trades orientation error (rad) against position error (m) in the least squares.
        Returns the best iterate; it does not raise when the pose is out of reach (the caller decides).
        """
        pos = np.asarray(pos, dtype=np.float64)
        rot = np.asarray(rot, dtype=np.float64)
        if pos.shape != (3,) or rot.shape != (3, 3):
            raise ValueError(f"ik target: expected pos (3,) and rot (3, 3), got {pos.shape} and {rot.shape}")
        q = np.clip(np.asarray(q_init, dtype=np.float64).copy(), self._range[side][:, 0], self._range[side][:, 1])
        w = np.array([1.0, 1.0, 1.0, rot_weight, rot_weight, rot_weight])
        for _ in range(iterations):
            p, r = self.fk(side, q)
            err = np.concatenate([pos - p, 0.5 * np.cross(r.T, rot.T).sum(axis=0)])
            if np.linalg.norm(err[:3]) < tol and np.linalg.norm(err[3:]) < 10 * tol:
                break
            jac = self.jacobian(side, q) * w[:, None]
            jjt = jac @ jac.T + damping**2 * np.eye(6)
            dq = jac.T @ np.linalg.solve(jjt, err * w)
            step = np.abs(dq).max()
            if step > max_step:  # a trust region keeps far targets from flinging the arm into its limits
                dq *= max_step / step
            q = np.clip(q + dq, self._range[side][:, 0], self._range[side][:, 1])
        return q
