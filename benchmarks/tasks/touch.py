"""touch_top: put the left gripper's TCP on the top centre of a box of random size, within 1 cm.

The fast-to-learn task of the CPU demo. Imports benchmarks.sim (world, task) and benchmarks.tasks.base only.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from benchmarks.sim import world as W
from benchmarks.sim.task import Layout, Task
from benchmarks.tasks import base

TOL = 0.01  # metres, 3-D distance TCP -> top centre


@dataclasses.dataclass(frozen=True)
class TouchTop(Task):
    name: str = "touch_top"
    instruction: str = "touch the centre of the top of the box with the left gripper"
    episode_steps: int = 50

    def world_spec(self, randomized: bool) -> W.WorldSpec:
        box = W.ObjectSpec("box", "box", (0.04, 0.04, 0.05), (0.85, 0.2, 0.15, 1.0), graspable=False)
        return W.WorldSpec(objects=(box,), num_distractors=3 if randomized else 0)

    def sample(self, key, table_z) -> Layout:
        k_pos, k_size = jax.random.split(key)
        # half sizes: footprint 3-8 cm, height 2-10 cm; the box sits in the left arm's workspace
        size = jax.random.uniform(
            k_size, (3,), minval=jnp.array([0.015, 0.015, 0.01]), maxval=jnp.array([0.04, 0.04, 0.05])
        )
        xy = jax.random.uniform(k_pos, (2,), minval=jnp.array([-0.12, 0.02]), maxval=jnp.array([0.2, 0.3]))
        pos = jnp.array([xy[0], xy[1], table_z + size[2]])
        return Layout(
            obj_pos=pos[None], obj_size=size[None], marker_xy=jnp.zeros((0, 2)), keepout=xy[None], info={}
        )

    def top_centre(self, world: W.World, state) -> jax.Array:
        d = state.data
        b = world.obj_body[0]
        return d.xpos[b] + d.xmat[b] @ jnp.array([0.0, 0.0, state.params.geom_size[world.obj_geom[0], 2]])

    def oracle_target(self, world: W.World, state) -> jax.Array:
        return self.top_centre(world, state)  # the point to touch

    def goal_error(self, world: W.World, state) -> jax.Array:
        tcp = state.data.mocap_pos[world.palm_mocap[0]]
        return jnp.linalg.norm(tcp - self.top_centre(world, state))

    def success(self, world: W.World, state) -> jax.Array:
        return self.goal_error(world, state) < TOL

    def plan(self, world: W.World, state):
        top = self.top_centre(world, state)
        left = base.segments([(top + jnp.array([0.0, 0.0, 0.06]), 0, base.APPROACH), (top, 0, 30)])
        right = base.hold(state.data.mocap_pos[world.palm_mocap[1]])
        return left, right
