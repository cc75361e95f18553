"""A policy server: one accelerator host runs the model for robots too small to (`python -m nomad_jax.serve`).

The robot keeps everything that is its own (the context queue, the map, the noise, crop and resize:
frames travel at the model's size) and sends the graph calls a tick makes (`runtime.remote.RemoteGraphs`,
the same interface as the JAX and ONNX Runtime graphs), so `Policy`, `RobotLoop`, the ROS 2 node and the
simulator run unchanged against `ws://HOST:PORT`. Messages are `nomad_jax.wire`'s.

- A connection opens with the client's token (None where none is required) and the server's hello (the
  model config, normalisation, deployment, the graphs' K, steps and abilities). Binding another address
  than loopback requires a token, and a wrong or missing one is refused without detail.
- Requests from several robots that arrive within `max_wait_s` of each other are batched, up to
  `max_batch`, into one device call per (graph, input shapes) on JAX graphs (`JaxGraphs.batched`); other
  graphs (ONNX Runtime, StableHLO) run them one after the other. Nothing of one robot is kept between
  calls, so robots never share state.
- A malformed, oversized or wrong-shape request gets an error reply; the server keeps serving.
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import hmac
import ipaddress
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from nomad_jax import wire
from nomad_jax.runtime.interface import METHODS, as_outputs, shape, sizes

log = logging.getLogger(__name__)

MAX_FRAMES, MAX_GOALS, MAX_SAMPLES = 64, 256, 256  # per request: a tick's, with room
REFUSED = "refused"  # all a client with a wrong token learns


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def input_shapes(graphs) -> dict:
    """name -> (dtype, shape with None for a free size) of every input the methods take, for `graphs`'
    model: frames at the model's size, its context length and width, its horizon and steps, its K where
    the graphs fix one (`interface.GRAPHS`)."""
    known = sizes(graphs.config, graphs.num_steps, graphs.num_samples)
    return {name: (dtype, shape(s, known)) for g in METHODS.values() for name, dtype, s in g.inputs}


def check_request(method, arrays: dict, shapes: dict) -> tuple:
    """The inputs of `method` in order, each checked against `shapes`; ValueError naming the first wrong one."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; one of {', '.join(METHODS)}")
    names = METHODS[method].input_names
    if set(arrays) != set(names):
        raise ValueError(f"{method} takes {', '.join(names)}, got {', '.join(sorted(arrays)) or 'nothing'}")
    out = []
    for name in names:
        a, (dtype, want) = arrays[name], shapes[name]
        if str(a.dtype) != dtype or a.ndim != len(want) or any(s is not None and s != d for s, d in zip(want, a.shape)):
            text = "(" + ", ".join("N" if s is None else str(s) for s in want) + ")"
            raise ValueError(f"{method}: {name} must be {dtype} {text}, got {a.dtype} {tuple(a.shape)}")
        out.append(a)
    most = {"frames": MAX_FRAMES, "goals": MAX_GOALS, "init_noise": MAX_SAMPLES}
    for name, n in most.items():
        if name in arrays and arrays[name].shape[0] > n:
            raise ValueError(f"{method}: {name} holds {arrays[name].shape[0]}, more than {n} per request")
    if "goals" in arrays and arrays["goals"].shape[0] != arrays["goal_mask"].shape[0]:
        raise ValueError(f"{method}: goals and goal_mask differ in length")
    if "step_noise" in arrays and arrays["step_noise"].shape[1:] != arrays["init_noise"].shape:
        raise ValueError(f"{method}: step_noise must be (steps,) + init_noise's shape")
    return tuple(out)


def _outputs(method: str, result) -> dict[str, np.ndarray]:
    return {name: np.asarray(r) for name, r in zip(METHODS[method].outputs, as_outputs(result))}


@dataclasses.dataclass
class Stats:
    """What the server did: requests answered and refused, and the batch sizes it formed."""

    requests: int = 0
    errors: int = 0
    refused_connections: int = 0
    batches: collections.Counter = dataclasses.field(default_factory=collections.Counter)  # size -> device calls
    device_s: collections.Counter = dataclasses.field(default_factory=collections.Counter)  # size -> seconds in them

    def to_dict(self) -> dict:
        return {"requests": self.requests, "errors": self.errors, "refused_connections": self.refused_connections,
                "batches": {str(k): v for k, v in sorted(self.batches.items())},
                "device_s": {str(k): round(v, 4) for k, v in sorted(self.device_s.items())}}


