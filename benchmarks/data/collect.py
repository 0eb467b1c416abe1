"""Scripted-expert demonstrations in batched MJX, written as NumPy shards (benchmarks.data.shards).

    python -m benchmarks.data.collect --task touch_top --config clean --episodes 64 \
        --out data/demo/touch_top/clean

Runs `--episodes` episodes of the task's scripted expert, `--batch` worlds at a time (the process's shared
benchmarks.tasks.batched_env, whose compiles an evaluation at the same batch size reuses): the expert
predicts a chunk of `--expert-horizon` actions from privileged state, the env executes its first
`--expert-exec`, and the observation is rendered at *every* control step before its action (so a policy
may observe at any step; chunk boundaries are a subset). Only successful episodes are kept; the count is
printed and stored in meta.json. Seeds: episode i resets with jax.random.PRNGKey(seed_start + i),
skipping the task's committed evaluation seeds (seeds.json).

The shard format (arrays, dtypes, meta.json) and its writer are benchmarks.data.shards'.
Imports benchmarks.sim/tasks, graft_jax.geometry, jax, numpy, tqdm, tyro (never hosts).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import sys
from collections.abc import Mapping

import jax
import mujoco
import numpy as np
import tyro
from tqdm import tqdm

from benchmarks.data.shards import EPISODE_DTYPES, FORMAT, write_meta, write_shard
from benchmarks.sim.batched import BatchedEnv
from benchmarks.tasks import batched_env
from benchmarks.tasks.seeds import demo_seeds
from graft_jax import geometry
from graft_jax.contract import VIEW_NAMES, WRIST_VIEW_IDS


@dataclasses.dataclass(frozen=True)
class CollectArgs:
    task: str = "touch_top"
    config: str = "clean"  # clean | randomized
    episodes: int = 16  # episodes attempted; only successful ones are kept
    out: str = "data/demo/touch_top/clean"
    batch: int = 16  # worlds per jit(vmap) rollout = episodes per shard (before dropping failures)
    expert_horizon: int = 32  # expert chunk length (paper: predict 32 ...)
    expert_exec: int = 24  # ... execute 24
    seed_start: int = 0
    height: int = 72
    width: int = 96

    def command(self) -> str:
        """The command line that collects this (what meta.json records, whoever called collect)."""
        flags = (f"--{f.name.replace('_', '-')} {getattr(self, f.name)}" for f in dataclasses.fields(self))
        return "python -m benchmarks.data.collect " + " ".join(flags)


def collect(args: CollectArgs) -> dict:
    """Run the expert, write kept episodes shard by shard; returns meta (also written as meta.json)."""
    if args.episodes < 1 or args.batch < 1:
        raise ValueError(f"episodes, batch: expected >= 1, got {args.episodes}, {args.batch}")
    if not 1 <= args.expert_exec <= args.expert_horizon:
        raise ValueError(f"expert_exec: expected 1 <= expert_exec <= expert_horizon ({args.expert_horizon}), "
                         f"got {args.expert_exec}")
    # the process's shared BatchedEnv: an evaluation at this batch size then reuses these compiles
    sim = batched_env(args.task, args.config, (args.height, args.width))
    env = sim.env
    n_chunks = -(-env.episode_steps // args.expert_exec)
    seeds = demo_seeds(args.task, args.config, args.seed_start, args.episodes)
    meta = {"format": FORMAT, "task": args.task, "config": args.config, "instruction": env.instruction,
            "image_hw": [args.height, args.width], "camera_names": list(VIEW_NAMES),
            "control_hz": 1.0 / env.world.control_dt, "episode_steps": env.episode_steps,
            "expert_horizon": args.expert_horizon, "expert_exec": args.expert_exec,
            "depth_units": "uint16 millimetres, optical-axis depth, 0 = invalid/miss",
            "observed": "every control step, before its action", "seed_start": args.seed_start,
            "shards": [], "n_attempted": 0,
            "n_kept": 0, "command": args.command(),
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "versions": _versions()}
    os.makedirs(args.out, exist_ok=True)
    meta = _resumed_meta(args, meta)
    bar = tqdm(total=args.episodes, initial=meta["n_attempted"], desc=f"collect {args.task}/{args.config}",
               unit="ep")
    for lo in range(meta["n_attempted"], args.episodes, args.batch):
        batch_seeds = seeds[lo: lo + args.batch]
        state = sim.reset(jax.vmap(jax.random.PRNGKey)(np.asarray(batch_seeds, np.uint32)))
        rec, plans = expert_rollout(sim, state, n_chunks, args.expert_horizon, args.expert_exec)
        arrays = episodes_to_shard(rec, plans, np.asarray(rec.pop("success")), batch_seeds,
                                   env.instruction, args.task)
        meta["n_attempted"] += len(batch_seeds)
        if arrays is not None:
            name = f"shard_{lo:05d}.npz"  # named by its first episode: unique whatever the batch
            meta["shards"].append(write_shard(os.path.join(args.out, name), arrays))
            meta["n_kept"] += int(arrays["ep_seed"].size)
        write_meta(args.out, meta)
        bar.update(len(batch_seeds))
        bar.set_postfix(kept=meta["n_kept"])
    bar.close()
    print(f"{args.task}/{args.config}: kept {meta['n_kept']} of {meta['n_attempted']} expert episodes "
          f"(successful only) -> {args.out}")
    return meta


def expert_rollout(sim: BatchedEnv, state, n_chunks: int, horizon: int, n_exec: int
                   ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The expert's episodes from reset states: per chunk, `horizon` actions planned from privileged state
    and the first n_exec executed, the world observed before every action. Returns the step records
    {rgb, depth_mm, K, T_cam_to_world, anchors, state, target, action, done: [b, steps, ...], success [b]}
    and the plans [b, chunks, horizon, 8]; it stops once every world is done."""
    steps, plans = [], []
    for _ in range(n_chunks):
        plan = sim.expert(state, horizon)
        plans.append(np.asarray(plan))
        for j in range(n_exec):
            obs = sim.observe(state) | {"target": sim.oracle_target(state)}
            steps.append(jax.device_get(obs | {"action": plan[:, j], "done": state.done}))
            state = sim.step(state, plan[:, j])
            all_done = bool(np.all(np.asarray(state.done)))
            if all_done:
                break
        if all_done:
            break
    rec = {k: np.stack([s[k] for s in steps], axis=1) for k in steps[0]}
    rec["anchors"] = np.asarray(geometry.wrist_anchors(rec["T_cam_to_world"], WRIST_VIEW_IDS))
    return rec | {"success": np.asarray(state.success)}, np.stack(plans, 1)


