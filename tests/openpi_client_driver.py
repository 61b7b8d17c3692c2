"""Drives `psr serve` with the real `openpi-client` package; runs in the client's own virtualenv (numpy<2).

    python openpi_client_driver.py --port P --requests IN.npz --out OUT.json [--clients N] [--api-key KEY]
                                   [--broker K]

IN.npz holds arrays named "c{j}/r{i}/{key}": client j's i-th request (0-d str arrays become str, 0-d bool
arrays bool, as a robot script would send them; a "__raw__" uint8 array is sent as the raw frame bytes,
bypassing the client's packer). Each client connects with `WebsocketClientPolicy` (with `api_key` if
given) and sends its requests in order; the clients start each request together (a barrier). With
`--broker K` each client wraps its policy in `ActionChunkBroker(policy, K)` and calls `infer` once per
request, recording the step's action row. OUT.json: {"metadata": [...], "replies": [[...] per client]},
a reply being {"error": str} (the server's text frame, raised by the client) or the decoded dict with
arrays as lists; a failed connection is {"connect_error": "Type: message"}.
"""

from __future__ import annotations

import argparse
import collections
import json
import threading

import numpy as np
from openpi_client import action_chunk_broker, msgpack_numpy, websocket_client_policy


def _plain(x):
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
    p = argparse.ArgumentParser()
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--requests", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--clients", type=int, default=None)
    p.add_argument("--api-key", default=None)
    p.add_argument("--broker", type=int, default=None)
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
        for i in range(rounds):
            barrier.wait()
            if i >= len(plans[j]):
                continue
            req = plans[j][i]
            try:
                if "__raw__" in req:
                    policy._ws.send(req["__raw__"].tobytes())
                    reply = policy._ws.recv()
                    if isinstance(reply, str):
                        raise RuntimeError(f"Error in inference server:\n{reply}")
                    reply = msgpack_numpy.unpackb(reply)
                else:
                    reply = agent.infer(req)
                replies[j].append(_plain(reply))
            except RuntimeError as e:
                replies[j].append({"error": str(e)})
        policy._ws.close()

    threads = [threading.Thread(target=run, args=(j,)) for j in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    with open(args.out, "w") as f:
        json.dump({"metadata": metadata, "replies": replies}, f)


if __name__ == "__main__":
    main()
