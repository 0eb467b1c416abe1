"""Speed of the graft at pi0.5 shapes: bank construction, bank K/V projection, one grafted block.

    python -m benchmarks.perf.graft_bench [--quick] [--peak-flops F --peak-bw B]  # CPU ~1-3 min

Shapes: preset pi05 (d = 1024, N = 3 views x P = 432 bank tokens, 4 DA3 taps x 1536, M = 6), 50 action
tokens, batch 1 and 16, float32 and bfloat16. Each op is one jitted call over nnx.split state; the median
of --repeats calls after a warmup (compile) call, each ended by block_until_ready.

Rows: `bank` = BankBuilder (taps + geometry -> banks), `bank_kv` = K/V of all M blocks (once per
observation), `block_cached` = Graft.delta(0, H, kv) (every denoising step), `block_uncached` =
Graft.delta_from_banks(0, H, banks) (K/V projected inside). The floor per call is
max(FLOPs / peak FLOP/s, minimal bytes / peak bandwidth), counted analytically (2 FLOPs per
multiply-add, dense layers only; minimal bytes = weights read once + inputs + outputs). Peaks
(benchmarks.perf.peaks): H100 nominal on GPU (3.0 TB/s; 800 TFLOP/s bf16, 400 TFLOP/s tf32 for f32),
measured matmul and copy rates on CPU, or --peak-flops/--peak-bw. JSON goes to
benchmarks/results/graft_bench_<device>.json.
"""

from __future__ import annotations

import dataclasses
import datetime
import platform
import sys
from pathlib import Path

import flax
import jax
import jax.numpy as jnp
import numpy as np
import tyro
from flax import nnx

from benchmarks.data.fileio import write_json
from benchmarks.perf import peaks as P
from graft_jax.config import preset
from graft_jax.geometry import FrameParams
from graft_jax.invariant import random_graft
from graft_jax.nnx_utils import jit_split

TOKENS = 50


@dataclasses.dataclass(frozen=True)
class BenchArgs:
    quick: bool = False
    """batch 1 only, 3 repeats (the CPU run)"""
    batches: tuple[int, ...] | None = None
    dtypes: tuple[str, ...] = ("float32", "bfloat16")
    repeats: int | None = None
    peak_flops: float | None = None
    """FLOP/s for the floor (default: see doc)"""
    peak_bw: float | None = None
    """bytes/s for the floor (default: see doc)"""
    out: str | None = None


