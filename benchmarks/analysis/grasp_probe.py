"""Where the gripper is when it closes, in closed loop on a pick task: the grasp funnel of a policy.

    python -m benchmarks.analysis.grasp_probe [--checkpoint RUN_DIR [--step N] [--mode bank_off]]
        [--task place_relative] [--config clean] [--seeds 3000000:50] [--num-steps 10] [--n-exec 12]
        [--out PATH]

Without --checkpoint the scripted expert acts (replanning every chunk, as it collected the
demonstrations): the reference, which closes on the cube and takes it. Per episode, stepped one control
step at a time: the first step whose grip crosses the close threshold (benchmarks.sim.env: a grasp
takes only there, on the nearest graspable object within CAPTURE of the TCP), the cube's offset from
the TCP then, whether the weld took, whether the cube rose LIFTED_M, and success. The summary is the
funnel (closed -> captured -> lifted -> success), the offset per axis against CAPTURE, and how the TCP
at the close follows the cube across scenes: the least-squares slope of TCP x (y) on cube x (y) is 1
for a policy that goes where the cube is and 0 for one that goes to the same place in every scene.
JSON: benchmarks/results/grasp_probe_<task>_<config>.json unless --out.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import json
import os
import sys
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from benchmarks import policy
from benchmarks.data.fileio import write_json
from benchmarks.sim.env import CAPTURE, GRIP_CLOSE
from benchmarks.tasks import TASKS, base, batched_env, make_env
from benchmarks.tasks.seeds import VALIDATION_SEEDS, resolve_seeds
from graft_jax.modes import Mode

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PICKS = {"place_relative": (0, 0), "stack_on": (0, 0)}  # task -> (arm, object) its expert picks
LIFTED_M = 0.02  # the cube's rise above its start that counts as lifted
EXPERT_HORIZON = 32  # the expert's chunk when it collected the demonstrations (benchmarks.data.collect)


@dataclasses.dataclass(frozen=True)
class GraspProbeArgs:
    checkpoint: str | None = None  # a benchmarks.run.train run dir; None: the scripted expert
    step: int | None = None  # the run's checkpoint step (None: its latest)
    # as benchmarks.run.evaluate; None: graft on a grafted checkpoint, base on an ungrafted one
    mode: Mode | None = None
    task: Literal["place_relative", "stack_on"] = "place_relative"
    config: Literal["clean", "randomized"] = "clean"
    seeds: str = VALIDATION_SEEDS  # as benchmarks.run.evaluate: "START:COUNT" or "demos:START:COUNT"
    num_steps: int = 10  # sampler steps
    n_exec: int = 12  # executed prefix of each chunk
    out: str | None = None


def probe(next_chunk, task: str, config: str, seeds, n_exec: int, image_hw=(72, 96)) -> dict[str, np.ndarray]:
    """Roll next_chunk(state, raw observation, chunk index) -> [b, h, 8] out; per-episode arrays (metres)."""
    sim = batched_env(task, config, tuple(image_hw))
    env, arm, obj = sim.env, *PICKS[task]
    w = env.world
    held = _held_fn(task, config)
    state = sim.reset(jnp.stack([jax.random.PRNGKey(s) for s in seeds]))
    b = len(seeds)
    start_z = np.asarray(state.data.xpos[:, w.obj_body[obj], 2])
    out = {"closed": np.zeros(b, bool), "captured": np.zeros(b, bool), "captured_any": np.zeros(b, bool),
           "close_step": np.full(b, -1), "tcp": np.full((b, 3), np.nan), "cube": np.full((b, 3), np.nan),
           "rise": np.zeros(b)}
    for c in range(-(-env.episode_steps // n_exec)):
        raw = {k: np.asarray(v) for k, v in sim.observe(state).items()}
        chunk = np.asarray(next_chunk(state, raw, c))
        for j in range(n_exec):
            tcp = np.asarray(state.data.mocap_pos[:, w.palm_mocap[arm]])
            cube = np.asarray(state.data.xpos[:, w.obj_body[obj]])
            grip_before, live = np.asarray(state.grip[:, arm]), ~np.asarray(state.done)
            state = sim.step(state, jnp.asarray(chunk[:, j]))
            closes = live & (grip_before < GRIP_CLOSE) & (np.asarray(state.grip[:, arm]) >= GRIP_CLOSE)
            took = np.asarray(held(state))
            first = closes & ~out["closed"]
            out["tcp"][first], out["cube"][first] = tcp[first], cube[first]
            out["close_step"][first] = c * n_exec + j
            out["captured"] |= first & took
            out["captured_any"] |= closes & took
            out["closed"] |= closes
            rise = np.asarray(state.data.xpos[:, w.obj_body[obj], 2]) - start_z
            out["rise"] = np.maximum(out["rise"], rise)
        if bool(np.all(np.asarray(state.done))):
            break
    out["success"] = np.asarray(state.success, bool)
    out["goal_error"] = np.asarray(sim.goal_error(state), np.float64)
    return out


@functools.lru_cache(maxsize=8)
def _held_fn(task: str, config: str):
    """Whether the pick's weld holds, over a batch, jitted once per task and config."""
    env = make_env(task, config)
    arm, obj = PICKS[task]
    return jax.jit(jax.vmap(lambda s: base.held(env.world, s.data, obj)[arm]))


