"""`psr serve` latency and throughput with the real openpi-client, next to the bare model call, in one run.

    python bench/serve.py [--out FILE] [--policy DIR] [--requests 24] [--max-batch 16]

The policy (default: a sim_tiny policy built on the spot, `psr_eval.tiny_policy`: the embedded openpi
pi0.5 + the tiny PSR preset, h = 12, 10 flow steps) is served by `psr serve` as a subprocess on a free
loopback port; `tests/openpi_client_driver.py` drives it from the openpi-client virtualenv with 1, 4 and
16 concurrent clients, each a closed loop (next request when the reply came) of one-frame requests with
three 32 px cameras. The bare latency is `PSRPolicy.sample_batch` at batch 1 (the very program the
server runs for a lone request) on a prepared request in this process, timed in rounds interleaved with
the 1-client run. Then the 16-client run is repeated against a server with `--batching greedy`.
Before the server starts, the bare `sample_batch` call is timed at B = 1, 2, 4, 8, 16 (B copies of the
prepared request), side by side in interleaved rounds with the same call of a policy whose `Pi05` runs
the whole batch at once on CPU (`cpu_sample_chunk_bytes=None`: the program before SigLIP and the prefix
attention were chunked per example).

Keys: latency_p50_ms_c1, latency_p99_ms_c4 (client-side `infer` time), overhead_ratio_c1 (p50 served /
bare; `_vs_server_model_ms`: over the model call the server timed for the same requests), throughput_rps_c16 (requests / wall second, 16 clients), bare_latency_ms, bare_rps (1 / bare:
a server running one request at a time at best), throughput_ratio_c16 (the 16-client rate over 1 / the
bare latency timed right before and after that run), per client count p50/p99/rps and the batch sizes the
server formed, the server's measured call time per batch size, greedy's c16 numbers, bare_batch_ms /
bare_batch_ms_unchunked (the bare call per batch size B, median ms, with and without the CPU chunking),
bare_batch_ms_fastest (the fastest round of both), bare_batch_ms_per_request (both divided by B), and
the host's load average before and after (the machine may be shared: compare only ratios measured in
one run).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from openpi_client_driver import client_env, ensure_client_venv  # noqa: E402  (stdlib only here)

DRIVER = ROOT / "tests" / "openpi_client_driver.py"


def start(policy: pathlib.Path, max_batch: int, batching: str):
    """`psr serve` on `policy` (`psr_train.serve.start_server`), its progress lines echoed."""
    from psr_train.serve import start_server

    return start_server(policy, ["--max-batch", str(max_batch), "--batching", batching], timeout_s=1200,
                        echo=lambda line: print("   ", line, flush=True))


def drive(python: pathlib.Path, port: int, observations: list[dict], clients: int, requests: int,
          tmp: pathlib.Path) -> dict:
    arrays = {}
    for j in range(clients):
        for i in range(requests):
            for key, value in observations[(j + i) % len(observations)].items():
                arrays[f"c{j}/r{i}/{key}"] = np.asarray(value)
    path, out = tmp / f"c{clients}.npz", tmp / f"c{clients}.json"
    np.savez(path, **arrays)
    run = subprocess.run([str(python), str(DRIVER), "--port", str(port), "--requests", str(path), "--out", str(out),
                          "--no-barrier"], env=client_env(), capture_output=True, text=True, timeout=1800)
    if run.returncode != 0:
        raise RuntimeError(run.stderr[-3000:])
    result = json.loads(out.read_text())
    replies = [r for per in result["replies"] for r in per]
    bad = [r for r in replies if "actions" not in r]
    if bad:
        raise RuntimeError(f"{len(bad)} requests failed, e.g. {bad[0]}")
    # The first request of each client warms its connection; keep the rest.
    lat = [r["client_ms"] for per in result["replies"] for r in per[1:]]
    sizes = collections.Counter(str(r["server_timing"]["batch_size"]) for r in replies)
    return {"p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
            "rps": len(replies) / result["wall_s"], "requests": len(replies),
            "batch_sizes": dict(sorted(sizes.items())), "latencies": lat,
            "model_ms": [r["server_timing"]["model_ms"] for per in result["replies"] for r in per[1:]]}


def bare_latency(policy, batch, key, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        policy.sample_batch([batch], [key])
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def batch_call_ms(policies: dict[str, object], batch, key, sizes=(1, 2, 4, 8, 16), rounds: int = 4) -> dict:
    """{"median": ..., "fastest": ...}: `sample_batch` time (ms) of each policy at each batch size (B copies
    of one prepared request, its keys folded from `key`), in interleaved rounds so that load changes hit
    all alike; the fastest of the rounds is the least disturbed by a shared machine's load spikes. Each
    timed call follows an untimed one of the same program: a call right after another program's pays for
    that program's memory (after the whole-batch B = 16 program, the next one re-faults its pages)."""
    import jax

    times = {name: {b: [] for b in sizes} for name in policies}
    for b in sizes:  # compile (or load from the cache) and warm
        for policy in policies.values():
            policy.sample_batch([batch] * b, [jax.random.fold_in(key, i) for i in range(b)])
    for _ in range(rounds):
        for b in sizes:
            for name, policy in policies.items():
                keys = [jax.random.fold_in(key, i) for i in range(b)]
                policy.sample_batch([batch] * b, keys)
                t0 = time.perf_counter()
                policy.sample_batch([batch] * b, keys)
                times[name][b].append((time.perf_counter() - t0) * 1e3)
    return {stat: {name: {str(b): f(t) for b, t in per.items()} for name, per in times.items()}
            for stat, f in (("median", statistics.median), ("fastest", min))}


