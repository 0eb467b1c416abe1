"""The task interface the env runs (Task, Layout) and initial-world sampling with domain randomisation.

A task supplies: world_spec(randomized), sample(key, table_z) -> Layout, success(world, state) -> bool,
goal_error(world, state) -> metres, plan(world, state) -> (left segments, right segments); each segment
list is (targets [K, 4] = xyz + grip, ends [K] step index at which the segment ends). expert_chunk turns
the plan into actions for steps t..t+h-1. The tasks themselves live in benchmarks.tasks, which imports
this module; this module imports benchmarks.sim.world and jax only (never benchmarks.tasks).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from benchmarks.sim import world as W


@struct.dataclass
class Layout:
    """A task's initial scene (relative quantities already resolved to world metres)."""

    obj_pos: jnp.ndarray  # [n_obj, 3] centres
    obj_size: jnp.ndarray  # [n_obj, 3] MuJoCo geom sizes
    marker_xy: jnp.ndarray  # [n_markers, 2]
    keepout: jnp.ndarray  # [k, 2] xy that distractors must keep clear of (objects, targets)
    info: dict  # task-specific arrays kept in State.info


@dataclasses.dataclass(frozen=True)
class Task:
    name: str
    instruction: str
    episode_steps: int
    default_config: str = "clean"  # what benchmarks.tasks.make_env(name) builds without a config

    def world_spec(self, randomized: bool) -> W.WorldSpec:
        raise NotImplementedError

    def sample(self, key: jax.Array, table_z: jax.Array) -> Layout:
        raise NotImplementedError

    def success(self, world: W.World, state) -> jax.Array:
        raise NotImplementedError

    def plan(self, world: W.World, state):
        raise NotImplementedError

    def goal_error(self, world: W.World, state) -> jax.Array:
        """Metres from the state to the task's goal (the quantity its success predicate thresholds, or the
        expert's placement): how near a failed episode came, which the binary success rate cannot show."""
        raise NotImplementedError

    def oracle_target(self, world: W.World, state) -> jax.Array:
        """World xyz [3] of what the instruction is about (privileged: the diagnostics and the oracle
        ablations): object 0's centre, which every expert reaches for first; a task may refine it."""
        return state.data.xpos[world.obj_body[0]]

    def expert_chunk(self, world: W.World, state, horizon: int) -> jax.Array:
        """Actions [horizon, 8] for steps t..t+horizon-1 of the timed plan, re-targeted from the state."""
        steps = state.t + jnp.arange(horizon)
        arms = []
        for targets, ends in self.plan(world, state):
            idx = jnp.minimum(jnp.searchsorted(jnp.asarray(ends), steps, side="right"), len(ends) - 1)
            arms.append(jnp.asarray(targets)[idx])
        return jnp.concatenate(arms, -1).astype(jnp.float32)


# Randomized's overhead camera jitter: up to (metres per axis, degrees per axis of the rotation vector)
CAMERA_JITTER = (0.03, 2.5)


def initial_world(task: Task, world: W.World, key: jax.Array, randomized: bool,
                  camera_jitter: tuple[float, float] = CAMERA_JITTER, fovy_jitter: float = 0.0):
    """(mjx.Data before forward, WorldParams, info) of a fresh episode; randomisation only if randomized
    (the overhead camera then moves up to camera_jitter: metres per axis, degrees per rotation axis, and
    its vertical field of view up to fovy_jitter degrees either side of OVERHEAD_FOVY)."""
    m = world.mjx_model
    k_table, k_cam, k_col, k_light, k_dis, k_task = jax.random.split(key, 6)
    table_z = jax.random.uniform(k_table, (), minval=-0.05, maxval=0.05) if randomized else jnp.float32(0)
    lay = task.sample(k_task, table_z)
    params = W.default_params(world)
    qpos = jnp.asarray(m.qpos0)
    for i, q in enumerate(world.obj_qadr):
        qpos = qpos.at[q : q + 3].set(lay.obj_pos[i])
    params = params.replace(geom_size=params.geom_size.at[world.obj_geom].set(lay.obj_size))
    eq_active = jnp.asarray(m.eq_active0).at[world.weld.reshape(-1)].set(False)
    if randomized and world.dis_body.size:
        qpos, eq_active, params = _distractors(world, k_dis, table_z, lay.keepout, qpos, eq_active, params)
    mpos = (
        jnp.zeros((m.nmocap, 3)).at[world.table_mocap].set(jnp.array([0.0, 0.0, table_z - W.TABLE_HALF[2]]))
    )
    mquat = jnp.zeros((m.nmocap, 4)).at[:, 0].set(1.0)
    cam_pos, cam_quat = jnp.array(W.OVERHEAD_POS), jnp.array([1.0, 0, 0, 0])
    if randomized:  # overhead camera jitter (CAMERA_JITTER: +-3 cm per axis, a rotation of up to ~4 degrees)
        kp, kr = jax.random.split(k_cam)
        shift, tilt_deg = camera_jitter
        cam_pos = cam_pos + jax.random.uniform(kp, (3,), minval=-shift, maxval=shift)
        rotvec = jax.random.uniform(kr, (3,), minval=-1.0, maxval=1.0) * jnp.deg2rad(tilt_deg)
        cam_quat = _quat_from_rotvec(rotvec)
        if fovy_jitter:  # a key folded from k_cam: every other draw stays the one Randomized makes
            fovy = W.OVERHEAD_FOVY + jax.random.uniform(jax.random.fold_in(k_cam, 1), (), minval=-fovy_jitter,
                                                        maxval=fovy_jitter)
            params = params.replace(cam_fovy=params.cam_fovy.at[world.camera_ids[0]].set(fovy))
    mpos = mpos.at[world.camera_mocap].set(cam_pos)
    mquat = mquat.at[world.camera_mocap].set(cam_quat)
    home = jnp.array(W.HOME) + jnp.array([0.0, 0.0, 1.0]) * table_z
    mpos = mpos.at[world.palm_mocap].set(home)
    for a in range(2):
        for k, sgn in enumerate((1.0, -1.0)):
            mpos = mpos.at[world.finger_mocap[a, k]].set(home[a] + jnp.array([0.0, sgn * W.FINGER_OPEN, 0.0]))
    if world.marker_mocap.size:
        mz = jnp.full((world.marker_mocap.size, 1), table_z + 0.0005)
        mpos = mpos.at[world.marker_mocap].set(jnp.concatenate([lay.marker_xy, mz], -1))
    if randomized:
        params = _colours_and_light(world, k_col, k_light, params)
    data = world.data0.replace(qpos=qpos, mocap_pos=mpos, mocap_quat=mquat, eq_active=eq_active)
    info = dict(lay.info, table_z=jnp.float32(table_z), obj_size=lay.obj_size)
    return data, params, info


