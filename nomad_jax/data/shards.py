"""The TFRecord shards of a dataset checked against what its `dataset_info.json` records, before any
work: a shard cut short by an interrupted copy is refused naming the file, instead of a DataLossError
mid-run (after checkpoints were saved) or never (a short run that does not reach it).

A TFRecord record is framed as length (8 bytes) + CRC (4) + data + CRC (4): walking the frames by their
lengths reads 12 bytes a record, so a whole split is checked in milliseconds.
"""

from __future__ import annotations

import functools
import os
import struct


def walk_records(path: str) -> tuple[int, int | None]:
    """(whole records in the file, the byte offset where a cut record starts, or None if none is cut)."""
    size, count, at = os.path.getsize(path), 0, 0
    with open(path, "rb") as f:
        while at < size:
            head = f.read(12)
            if len(head) < 12:
                return count, at
            (length,) = struct.unpack("<Q", head[:8])
            end = at + 12 + length + 4
            if end > size:
                return count, at
            f.seek(end)
            at, count = end, count + 1
    return count, None


@functools.lru_cache(maxsize=64)
def _check(directory: str, listing: tuple, sizes: tuple) -> None:
    """(Cached by the files' sizes: a split read again in the same process is not walked again.)"""
    for split, files, lengths in listing:
        for name, want in zip(files, lengths):
            path = os.path.join(directory, name)
            if not os.path.isfile(path):
                raise ValueError(f"dataset {directory}: shard {path} of split {split!r} is missing "
                                 "(dataset_info.json lists it)")
            got, cut = walk_records(path)
            if cut is not None or got != want:
                where = f"ends inside record {got + 1} at byte {cut}" if cut is not None else f"holds {got} records"
                raise ValueError(f"dataset shard {path} is cut short or damaged: it {where}, and "
                                 f"dataset_info.json says {want} records; copy or convert it again")


def check_shards(builder, directory) -> None:
    """Refuses a local dataset any of whose shards is missing, cut short or holds another number of
    records than `builder.info` records (object storage is left to its own checksums)."""
    directory = os.fspath(directory)
    if "://" in directory:
        return
    listing = tuple((name, tuple(os.path.basename(str(f)) for f in info.filenames),
                     tuple(int(n) for n in info.shard_lengths)) for name, info in builder.info.splits.items())
    paths = [os.path.join(directory, f) for _, files, _ in listing for f in files]
    _check(directory, listing, tuple(os.path.getsize(p) if os.path.isfile(p) else -1 for p in paths))
