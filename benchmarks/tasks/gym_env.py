"""gymnasium wrappers over the functional core: SpatialGraftEnv (one world) and SpatialGraftVectorEnv (vmap).

A thin adapter over benchmarks.sim.env and benchmarks.sim.observe. `register_all()` registers the ids
(importing this module registers nothing): SpatialGraft/<Task>-v0 (clean) and
SpatialGraft/<Task>Randomized-v0, Task in CamelCase (TouchTop, PlaceRelative, StackOn, RankBySize,
Handover). Observation (Dict): benchmarks.sim.observe's dict (rgb, depth_mm uint16 mm, K, T_cam_to_world,
state) plus instruction (Text) and task_id (Discrete). Action: Box [8] (see benchmarks/sim/env.py).
terminated = success, truncated = episode step limit. images=False drops rgb / depth_mm (state-only,
much faster).
Vector: gym.make_vec(id, num_envs=N, vectorization_mode="vector_entry_point") -> SpatialGraftVectorEnv.
Imports gymnasium, jax, benchmarks.sim and benchmarks.tasks (the registry) only; it lives beside the tasks
because benchmarks.sim never imports them.
"""

from __future__ import annotations

import string

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces

from benchmarks.sim import render as R
from benchmarks.sim import sim_jit
from benchmarks.sim import world as W
from benchmarks.sim.observe import make_observe
from benchmarks.tasks import TASKS, make_env

TASK_IDS = {name: i for i, name in enumerate(TASKS)}
CHARSET = frozenset(string.ascii_letters + string.digits + " ,.-'")


def _camel(name: str) -> str:
    return "".join(p.capitalize() for p in name.split("_"))


def observation_space(images: bool = True, height: int = R.HEIGHT, width: int = R.WIDTH) -> spaces.Dict:
    # finite bounds: focal lengths stay < 1e4 px; poses stay within a 10 m cube; TCP within the workspace
    d = {
        "K": spaces.Box(0.0, 1e4, (3, 3, 3), np.float32),
        "T_cam_to_world": spaces.Box(-10.0, 10.0, (3, 4, 4), np.float32),
        "state": spaces.Box(-1.0, 1.0, (8,), np.float32),
        "instruction": spaces.Text(max_length=200, min_length=1, charset=CHARSET),
        "task_id": spaces.Discrete(len(TASK_IDS)),
    }
    if images:
        d["rgb"] = spaces.Box(0, 255, (3, height, width, 3), np.uint8)
        d["depth_mm"] = spaces.Box(0, 65535, (3, height, width), np.uint16)
    return spaces.Dict(d)


def action_space() -> spaces.Box:
    """Per-arm targets in the world frame (the env clips to each arm's workspace), grip in [0, 1]."""
    lo, hi = W.workspace_bounds()
    dz = np.array([0.0, 0.0, 0.05])  # the table top moves +-5 cm in the randomized config
    lo, hi = lo - dz, hi + dz
    lo = np.concatenate([lo[0], [0.0], lo[1], [0.0]]).astype(np.float32)
    hi = np.concatenate([hi[0], [1.0], hi[1], [1.0]]).astype(np.float32)
    return spaces.Box(lo, hi, dtype=np.float32)


class SpatialGraftEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(
        self,
        task: str = "touch_top",
        config: str = "clean",
        images: bool = True,
        height: int = R.HEIGHT,
        width: int = R.WIDTH,
    ):
        self.core = make_env(task, config)
        self.task_id = TASK_IDS[task]
        self.observation_space = observation_space(images, height, width)
        self.action_space = action_space()
        self._reset = sim_jit(self.core.reset)
        self._step = sim_jit(self.core.step)
        self._observe = sim_jit(make_observe(self.core, images, height, width))
        self._state = None

    def _obs(self) -> dict:
        o = {k: np.asarray(v) for k, v in self._observe(self._state).items()}
        return dict(o, instruction=self.core.instruction, task_id=self.task_id)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        self._state = self._reset(key)
        return self._obs(), {"success": False}

    def step(self, action):
        a = np.asarray(action, np.float32)
        if a.shape != (8,):
            raise ValueError(f"action: expected shape (8,), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("action: expected finite values")
        self._state = self._step(self._state, jnp.asarray(a))
        s = self._state
        success = bool(s.success)
        truncated = bool(s.done) and not success
        return self._obs(), float(s.reward), success, truncated, {"success": success}


class SpatialGraftVectorEnv(gym.vector.VectorEnv):
    """num_envs worlds stepped by one jit(vmap(step)); finished worlds reset on their next step
    (gymnasium's NEXT_STEP autoreset: that step returns the reset observation, reward 0)."""

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        task: str = "touch_top",
        config: str = "clean",
        num_envs: int = 4,
        images: bool = True,
        height: int = R.HEIGHT,
        width: int = R.WIDTH,
    ):
        self.core = make_env(task, config)
        self.num_envs = num_envs
        self.task_id = TASK_IDS[task]
        self.single_observation_space = observation_space(images, height, width)
        self.single_action_space = action_space()
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        observe = make_observe(self.core, images, height, width)
        core = self.core

        def step(state, action, key):
            stepped = core.step(state, action)
            fresh = core.reset(key)
            new = jax.tree.map(lambda a, b: jnp.where(state.done, a, b), fresh, stepped)
            return new, observe(new)

        def reset(keys):
            s = jax.vmap(core.reset)(keys)
            return s, jax.vmap(observe)(s)

        self._step = sim_jit(jax.vmap(step))
        self._reset = sim_jit(reset)
        self._key = jax.random.PRNGKey(0)
        self._state = None

    def _obs(self, o) -> dict:
        o = {k: np.asarray(v) for k, v in o.items()}
        return dict(
            o,
            instruction=(self.core.instruction,) * self.num_envs,
            task_id=np.full(self.num_envs, self.task_id, np.int64),
        )

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        self._key, sub = jax.random.split(self._key)
        self._state, o = self._reset(jax.random.split(sub, self.num_envs))
        return self._obs(o), {}

    def step(self, actions):
        a = np.asarray(actions, np.float32)
        if a.shape != (self.num_envs, 8):
            raise ValueError(f"actions: expected shape ({self.num_envs}, 8), got {a.shape}")
        self._key, sub = jax.random.split(self._key)
        was_done = np.asarray(self._state.done)
        self._state, o = self._step(self._state, jnp.asarray(a), jax.random.split(sub, self.num_envs))
        s = self._state
        success = np.asarray(s.success) & ~was_done
        truncated = np.asarray(s.done) & ~np.asarray(s.success) & ~was_done
        reward = np.where(was_done, 0.0, np.asarray(s.reward))
        return self._obs(o), reward, success, truncated, {"success": success}


def register_all() -> None:
    """Register SpatialGraft/<Task>[Randomized]-v0 with gymnasium (idempotent; import registers nothing)."""
    for name in TASKS:
        for config, suffix in (("clean", ""), ("randomized", "Randomized")):
            env_id = f"SpatialGraft/{_camel(name)}{suffix}-v0"
            if env_id not in gym.registry:
                gym.register(
                    env_id,
                    entry_point="benchmarks.tasks.gym_env:SpatialGraftEnv",
                    vector_entry_point="benchmarks.tasks.gym_env:SpatialGraftVectorEnv",
                    kwargs={"task": name, "config": config},
                    max_episode_steps=None,
                    disable_env_checker=True,
                )