# ---- randomisation helpers --------------------------------------------------------------------------------


def _distractors(world, key, table_z, keepout, qpos, eq_active, params):
    n = world.dis_body.size
    k_n, k_cell, k_size, k_yaw = jax.random.split(key, 4)
    count = jax.random.randint(k_n, (), 1, n + 1)  # 1..n active
    cells = jnp.stack(
        jnp.meshgrid(jnp.linspace(-0.22, 0.22, 5), jnp.linspace(-0.36, 0.36, 7), indexing="ij"), -1
    ).reshape(-1, 2)
    # 11.5 cm > the largest sum of bounding radii (reference box 6.4 cm + lying capsule 4.4 cm)
    clear = jnp.min(jnp.linalg.norm(cells[:, None] - keepout[None], axis=-1), -1) > 0.115
    score = jnp.where(clear, jax.random.uniform(k_cell, (cells.shape[0],)), -1.0)
    xy = cells[jnp.argsort(-score)[:n]]
    size = jax.random.uniform(k_size, (n, 3), minval=0.012, maxval=0.022)
    yaw = jax.random.uniform(k_yaw, (n,), maxval=2 * jnp.pi)
    for i in range(n):
        shape = W.DISTRACTOR_SHAPES[i % 3]
        s = size[i] if shape == "box" else jnp.array([size[i, 0], size[i, 1], size[i, 1]])
        qz = jnp.array([jnp.cos(yaw[i] / 2), 0.0, 0.0, jnp.sin(yaw[i] / 2)])
        if shape == "capsule":  # lying on its side: rotate z onto x, then yaw
            qz = _quat_mul(qz, jnp.array([np.sqrt(0.5), 0.0, np.sqrt(0.5), 0.0]))
        hz = s[2] if shape == "box" else s[0]
        active = i < count
        q = world.dis_qadr[i]
        pos = jnp.where(active, jnp.array([xy[i, 0], xy[i, 1], table_z + hz]), qpos[q : q + 3])
        qpos = qpos.at[q : q + 3].set(pos).at[q + 3 : q + 7].set(jnp.where(active, qz, qpos[q + 3 : q + 7]))
        eq_active = eq_active.at[world.dis_eq[i]].set(~active)
        params = params.replace(geom_size=params.geom_size.at[world.dis_geom[i]].set(s))
    return qpos, eq_active, params


def _colours_and_light(world, k_col, k_light, params):
    k1, k2, k3, k4 = jax.random.split(k_col, 4)
    rgba = params.geom_rgba
    movable = np.concatenate([world.obj_geom, world.dis_geom, world.marker_geom]).astype(np.int32)
    rgb = jax.random.uniform(k1, (movable.size, 3), minval=0.1, maxval=0.95)
    rgba = rgba.at[movable, :3].set(rgb)
    grey = jax.random.uniform(k2, (), minval=0.3, maxval=0.7)
    tint = jax.random.uniform(k3, (3,), minval=-0.08, maxval=0.08)
    rgba = rgba.at[world.table_geom, :3].set(jnp.clip(grey + tint, 0.0, 1.0))
    robot = rgba[world.robot_geom, :3] + jax.random.uniform(
        k4, (world.robot_geom.size, 1), minval=-0.1, maxval=0.1
    )
    rgba = rgba.at[world.robot_geom, :3].set(jnp.clip(robot, 0.0, 1.0))
    kd, ki = jax.random.split(k_light)
    d = jnp.array([-0.2, -0.1, -1.0]) + jnp.concatenate(
        [jax.random.uniform(kd, (2,), minval=-0.4, maxval=0.4), jnp.zeros(1)]
    )
    light_dir = jnp.broadcast_to(d / jnp.linalg.norm(d), params.light_dir.shape)
    diffuse = jnp.broadcast_to(
        jax.random.uniform(ki, (), minval=0.45, maxval=0.95), params.light_diffuse.shape
    )
    return params.replace(geom_rgba=rgba, light_dir=light_dir, light_diffuse=diffuse)


def _quat_from_rotvec(v):
    angle = jnp.linalg.norm(v)
    axis = v / jnp.maximum(angle, 1e-12)
    return jnp.concatenate([jnp.cos(angle / 2)[None], jnp.sin(angle / 2) * axis])


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )
