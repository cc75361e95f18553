"""What the command-line entry points share: argument types (a bad value is refused at parsing, in one
line naming the flag, before any work starts) and `run`, the one handler of what a command refuses."""

from __future__ import annotations

import argparse
import ast
import functools
import math
import sys
from typing import Callable

# What a command raises for input it refuses (a missing, existing or wrong-kind path, a bad value): one
# line on stderr and exit code 2. Anything else is a bug and keeps its traceback.
REFUSALS = (FileNotFoundError, FileExistsError, NotADirectoryError, IsADirectoryError, ValueError)


def run(main: Callable[..., int]) -> Callable[..., int]:
    """An entry point's `main(argv=None) -> int` with the shared handling: a refusal (`REFUSALS`) is printed
    as `error: ...` and returns 2."""
    @functools.wraps(main)
    def entry(argv=None) -> int:
        try:
            return main(argv)
        except REFUSALS as e:
            print(f"error: {e}", file=sys.stderr)
            return 2

    return entry


def positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be an integer >= 1, got {text}")
    return v


def non_negative_int(text: str) -> int:
    v = int(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be an integer >= 0, got {text}")
    return v


def positive_float(text: str) -> float:
    v = float(text)
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return v


def non_negative_float(text: str) -> float:
    v = float(text)
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text}")
    return v


def positive_ints(text: str) -> tuple[int, ...]:
    """"16,32,64" -> (16, 32, 64): integers >= 1 separated by commas."""
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        values = ()
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"expected integers >= 1 separated by commas (e.g. 16,32,64), got {text!r}")
    return values


def dataset_name(text: str) -> str:
    """A dataset's name as TFDS takes it (it becomes the shard files' prefix): a letter, then letters,
    digits or underscores."""
    import re

    if not re.fullmatch(r"[A-Za-z][A-Za-z0-9_]*", text):
        raise argparse.ArgumentTypeError(f"must be a letter followed by letters, digits or '_' (it names the "
                                         f"dataset's files), got {text!r}")
    return text


def at_least(low: int):
    """An argparse type: an integer >= `low`."""
    def parse(text: str) -> int:
        v = int(text)
        if v < low:
            raise argparse.ArgumentTypeError(f"must be an integer >= {low}, got {text}")
        return v

    return parse


def parse_overrides(items: list[str]) -> dict:
    """["lr=3e-4", "data.datasets=('a',)"] -> {"lr": 3e-4, ...}: values as Python literals, else strings."""
    over = {}
    for kv in items:
        k, eq, v = kv.partition("=")
        if not eq or not k:
            raise ValueError(f"override {kv!r} is not key=value (e.g. lr=3e-4 data.shuffle_buffer=100)")
        try:
            over[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            over[k] = v
    return over
