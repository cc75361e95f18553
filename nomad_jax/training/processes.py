"""The processes of a job: joining them (jax.distributed), lining them up, and stopping them together."""

from __future__ import annotations

import logging
import os
import signal

import jax
import numpy as np

log = logging.getLogger(__name__)


def init_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None) -> None:
    """Explicit flags, else automatic on SLURM / TPU pods, else a single process. Call before anything
    touches a device."""
    if coordinator_address:
        jax.distributed.initialize(coordinator_address, num_processes, process_id, initialization_timeout=120)
    elif int(os.environ.get("SLURM_NTASKS", "1")) > 1 or os.environ.get("TPU_WORKER_HOSTNAMES"):
        jax.distributed.initialize()
    if jax.process_count() > 1 and jax.default_backend() == "cpu":
        _no_persistent_cache_on_cpu()


def _no_persistent_cache_on_cpu() -> None:
    """Multi-process XLA:CPU runs compile every program themselves, never from JAX's persistent cache.

    JAX keys CPU cache entries per process and only process 0 writes them, so in a second run process 0
    loads its step from the cache while the others compile theirs. A loaded executable runs under another
    launch id than a freshly compiled one, and the two processes' gloo collectives then wait for each
    other forever (seen as both workers blocked in the first step's all-reduce, jaxlib 0.12.1).
    """
    if jax.config.jax_enable_compilation_cache and jax.config.jax_compilation_cache_dir:
        log.warning("multi-process CPU run: JAX's persistent compilation cache is disabled "
                    "(a cached and a fresh executable deadlock each other's collectives)")
    jax.config.update("jax_enable_compilation_cache", False)


def process_barrier(name: str, timeout_s: float = 1800) -> None:
    """Wait until every process gets here, through the coordination service (not a device collective).

    Processes compile at different speeds; the first CPU (gloo) collective times out if one process
    reaches it minutes before another, so multi-process runs line up here after compiling.
    """
    if jax.process_count() == 1:
        return
    from jax._src import distributed

    distributed.global_state.client.wait_at_barrier(name, int(timeout_s * 1000))


def all_processes(flag: bool) -> bool:
    """True when `flag` is true in every process: lets processes with host-local, finite streams (a test
    split dealt out unevenly) stop together instead of one entering a collective alone."""
    if jax.process_count() == 1:
        return flag
    from jax.experimental import multihost_utils

    return bool(multihost_utils.process_allgather(np.int32(flag)).min())


class Preemption:
    """SIGTERM (a scheduler's preemption notice) as "save after this step and exit", at one step for all.

    One process: a Python SIGTERM handler. Several: JAX's preemption service, which
    `jax.distributed.initialize` starts and which owns SIGTERM, agrees on the first step every process can
    still reach, so all of them save that step together (a lone process saving or stepping on would wait
    in a collective forever). Construct it after `init_distributed`; ask `reached(step)` after every step.
    """

    def __init__(self):
        self.notice = self._warned = False
        if jax.process_count() == 1:
            signal.signal(signal.SIGTERM, lambda *_: setattr(self, "notice", True))

    def reached(self, step: int) -> bool:
        if jax.process_count() == 1:
            return self.notice
        from jax.experimental import multihost_utils

        try:
            return multihost_utils.reached_preemption_sync_point(step)
        except RuntimeError as e:  # jax_enable_preemption_service=False: keep training, say so once
            if not self._warned:
                log.warning("no preemption service (%s): SIGTERM will not save a checkpoint", e)
                self._warned = True
            return False
