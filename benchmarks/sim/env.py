"""The functional env core (MuJoCo Playground style): reset(key) -> State, step(state, action) -> State.

Unbatched and jit-able; batch with `jax.vmap(env.reset)` / `jax.vmap(env.step)` or
benchmarks.sim.batched.BatchedEnv. Domain randomisation (randomized config) happens inside reset. The env
holds no learnable state. Imports mujoco, jax, flax.struct and benchmarks.sim (world, task) only (never
benchmarks.tasks, hosts or graft_jax models).

Action a (float32 [8], world frame, metres): [left_xyz, left_grip, right_xyz, right_grip]. xyz is the
target TCP position; the TCP moves towards it at <= MAX_SPEED (m/s), clipped to the arm's workspace
(world.workspace_bounds, relative to the table top; a handover needs both arms).
grip >= 0.5 commands closed. Control at 1 / world.control_dt = 20 Hz (5 MJX steps of 10 ms).
Observation state s (float32 [8]): [left_tcp_xyz, left_grip, right_tcp_xyz, right_grip], grip in [0, 1]
(1 = closed; it moves by GRIP_RATE per control step). Rendered views come from benchmarks.sim.render
through benchmarks.sim.observe.make_observe on (world.model_for(m, state.params), state.data).
Episode: done when the task's success predicate holds (success = 1, reward = 1) or after
task.episode_steps control steps. `execute_chunk` runs a prefix of an action chunk (paper: 32 / 24).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct
from jaxtyping import Array, Float
from mujoco import mjx

from benchmarks.sim import world as W
from benchmarks.sim.task import CAMERA_JITTER, Task, initial_world

MAX_SPEED = 0.5  # m/s: 2.5 cm per control step
GRIP_RATE = 0.5  # grip state change per control step: open -> closed in 2 steps
GRIP_CLOSE = 0.5  # a grip command at or above it closes; a grip state at or above it is closed
CAPTURE = (0.025, 0.035, 0.03)  # |object centre - TCP| bounds (x, y, z) for a grasp to take


@struct.dataclass
class State:
    data: mjx.Data
    params: W.WorldParams
    grip: jnp.ndarray  # [2] in [0, 1]
    t: jnp.ndarray  # int32 control steps done
    obs: dict[str, Any]  # {"state": [8]}
    reward: jnp.ndarray
    done: jnp.ndarray  # bool
    success: jnp.ndarray  # bool: the predicate held at some step of this episode
    info: dict[str, Any]  # task info (sizes, targets, table_z, ...) fixed at reset


@dataclasses.dataclass(frozen=True, eq=False)  # identity hash: holds arrays
class Env:
    """One task in one config. Build with benchmarks.tasks.make_env(task_name, config)."""

    task: Task
    randomized: bool
    world: W.World
    camera_jitter: tuple[float, float] = CAMERA_JITTER  # Randomized's overhead camera moves (m, degrees)
    fovy_jitter: float = 0.0  # Randomized's overhead field of view, degrees either side of OVERHEAD_FOVY

    @property
    def episode_steps(self) -> int:
        return self.task.episode_steps

    @property
    def instruction(self) -> str:
        return self.task.instruction

    def reset(self, key: jax.Array) -> State:
        data, params, info = initial_world(self.task, self.world, key, self.randomized, self.camera_jitter,
                                           self.fovy_jitter)
        m = W.model_for(self.world.mjx_model, params)
        data = poses(m, data)
        state = State(
            data=data,
            params=params,
            grip=jnp.zeros(2),
            t=jnp.int32(0),
            obs={},
            reward=jnp.float32(0),
            done=jnp.bool_(False),
            success=jnp.bool_(False),
            info=info,
        )
        return state.replace(obs=self._obs(state))

    def step(self, state: State, action: Float[Array, "8"]) -> State:
        w, m = self.world, W.model_for(self.world.mjx_model, state.params)
        d = state.data
        a = jnp.asarray(action, jnp.float32).reshape(2, 4)
        lo, hi = workspace(state.info["table_z"])
        target = jnp.clip(a[:, :3], lo, hi)
        cmd = (a[:, 3] >= GRIP_CLOSE).astype(jnp.float32)
        grip = jnp.clip(state.grip + jnp.clip(cmd - state.grip, -GRIP_RATE, GRIP_RATE), 0.0, 1.0)
        start = d.mocap_pos[w.palm_mocap]
        delta = target - start
        norm = jnp.linalg.norm(delta, axis=-1, keepdims=True)
        delta = delta * jnp.minimum(1.0, MAX_SPEED * w.control_dt / jnp.maximum(norm, 1e-9))
        eq_active, eq_data = _grasp_update(w, d, state.grip, grip, state.params.eq_data)
        d = d.replace(eq_active=eq_active)
        m = m.replace(eq_data=eq_data)
        sep = W.FINGER_OPEN + (W.FINGER_CLOSED - W.FINGER_OPEN) * grip  # [2]

        def substep(d, k):
            # interpolate the mocap path over the substeps so welded objects are not jerked
            tcp = start + delta * (k + 1) / w.spec.substeps
            fingers = tcp[:, None, :] + jnp.stack([sep, -sep], -1)[..., None] * jnp.array([0.0, 1.0, 0.0])
            pos = (
                d.mocap_pos.at[w.palm_mocap]
                .set(tcp)
                .at[w.finger_mocap.reshape(-1)]
                .set(fingers.reshape(-1, 3))
            )
            return mjx.step(m, d.replace(mocap_pos=pos)), None

        d, _ = jax.lax.scan(substep, d, jnp.arange(w.spec.substeps))
        # mjx.step leaves xpos at the pre-integration qpos; refresh it for obs / success / render
        d = poses(m, d)
        new = state.replace(data=d, grip=grip, t=state.t + 1, params=state.params.replace(eq_data=eq_data))
        ok = jnp.asarray(self.task.success(w, new), bool)
        return new.replace(
            obs=self._obs(new),
            reward=ok.astype(jnp.float32),
            success=state.success | ok,
            done=ok | (new.t >= self.episode_steps),
        )

    def expert(self, state: State, horizon: int) -> Float[Array, "h 8"]:
        """The scripted expert's action chunk from privileged state (unbatched)."""
        return self.task.expert_chunk(self.world, state, horizon)

    def _obs(self, state: State) -> dict[str, jnp.ndarray]:
        tcp = state.data.mocap_pos[self.world.palm_mocap]
        s = jnp.concatenate([tcp[0], state.grip[:1], tcp[1], state.grip[1:]]).astype(jnp.float32)
        return {"state": s}


