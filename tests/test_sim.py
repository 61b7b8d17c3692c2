"""The simulation suite: scene, sensors, determinism, tasks, scripted expert vs blind policy."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest
from psr_eval.sim.action_noise import ActionNoise
from psr_eval.sim.env import SimConfig, SimEnv
from psr_eval.sim.evaluate import rollout
from psr_eval.sim.experts import make_scripted_policy
from psr_eval.sim.robot import ARM_DOF, CAMERAS, NUM_FT, NUM_JOINTS, joint_names
from psr_eval.sim.sensors import SensorNoise
from psr_eval.sim.tasks import TASK_NAMES, get_task
from psr_eval.sim.tasks.base import TOOL_DOWN, ForceGauge

NO_NOISE = SensorNoise(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def blind_envs():
    """One render-free env per task (scripted policies do not look at images)."""
    envs = {t: SimEnv(t, SimConfig(render=False)) for t in TASK_NAMES}
    yield envs
    for env in envs.values():
        env.close()


def test_registry_has_the_three_tasks_and_suggests_on_a_miss():
    assert TASK_NAMES == ("plug_insertion", "board_wiping", "press_fit_assembly")
    with pytest.raises(ValueError, match="Did you mean 'plug_insertion'"):
        get_task("plug_insertoin")


@pytest.mark.parametrize("task", TASK_NAMES)
def test_scene_loads_with_the_documented_channels(task, blind_envs):
    env = blind_envs[task]
    m = env.model
    assert m.nu == NUM_JOINTS == 14 and env.action_dim == 14
    assert [m.camera(i).name for i in range(m.ncam)] == list(CAMERAS)
    assert m.opt.timestep == pytest.approx(1 / 600)
    assert len(joint_names()) == NUM_JOINTS and joint_names()[ARM_DOF] == "left_gripper"
    # No shadows anywhere (the rendering-speed trap in STACK.md).
    assert not m.light_castshadow.any() and m.vis.quality.shadowsize == 0 and m.vis.quality.offsamples == 0


def test_observation_shapes_dtypes_and_configurable_image_size():
    with SimEnv("plug_insertion", SimConfig(image_size=32)) as env:
        obs = env.reset(0)
        for cam in CAMERAS:
            assert obs[cam].shape == (32, 32, 3) and obs[cam].dtype == np.uint8
            assert obs[cam].std() > 5  # not a blank frame
        assert obs["ft"].shape == (NUM_FT,) and obs["ft"].dtype == np.float32
        assert obs["joint_state"].shape == (NUM_JOINTS,) and obs["joint_state"].dtype == np.float32
        assert obs["joint_effort"].shape == (NUM_JOINTS,) and obs["joint_effort"].dtype == np.float32
        step = env.step(obs["joint_state"])
        assert set(step.observation) == set(obs) and not step.terminated
    with SimEnv("plug_insertion", SimConfig(render=False)) as env:
        assert set(env.reset(0)) == {"ft", "joint_state", "joint_effort"}
    with pytest.raises(ValueError, match="image_size"):
        SimConfig(image_size=8)


def test_bad_actions_are_rejected_by_name(blind_envs):
    env = blind_envs["plug_insertion"]
    fresh = SimEnv("plug_insertion", SimConfig(render=False))
    with pytest.raises(RuntimeError, match="before reset"):
        fresh.step(np.zeros(14))
    obs = env.reset(0)
    with pytest.raises(ValueError, match=r"expected shape \(14,\)"):
        env.step(np.zeros(13))
    bad = obs["joint_state"].copy()
    bad[7] = np.nan
    with pytest.raises(ValueError, match="right_shoulder_yaw"):
        env.step(bad)


def _press_on_socket_frame(env: SimEnv, depth: float) -> tuple[dict, dict, dict]:
    """Hold the plug 2 cm above the socket's flat frame, then command its tip `depth` below the top.

    Returns (free readings, contact readings, ground-truth contact force on the hand, world frame)."""
    task = env.task
    params = dataclasses.replace(task.sample(0), socket_xy=(0.08, -0.2), socket_top=task.nominal_top)
    obs = env.reset(0, params=params)
    target = np.array([0.08 + 0.024, -0.2, task.nominal_top])  # over the rigid frame, 24 mm off the hole axis
    q = obs["joint_state"].astype(np.float64)

    def hold(tip, steps):
        action = q.copy()
        action[7:13] = env.kinematics.ik("right", tip, TOOL_DOWN, q[7:13], iterations=100)
        for _ in range(steps):
            env.step(action)
        return env.true_readings()

    free = hold(target + [0, 0, 0.02], 60)
    pressed = hold(target - [0, 0, depth], 60)
    adr = env.model.sensor("plug_contact").adr[0]
    return free, pressed, env.data.sensordata[adr : adr + 3].copy()


def test_wrist_ft_and_efforts_respond_to_contact():
    with SimEnv("plug_insertion", SimConfig(render=False, noise=NO_NOISE)) as env:
        free, pressed, f_true = _press_on_socket_frame(env, depth=0.008)
        # An 8 mm push into a rigid surface through ~1.4 kN/m of joint-space stiffness: ~10 N, upwards.
        assert 5.0 < f_true[2] < 20.0 and np.linalg.norm(f_true[:2]) < 0.3 * f_true[2]
        # Wrist F/T (sensor frame -> world with the hand's rotation): the change equals minus the
        # contact force on the hand (the sensor reads what the forearm exerts on the hand subtree).
        rot = env.data.site("right_ft").xmat.reshape(3, 3)
        d_ft = rot @ (pressed["ft"][6:9] - free["ft"][6:9])
        np.testing.assert_allclose(-d_ft, f_true, atol=0.05 * np.linalg.norm(f_true) + 0.2)
        assert np.abs(pressed["ft"][:6] - free["ft"][:6]).max() < 0.05  # the idle left wrist feels nothing
        # Joint efforts: their change balances the contact force through the arm Jacobian (J^T f) ...
        jac = env.kinematics.jacobian("right", pressed["joint_state"][7:13])[:3]
        d_eff = pressed["joint_effort"][7:13] - free["joint_effort"][7:13]
        np.testing.assert_allclose(d_eff, -jac.T @ f_true, atol=0.6)
        # ... on top of a configuration-dependent gravity load the wrist sensor cannot see.
        assert abs(free["joint_effort"][8]) > 3.0  # right shoulder pitch holds the arm up
        hand_weight = np.linalg.norm(free["ft"][6:9])
        assert 3.0 < hand_weight < 8.0  # the wrist only carries the hand + tool


def test_sensor_noise_bias_is_per_episode_and_white_noise_per_step(blind_envs):
    env = blind_envs["plug_insertion"]
    noise = env.config.noise
    obs = env.reset(5)
    hold = obs["joint_state"]
    readings = np.stack([env.step(hold).observation["ft"] for _ in range(60)])
    true = env.true_readings()["ft"]
    # Around the settled true value: white noise of the configured std, plus a constant bias.
    late = readings[30:] - true
    assert late[:, :3].std(axis=0).mean() == pytest.approx(noise.ft_force_std, rel=0.35)
    bias = env._sensors.ft_bias
    np.testing.assert_allclose(late.mean(axis=0), bias, atol=4 * noise.ft_force_std / np.sqrt(30))
    env.reset(6)
    assert np.abs(env._sensors.ft_bias - bias).max() > 0.05


def test_determinism_by_seed_including_images():
    def run(seed):
        with SimEnv("board_wiping", SimConfig(image_size=24)) as env:
            policy = make_scripted_policy("board_wiping", "scripted", env.kinematics)
            obs = env.reset(seed)
            policy.reset(env.episode)
            frames = []
            for _ in range(50):
                obs = env.step(policy.infer(obs)["actions"][0]).observation
                frames.append(obs)
            return env.params, frames

    params_a, a = run(7)
    params_b, b = run(7)
    params_c, c = run(8)
    assert params_a == params_b and params_a != params_c
    for oa, ob in zip(a, b, strict=True):
        for key in oa:
            np.testing.assert_array_equal(oa[key], ob[key], err_msg=key)
    assert not np.array_equal(a[-1]["ft"], c[-1]["ft"])


def test_same_env_resets_to_identical_episodes(blind_envs):
    env = blind_envs["press_fit_assembly"]
    policy = make_scripted_policy("press_fit_assembly", "scripted", env.kinematics)
    first, rec_a = rollout(env, policy, 3, record=True)
    second, rec_b = rollout(env, policy, 3, record=True)
    assert first == second
    np.testing.assert_array_equal(np.stack(rec_a.actions), np.stack(rec_b.actions))


def test_randomization_schedules_follow_the_seed():
    wipe, press = get_task("board_wiping"), get_task("press_fit_assembly")
    # Board wiping: seeds 0-5 of every 20 are the colour-controlled trials (blue, blue, red, red, black, black).
    assert [wipe.sample(s).color for s in range(6)] == ["blue", "blue", "red", "red", "black", "black"]
    assert wipe.sample(21).color == "blue" and wipe.sample(0).marks_uv == wipe.sample(1).marks_uv
    # Press fit: seeds 0-9 keep the housing at the nominal place, 10-19 move it; height and force always vary.
    assert {press.sample(s).housing_xy for s in range(10)} == {press.nominal_xy}
    assert len({press.sample(s).housing_xy for s in range(10, 20)}) == 10
    assert len({press.sample(s).press_force for s in range(10)}) == 10
    assert wipe.instruction(wipe.sample(2)) == "wipe the red marks off the board"
    # Hidden per episode: the plug socket's mount stiffness (log-uniform in its range); the wiping force
    # band follows the ink (the colour the camera sees and the instruction names).
    plug = get_task("plug_insertion")
    stiffness = [plug.sample(s).mount_stiffness for s in range(20)]
    assert len(set(stiffness)) == 20
    assert all(plug.mount_stiffness_range[0] <= k <= plug.mount_stiffness_range[1] for k in stiffness)
    assert [wipe.sample(s).force_band for s in (0, 2, 4)] == [(3.0, 10.0), (5.0, 13.0), (7.0, 16.0)]


@pytest.mark.parametrize("task", TASK_NAMES)
def test_every_task_starts_hovering_above_a_noisy_estimate_of_its_target(task, blind_envs):
    """Vision need only be coarse: the tool starts within `start_clip` (5 mm) of its target in x/y and
    above the highest place the target can be, so the height is left to touch."""
    env = blind_envs[task]
    t = env.task
    for seed in (0, 11, 30000):
        obs = env.reset(seed)
        p = env.params
        if task == "plug_insertion":
            targets, highest = {"right": p.socket_xy}, t.nominal_top + t.height_range
        elif task == "press_fit_assembly":
            targets, highest = {"right": p.housing_xy}, t.nominal_top + t.height_range + t.travel
        else:
            marks = t.mark_world(p)[:, :2]
            targets, highest = {"left": marks[0], "right": marks[1]}, t.nominal_top + t.height_range
        for side, xy in targets.items():
            arm = obs["joint_state"][7:13] if side == "right" else obs["joint_state"][0:6]
            tip = env.kinematics.fk(side, arm.astype(np.float64))[0]
            # start_clip of estimate error + the initial joint noise (0.01 rad uniform, ~5 mm at the tip)
            assert np.linalg.norm(tip[:2] - np.asarray(xy)) < t.start_clip * np.sqrt(2) + 0.008, (seed, side)
            assert tip[2] > highest + 0.005, (seed, side)


def test_force_gauge_peak_and_sustained_by_hand():
    """Step means (the 30 Hz load cell), their peak, and the largest mean over `window` steps."""
    gauge = ForceGauge(window=3)
    for substeps in ([2.0, 4.0], [9.0], [3.0, 3.0, 3.0], [6.0, 0.0]):
        for f in substeps:
            gauge.add(f)
        gauge.end_step()
    # step means 3, 9, 3, 3; windows of three: (3+9+3)/3 = 5, (9+3+3)/3 = 5
    assert gauge.last == 3.0 and gauge.peak == 9.0 and gauge.sustained == pytest.approx(5.0)
    assert gauge.failure(10.0, 6.0, 1 / 30) is None
    assert gauge.failure(8.0, 6.0, 1 / 30) == "peak force 9.0 N > limit 8 N"
    assert gauge.failure(10.0, 4.0, 1 / 30) == "sustained force 5.0 N over 0.1 s > limit 4 N"
    with pytest.raises(ValueError, match="window"):
        ForceGauge(window=0)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_redesigned_tasks_expert_succeeds_where_blind_fails(task, blind_envs):
    """Contact decides: on three seeds outside the evaluation schedule the force-aware expert succeeds
    every time, also with 10 mrad of chunked joint noise (one draw per 10 steps, the error budget's
    setting), while the same script without force feedback fails at least once."""
    env = blind_envs[task]
    seeds = (30000, 30001, 30002)
    expert = make_scripted_policy(task, "scripted", env.kinematics)
    blind = make_scripted_policy(task, "blind", env.kinematics)
    noisy = ActionNoise(make_scripted_policy(task, "scripted", env.kinematics), 0.010, period=10)
    assert all(rollout(env, expert, s)[0].success for s in seeds)
    assert all(rollout(env, noisy, s, replan_interval=10)[0].success for s in seeds)
    blind_trials = [rollout(env, blind, s)[0] for s in seeds]
    assert sum(t.success for t in blind_trials) <= 2
    assert all(t.failure is not None for t in blind_trials if not t.success)


@pytest.mark.parametrize("task", TASK_NAMES)
def test_scripted_expert_succeeds(task, blind_envs):
    env = blind_envs[task]
    policy = make_scripted_policy(task, "scripted", env.kinematics)
    for seed in (1, 12):
        trial, _ = rollout(env, policy, seed)
        assert trial.success, (seed, trial)
        assert trial.failure is None and trial.infer_calls == trial.steps
        assert trial.metrics["peak_force"] < env.task.force_limit


def _constructed(task: str):
    """A trial whose hidden parameter (height / press-fit) is at the edge of its range."""
    t = get_task(task)
    p = t.sample(3)
    if task == "plug_insertion":  # socket 24 mm higher than the nominal the estimate reports
        return dataclasses.replace(p, socket_top=t.nominal_top + t.height_range)
    if task == "board_wiping":  # board 20 mm lower, flat
        return dataclasses.replace(p, board_top=t.nominal_top - t.height_range, tilt=(0.0, 0.0))
    return dataclasses.replace(p, housing_top=t.nominal_top - t.height_range, press_force=t.press_force_range[1])


@pytest.mark.parametrize("task", TASK_NAMES)
def test_blind_fails_where_the_expert_succeeds(task, blind_envs):
    env = blind_envs[task]
    params = _constructed(task)
    outcomes = {}
    for kind in ("scripted", "blind"):
        policy = make_scripted_policy(task, kind, env.kinematics)
        obs = env.reset(3, params=params)
        policy.reset(env.episode)
        while True:
            step = env.step(policy.infer(obs)["actions"][0])
            obs = step.observation
            if step.terminated or step.truncated:
                break
        outcomes[kind] = step.info
    assert outcomes["scripted"]["success"]
    assert not outcomes["blind"]["success"]
    if task == "plug_insertion":  # position control rams the plug 27 mm past the floor it cannot see
        assert outcomes["blind"]["failure"].startswith("sustained force")
    elif task == "board_wiping":  # the eraser never reaches the lower board
        assert outcomes["blind"]["marks_cleared"] == 0.0
    else:  # the overdrive does not beat the tightest press fit: the bushing stalls short of its seat
        assert outcomes["blind"]["stage_align"] == 1.0 and outcomes["blind"]["stage_press"] == 0.0


def test_blind_policy_never_sees_force_or_effort(blind_envs):
    env = blind_envs["plug_insertion"]
    policy = make_scripted_policy("plug_insertion", "blind", env.kinematics)
    seen = []
    control = policy.control
    policy.control = lambda obs: (seen.append(set(obs)), control(obs))[1]
    rollout(env, policy, 0)
    assert seen and all(keys == {"joint_state", "prompt"} for keys in seen)


@pytest.mark.slow
@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_success_rate_over_50_seeds(task):
    with SimEnv(task, SimConfig(render=False)) as env:
        policy = make_scripted_policy(task, "scripted", env.kinematics)
        wins = sum(rollout(env, policy, seed)[0].success for seed in range(50))
    assert wins >= 45


def test_contact_sensor_convention_force_on_the_hand():
    """The task monitors read MuJoCo `contact` sensors as the force set 1 exerts on set 2."""
    xml = """<mujoco><option timestep="0.002"/><worldbody><geom name="floor" type="plane" size="1 1 .1"/>
      <body name="box" pos="0 0 0.06"><freejoint/><geom type="box" size=".05 .05 .05" mass="2"/></body></worldbody>
      <sensor><contact body1="world" subtree2="box" data="force" reduce="netforce"/></sensor></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    mujoco.mj_step(m, d, nstep=500)
    np.testing.assert_allclose(d.sensordata, [0.0, 0.0, 2 * 9.81], atol=1e-3)


def test_grippers_hold_their_tools_from_the_first_frame(blind_envs):
    """The fingers close on the tool handle (explicit contact pairs) and the reset starts at that grip:
    no first-step transient in the gripper's state or effort (it used to read -18 N, then 0)."""
    env = blind_envs["plug_insertion"]
    obs = env.reset(3)
    policy = make_scripted_policy("plug_insertion", "scripted", env.kinematics)
    policy.reset(env.episode)
    right_gripper = NUM_JOINTS - 1
    readings = [env.true_readings()]
    for _ in range(3):
        obs = env.step(policy.infer(obs)["actions"][0]).observation
        readings.append(env.true_readings())
    state = np.array([r["joint_state"][right_gripper] for r in readings])
    effort = np.array([r["joint_effort"][right_gripper] for r in readings])
    handle = get_task("plug_insertion").scene().tools["right"].handle_half_width
    np.testing.assert_allclose(state, handle, atol=1e-4)  # held open at the handle's half-width
    assert np.all(effort < -15.0)  # a steady grip force, not a collapse to zero
    assert np.ptp(effort) < 0.05
