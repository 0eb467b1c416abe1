"""Where the bank build's time goes: each part of graft_jax.bank.BankBuilder (+ the graft's bank K/V),
jitted alone on the shapes of a host preset, against its dense FLOPs and the measured matmul rate.

    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python -m benchmarks.perf.bank_parts --preset pi05_mini --batch 1 16   # ~1 min

Random weights and inputs (host_latency's observation). Each row is the median of --reps calls of one
jitted function over nnx state (benchmarks.perf.peaks.median_ms). "sin+cos" and "exp" time the
transcendentals alone on as many elements as the Fourier features of the geometry take: the contrast
is the finding below (benchmarks/README.md, "Bank build on the CPU"). Prints a table; no JSON.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from flax import nnx

from benchmarks.perf.host_latency import GRAFTED, _random_obs
from benchmarks.perf.peaks import matmul_rate, median_ms
from graft_jax import bank as B
from graft_jax.contract import WRIST_VIEW_IDS
from graft_jax.nnx_utils import jit_split
from hosts.pi05 import PRESETS, create_host, graft_inputs, make_banks


@dataclasses.dataclass(frozen=True)
class PartsArgs:
    preset: Literal[GRAFTED] = "pi05_mini"  # type: ignore[valid-type]
    batch: tuple[int, ...] = (1, 16)
    reps: int = 7


def main(argv: list[str] | None = None) -> None:
    args = tyro.cli(PartsArgs, args=argv, description=__doc__.splitlines()[0])
    cfg = PRESETS[args.preset]
    model = create_host(cfg, seed=0)
    rate = matmul_rate(reps=args.reps)
    print(f"{args.preset}: matmul 1024^3 {rate / 1e9:.1f} GFLOP/s")
    for b in args.batch:
        print(f"batch {b}: {'part':22s} {'ms':>9s} {'MFLOP':>8s} {'GFLOP/s':>8s} {'ns/elt':>7s}")
        for name, ms, flops, elts in parts(model, cfg, b, args.reps):
            rate_s = f"{flops / ms / 1e6:8.1f}" if flops else f"{'':8s}"
            per = f"{ms * 1e6 / elts:7.1f}" if elts else ""
            print(f"  {name:28s} {ms:9.2f} {flops / 1e6:8.1f} {rate_s} {per}")


def parts(model, cfg, b: int, reps: int) -> list[tuple[str, float, float, int]]:
    """(name, median ms, dense FLOPs, elements for a per-element cost or 0) of every part at batch b."""
    bc = cfg.graft.bank
    d, n = bc.width, b * bc.num_views * bc.num_tokens
    state = nnx.state(model)
    obs = _random_obs(cfg, b, jnp.float32)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((b, bc.num_views, bc.num_tokens, d)), jnp.float32)
    u_dim = B.spatial_dim(bc)
    n_fourier = n * 3 * (1 + bc.num_anchors) * bc.fourier_bands  # angles: sin and cos of each

    def f(fn):
        return jit_split(fn, model)[0]

    def geo(m, o):
        return B.spatial_vector(o.depth, o.K, o.T_cam_to_world, m.frame(), bc, WRIST_VIEW_IDS)

    u = f(geo)(state, obs)
    ang = jnp.linspace(-1.0, 1.0, n_fourier, dtype=jnp.float32) * 3.0
    bk = lambda m: m.graft.bank  # noqa: E731
    so, sx = (state, obs), (state, x)
    taps = sum(2 * c * d for c in bc.tap_channels) * n
    fuse = jnp.concatenate([x] * len(bc.tap_channels), -1)
    kv = 4 * cfg.graft.num_blocks * d * d * n  # W_K, W_V of every block and view
    rows = [
        ("bank + bank K/V", f(lambda m, o: graft_inputs(m, o, "graft", None)), so, 0, 0),  # host_latency's
        ("bank (make_banks)", f(lambda m, o: make_banks(m, o, "graft")), so, 0, 0),
        ("appearance (taps -> phi)", f(lambda m, o: bk(m).appearance(o.taps)), so, 0, 0),
        ("  tap_proj, all taps", f(lambda m, o: [p(t) for p, t in zip(bk(m).tap_proj, o.taps, strict=True)]),
         so, taps, 0),
        ("  tap LayerNorm, one tap", f(lambda m, x: bk(m).tap_norm(x)), sx, 0, x.size),
        ("  fuse", f(lambda m, x: bk(m).fuse(x)), (state, fuse), 2 * fuse.shape[-1] * d * n, 0),
        ("spatial_vector (u)", f(geo), so, 0, u.size),
        ("  sin+cos, its angles", jax.jit(lambda a: (jnp.sin(a), jnp.cos(a))), (ang,), 0, 2 * ang.size),
        ("  exp, as many", jax.jit(lambda a: (jnp.exp(a), jnp.exp(-a))), (ang,), 0, 2 * ang.size),
        ("geometry MLP (s)", f(lambda m, u: bk(m).geo_out(jax.nn.gelu(bk(m).geo_in(u)))), (state, u),
         2 * (u_dim + d) * d * n, 0),
        ("FiLM", f(lambda m, p, s: bk(m).film(p, s)), (state, x, x), 4 * d * d * n, 0),
        ("out_proj", f(lambda m, s: bk(m).out_proj(jnp.concatenate([s, s], -1))), sx, 4 * d * d * n, 0),
        ("out LayerNorm", f(lambda m, s: bk(m).out_norm(s)), sx, 0, x.size),
        ("bank K/V (all blocks)", f(lambda m, z: m.graft.bank_kv(z)), sx, kv, 0),
    ]
    return [(name, median_ms(lambda fn=fn, a=a: fn(*a), reps), float(fl), int(el)) for name, fn, a, fl, el
            in rows]


if __name__ == "__main__":
    main()
