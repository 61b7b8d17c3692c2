"""The ALOHA sim tasks of gym-aloha as dm_control environments, with the sensors this example adds.

Two variants per task, both built from the MJCF models gym-aloha ships (`gym_aloha/assets`):

    joint   `bimanual_viperx_{task}.xml`: 14 joint-position targets per step (per arm 6 joint angles and a
            gripper in [0 closed, 1 open]), gym-aloha's own task classes (`gym_aloha.tasks.sim`), so the
            actions, the physics and the reward (4 = success) are gym-aloha's;
    mocap   `bimanual_viperx_end_effector_{task}.xml`: the grippers welded to two mocap bodies, driven by
            an end-effector pose per arm (`gym_aloha.tasks.sim_end_effector`; gym-aloha's gym wrapper
            refuses this variant, so it is built here). The scripted demonstrator runs in it.

What this module adds to gym-aloha's scene:

  - a force and a torque sensor at a site on each `gripper_link` (the gripper's mount on the wrist):
    `ft` = [left force xyz, left torque xyz, right force xyz, right torque xyz], 12 channels, in the
    site's frame (MuJoCo's convention: the force the child subtree exerts through the mount);
  - `effort` = the actuator forces of the 14 commanded joints (per arm the 6 arm joints and the left
    finger, which carries the gripper command; its mirror finger is the 16th actuator), 14 channels;
  - the `left_wrist` and `right_wrist` cameras, which the scene has but gym-aloha does not return.

Sites and sensors are passive: the physics is gym-aloha's bit for bit (bench_env.py checks it against
`gym.make("gym_aloha/...")`). Rendering: the scene's shadow map (4096 px, 4x multisampling) renders the
top camera at ~7 frames/s on a 2-core CPU; `shadows=False` (the default) turns shadows off, ~45 frames/s
at 480x640, the look of the images otherwise unchanged.

Episode starts are gym-aloha's: `gym_aloha.utils.sample_box_pose(seed)` / `sample_insertion_pose(seed)`,
the poses `gym.make(...).reset(seed=seed)` draws.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from dm_control import mujoco as dm_mujoco  # noqa: E402
from dm_control.rl import control  # noqa: E402
from dm_control.suite import base  # noqa: E402
from gym_aloha import constants as C  # noqa: E402
from gym_aloha.tasks import sim, sim_end_effector  # noqa: E402
from gym_aloha.utils import sample_box_pose, sample_insertion_pose  # noqa: E402

TASKS = ("insertion", "transfer_cube")
CAMERAS = ("top", "left_wrist", "right_wrist")
ARMS = ("left", "right")
EFFORT_ACTUATORS = (0, 1, 2, 3, 4, 5, 6, 8, 9, 10, 11, 12, 13, 14)  # per arm 6 joints + left finger
MAX_REWARD = 4
TCP_OFFSET = 0.11  # m from gripper_link along the gripper to the tool point between the finger pads
MOCAP_START: dict[str, np.ndarray] = {}  # mocap body -> the tool point at START_ARM_POSE (set by _model_path)
WELD_SOLREF = (0.01, 1.0)  # mocap welds stiffer than the model's (solimp .25 .25): the gripper tracks its target
WELD_SOLIMP = (0.9, 0.95, 0.001, 0.5, 2.0)
EPISODE_STEPS = 400  # ACT's and LeRobot's episode length (gym-aloha registers 300)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    task: str
    variant: str = "joint"  # "joint" or "mocap"
    image_size: tuple[int, int] | None = (480, 640)  # (H, W) of every camera; None: no rendering
    cameras: tuple[str, ...] = CAMERAS
    shadows: bool = False


def object_pose(task: str, seed: int) -> np.ndarray:
    """float[7] (cube) or float[14] (peg, socket): the object poses gym-aloha's reset(seed) draws."""
    if task == "transfer_cube":
        return np.asarray(sample_box_pose(seed), np.float64)
    return np.concatenate(sample_insertion_pose(seed)).astype(np.float64)