def _resumed_meta(args: CollectArgs, fresh: dict) -> dict:
    """The meta of an earlier run into the same dir (same task, config, seeds, image size, expert), whose
    episodes are kept so collection continues after them; else `fresh`. A shard is written before the
    meta that lists it, so an interrupted run resumes after its last listed shard."""
    path = os.path.join(args.out, "meta.json")
    if not os.path.exists(path):
        return fresh
    with open(path) as f:
        old = json.load(f)
    same = ("format", "task", "config", "image_hw", "expert_horizon", "expert_exec")
    if any(old.get(k) != fresh[k] for k in same) or old.get("seed_start", 0) != args.seed_start:
        return fresh  # a different collection: start over (its shards are overwritten or left unlisted)
    if old["n_attempted"] >= args.episodes:
        return fresh if old["n_attempted"] > args.episodes else old
    print(f"{args.task}/{args.config}: continuing after {old['n_attempted']} episodes in {args.out}")
    return dict(old, command=old["command"] + " ; " + fresh["command"])


def episodes_to_shard(rec: Mapping[str, np.ndarray], plans: np.ndarray, success: np.ndarray, seeds,
                      instruction: str, task: str) -> dict[str, np.ndarray] | None:
    """Per-world step records [b, steps, ...] -> a shard's flat arrays, successful episodes only.

    An episode's frames are the steps executed before it was done (rec["done"] False).
    """
    frames = []
    ep = {k: [] for k in EPISODE_DTYPES}
    start = 0
    for b in np.nonzero(np.asarray(success, bool))[0]:
        n = int(np.sum(~np.asarray(rec["done"][b], bool)))
        frames.append({k: v[b, :n] for k, v in rec.items() if k != "done"}
                      | {"step": np.arange(n, dtype=np.int32), "episode": np.full(n, len(frames), np.int32)})
        ep["ep_seed"].append(seeds[b])
        ep["ep_start"].append(start)
        ep["ep_length"].append(n)
        ep["ep_success"].append(True)
        ep["ep_expert_chunks"].append(plans[b])
        start += n
    if not frames:
        return None
    out = {k: np.concatenate([f[k] for f in frames]) for k in frames[0]}
    out = {k: (v.astype(np.float32) if v.dtype == np.float64 else v) for k, v in out.items()}
    out |= {k: np.asarray(v, EPISODE_DTYPES[k]) for k, v in ep.items()}
    out["instruction"] = np.array([instruction] * len(frames))
    out["task"] = np.array([task] * len(frames))
    return out


def _versions() -> dict[str, str]:
    return {"python": sys.version.split()[0], "jax": jax.__version__, "mujoco": mujoco.__version__,
            "numpy": np.__version__}


def main() -> None:
    collect(tyro.cli(CollectArgs))


if __name__ == "__main__":
    main()
