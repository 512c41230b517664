"""Multi-host (multi-process) data parallelism: what `train` needs beyond one process.

Why a module of its own: with one process, `jax.devices()` are all local and `jax.device_put`
/ `jax.device_get` move whole arrays; with several processes (one per host, or several on one
machine) `jax.devices()` spans all of them, a process can touch only its own devices, and
every array of the training step is global. The loop keeps one code path for both: these
helpers are the identity of the single-process calls when there is one process.

- `initialize` joins the processes (`jax.distributed.initialize`); call it first, before
  anything touches a device. On CPU the cross-process collectives are gloo's (TCP).
- `global_batch`: every process reads the SAME global batch (the data order is fixed by seed
  and epoch, so all of them get it) and builds the global array from it; each device takes
  its slice of the batch axis. The batch is read in full on every host, which costs host
  time but needs no bookkeeping of which process holds which rows.
- `host_copy`: the replicated state (parameters, optimiser state) as numpy on every process,
  from a process's own copy of it; `replicate` puts such a state (fresh or restored) on all
  devices.
- `is_primary`, `barrier`: process 0 alone writes the run's files; the others wait for them.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np


def initialize(
    coordinator_address: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    local_device_ids: Sequence[int] | None = None,
    timeout_s: int = 300,
) -> None:
    """Join this process to a multi-process run.

    Arguments left None come from JAX_COORDINATOR_ADDRESS ("host:port" of process 0),
    JAX_NUM_PROCESSES and JAX_PROCESS_ID, then from JAX's own cluster detection (Slurm, Open
    MPI, Kubernetes, Cloud TPU). A second call is a no-op.
    """
    if jax.distributed.is_initialized():
        return
    env = os.environ
    coordinator_address = coordinator_address or env.get("JAX_COORDINATOR_ADDRESS")
    if num_processes is None and env.get("JAX_NUM_PROCESSES"):
        num_processes = int(env["JAX_NUM_PROCESSES"])
    if process_id is None and env.get("JAX_PROCESS_ID"):
        process_id = int(env["JAX_PROCESS_ID"])
    # Only the CPU client reads it; without it, CPU computations spanning processes fail.
    if "jax_cpu_collectives_implementation" in jax.config.values:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator_address,
        num_processes=num_processes,
        process_id=process_id,
        local_device_ids=local_device_ids,
        initialization_timeout=timeout_s,
    )


def global_batch(batch: Any, sharding: jax.sharding.Sharding) -> Any:
    """The global array of every leaf of `batch` (numpy, the same on every process), laid out
    by `sharding`; with one process, exactly `jax.device_put(batch, sharding)`."""
    if jax.process_count() == 1:
        return jax.device_put(batch, sharding)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(put, batch)


def replicate(tree: Any, sharding: jax.sharding.Sharding) -> Any:
    """`tree` (the same on every process) laid out by `sharding`, e.g. replicated; with one
    process, exactly `jax.device_put(tree, sharding)`. With several, arrays committed to this
    process's device (as Orbax restores them) go through the host first: moving them onto
    other processes' devices would be a cross-host transfer, which the CPU backend lacks."""
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    return jax.device_put(host_copy(tree), sharding)


def host_copy(tree: Any) -> Any:
    """`tree` as numpy on this process, for replicated (or process-local) arrays; with one
    process, exactly `jax.device_get(tree)`."""
    if jax.process_count() == 1:
        return jax.device_get(tree)

    def get(x):
        if not isinstance(x, jax.Array) or x.is_fully_addressable:
            return jax.device_get(x)
        if not x.is_fully_replicated:
            raise ValueError(
                f"an array of shape {x.shape} is split over processes ({x.sharding}); "
                "only replicated arrays have a full copy on every process"
            )
        return np.asarray(x.addressable_data(0))

    return jax.tree.map(get, tree)


def is_primary() -> bool:
    """Whether this process writes the run's files (process 0; always, with one process)."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process has come here (e.g. after process 0 wrote a file the others
    read); with one process, nothing."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


__all__ = ["barrier", "global_batch", "host_copy", "initialize", "is_primary", "replicate"]
