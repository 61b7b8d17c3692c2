"""`psr serve`: a saved PSR-VLA policy behind openpi's websocket protocol, for robots running `openpi-client`.

    psr serve --policy POLICY_DIR [--host 127.0.0.1] [--port 8000] [--api-key KEY] [--max-batch N]
              [--batching measured|greedy] [--max-message-mb M] [--ensemble-decay M]
              [--knockout ft|effort|images[,...]]

The protocol is openpi's (`openpi_client.WebsocketClientPolicy` speaks it unchanged):

  connect     the server sends the policy metadata (one msgpack map: action shape, the observation keys
              and shapes, the history length and both history modes, the batch sizes, the size limit)
  request     one binary msgpack frame, arrays as `openpi_client.msgpack_numpy` encodes them
              (`psr_train.serve_wire`); the keys are `psr_train.serve_requests`'
  reply       {"actions": float32[k, J] in raw joint units, "server_timing": {"infer_ms", "prev_total_ms"
              (from the second request on, as openpi has it: the previous request's time from waiting
              for it to having sent its reply), "queue_ms", "model_ms", "batch_size"}};
              an `observe_only` frame gets {"history_frames": n, "server_timing": ...} and a bare reset
              {"reset": True, "history_frames": 0, "server_timing": ...}
  error       a text frame (the client raises it as a server error) naming the field, what was
              expected and what came; the connection stays open and so do the others
  GET /healthz  "OK" on the same port (no API key needed)

Sensor history, per connection: each connection holds its own `PSRPolicy.fork()` (an empty history and a
noise counter starting at 0; call n of a connection draws its flow noise from fold_in(rng, n), the saved
policy's key, so a connection's n-th chunk is what the saved policy's own n-th `infer` returns). A request
sends either the whole history (sensor keys float[n, C]; it replaces the connection's buffer) or one
frame (float[C]; pushed into the ring buffer of the last h frames, `observe_only` frames without
inference). A new connection or `{"reset": true}` starts an episode; its first frames are masked.

Temporal ensembling (`--ensemble-decay M`, `psr_train.temporal_ensemble`; off by default): each connection
also keeps a `TemporalEnsembler`, whose clock counts the connection's frames since its episode start (an
`observe_only` frame or an inference request: one control step each; a reset: step 0). The reply to an
inference request at step t is then the ensembled chunk: row i is the weighted mean, with weights exp(-M j)
(j = 0 the oldest), of the raw joint targets for step t + i of every chunk of this episode that covers it
(the new one included). A client that sends every control step's frame and executes the first R rows of
each reply therefore runs ACT's per-step ensemble. Whole-history requests keep no state between requests,
so with ensembling on they are refused (a bad request naming the flag); the metadata says
"temporal_ensemble": {"decay": M} (null when off).

Sensor knockout (`--knockout ft|effort|images[,...]`, `psr_train.knockout`; off by default): a robot whose
sensor died. Each connection keeps a `Knockout`: the first frame of an episode (after the connection opens or
a reset; a whole-history request's oldest row) latches the named streams, and every later frame of the
episode, observed or inferred, reaches the policy with those streams at the latched values (images: the
first camera frames). The metadata says "knockout": [stream, ...] ([] when off).

Concurrency: the event loop only decodes, checks and answers; observation preprocessing (image resize,
tokenization) runs in a small thread pool and every model call in the one inference thread of
`psr_train.serve_batcher.Batcher`, which batches the requests of all connections waiting together (up to
`--max-batch`, compiled and timed for every size it will use before the port opens; `--batching
measured` forms only the batches those timings say are faster than separate calls).

Security: binds loopback unless told otherwise; with `--api-key` (or PSR_SERVE_API_KEY) a websocket
handshake without the header `Authorization: Api-Key KEY` is refused (HTTP 401). msgpack only, no pickle;
frames over `--max-message-mb` are answered with an error (frames over twice that close the connection,
code 1009, before they are read).

As a subprocess (tests, benchmarks): `start_server(policy_dir, flags)` runs this program
(`python -m psr_train.serve`, the same flags as `psr serve`) on a free loopback port and returns a
`ServedPolicy` handle (its port, its output so far; `stop()` ends it).
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import dataclasses
import hmac
import http
import ipaddress
import logging
import os
import pathlib
import queue
import signal
import subprocess
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from psr_train.knockout import Knockout, add_knockout_flag, parse_knockout

from openpi_bridge.errors import ConfigError
from psr_jax.cli_types import positive_float, positive_int

log = logging.getLogger("psr.serve")
API_KEY_ENV = "PSR_SERVE_API_KEY"
DEFAULT_MAX_MESSAGE_MB = 8.0


class PolicyServer:
    """One loaded policy served on one port (see the module docstring)."""

    def __init__(self, policy: Any, *, policy_dir: str, max_batch: int, api_key: str | None,
                 max_message_bytes: int, batching: str = "measured", ensemble: Any = None,
                 knockout: Sequence[str] = ()):
        from psr_train.serve_batcher import Batcher
        from psr_train.serve_requests import RequestSpec

        from psr_jax.data.normalization import NORM_KEYS

        if max_message_bytes < 1:
            raise ValueError(f"max_message_bytes must be >= 1, got {max_message_bytes}")
        self.policy, self.api_key, self.max_message_bytes = policy, api_key, max_message_bytes
        self.ensemble = ensemble  # a temporal_ensemble.EnsembleConfig or None (off)
        self.knockout = parse_knockout(knockout)  # the streams stuck at each episode's first values; () off
        self.spec = RequestSpec.for_policy(policy)
        self.batcher = Batcher(policy, max_batch, batching)
        self._prep = concurrent.futures.ThreadPoolExecutor(max_workers=2, thread_name_prefix="psr-serve-prep")
        k = policy.window_config.action_horizon
        joints = policy.normalizer.task_stats(policy.task)[NORM_KEYS["action"]].num_channels
        self.metadata = {
            "server": "psr serve", "protocol": "openpi websocket (msgpack, openpi_client.msgpack_numpy arrays)",
            "policy": {"name": policy.name, "dir": policy_dir, "task": policy.task, "dtype": policy.dtype},
            "action_horizon": k, "action_dim": joints,
            "actions": {"dtype": "float32", "shape": [k, joints], "units": "raw joint targets"},
            # the space the model predicts in; replies are always absolute targets (PSRPolicy.finish)
            "delta_action_mask": policy.delta_action_mask.tolist(), "action_space": policy.action_space,
            **self.spec.metadata(),
            "max_batch": max_batch, "batch_sizes": list(self.batcher.sizes), "batching": batching,
            "max_message_bytes": max_message_bytes, "api_key_required": api_key is not None,
            "temporal_ensemble": None if ensemble is None else {"decay": ensemble.decay},
            "knockout": list(self.knockout),
        }

    # ------------------------------------------------------------------ start-up

    def warm_up(self, log_line: Callable[[str], None] = print) -> None:
        """Compiles and runs every batch size on a synthetic observation, then starts the inference thread."""
        h, w = self.policy.window_config.image_size
        obs: dict[str, Any] = {cam: np.zeros((h, w, 3), np.uint8) for cam in self.spec.cameras}
        obs |= {f: np.zeros(c, np.float32) for f, c in self.spec.channels.items()}
        batch, key = self.policy.fork().prepare(obs | {"prompt": "warm up"})
        log_line(f"compiling sample_actions for batch sizes {list(self.batcher.sizes)} (a long compile: "
                 "XLA takes tens of seconds per size on a CPU; the persistent cache makes restarts fast)")
        self.batcher.warm_up(batch, key, log=log_line)
        self.metadata["batch_call_ms"] = {str(size): ms for size, ms in self.batcher.cost_ms.items()}
        self.batcher.start()

    def close(self) -> None:
        self.batcher.close()
        self._prep.shutdown(wait=False, cancel_futures=True)

    # ------------------------------------------------------------------ HTTP: health check, API key

    def process_request(self, connection: Any, request: Any) -> Any:
        if request.path == "/healthz":
            return connection.respond(http.HTTPStatus.OK, "OK\n")
        if self.api_key is not None:
            got = request.headers.get("Authorization") or ""
            if not hmac.compare_digest(got.encode(), f"Api-Key {self.api_key}".encode()):
                what = "missing" if not got else "wrong"
                log.warning("refused %s: Authorization header %s", connection.remote_address, what)
                return connection.respond(http.HTTPStatus.UNAUTHORIZED,
                                          f"Authorization: Api-Key header {what} (this server needs --api-key's key)\n")
        return None

    # ------------------------------------------------------------------ websocket

    async def handler(self, websocket: Any) -> None:
        import websockets
        from psr_train.serve_wire import packb
        from psr_train.temporal_ensemble import TemporalEnsembler

        peer = websocket.remote_address
        log.info("connection from %s opened", peer)
        conn = self.policy.fork()  # this connection's history and noise counter
        ens = None if self.ensemble is None else TemporalEnsembler(self.ensemble)  # and its stored chunks
        knock = Knockout(self.knockout, self.spec.cameras) if self.knockout else None  # and its latched frame
        await websocket.send(packb(self.metadata))
        prev_total: float | None = None
        while True:
            start = time.monotonic()
            try:
                message = await websocket.recv()
            except websockets.ConnectionClosed:
                break
            reply = await self._answer(conn, ens, message, peer, knock)
            if isinstance(reply, dict):
                if prev_total is not None:
                    reply["server_timing"]["prev_total_ms"] = prev_total * 1e3
                reply = packb(reply)
            try:
                await websocket.send(reply)
            except websockets.ConnectionClosed:
                break
            prev_total = time.monotonic() - start
        log.info("connection from %s closed", peer)

    async def _answer(self, conn: Any, ens: Any, message: Any, peer: Any,
                      knock: Knockout | None = None) -> dict[str, Any] | str:
        """The reply to one frame: a dict (packed by the caller) or an error string. `ens`: the connection's
        `TemporalEnsembler` (None: ensembling off); `knock`: its `Knockout` (None: off)."""
        from psr_train.serve_requests import BadRequest, check_request
        from psr_train.serve_wire import WireError, unpackb

        try:
            if isinstance(message, str):
                raise BadRequest(f"expected a binary msgpack frame, got a text frame of {len(message)} chars")
            if len(message) > self.max_message_bytes:
                raise BadRequest(f"message of {len(message)} bytes exceeds the limit of "
                                 f"{self.max_message_bytes} bytes (--max-message-mb)")
            try:
                raw = unpackb(message)
            except WireError as e:
                raise BadRequest(f"{e}") from e
            req = check_request(self.spec, raw)
            if ens is not None and req.history == "whole":
                raise BadRequest("whole-history requests keep no state between requests, but --ensemble-decay "
                                 "ensembles this connection's chunks: send one frame per message (observe_only "
                                 "between chunk requests)")
            if req.reset or (req.task is not None and req.task != conn.task):
                conn.reset()  # a new episode (a new task's stats start an empty history)
                if ens is not None:
                    ens.reset()
                if knock is not None:
                    knock.reset()
            if req.task is not None:
                conn.task = req.task
            if req.kind == "reset":
                return {"reset": True, "history_frames": 0, "server_timing": {}}
            if req.kind == "observe":
                conn.observe(req.observation if knock is None else knock(req.observation))
                if ens is not None:
                    ens.observe()
                return {"history_frames": conn.history_frames, "server_timing": {}}
            t0 = time.monotonic()
            loop = asyncio.get_running_loop()
            batch, key = await loop.run_in_executor(self._prep, _prepare, conn, req, knock)
            try:
                normalized, timing = await asyncio.wrap_future(self.batcher.submit(batch, key))
            except BaseException:
                if ens is not None:  # the frame is in the history: count its step, as the history does
                    ens.observe()
                raise
            actions = conn.finish(normalized)["actions"]
            if ens is not None:  # on the absolute joint targets `finish` returns
                actions = ens.update(actions)
            return {"actions": np.asarray(actions, np.float32),
                    "server_timing": {"infer_ms": (time.monotonic() - t0) * 1e3, **timing}}
        except BadRequest as e:
            log.info("bad request from %s: %s", peer, e)
            return f"bad request: {e}"
        except Exception as e:  # the server's own failure: say so, keep serving
            log.error("error answering %s:\n%s", peer, traceback.format_exc())
            return f"internal server error: {type(e).__name__}: {e}"

    async def serve(self, host: str, port: int, on_ready: Callable[[int], None]) -> None:
        """Serves until SIGINT / SIGTERM; `on_ready(port)` once listening (port 0 picks a free one)."""
        from websockets.asyncio.server import serve

        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        async with serve(self.handler, host, port, compression=None, max_size=2 * self.max_message_bytes,
                         process_request=self.process_request) as server:
            on_ready(server.sockets[0].getsockname()[1])
            await stop.wait()


def _prepare(conn: Any, req: Any, knock: Knockout | None = None) -> tuple[Any, Any]:
    """A checked inference request -> `conn.prepare` (batch-of-1 input, noise key); whole-history
    requests first replace the connection's buffer with the history sent. Every frame goes through the
    connection's `knock` (if any), oldest first."""
    from psr_train.policy import SENSOR_FIELDS

    def stuck(frame: dict[str, Any]) -> dict[str, Any]:
        return frame if knock is None else knock(frame)

    obs = req.observation
    if req.history == "whole":
        conn.reset()
        for i in range(obs["ft"].shape[0] - 1):
            conn.observe(stuck({f: obs[f][i] for f in SENSOR_FIELDS}))
        obs = obs | {f: obs[f][-1] for f in SENSOR_FIELDS}
    return conn.prepare(stuck(obs))