def summarize(r: dict[str, np.ndarray]) -> dict:
    """The funnel, the close offset against CAPTURE and the TCP's slope on the cube (closed episodes)."""
    n, closed = len(r["closed"]), r["closed"]
    rate = lambda x: float(np.mean(x))  # noqa: E731
    s = {"episodes": n, "closed": rate(closed), "captured_at_first_close": rate(r["captured"]),
         "captured_any": rate(r["captured_any"]), "lifted": rate(r["rise"] > LIFTED_M),
         "success": rate(r["success"]), "goal_error_cm": float(r["goal_error"].mean() * 100)}
    if closed.sum() >= 2:
        rel = r["cube"][closed] - r["tcp"][closed]
        s["offset_at_close_cm"] = {"mean": (rel.mean(0) * 100).tolist(),
                                   "mean_abs": (np.abs(rel).mean(0) * 100).tolist(),
                                   "capture_cm": [v * 100 for v in CAPTURE],
                                   "inside_per_axis": (np.abs(rel) <= np.asarray(CAPTURE)).mean(0).tolist()}
        s["tcp_on_cube_slope"] = [_slope(r["cube"][closed, k], r["tcp"][closed, k]) for k in (0, 1)]
    return s


def _slope(x: np.ndarray, y: np.ndarray) -> dict:
    """Least-squares y = a + slope x: slope, its standard error and R^2 (float64)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    dx, dy = x - x.mean(), y - y.mean()
    sxx = float(dx @ dx)
    slope = float(dx @ dy) / sxx
    resid = dy - slope * dx
    dof = max(len(x) - 2, 1)
    return {"slope": slope, "se": float(np.sqrt(resid @ resid / dof / sxx)),
            "r2": 1.0 - float(resid @ resid) / float(dy @ dy) if dy @ dy > 0 else 0.0}


def expert_chunks(task: str, config: str):
    env = make_env(task, config)
    plan = jax.jit(jax.vmap(lambda s: env.expert(s, EXPERT_HORIZON)))
    return lambda state, raw, c: plan(state)


def policy_chunks(pol: policy.LoadedPolicy, task: str, num_steps: int, mode: str | None = None,
                  seed: int = 0):
    mode = mode or ("graft" if pol.grafted else "base")
    act = policy.make_actor(pol, mode, num_steps)
    instruction = TASKS[task].instruction
    key = jax.random.PRNGKey(seed)

    def next_chunk(state, raw, c):
        return act(dict(raw, instruction=[instruction] * len(raw["state"])), jax.random.fold_in(key, c))[0]

    return next_chunk


def run(a: GraspProbeArgs) -> dict:
    seeds = resolve_seeds(a.task, a.config, a.seeds)
    if a.checkpoint is None:
        chunks, image_hw = expert_chunks(a.task, a.config), (72, 96)
    else:
        pol = policy.load_policy(a.checkpoint, a.step)
        chunks, image_hw = policy_chunks(pol, a.task, a.num_steps, a.mode), tuple(pol.host_cfg.image_hw)
    r = probe(chunks, a.task, a.config, seeds, a.n_exec, image_hw)
    rec = {"command": "python -m benchmarks.analysis.grasp_probe " + " ".join(sys.argv[1:]),
           "args": dataclasses.asdict(a),
           "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
           "device": str(jax.devices()[0]), "summary": summarize(r),
           "episodes": {k: [None if np.isnan(v).any() else v.tolist() for v in r[k]] if k in ("tcp", "cube")
                        else r[k].tolist() for k in r}}
    path = a.out or os.path.join(ROOT, "benchmarks", "results", f"grasp_probe_{a.task}_{a.config}.json")
    write_json(path, rec)
    print(json.dumps(rec["summary"], indent=1))
    print(f"wrote {path}")
    return rec


def main() -> None:
    run(tyro.cli(GraspProbeArgs))


if __name__ == "__main__":
    main()