def execute_chunk(env: Env, state: State, chunk: Float[Array, "h 8"], n_exec: int) -> tuple[State, dict]:
    """Execute the first n_exec actions of chunk (paper: predict 32, execute 24); frozen once done.

    Returns the final state and per-step records {"state": [n, 8] before each action, "action": [n, 8],
    "done": [n]} (for datasets). Unbatched; vmap for a batch.
    """
    if chunk.ndim != 2 or chunk.shape[1] != 8:
        raise ValueError(f"chunk: expected shape [h, 8], got {tuple(chunk.shape)}")
    if not 1 <= n_exec <= chunk.shape[0]:
        raise ValueError(f"n_exec: expected 1 <= n_exec <= {chunk.shape[0]}, got {n_exec}")

    def body(s, a):
        rec = {"state": s.obs["state"], "action": a, "done": s.done}
        return step_frozen(env, s, a), rec

    return jax.lax.scan(body, state, chunk[:n_exec])


def step_frozen(env: Env, state: State, action: Float[Array, "8"]) -> State:
    """env.step, except that a world already done stays as it is (unbatched; vmap for a batch)."""
    nxt = env.step(state, action)
    return jax.tree.map(lambda x, y: jnp.where(state.done, x, y), state, nxt)


def rollout(
    env: Env, state: State, policy, horizon: int, n_exec: int, n_chunks: int, key=None
) -> tuple[State, dict]:
    """Run policy(state, key) -> chunk [horizon, 8] for n_chunks chunks of n_exec steps (unbatched)."""
    key = jax.random.PRNGKey(0) if key is None else key

    def body(carry, _):
        s, key = carry
        key, sub = jax.random.split(key)
        s, rec = execute_chunk(env, s, policy(s, sub), n_exec)
        return (s, key), rec

    (state, _), recs = jax.lax.scan(body, (state, key), None, length=n_chunks)
    return state, jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), recs)


def poses(m: mjx.Model, d: mjx.Data) -> mjx.Data:
    """Body, geom and camera poses of d.qpos / d.mocap_* (kinematics + camlight), without dynamics."""
    return mjx.camlight(m, mjx.com_pos(m, mjx.kinematics(m, d)))


def workspace(table_z) -> tuple[Float[Array, "2 3"], Float[Array, "2 3"]]:
    """(lo, hi) TCP bounds of the (left, right) arm in the world frame at table height table_z."""
    lo, hi = (jnp.array(b, jnp.float32) for b in W.workspace_bounds())
    up = jnp.array([0.0, 0.0, 1.0]) * table_z
    return lo + up, hi + up


def _grasp_update(w: W.World, d: mjx.Data, grip_old, grip_new, eq_data):
    """Grasp welds: off when a gripper opens; on (nearest object in the capture region) as it closes."""
    eq_active = d.eq_active
    if w.graspable.size == 0:
        return eq_active, eq_data
    closed_old, closed_new = grip_old >= GRIP_CLOSE, grip_new >= GRIP_CLOSE
    tcp = d.mocap_pos[w.palm_mocap]  # [2, 3]
    bodies = w.obj_body[w.graspable]
    pos, quat = d.xpos[bodies], d.xquat[bodies]  # [g, 3], [g, 4]
    rel = pos[None] - tcp[:, None]  # [2, g, 3]; palm orientation is identity so relpos is a plain offset
    inside = jnp.all(jnp.abs(rel) <= jnp.array(CAPTURE), -1)
    dist = jnp.where(inside, jnp.linalg.norm(rel, axis=-1), jnp.inf)
    pick = jax.nn.one_hot(jnp.argmin(dist, -1), bodies.size, dtype=bool) & inside  # [2, g]
    grab = (closed_new & ~closed_old)[:, None] & pick
    keep = closed_new[:, None] & eq_active[w.weld]
    eq_active = eq_active.at[w.weld].set(keep | grab)
    row = jnp.concatenate(
        [
            jnp.zeros((2, bodies.size, 3)),
            rel,
            jnp.broadcast_to(quat, (2, bodies.size, 4)),
            jnp.ones((2, bodies.size, 1)),
            jnp.zeros((2, bodies.size, 1)),
        ],
        -1,
    )
    eq_data = eq_data.at[w.weld].set(jnp.where(grab[..., None], row, eq_data[w.weld]))
    return eq_active, eq_data
