"""Run N training processes on this machine over loopback (jax.distributed), e.g. to test multi-host code:

    python launch/local.py --num-processes 2 -- --config tiny --workdir runs/mp

Each process gets --coordinator-address 127.0.0.1:PORT --num-processes N --process-id i; CPU collectives
use gloo. SIGTERM is passed on to every process (a preemption notice: they save one agreed step and exit)
and the launcher waits for them. Exits with the first non-zero return code.
"""

import argparse
import signal
import socket
import subprocess
import sys


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--num-processes", type=int, default=2)
    ap.add_argument("--module", default="nomad_jax.train")
    ap.add_argument("args", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    rest = a.args[1:] if a.args[:1] == ["--"] else a.args
    addr = f"127.0.0.1:{free_port()}"
    procs: list[subprocess.Popen] = []  # the handler first, so a SIGTERM while starting reaches the started ones
    signal.signal(signal.SIGTERM, lambda *_: [p.send_signal(signal.SIGTERM) for p in procs if p.poll() is None])
    try:
        for i in range(a.num_processes):
            procs.append(subprocess.Popen([sys.executable, "-m", a.module, *rest, "--coordinator-address", addr,
                                           "--num-processes", str(a.num_processes), "--process-id", str(i)]))
        codes = [p.wait() for p in procs]
    finally:  # never leave workers behind (an interrupted launcher, a failed peer)
        for p in procs:
            if p.poll() is None:
                p.kill()
    return next((c for c in codes if c), 0)


if __name__ == "__main__":
    sys.exit(main())
