"""`psr serve`, driven by the REAL `openpi-client` package (PyPI, pinned below) from its own virtualenv.

openpi-client pins numpy<2, so it cannot live in this interpreter: a session fixture creates a virtualenv
under the user cache (keyed by the client version; reused when present) and the tests run
`tests/openpi_client_driver.py` in it as a subprocess against ONE `psr serve` subprocess (a sim_tiny
policy: the embedded openpi checkpoint + the tiny PSR preset, h = 4, 2 flow steps) on a free loopback
port, with an API key, max batch 2 and greedy batching (so that simultaneous requests really share a
model call). Each chunk is compared with the same saved policy's own `infer` on the same observations
(each connection's call n uses the policy's noise of call n). A second and a third server run the same policy
with temporal ensembling and with `--knockout ft,effort`; `psr sim eval --knockout` runs it end to end too.
"""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys
import urllib.error
import urllib.request

import msgpack
import numpy as np
import pytest
from psr_eval.programs import cli
from psr_eval.tiny_policy import build_tiny_policy
from psr_train import serve_wire
from psr_train.knockout import TOUCH, KnockoutPolicy
from psr_train.policy import load_policy
from psr_train.serve import ServeStartError, start_server
from psr_train.serve_batcher import batch_sizes, plan

from openpi_bridge.norm_stats import quantile_unnormalize

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from openpi_client_driver import client_env, ensure_client_venv  # noqa: E402  (stdlib only in this interpreter)

DRIVER = pathlib.Path(__file__).resolve().parent / "openpi_client_driver.py"
API_KEY = "test-key-7f3a"
MAX_MESSAGE_MB = 0.5
H, K, J = 4, 10, 14  # history, action horizon, robot joints of the tiny policy
SENSORS = ("ft", "joint_state", "joint_effort")
DECAY = 0.5  # the ensembling server's m


# ------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="session")
def client_python() -> pathlib.Path:
    """The virtualenv's python with openpi-client installed (created once per client version)."""
    try:
        return ensure_client_venv()
    except (RuntimeError, subprocess.SubprocessError) as e:
        pytest.fail(str(e))


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """The saved tiny policy, an episode to send, and `psr serve` running on it (stopped at the end)."""
    root, episode = build_tiny_policy(tmp_path_factory.mktemp("serve") / "policy", history=H, flow_steps=2)
    yield from serving(root, episode, ["--max-batch", "2", "--batching", "greedy"])


@pytest.fixture(scope="module")
def served_ensembled(served):
    """The same saved policy served by a second `psr serve` with temporal ensembling (max batch 1)."""
    yield from serving(served["root"], served["episode"], ["--max-batch", "1", "--ensemble-decay", str(DECAY)])


@pytest.fixture(scope="module")
def served_knockout(served):
    """The same saved policy served with every touch stream knocked out (max batch 1)."""
    yield from serving(served["root"], served["episode"], ["--max-batch", "1", "--knockout", "ft,effort"])


def serving(root, episode, extra):
    """`psr serve` on `root` with the API key, the message limit and `extra` flags, until the generator ends."""
    try:
        server = start_server(root, [*extra, "--api-key", API_KEY, "--max-message-mb", str(MAX_MESSAGE_MB)])
    except ServeStartError as e:
        pytest.fail(str(e))
    yield dict(root=root, episode=episode, port=server.port, proc=server.proc, log=server.log)
    assert server.stop(timeout_s=30) == 0, server.tail()


@pytest.fixture(scope="module")
def reference(served):
    """The saved policy loaded in this process (its forks are the per-connection references)."""
    return load_policy(served["root"])


