"""Evaluate a trained checkpoint in batched MJX rollouts on the committed seeds.

    python -m benchmarks.run.evaluate --checkpoint runs/demo_graft --mode graft [--tasks touch_top]
        [--config clean|randomized|both] [--num-steps 10] [--n-exec 8] [--out results.json]

Per task and config, all seeds of benchmarks/tasks/seeds.json (20 per task per config) run as one
vmapped batch: observe (render RGB-D + calibration) -> frozen backbone taps -> the host's own
flow-matching sampler (prefix and bank K/V once per chunk) -> unnormalise -> execute a prefix of the
chunk. Modes: graft | bank_off (zero banks) | bank_shuffle (another episode's banks) on a grafted
checkpoint, base on an ungrafted one. A preflight contract check (view order, RGB/depth
preprocessing, calibration, chunk sizes, a live bank is nonzero) runs first and fails loudly.
Output: per-task successes, rates, averages, binomial SEs (benchmarks.analysis.report), JSON.
"""

from __future__ import annotations

import dataclasses
import json
import os
import threading
from collections.abc import Sequence
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from benchmarks import policy
from benchmarks.analysis import report
from benchmarks.analysis.record import record_episode
from benchmarks.data.fileio import write_json
from benchmarks.policy import LoadedPolicy, check_mode, load_policy, make_actor
from benchmarks.tasks import batched_env
from benchmarks.tasks.seeds import TEST_SEEDS, VALIDATION_SEEDS, load_seeds, resolve_seeds  # noqa: F401
from graft_jax import geometry
from graft_jax.contract import MAX_DEPTH, WRIST_VIEW_IDS, depth_mm_to_m
from graft_jax.modes import Mode


