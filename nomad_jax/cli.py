"""What the command-line entry points share: argument types (a bad value is refused at parsing, in one
line naming the flag, before any work starts) and `run`, the one handler of what a command refuses."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import sys
from typing import Any, Callable

from nomad_jax.config import NON_NEGATIVE, NON_NEGATIVE_INT, POSITIVE, POSITIVE_INT, SWITCH, Kind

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


def flag_type(kind: Kind, name: str) -> Callable[[str], Any]:
    """An argparse `type` for values of `kind`: the text parsed, then tested, or refused in its words."""
    def parse(text: str):
        try:
            v = kind.parse(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"must be {kind.description}, got {text!r}") from None
        if not kind.test(v):
            raise argparse.ArgumentTypeError(f"must be {kind.description}, got {text}")
        return v

    parse.__name__ = name
    return parse


positive_int = flag_type(POSITIVE_INT, "positive_int")
non_negative_int = flag_type(NON_NEGATIVE_INT, "non_negative_int")
positive_float = flag_type(POSITIVE, "positive_float")
non_negative_float = flag_type(NON_NEGATIVE, "non_negative_float")


def add_setting_flags(group, cls, skip: tuple[str, ...] = ()) -> tuple[str, ...]:
    """`--field-name` flags for the fields of dataclass `cls` declared with `config.setting`, typed by their
    kind, default unset (None: the caller's value stands); returns their names (`setting_values`)."""
    names = []
    for f in dataclasses.fields(cls):
        meta = f.metadata
        if "kind" not in meta or f.name in skip:
            continue
        kind, parse = meta["kind"], flag_type(meta["kind"], f.name)
        if meta["off"]:  # "off" (None) stays apart from unset
            parse = functools.partial(_or_off, parse)
        metavar = meta["metavar"] or ("on|off" if kind is SWITCH else None)
        group.add_argument("--" + f.name.replace("_", "-"), type=parse, metavar=metavar,
                           help=meta["help"])
        names.append(f.name)
    return tuple(names)


def _or_off(parse, text: str):
    return OFF if text == "off" else parse(text)


OFF = "off"  # a flag's value for a setting set to None


def setting_values(args: argparse.Namespace, names: tuple[str, ...]) -> dict[str, Any]:
    """The settings `add_setting_flags`'s flags set, by field name ("off" as None)."""
    out = {k: getattr(args, k) for k in names if getattr(args, k, None) is not None}
    return {k: None if v is OFF else v for k, v in out.items()}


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
