"""Data parallel and FSDP placement with jax.sharding, one code path for 1 CPU, 1 GPU or many.

The mesh has axes ("data", "fsdp") as openpi's: the batch is split over both, parameters are
replicated, or with fsdp > 1 their largest divisible axis is split over "fsdp" (openpi's
`fsdp_sharding`, arrays under `min_size_mbytes` stay replicated). XLA inserts the gradient
all-reduce; nothing here is device-count specific. Imports nothing of hosts or benchmarks.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

DATA_AXES = ("data", "fsdp")


def make_mesh(fsdp_devices: int = 1, devices: list | None = None) -> Mesh:
    """A (num_devices // fsdp, fsdp) mesh over `devices` (default: all visible devices)."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    if fsdp_devices < 1 or n % fsdp_devices:
        raise ValueError(f"fsdp_devices: expected a divisor of the {n} visible devices, got {fsdp_devices}")
    return Mesh(np.asarray(devices).reshape(n // fsdp_devices, fsdp_devices), DATA_AXES)


def data_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over every device of the mesh."""
    return NamedSharding(mesh, PartitionSpec(DATA_AXES))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def fsdp_sharding(tree: Any, mesh: Mesh, min_size_mbytes: float = 4.0) -> Any:
    """Per-leaf shardings: replicate small or indivisible arrays, else split the largest axis."""
    size = mesh.shape["fsdp"]

    def one(x):
        shape = tuple(getattr(x, "shape", ()))
        if size == 1 or not shape:
            return replicated(mesh)
        nbytes = np.prod(shape) * np.dtype(x.dtype).itemsize
        if nbytes < min_size_mbytes * 2**20:
            return replicated(mesh)
        for axis in np.argsort(shape)[::-1]:
            if shape[axis] % size == 0:
                spec = [None] * len(shape)
                spec[axis] = "fsdp"
                return NamedSharding(mesh, PartitionSpec(*spec))
        return replicated(mesh)

    return jax.tree.map(one, tree)


def shard_batch(batch: Any, mesh: Mesh) -> Any:
    """Put a host-side batch (NumPy pytree) on the mesh, split along axis 0."""
    n = mesh.devices.size
    for path, x in jax.tree_util.tree_flatten_with_path(batch)[0]:
        if np.ndim(x) == 0 or np.shape(x)[0] % n:
            raise ValueError(
                f"batch{jax.tree_util.keystr(path)}: expected a leading batch axis divisible by the "
                f"{n} devices of the mesh, got shape {np.shape(x)}"
            )
    return jax.device_put(batch, data_sharding(mesh))