def drive(client_python, served, tmp_path, plans, *, api_key=API_KEY, broker=None, name="run"):
    """Runs the driver: `plans[j]` is client j's list of request dicts; returns (metadata, replies)."""
    arrays = {}
    for j, plan_j in enumerate(plans):
        for i, req in enumerate(plan_j):
            for key, value in req.items():
                arrays[f"c{j}/r{i}/{key}"] = np.frombuffer(value, np.uint8) if isinstance(value, bytes) else np.asarray(value)
    requests, out = tmp_path / f"{name}.npz", tmp_path / f"{name}.json"
    np.savez(requests, **arrays)
    cmd = [str(client_python), str(DRIVER), "--port", str(served["port"]), "--requests", str(requests),
           "--out", str(out)]
    cmd += ["--api-key", api_key] if api_key else []
    cmd += ["--broker", str(broker)] if broker else []
    run = subprocess.run(cmd, env=client_env(), capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    result = json.loads(out.read_text())
    assert served["proc"].poll() is None, "the server died:\n" + "".join(served["log"][-40:])
    return result["metadata"], result["replies"]


def sensors_only(obs):
    return {k: obs[k] for k in SENSORS}


def whole_history(episode, t, n):
    """The observation of step t with the sensor keys holding frames t-n+1 .. t."""
    obs = episode.observation_at(t)
    return obs | {k: np.stack([episode.observation_at(s)[k] for s in range(t - n + 1, t + 1)]) for k in SENSORS}


def actions(reply):
    assert "actions" in reply, reply
    return np.asarray(reply["actions"], np.float32)


# ------------------------------------------------------------------------------------------ no server


def test_wire_codec_is_openpis_encoding_and_refuses_unsafe_frames():
    x = np.arange(6, dtype=np.float32).reshape(2, 3)
    frame = serve_wire.packb({"a": x, "s": np.float32(2.5), "p": "hi"})
    raw = msgpack.unpackb(frame)  # the layout openpi_client.msgpack_numpy writes
    assert raw["a"] == {b"__ndarray__": True, b"data": x.tobytes(), b"dtype": "<f4", b"shape": [2, 3]}
    assert raw["s"] == {b"__npgeneric__": True, b"data": 2.5, b"dtype": "<f4"}
    back = serve_wire.unpackb(frame)
    np.testing.assert_array_equal(back["a"], x)
    assert back["a"].dtype == np.float32 and back["s"] == np.float32(2.5) and back["s"].dtype == np.float32 and back["p"] == "hi"
    for arr, match in (({b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}, "not allowed"),
                       ({b"__ndarray__": True, b"data": b"\0" * 7, b"dtype": "<f4", b"shape": [2]}, "needs 8 bytes, got 7"),
                       ({b"__ndarray__": True, b"data": b"", b"dtype": "<V4", b"shape": [0]}, "not allowed"),
                       ({b"__ndarray__": True, b"data": b"", b"dtype": "<f4", b"shape": [-1]}, "non-negative")):
        with pytest.raises(serve_wire.WireError, match=match):
            serve_wire.unpackb(msgpack.packb({"ft": arr}))
    with pytest.raises(serve_wire.WireError, match="not a msgpack frame"):
        serve_wire.unpackb(b"\xc1 not msgpack")
    with pytest.raises(TypeError, match="cannot send dtype object"):
        serve_wire.packb(np.array([None], dtype=object))


def test_batch_plan_batches_only_where_it_pays():
    assert batch_sizes(1) == (1,) and batch_sizes(2) == (1, 2) and batch_sizes(6) == (1, 2, 4, 6)
    assert batch_sizes(16) == (1, 2, 4, 8, 16)
    cpu = {1: 60.0, 2: 300.0, 4: 900.0}  # batched calls slower than separate ones (XLA CPU before the chunking)
    assert [plan(n, cpu) for n in (1, 2, 3, 4)] == [1, 1, 1, 1]
    accel = {1: 10.0, 2: 11.0, 4: 12.0}
    assert [plan(n, accel) for n in (1, 2, 3, 4)] == [1, 2, 3, 4]  # 3 waiting: one padded call of 4
    assert plan(5, accel) == 4  # 4 + 1 beats 2 + 2 + 1 (and ties 1 + 4: the larger group goes first)


def test_cli_refuses_a_missing_policy_directory(tmp_path, capsys):
    assert cli.main(["serve", "--policy", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"psr serve: policy directory {tmp_path / 'nope'} does not exist"]


def test_cli_refuses_an_unknown_knockout_stream_in_one_line(tmp_path, capsys):
    assert cli.main(["serve", "--policy", str(tmp_path / "nope"), "--knockout", "ft,vision"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["psr serve: --knockout: unknown input 'vision'; expected a comma list of effort, ft, images"]


def test_knockout_policy_history_holds_the_first_frames_touch(served, reference):
    """At the model's input: with ft and effort knocked out, the history the policy builds is that of
    observations whose F/T and efforts are frame 0's, and its joint-state history is the real one."""
    ep = served["episode"]
    o = [ep.observation_at(t) for t in range(H + 2)]
    knocked, plain, by_hand = (KnockoutPolicy(reference.fork(), TOUCH, reference.window_config.cameras),
                               reference.fork(), reference.fork())
    for t in range(H + 2):
        knocked.observe(o[t])
        plain.observe(o[t])
        by_hand.observe(o[t] | {"ft": o[0]["ft"], "joint_effort": o[0]["joint_effort"]})
    got, want, real = (p.history_window(o[-1]["prompt"]) for p in (knocked.policy, by_hand, plain))
    for key in ("ft_history", "joint_effort_history", "joint_state_history", "history_mask", "state"):
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)
    np.testing.assert_array_equal(got["joint_state_history"], real["joint_state_history"])
    for key in ("ft_history", "joint_effort_history"):  # all h rows the first frame's, unlike the real history
        np.testing.assert_array_equal(got[key], np.broadcast_to(got[key][:1], got[key].shape))
        assert not np.array_equal(got[key], real[key]), key


def test_sim_eval_knockout_of_a_saved_policy_records_it(served, tmp_path, capsys):
    """`psr sim eval --knockout` on a learned policy, with a list of replan intervals and ensembling: the
    result JSON says which inputs were knocked out, at the top and in every interval's result."""
    out = tmp_path / "knockout.json"
    rc = cli.main(["sim", "eval", "--task", "plug_insertion", "--policy", str(served["root"]), "--episodes", "1",
                   "--seed", "20000", "--max-steps", "4", "--replan-interval", "1,2", "--ensemble-decay", "0.5",
                   "--knockout", "ft,effort", "--out", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert res["knockout"] == ["effort", "ft"] and [r["knockout"] for r in res["results"]] == [["effort", "ft"]] * 2
    assert res["policy"] == f"{served['root']}+knockout=effort,ft+ensemble0.5"
    assert [r["trials"][0]["infer_calls"] for r in res["results"]] == [4, 2]
    assert f"[{served['root']}+knockout=effort,ft+ensemble0.5] R=2: " in capsys.readouterr().out


# ------------------------------------------------------------------------------------------ served


def test_metadata_and_chunks_equal_the_policys_own_infer(client_python, served, reference, tmp_path):
    ep = served["episode"]
    plan_ = [ep.observation_at(t) for t in range(3)]
    (meta,), (replies,) = drive(client_python, served, tmp_path, [plan_])
    assert meta["action_horizon"] == K and meta["action_dim"] == J and meta["history"] == H
    assert meta["actions"] == {"dtype": "float32", "shape": [K, J], "units": "raw joint targets"}
    # the tiny policy predicts delta actions (arm joints); the replies are absolute targets (checked below)
    assert meta["delta_action_mask"] == ([True] * 6 + [False]) * 2 and meta["action_space"] == "joint"
    assert meta["delta_action_mask"] == reference.delta_action_mask.tolist()
    assert meta["observation"]["ft"] == {"dtype": "float32", "shape": [12], "history_shape": [H, 12]}
    assert meta["observation"]["base_0_rgb"]["dtype"] == "uint8" and meta["observation"]["prompt"] == {"dtype": "str"}
    assert meta["batch_sizes"] == [1, 2] and meta["api_key_required"] is True
    assert set(meta["history_modes"]) == {"whole", "ring_buffer"} and meta["control_keys"] == ["observe_only", "reset"]
    assert meta["max_message_bytes"] == int(MAX_MESSAGE_MB * 2**20)
    assert meta["temporal_ensemble"] is None  # off by default: the chunks below are the policy's own

    own = reference.fork()
    for t, reply in enumerate(replies):
        got = actions(reply)
        assert got.shape == (K, J) and np.isfinite(got).all()
        np.testing.assert_array_equal(got, own.infer(ep.observation_at(t))["actions"])  # batch 1: infer's program
        timing = reply["server_timing"]
        assert timing["infer_ms"] > 0 and timing["batch_size"] == 1
        assert ("prev_total_ms" in timing) == (t > 0)
    assert not np.array_equal(actions(replies[0]), actions(replies[1]))  # the inputs (and noise) matter
    # the first reply by hand: the model's normalized delta chunk, unnormalized with the delta stats, plus the
    # joint state of the observation on the arm joints (grippers absolute)
    twin = reference.fork()
    batch, key = twin.prepare(ep.observation_at(0))
    normalized = twin.sample_batch([batch], [key])[0]
    raw = quantile_unnormalize(normalized[:, :J], twin.action_stats)
    mask = np.asarray(meta["delta_action_mask"])
    want = (raw.astype(np.float64) + np.where(mask, ep.observation_at(0)["joint_state"], 0.0)).astype(np.float32)
    np.testing.assert_array_equal(actions(replies[0]), want)


def test_both_history_modes_and_reset(client_python, served, reference, tmp_path):
    ep = served["episode"]
    o = [ep.observation_at(t) for t in range(8)]
    ring = [sensors_only(o[0]) | {"observe_only": True}, sensors_only(o[1]) | {"observe_only": True}, o[2],
            {"reset": True}, o[3],  # a new episode: only frame 3 in the history
            o[4] | {"reset": True},  # reset + infer in one message
            *[sensors_only(o[t]) | {"observe_only": True} for t in (5, 6)], o[7]]  # the buffer holds the last h
    whole = [whole_history(ep, 2, 3), whole_history(ep, 7, H), whole_history(ep, 3, 1)]
    # One client at a time: a lone request runs `infer`'s own batch-1 program, so chunks are bit-equal.
    (_,), (ring_r,) = drive(client_python, served, tmp_path, [ring], name="ring")
    (_,), (whole_r,) = drive(client_python, served, tmp_path, [whole], name="whole")
    assert [r.get("history_frames") for r in ring_r[:2]] == [1, 2]
    assert ring_r[3]["reset"] is True and ring_r[3]["history_frames"] == 0
    assert [r.get("history_frames") for r in ring_r[6:8]] == [2, 3]

    own = reference.fork()  # the ring-buffer connection, call by call
    own.observe(o[0])
    own.observe(o[1])
    np.testing.assert_array_equal(actions(ring_r[2]), own.infer(o[2])["actions"])
    own.reset()
    np.testing.assert_array_equal(actions(ring_r[4]), own.infer(o[3])["actions"])
    own.reset()
    np.testing.assert_array_equal(actions(ring_r[5]), own.infer(o[4])["actions"])
    own.observe(o[5])
    own.observe(o[6])
    np.testing.assert_array_equal(actions(ring_r[8]), own.infer(o[7])["actions"])

    # The whole history in the request: the same chunk as the same frames streamed into a fresh buffer
    # (call 0 of its connection), and h frames at step 7 as the ring buffer's call 3 would have seen them.
    np.testing.assert_array_equal(actions(whole_r[0]), actions(ring_r[2]))
    own = reference.fork()
    own.observe(o[0])
    own.observe(o[1])
    np.testing.assert_array_equal(actions(whole_r[0]), own.infer(o[2])["actions"])
    for t in range(4, 7):
        own.observe(o[t])
    np.testing.assert_array_equal(actions(whole_r[1]), own.infer(o[7])["actions"])
    own.reset()
    np.testing.assert_array_equal(actions(whole_r[2]), own.infer(o[3])["actions"])


def test_action_chunk_broker_over_the_connection(client_python, served, reference, tmp_path):
    ep = served["episode"]
    steps = [ep.observation_at(t) for t in range(K + 2)]
    (_,), (rows,) = drive(client_python, served, tmp_path, [steps], broker=K)
    assert len(rows) == K + 2
    own = reference.fork()
    first, second = own.infer(steps[0])["actions"], own.infer(steps[K])["actions"]  # the broker's two calls
    for t, reply in enumerate(rows):
        row = np.asarray(reply["actions"], np.float32)
        assert row.shape == (J,)
        np.testing.assert_array_equal(row, first[t] if t < K else second[t - K])
        assert "infer_ms" in reply["server_timing"]


def test_four_clients_at_once_are_batched_and_each_gets_its_own_chunk(client_python, served, reference, tmp_path):
    ep = served["episode"]
    plans = [[ep.observation_at(j), ep.observation_at(j + 4), ep.observation_at(j + 8)] for j in range(4)]
    metas, replies = drive(client_python, served, tmp_path, plans)
    assert len(metas) == 4 and all(m == metas[0] for m in metas)
    sizes = []
    for j, plan_j in enumerate(plans):
        own = reference.fork()
        for obs, reply in zip(plan_j, replies[j], strict=True):
            # Batched rows equal the lone call up to float reassociation in the batched matmuls.
            np.testing.assert_allclose(actions(reply), own.infer(obs)["actions"], rtol=0, atol=1e-5)
            sizes.append(reply["server_timing"]["batch_size"])
    assert max(sizes) == 2, sizes  # requests sent together shared a model call (greedy batching, max batch 2)


def test_api_key_is_checked_and_health_check_answers(client_python, served, tmp_path):
    ep = served["episode"]
    for key, what in ((None, "missing"), ("wrong-key", "wrong")):
        (meta,), (replies,) = drive(client_python, served, tmp_path, [[ep.observation_at(0)]], api_key=key, name=what)
        assert meta is None and len(replies) == 1
        assert "401" in replies[0]["connect_error"], replies
    with urllib.request.urlopen(f"http://127.0.0.1:{served['port']}/healthz", timeout=10) as r:
        assert r.status == 200 and r.read() == b"OK\n"
    with pytest.raises(urllib.error.HTTPError, match="401"):
        urllib.request.urlopen(f"http://127.0.0.1:{served['port']}/", timeout=10)


def test_every_bad_input_is_answered_and_the_server_keeps_serving(client_python, served, reference, tmp_path):
    ep = served["episode"]
    good = ep.observation_at(0)
    nan_ft = good["ft"].copy()
    nan_ft[3] = np.nan
    inf_hist = whole_history(ep, 2, 3)
    inf_hist["joint_effort"] = inf_hist["joint_effort"].copy()
    inf_hist["joint_effort"][1, 0] = np.inf
    big = np.zeros((450, 450, 3), np.uint8)  # ~600 KB > the 0.5 MiB limit (< twice it, so answered)
    object_array = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "|O", b"shape": [1]}
    cases = [
        (good | {"base_0_rgb": big}, "exceeds the limit of 524288 bytes"),
        (good | {"extra": np.zeros(2, np.float32)}, "unknown keys ['extra']"),
        (good | {"ft": good["ft"][:11]}, "observation['ft']: expected float32[12] (one frame) or float32[n, 12] "
                                         "with 1 <= n <= 4 (whole history), got float32[11]"),
        (good | {"joint_state": good["joint_state"].astype(np.int64)}, "observation['joint_state']: expected "
                                                                        "float32[14]"),
        (good | {"joint_state": good["joint_state"].astype(np.int64)}, "got int64[14]"),
        (good | {"ft": nan_ft}, "observation['ft']: expected finite values, got 1 NaN/Inf of 12 (first at index (3,))"),
        (inf_hist, "observation['joint_effort']: expected finite values, got 1 NaN/Inf"),
        ({k: v for k, v in good.items() if k != "left_wrist_0_rgb"}, "missing keys ['left_wrist_0_rgb']"),
        ({k: v for k, v in good.items() if k != "prompt"}, "missing keys ['prompt']"),
        (good | {"base_0_rgb": good["base_0_rgb"].astype(np.float32)}, "observation['base_0_rgb']: expected "
                                                                        "uint8[H, W, 3], got float32[32, 32, 3]"),
        (good | {"prompt": np.int64(3)}, "observation['prompt']: expected a non-empty str, got int64[]"),
        (good | {"ft": np.stack([good["ft"]] * (H + 1))}, "got float32[5, 12]"),
        (good | {"ft": np.stack([good["ft"]] * 2)}, "must all be one frame float[C] or all the same n frames"),
        (sensors_only(good) | {"observe_only": np.int64(1)}, "'observe_only': expected bool, got int64[]"),
        ({"__raw__": b"\xc1 not msgpack"}, "not a msgpack frame"),
        ({"__raw__": msgpack.packb(good | {"ft": object_array}, default=lambda a: a.tolist())}, "'|O' is not allowed"),
    ]
    plan_bad = [req for req, _ in cases] + [good]
    plan_other = [good] * len(plan_bad)  # another connection, served all along
    (_, _), (bad_r, other_r) = drive(client_python, served, tmp_path, [plan_bad, plan_other])
    for (_, expected), reply in zip(cases, bad_r, strict=False):
        assert "error" in reply, (expected, reply)
        assert reply["error"].startswith("Error in inference server:\nbad request: "), reply["error"]
        assert expected in reply["error"], (expected, reply["error"])
    # Still serving: this connection's next request, and the other connection's every request.
    want = reference.fork().infer(good)["actions"]  # call 0 of a connection: no earlier call succeeded
    np.testing.assert_allclose(actions(bad_r[-1]), want, rtol=0, atol=1e-5)
    assert all("actions" in r for r in other_r)


def test_temporal_ensembling_returns_the_ensembled_chunks(client_python, served_ensembled, reference, tmp_path):
    """With --ensemble-decay m a reply at the connection's step t is row i = the weighted mean (exp(-m j), j = 0
    the oldest) of every chunk of the episode covering step t + i; the clock counts every frame sent."""
    ep = served_ensembled["episode"]
    o = [ep.observation_at(t) for t in range(6)]
    plan_ = [o[0], sensors_only(o[1]) | {"observe_only": True}, o[2], sensors_only(o[3]) | {"observe_only": True},
             o[4], o[5] | {"reset": True}, whole_history(ep, 5, 2)]  # R = 2; a new episode; a refused request
    (meta,), (r,) = drive(client_python, served_ensembled, tmp_path, [plan_], name="ensemble")
    assert meta["temporal_ensemble"] == {"decay": DECAY} and meta["batch_sizes"] == [1]
    own = reference.fork()  # the raw chunks of this connection's calls 0, 1, 2 and (after the reset) 3
    raw0 = own.infer(o[0])["actions"].astype(np.float64)
    own.observe(o[1])
    raw2 = own.infer(o[2])["actions"].astype(np.float64)
    own.observe(o[3])
    raw4 = own.infer(o[4])["actions"].astype(np.float64)
    own.reset()
    raw5 = own.infer(o[5])["actions"]
    w = np.exp(-DECAY)
    np.testing.assert_array_equal(actions(r[0]), raw0.astype(np.float32))  # one chunk: itself, bit for bit
    assert [r[i]["history_frames"] for i in (1, 3)] == [2, 4]
    # Step 2: chunk 0 (weight 1) and chunk 2 (w) cover steps 2..K-1; steps K, K+1 only chunk 2.
    want2 = raw2.copy()
    want2[:K - 2] = (raw0[2:] + w * raw2[:K - 2]) / (1 + w)
    np.testing.assert_allclose(actions(r[2]), want2, rtol=1e-6, atol=1e-6)
    # Step 4: three chunks for steps 4..K-1, then chunks 2 and 4 (weights 1, w) up to K+1, then chunk 4 alone.
    want4 = raw4.copy()
    want4[:K - 4] = (raw0[4:] + w * raw2[2:K - 2] + w * w * raw4[:K - 4]) / (1 + w + w * w)
    want4[K - 4:K - 2] = (raw2[K - 2:] + w * raw4[K - 4:K - 2]) / (1 + w)
    np.testing.assert_allclose(actions(r[4]), want4, rtol=1e-6, atol=1e-6)
    assert not np.allclose(actions(r[4]), raw4, atol=1e-4)  # ensembling moved the chunk
    np.testing.assert_array_equal(actions(r[5]), raw5)  # reset: step 0 of a new episode, no stored chunk
    assert "whole-history requests keep no state between requests, but --ensemble-decay" in r[6]["error"]


def test_knockout_serves_each_episodes_first_touch_frame(client_python, served_knockout, reference, tmp_path):
    """With --knockout ft,effort every frame of a connection's episode reaches the policy with the F/T and
    efforts of the episode's first frame (a reset latches anew; a whole-history request keeps the episode's
    latch): the replies are the saved policy's own chunks through a `KnockoutPolicy`, and not its chunks
    without knockout."""
    ep = served_knockout["episode"]
    o = [ep.observation_at(t) for t in range(8)]
    plan_ = [o[0], sensors_only(o[1]) | {"observe_only": True}, o[2],
             o[3] | {"reset": True}, sensors_only(o[4]) | {"observe_only": True}, o[5], whole_history(ep, 7, 3)]
    (meta,), (r,) = drive(client_python, served_knockout, tmp_path, [plan_], name="knockout")
    assert meta["knockout"] == ["effort", "ft"] and meta["temporal_ensemble"] is None
    own = KnockoutPolicy(reference.fork(), TOUCH, reference.window_config.cameras)
    own.reset()
    np.testing.assert_array_equal(actions(r[0]), own.infer(o[0])["actions"])
    own.observe(o[1])
    np.testing.assert_array_equal(actions(r[2]), own.infer(o[2])["actions"])
    own.reset()  # the reset: frame 3 latches
    np.testing.assert_array_equal(actions(r[3]), own.infer(o[3])["actions"])
    own.observe(o[4])
    np.testing.assert_array_equal(actions(r[5]), own.infer(o[5])["actions"])
    own.policy.reset()  # the whole history replaces the buffer; the episode, and its latch, go on
    own.observe(o[5])
    own.observe(o[6])
    np.testing.assert_array_equal(actions(r[6]), own.infer(o[7])["actions"])
    plain = reference.fork()  # the same calls without knockout
    plain.infer(o[0])
    plain.observe(o[1])
    assert not np.array_equal(actions(r[2]), plain.infer(o[2])["actions"])
