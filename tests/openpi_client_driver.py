"""Drives `psr serve` with the real `openpi-client` package; runs in the client's own virtualenv (numpy<2).

    python openpi_client_driver.py --port P --requests IN.npz --out OUT.json [--clients N] [--api-key KEY]
                                   [--broker K] [--no-barrier]

IN.npz holds arrays named "c{j}/r{i}/{key}": client j's i-th request (0-d str arrays become str, 0-d bool
arrays bool, as a robot script would send them; a "__raw__" uint8 array is sent as the raw frame bytes,
bypassing the client's packer). Each client connects with `WebsocketClientPolicy` (with `api_key` if
given) and sends its requests in order; the clients start each request together (a barrier; with
`--no-barrier` each sends its next request as soon as its reply came, a closed loop per client). With
`--broker K` each client wraps its policy in `ActionChunkBroker(policy, K)` and calls `infer` once per
request, recording the step's action row. OUT.json: {"metadata": [...], "replies": [[...] per client],
"wall_s": s from the first request to the last reply}, a reply being {"error": str} (the server's text
frame, raised by the client) or the decoded dict with arrays as lists, each with "client_ms" (the
`infer` call as the client timed it); a failed connection is {"connect_error": "Type: message"}.

`ensure_client_venv()` (stdlib only, run from the project's interpreter) makes that virtualenv.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import pathlib
import shutil
import subprocess
import sys
import threading
import time

OPENPI_CLIENT = "openpi-client==0.1.2"
CLIENT_EXTRA = "typing_extensions>=4.0"  # openpi-client 0.1.2 imports it without declaring it


def client_env() -> dict[str, str]:
    """The environment for the client's interpreter: none of the project's import paths."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
    return env | {"PYTHONNOUSERSITE": "1"}


def ensure_client_venv() -> pathlib.Path:
    """The python of a virtualenv holding `OPENPI_CLIENT`, under the user cache dir, keyed by the client
    version, reused when it works; RuntimeError (with pip's output) if it cannot be made."""
    cache = pathlib.Path(os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache") / "psr-jax"
    venv = cache / OPENPI_CLIENT.replace("==", "-")
    python = venv / "bin" / "python"
    probe = [str(python), "-c", "import openpi_client.websocket_client_policy, openpi_client.action_chunk_broker"]
    if python.exists() and subprocess.run(probe, env=client_env(), capture_output=True, timeout=60).returncode == 0:
        return python
    tmp = cache / f".{venv.name}.tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    cache.mkdir(parents=True, exist_ok=True)
    subprocess.run([sys.executable, "-m", "venv", str(tmp)], check=True, timeout=300)
    pip = subprocess.run([str(tmp / "bin" / "python"), "-m", "pip", "install", "-q", "--disable-pip-version-check",
                          OPENPI_CLIENT, CLIENT_EXTRA], env=client_env(), capture_output=True, text=True, timeout=600)
    if pip.returncode != 0:
        shutil.rmtree(tmp, ignore_errors=True)
        raise RuntimeError(f"could not install {OPENPI_CLIENT} into a virtualenv:\n{pip.stderr[-3000:]}")
    shutil.rmtree(venv, ignore_errors=True)
    os.replace(tmp, venv)  # bin/python is a link, so the moved environment works (its scripts' shebangs do not)
    subprocess.run(probe, env=client_env(), check=True, timeout=60)
    return python


def _plain(x):
    import numpy as np

    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def _requests(path):
    import numpy as np

    data = np.load(path, allow_pickle=False)
    per_client = collections.defaultdict(lambda: collections.defaultdict(dict))
    for name in data.files:
        client, req, key = name.split("/", 2)
        x = data[name]
        if x.ndim == 0 and x.dtype.kind == "U":
            x = str(x)
        elif x.ndim == 0 and x.dtype == np.bool_:
            x = bool(x)
        per_client[int(client[1:])][int(req[1:])][key] = x
    return [[reqs[i] for i in sorted(reqs)] for _, reqs in sorted(per_client.items())]


def main():
    from openpi_client import action_chunk_broker, msgpack_numpy, websocket_client_policy

    p = argparse.ArgumentParser()
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--requests", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--clients", type=int, default=None)
    p.add_argument("--api-key", default=None)
    p.add_argument("--broker", type=int, default=None)
    p.add_argument("--no-barrier", action="store_true")
    args = p.parse_args()
    plans = _requests(args.requests)
    n = args.clients or len(plans)
    plans = (plans * n)[:n]
    rounds = max(len(plan) for plan in plans)
    barrier = threading.Barrier(n, timeout=120)
    metadata, replies = [None] * n, [[] for _ in range(n)]

    def run(j):
        try:
            policy = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=args.port,
                                                                    api_key=args.api_key)
        except Exception as e:  # the refusal a test expects, e.g. a wrong API key
            replies[j].append({"connect_error": f"{type(e).__name__}: {e}"})
            barrier.abort()
            return
        metadata[j] = _plain(policy.get_server_metadata())
        agent = action_chunk_broker.ActionChunkBroker(policy, args.broker) if args.broker else policy
        if args.no_barrier:
            barrier.wait()  # connected: start together
        for i in range(rounds):
            if not args.no_barrier:
                barrier.wait()
            if i >= len(plans[j]):
                continue
            req = plans[j][i]
            t0 = time.perf_counter()
            try:
                if "__raw__" in req:
                    policy._ws.send(req["__raw__"].tobytes())
                    reply = policy._ws.recv()
                    if isinstance(reply, str):
                        raise RuntimeError(f"Error in inference server:\n{reply}")
                    reply = msgpack_numpy.unpackb(reply)
                else:
                    reply = agent.infer(req)
                replies[j].append(_plain(reply) | {"client_ms": (time.perf_counter() - t0) * 1e3})
            except RuntimeError as e:
                replies[j].append({"error": str(e)})
        policy._ws.close()

    threads = [threading.Thread(target=run, args=(j,)) for j in range(n)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    with open(args.out, "w") as f:
        json.dump({"metadata": metadata, "replies": replies, "wall_s": time.perf_counter() - t0}, f)


if __name__ == "__main__":
    main()
