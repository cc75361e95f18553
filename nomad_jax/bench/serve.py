"""python -m nomad_jax.bench serve [--preset nomad | --checkpoint DIR] [--robots 1,4,8] [--rate 4]
                                 [--duration 60] [--plot FILE.png]

The policy server on loopback (`python -m nomad_jax.serve`, its own process), driven by simulated robots
(threads of this process, each a `Policy` on `ws://`, its own camera frames and noise) ticking `explore`
at `--rate` Hz for `--duration` s: per robot count, the ticks answered, the latency of a tick (p50, p99)
against the tick's budget, the ticks dropped (no answer within the budget: the robot stopped for them)
and the batch sizes the server formed; the largest count ticking back to back (`--capacity-s`: ticks
per second the server can answer); then the largest count again with batching off (`--max-batch 1`),
for what batching gains. One JSON object on stdout.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from nomad_jax.bench.common import emit, machine
from nomad_jax.cli import positive_float, positive_ints


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(checkpoint: str, max_batch: int, port: int) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "nomad_jax.serve", "--checkpoint", checkpoint, "--port", str(port),
                             "--max-batch", str(max_batch)], stderr=subprocess.PIPE, text=True)
    line = proc.stderr.readline()
    if "serving" not in line:
        proc.kill()
        raise ValueError(f"the server did not start: {line.strip() or proc.stderr.read()[-500:]}")
    threading.Thread(target=proc.stderr.read, daemon=True).start()  # keep its pipe drained
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:  # listening (the line comes just before)
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            return proc
        except OSError:
            if proc.poll() is not None:
                break
            time.sleep(0.1)
    proc.kill()
    raise ValueError(f"the server on port {port} did not start listening")


def _robot(url: str, seed: int, rate: float, duration: float, start_at: float, out: dict) -> None:
    from nomad_jax.runtime.policy import Policy
    from nomad_jax.runtime.remote import PolicyUnavailable

    policy = Policy.from_checkpoint(url, seed=seed)
    budget = 1.0 / rate if rate else None  # None: back to back, as fast as answers come (capacity)
    policy.graphs.timeout_s = budget or 10.0
    frames = np.random.default_rng(seed).integers(0, 256, (16, 120, 160, 3), np.uint8)
    lat, dropped = [], 0
    while time.monotonic() < start_at:
        time.sleep(0.001)
    k = 0
    while True:
        due = start_at + k * (budget or 0.0)
        if due >= start_at + duration or time.monotonic() >= start_at + duration:
            break
        now = time.monotonic()
        if budget and now < due:
            time.sleep(due - now)
        elif budget and now - due > budget:  # a whole tick behind: that tick never ran
            dropped, k = dropped + 1, k + 1
            continue
        t0 = time.monotonic()
        policy.observe(frames[k % len(frames)], t=k * 0.25)
        try:
            policy.explore()
            dt = time.monotonic() - t0
            lat.append(dt)
            dropped += bool(budget) and dt > budget
        except PolicyUnavailable:
            dropped += 1
        k += 1
    out[seed] = {"latency": lat, "dropped": dropped, "ticks": k}


def run_fleet(url: str, robots: int, rate: float, duration: float) -> dict:
    out: dict = {}
    start_at = time.monotonic() + 5.0  # every robot connected and warm first
    threads = [threading.Thread(target=_robot, args=(url, i, rate, duration, start_at, out)) for i in range(robots)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    lat = np.concatenate([np.asarray(r["latency"]) for r in out.values()]) * 1e3
    ticks = sum(r["ticks"] for r in out.values())
    dropped = sum(r["dropped"] for r in out.values())
    return {"robots": robots, "rate_hz": rate, "duration_s": duration, "ticks": ticks, "answered": int(len(lat)),
            "dropped": dropped, "answered_in_budget_per_s": round((ticks - dropped) / duration, 2),
            "answered_per_s": round(len(lat) / duration, 2),
            "latency_ms": {"p50": round(float(np.percentile(lat, 50)), 2) if len(lat) else None,
                           "p99": round(float(np.percentile(lat, 99)), 2) if len(lat) else None,
                           "max": round(float(lat.max()), 2) if len(lat) else None},
            "budget_ms": round(1e3 / rate, 1) if rate else None}


def _warm(url: str, robots: int) -> None:
    """Every batch size the fleet can form compiled before timing (JAX compiles per shape)."""
    from nomad_jax.runtime.policy import Policy

    policies = [Policy.from_checkpoint(url, seed=100 + i) for i in range(robots)]
    frames = np.random.default_rng(0).integers(0, 256, (4, 120, 160, 3), np.uint8)
    for p in policies:
        p.graphs.timeout_s = 600.0
    for n in range(1, robots + 1):
        barrier = threading.Barrier(n)

        def tick(p):
            barrier.wait()
            for i, f in enumerate(frames):
                p.observe(f, t=i * 0.25)
                p.explore()

        threads = [threading.Thread(target=tick, args=(p,)) for p in policies[:n]]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for p in policies[:n]:
            p.reset()


def measure(args) -> dict:
    checkpoint = args.checkpoint
    if checkpoint is None:
        from nomad_jax.artifacts import save_model
        from nomad_jax.config import get_model_config
        from nomad_jax.models.nomad import init_variables

        cfg = get_model_config(args.preset)
        checkpoint = str(save_model(Path(tempfile.mkdtemp()) / args.preset, cfg, init_variables(cfg, 0)))
    result = {"checkpoint": args.checkpoint or {"preset": args.preset, "weights": "random"}, "fleets": [],
              "server": "python -m nomad_jax.serve, its own process, loopback", **machine()}
    for max_batch, counts in ((max(args.robots), args.robots), (1, (max(args.robots),))):
        port = _free_port()
        proc = _start_server(checkpoint, max_batch, port)
        url = f"ws://127.0.0.1:{port}"
        try:
            _warm(url, max(counts))
            runs = [(n, args.rate, args.duration) for n in counts] + [(max(counts), None, args.capacity_s)]
            for n, rate, duration in runs:
                from nomad_jax.runtime.remote import RemoteGraphs

                before = RemoteGraphs(url).server_stats()
                r = run_fleet(url, n, rate, duration)
                after = RemoteGraphs(url).server_stats()
                r["max_batch"] = max_batch
                calls = {k: v - before["batches"].get(k, 0) for k, v in after["batches"].items()}
                busy = {k: v - before["device_s"].get(k, 0.0) for k, v in after["device_s"].items()}
                r["server_batches"] = {k: calls[k] for k in sorted(calls, key=int) if calls[k]}
                # the server's time in its graph calls: per call by batch size, and its share of the run
                r["server_ms_per_call"] = {k: round(1e3 * busy[k] / calls[k], 1) for k in sorted(calls, key=int) if calls[k]}
                r["server_busy_fraction"] = round(sum(busy.values()) / duration, 3)
                print(json.dumps(r), file=sys.stderr, flush=True)
                result["fleets"].append(r)
        finally:
            proc.terminate()
            proc.wait(10)
    big = [f for f in result["fleets"] if f["robots"] == max(args.robots) and f["rate_hz"]]
    cap = [f for f in result["fleets"] if not f["rate_hz"]]
    result["batching_gain"] = {
        "robots": max(args.robots), "order": ["batched", "one request at a time"],
        "p99_ms_at_rate": [big[0]["latency_ms"]["p99"], big[-1]["latency_ms"]["p99"]],
        "capacity_ticks_per_s": [cap[0]["answered_per_s"], cap[-1]["answered_per_s"]],
        "capacity_gain": round(cap[0]["answered_per_s"] / max(cap[-1]["answered_per_s"], 1e-9), 2)}
    if args.plot:
        plot(result, args.plot)
    return result


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [f for f in result["fleets"] if f["max_batch"] > 1 and f["rate_hz"]]
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    n = [f["robots"] for f in rows]
    for key, style in (("p50", "o-"), ("p99", "s--")):
        ax.plot(n, [f["latency_ms"][key] for f in rows], style, label=f"{key} tick latency (batched)")
    single = [f for f in result["fleets"] if f["max_batch"] == 1 and f["rate_hz"]]
    if single:
        ax.plot([f["robots"] for f in single], [f["latency_ms"]["p99"] for f in single], "x", markersize=9,
                label="p99, one request at a time")
    ax.axhline(rows[0]["budget_ms"], color="grey", lw=1, ls=":", label="the tick's budget")
    ax.set_xlabel("robots, each ticking explore at %g Hz" % rows[0]["rate_hz"])
    ax.set_ylabel("ms from frame to action")
    ax.set_ylim(0, max(rows[0]["budget_ms"], *[f["latency_ms"]["p99"] or 0 for f in result["fleets"]]) * 1.2)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(f"policy server on loopback, {os.cpu_count()} CPU cores", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.bench serve", description=__doc__)
    ap.add_argument("--preset", default="nomad", help="random weights of this preset (without --checkpoint)")
    ap.add_argument("--checkpoint", help="a model directory, a workdir or an export for the server")
    ap.add_argument("--robots", type=positive_ints, default=(1, 4, 8), help="robot counts, e.g. 1,4,8")
    ap.add_argument("--rate", type=positive_float, default=4.0, help="ticks per second per robot")
    ap.add_argument("--duration", type=positive_float, default=60.0, help="seconds per robot count")
    ap.add_argument("--capacity-s", type=positive_float, default=20.0,
                    help="seconds of the capacity run: the most robots ticking back to back")
    ap.add_argument("--plot", help="also draw latency against robots to this PNG")
    args = ap.parse_args(argv)
    try:
        emit(measure(args))
    except (OSError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
