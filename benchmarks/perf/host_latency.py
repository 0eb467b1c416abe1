"""Latency of the pi0.5-like host, base vs grafted, against a roofline floor (issue 3, "Speed").

    python -m benchmarks.perf.host_latency --preset pi05_full           # one GPU, bf16 (the lead runs it)
    python -m benchmarks.perf.host_latency --preset pi05_mini --quick   # the 2-core CPU, f32, ~2 min

Random weights; the backbone is outside the timed path (its taps are given as precomputed inputs, as for
DA3 features computed elsewhere), so "bank build" is the bank builder + bank K/V projection. Measured:
prefix (image encoder + trunk -> prefix K/V); bank build; one expert step base / grafted with bank K/V
cached / grafted with bank K/V recomputed in the step; the whole chunk (prefix [+ bank build] +
num_steps Euler steps, one jit) base vs grafted, at batch 1 and 16. The JSON is rewritten after every
batch, so a run cut off at batch 16 keeps batch 1. `--trace-dir DIR` records one more call of the
compiled grafted chunk at the first batch with jax.profiler (no Python tracer), after its timings are
written. Floor = max(FLOPs / peak, bytes / HBM) from an analytic count: 2 FLOPs per weight per token it
touches plus attention, and every weight, the prefix K/V and the bank K/V read once. Peaks
(benchmarks.perf.peaks, recorded as "peak.source"): an H100's nominal on a GPU ("h100_nominal": 3.0
TB/s, 800 TFLOP/s bf16), the matmul and copy rates measured at start on the CPU ("measured_cpu"). JSON
under benchmarks/results/ with the command, device, versions and date.
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Literal

import flax
import jax
import jax.numpy as jnp
import numpy as np
import tyro
from flax import nnx

from benchmarks.data.fileio import write_json
from benchmarks.perf.peaks import peaks
from graft_jax.bank import BankBuilder
from graft_jax.contract import WRIST_VIEW_IDS
from graft_jax.nnx_utils import jit_split
from hosts.pi05 import (
    PRESETS,
    Observation,
    cached_velocity,
    count_params,
    create_host,
    embed_prefix,
    graft_inputs,
    make_banks,
    prefix_cache,
    sample_actions,
)

GRAFTED = tuple(k for k in PRESETS if PRESETS[k].graft is not None)  # the presets this CLI times


@dataclasses.dataclass(frozen=True)
class LatencyArgs:
    preset: Literal[GRAFTED] | None = None  # type: ignore[valid-type]
    """default: pi05_full on a GPU, pi05_mini elsewhere"""
    batch: tuple[int, ...] = (1, 16)
    num_steps: int = 10
    dtype: Literal["bfloat16", "float32"] | None = None
    """default: bf16 GPU, f32 CPU"""
    reps: int = 20
    quick: bool = False
    """3 reps, for the CPU"""
    out: str | None = None
    """JSON path (default benchmarks/results/host_latency_<preset>_<dev>.json)"""
    trace_dir: str | None = None
    """jax.profiler trace of one grafted chunk at the first batch (default: none)"""


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(LatencyArgs, args=argv, description=__doc__.splitlines()[0])
    if args.preset is None:
        default = "pi05_full" if jax.default_backend() == "gpu" else "pi05_mini"
        args = dataclasses.replace(args, preset=default)
    dtype = jnp.dtype(args.dtype or ("bfloat16" if jax.default_backend() == "gpu" else "float32"))
    reps = 3 if args.quick else args.reps
    cfg = PRESETS[args.preset]
    t0 = time.perf_counter()
    model = create_host(cfg, seed=0, dtype=dtype, param_dtype=dtype)
    init_s = time.perf_counter() - t0
    counts = count_params(cfg)
    peak = peaks(dtype)
    dev = jax.devices()[0]
    report = {
        "command": "python -m benchmarks.perf.host_latency "
        + " ".join(argv if argv is not None else sys.argv[1:]),
        "preset": args.preset,
        "dtype": str(dtype),
        "num_steps": args.num_steps,
        "reps": reps,
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "num_devices": jax.device_count(),
        "versions": {
            "jax": jax.__version__,
            "flax": flax.__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
        },
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "load_average_1min": os.getloadavg()[0],  # CPU runs on the shared machine are contended
        "init_seconds": init_s,
        "params": counts,
        "peak": peak,
        "batches": {},
    }
    out = Path(args.out or f"benchmarks/results/host_latency_{args.preset}_{dev.platform}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    for i, b in enumerate(args.batch):
        row, trace = _bench_batch(model, cfg, b, args.num_steps, reps, dtype, counts, peak)
        report["batches"][str(b)] = row
        write_json(out, report, indent=2)  # after every batch: a run cut off keeps what it measured
        if i == 0 and args.trace_dir:
            trace(args.trace_dir)
    _print(report)
    print(f"wrote {out}")
    return report


def _bench_batch(model, cfg, b: int, num_steps: int, reps: int, dtype, counts, peak: dict):
    """(timings, floors and ratios of batch b; trace(dir): one more grafted chunk under the profiler)."""
    state = nnx.state(model)
    obs = _random_obs(cfg, b, dtype)
    x = jnp.zeros((b, cfg.horizon, cfg.action_dim), jnp.float32)
    t = jnp.full((b,), 0.5, jnp.float32)
    key = jax.random.key(0)

    def f(fn):
        return jit_split(fn, model)[0]

    prefix = f(lambda m, o: prefix_cache(m, *embed_prefix(m, o)))
    kv, _ = prefix(state, obs)
    mask = f(lambda m, o: embed_prefix(m, o)[1])(state, obs)
    bank = f(lambda m, o: graft_inputs(m, o, "graft", None))
    gkv, kappa = bank(state, obs)
    banks = f(lambda m, o: make_banks(m, o, "graft"))(state, obs)
    step_base = f(lambda m, kv, mask, x, t: cached_velocity(m, kv, mask, x, t)[0])
    step_graft = f(lambda m, kv, mask, x, t, g, k: cached_velocity(m, kv, mask, x, t, g, k)[0])
    step_uncached = f(
        lambda m, kv, mask, x, t, bk, k: cached_velocity(m, kv, mask, x, t, m.graft.bank_kv(bk), k)[0]
    )
    chunk_base = f(lambda m, o, k: sample_actions(m, o, k, num_steps, "base"))
    chunk_graft = f(lambda m, o, k: sample_actions(m, o, k, num_steps, "graft"))
    ms = {
        "prefix": _time(prefix, reps, state, obs),
        "bank_build": _time(bank, reps, state, obs),
        "step_base": _time(step_base, reps, state, kv, mask, x, t),
        "step_graft_cached": _time(step_graft, reps, state, kv, mask, x, t, gkv, kappa),
        "step_graft_uncached": _time(step_uncached, reps, state, kv, mask, x, t, banks, kappa),
        "chunk_base": _time(chunk_base, reps, state, obs, key),
        "chunk_graft": _time(chunk_graft, reps, state, obs, key),
    }
    floor = _floors(cfg, b, num_steps, jnp.dtype(dtype).itemsize, counts, peak)
    row = {
        "ms": ms,
        "floor_ms": floor,
        "ratio_to_floor": {k: ms[k] / floor[k] for k in ms},
        "graft_over_base": {
            "step": ms["step_graft_cached"] / ms["step_base"],
            "chunk": ms["chunk_graft"] / ms["chunk_base"],
        },
    }
    return row, lambda trace_dir: _trace(chunk_graft, trace_dir, state, obs, key)


def _time(fn, reps: int, *args) -> float:
    """Median wall ms of a compiled call (compile and one warm-up call excluded)."""
    jax.block_until_ready(fn(*args))
    jax.block_until_ready(fn(*args))
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts)


def _trace(fn, trace_dir: str, *args) -> None:
    """One call of a compiled fn under jax.profiler: device kernels and XLA's host ops, no Python events
    (they would make most of a trace's size)."""
    opts = jax.profiler.ProfileOptions()
    opts.python_tracer_level, opts.host_tracer_level = 0, 1
    try:
        with jax.profiler.trace(trace_dir, profiler_options=opts):
            jax.block_until_ready(fn(*args))
    except Exception as e:  # noqa: BLE001 -- the timings are already written; say why there is no trace
        print(f"trace failed: {type(e).__name__}: {e}")
        return
    print(f"trace of one grafted chunk in {trace_dir}")


def host_flops(cfg, b: int, c: dict) -> dict[str, float]:
    """Forward FLOPs at batch b, counted analytically: 2 per weight per token it acts on, plus attention.

    prefix: image encoder + trunk over the S prefix tokens; step_base: one expert pass over the H action
    tokens (attending to S + H keys); graft_step: the injection blocks on those tokens; bank_build: the
    bank builder over every grid cell plus the bank K/V projections (bank_kv, also given alone).
    c: hosts.pi05.count_params(cfg). A training step is ~3x the forward (forward + backward).
    """
    t, e, im = cfg.trunk, cfg.expert, cfg.image
    S, H, v, n_img = cfg.prefix_len, cfg.horizon, cfg.num_views, cfg.image_tokens
    ada = e.depth * 2 * (3 * e.width * e.width + 3 * e.width) + 3 * e.width * e.width  # per row, not token
    out = {
        "prefix": 2 * c["image_encoder"] * b * v * n_img
        + 4 * b * v * n_img**2 * im.width * im.depth
        + 2 * (c["trunk"] - c["embedding"]) * b * S
        + 4 * b * S * S * t.num_heads * t.head_dim * t.depth,
        "step_base": 2 * (c["expert"] - ada + c["heads"]) * b * H
        + 2 * ada * b
        + 4 * b * H * (S + H) * e.num_heads * e.head_dim * e.depth,
        "graft_step": 0.0,
        "bank_build": 0.0,
        "bank_kv": 0.0,
    }
    if cfg.graft is not None:
        g = cfg.graft
        P, d, M = g.bank.num_tokens, g.width, g.num_blocks
        bank = _bank_params(c, cfg, kernels_only=True)  # grid/view embeddings and norms are adds, not matmuls
        out["bank_kv"] = 2 * M * b * v * P * d * d * 2  # W_K, W_V of every block and view
        out["graft_step"] = 2 * (c["graft"] - bank) * b * H + 4 * b * H * v * P * d * M
        out["bank_build"] = 2 * bank * b * v * P + out["bank_kv"]
    return out


def _floors(cfg, b: int, n: int, isz: int, c: dict, peak: dict) -> dict:
    """Roofline floor (ms) of each measurement: max(FLOPs / peak FLOP/s, bytes / peak bytes/s), weights read
    once (peak: benchmarks.perf.peaks.peaks)."""
    e, g = cfg.expert, cfg.graft
    S, v = cfg.prefix_len, cfg.num_views
    P, d, M = g.bank.num_tokens, g.width, g.num_blocks
    trunk_stack = c["trunk"] - c["embedding"]
    kv_bytes = e.depth * b * S * e.num_kv_heads * e.head_dim * 2 * isz
    bank_kv_bytes = M * b * v * P * d * 2 * isz
    f = host_flops(cfg, b, c)
    prefix_f, step_f, graft_f, bank_f, bank_kv_flops = (
        f["prefix"], f["step_base"], f["graft_step"], f["bank_build"], f["bank_kv"]
    )
    prefix_b = (c["image_encoder"] + trunk_stack) * isz + kv_bytes
    step_b = (c["expert"] + c["heads"]) * isz + kv_bytes
    inj = c["graft"] - _bank_params(c, cfg)  # injection blocks: queries/outputs act on the b*H action tokens
    bank_b = c["graft"] * isz + b * v * P * (sum(g.bank.tap_channels) + d) * isz + bank_kv_bytes

    def fl(flops, byts):
        return 1e3 * max(flops / peak["flops_s"], byts / peak["hbm_bytes_s"])

    sg_f, sg_b = step_f + graft_f, step_b + inj * isz + bank_kv_bytes
    return {
        "prefix": fl(prefix_f, prefix_b),
        "bank_build": fl(bank_f, bank_b),
        "step_base": fl(step_f, step_b),
        "step_graft_cached": fl(sg_f, sg_b),
        "step_graft_uncached": fl(sg_f + bank_kv_flops, sg_b + b * v * P * d * isz),
        "chunk_base": fl(prefix_f, prefix_b) + n * fl(step_f, step_b),
        "chunk_graft": fl(prefix_f, prefix_b) + fl(bank_f, bank_b) + n * fl(sg_f, sg_b),
    }


def _bank_params(c: dict, cfg, kernels_only: bool = False) -> int:
    """Parameters of the bank builder (kernels_only: of its dense layers, what acts on every cell)."""
    m = nnx.eval_shape(lambda: BankBuilder(cfg.graft.bank, rngs=nnx.Rngs(0)))
    leaves = jax.tree_util.tree_flatten_with_path(nnx.state(m, nnx.Param))[0]
    keep = [x for path, x in leaves if not kernels_only or "kernel" in jax.tree_util.keystr(path)]
    return int(sum(x.size for x in keep))


def _random_obs(cfg, b: int, dtype) -> Observation:
    """Random inputs of cfg's num_views views. Below 3 views a missing wrist view's id is the last view's (the
    bank's world_hand geometry reads one anchor per wrist id: the same shapes and FLOPs as real wrists)."""
    r = np.random.default_rng(0)
    h, w = cfg.image_hw
    g, v = cfg.graft.bank, cfg.num_views
    fx = 0.8 * w
    K = np.tile(np.array([[fx, 0, w / 2], [0, fx, h / 2], [0, 0, 1]], np.float32), (b, v, 1, 1))
    T = np.tile(np.eye(4, dtype=np.float32), (b, v, 1, 1))
    T[..., :3, 3] = r.uniform(-0.3, 0.3, (b, v, 3))
    return Observation(
        images=jnp.asarray(r.uniform(-1, 1, (b, v, h, w, 3)), jnp.float32),
        image_masks=jnp.ones((b, v), bool),
        state=jnp.asarray(r.uniform(-1, 1, (b, cfg.state_dim)), jnp.float32),
        tokens=jnp.ones((b, cfg.max_text_tokens), jnp.int32),
        token_mask=jnp.ones((b, cfg.max_text_tokens), bool),
        depth=jnp.asarray(r.uniform(0.3, 1.5, (b, v, *g.grid_hw)), jnp.float32),
        K=jnp.asarray(K),
        T_cam_to_world=jnp.asarray(T),
        taps=tuple(jnp.asarray(r.normal(size=(b, v, g.tap_tokens, ch)), dtype) for ch in g.tap_channels),
        wrist_view_ids=tuple(min(i, v - 1) for i in WRIST_VIEW_IDS),
    )


def _print(report: dict) -> None:
    print(f"{report['preset']} {report['dtype']} on {report['device']} ({report['num_steps']} steps)")
    for b, row in report["batches"].items():
        print(f"batch {b}: {'':22s} {'ms':>10s} {'floor ms':>10s} {'x floor':>8s}")
        for k, ms in row["ms"].items():
            print(f"  {k:28s} {ms:10.3f} {row['floor_ms'][k]:10.3f} {row['ratio_to_floor'][k]:8.1f}")
        gob = row["graft_over_base"]
        print(f"  grafted/base: step {gob['step']:.3f}, chunk {gob['chunk']:.3f}")


if __name__ == "__main__":
    main()
