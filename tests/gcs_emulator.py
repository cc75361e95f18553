"""A GCS emulator on loopback for the object-storage tests: `python tests/gcs_emulator.py PORT BUCKET`.

gcp-storage-emulator (PyPI), in memory, with one addition: media downloads carry the `x-goog-generation`
header real GCS sends, which tensorstore (orbax's array storage) reads to version what it caches; without
it every read of a checkpoint array fails with "Malformed StorageGeneration".
"""

from __future__ import annotations

import sys

from gcp_storage_emulator.handlers import objects

_download = objects.download


def _download_with_generation(request, response, storage, *args, **kwargs):
    _download(request, response, storage, *args, **kwargs)
    try:
        obj = storage.get_file_obj(request.params["bucket_name"], request.params["object_id"])
    except Exception:  # not found: the 404 is already set
        return
    response["x-goog-generation"] = obj["generation"]
    response["x-goog-metageneration"] = obj["metageneration"]


objects.download = _download_with_generation  # before the server module takes its handler table

from gcp_storage_emulator.server import create_server  # noqa: E402

if __name__ == "__main__":
    port, bucket = int(sys.argv[1]), sys.argv[2]
    create_server("127.0.0.1", port, in_memory=True, default_bucket=bucket).run()  # until SIGINT / SIGTERM
