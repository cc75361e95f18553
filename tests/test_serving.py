"""The policy server (`nomad_jax.serving`, `python -m nomad_jax.serve`) and its robot side
(`runtime.remote.RemoteGraphs`): robots get the local policy's ticks, batched together; a dropped link,
a restart or a slow server stops the robot for the tick, never drives it on a stale action; a bad message
is answered and serving goes on; a token is required off loopback and a wrong one learns nothing."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytest.importorskip("websockets")
jax = pytest.importorskip("jax")

from nomad_jax import wire  # noqa: E402
from nomad_jax.runtime.interface import METHODS  # noqa: E402

H, W = 120, 160  # camera frames (the robot crops and resizes them to the model's size)


@pytest.fixture(scope="module")
def local(tiny_dir):
    from nomad_jax.runtime.policy import Policy

    return Policy.from_checkpoint(str(tiny_dir), seed=5)


def _server(local, **kw):
    from nomad_jax.serving import PolicyServer, ServerThread

    port = kw.pop("port", 0)
    graphs = kw.pop("graphs", local.graphs)
    return ServerThread(PolicyServer(graphs, local.norm, local.deployment, **kw), port=port)


def _frames(n, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, H, W, 3), np.uint8)


def _ticks(policy, frames, goals):
    out = []
    for i, f in enumerate(frames):
        policy.observe(f, t=i * 0.25)
        out.append(policy.explore().trajectories)
        out.append(policy.navigate(goals).trajectories)
    return out


def test_two_robots_get_the_local_policys_ticks_batched_together(local, tiny_dir):
    """Two robots tick at once through one server: their explore and navigate trajectories are the local
    policy's on the same frames and noise, and the server formed batches of both robots' calls."""
    from nomad_jax.runtime.policy import Policy

    srv = _server(local, max_wait_s=0.05)
    try:
        frames, goals = _frames(5), _frames(3, seed=1)
        want = _ticks(Policy.from_checkpoint(str(tiny_dir), seed=5), frames, goals)
        robots = [Policy.from_checkpoint(srv.url, seed=5) for _ in range(2)]
        assert robots[0].graphs.backend.startswith("server:jax") and robots[0].deployment == local.deployment
        for r in robots:
            r.graphs.timeout_s = 60.0  # the first batched calls compile
        got, barrier = [None, None], threading.Barrier(2)

        def drive(i):
            barrier.wait()
            got[i] = _ticks(robots[i], frames, goals)

        threads = [threading.Thread(target=drive, args=(i,)) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(300)
        for g in got:
            assert len(g) == len(want)
            for a, b in zip(g, want):
                np.testing.assert_allclose(a, b, atol=1e-4)
        assert srv.server.stats.batches[2] > 0 and srv.server.stats.errors == 0, srv.server.stats
    finally:
        srv.close()


def test_a_dropped_link_stops_the_robot_then_it_reconnects_to_the_restarted_server(local):
    from nomad_jax.runtime.loop import RobotLoop
    from nomad_jax.runtime.policy import Policy

    srv = _server(local)
    port = srv.server.port
    robot = Policy.from_checkpoint(srv.url, seed=5)
    robot.graphs.timeout_s = 60.0
    loop = RobotLoop(robot)
    frames = _frames(8)
    loop.observe(frames[0], 0.0)
    assert loop.tick().mode == "explore"
    srv.close()  # the server goes away: the very next tick is a stop
    loop.observe(frames[1], 0.25)
    t0 = time.monotonic()
    cmd = loop.tick()
    assert (cmd.v, cmd.w, cmd.mode) == (0.0, 0.0, "unavailable") and time.monotonic() - t0 < 1.0
    loop.observe(frames[2], 0.5)
    assert loop.tick().mode == "unavailable"  # still away (and backing off: no wait here)
    srv = _server(local, port=port)  # restarted on the same address
    try:
        deadline, mode, i = time.monotonic() + 20, None, 3
        while mode != "explore" and time.monotonic() < deadline:
            time.sleep(0.2)
            loop.observe(frames[i % 8], i * 0.25)
            mode, i = loop.tick().mode, i + 1
        assert mode == "explore" and loop.unanswered >= 2
    finally:
        srv.close()


class _Slow:
    """The local graphs, `delay` s late on every call while `slow` is set."""

    def __init__(self, graphs, delay):
        self.graphs, self.delay, self.slow = graphs, delay, threading.Event()

    def __getattr__(self, name):
        attr = getattr(self.graphs, name)
        if name not in METHODS:
            return attr

        def call(*a):
            if self.slow.is_set():
                time.sleep(self.delay)
            return attr(*a)

        return call


def test_a_slow_server_gives_a_stop_and_its_late_answer_is_never_used(local, tiny_dir):
    from nomad_jax.runtime.loop import RobotLoop
    from nomad_jax.runtime.policy import Policy

    slow = _Slow(local.graphs, delay=0.6)
    srv = _server(local, graphs=slow)
    try:
        robot = Policy.from_checkpoint(srv.url, seed=5)
        assert robot.graphs.timeout_s == local.deployment.profile.dt  # the tick's budget
        frames = _frames(4)
        robot.graphs.timeout_s = 60.0
        loop = RobotLoop(robot)
        loop.observe(frames[0], 0.0)
        loop.tick()  # compiled and answered
        robot.graphs.timeout_s = 0.3
        slow.slow.set()
        loop.observe(frames[1], 0.25)
        assert loop.tick().mode == "unavailable"
        slow.slow.clear()
        time.sleep(1.5)  # the late answers arrive and wait on the socket
        loop.observe(frames[2], 0.5)
        cmd = loop.tick()
        assert cmd.mode == "explore"
        ref = Policy.from_checkpoint(str(tiny_dir), seed=5)  # local, on the same frames and draws
        ref.rng = np.random.default_rng(0)
        robot.rng = np.random.default_rng(0)
        loop.observe(frames[3], 0.75)
        for i, f in enumerate(frames):
            ref.observe(f, i * 0.25)
        np.testing.assert_allclose(loop.tick().output.trajectories, ref.explore().trajectories, atol=1e-5)
    finally:
        srv.close()


def test_bad_messages_get_an_error_and_the_server_keeps_serving(local):
    from websockets.sync.client import connect

    from nomad_jax.runtime.remote import RemoteGraphs

    srv = _server(local, max_bytes=2**20)
    try:
        ws = connect(srv.url)
        ws.send(wire.encode({"token": None}))
        wire.decode(ws.recv(timeout=10))  # hello
        h, w = local.config.image_size
        bad = [b"not ours", "text", wire.encode({"id": 1, "method": "rm -rf"}),
               wire.encode({"id": 2, "method": "frame_tokens"}, {"frames": np.zeros((1, h + 1, w, 3), np.uint8)}),
               wire.encode({"id": 3, "method": "frame_tokens"}, {"frames": np.zeros((1, h, w, 3), np.float32)}),
               wire.encode({"id": 4, "method": "frame_tokens"}, {"frames": np.zeros((65, h, w, 3), np.uint8)}),
               wire.encode({"id": 5, "method": "frame_tokens"}) + b"trailing"]
        for m in bad:
            ws.send(m)
            fields, _ = wire.decode(ws.recv(timeout=10))
            assert fields.get("error"), (m[:20], fields)
        ws.send(b"\0" * (2**20 + 10))  # over the limit: the connection is closed, the server lives on
        with pytest.raises(Exception):
            ws.recv(timeout=10)
        g = RemoteGraphs(srv.url, timeout_s=60.0)
        assert g.frame_tokens(np.zeros((1, h, w, 3), np.uint8)).shape == (1, local.config.encoding_size)
        with pytest.raises(ValueError, match="frames must be uint8"):
            g.call("frame_tokens", frames=np.zeros((1, h, w, 3), np.float32))
        assert srv.server.stats.errors >= len(bad)
    finally:
        srv.close()


def test_a_token_is_required_off_loopback_and_a_wrong_one_learns_nothing(local, monkeypatch):
    import asyncio

    from websockets.sync.client import connect

    from nomad_jax.runtime.remote import TOKEN_ENV, RemoteGraphs
    from nomad_jax.serving import REFUSED, PolicyServer

    with pytest.raises(ValueError, match="needs a token"):
        asyncio.run(PolicyServer(local.graphs, local.norm, local.deployment).serve("0.0.0.0", 0))
    token = "correct-horse-battery-staple"
    srv = _server(local, token=token)
    try:
        monkeypatch.delenv(TOKEN_ENV, raising=False)
        with pytest.raises(ValueError, match="refused this client"):
            RemoteGraphs(srv.url)
        ws = connect(srv.url)
        ws.send(wire.encode({"token": "wrong-token-of-some-length"}))
        assert wire.decode(ws.recv(timeout=10))[0] == {"error": REFUSED}  # nothing else: no hello, no model
        monkeypatch.setenv(TOKEN_ENV, token)
        assert RemoteGraphs(srv.url).config == local.config
        assert srv.server.stats.refused_connections == 2
    finally:
        srv.close()


def test_the_wire_format_round_trips_and_refuses_what_it_does_not_expect():
    arrays = {"a": np.arange(6, dtype=np.float32).reshape(2, 3), "m": np.array([True, False]),
              "u": np.zeros((0, 4), np.uint8), "s": np.float32(2.5)}
    fields, got = wire.decode(wire.encode({"id": 3, "x": [1, "y"]}, arrays))
    assert fields == {"id": 3, "x": [1, "y"]}
    for k, v in arrays.items():
        assert got[k].dtype == np.asarray(v).dtype and np.array_equal(got[k], v)
    with pytest.raises(wire.WireError, match="dtype object"):
        wire.encode(arrays={"o": np.array([None])})
    good = wire.encode(arrays={"a": np.zeros(4, np.float32)})
    for bad, why in ((good[:-1], "runs past"), (good + b"x", "after the last"), (b"NMD2" + good[4:], "magic"),
                     (good[:8], "header runs past"), (good, "over the limit")):
        with pytest.raises(wire.WireError, match=why):
            wire.decode(bad, max_bytes=len(good) - 1 if why == "over the limit" else wire.MAX_BYTES)
