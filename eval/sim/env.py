"""The simulation environment: `reset(seed)` / `step(action)` at 30 Hz.

Observation (a dict, pi0.5 camera names; J = 14, see `robot.py` for the channel layout):
    base_0_rgb          uint8[P, P, 3]   head camera            (absent when `SimConfig.render` is False)
    left_wrist_0_rgb    uint8[P, P, 3]   left wrist camera      (absent when `SimConfig.render` is False)
    right_wrist_0_rgb   uint8[P, P, 3]   right wrist camera     (absent when `SimConfig.render` is False)
    ft                  float32[12]      both wrist wrenches, sensor frames, with bias and noise
    joint_state         float32[J]       arm joint angles (rad) and gripper openings (m), with noise
    joint_effort        float32[J]       actuator efforts (N m; grippers N), gravity load included, with noise

Action (float32[J], the same layout as `joint_state`), in `SimConfig.action_space`:
    joint       absolute joint-position targets for the joint-space impedance controller and
                gripper-opening targets, clipped to the joint ranges.
    tcp_delta   per arm, the tool tip's target position relative to its measured position (metres, world
                frame; channels 0..2 of each arm, 3..5 padding) and the gripper target; solved to joint
                targets by IK at every step (`psr_eval.sim.cartesian`, which defines the layout exactly).
A force is applied by commanding a target beyond the contact (force ~ stiffness x offset), which is why
the effort channels carry what the policy commanded, not only what the wrist felt.

Episode end: `terminated` when the task succeeds or fails irrecoverably (e.g. a force-limit
violation), `truncated` at the task's step limit. `reward` is 1.0 on the step that succeeds, else 0.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any

import mujoco
import numpy as np
from psr_eval.sim.cartesian import TcpDeltaSolver, check_action_space
from psr_eval.sim.kinematics import ArmKinematics
from psr_eval.sim.robot import ARM_DOF, ARM_JOINTS, CAMERAS, NUM_JOINTS, SIDES, RobotConfig, joint_names
from psr_eval.sim.scene import SUBSTEPS, build_model
from psr_eval.sim.sensors import NoisySensors, SensorNoise
from psr_eval.sim.tasks import Task, check_task_version, get_task
from psr_eval.sim.tasks.base import TOOL_DOWN

from openpi_bridge.errors import ConfigError

# IK seed for the initial pose: elbow up, forearm down, tool down (a solution near the work area).
_IK_SEED = np.array([0.0, -0.7, 1.8, 0.5, 0.0, 0.0])
# Physics steps (1/600 s each) that settle the closed grip at reset: the finger-pad contacts sink
# ~30 um into the handle under the ~18 N grip, which takes ~40 steps; 120 leaves the fingers still.
_GRIP_SETTLE_STEPS = 120


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Environment options."""

    image_size: int = 128  # P: square camera images, pixels
    render: bool = True  # False skips the cameras (scripted policies and fast evaluation don't look)
    noise: SensorNoise = SensorNoise()
    robot: RobotConfig = RobotConfig()
    max_steps: int | None = None  # None: the task's own limit
    initial_joint_noise: float = 0.01  # rad, uniform, on top of the task's randomized start pose
    action_space: str = "joint"  # "joint" | "tcp_delta" (see the module docstring)
    task_version: int = 2  # the task designs (`psr_eval.sim.tasks.TASK_VERSIONS`; docs/sim_tasks.md)

    def __post_init__(self):
        if not 16 <= self.image_size <= 1024:
            raise ConfigError(f"SimConfig.image_size: expected 16..1024 pixels, got {self.image_size}")
        check_action_space(self.action_space, "SimConfig.action_space")
        check_task_version(self.task_version, "SimConfig.task_version")


@dataclasses.dataclass(frozen=True)
class EpisodeInfo:
    """What a policy may be told at the start of an episode (never the hidden task parameters)."""

    task: str
    seed: int
    instruction: str
    perception: Any  # the task's camera-level estimate (see each task's `perceive`)


@dataclasses.dataclass(frozen=True)
class StepResult:
    observation: dict[str, np.ndarray]
    reward: float
    terminated: bool
    truncated: bool
    info: dict[str, Any]


