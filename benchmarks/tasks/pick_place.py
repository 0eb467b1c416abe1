"""Pick-and-place tasks: place_relative, stack_on, rank_by_size, handover. Success predicates in metres.

Left means +y (the left arm's side), front means -x (towards the robot). Imports benchmarks.sim (world,
task) and benchmarks.tasks.base only.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from benchmarks.sim import world as W
from benchmarks.sim.task import Layout, Task
from benchmarks.tasks import base

PLACE_TOL = 0.02  # place_relative: xy distance to the stated target
OFFSET = (0.0, 0.10)  # place_relative: 10 cm to the left of the reference box, centre to centre
STACK_TOL = 0.01  # stack_on: |bottom of the top block - top of the base| and footprint containment
RANK_SLOTS_X, RANK_SLOTS_Y = -0.12, (0.28, 0.16, 0.04)  # expert's line: smallest (left) .. largest (right)
RANK_GAP, RANK_LINE_TOL = 0.06, 0.015  # min y spacing between neighbours; max |x - mean x|
# Metric variants (issue 38, step 3; opt in with metric=True, the defaults are the suite's tasks).
PLACE_TOL_METRIC = 0.01  # PlaceRelative(metric=True): 1 cm, below the pixel-offset error of scale changes
# RankBySize(metric=True): each cube on a pedestal whose top is METRIC_PEDESTAL_TOP above the table; sides
# within a few percent of each other (the smallest cube's half side in METRIC_HALF, each next one larger by
# a factor 1 + METRIC_STEP), so that the pedestals' depth spread can reorder the apparent (pixel) sizes
METRIC_HALF, METRIC_STEP = (0.021, 0.024), (0.015, 0.02)
METRIC_PEDESTAL_TOP, METRIC_PEDESTAL_HALF = (0.02, 0.10), (0.03, 0.04)  # top height; half footprint
# a held cube's bottom passes >= 1.5 cm above the tallest cube's top; LIFT and LOWER still reach it in time
METRIC_CARRY_Z = 0.19
HANDOVER_HALF = 0.025  # half side of the target square (the block centre must lie inside)
HANDOVER_AT = (0.02, 0.0, 0.15)  # handover point (z above the table); both workspaces contain y = 0
DIS_COLOURS = ((0.2, 0.6, 0.9, 1.0), (0.9, 0.8, 0.2, 1.0), (0.3, 0.8, 0.3, 1.0))


def _cube(name, rgba, half=0.02):
    return W.ObjectSpec(name, "box", (half, half, half), rgba)


def _on_table(state, obj_pos, half_h, tol=0.005):
    return jnp.abs(obj_pos[2] - half_h - state.info["table_z"]) < tol


@dataclasses.dataclass(frozen=True)
class PlaceRelative(Task):
    name: str = "place_relative"
    instruction: str = "place the cube 10 cm to the left of the large box"
    episode_steps: int = base.PICK_PLACE_STEPS + 10
    # True: success within PLACE_TOL_METRIC (1 cm) of the stated metric offset instead of PLACE_TOL (2 cm)
    metric: bool = False

    def __post_init__(self):
        _check_bool("metric", self.metric)

    @property
    def tol(self) -> float:
        """The success radius (metres, xy) around the target."""
        return PLACE_TOL_METRIC if self.metric else PLACE_TOL

    def world_spec(self, randomized):
        ref = W.ObjectSpec("ref", "box", (0.045, 0.045, 0.04), (0.2, 0.3, 0.8, 1.0), graspable=False)
        return W.WorldSpec(
            objects=(_cube("cube", (0.85, 0.15, 0.15, 1.0)), ref), num_distractors=3 * randomized
        )

    def sample(self, key, table_z):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        cube = jnp.full(3, jax.random.uniform(k1, (), minval=0.015, maxval=0.02))
        ref = jax.random.uniform(
            k2, (3,), minval=jnp.array([0.025, 0.025, 0.015]), maxval=jnp.array([0.045, 0.045, 0.04])
        )
        # cube in the far-left cells, reference in the near-middle band: the target never overlaps the cube
        xy = base.grid_positions(k3, 1, [0.1, 0.22], [0.1, 0.22, 0.32])
        ref_xy = jax.random.uniform(
            k4, (2,), minval=jnp.array([-0.15, -0.04]), maxval=jnp.array([-0.02, 0.06])
        )
        pos = jnp.stack([jnp.append(xy[0], table_z + cube[2]), jnp.append(ref_xy, table_z + ref[2])])
        target = ref_xy + jnp.array(OFFSET)
        return Layout(
            obj_pos=pos,
            obj_size=jnp.stack([cube, ref]),
            marker_xy=jnp.zeros((0, 2)),
            keepout=jnp.stack([xy[0], ref_xy, target]),
            info={},
        )

    def target(self, world, state):
        ref = state.data.xpos[world.obj_body[1]]
        return ref[:2] + jnp.array(OFFSET)

    def goal_error(self, world, state):
        return jnp.linalg.norm(state.data.xpos[world.obj_body[0], :2] - self.target(world, state))

    def success(self, world, state):
        p = state.data.xpos[world.obj_body[0]]
        half = state.info["obj_size"][0, 2]
        near = self.goal_error(world, state) < self.tol
        return near & _on_table(state, p, half) & base.resting(world, state.data, 0)

    def plan(self, world, state):
        half = state.info["obj_size"][0, 2]
        place = jnp.append(self.target(world, state), state.info["table_z"] + half)
        # metric: 1 cm leaves no room for the weld's lag in the measured grasp offset
        return base.pick_place(world, state, 0, 0, place, weld_offset=self.metric), base.hold(
            state.data.mocap_pos[world.palm_mocap[1]]
        )


@dataclasses.dataclass(frozen=True)
class StackOn(Task):
    name: str = "stack_on"
    instruction: str = "stack the cube on top of the other block"
    episode_steps: int = base.PICK_PLACE_STEPS + 10

    def world_spec(self, randomized):
        base_block = W.ObjectSpec("base", "box", (0.035, 0.035, 0.03), (0.2, 0.3, 0.8, 1.0), graspable=False)
        return W.WorldSpec(
            objects=(_cube("cube", (0.85, 0.15, 0.15, 1.0)), base_block), num_distractors=3 * randomized
        )

    def sample(self, key, table_z):
        k1, k2, k3 = jax.random.split(key, 3)
        cube = jnp.full(3, jax.random.uniform(k1, (), minval=0.015, maxval=0.02))
        # base block: footprint 5-7 cm, height 2-6 cm
        blk = jax.random.uniform(
            k2, (3,), minval=jnp.array([0.025, 0.025, 0.01]), maxval=jnp.array([0.035, 0.035, 0.03])
        )
        xy = base.grid_positions(k3, 2, [-0.1, 0.02, 0.14], [0.06, 0.18, 0.3])
        pos = jnp.stack([jnp.append(xy[0], table_z + cube[2]), jnp.append(xy[1], table_z + blk[2])])
        return Layout(
            obj_pos=pos, obj_size=jnp.stack([cube, blk]), marker_xy=jnp.zeros((0, 2)), keepout=xy, info={}
        )

    def goal_error(self, world, state):
        """The cube's bottom centre to the base block's top centre."""
        d, size = state.data, state.info["obj_size"]
        up = jnp.array([0.0, 0.0, 1.0])
        p, q = d.xpos[world.obj_body[0]] - up * size[0, 2], d.xpos[world.obj_body[1]] + up * size[1, 2]
        return jnp.linalg.norm(p - q)

    def success(self, world, state):
        d, size = state.data, state.info["obj_size"]
        p, q = d.xpos[world.obj_body[0]], d.xpos[world.obj_body[1]]
        gap = (p[2] - size[0, 2]) - (q[2] + size[1, 2])
        inside = jnp.all(jnp.abs(p[:2] - q[:2]) <= size[1, :2])
        return (jnp.abs(gap) < STACK_TOL) & inside & base.resting(world, d, 0)

    def plan(self, world, state):
        size = state.info["obj_size"]
        q = state.data.xpos[world.obj_body[1]]
        place = q + jnp.array([0.0, 0.0, 1.0]) * (size[1, 2] + size[0, 2])
        return base.pick_place(world, state, 0, 0, place), base.hold(
            state.data.mocap_pos[world.palm_mocap[1]]
        )


@dataclasses.dataclass(frozen=True)
class RankBySize(Task):
    name: str = "rank_by_size"
    instruction: str = (
        "line up the three cubes in a row from the smallest on the left to the largest on the right"
    )
    episode_steps: int = 3 * base.PICK_PLACE_STEPS + 10
    # True: the cubes start on pedestals of sampled heights and differ by a few percent in side, with the
    # overhead camera's apparent sizes in an order drawn independently of the metric one (sample_metric)
    metric: bool = False

    def __post_init__(self):
        _check_bool("metric", self.metric)

    def world_spec(self, randomized):
        cubes = tuple(_cube(f"cube{i}", c, 0.027) for i, c in enumerate(DIS_COLOURS))
        if self.metric:  # objects 3..5: the pedestals (boxes, not graspable), pedestal i under cube i
            grey = (0.6, 0.6, 0.62, 1.0)
            cubes += tuple(
                W.ObjectSpec(f"pedestal{i}", "box", (0.035, 0.035, 0.03), grey, graspable=False)
                for i in range(3)
            )
        return W.WorldSpec(objects=cubes, num_distractors=3 * randomized)

    def sample(self, key, table_z):
        if self.metric:
            return self.sample_metric(key, table_z)
        k1, k2, k3 = jax.random.split(key, 3)
        steps = jax.random.uniform(
            k1, (3,), minval=jnp.array([0.012, 0.004, 0.004]), maxval=jnp.array([0.015, 0.006, 0.006])
        )
        half = jax.random.permutation(k2, jnp.cumsum(steps))  # distinct sizes, >= 8 mm apart in side length
        xy = _rank_cells(k3)
        pos = jnp.concatenate([xy, (table_z + half)[:, None]], -1)
        slots = jnp.stack([jnp.full(3, RANK_SLOTS_X), jnp.array(RANK_SLOTS_Y)], -1)
        return Layout(
            obj_pos=pos,
            obj_size=jnp.repeat(half[:, None], 3, 1),
            marker_xy=jnp.zeros((0, 2)),
            keepout=jnp.concatenate([xy, slots]),
            info={},
        )

    def sample_metric(self, key, table_z):
        """The metric variant's layout: cube i on pedestal i (objects 3 + i).

        The overhead camera (OVERHEAD_POS, looking down) sees a cube's top face of side s at depth
        d = D - p - s (D: camera height above the table top, p: pedestal top) at apparent size s / d. The
        three apparent sizes are spread evenly (in log) over the range every cube can reach with a pedestal
        top in METRIC_PEDESTAL_TOP and given out in an independently drawn order; the pedestal heights
        follow. So under the nominal camera pixel size ranks the cubes by chance (1 in 6), and only size and
        depth together, s = (s / d) * d, do.
        """
        k_size, k_step, k_perm, k_app, k_cell, k_foot = jax.random.split(key, 6)
        h0 = jax.random.uniform(k_size, (), minval=METRIC_HALF[0], maxval=METRIC_HALF[1])
        step = jax.random.uniform(k_step, (2,), minval=METRIC_STEP[0], maxval=METRIC_STEP[1])
        sides = 2 * h0 * jnp.cumprod(jnp.concatenate([jnp.ones(1), 1.0 + step]))  # ascending
        side = jax.random.permutation(k_perm, sides)  # cube i's side
        cam = W.OVERHEAD_POS[2] - table_z
        lo_p, hi_p = METRIC_PEDESTAL_TOP
        # apparent sizes every cube reaches: above the largest's on the lowest pedestal, below the smallest's
        # on the highest (non-empty: METRIC_STEP's total ratio < the depth ratio of the pedestal range)
        g_lo, g_hi = sides[2] / (cam - lo_p - sides[2]), sides[0] / (cam - hi_p - sides[0])
        level = jax.random.permutation(k_app, 3)  # cube i's apparent-size rank, independent of its size rank
        g = g_lo * (g_hi / g_lo) ** ((level + 0.5) / 3)
        top = cam - side - side / g  # pedestal top above the table, inside METRIC_PEDESTAL_TOP
        xy = _rank_cells(k_cell)
        # footprints drawn apart from the cubes: a pedestal is no ruler for the cube on it
        lo_f, hi_f = METRIC_PEDESTAL_HALF
        foot = jax.random.uniform(k_foot, (3,), minval=lo_f, maxval=hi_f)
        half = side / 2
        cube_pos = jnp.concatenate([xy, (table_z + top + half)[:, None]], -1)
        ped_pos = jnp.concatenate([xy, (table_z + top / 2)[:, None]], -1)
        ped_size = jnp.stack([foot, foot, top / 2], -1)
        slots = jnp.stack([jnp.full(3, RANK_SLOTS_X), jnp.array(RANK_SLOTS_Y)], -1)
        return Layout(
            obj_pos=jnp.concatenate([cube_pos, ped_pos]),
            obj_size=jnp.concatenate([jnp.repeat(half[:, None], 3, 1), ped_size]),
            marker_xy=jnp.zeros((0, 2)),
            keepout=jnp.concatenate([xy, slots]),
            info={},
        )

    def slots(self, state) -> jax.Array:
        """[3, 3] the expert's resting place of each cube (its size rank's slot)."""
        half = state.info["obj_size"][:3, 2]
        rank = jnp.argsort(jnp.argsort(half))  # 0 = smallest
        y = jnp.array(RANK_SLOTS_Y)[rank]
        return jnp.stack([jnp.full(3, RANK_SLOTS_X), y, state.info["table_z"] + half], -1)

    def goal_error(self, world, state):
        """Mean over the cubes of the distance to the expert's slot for its size (one line of many)."""
        return jnp.mean(jnp.linalg.norm(state.data.xpos[world.obj_body[:3]] - self.slots(state), axis=-1))

    def success(self, world, state):
        d, half = state.data, state.info["obj_size"][:3, 2]
        p = d.xpos[world.obj_body[:3]]
        y = p[jnp.argsort(half), 1]  # smallest .. largest
        ordered = jnp.all(y[:-1] - y[1:] >= RANK_GAP)
        line = jnp.all(jnp.abs(p[:, 0] - p[:, 0].mean()) < RANK_LINE_TOL)
        rest = jnp.all(  # on the table: a cube still on its pedestal does not count
            jnp.array([base.resting(world, d, i) & _on_table(state, p[i], half[i]) for i in range(3)])
        )
        return ordered & line & rest

    def plan(self, world, state):
        slots = self.slots(state)
        carry = METRIC_CARRY_Z if self.metric else base.CARRY_Z  # over the pedestals' cubes
        plans = []
        for i in range(3):  # cube i -> the slot of its rank, one after the other
            plans.append(
                base.pick_place(world, state, 0, i, slots[i], t0=i * base.PICK_PLACE_STEPS, carry_z=carry)
            )
        return base.concat(*plans), base.hold(state.data.mocap_pos[world.palm_mocap[1]])


