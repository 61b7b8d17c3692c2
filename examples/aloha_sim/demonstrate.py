"""One scripted demonstration, as ACT recorded its sim data: the waypoint plan in the mocap env, its joint
trajectory replayed in the joint-controlled env, kept only if the replay reaches gym-aloha's reward 4.

The action of step t is the joint configuration the mocap run reached at the end of its step t (arm joints)
with the gripper command of step t (normalized, [0 closed, 1 open]), so the joint-space replay tracks the
scripted motion; the recorded observation of step t is the replay's state before that action.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from aloha_env import EPISODE_STEPS, MAX_REWARD, AlohaSim, EnvConfig, object_pose
from dm_control.rl.control import PhysicsError
from gym_aloha.constants import normalize_puppet_gripper_position
from scripted_policy import ScriptedPolicy


@dataclasses.dataclass
class Demo:
    seed: int
    actions: np.ndarray  # float32[T, 14] joint targets
    mocap_reward: float  # the mocap run's best reward
    replay_reward: float  # the joint replay's best reward

    @property
    def success(self) -> bool:
        return self.replay_reward >= MAX_REWARD


def scripted_joint_trajectory(mocap: AlohaSim, seed: int, steps: int = EPISODE_STEPS) -> tuple[np.ndarray, float]:
    """float32[steps, 14] joint targets from the scripted mocap run of `seed`, and that run's best reward."""
    obs = mocap.reset(seed)
    policy = ScriptedPolicy(mocap.cfg.task)
    policy.plan(obs)
    actions, best = [], 0.0
    for t in range(steps):
        obs, reward = mocap.step(policy(t, obs))
        best = max(best, reward)
        q = np.array(obs["qpos"], np.float64)
        ctrl = obs["gripper_ctrl"]  # [left, -left, right, -right] finger targets of this step
        q[6], q[13] = normalize_puppet_gripper_position(ctrl[0]), normalize_puppet_gripper_position(ctrl[2])
        actions.append(q)
    return np.asarray(actions, np.float32), best


def replay(joint: AlohaSim, seed: int, actions: np.ndarray, record: bool = False):
    """Replays `actions` from `seed`'s start; returns (best reward, recorded frames or None). A frame is the
    observation before step t's action."""
    obs = joint.reset(pose=object_pose(joint.cfg.task, seed))
    frames, best = [], 0.0
    for a in actions:
        if record:
            frames.append(obs)
        obs, reward = joint.step(a)
        best = max(best, reward)
    return best, (frames if record else None)


def demonstrate(mocap: AlohaSim, joint_blind: AlohaSim, seed: int, steps: int = EPISODE_STEPS) -> Demo:
    """A diverged simulation (MuJoCo's bad-acceleration check, dm_control's PhysicsError) fails the attempt:
    its best reward is reported as -1."""
    try:
        actions, mocap_best = scripted_joint_trajectory(mocap, seed, steps)
    except PhysicsError:
        return Demo(seed=seed, actions=np.zeros((0, 14), np.float32), mocap_reward=-1.0, replay_reward=-1.0)
    try:
        replay_best, _ = replay(joint_blind, seed, actions)
    except PhysicsError:
        replay_best = -1.0
    return Demo(seed=seed, actions=actions, mocap_reward=mocap_best, replay_reward=replay_best)


def make_envs(task: str, image_size=(480, 640)) -> tuple[AlohaSim, AlohaSim, AlohaSim]:
    """(mocap env, joint env without rendering, joint env rendering the three cameras at image_size)."""
    return (AlohaSim(EnvConfig(task, "mocap", image_size=None)), AlohaSim(EnvConfig(task, "joint", image_size=None)),
            AlohaSim(EnvConfig(task, "joint", image_size=image_size)))