def _model_path(cfg: EnvConfig) -> str:
    """A compiled model (.mjb) of the task's MJCF with the F/T sites and sensors added (cached per config)."""
    name = f"bimanual_viperx_{'end_effector_' if cfg.variant == 'mocap' else ''}{cfg.task}.xml"
    spec = mujoco.MjSpec.from_file(str(C.ASSETS_DIR / name))
    for arm in ARMS:
        site = f"{arm}_gripper_mount"
        spec.body(f"vx300s_{arm}/gripper_link").add_site(name=site, pos=[0, 0, 0], size=[0.005, 0.005, 0.005],
                                                        rgba=[0, 0, 0, 0])
        for kind, t in (("force", mujoco.mjtSensor.mjSENS_FORCE), ("torque", mujoco.mjtSensor.mjSENS_TORQUE)):
            spec.add_sensor(name=f"{arm}_gripper_{kind}", type=t, objtype=mujoco.mjtObj.mjOBJ_SITE, objname=site)
    welds = [eq for eq in spec.equalities if eq.type == mujoco.mjtEq.mjEQ_WELD]
    if welds:  # the mocap variant: each gripper_link held AT its mocap body, turned by its start orientation
        rest = spec.compile()
        data = mujoco.MjData(rest)
        data.qpos[:16] = C.START_ARM_POSE
        mujoco.mj_kinematics(rest, data)
        for eq in welds:
            # MuJoCo >= 2.3 takes an unset relpose from qpos0 (the zero-joint pose), which leaves the gripper
            # ~10 cm and 180 degrees (right arm) off its target. Here the mocap body is the tool point between
            # the fingers (TCP_OFFSET ahead of gripper_link) and mocap pose (xyz, q) puts the tool point at xyz
            # with the gripper turned q * q_start (q_start its orientation at START_ARM_POSE).
            body = rest.body(eq.name2).id
            axis = data.xmat[body].reshape(3, 3)[:, 0]  # the gripper's pointing direction at the start
            d = np.array(eq.data)
            d[3:6] = -TCP_OFFSET * axis
            d[6:10] = data.xquat[body]
            MOCAP_START[eq.name1] = data.xpos[body] + TCP_OFFSET * axis
            eq.data = d
            eq.solref, eq.solimp = WELD_SOLREF, WELD_SOLIMP
    if not cfg.shadows:
        spec.visual.quality.shadowsize = 0
        spec.visual.quality.offsamples = 0
        for light in spec.lights:
            light.castshadow = False
    model = spec.compile()
    path = os.path.join(tempfile.gettempdir(), f"aloha_sim_{os.getpid()}_{cfg.variant}_{cfg.task}_{int(cfg.shadows)}.mjb")
    mujoco.mj_saveModel(model, path, None)  # dm_control's Physics loads a compiled model from a file
    return path


def _sensors(physics: Any) -> dict[str, np.ndarray]:
    ft = np.concatenate([physics.named.data.sensordata[f"{arm}_gripper_{k}"] for arm in ARMS for k in ("force", "torque")])
    effort = physics.data.actuator_force[list(EFFORT_ACTUATORS)] if physics.model.nu == 16 else np.zeros(14)
    return {"ft": ft.astype(np.float32), "effort": np.asarray(effort, np.float32)}


def _images(physics: Any, cfg: EnvConfig) -> dict[str, np.ndarray]:
    if cfg.image_size is None:
        return {}
    h, w = cfg.image_size
    return {cam: physics.render(height=h, width=w, camera_id=cam) for cam in cfg.cameras}


def _task_mixin(base_cls: type, cfg: EnvConfig, mocap: bool) -> type:
    """gym-aloha's task class with a seeded start (no global pose) and this module's observation."""

    class Task(base_cls):
        pose: np.ndarray | None = None

        def initialize_episode(self, physics):
            if mocap:
                self.initialize_robots(physics)
                physics.data.mocap_pos[0] = MOCAP_START["mocap_left"]
                physics.data.mocap_pos[1] = MOCAP_START["mocap_right"]
            else:
                physics.named.data.qpos[:16] = C.START_ARM_POSE
                np.copyto(physics.data.ctrl, C.START_ARM_POSE)
            physics.data.qpos[16:16 + len(self.pose)] = self.pose
            base.Task.initialize_episode(self, physics)

        def get_observation(self, physics):
            obs = {"qpos": self.get_qpos(physics), "qvel": self.get_qvel(physics),
                   "env_state": physics.data.qpos[16:].copy(), **_sensors(physics), "images": _images(physics, cfg)}
            if mocap:
                obs["mocap_pose_left"] = np.concatenate([physics.data.mocap_pos[0], physics.data.mocap_quat[0]])
                obs["mocap_pose_right"] = np.concatenate([physics.data.mocap_pos[1], physics.data.mocap_quat[1]])
                obs["gripper_ctrl"] = physics.data.ctrl.copy()
                for arm in ARMS:  # where the tool point really is (the weld is soft: it sags under load)
                    link = f"vx300s_{arm}/gripper_link"
                    frame = physics.named.data.xmat[link].reshape(3, 3)
                    obs[f"tool_{arm}"] = physics.named.data.xpos[link] + TCP_OFFSET * frame[:, 0]
            return obs

    return Task


class AlohaSim:
    """One task's environment: `reset(seed)` -> observation, `step(action)` -> (observation, reward)."""

    def __init__(self, cfg: EnvConfig):
        if cfg.task not in TASKS:
            raise ValueError(f"unknown task {cfg.task!r}; expected one of {list(TASKS)}")
        self.cfg = cfg
        mocap = cfg.variant == "mocap"
        if mocap:
            cls = {"insertion": sim_end_effector.InsertionEndEffectorTask,
                   "transfer_cube": sim_end_effector.TransferCubeEndEffectorTask}[cfg.task]
        else:
            cls = {"insertion": sim.InsertionTask, "transfer_cube": sim.TransferCubeTask}[cfg.task]
        self.task = _task_mixin(cls, cfg, mocap)()
        self.physics = dm_mujoco.Physics.from_binary_path(_model_path(cfg))
        self.env = control.Environment(self.physics, self.task, time_limit=float("inf"), control_timestep=C.DT,
                                       n_sub_steps=None, flat_observation=False)

    def reset(self, seed: int | None = None, pose: np.ndarray | None = None) -> dict[str, Any]:
        """A new episode at gym-aloha's start for `seed` (or the given object pose)."""
        self.task.pose = np.asarray(pose if pose is not None else object_pose(self.cfg.task, seed), np.float64)
        return self.env.reset().observation

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float]:
        ts = self.env.step(np.asarray(action, np.float64))
        return ts.observation, float(ts.reward)