def _rank_cells(key):
    """[3, 2] rank_by_size's start cells: three distinct y cells and both x rows used, so the start is never
    already a line (never a success), with uniform jitter."""
    ky, kx, kj = jax.random.split(key, 3)
    ys = jax.random.permutation(ky, jnp.array([0.04, 0.16, 0.28]))
    xs = jnp.array([0.06, 0.18, 0.0]).at[2].set(jnp.where(jax.random.bernoulli(kx), 0.06, 0.18))
    return jnp.stack([xs, ys], -1) + jax.random.uniform(kj, (3, 2), minval=-0.015, maxval=0.015)


def _check_bool(field, value):
    if not isinstance(value, bool):
        raise ValueError(f"{field}: expected a bool, got {value!r}")


@dataclasses.dataclass(frozen=True)
class Handover(Task):
    name: str = "handover"
    instruction: str = (
        "pick up the block with the left arm, hand it to the right arm and put it in the square"
    )
    episode_steps: int = 110

    def world_spec(self, randomized):
        target = W.MarkerSpec("target", HANDOVER_HALF, (0.95, 0.95, 0.2, 1.0))
        return W.WorldSpec(
            objects=(_cube("block", (0.85, 0.15, 0.15, 1.0)),),
            markers=(target,),
            num_distractors=3 * randomized,
        )

    def sample(self, key, table_z):
        k1, k2, k3 = jax.random.split(key, 3)
        half = jnp.full(3, jax.random.uniform(k1, (), minval=0.015, maxval=0.02))
        xy = jax.random.uniform(k2, (2,), minval=jnp.array([-0.1, 0.15]), maxval=jnp.array([0.2, 0.3]))
        tgt = jax.random.uniform(k3, (2,), minval=jnp.array([-0.1, -0.3]), maxval=jnp.array([0.2, -0.15]))
        return Layout(
            obj_pos=jnp.append(xy, table_z + half[2])[None],
            obj_size=half[None],
            marker_xy=tgt[None],
            keepout=jnp.stack([xy, tgt]),
            info={},
        )

    def goal_error(self, world, state):
        d = state.data
        return jnp.linalg.norm(d.xpos[world.obj_body[0], :2] - d.mocap_pos[world.marker_mocap[0], :2])

    def success(self, world, state):
        d = state.data
        p = d.xpos[world.obj_body[0]]
        tgt = d.mocap_pos[world.marker_mocap[0], :2]
        inside = jnp.all(jnp.abs(p[:2] - tgt) <= HANDOVER_HALF)
        return inside & _on_table(state, p, state.info["obj_size"][0, 2]) & base.resting(world, d, 0)

    def plan(self, world, state):
        d, z = state.data, state.info["table_z"]
        up = jnp.array([0.0, 0.0, 1.0])
        meet = jnp.array(HANDOVER_AT) + up * z
        p = d.xpos[world.obj_body[0]]
        held = base.held(world, d, 0)
        tcp = d.mocap_pos[world.palm_mocap]
        off = jnp.where(held[:, None], tcp - p, 0.0)  # [arm, 3]
        carry = z + base.CARRY_Z
        t_meet = base.APPROACH + base.DESCEND + base.CLOSE + base.LIFT + 14
        left = base.segments(
            [
                (p.at[2].set(carry), 0, base.APPROACH),
                (p, 0, base.DESCEND),
                (p, 1, base.CLOSE),
                (p.at[2].set(carry) + off[0], 1, base.LIFT),
                (meet + off[0], 1, 14),
                (meet + off[0], 1, 9),
                (meet + off[0], 0, 3),
                (jnp.array(W.HOME[0]) + up * z, 0, 100),
            ]
        )
        grab = meet + jnp.array([0.0, -0.015, 0.0])  # where the block will be; inside the capture region
        tgt = jnp.append(d.mocap_pos[world.marker_mocap[0], :2], z + state.info["obj_size"][0, 2] + base.DROP)
        right = base.segments(
            [
                (tcp[1], 0, t_meet - 20),
                (meet + jnp.array([0.0, -0.08, 0.0]), 0, 20),
                (grab, 0, 6),
                (grab, 1, 6),
                ((tgt + off[1]).at[2].set(carry), 1, 20),
                (tgt + off[1], 1, base.LOWER),
                (tgt + off[1], 0, base.OPEN),
                ((tgt + off[1]).at[2].set(carry), 0, 100),
            ]
        )
        return left, right
