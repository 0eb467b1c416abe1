"""The observation contract every host, backbone and simulator shares: view names and order, which views are
the wrist cameras, the depth range and the millimetre <-> metre conversion.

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