def evaluate(
    pol: LoadedPolicy,
    mode: str,
    tasks: Sequence[str],
    configs: Sequence[str],
    *,
    seeds: str = "committed",
    num_seeds: int | None = None,
    num_steps: int | None = None,
    n_exec: int | None = None,
    seed: int = 0,
    record_to: str | None = None,
    partial: str | None = None,
) -> dict[str, Any]:
    """raw[config]["per_task"][task] = {"successes", "n", "seeds", "success", "goal_error_cm",
    "median_goal_error_cm", "start_goal_error_cm"} for one mode.

    seeds: "committed", "START:COUNT" or "demos:START:COUNT" (resolve_seeds); num_seeds keeps the first
    that many of them.
    partial: a JSON file that keeps every finished (config, task) as it finishes (written atomically),
    so a killed evaluation resumes with the pairs left. Its entries are reused only for the same
    weights (LoadedPolicy.fingerprint), mode and evaluation settings; every pair rolls out from its
    own keys, so a resumed result equals an uninterrupted one. The caller deletes it once the whole
    result is written: a partial file is never a result.
    """
    check_mode(pol, mode)
    n_exec = n_exec or max(pol.host_cfg.horizon // 2, 1)
    key = {"policy": pol.fingerprint if partial else None, "mode": mode, "seeds": seeds,
           "num_seeds": num_seeds, "num_steps": num_steps, "n_exec": n_exec, "seed": seed}
    done = _read_partial(partial, key)
    out: dict[str, Any] = {}
    pairs = [(t, c) for c in configs for t in tasks if t not in done.get(c, {})]
    hw = tuple(pol.host_cfg.image_hw)
    ahead = precompile_env_fns(pairs[1:], seeds, hw, num_seeds)  # while earlier pairs run
    for config in configs:
        per_task = {}
        for task in tasks:
            if task in done.get(config, {}):
                per_task[task] = done[config][task]
                continue
            task_seeds = resolve_seeds(task, config, seeds)[: num_seeds or None]
            rec = record_to if (record_to and config == configs[0] and task == tasks[0]) else None
            success, error, start = rollout(
                pol, mode, task, config, task_seeds, num_steps=num_steps, n_exec=n_exec, seed=seed,
                record_to=rec,
            )
            per_task[task] = {
                "successes": int(success.sum()),
                "n": len(task_seeds),
                "seeds": task_seeds,
                "success": success.astype(int).tolist(),
                "goal_error_cm": np.round(error * 100, 2).tolist(),  # Task.goal_error at the episode's end
                "median_goal_error_cm": round(float(np.median(error)) * 100, 2),
                "start_goal_error_cm": np.round(start * 100, 2).tolist(),  # at reset: the distance to close
            }
            if partial:
                done.setdefault(config, {})[task] = per_task[task]
                write_json(partial, {"key": key, "done": done})
        out[config] = {"per_task": per_task}
    ahead.join()  # done by now; no compile outlives the evaluation
    return out


def _read_partial(path: str | None, key: dict) -> dict[str, dict[str, Any]]:
    """The finished pairs a killed evaluation with the same key left in path ({} if none)."""
    if not path or not os.path.exists(path):
        return {}
    with open(path) as f:
        saved = json.load(f)
    if saved.get("key") != key:
        print(f"{path}: another policy or settings; evaluating from the start")
        return {}
    print(f"{path}: resuming after " + ", ".join(f"{c}/{t}" for c, d in saved["done"].items() for t in d))
    return saved["done"]


MAX_WORLDS = {"cpu": 10, "gpu": 128}  # worlds per batched rollout, per backend (see rollout)


def rollout(
    pol: LoadedPolicy,
    mode: str,
    task: str,
    config: str,
    seeds: Sequence[int],
    *,
    num_steps: int | None = None,
    n_exec: int = 8,
    seed: int = 0,
    record_to: str | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(success [n_seeds] bool, goal error at the end [n_seeds] m, goal error at reset [n_seeds] m): every
    seed its own world, vmapped in equal batches of <= MAX_WORLDS[backend].

    Equal batches (the last padded with repeats of its final seed, dropped after) keep one compiled
    shape per task and config. Why the cap: on the 2-core CPU, jit(vmap(execute)) at 50 worlds (and
    collection at 16 worlds of rank_by_size randomized) hung with every XLA thread asleep, although
    sim_jit had the YNNPACK fusions off; batches of 8-10 ran. A GPU runs a whole seed range at once.
    """
    batches = [
        _rollout_batch(pol, mode, task, config, b, num_steps=num_steps, n_exec=n_exec, seed=seed,
                       record_to=record_to if i == 0 else None)
        for i, b in enumerate(seed_batches(seeds))
    ]
    return tuple(np.concatenate([b[j] for b in batches])[: len(seeds)] for j in range(3))


def seed_batches(seeds: Sequence[int]) -> list[list[int]]:
    """seeds in equal batches of <= MAX_WORLDS[backend] worlds, the last padded with repeats of the final
    seed (drop the results past len(seeds)): the batch shapes every rollout of this many seeds compiles."""
    k, size = _batch_sizes(len(seeds))
    padded = list(seeds) + [seeds[-1]] * (k * size - len(seeds))
    return [padded[i * size: (i + 1) * size] for i in range(k)]


def _batch_sizes(n: int) -> tuple[int, int]:
    """(batches, worlds per batch) of n seeds: equal batches of <= MAX_WORLDS[backend]."""
    k = -(-n // MAX_WORLDS.get(jax.default_backend(), MAX_WORLDS["cpu"]))
    return k, -(-n // k)


def precompile_env_fns(pairs, seeds: str, image_hw: tuple[int, int], num_seeds: int | None = None
                       ) -> threading.Thread:
    """Compile the env functions that evaluating the (task, config) pairs on `seeds` (the first num_seeds)
    rolls out, ahead of their rollouts, in a background thread.

    An env's reset/observe/step compile (tens of seconds each on the CPU, mostly single-threaded XLA)
    would otherwise stall its first rollout; compiled here while earlier pairs roll out (or while
    benchmarks.run.experiment trains), they land in jit's cache (an ahead-of-time compile is what a later call
    with the same shapes reuses; one that collection already made is not made again). A failure here only
    means that pair compiles on first use.
    """
    sizes = [_batch_sizes(len(resolve_seeds(t, c, seeds)[: num_seeds or None])) for t, c in pairs]

    def work():
        for (task, config), (_, size) in zip(pairs, sizes, strict=True):
            try:
                batched_env(task, config, image_hw).compile(size)
            except Exception as e:  # noqa: BLE001 - best effort: the rollout compiles on demand
                print(f"precompile {task}/{config}: {type(e).__name__}: {e}")

    thread = threading.Thread(target=work, name="precompile_env_fns", daemon=True)
    thread.start()
    return thread


def _rollout_batch(pol, mode, task, config, seeds, *, num_steps, n_exec, seed, record_to):
    sim = batched_env(task, config, tuple(pol.host_cfg.image_hw))
    env = sim.env
    act = make_actor(pol, mode, num_steps)
    state = sim.reset(jnp.stack([jax.random.PRNGKey(s) for s in seeds]))
    start = np.asarray(sim.goal_error(state), np.float64)
    instruction = [env.instruction] * len(seeds)
    key = jax.random.PRNGKey(seed)
    frames = []
    n_chunks = -(-env.episode_steps // n_exec)
    for c in range(n_chunks):
        raw = {k: np.asarray(v) for k, v in sim.observe(state).items()}
        raw["instruction"] = instruction
        if getattr(pol.host_cfg, "oracle", "none") != "none":  # the oracle arms' privileged input
            raw["target"] = np.asarray(sim.oracle_target(state))
        if c == 0:
            preflight(pol, mode, raw, n_exec, table_z=np.asarray(state.info["table_z"]))
        if record_to:  # the attention from the sampler's attention variant; the chunk stays the plain one
            chunk, banks, att = act(raw, jax.random.fold_in(key, c), with_banks=True, with_attention=True)
            frames.append(_frame(pol, raw, chunk, banks, att))
        else:
            chunk, _ = act(raw, jax.random.fold_in(key, c))
        state = sim.execute(state, jnp.asarray(chunk), n_exec)
        if bool(np.all(np.asarray(state.done))):
            break
    if record_to:
        record_episode(record_to, frames)
    return np.asarray(state.success, bool), np.asarray(sim.goal_error(state), np.float64), start


def preflight(pol: LoadedPolicy, mode: str, raw: dict[str, Any], n_exec: int, table_z: np.ndarray) -> None:
    """The evaluation contract, checked on the first observation batch; RuntimeError on any breach."""
    errs = []
    cfg = pol.host_cfg
    rgb = raw["rgb"]
    if rgb.dtype != np.uint8 or rgb.shape[1:] != (cfg.num_views, *cfg.image_hw, 3):
        errs.append(
            f"rgb: expected uint8 [b, {cfg.num_views}, {cfg.image_hw}, 3], got {rgb.dtype} {rgb.shape}"
        )
    obs, _ = policy.to_batch(raw, cfg, pol.norm)
    if not (obs.images.min() >= -1.0 and obs.images.max() <= 1.0 and obs.images.max() > obs.images.min()):
        errs.append(
            f"rgb preprocessing: images must span within [-1, 1], got [{obs.images.min()}, "
            f"{obs.images.max()}]"
        )
    d = obs.depth[:, 0]
    valid = d > 0
    med = float(np.median(d[valid])) if valid.any() else 0.0
    if not 0.2 < med < 3.0 or valid.mean() < 0.5:
        errs.append(
            f"depth preprocessing: overhead depth should be metres (median {med:.3f} m, "
            f"valid {valid.mean():.2f}); expected 0.2-3 m and >= 50% valid"
        )
    K, T = obs.K, obs.T_cam_to_world
    R = T[..., :3, :3]
    if (
        np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max() > 1e-4
        or np.abs(K[..., 2, :] - [0, 0, 1]).max() > 0
    ):
        errs.append("calibration: T_cam_to_world not rigid or K not a pinhole matrix")
    # overhead: back-projected pixels at the table must have z = table height (calibration + depth units).
    grid = geometry.resample_depth_nearest(jnp.asarray(d), (d.shape[1] // 6, d.shape[2] // 6))[:, None]
    K0, T0 = jnp.asarray(K[:, :1]), jnp.asarray(T[:, :1])
    pts, _, valid = geometry.grid_geometry(grid, K0, T0, d.shape[1:], MAX_DEPTH)
    z = np.where(np.asarray(valid), np.asarray(pts[..., 2]), np.nan)[:, 0]  # [b p], NaN = no depth
    z_err = np.abs(np.nanmedian(z, axis=1) - table_z)
    if z_err.max() > 0.02:
        errs.append(
            f"calibration: overhead back-projection median z differs from the table height by "
            f"{z_err.max():.3f} m (> 2 cm)"
        )
    # wrist views: their optical centres must sit at the matching arm (left view 1, right view 2).
    tcp = np.stack([raw["state"][:, 0:3], raw["state"][:, 4:7]], 1)  # [b 2 3]
    cam = T[..., :3, 3][:, list(WRIST_VIEW_IDS)]  # [b e 3] optical centres of the wrist views
    same = np.linalg.norm(cam - tcp, axis=-1)
    swapped = np.linalg.norm(cam - tcp[:, ::-1], axis=-1)
    if not np.all(same < swapped):
        errs.append("view order: wrist camera 1 must be the left arm's, 2 the right arm's (anchors swapped)")
    if not 1 <= n_exec <= cfg.horizon or cfg.action_dim != 8 or len(pol.norm.actions.q01) != 8:
        errs.append(
            f"chunk sizes: n_exec {n_exec} must be in [1, horizon {cfg.horizon}], action_dim 8 "
            f"(host {cfg.action_dim}, norm {len(pol.norm.actions.q01)})"
        )
    if pol.grafted:
        obs_t, _ = policy.to_batch(raw, cfg, pol.norm, *pol.frozen(raw["rgb"]))
        live = pol.banks(obs_t, "graft")
        if not np.all(np.isfinite(live)) or not np.abs(live).max() > 0:
            errs.append(
                f"bank: a live bank must be nonzero and finite, got max |bank| = {np.abs(live).max()}"
            )
        if mode == "bank_off" and np.abs(pol.banks(obs_t, "bank_off")).max() != 0.0:
            errs.append("bank_off: banks must be exactly zero")
        if (
            mode == "bank_shuffle"
            and len(live) > 1
            and np.array_equal(pol.banks(obs_t, "bank_shuffle"), live)
        ):
            errs.append("bank_shuffle: banks must come from another episode of the batch")
    if errs:
        raise RuntimeError("evaluation preflight failed:\n  " + "\n  ".join(errs))


def _frame(pol: LoadedPolicy, raw, chunk, banks, attention=None) -> dict[str, np.ndarray]:
    """First episode of the batch, for the rerun recording; attention [b M V P] (make_actor's, None for
    a base policy) adds its maps, the grafted host blocks and the bank grid (record.attention_layers)."""
    fr = {
        "rgb": raw["rgb"][0],
        "depth": depth_mm_to_m(raw["depth_mm"][0]),
        "K": raw["K"][0],
        "T_cam_to_world": raw["T_cam_to_world"][0],
        "chunk": chunk[0],
        "anchors": raw["T_cam_to_world"][0][..., :3, 3][list(WRIST_VIEW_IDS)],
    }
    if banks is not None:
        d = geometry.resample_depth_nearest(jnp.asarray(fr["depth"]), pol.host_cfg.graft.bank.grid_hw)
        pts, _, valid = geometry.grid_geometry(
            d, jnp.asarray(fr["K"]), jnp.asarray(fr["T_cam_to_world"]), pol.host_cfg.image_hw, MAX_DEPTH
        )
        fr.update(bank_points=np.asarray(pts), bank_valid=np.asarray(valid),
                  bank_tokens=np.asarray(banks[0], np.float32))
    if attention is not None:
        fr.update(attention=np.asarray(attention[0], np.float32),
                  attention_blocks=list(pol.host_cfg.grafted_blocks),
                  grid_hw=tuple(pol.host_cfg.graft.bank.grid_hw))
    return fr


@dataclasses.dataclass(frozen=True)
class EvalArgs:
    checkpoint: str  # a benchmarks.run.train run dir (holds checkpoints/)
    step: int | None = None  # which saved step; None: the latest
    mode: Mode = "graft"
    tasks: tuple[str, ...] = ("touch_top",)
    config: Literal["clean", "randomized", "both"] = "both"
    # "committed" (seeds.json, 20 per task per config), "START:COUNT" (>= 3000000), or "demos:START:COUNT":
    # the scenes of those demonstrations, a fit check (tasks.seeds.resolve_seeds)
    seeds: str = "committed"
    num_seeds: int | None = None  # keep the first that many seeds; None: all
    num_steps: int | None = None  # sampler steps; None: the host's default (paper: 30 for pi0.5)
    n_exec: int | None = None  # executed prefix of each chunk; None: horizon // 2
    out: str | None = None  # JSON path; default: <checkpoint>/eval_<mode>.json


def main() -> None:
    args = tyro.cli(EvalArgs)
    pol = load_policy(args.checkpoint, step=args.step)
    configs = ("clean", "randomized") if args.config == "both" else (args.config,)
    path = args.out or os.path.join(args.checkpoint, f"eval_{args.mode}.json")
    raw = evaluate(
        pol,
        args.mode,
        args.tasks,
        configs,
        seeds=args.seeds,
        num_seeds=args.num_seeds,
        num_steps=args.num_steps,
        n_exec=args.n_exec,
        partial=f"{path}.partial",  # a killed run continues with the pairs it had left
    )
    summary = {c: report.summarize(r["per_task"]) for c, r in raw.items()}
    for c, s in summary.items():
        rates = ", ".join(f"{t} {r['rate']:.0f}% ± {r['se']:.0f}" for t, r in s["per_task"].items())
        print(f"{args.mode} {c}: avg {s['avg']:.1f}% ± {s['avg_se']:.1f} ({rates})")
    write_json(path, {"mode": args.mode, "raw": raw, "summary": summary})
    os.remove(f"{path}.partial")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
