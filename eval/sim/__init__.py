"""The contact-rich simulation suite (MuJoCo, offscreen EGL rendering): a bimanual robot with jointed
arms, three tasks whose success needs force feedback, scripted policies, and a closed-loop evaluator.

Modules (one concept each):
    robot.py        the robot: two 6-DoF arms + grippers, joint-space impedance, wrist F/T, cameras
    scene.py        the full MJCF (physics options, lights, table, robot, task objects)
    sensors.py      per-episode bias + white noise on F/T, effort and joint state
    kinematics.py   TCP forward/inverse kinematics (damped least squares)
    env.py          `SimEnv`: reset(seed) / step(action) at 30 Hz, the observation dict, the action space
    tasks/          `plug_insertion`, `board_wiping`, `press_fit_assembly` (`get_task(name)`)
    cartesian.py    TCP-space commanding, the tared world-frame contact force, the `tcp_delta` action space
    experts.py      `make_scripted_policy(task, "scripted" | "blind", kinematics[, action_space])`
    action_noise.py `ActionNoise`: a per-chunk offset on any policy's arm channels (error budget, DART)
    evaluate.py     `rollout`, `evaluate`, `wilson_interval` (openpi-style `infer` policies, replanning)
    generate.py     `expert_episodes`: demonstrations (optionally DART-noised) as RLDS episode dicts
    snapshot.py     camera PNGs of a task mid-episode (docs/)
    cli.py          `psr sim generate | eval | snapshot`

Quick use:
    env = SimEnv("plug_insertion", SimConfig(image_size=128))
    policy = make_scripted_policy("plug_insertion", "scripted", env.kinematics)
    result = evaluate(env, policy, episodes=50, seed=0)      # result.success_rate, result.wilson95
"""
