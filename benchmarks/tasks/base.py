"""Shared pieces of the task suite: scripted-expert plans (timed per-arm waypoint segments re-targeted from
privileged state at every chunk) and success helpers in metres. The Task interface and initial-world
sampling live in benchmarks.sim.task. Imports benchmarks.sim.world and jax only.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from benchmarks.sim import world as W

CARRY_Z = 0.15  # TCP height above the table top while moving between objects
DROP = 0.003  # a placed object is released this far above its resting height
REST_SPEED = 0.05  # m/s: an object slower than this counts as resting
# pick-and-place segment durations (control steps at 20 Hz, MAX_SPEED 0.5 m/s = 2.5 cm/step)
APPROACH, DESCEND, CLOSE, LIFT, CARRY, LOWER, OPEN, RETREAT = 20, 7, 3, 6, 20, 7, 3, 5
PICK_PLACE_STEPS = APPROACH + DESCEND + CLOSE + LIFT + CARRY + LOWER + OPEN + RETREAT


# ---- expert plans ------------------------------------------------------------------------------------


def hold(pos, grip=0.0, end=10_000):
    """A one-segment plan: stay at pos."""
    return jnp.concatenate([pos, jnp.array([grip])])[None], np.array([end])


def pick_place(
    world: W.World,
    state,
    arm: int,
    obj: int,
    place_centre,
    t0: int = 0,
    approach: int = APPROACH,
    carry_z: float = CARRY_Z,
    weld_offset: bool = False,
):
    """Segments of a top-down pick of object obj and place of its centre at place_centre, from step t0.

    The TCP grasps at the object centre; once held, the TCP keeps its offset from the object: the one
    measured now, or with weld_offset the weld's own (its relpose), which leaves out the lag of the soft
    weld while the TCP moves (up to ~1.5 cm at MAX_SPEED; a placement to 1 cm needs it). The TCP moves
    between the two at carry_z above the table top.
    """
    d, z = state.data, state.info["table_z"]
    tcp = d.mocap_pos[world.palm_mocap[arm]]
    pos = d.xpos[world.obj_body[obj]]
    if weld_offset:
        g = int(np.nonzero(world.graspable == obj)[0][0])
        measured = -state.params.eq_data[world.weld[arm, g], 3:6]  # relpos = object - TCP at the grasp
    else:
        measured = tcp - pos
    off = jnp.where(held(world, d, obj)[arm], measured, 0.0)
    up = jnp.array([0.0, 0.0, 1.0])
    carry = z + carry_z
    grasp_at = pos + off
    over_pick = grasp_at.at[2].set(carry)
    place = place_centre + off + up * DROP
    over_place = place.at[2].set(carry)
    seq = [
        (over_pick, 0, approach),
        (pos, 0, DESCEND),
        (pos, 1, CLOSE),
        (over_pick, 1, LIFT),
        (over_place, 1, CARRY),
        (place, 1, LOWER),
        (place, 0, OPEN),
        (over_place, 0, RETREAT),
    ]
    return segments(seq, t0)


def segments(seq, t0: int = 0):
    """[(xyz, grip, duration), ...] -> (targets [K, 4], ends [K])."""
    targets = jnp.stack(
        [jnp.concatenate([jnp.asarray(p, jnp.float32), jnp.array([g], jnp.float32)]) for p, g, _ in seq]
    )
    return targets, t0 + np.cumsum([n for _, _, n in seq])


def concat(*plans):
    return jnp.concatenate([p[0] for p in plans]), np.concatenate([p[1] for p in plans])


# ---- success helpers (metres) ---------------------------------------------------------------------------


def held(world: W.World, d: mjx.Data, obj: int) -> jax.Array:
    """[2] whether each arm's weld on object obj is active (False for non-graspable objects)."""
    g = np.nonzero(world.graspable == obj)[0]
    if g.size == 0:
        return jnp.zeros(2, bool)
    return d.eq_active[world.weld[:, g[0]]]


def resting(world: W.World, d: mjx.Data, obj: int) -> jax.Array:
    """Released by both arms and slower than REST_SPEED."""
    v = d.qvel[world.obj_vadr[obj] : world.obj_vadr[obj] + 3]
    return ~jnp.any(held(world, d, obj)) & (jnp.linalg.norm(v) < REST_SPEED)


def half_height(shape: str, size) -> jax.Array:
    """Half height of an upright box / sphere / z-axis capsule of MuJoCo size."""
    return {"box": size[2], "sphere": size[0], "capsule": size[0] + size[1]}[shape]


def grid_positions(key, n: int, xs, ys, jitter: float = 0.015):
    """n distinct cells of the xs x ys grid, in random order, with uniform jitter: [n, 2]."""
    cells = jnp.stack(jnp.meshgrid(jnp.asarray(xs), jnp.asarray(ys), indexing="ij"), -1).reshape(-1, 2)
    k1, k2 = jax.random.split(key)
    pick = jax.random.permutation(k1, cells.shape[0])[:n]
    return cells[pick] + jax.random.uniform(k2, (n, 2), minval=-jitter, maxval=jitter)