class PolicyServer:
    """Serves `graphs` (`JaxGraphs`, `OnnxGraphs`, `StableHLOGraphs`) with its normalisation and deployment."""

    def __init__(self, graphs, normalization, deployment, *, token: str | None = None, max_batch: int = 8,
                 max_wait_s: float = 0.004, max_bytes: int = wire.MAX_BYTES):
        if max_batch < 1 or max_wait_s < 0:
            raise ValueError(f"max_batch must be >= 1 and max_wait_s >= 0, got {max_batch}, {max_wait_s}")
        self.graphs, self.token, self.max_batch, self.max_wait_s, self.max_bytes = \
            graphs, token, max_batch, max_wait_s, max_bytes
        self.shapes = input_shapes(graphs)
        self.stats = Stats()
        self.hello = wire.encode({"hello": {
            "model": graphs.config.to_dict(), "normalization": normalization.to_dict(),
            "deployment": deployment.to_dict(), "num_samples": graphs.num_samples, "num_steps": graphs.num_steps,
            "guides": bool(getattr(graphs, "guides", False)), "caches_frames": bool(getattr(graphs, "caches_frames", False)),
            "backend": f"server:{getattr(graphs, 'backend', type(graphs).__name__)}"}})
        self._batched = bool(getattr(graphs, "batches", False))
        self._device = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy-device")  # one call at a time
        self._queue: asyncio.Queue | None = None

    # -- the device side -----------------------------------------------------------------------------
    def _run(self, method: str, group: list[tuple]) -> list[dict]:
        """One device call for a group of same-shaped requests (or one call each where unbatchable)."""
        t0 = time.perf_counter()
        self.stats.batches[len(group)] += 1
        if len(group) == 1 or not self._batched:
            out = [_outputs(method, getattr(self.graphs, method)(*inputs)) for inputs in group]
        else:
            stacked = _outputs(method, self.graphs.batched(method)(*(np.stack(parts) for parts in zip(*group))))
            out = [{n: a[i] for n, a in stacked.items()} for i in range(len(group))]
        self.stats.device_s[len(group)] += time.perf_counter() - t0
        return out

    async def _batcher(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            first = await self._queue.get()
            pending, deadline = [first], loop.time() + self.max_wait_s
            while len(pending) < self.max_batch:
                left = deadline - loop.time()
                if left <= 0:
                    break
                try:
                    pending.append(await asyncio.wait_for(self._queue.get(), left))
                except asyncio.TimeoutError:
                    break
            groups = collections.defaultdict(list)
            for method, inputs, fut in pending:
                key = (method, tuple((a.dtype.str, a.shape) for a in inputs)) if self._batched else id(fut)
                groups[key].append((method, inputs, fut))
            for items in groups.values():
                method = items[0][0]
                try:
                    results = await loop.run_in_executor(self._device, self._run, method, [i for _, i, _ in items])
                except Exception as e:  # the graphs failed: every request of the group is told
                    for _, _, fut in items:
                        if not fut.done():
                            fut.set_exception(e)
                    continue
                for (_, _, fut), r in zip(items, results):
                    if not fut.done():
                        fut.set_result(r)

    # -- the connections -----------------------------------------------------------------------------
    async def _authorised(self, ws) -> bool:
        """A connection opens with the client's {"token"} (None where the server needs none)."""
        try:
            fields, _ = wire.decode(await asyncio.wait_for(ws.recv(), 5.0), 4096)
            given = fields.get("token")
            ok = self.token is None or (isinstance(given, str) and hmac.compare_digest(given.encode(),
                                                                                        self.token.encode()))
        except (wire.WireError, asyncio.TimeoutError, UnicodeError):
            ok = False
        if not ok:
            self.stats.refused_connections += 1
            await ws.send(wire.encode({"error": REFUSED}))
            await ws.close(1008, REFUSED)
        return ok

    async def _connection(self, ws) -> None:
        import websockets

        try:
            if not await self._authorised(ws):
                return
            await ws.send(self.hello)
            async for message in ws:
                rid = None
                try:
                    fields, arrays = wire.decode(message, self.max_bytes)
                    rid = fields.get("id")
                    if fields.get("method") == "stats":  # what the server did so far (`bench serve`)
                        await ws.send(wire.encode({"id": rid, "stats": self.stats.to_dict()}))
                        continue
                    inputs = check_request(fields.get("method"), arrays, self.shapes)
                    fut = asyncio.get_running_loop().create_future()
                    await self._queue.put((fields["method"], inputs, fut))
                    reply = wire.encode({"id": rid}, await fut)
                    self.stats.requests += 1
                except Exception as e:  # a bad request, or the graphs failed on it: said, and serving goes on
                    self.stats.errors += 1
                    reply = wire.encode({"id": rid, "error": str(e) or type(e).__name__})
                await ws.send(reply)
        except websockets.ConnectionClosed:
            pass

    async def serve(self, host: str, port: int, ready: threading.Event | None = None, stop: asyncio.Event | None = None):
        """Serves until `stop` is set (forever without one); sets `ready` once listening, with `self.port`."""
        import websockets

        if not is_loopback(host) and not self.token:
            raise ValueError(f"--host {host}: serving beyond this machine needs a token (--token-file, or "
                             "$NOMAD_SERVER_TOKEN); without one the server binds 127.0.0.1 only")
        self._queue = asyncio.Queue()
        batcher = asyncio.create_task(self._batcher())
        async with websockets.serve(self._connection, host, port, max_size=self.max_bytes,
                                    compression=None) as server:
            self.port = server.sockets[0].getsockname()[1]
            log.info("serving %s on ws://%s:%d", type(self.graphs).__name__, host, self.port)
            if ready is not None:
                ready.set()
            await (stop.wait() if stop is not None else asyncio.Future())
        batcher.cancel()


class ServerThread:
    """A `PolicyServer` on its own event loop in a background thread (tests, `bench serve`): started on
    `host` at a free port (or `port`), stopped by `close`."""

    def __init__(self, server: PolicyServer, host: str = "127.0.0.1", port: int = 0):
        self.server, self._ready, self.error = server, threading.Event(), None
        self._loop = asyncio.new_event_loop()
        self._stop = asyncio.Event()

        def main():
            asyncio.set_event_loop(self._loop)
            try:
                self._loop.run_until_complete(server.serve(host, port, self._ready, self._stop))
            except BaseException as e:  # noqa: BLE001 (handed to the starting thread)
                self.error = e
                self._ready.set()

        self._thread = threading.Thread(target=main, name="policy-server", daemon=True)
        self._thread.start()
        self._ready.wait(30)
        if self.error is not None:
            raise self.error
        self.url = f"ws://{host}:{server.port}"

    def close(self) -> None:
        self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10)
