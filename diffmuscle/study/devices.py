"""Devices and processes: the CPU split into devices, JAX's multi-controller
runtime, and the one-dimensional batch mesh the chunks are sharded over."""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh

from ..errors import InputError


def use_cpu_devices(n: int | None = None) -> int:
    """Split the host CPU into `n` JAX devices (default: one per core) so the
    sharded batch axis keeps every core busy (XLA runs one CPU device's
    elementwise loops on one thread). Must run before JAX initialises its
    backends; returns the CPU device count in effect (unchanged if too late)."""

    n = n or os.cpu_count() or 1
    try:
        jax.config.update("jax_num_cpu_devices", int(n))
    except RuntimeError:  # backends already initialised: keep what is there
        pass
    return len(jax.devices("cpu"))


def _check_address(coordinator: str) -> None:
    """Refuse a coordinator address that is not ``HOST:PORT`` (JAX itself
    fails on one with an IndexError); an IPv6 host goes in brackets."""
    host, sep, port = str(coordinator).rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(f"--coordinator: expected HOST:PORT (a port 1-65535), got {coordinator!r}")
    if ":" in host and not (host.startswith("[") and host.endswith("]")):
        raise InputError(f"--coordinator: an IPv6 host goes in brackets, [HOST]:PORT; got {coordinator!r}")


def batch_mesh() -> Mesh:
    """Every device of every process on one axis, ``"batch"``."""
    return Mesh(np.asarray(jax.devices()), ("batch",))


def put_global(x: np.ndarray, sharding):
    """A global array from a host array every process holds in full
    (single- and multi-host alike)."""

    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])


def gather(x) -> np.ndarray:
    """A global array as one host array in every process."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def initialize_distributed(
    coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None
) -> tuple[int, int]:
    """Join JAX's multi-controller runtime (`jax.distributed.initialize`).

    With no arguments the coordinator address, process count and id come
    from the environment or a detected cluster (SLURM, ...), as JAX
    documents; otherwise all three must be given (`coordinator` as
    ``HOST:PORT``, the address of process 0). On CPU the cross-process
    collectives use gloo. Must run before JAX initialises its backends.

    **Returns:** ``(process_index, process_count)``.
    """
    given = [x is not None for x in (coordinator, num_processes, process_id)]
    if any(given) and not all(given):
        raise InputError("give --coordinator, --num-processes and --process-id together, or none of them")
    if all(given) and num_processes < 1:
        raise InputError(f"--num-processes must be >= 1, got {num_processes}")
    if all(given) and not 0 <= process_id < num_processes:
        raise InputError(f"--process-id must be in [0, {num_processes}), got {process_id}")
    if all(given):
        _check_address(coordinator)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if all(given):
        jax.distributed.initialize(coordinator, num_processes, process_id)
    else:
        jax.distributed.initialize()
    return jax.process_index(), jax.process_count()