# -------------------------------------------------------------------------------------------------
# CLI


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _port(value: str) -> int:
    n = int(value)
    if not 0 <= n <= 65535:
        raise argparse.ArgumentTypeError(f"must be in 0..65535, got {n}")
    return n


def _run(args: argparse.Namespace) -> int:
    from psr_train.policy import PolicyFormatError, load_policy
    from psr_train.temporal_ensemble import config_from_flag

    from openpi_bridge.checkpoint import CheckpointMismatchError

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s", stream=sys.stderr)
    logging.getLogger("websockets").setLevel(logging.WARNING)
    api_key = args.api_key if args.api_key is not None else os.environ.get(API_KEY_ENV) or None
    try:
        knockout = parse_knockout(args.knockout)  # a wrong name: one line, before the policy loads
    except ConfigError as e:
        print(f"psr serve: {e}", file=sys.stderr)
        return 2
    print(f"psr serve: loading policy {args.policy}", flush=True)
    try:
        policy = load_policy(args.policy, dtype=args.dtype)  # None: the policy's own dtype
    except (FileNotFoundError, PolicyFormatError, CheckpointMismatchError) as e:
        print(f"psr serve: {e}", file=sys.stderr)
        return 2
    print(f"psr serve: {policy.name} policy in {policy.dtype}", flush=True)
    ensemble = config_from_flag(args.ensemble_decay)
    server = PolicyServer(policy, policy_dir=str(args.policy), max_batch=args.max_batch, api_key=api_key,
                          max_message_bytes=int(args.max_message_mb * 2**20), batching=args.batching,
                          ensemble=ensemble, knockout=knockout)
    server.warm_up(lambda s: print(f"psr serve: {s}", flush=True))
    if not _is_loopback(args.host) and api_key is None:
        print(f"psr serve: warning: listening on {args.host}, beyond this machine, without --api-key", flush=True)

    def ready(port: int) -> None:
        print(f"psr serve: serving {policy.task} policy on ws://{args.host}:{port} (health check "
              f"http://{args.host}:{port}/healthz); max batch {args.max_batch}"
              f"{', API key required' if api_key else ''}"
              f"{'' if ensemble is None else f', temporal ensembling m={ensemble.decay:g}'}"
              f"{'' if not knockout else ', knockout ' + ','.join(knockout)}", flush=True)

    try:
        asyncio.run(server.serve(args.host, args.port, ready))
    except OSError as e:  # e.g. the port is taken
        print(f"psr serve: cannot listen on {args.host}:{args.port}: {e}", file=sys.stderr)
        return 2
    finally:
        server.close()
    print(f"psr serve: stopped after {server.batcher.stats.requests} inference requests in "
          f"{server.batcher.stats.calls} model calls", flush=True)
    return 0


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("serve", help="serve a saved policy over openpi's websocket protocol",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of `psr serve` (and of `python -m psr_train.serve`)."""
    from psr_train.temporal_ensemble import add_ensemble_flag

    p.add_argument("--policy", required=True, metavar="POLICY_DIR", help="a saved policy (psr demo writes OUT/policy)")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback only)")
    p.add_argument("--port", type=_port, default=8000, help="port (0: any free port, printed when ready)")
    p.add_argument("--api-key", default=None, help=f"require 'Authorization: Api-Key KEY' (default ${API_KEY_ENV})")
    p.add_argument("--max-batch", type=positive_int, default=8, help="most requests batched into one model call")
    p.add_argument("--batching", choices=("measured", "greedy"), default="measured",
                   help="measured: batch only where the warm-up timings say it is faster; greedy: every "
                        "request waiting (see psr_train.serve_batcher)")
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default=None,
                   help="run the policy in this dtype (default: the dtype it was saved in, policy.json)")
    p.add_argument("--max-message-mb", type=positive_float, default=DEFAULT_MAX_MESSAGE_MB,
                   help="largest request frame answered (MiB); frames over twice this close the connection")
    add_ensemble_flag(p, "; per connection, needs one frame per message")
    add_knockout_flag(p, "; per connection, latched at its first frame after a connect or reset")
    p.set_defaults(func=_run)


def main(argv: Sequence[str] | None = None) -> int:
    """`python -m psr_train.serve FLAGS`: the program `psr serve FLAGS` runs, without the `psr` entry point
    above this package (what `start_server` launches)."""
    parser = argparse.ArgumentParser(prog="psr serve", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    return _run(parser.parse_args(argv))


@dataclasses.dataclass
class ServedPolicy:
    """A running serve subprocess (`start_server`): its port on 127.0.0.1 and every line it has printed
    (stdout and stderr, read on by a thread while it runs)."""

    proc: subprocess.Popen
    port: int
    log: list[str]

    def tail(self, lines: int = 40) -> str:
        return "".join(self.log[-lines:])

    def stop(self, timeout_s: float = 60) -> int:
        """SIGTERM (the server closes its connections and exits 0), killed after `timeout_s`; its exit code."""
        self.proc.terminate()
        try:
            self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        return self.proc.returncode


class ServeStartError(RuntimeError):
    """The serve subprocess exited, or did not print its port in time (the message ends with its output)."""


def start_server(policy_dir: str | os.PathLike, flags: Sequence[str] = (), *, timeout_s: float = 600,
                 echo: Callable[[str], None] | None = None) -> ServedPolicy:
    """The saved policy at `policy_dir` served with `flags` (those of `psr serve`) by a subprocess on a free
    loopback port, returned once it listens (after its warm-up compiles). `echo` gets each of its
    `psr serve: ...` progress lines while it starts."""
    cmd = [sys.executable, "-m", "psr_train.serve", "--policy", str(pathlib.Path(policy_dir)), "--port", "0", *flags]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: queue.Queue[str] = queue.Queue()
    output: list[str] = []

    def pump() -> None:  # keeps reading after start-up, so that a full pipe never blocks the server
        for line in proc.stdout:
            output.append(line)
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            line = lines.get(timeout=1)
        except queue.Empty:
            continue
        if echo is not None and line.startswith("psr serve:"):
            echo(line.rstrip())
        if "serving" in line and "ws://127.0.0.1:" in line:
            return ServedPolicy(proc, int(line.split("ws://127.0.0.1:")[1].split()[0]), output)
    proc.kill()
    proc.wait()
    raise ServeStartError("psr serve did not come up:\n" + "".join(output[-40:]))


if __name__ == "__main__":
    sys.exit(main())