class SimEnv:
    """One task's scene with its own `MjModel`, `MjData` and (optionally) an offscreen renderer."""

    def __init__(self, task: str | Task, config: SimConfig = SimConfig()):
        self.task = get_task(task, config.task_version) if isinstance(task, str) else task
        if self.task.version != config.task_version:
            raise ConfigError(f"task {self.task.name!r} is of version {self.task.version}, the config says "
                              f"task_version={config.task_version}")
        self.config = config
        self.model = build_model(config.robot, self.task.scene(), offscreen_size=max(640, config.image_size))
        self.data = mujoco.MjData(self.model)
        self.kinematics = ArmKinematics(self.model)
        self.action_space = config.action_space
        self._tcp_delta = TcpDeltaSolver(self.kinematics) if config.action_space == "tcp_delta" else None
        self._measured_q: np.ndarray | None = None  # joint_state of the last observation returned (tcp_delta's reference)
        self.joint_names = joint_names()
        self.action_dim = NUM_JOINTS
        self.max_steps = config.max_steps or self.task.max_steps
        m = self.model
        qadr, dadr = [], []
        for side in SIDES:
            for j in (*ARM_JOINTS, "finger_a"):
                jid = m.joint(f"{side}_{j}").id
                qadr.append(m.jnt_qposadr[jid])
                dadr.append(m.jnt_dofadr[jid])
        self._qadr, self._dadr = np.array(qadr), np.array(dadr)
        self._finger_b = np.array([m.jnt_qposadr[m.joint(f"{s}_finger_b").id] for s in SIDES])
        finger_q = [m.jnt_qposadr[m.joint(f"{s}_finger_{f}").id] for s in SIDES for f in ("a", "b")]
        finger_v = [m.jnt_dofadr[m.joint(f"{s}_finger_{f}").id] for s in SIDES for f in ("a", "b")]
        self._still_q = np.setdiff1d(np.arange(m.nq), finger_q)  # everything but the fingers
        self._still_v = np.setdiff1d(np.arange(m.nv), finger_v)
        self._ft = np.concatenate(
            [np.arange(m.sensor(f"{s}_{k}").adr[0], m.sensor(f"{s}_{k}").adr[0] + 3) for s in SIDES for k in ("force", "torque")]
        )
        self._ctrl_range = m.actuator_ctrlrange.copy()
        if m.nu != NUM_JOINTS:
            raise AssertionError(f"model has {m.nu} actuators, expected {NUM_JOINTS}")
        self._renderer = mujoco.Renderer(m, config.image_size, config.image_size) if config.render else None
        self._sensors: NoisySensors | None = None
        self._monitor = None
        self._filtered: dict[str, np.ndarray] | None = None
        self.episode: EpisodeInfo | None = None
        self.params: Any = None
        self.steps = 0

    # -- episode -------------------------------------------------------------------------------
    def reset(self, seed: int, params: Any = None) -> dict[str, np.ndarray]:
        """Start the episode of `seed` (its task parameters, start pose and sensor noise all follow
        from the seed); `params` overrides the sampled task parameters (for constructed cases)."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        self.params = self.task.sample(seed) if params is None else params
        self.task.apply(m, d, self.params)
        rng_init = np.random.default_rng([seed, 1])
        self._sensors = NoisySensors(self.config.noise, np.random.default_rng([seed, 2]))
        perception = self.task.perceive(self.params, np.random.default_rng([seed, 3]))
        tools = self.task.scene().tools
        starts = self.task.initial_tcp(self.params, rng_init)
        for i, side in enumerate(SIDES):
            q = self.kinematics.ik(side, starts[side], TOOL_DOWN, _IK_SEED, iterations=100)
            q = q + rng_init.uniform(-1, 1, ARM_DOF) * self.config.initial_joint_noise
            tool = tools.get(side)
            grip = tool.handle_half_width if tool is not None else 0.0
            arm = slice(i * (ARM_DOF + 1), i * (ARM_DOF + 1) + ARM_DOF)
            d.qpos[self._qadr[arm]] = q
            d.qpos[self._qadr[arm.stop]] = grip
            d.qpos[self._finger_b[i]] = grip
            d.ctrl[arm] = q
            d.ctrl[arm.stop] = 0.0  # grippers hold their tools closed
        self._settle_grip()
        mujoco.mj_forward(m, d)
        if self._tcp_delta is not None:
            self._tcp_delta.reset(d.qpos[self._qadr])
        self._monitor = self.task.monitor(m, self.params)
        self._filtered = None
        self.steps = 0
        self.episode = EpisodeInfo(self.task.name, int(seed), self.task.instruction(self.params), perception)
        return self._observe()

    def copy_state_from(self, other: SimEnv) -> None:
        """Make this env's episode an exact copy of `other`'s, as it stands now (same task and config): the
        physics state, the sensor-noise streams, the task monitor, the tcp_delta reference. Stepping both
        with the same actions then gives identical observations, so a copy can look ahead (e.g. roll a
        policy forward) without touching `other`'s episode."""
        if other.episode is None:
            raise RuntimeError("SimEnv.copy_state_from: the source env has no episode (reset it first)")
        if (other.task.name, other.config) != (self.task.name, self.config):
            raise ValueError("SimEnv.copy_state_from: the source env has another task or config")
        self.reset(other.episode.seed, other.params)  # the episode's model changes (object poses, friction)
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(other.model, spec))
        mujoco.mj_getState(other.model, other.data, state, spec)
        mujoco.mj_setState(self.model, self.data, state, spec)
        mujoco.mj_forward(self.model, self.data)
        for key in ("_sensors", "_monitor", "_filtered", "_measured_q", "_tcp_delta", "steps"):
            value = getattr(other, key)
            # the tcp_delta solver shares the kinematics object: copy its state, keep this env's kinematics
            memo = {id(other.kinematics): self.kinematics}
            setattr(self, key, copy.deepcopy(value, memo))

    def _settle_grip(self) -> None:
        """Let the fingers come to rest on the handles with everything else held still.

        The grip starts with the pads just touching the handle (opening = `handle_half_width`) and the
        gripper commanded closed, which is not an equilibrium: the pads must sink into the handle until
        the contact force balances the actuator. Settling here, with the arms, tools and task objects
        pinned at their start state, makes step 0 read the same steady grip (opening and effort) as
        every later step instead of a reset transient. The clock restarts at 0 afterwards.
        """
        m, d = self.model, self.data
        q0 = d.qpos[self._still_q].copy()
        for _ in range(_GRIP_SETTLE_STEPS):
            mujoco.mj_step(m, d)
            d.qpos[self._still_q] = q0
            d.qvel[self._still_v] = 0.0
        d.time = 0.0

    def step(self, action: np.ndarray) -> StepResult:
        if self._monitor is None:
            raise RuntimeError("SimEnv.step called before reset(seed)")
        action = np.asarray(action)
        if action.shape != (NUM_JOINTS,):
            raise ValueError(f"action: expected shape ({NUM_JOINTS},) ({', '.join(self.joint_names)}), got {action.shape}")
        if not np.all(np.isfinite(action)):
            bad = [self.joint_names[i] for i in np.flatnonzero(~np.isfinite(action))]
            raise ValueError(f"action: non-finite values in channels {bad}")
        m, d = self.model, self.data
        if self._tcp_delta is not None:  # relative to the TCP in the reading the policy was given
            action = self._tcp_delta.targets(action, self._measured_q)
        d.ctrl[:] = np.clip(action, self._ctrl_range[:, 0], self._ctrl_range[:, 1])
        ft_sum = np.zeros(len(self._ft))
        effort_sum = np.zeros(len(self._dadr))
        for _ in range(SUBSTEPS):
            mujoco.mj_step(m, d)
            self._monitor.update(m, d)
            ft_sum += d.sensordata[self._ft]
            effort_sum += d.qfrc_actuator[self._dadr]
        self._filtered = {"ft": ft_sum / SUBSTEPS, "joint_effort": effort_sum / SUBSTEPS}
        status = self._monitor.end_control_step(m, d)
        self.steps += 1
        terminated = status.success or status.failure is not None
        truncated = not terminated and self.steps >= self.max_steps
        info = {"success": status.success, "failure": status.failure, "step": self.steps, **status.metrics}
        return StepResult(self._observe(), 1.0 if status.success else 0.0, terminated, truncated, info)

    # -- readings ------------------------------------------------------------------------------
    def true_readings(self) -> dict[str, np.ndarray]:
        """Noise-free F/T, joint state and effort (float64), for tests and diagnostics.

        F/T and effort are the means over the last control period's physics substeps (a box
        anti-aliasing filter, as a kHz sensor logged at 30 Hz would be): instantaneous values at the end
        of a step alias the kHz chatter of stiff contacts. Joint state is the end-of-step value.
        """
        d = self.data
        if self._filtered is None:  # right after reset: nothing to average yet
            self._filtered = {"ft": d.sensordata[self._ft].copy(), "joint_effort": d.qfrc_actuator[self._dadr].copy()}
        return {
            "ft": self._filtered["ft"].copy(),
            "joint_state": d.qpos[self._qadr].copy(),
            "joint_effort": self._filtered["joint_effort"].copy(),
        }

    def _observe(self) -> dict[str, np.ndarray]:
        """The observation reset/step return; its joint_state is the next tcp_delta step's reference."""
        obs = self.observation()
        self._measured_q = obs["joint_state"].astype(np.float64)
        return obs

    def observation(self) -> dict[str, np.ndarray]:
        assert self._sensors is not None
        true = self.true_readings()
        obs = {cam: self.render(cam) for cam in CAMERAS} if self._renderer is not None else {}
        obs["ft"] = self._sensors.ft(true["ft"])
        obs["joint_state"] = self._sensors.joint_state(true["joint_state"])
        obs["joint_effort"] = self._sensors.effort(true["joint_effort"])
        return obs

    def render(self, camera: str) -> np.ndarray:
        """uint8[P, P, 3] image of one camera (`CAMERAS`)."""
        if self._renderer is None:
            raise RuntimeError("rendering is off (SimConfig.render=False)")
        if camera not in CAMERAS:
            raise KeyError(f"camera {camera!r}: expected one of {CAMERAS}")
        self._renderer.update_scene(self.data, camera=camera)
        return self._renderer.render().copy()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def __enter__(self) -> SimEnv:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
