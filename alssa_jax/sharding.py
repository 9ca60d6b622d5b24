"""Spreading the rollout batch over devices with jax.sharding.

The candidate/scenario batch axis is sharded over a 1-D device mesh (axis "batch"); optimiser
state stays replicated. Inside the compiled search `constrain_batch` pins that layout with
`with_sharding_constraint` and XLA's SPMD partitioner does the rest (uneven batches are padded
by the partitioner). Several hosts: call `jax.distributed.initialize()` before `use_devices`, and
the mesh spans every process's devices.
"""

from __future__ import annotations

import contextlib

import jax
from jax.sharding import Mesh, NamedSharding, PartitionSpec

_MESH: Mesh | None = None


def make_mesh(num_devices: int = 0) -> Mesh:
    """A 1-D mesh over the first num_devices devices (0: all of them, on every host)."""
    devices = jax.devices()
    if num_devices < 0 or num_devices > len(devices):
        raise ValueError(f"search.devices: {num_devices} requested, {len(devices)} available")
    return Mesh(devices[:num_devices or len(devices)], ("batch",))


def set_mesh(mesh: Mesh | None) -> None:
    """Shard subsequently traced searches over mesh (None or a 1-device mesh: no sharding)."""
    global _MESH
    _MESH = mesh if mesh is not None and mesh.size > 1 else None


@contextlib.contextmanager
def use_devices(num_devices: int = 0):
    """Context manager: searches traced inside shard their batch over num_devices devices."""
    previous = _MESH
    set_mesh(make_mesh(num_devices))
    try:
        yield _MESH
    finally:
        set_mesh(previous)


def current_mesh() -> Mesh | None:
    return _MESH


def constrain_batch(x):
    """Shard x's leading (batch) axis over the current mesh; identity without one."""
    if _MESH is None or getattr(x, "ndim", 0) == 0:
        return x
    spec = PartitionSpec("batch", *([None] * (x.ndim - 1)))
    return jax.lax.with_sharding_constraint(x, NamedSharding(_MESH, spec))
