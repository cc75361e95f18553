"""SHA-256 digests of every file of a directory nomad_jax writes (a model, an export), recorded when it is
written (`record`: DIR/digests.json) and checked when it is read (`verify`), so a damaged, truncated or
changed file is refused by name instead of loading and driving a robot with garbage."""

from __future__ import annotations

import hashlib
import json
import logging

from nomad_jax.paths import as_path

FILE = "digests.json"
_SKIP = (FILE, ".nomad_staging.json")
log = logging.getLogger(__name__)  # the staging marker is removed before the directory is published


def _files(directory):
    root = as_path(directory)
    for p in sorted(root.rglob("*"), key=str):
        if p.is_file() and p.name not in _SKIP:
            yield str(p)[len(str(root)) + 1:], p


def sha256(path) -> str:
    h = hashlib.sha256()
    with as_path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def record(directory, pending: dict[str, bytes] | None = None) -> dict[str, str]:
    """Writes DIR/digests.json: {relative path: SHA-256} of every file below `directory`, and of the
    `pending` files the caller writes next (last, as a reader's marker of a complete directory)."""
    digests = {rel: sha256(p) for rel, p in _files(directory)}
    digests |= {rel: hashlib.sha256(data).hexdigest() for rel, data in (pending or {}).items()}
    (as_path(directory) / FILE).write_text(json.dumps({"sha256": digests}, indent=1))
    return digests


def verify(directory) -> None:
    """Refuses (ValueError, one line naming the file) a directory whose recorded files are missing or differ,
    or that holds a file the listing does not cover (a listing that covers nothing checks nothing).
    Hidden files (`.DS_Store`, an editor's) are no part of what is loaded and are left out."""
    root = as_path(directory)
    try:
        listed = json.loads((root / FILE).read_text())["sha256"]
        assert isinstance(listed, dict)
    except FileNotFoundError:
        raise ValueError(f"{directory}: {FILE} is missing, so its files cannot be checked; write it again") from None
    except (ValueError, KeyError, TypeError, AssertionError):
        raise ValueError(f"{root / FILE} is damaged (not the digests nomad_jax writes)") from None
    for rel, path in _files(directory):
        if rel not in listed and not any(part.startswith(".") for part in rel.split("/")):
            raise ValueError(f"{path} is not listed in {root / FILE}: the listing does not cover the directory "
                             "(changed after it was written); write the directory again")
    for rel, want in listed.items():
        path = root / rel
        if not path.is_file():
            raise ValueError(f"{path} is missing (listed in {root / FILE})")
        if sha256(path) != want:
            raise ValueError(f"{path} is damaged or changed since it was written (its SHA-256 differs from the "
                             f"one in {FILE}); write the directory again")


def _content_digest(meta: dict) -> str:
    """The SHA-256 of `meta`'s content, its own "sha256" entry left out."""
    body = {k: v for k, v in meta.items() if k != "sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, allow_nan=False).encode()).hexdigest()


def seal(meta: dict) -> dict:
    """`meta` with the SHA-256 of its own content (a checkpoint's JSON meta, which orbax writes), so a
    changed value that still parses is caught when it is read (`unseal`)."""
    return {**meta, "sha256": _content_digest(meta)}


UNSEALED_FORMATS = (None, "nomad_jax.train/1")  # run formats from before every checkpoint meta was sealed


def unseal(meta: dict, where) -> dict:
    """`meta` as `seal` wrote it, refused (ValueError naming `where`) if its content changed since, or if it
    has no digest though its format seals every meta; one of a format from before sealing (`UNSEALED_FORMATS`)
    without a digest is read as it is."""
    if "sha256" not in meta:
        if meta.get("format") not in UNSEALED_FORMATS:
            raise ValueError(f"the checkpoint meta of {where} has no digest of its own, which its format "
                             f"({meta.get('format')!r}) always records: it was changed after writing")
        log.warning("the checkpoint meta of %s has no digest (format %s, from before metas were sealed): its "
                    "values are not checked", where, meta.get("format"))
        return meta
    if _content_digest(meta) != meta["sha256"]:
        raise ValueError(f"the checkpoint meta of {where} is damaged or changed since it was written (its "
                         "SHA-256 differs from the one it records)")
    return meta
