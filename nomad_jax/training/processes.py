"""The processes of a job: joining them (jax.distributed), lining them up, and stopping them together."""

from __future__ import annotations

import logging
import os
import signal
import sys

import jax
import numpy as np

from nomad_jax.hosts import tpu_chips

log = logging.getLogger(__name__)


def init_distributed(coordinator_address: str | None = None, num_processes: int | None = None,
                     process_id: int | None = None) -> None:
    """Explicit flags, else automatic on SLURM / TPU pods, else a single process. Call before anything
    touches a device."""
    if coordinator_address:
        jax.distributed.initialize(coordinator_address, num_processes, process_id, initialization_timeout=120)
    elif int(os.environ.get("SLURM_NTASKS", "1")) > 1 or tpu_chips():
        jax.distributed.initialize()  # SLURM's or the TPU VM's own description of the job
    if jax.process_count() > 1 and jax.default_backend() == "cpu":
        _no_persistent_cache_on_cpu()


def _no_persistent_cache_on_cpu() -> None:
    """Multi-process XLA:CPU runs compile every program themselves, never from JAX's persistent cache.

    Why: only process 0 writes cache entries, so with a warm cache process 0 would run a loaded
    executable and the others fresh ones; on XLA:CPU these run under different launch ids and their
    gloo collectives never meet (jaxlib 0.12.1). Pinned by
    `test_multi_process_cpu_runs_compile_without_the_persistent_cache`.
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
    _coordination_client().wait_at_barrier(name, int(timeout_s * 1000))


def _coordination_client():
    """JAX's coordination-service client. JAX has no public handle to it (checked on jax 0.11.2 and
    0.12.1): this is the one place that reaches into `jax._src`."""
    from jax._src import distributed

    return distributed.global_state.client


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
        self.notice: str | None = None
        self._warned = False
        self._previous: dict = {}
        if jax.process_count() == 1:  # Ctrl-C too: the first saves and stops, a second one interrupts
            for sig in (signal.SIGTERM, signal.SIGINT):
                self._previous[sig] = signal.signal(sig, self._on_signal)

    def _on_signal(self, sig, frame) -> None:
        if self.notice and sig == signal.SIGINT:
            raise KeyboardInterrupt
        self.notice = signal.Signals(sig).name
        if sig == signal.SIGINT:
            print("\nCtrl-C: saving after this step (again to stop at once)", file=sys.stderr, flush=True)

    def close(self) -> None:
        """Gives the signals back to whoever had them before training started."""
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    def reached(self, step: int) -> bool:
        if jax.process_count() == 1:
            return self.notice is not None
        from jax.experimental import multihost_utils

        try:
            return multihost_utils.reached_preemption_sync_point(step)
        except RuntimeError as e:  # jax_enable_preemption_service=False: keep training, say so once
            if not self._warned:
                log.warning("no preemption service (%s): SIGTERM will not save a checkpoint", e)
                self._warned = True
            return False
