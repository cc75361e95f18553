"""python -m nomad_jax.bench sim [--frames 500] [--episodes 40]

Rendering throughput of the simulator (frames/s at 96x96 and 160x120, one process) and the time to
collect the default dataset (`python -m nomad_jax.sim.collect` with its defaults).
"""

from __future__ import annotations

import argparse
import tempfile
import time

from nomad_jax.bench.common import emit, machine, peak_rss_mb
from nomad_jax.camera import CAMERA


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.bench sim", description=__doc__)
    ap.add_argument("--frames", type=int, default=500)
    ap.add_argument("--episodes", type=int, default=40, help="train episodes of the collection run")
    args = ap.parse_args(argv)

    from nomad_jax.sim.collect import collect
    from nomad_jax.sim.layout import make_layout
    from nomad_jax.sim.world import World

    out = {"benchmark": "sim"}
    for h, w in ((96, 96), CAMERA.image_size):
        t = time.perf_counter()
        world = World(make_layout(0), (h, w))
        build = time.perf_counter() - t
        world.render()
        t = time.perf_counter()
        for i in range(args.frames):
            world.step(0.3, 0.4 if (i // 20) % 2 else -0.4)
            world.render()
        out[f"frames_per_s_{h}x{w}"] = round(args.frames / (time.perf_counter() - t), 1)
        out[f"world_build_s_{h}x{w}"] = round(build, 3)
        world.close()
    with tempfile.TemporaryDirectory() as d:
        rep = collect(f"{d}/minisim", episodes=args.episodes, progress=False)
    out.update(collect_default_dataset_s=rep["total_s"], collect_frames=sum(rep["num_steps"].values()),
               peak_rss_mb=round(peak_rss_mb(), 1), **machine())
    emit(out)
