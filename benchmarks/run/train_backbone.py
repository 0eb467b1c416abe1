"""Train the frozen MiniRecon backbone on rendered MJX RGB-D, measure its depth and probe its taps.

    PYTHONPATH=. python -m benchmarks.run.train_backbone cpu --out benchmarks/assets/minirecon_cpu
    PYTHONPATH=. python -m benchmarks.run.train_backbone cpu_conv --out benchmarks/assets/minirecon_cpu_conv
    PYTHONPATH=. python -m benchmarks.run.train_backbone gpu --out /tmp/minirecon_gpu   # the device machine

Data: random resets of the sim envs (every task of the preset, both configs, all three cameras), with the
end effectors moved to random workspace positions so the wrist views vary; train and held-out scenes come
from disjoint seed ranges that are also disjoint from the evaluation seeds (benchmarks/tasks/seeds.json).
Loss: L1 on log depth plus a scale-invariant term (Eigen et al.), on the 18x24 grid (targets by
graft_jax.geometry.resample_depth_nearest, invalid cells masked). Writes the orbax checkpoint + config to
--out (`graft_jax.backbone.load_backbone` reads it) and benchmarks/results/backbone_<preset>.json: depth
AbsRel / delta<1.25 per config and camera on held-out scenes, and a ridge probe from each tap to per-cell
log depth (R^2), against a randomly initialised MiniRecon of the same architecture.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import json
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import tyro
from flax import nnx
from tqdm import tqdm

from benchmarks.data.fileio import write_json
from benchmarks.sim import env as E
from benchmarks.sim import world as W
from benchmarks.sim.observe import make_observe
from benchmarks.tasks import make_env
from benchmarks.tasks.seeds import committed_seeds
from graft_jax import geometry
from graft_jax.backbone import PRESETS as MODELS
from graft_jax.backbone import MiniRecon, MiniReconConfig, save_backbone
from graft_jax.contract import VIEW_NAMES, depth_mm_to_m
from graft_jax.nnx_utils import jit_split

CONFIGS = ("clean", "randomized")
GRID_HW = (18, 24)
TRAIN_SEED0, HELDOUT_SEED0 = 0, 1_000_000  # scene seeds: the eval lists are random ints >= 1e7


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    model: MiniReconConfig
    tasks: tuple[str, ...] = ("touch_top", "place_relative", "stack_on", "rank_by_size", "handover")
    train_scenes: int = 64  # per task and config (x 3 cameras = images)
    heldout_scenes: int = 16  # per task and config
    steps: int = 1_000
    batch: int = 32  # images (single views) per step
    lr: float = 2e-3
    warmup: int = 50
    weight_decay: float = 1e-4
    si_weight: float = 0.5  # weight of the scale-invariant term
    probe_cells: int = 20_000  # cells of training scenes the ridge probe is fitted on
    seed: int = 0


PRESETS: dict[str, TrainConfig] = {
    # 2-core CPU: two tasks (a compile per task and config dominates data time); the demo's backbone.
    "cpu": TrainConfig(model=MODELS["vit_cpu"], tasks=("touch_top", "stack_on"), train_scenes=96,
                       heldout_scenes=16, steps=400, batch=16, warmup=30),
    # the backbone-swap variant at the same budget
    "cpu_conv": TrainConfig(model=MODELS["conv_cpu"], tasks=("touch_top", "stack_on"), train_scenes=96,
                            heldout_scenes=16, steps=400, batch=16, warmup=30),
    # one GPU (device machine): every task, the default ViT, ~10x the data and steps
    "gpu": TrainConfig(model=MODELS["vit"], train_scenes=512, heldout_scenes=32, steps=6_000, batch=64),
    "gpu_conv": TrainConfig(model=MODELS["conv"], train_scenes=512, heldout_scenes=32, steps=6_000, batch=64),
    # tests: a few seconds of training
    "smoke": TrainConfig(model=MiniReconConfig(width=16, num_blocks=4, num_heads=2, tap_layers=(0, 1, 2, 3),
                                               head_width=8), tasks=("touch_top",), train_scenes=4,
                         heldout_scenes=2, steps=3, batch=4, probe_cells=500),
}


def main(
    preset: str, /, out: Path, results_dir: Path = Path("benchmarks/results"), steps: int | None = None
) -> dict:
    """Train preset, save the checkpoint to out, evaluate, write results_dir/backbone_<preset>.json."""
    if preset not in PRESETS:
        raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {preset!r}")
    cfg = PRESETS[preset] if steps is None else dataclasses.replace(PRESETS[preset], steps=steps)
    t0 = time.time()
    train = render_scenes(cfg.tasks, cfg.train_scenes, TRAIN_SEED0)
    held = render_scenes(cfg.tasks, cfg.heldout_scenes, HELDOUT_SEED0)
    data_s = time.time() - t0
    t1 = time.time()
    model, losses = train_backbone(cfg, train)
    train_s = time.time() - t1
    command = " ".join(["python -m benchmarks.run.train_backbone", *sys.argv[1:]])
    save_backbone(out, model, metadata={"preset": preset, "command": command, "steps": cfg.steps})
    depth = depth_metrics(model, held)
    random_model = MiniRecon(cfg.model, rngs=nnx.Rngs(cfg.seed + 1))
    probe = {"trained": probe_taps(model, train, held, cfg.probe_cells),
             "random_init": probe_taps(random_model, train, held, cfg.probe_cells)}
    result = {
        "preset": preset, "command": command,
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "device": f"{jax.devices()[0].device_kind} ({platform.machine()}, {jax.device_count()} device)",
        "config": json.loads(json.dumps(dataclasses.asdict(cfg))),
        "params": int(sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param)))),
        "data_seconds": round(data_s, 1), "train_seconds": round(train_s, 1),
        "train_images": int(train["rgb"].shape[0]), "heldout_images": int(held["rgb"].shape[0]),
        "loss_first_last": [round(losses[0], 4), round(losses[-1], 4)],
        "depth": depth, "probe_r2": probe, "checkpoint": str(out),
    }
    results_dir.mkdir(parents=True, exist_ok=True)
    write_json(results_dir / f"backbone_{preset}.json", result, indent=2)
    print_table(result)
    return result


def render_scenes(tasks: tuple[str, ...], n: int, seed0: int, chunk: int = 32) -> dict[str, np.ndarray]:
    """Single views of n random scenes per task and config: rgb uint8 [N, H, W, 3], depth metres
    on the grid [N, gh, gw] (0 = invalid), view and config ids [N]."""
    seeds = committed_seeds()
    used = {s for t in seeds.values() for c in t.values() for s in c}
    if used & set(range(seed0, seed0 + n)):
        raise ValueError("scene seeds overlap the evaluation seeds of benchmarks/tasks/seeds.json")
    out = {"rgb": [], "depth": [], "view": [], "config": []}
    for ci, config in enumerate(CONFIGS):
        for task in tasks:
            fn = _renderer(task, config)
            for a in tqdm(range(0, n, chunk), desc=f"render {task}/{config}", leave=False):
                seeds = [seed0 + s for s in range(a, min(a + chunk, n))]
                keys = jnp.stack([jax.random.PRNGKey(s) for s in _pad(np.array(seeds), chunk)])  # one compile
                rgb, depth_mm = (np.asarray(x)[: len(seeds)] for x in fn(keys))
                out["rgb"].append(rgb.reshape(-1, *rgb.shape[2:]))
                metres = depth_mm_to_m(depth_mm)
                d = np.asarray(geometry.resample_depth_nearest(metres, GRID_HW))
                out["depth"].append(d.reshape(-1, *d.shape[2:]))
                out["view"].append(np.tile(np.arange(rgb.shape[1]), rgb.shape[0]))
                out["config"].append(np.full(rgb.shape[0] * rgb.shape[1], ci))
    return {k: np.concatenate(v) for k, v in out.items()}


def train_backbone(cfg: TrainConfig, data: dict[str, np.ndarray]) -> tuple[MiniRecon, list[float]]:
    """AdamW (warmup + cosine, clipped) on the masked log-depth loss; jit over the nnx.split state."""
    model = MiniRecon(cfg.model, rngs=nnx.Rngs(cfg.seed))
    graphdef, state = nnx.split(model)
    sched = optax.warmup_cosine_decay_schedule(0.0, cfg.lr, cfg.warmup, max(cfg.steps, cfg.warmup + 1))
    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adamw(sched, weight_decay=cfg.weight_decay))
    opt_state = tx.init(state)
    lo, hi = cfg.model.min_depth, cfg.model.max_depth

    @jax.jit
    def step(state, opt_state, rgb, depth):
        def loss_fn(s):
            log_pred = nnx.merge(graphdef, s).log_depth(to_model_images(rgb))
            return depth_loss(log_pred, depth, lo, hi, cfg.si_weight)

        loss, grads = jax.value_and_grad(loss_fn)(state)
        updates, opt_state = tx.update(grads, opt_state, state)
        return optax.apply_updates(state, updates), opt_state, loss

    rng = np.random.default_rng(cfg.seed)
    losses = []
    bar = tqdm(range(cfg.steps), desc="train backbone")
    for i in bar:
        idx = rng.integers(0, data["rgb"].shape[0], cfg.batch)
        state, opt_state, loss = step(state, opt_state, data["rgb"][idx], data["depth"][idx])
        if i % 10 == 0 or i == cfg.steps - 1:
            losses.append(float(loss))
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
    return nnx.merge(graphdef, state), losses


def to_model_images(rgb) -> jax.Array:
    """uint8 RGB -> float32 in [-1, 1] (openpi convention)."""
    return jnp.asarray(rgb, jnp.float32) / 127.5 - 1.0


def depth_loss(log_pred, depth, lo: float, hi: float, si_weight: float) -> jax.Array:
    """Masked L1 on log depth + si_weight * scale-invariant log error (lambda 0.85), mean over images."""
    ok = (depth >= lo) & (depth <= hi)  # NaN compares False: masked, never propagated
    m = ok.astype(jnp.float32)
    d = jnp.where(ok, log_pred - jnp.log(jnp.where(ok, depth, 1.0)), 0.0)
    n = jnp.maximum(m.sum((-2, -1)), 1.0)
    l1 = jnp.abs(d).sum((-2, -1)) / n
    si = (d**2).sum((-2, -1)) / n - 0.85 * (d.sum((-2, -1)) / n) ** 2
    return jnp.mean(l1 + si_weight * si)


def depth_metrics(model: MiniRecon, data: dict[str, np.ndarray]) -> dict:
    """AbsRel and delta<1.25 over valid cells of the held-out scenes, per config and camera."""
    pred = _batched(model, data["rgb"], "depth")
    gt = data["depth"]
    ok = (gt >= model.cfg.min_depth) & (gt <= model.cfg.max_depth)
    out = {}
    for ci, config in enumerate(CONFIGS):
        for vi, view in enumerate(VIEW_NAMES):
            sel = ok & ((data["config"] == ci) & (data["view"] == vi))[:, None, None]
            p, g = pred[sel].astype(np.float64), gt[sel].astype(np.float64)
            out[f"{config}/{view}"] = {
                "abs_rel": round(float(np.mean(np.abs(p - g) / g)), 4),
                "delta_1.25": round(float(np.mean(np.maximum(p / g, g / p) < 1.25)), 4),
                "cells": int(sel.sum()),
            }
    return out


def probe_taps(model: MiniRecon, train: dict, held: dict, max_cells: int, alpha: float = 1.0) -> dict:
    """Ridge probe (float64, standardised features) from each tap's cell feature to that cell's log
    depth: fitted on training scenes, R^2 on held-out scenes (all cameras and configs pooled)."""
    rng = np.random.default_rng(0)
    n_img = min(train["rgb"].shape[0], max(1, max_cells // 432 + 1))
    sub = rng.choice(train["rgb"].shape[0], n_img, replace=False)
    fit_taps, test_taps = _batched(model, train["rgb"][sub], "taps"), _batched(model, held["rgb"], "taps")
    out = {}
    for layer, a, b in zip(model.tap_layers, fit_taps, test_taps, strict=True):
        xa, ya = _cells(a, train["depth"][sub], model.cfg)
        xb, yb = _cells(b, held["depth"], model.cfg)
        out[f"layer_{layer}"] = round(ridge_r2(xa, ya, xb, yb, alpha), 4)
    return out


def ridge_r2(x_fit, y_fit, x_test, y_test, alpha: float = 1.0) -> float:
    """R^2 on (x_test, y_test) of a ridge regression fitted on standardised x_fit (float64)."""
    mu, sd = x_fit.mean(0), x_fit.std(0) + 1e-6
    xa, xb = (x_fit - mu) / sd, (x_test - mu) / sd
    w = np.linalg.solve(xa.T @ xa + alpha * np.eye(xa.shape[1]), xa.T @ (y_fit - y_fit.mean()))
    return float(1.0 - np.sum((y_test - y_fit.mean() - xb @ w) ** 2) / np.sum((y_test - y_test.mean()) ** 2))


def print_table(result: dict) -> None:
    print(f"\nMiniRecon {result['preset']}: {result['params']:,} params, train {result['train_seconds']} s, "
          f"data {result['data_seconds']} s on {result['device']}")
    print(f"{'config/camera':28s} {'AbsRel':>8s} {'d<1.25':>8s}")
    for k, v in result["depth"].items():
        print(f"{k:28s} {v['abs_rel']:8.4f} {v['delta_1.25']:8.4f}")
    print("probe R^2 per tap:", " ".join(f"{k}={v}" for k, v in result["probe_r2"]["trained"].items()),
          "| random init:", " ".join(f"{k}={v}" for k, v in result["probe_r2"]["random_init"].items()))


@functools.cache
def _renderer(task: str, config: str):
    """jit(vmap(key -> (rgb [3, H, W, 3], depth_mm [3, H, W]))): a reset, then both TCPs at random
    workspace points (so the wrist views vary). Cached: one compile per task and config."""
    env = make_env(task, config)
    observe = make_observe(env)

    def scene(key):
        k_reset, k_tcp = jax.random.split(key)
        s = env.reset(k_reset)
        lo, hi = E.workspace(s.info["table_z"])
        tcp = jax.random.uniform(k_tcp, (2, 3), minval=lo, maxval=hi)
        off = jnp.array([W.FINGER_OPEN, -W.FINGER_OPEN])[None, :, None] * jnp.array([0.0, 1.0, 0.0])
        w = env.world
        pos = s.data.mocap_pos.at[w.palm_mocap].set(tcp).at[w.finger_mocap.reshape(-1)].set(
            (tcp[:, None, :] + off).reshape(-1, 3))
        m = W.model_for(w.mjx_model, s.params)
        o = observe(s.replace(data=E.poses(m, s.data.replace(mocap_pos=pos))))
        return o["rgb"], o["depth_mm"]

    return jax.jit(jax.vmap(scene))


def _batched(model: MiniRecon, rgb: np.ndarray, what: str, chunk: int = 64):
    fn, state = jit_split(lambda m, x: getattr(m, what)(to_model_images(x)), model)
    outs = [jax.tree.map(np.asarray, fn(state, _pad(rgb[i:i + chunk], chunk)))
            for i in range(0, len(rgb), chunk)]
    n = len(rgb)
    if what == "depth":
        return np.concatenate(outs)[:n]
    return [np.concatenate([o[k] for o in outs])[:n] for k in range(len(outs[0]))]


def _pad(x: np.ndarray, n: int) -> np.ndarray:
    return x if len(x) == n else np.concatenate([x, np.repeat(x[-1:], n - len(x), 0)])  # one compile


def _cells(taps: np.ndarray, depth: np.ndarray, cfg: MiniReconConfig) -> tuple[np.ndarray, np.ndarray]:
    d = depth.reshape(len(depth), -1)
    ok = (d >= cfg.min_depth) & (d <= cfg.max_depth)
    return taps[ok].astype(np.float64), np.log(d[ok]).astype(np.float64)


if __name__ == "__main__":
    tyro.cli(main)
