"""python -m nomad_jax.serve --checkpoint DIR [--port 8765] [--host 127.0.0.1] [--token-file F]
                           [--max-batch 8] [--max-wait-ms 4] [deployment flags]

Serves a checkpoint or an export (as `Policy.from_checkpoint` loads it: JAX, or ONNX Runtime for an ONNX
export) to robots over a websocket (`nomad_jax.serving`); a robot drives against it with
`--checkpoint ws://HOST:PORT` (`runtime.remote`). Binds 127.0.0.1 unless --host says otherwise, and then
only with a token: --token-file F (its first line) or $NOMAD_SERVER_TOKEN, which each robot sets too.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import os
import sys

from nomad_jax.cli import non_negative_float, positive_int, run
from nomad_jax.deployment import add_flags, overrides
from nomad_jax.runtime.remote import TOKEN_ENV


def read_token(path: str | None) -> str | None:
    """The token of --token-file (its first line, stripped), else $NOMAD_SERVER_TOKEN, else None."""
    if path is None:
        return os.environ.get(TOKEN_ENV) or None
    from nomad_jax.paths import read_regular

    lines = read_regular(path, 4096).decode("utf-8", "replace").splitlines()
    token = lines[0].strip() if lines else ""
    if len(token) < 16:
        raise ValueError(f"--token-file {path}: its first line must be a token of at least 16 characters")
    return token


@run
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m nomad_jax.serve", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", required=True, help="a model directory, a training workdir or an export")
    ap.add_argument("--host", default="127.0.0.1", help="address to bind (beyond loopback: a token is required)")
    ap.add_argument("--port", type=int, default=8765)
    ap.add_argument("--token-file", help=f"the token robots must send (else ${TOKEN_ENV})")
    ap.add_argument("--max-batch", type=positive_int, default=8, help="robots' calls batched into one device call")
    ap.add_argument("--max-wait-ms", type=non_negative_float, default=4.0,
                    help="how long the first call of a batch waits for others")
    add_flags(ap)
    args = ap.parse_args(argv)
    from nomad_jax.runtime.policy import Policy
    from nomad_jax.serving import PolicyServer

    token = read_token(args.token_file)
    policy = Policy.from_checkpoint(args.checkpoint, overrides=overrides(args))
    server = PolicyServer(policy.graphs, policy.norm, policy.deployment, token=token, max_batch=args.max_batch,
                          max_wait_s=args.max_wait_ms / 1e3)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    print(f"serving {args.checkpoint} on ws://{args.host}:{args.port} ({getattr(policy.graphs, 'backend', '')}); "
          f"token {'required' if token else 'not required (loopback only)'}", file=sys.stderr, flush=True)
    try:
        asyncio.run(server.serve(args.host, args.port))
    except KeyboardInterrupt:
        pass
    except OSError as e:  # the address is taken, or not this machine's
        raise ValueError(f"--host {args.host} --port {args.port}: cannot listen there ({e.strerror or e})") from None
    return 0


if __name__ == "__main__":
    sys.exit(main())