def unchunked(policy):
    """`policy` with its `Pi05` running the whole batch at once on CPU, as before the chunking (set before
    its first call: the sampling programs read `model.pi05` when they are traced)."""
    import dataclasses

    policy.model.__dict__["pi05"] = dataclasses.replace(policy.model.pi05, cpu_sample_chunk_bytes=None)
    return policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", help="write the results as JSON to this file")
    parser.add_argument("--policy", help="a saved policy directory (default: build the sim_tiny policy)")
    parser.add_argument("--requests", type=int, default=24, help="requests per client at 4 clients (16: half, "
                        "greedy 16: a third)")
    parser.add_argument("--rounds", type=int, default=8, help="interleaved rounds of the 1-client run")
    parser.add_argument("--max-batch", type=int, default=16)
    args = parser.parse_args()
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(ROOT / ".jax_cache"))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from psr_eval.tiny_policy import build_tiny_policy
    from psr_train.policy import load_policy

    load_before = os.getloadavg()
    python = ensure_client_venv()
    with tempfile.TemporaryDirectory(prefix="psr-bench-serve-") as tmp_name:
        tmp = pathlib.Path(tmp_name)
        if args.policy:
            from psr_eval.sim.generate import expert_episodes

            from psr_jax.data.episode import Episode

            root = pathlib.Path(args.policy)
            episodes = expert_episodes("plug_insertion", episodes=1, seed=0, image_size=32)
            episode = Episode.from_dict(next(episodes))
            episodes.close()
        else:
            print("building the sim_tiny policy (h 12, 10 flow steps)", flush=True)
            root, episode = build_tiny_policy(tmp / "policy", history=12, flow_steps=10)
        observations = [episode.observation_at(t) for t in range(min(episode.num_steps, 40))]
        policy = load_policy(root)
        batch, key = policy.fork().prepare(observations[0])
        bare_latency(policy, batch, key, 2)  # compile (or load from the cache) and warm
        print("  the bare call at B = 1, 2, 4, 8, 16, chunked on CPU vs whole batch (interleaved)", flush=True)
        load_batch = os.getloadavg()
        batch_ms = batch_call_ms({"chunked": policy, "unchunked": unchunked(load_policy(root))}, batch, key)
        load_batch = [load_batch, os.getloadavg()]
        print(f"    {json.dumps(batch_ms)}", flush=True)
        server = start(root, args.max_batch, "measured")
        port = server.port
        try:
            # 1 client, interleaved with the bare call: rounds of (3 bare calls, one client connection
            # sending 4 requests, its first dropped), so that load changes hit both alike.
            print(f"  1 client, {args.rounds} rounds interleaved with the bare call", flush=True)
            bare, c1 = [], []
            for _ in range(args.rounds):
                bare += bare_latency(policy, batch, key, 3)
                c1.append(drive(python, port, observations, 1, 4, tmp))
            runs = {1: {"p50_ms": float(np.percentile([x for r in c1 for x in r["latencies"]], 50)),
                        "p99_ms": float(np.percentile([x for r in c1 for x in r["latencies"]], 99)),
                        "rps": statistics.median(r["rps"] for r in c1), "requests": sum(r["requests"] for r in c1),
                        "server_model_ms_p50": float(np.percentile([x for r in c1 for x in r["model_ms"]], 50)),
                        "batch_sizes": dict(sum((collections.Counter(r["batch_sizes"]) for r in c1),
                                                collections.Counter()))}}
            print(f"    {json.dumps(runs[1])}", flush=True)
            bare_c16 = []
            for clients in (4, 16):
                n = args.requests if clients == 4 else max(args.requests // 2, 2)
                print(f"  {clients} clients x {n} requests", flush=True)
                if clients == 16:
                    bare_c16 += bare_latency(policy, batch, key, 10)
                runs[clients] = drive(python, port, observations, clients, n, tmp)
                if clients == 16:
                    bare_c16 += bare_latency(policy, batch, key, 10)
                print(f"    {json.dumps({k: v for k, v in runs[clients].items() if k not in ('latencies', 'model_ms')})}",
                      flush=True)
            call_ms = json.loads(subprocess.run(
                [str(python), "-c", "import json; from openpi_client.websocket_client_policy import "
                 f"WebsocketClientPolicy as W; print(json.dumps(W(host='127.0.0.1', port={port})"
                 ".get_server_metadata()['batch_call_ms']))"],
                env=client_env(), capture_output=True, text=True, timeout=120, check=True).stdout)
        finally:
            server.stop()
        server = start(root, args.max_batch, "greedy")
        try:
            n = max(args.requests // 3, 2)
            print(f"  16 clients x {n} requests, greedy batching", flush=True)
            greedy = drive(python, server.port, observations, 16, n, tmp)
            print(f"    {json.dumps({k: v for k, v in greedy.items() if k not in ('latencies', 'model_ms')})}",
                  flush=True)
        finally:
            server.stop()
    for r in (*runs.values(), greedy):
        r.pop("latencies", None)
        r.pop("model_ms", None)
    bare_ms = statistics.median(bare)
    result = {
        "latency_p50_ms_c1": runs[1]["p50_ms"],
        "latency_p99_ms_c4": runs[4]["p99_ms"],
        "overhead_ratio_c1": runs[1]["p50_ms"] / bare_ms,
        "overhead_ratio_c1_vs_server_model_ms": runs[1]["p50_ms"] / runs[1]["server_model_ms_p50"],
        "throughput_rps_c16": runs[16]["rps"],
        "bare_latency_ms": bare_ms,
        "bare_rps": 1e3 / bare_ms,
        # The 16-client run against the bare rate measured right before and after it (load drifts).
        "bare_latency_ms_around_c16": statistics.median(bare_c16),
        "throughput_ratio_c16": runs[16]["rps"] * statistics.median(bare_c16) / 1e3,
        "runs": {f"c{c}": r for c, r in runs.items()},
        "server_batch_call_ms": call_ms,
        "bare_batch_ms": batch_ms["median"]["chunked"],
        "bare_batch_ms_unchunked": batch_ms["median"]["unchunked"],
        "bare_batch_ms_fastest": batch_ms["fastest"],
        "bare_batch_ms_per_request": {stat: {name: {b: ms / int(b) for b, ms in per.items()} for name, per in d.items()}
                                      for stat, d in batch_ms.items()},
        "bare_batch_load_avg": load_batch,
        "greedy_c16": greedy,
        "policy": {"dir": str(args.policy) if args.policy else "sim_tiny (built)", "history": policy.window_config.history,
                   "action_horizon": policy.window_config.action_horizon, "max_batch": args.max_batch,
                   "requests_per_client": args.requests},
        "host": {"cpu_count": os.cpu_count(), "load_avg_before": load_before, "load_avg_after": os.getloadavg()},
    }
    print(json.dumps({k: v for k, v in result.items() if not isinstance(v, dict)}, indent=1))
    if args.out:
        pathlib.Path(args.out).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
