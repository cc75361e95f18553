"""`RemoteGraphs`: the model's graphs on a policy server (`nomad_jax.serving`), for a robot that cannot run
them itself. The same interface as `JaxGraphs` and `OnnxGraphs`, so `Policy.from_checkpoint("ws://HOST:PORT")`
drives `RobotLoop`, the ROS 2 node and the simulator unchanged; everything else stays on the robot.

Faults never drive the base: a call the server does not answer within `timeout_s` (the deployment's tick,
by default), a dropped connection or a server that is down raise `PolicyUnavailable`, on which
`RobotLoop` commands the stop for that tick. The next call reconnects, backing off from 0.1 s to 2 s
between tries while the server stays away; an answer that comes late is dropped, never used for a later
tick. Needs `websockets` (in the `[robot]` extra) and NumPy.
"""

from __future__ import annotations

import itertools
import os
import time

import numpy as np

from nomad_jax import wire
from nomad_jax.config import ModelConfig, Normalization
from nomad_jax.deployment import DeploymentConfig
from nomad_jax.runtime.interface import METHODS

TOKEN_ENV = "NOMAD_SERVER_TOKEN"
BACKOFF_S = (0.1, 2.0)  # first and longest wait between reconnection tries


class PolicyUnavailable(RuntimeError):
    """The policy server did not answer in time, or cannot be reached: this tick has no action."""


def is_server_url(path) -> bool:
    return isinstance(path, str) and path.startswith(("ws://", "wss://"))


class RemoteGraphs:
    """The graphs of the model a policy server at `url` serves. `token`: the server's (default
    $NOMAD_SERVER_TOKEN). The first connection is made here: an unreachable server or a refused token
    is an error at start, not a stopped robot."""

    def __init__(self, url: str, token: str | None = None, timeout_s: float | None = None,
                 connect_timeout_s: float = 5.0):
        self.url, self.token = url, token if token is not None else os.environ.get(TOKEN_ENV)
        self.connect_timeout_s, self._ws, self._ids = connect_timeout_s, None, itertools.count()
        self._wait, self._next_try = BACKOFF_S[0], 0.0
        try:
            hello = self._connect()
        except PolicyUnavailable as e:
            raise ValueError(f"--checkpoint {url}: {e}") from None
        self.config = ModelConfig.from_dict(hello["model"])
        self.normalization = Normalization.from_dict(hello["normalization"])
        self.deployment = DeploymentConfig.from_dict(hello["deployment"])
        self.num_samples, self.num_steps = hello["num_samples"], int(hello["num_steps"])
        self.guides, self.caches_frames, self.backend = bool(hello["guides"]), bool(hello["caches_frames"]), hello["backend"]
        self.weights_version = 0
        self.timeout_s = self.deployment.profile.dt if timeout_s is None else float(timeout_s)

    # -- the link ------------------------------------------------------------------------------------
    def _connect(self) -> dict:
        from websockets.exceptions import InvalidHandshake, WebSocketException
        from websockets.sync.client import connect

        try:
            ws = connect(self.url, open_timeout=self.connect_timeout_s, max_size=wire.MAX_BYTES, compression=None)
        except (OSError, TimeoutError, InvalidHandshake, WebSocketException) as e:
            raise PolicyUnavailable(f"cannot reach the policy server at {self.url} ({type(e).__name__}: {e})") from None
        try:
            ws.send(wire.encode({"token": self.token}))
            fields, _ = wire.decode(ws.recv(timeout=self.connect_timeout_s))
        except (OSError, TimeoutError, WebSocketException, wire.WireError) as e:
            ws.close()
            raise PolicyUnavailable(f"the policy server at {self.url} did not say hello ({type(e).__name__})") from None
        if "hello" not in fields:
            ws.close()
            raise ValueError(f"the policy server at {self.url} refused this client (its token: ${TOKEN_ENV})")
        self._ws = ws
        return fields["hello"]

    def _drop(self, why: str) -> PolicyUnavailable:
        if self._ws is not None:
            self._ws.close()
        self._ws = None
        self._next_try = time.monotonic() + self._wait
        self._wait = min(self._wait * 2, BACKOFF_S[1])
        return PolicyUnavailable(why)

    def call(self, method: str, **arrays) -> dict[str, np.ndarray]:
        """One graph call on the server: its outputs by name. PolicyUnavailable where there is no answer in
        `timeout_s`; ValueError where the server refused the request."""
        fields, out = self._request({"method": method}, arrays)
        if "error" in fields:
            raise ValueError(f"the policy server refused {method}: {fields['error']}")
        return {k: np.array(v) for k, v in out.items()}

    def _request(self, fields: dict, arrays: dict) -> tuple[dict, dict]:
        """Sends one request (reconnecting first where the link was lost, unless backing off) and waits
        `timeout_s` for its answer (an earlier request's late answer dropped)."""
        from websockets.exceptions import WebSocketException

        if self._ws is None:
            if time.monotonic() < self._next_try:
                raise PolicyUnavailable(f"the policy server at {self.url} is away; next try in "
                                        f"{self._next_try - time.monotonic():.1f} s")
            try:
                self._connect()
            except PolicyUnavailable as e:
                raise self._drop(str(e)) from None
        rid = next(self._ids)
        deadline = time.monotonic() + self.timeout_s
        try:
            self._ws.send(wire.encode({"id": rid, **fields}, arrays))
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                got, out = wire.decode(self._ws.recv(timeout=left))
                if got.get("id") == rid:
                    break
        except TimeoutError:
            raise PolicyUnavailable(f"the policy server at {self.url} did not answer {fields.get('method')} within "
                                    f"{self.timeout_s * 1e3:.0f} ms (the tick's budget)") from None
        except (OSError, WebSocketException, wire.WireError) as e:
            raise self._drop(f"the link to the policy server at {self.url} failed ({type(e).__name__})") from None
        self._wait = BACKOFF_S[0]
        return got, out

    def server_stats(self) -> dict:
        """The server's counts so far: requests, errors, refused connections, batches by size."""
        return self._request({"method": "stats"}, {})[0]["stats"]

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    # -- the graphs' interface (`interface.METHODS`) --------------------------------------------------
    def _run(self, method: str, *inputs) -> tuple:
        g = METHODS[method]
        out = self.call(method, **g.feed(inputs))
        return tuple(out[n] for n in g.outputs)

    def frame_tokens(self, frames):
        return self._run("frame_tokens", frames)[0]

    def encode_tokens(self, tokens, current, goals, goal_mask):
        return self._run("encode_tokens", tokens, current, goals, goal_mask)

    def undirected_context(self, tokens):
        return self._run("undirected_context", tokens)[0]

    def explore_tokens(self, tokens, init, z):
        return self._run("explore_tokens", tokens, init, z)[0]

    def encode(self, obs, goals, goal_mask):
        return self._run("encode", obs, goals, goal_mask)

    def sample(self, context, init, z):
        return self._run("sample", context, init, z)[0]

    def sample_guided(self, shown, hidden, guidance, init, z):
        return self._run("sample_guided", shown, hidden, guidance, init, z)[0]

    def explore(self, obs, init, z):
        return self._run("explore", obs, init, z)[0]
