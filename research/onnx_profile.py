"""ONNX Runtime's per-node profile of an export's tick graphs: where an exploration tick's time goes.

    python -m research.onnx_profile EXPORT [--runs 30] [--threads N]

Runs each graph of an exploration tick (tokens of one frame, the undirected context, the sampler: its
FiLM graph and one reverse step, which a tick runs n times, or the unrolled chain of an older export)
`runs` times with ONNX Runtime's profiler on, and prints, per graph, its median call time (profiled, so
slower than a plain run), node count after optimisation, and the op types that took the most time
(summed kernel time per call).
"""

from __future__ import annotations

import argparse
import collections
import json
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort


def session(path: Path, threads: int | None, profile: bool):
    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if threads:
        opts.intra_op_num_threads = threads
    opts.enable_profiling = profile
    opts.profile_file_prefix = str(path.with_suffix(""))
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("export", type=Path)
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--threads", type=int, default=None)
    args = ap.parse_args(argv)
    meta = json.loads((args.export / "export.json").read_text())
    cfg, files = meta["model"], meta["graphs"]["onnx"]
    h, w = cfg["image_size"]
    k, n, t, d = meta["num_samples"], meta["num_steps"], cfg["context_size"] + 1, cfg["encoding_size"]
    rng = np.random.default_rng(0)
    act = lambda *lead: rng.standard_normal(lead + (k, cfg["len_traj_pred"], 2)).astype(np.float32)  # noqa: E731
    context = rng.standard_normal((1, d)).astype(np.float32)
    feeds = {"tokens": {"frames": rng.integers(0, 256, (1, h, w, 3), np.uint8)},
             "undirected": {"tokens": rng.standard_normal((1, t, d)).astype(np.float32)}}
    if "step" in files:
        films = session(args.export / files["films"], args.threads, False).run(None, {"context": context})[0]
        feeds.update(films={"context": context},
                     step={"x": act(), "films": films, "step": np.asarray(n - 1, np.int32), "noise": act()})
    else:
        feeds["sampler"] = {"context": context, "init_noise": act(), "step_noise": act(n)}
    report = {}
    for name, feed in feeds.items():
        sess = session(args.export / files[name], args.threads, profile=True)
        for _ in range(3):
            sess.run(None, feed)
        times = []
        for _ in range(args.runs):
            t0 = time.perf_counter()
            sess.run(None, feed)
            times.append(time.perf_counter() - t0)
        trace = json.loads(Path(sess.end_profiling()).read_text())
        nodes = [e for e in trace if e.get("cat") == "Node" and e["name"].endswith("_kernel_time")]
        by_op, names = collections.Counter(), set()
        for e in nodes:
            by_op[e["args"]["op_name"]] += e["dur"]
            names.add(e["name"])
        calls = args.runs + 3
        report[name] = {"median_ms": round(float(np.median(times)) * 1e3, 2), "nodes": len(names),
                        "kernel_ms_per_call": round(sum(by_op.values()) / calls / 1e3, 2),
                        "top_ops_ms": {op: round(us / calls / 1e3, 3) for op, us in by_op.most_common(8)}}
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
