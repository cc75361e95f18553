"""python -m nomad_jax.bench {data,inference,train,sim,serve} [args]: one JSON object on stdout."""

import importlib
import sys

COMMANDS = ("data", "inference", "train", "sim", "serve")


def main() -> None:
    if len(sys.argv) < 2 or sys.argv[1] not in COMMANDS:
        print(f"usage: python -m nomad_jax.bench {{{','.join(COMMANDS)}}} [--help]", file=sys.stderr)
        sys.exit(2)
    importlib.import_module(f"nomad_jax.bench.{sys.argv[1]}").main(sys.argv[2:])


if __name__ == "__main__":
    main()