def main(argv=None) -> int:
    args = tyro.cli(BenchArgs, args=argv, description=__doc__.split("\n")[0])
    batches = args.batches or ([1] if args.quick else [1, 16])
    repeats = args.repeats or (3 if args.quick else 10)
    dev = jax.devices()[0]
    cfg = preset("pi05")
    rows = []
    peaks = {}
    for dt_name in args.dtypes:
        dt = jnp.dtype(dt_name)
        pf, pb, how = _peaks(dev, dt, args)
        peaks[dt_name] = dict(flops=pf, bw=pb, source=how)
        graft = random_graft(cfg, 0, std=0.02, dtype=dt)
        for b in batches:
            rows += bench_one(graft, cfg, dt, b, repeats, pf, pb)
    print(format_rows(rows))
    report = dict(
        command=" ".join(
            [Path(sys.executable).name, "-m", "benchmarks.perf.graft_bench", *(argv or sys.argv[1:])]
        ),
        device=f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        date=datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        versions=dict(
            jax=jax.__version__,
            jaxlib=jax.lib.__version__ if hasattr(jax.lib, "__version__") else jax.__version__,
            flax=flax.__version__,
            python=platform.python_version(),
        ),
        shapes=dict(
            width=cfg.width,
            views=cfg.num_views,
            bank_tokens=cfg.bank.num_tokens,
            action_tokens=TOKENS,
            taps=list(cfg.bank.tap_channels),
            grafted_blocks=cfg.num_blocks,
        ),
        peaks=peaks,
        repeats=repeats,
        rows=rows,
    )
    out = Path(args.out or f"benchmarks/results/graft_bench_{dev.platform}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, report, indent=2)
    print(f"wrote {out}")
    return 0


def bench_one(graft, cfg, dt, b: int, repeats: int, peak_flops: float, peak_bw: float) -> list[dict]:
    state = nnx.state(graft)
    rng = np.random.default_rng(0)
    n, p = cfg.num_views, cfg.bank.num_tokens
    taps = tuple(
        jnp.asarray(rng.standard_normal((b, n, p, c), np.float32).astype(dt)) for c in cfg.bank.tap_channels
    )
    gh, gw = cfg.bank.grid_hw
    depth = jnp.asarray(rng.uniform(0.4, 2.0, (b, n, gh, gw)).astype(np.float32))
    K = jnp.asarray(
        np.broadcast_to(np.array([[80.0, 0, 47.5], [0, 80.0, 35.5], [0, 0, 1]], np.float32), (b, n, 3, 3))
    )
    T = np.broadcast_to(np.eye(4, dtype=np.float32), (b, n, 4, 4)).copy()
    T[..., :3, 3] = rng.uniform(-0.5, 0.5, (b, n, 3))
    T = jnp.asarray(T)
    frame = FrameParams(
        centre=jnp.zeros(3),
        scale=jnp.array(0.5),
        hand_centres=jnp.zeros((2, 3)),
        hand_scales=jnp.full((2,), 0.3),
    )
    H = jnp.asarray(rng.standard_normal((b, TOKENS, cfg.host_width), np.float32).astype(dt))

    bank_fn = jit_split(lambda g, *a: g.bank(*a), graft)[0]
    kv_fn = jit_split(lambda g, banks: g.bank_kv(banks), graft)[0]
    cached_fn = jit_split(lambda g, H, kv: g.delta(0, H, kv), graft)[0]
    uncached_fn = jit_split(lambda g, H, banks: g.delta_from_banks(0, H, banks), graft)[0]
    banks = bank_fn(state, taps, depth, K, T, frame)
    kv = kv_fn(state, banks)
    isz = jnp.dtype(dt).itemsize
    fl = flop_bytes(graft, cfg, b, isz)
    ops = [
        ("bank", lambda: bank_fn(state, taps, depth, K, T, frame)),
        ("bank_kv", lambda: kv_fn(state, banks)),
        ("block_cached", lambda: cached_fn(state, H, kv)),
        ("block_uncached", lambda: uncached_fn(state, H, banks)),
    ]
    rows = []
    for name, fn in ops:
        ms = P.median_ms(fn, repeats)
        flops, nbytes = fl[name]
        floor = max(flops / peak_flops, nbytes / peak_bw) * 1e3
        rows.append(
            dict(
                op=name,
                dtype=jnp.dtype(dt).name,
                batch=b,
                median_ms=ms,
                gflop=flops / 1e9,
                mbytes=nbytes / 1e6,
                floor_ms=floor,
                floor_fraction=floor / ms,
            )
        )
    return rows


def flop_bytes(graft, cfg, b: int, isz: int) -> dict[str, tuple[float, float]]:
    """Analytic FLOPs and minimal bytes per call (see module doc)."""
    n, p, d, t, m = cfg.num_views, cfg.bank.num_tokens, cfg.width, TOKENS, cfg.num_blocks
    bank_state = nnx.state(graft.bank, nnx.Param)
    dense = sum(
        int(np.prod(x.shape))
        for path, x in jax.tree_util.tree_flatten_with_path(bank_state)[0]
        if "kernel" in jax.tree_util.keystr(path)
    )
    bank_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(bank_state))
    cells = b * n * p
    # weights + taps in + banks out, + float32 depth
    bank = (2.0 * dense * cells, isz * (bank_params + cells * (sum(cfg.bank.tap_channels) + d)) + 4 * cells)
    kv_per_block = (4.0 * cells * d * d, isz * (2 * n * d * d + cells * d + 2 * cells * d))
    bank_kv = (m * kv_per_block[0], isz * (m * 2 * n * d * d + cells * d + m * 2 * cells * d))
    attn = 2.0 * b * t * d * d * (4 * n - 2) + 4.0 * b * t * p * d * n  # W_Q, W_O, P_v, merge; QK^T and AV
    io = 2 * b * t * cfg.host_width
    cached = (attn, isz * ((4 * n - 2) * d * d + 2 * cells * d + io))
    uncached = (attn + kv_per_block[0], isz * ((6 * n - 2) * d * d + cells * d + io))
    return dict(bank=bank, bank_kv=bank_kv, block_cached=cached, block_uncached=uncached)


def format_rows(rows: list[dict]) -> str:
    head = (
        f"{'op':<15} {'dtype':<9} {'batch':>5} {'median ms':>10} {'GFLOP':>8} {'MB':>8} "
        f"{'floor ms':>9} {'floor/median':>12}"
    )
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['op']:<15} {r['dtype']:<9} {r['batch']:>5} {r['median_ms']:>10.3f} {r['gflop']:>8.2f} "
            f"{r['mbytes']:>8.1f} {r['floor_ms']:>9.3f} {r['floor_fraction']:>12.3f}"
        )
    return "\n".join(lines)


def _peaks(dev, dt, args) -> tuple[float, float, str]:
    if args.peak_flops and args.peak_bw:
        return args.peak_flops, args.peak_bw, "flags"
    pk = P.peaks(dt, dev.platform)
    return args.peak_flops or pk["flops_s"], args.peak_bw or pk["hbm_bytes_s"], pk["source"]


if __name__ == "__main__":
    raise SystemExit(main())
