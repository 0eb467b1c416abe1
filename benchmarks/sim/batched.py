"""BatchedEnv: one env's reset, observe, step and expert, jitted over a batch of worlds.

    sim = benchmarks.tasks.batched_env("touch_top", "clean", (72, 96))   # cached: one per process
    state = sim.reset(keys)                       # keys [b 2] uint32 -> State with a leading world axis
    obs = sim.observe(state)                      # benchmarks.sim.observe's dict, batched
    state = sim.execute(state, chunk, n_exec)     # the first n_exec actions of chunk [b h 8]
    metres = sim.goal_error(state)                # Task.goal_error [b]
    xyz = sim.oracle_target(state)                # Task.oracle_target [b 3] (privileged)

Collection (benchmarks.data.collect), evaluation, the diagnostics, the grasp probe and the serving client all
step through the one cached BatchedEnv of a task, config and image size, so its XLA compiles are paid once
per process and batch shape. They are what the CPU pays for: on one core of the 2-core machine reset
takes ~7 s to compile, observe ~2 s and a step ~24 s, while a whole 10-world episode rolls out in 1.5 s.
Hence one compiled control step, called n_exec times a chunk, rather than a scan of n_exec steps: every
n_exec, and collection's observe-between-steps loop, runs the same executable (a scan of 12 steps compiles
no faster than one step). Imports benchmarks.sim only.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from benchmarks.sim import sim_jit
from benchmarks.sim.env import Env, State, step_frozen
from benchmarks.sim.observe import make_observe


@dataclasses.dataclass(frozen=True, eq=False)
class BatchedEnv:
    env: Env
    image_hw: tuple[int, int]
    reset: Callable  # keys [b 2] -> State
    observe: Callable  # State -> {"rgb", "depth_mm", "K", "T_cam_to_world", "state"}, batched
    step: Callable  # (State, action [b 8]) -> State, a world frozen once done (sim.env.step_frozen)
    expert: Callable  # (State, horizon) -> the scripted expert's chunks [b horizon 8], horizon static
    goal_error: Callable  # State -> Task.goal_error [b] metres
    oracle_target: Callable  # State -> Task.oracle_target [b 3]: what the instruction is about (privileged)

    @classmethod
    def of(cls, env: Env, image_hw: tuple[int, int]) -> BatchedEnv:
        h, w = image_hw
        return cls(
            env=env, image_hw=(h, w),
            reset=sim_jit(jax.vmap(env.reset)),
            observe=sim_jit(jax.vmap(make_observe(env, images=True, height=h, width=w))),
            step=sim_jit(jax.vmap(lambda s, a: step_frozen(env, s, a))),
            expert=sim_jit(jax.vmap(env.expert, in_axes=(0, None)), static_argnums=1),
            goal_error=jax.jit(jax.vmap(lambda st: env.task.goal_error(env.world, st))),
            oracle_target=jax.jit(jax.vmap(lambda st: env.task.oracle_target(env.world, st))),
        )

    def compile(self, batch: int) -> None:
        """Compile reset, observe and step for `batch` worlds ahead of their first call: jit's cache keeps
        an ahead-of-time compile for the later calls of the same shapes (a thread can do this early)."""
        keys = jax.ShapeDtypeStruct((batch, 2), jnp.uint32)
        state = jax.eval_shape(self.reset, keys)
        self.reset.lower(keys).compile()
        self.observe.lower(state).compile()
        self.step.lower(state, jax.ShapeDtypeStruct((batch, 8), jnp.float32)).compile()

    def execute(self, state: State, chunk: Float[Array, "b h 8"], n_exec: int) -> State:
        """The first n_exec actions of every world's chunk, one compiled step each (as
        benchmarks.sim.env.execute_chunk, batched)."""
        if chunk.ndim != 3 or chunk.shape[2] != 8:
            raise ValueError(f"chunk: expected shape [b, h, 8], got {tuple(chunk.shape)}")
        if not 1 <= n_exec <= chunk.shape[1]:
            raise ValueError(f"n_exec: expected 1 <= n_exec <= {chunk.shape[1]}, got {n_exec}")
        for i in range(n_exec):
            state = self.step(state, chunk[:, i])
        return state
