"""The observation contract every host, backbone and simulator shares: view names and order, which views are
the wrist cameras, the depth range and the millimetre <-> metre conversion; and the one argument check
(`expect_array`) that geometry, the bank and every host raise their shape/dtype ValueErrors through.

One definition each, so that a renderer, a dataset, a bank and a host cannot disagree. Benchmark-side facts
have one home each too: the arm workspace and home pose in benchmarks.sim.world, the committed evaluation
seeds in benchmarks.tasks.seeds. Must not import hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, UInt16

# openpi's view order: base_0 (the overhead camera, primary view, id 0), then the left and right wrist.
VIEW_NAMES = ("overhead", "left_wrist", "right_wrist")
# Views whose camera optical centres are the end-effector anchors of the bank (paper: e_k), left then right.
WRIST_VIEW_IDS = (1, 2)
# Metres: farther depth is invalid (m = 0 in the bank, 0 when stored); the tabletop spans ~2 m.
MAX_DEPTH = 10.0
MM_PER_M = 1000.0


def depth_m_to_mm(depth: Float[Array, "..."], max_depth: float = MAX_DEPTH) -> UInt16[Array, "..."]:
    """Metres -> uint16 millimetres (as stored); NaN, inf, <= 0, > max_depth or > 65.535 m become 0."""
    depth = jnp.asarray(depth)
    mm = jnp.round(jnp.nan_to_num(depth, nan=0.0, posinf=0.0, neginf=0.0) * MM_PER_M)
    ok = jnp.isfinite(depth) & (depth > 0) & (depth <= max_depth) & (mm <= 65535)
    return jnp.where(ok, mm, 0).astype(jnp.uint16)


def depth_mm_to_m(depth_mm: UInt16[Array, "..."]) -> Float[Array, "..."]:
    """uint16 millimetres -> float32 metres (0 stays 0 = invalid); NumPy in, NumPy out, jax in, jax out.

    A float32 product with 1e-3 (not a division by 1000: they differ by an ulp for 59% of the values),
    the rounding every shipped checkpoint was trained and evaluated with.
    """
    return depth_mm.astype(np.float32) * np.float32(1.0 / MM_PER_M)


_DTYPE_KINDS = {"floating": jnp.floating, "bool": jnp.bool_, "integer": jnp.integer}


def expect_array(x, name: str, shape: tuple | None, layout: str = "", kind: str | None = None, hint: str = "",
                 array_like: bool = False) -> tuple[int, ...]:
    """x's shape (returned) is `shape`, else a ValueError naming the argument; None in shape: any size
    (shown as *); shape None: any shape. kind: 'floating', 'bool' or 'integer', checked too.
    array_like: accept lists (np.shape); otherwise x must be an array (has shape and dtype)."""
    if not array_like and not (hasattr(x, "shape") and hasattr(x, "dtype")):
        raise ValueError(f"{name}: expected an array, got {type(x).__name__}")
    got = tuple(np.shape(x))
    if shape is not None and (len(got) != len(shape)
                              or any(e is not None and g != e for g, e in zip(got, shape, strict=True))):
        want = "(" + ", ".join("*" if e is None else str(e) for e in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}{f' ({layout})' if layout else ''}, got {got}")
    if kind is not None:
        dtype = np.asarray(x).dtype if array_like and not hasattr(x, "dtype") else x.dtype
        if not jnp.issubdtype(dtype, _DTYPE_KINDS[kind]):
            raise ValueError(f"{name}: expected a {kind} dtype{hint}, got {dtype}")
    return got
