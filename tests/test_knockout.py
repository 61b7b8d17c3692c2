"""Sensor knockout (`psr_train.knockout`, `psr sim eval --knockout`): the named inputs reach the policy stuck at
their values at the episode's first step, and nothing else changes.

The evaluator tests run a policy whose actions read only the joint state (so every run follows the same
trajectory whatever is knocked out) and record every observation it is handed (`infer` and `observe`), then
compare each run with the run without knockout, stream by stream and step by step. The CLI's flag errors are
one line and exit 2; a learned policy end to end (the result JSON's `knockout`) is in test_serve.py, beside the
tiny saved policy it shares, and so is `psr serve --knockout`.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from psr_eval.programs import cli, demo
from psr_eval.sim.env import SimConfig, SimEnv
from psr_eval.sim.evaluate import evaluate
from psr_eval.sim.robot import CAMERAS
from psr_train.knockout import TOUCH, Knockout, KnockoutPolicy, knockout_name, parse_knockout

from openpi_bridge.errors import ConfigError

STEPS, REPLAN, EPISODES, SEED = 9, 3, 2, 20_000  # design seeds
SENSORS = ("ft", "joint_state", "joint_effort")


class RecordingPolicy:
    """Chunks of 4 targets that move both shoulders away from the joint state it is given (so the cameras see
    the arms move); records every observation it gets, per episode."""

    def __init__(self):
        self.episodes: list[list[dict]] = []

    def reset(self, episode):
        self.episodes.append([])

    def infer(self, observation):
        self.episodes[-1].append(dict(observation))
        chunk = np.tile(np.asarray(observation["joint_state"], np.float64), (4, 1))
        chunk[:, [0, 7]] += 0.05 * np.arange(1, 5)[:, None]
        return {"actions": chunk}

    def observe(self, observation):
        self.episodes[-1].append(dict(observation))


@pytest.fixture(scope="module")
def runs():
    """streams -> (the recording policy's episodes, the result) on the same seeds, cameras rendered at 16 px."""
    out = {}
    with SimEnv("plug_insertion", SimConfig(image_size=16, max_steps=STEPS)) as env:
        for streams in ((), ("ft",), TOUCH, ("effort", "ft", "images")):
            policy = RecordingPolicy()
            result = evaluate(env, policy, episodes=EPISODES, seed=SEED, replan_interval=REPLAN, knockout=streams,
                              policy_name="rec")
            out[streams] = (policy.episodes, result)
    return out


def test_parse_knockout_sorts_dedups_and_rejects_unknown_names():
    assert parse_knockout("ft,effort") == ("effort", "ft") == TOUCH
    assert parse_knockout("images") == ("images",) and parse_knockout(["ft", "ft"]) == ("ft",)
    assert parse_knockout(None) == () == parse_knockout("")
    with pytest.raises(ConfigError, match=r"--knockout: unknown input 'torque'; expected a comma list of "
                                          r"effort, ft, images"):
        parse_knockout("ft,torque")
    assert knockout_name("psr_vla", TOUCH) == "psr_vla+knockout=effort,ft" and knockout_name("x", ()) == "x"


@pytest.mark.parametrize("streams", [("ft",), TOUCH, ("effort", "ft", "images")])
def test_knocked_streams_equal_the_first_step_and_nothing_else_changes(runs, streams):
    base, _ = runs[()]
    got, result = runs[streams]
    keys = {"ft": ["ft"], "effort": ["joint_effort"], "images": list(CAMERAS)}
    knocked = {k for s in streams for k in keys[s]}
    assert len(base) == len(got) == EPISODES
    for e in range(EPISODES):
        assert len(got[e]) == len(base[e]) == STEPS  # every step's observation, by infer or observe
        first = base[e][0]
        for t in range(STEPS):
            assert set(got[e][t]) == set(base[e][t]) == {*SENSORS, *CAMERAS, "prompt"}
            for key, value in got[e][t].items():
                want = first[key] if key in knocked else base[e][t][key]
                np.testing.assert_array_equal(value, want, err_msg=f"episode {e} step {t} {key}")
        for key in knocked | {"joint_state"}:  # the streams moved: the test compares something
            assert not np.array_equal(base[e][-1][key], first[key]), key
    # Each episode latches its own first step (reset per episode), not the previous episode's.
    for key in knocked:
        assert not np.array_equal(got[1][-1][key], base[0][0][key]), key
    assert result.knockout == streams and result.policy == knockout_name("rec", streams)
    assert list(result.to_json())[:3] == ["task", "policy", "knockout"] and result.to_json()["knockout"] == list(streams)
    assert runs[()][1].to_json()["knockout"] == []


def test_knockout_latches_each_key_from_the_first_frame_that_holds_it():
    """A sensor-only frame (a served `observe_only`) latches the sensors; the cameras latch at the first frame
    with images. The latched arrays are read-only copies, and reset starts over."""
    rng = np.random.default_rng(0)
    frames = [{"ft": rng.normal(size=12).astype(np.float32), "joint_effort": rng.normal(size=14).astype(np.float32),
               "joint_state": rng.normal(size=14).astype(np.float32)} for _ in range(3)]
    frames[1] |= {cam: rng.integers(0, 255, (4, 4, 3), dtype=np.uint8) for cam in ("a", "b")}
    frames[2] |= {cam: rng.integers(0, 255, (4, 4, 3), dtype=np.uint8) for cam in ("a", "b")}
    knock = Knockout("images,ft", cameras=("a", "b"))
    assert knock.keys == ("ft", "a", "b")
    out = [knock(f) for f in frames]
    for t in range(3):
        np.testing.assert_array_equal(out[t]["ft"], frames[0]["ft"])
        np.testing.assert_array_equal(out[t]["joint_effort"], frames[t]["joint_effort"])
        np.testing.assert_array_equal(out[t]["joint_state"], frames[t]["joint_state"])
    assert set(out[0]) == set(frames[0])  # no camera made up for a frame without one
    for cam in ("a", "b"):
        np.testing.assert_array_equal(out[2][cam], frames[1][cam])
    assert not out[2]["ft"].flags.writeable and out[2]["ft"] is not frames[0]["ft"]
    frames[0]["ft"][:] = 0.0  # the caller reusing its buffer changes nothing latched
    assert np.abs(out[2]["ft"]).sum() > 0
    knock.reset()
    np.testing.assert_array_equal(knock(frames[2])["ft"], frames[2]["ft"])
    with pytest.raises(ValueError, match=r"knockout: observation\['ft'\] has shape \(6,\)"):
        knock({"ft": np.zeros(6, np.float32)})


def test_knockout_policy_forwards_reset_fork_and_the_action_space():
    class Inner:
        action_space, name, forks = "tcp_delta", "inner", 0

        def fork(self):
            Inner.forks += 1
            return Inner()

    wrapped = KnockoutPolicy(Inner(), "effort", CAMERAS)
    twin = wrapped.fork()
    assert Inner.forks == 1 and twin.policy is not wrapped.policy and twin.knockout is not wrapped.knockout
    assert twin.knockout.streams == ("effort",) and twin.action_space == "tcp_delta"
    assert twin.name == "inner+knockout=effort"


@pytest.mark.parametrize(("argv", "message"), [
    (["--policy", "scripted", "--knockout", "ft"],
     "psr sim eval: --knockout replaces a learned policy's inputs; --policy scripted is a scripted reference "
     "(pass a policy directory)"),
    (["--policy", "blind", "--knockout", "effort,images"], "--policy blind is a scripted reference"),
    (["--policy", "no/such/policy", "--knockout", "ft,torque"],
     "psr sim eval: --knockout: unknown input 'torque'; expected a comma list of effort, ft, images"),
])
def test_cli_knockout_errors_are_one_line_and_exit_2(capsys, argv, message):
    rc = cli.main(["sim", "eval", "--task", "plug_insertion", "--episodes", "1", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0], err


def test_demo_summary_holds_the_knockout_touch_closed_loop(tmp_path):
    """The demo's sixth step is its closed loop with every touch stream knocked out; summary.json's
    closed_loop.knockout_touch counts its trials and keeps its whole result."""
    cfg = demo.demo_preset("sim_tiny")
    argv = demo.knockout_argv(demo.closed_loop_argv(cfg, tmp_path / "policy"))
    parsed = cli.build_parser().parse_args(argv)
    assert parse_knockout(parsed.knockout) == TOUCH == ("effort", "ft")
    assert (parsed.episodes, parsed.seed, parsed.replan_interval) == (cfg.eval_episodes, 1000, (cfg.replan_interval,))
    closed = {"task": "plug_insertion", "policy": "p", "knockout": [], "success_rate": 1.0, "wilson95": [0.3, 1.0],
              "trials": [{"success": True}, {"success": True}]}
    knocked = {"task": "plug_insertion", "policy": "p+knockout=effort,ft", "knockout": ["effort", "ft"],
               "success_rate": 0.5, "wilson95": [0.1, 0.9], "trials": [{"success": False}, {"success": True}]}
    summary = demo.closed_loop_summary(cfg, closed, knocked)
    assert (summary["successes"], summary["episodes"]) == (2, 2)
    assert summary["knockout_touch"] == {"knockout": ["effort", "ft"], "successes": 1, "episodes": 2,
                                         "psr_vla": knocked}
    assert "knockout_touch" not in demo.closed_loop_summary(cfg, closed)
    table = {"stage1": {"heldout": {}, "first_loss": 1.0, "final_loss": 0.5, "steps": 1},
             "stage2": {"heldout_actions": {k: {"mse": 0.0, "l1": 0.0} for k in ("untrained", "trained", "zero_action")},
                        "first_loss": 1.0, "final_loss": 0.5, "steps": 1},
             "closed_loop": summary, "stages": {}, "total_wall_s": 1.0}
    assert "without touch (--knockout effort,ft): 1/2 episodes succeeded, 95% Wilson [0.10, 0.90]" in \
        demo.format_table(table)
    json.dumps(summary)
