"""Batched vs one-sample-at-a-time attention on the CPU (graft_jax.nnx_utils.per_sample_on_cpu), side by side.

    XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1" \\
        taskset -c 0 python -m benchmarks.perf.cpu_attention          # ~1 min; one pinned core

Rows, each the median of --reps calls, the two forms interleaved so that both see the same load:
- `minirecon_attention`: the MiniRecon backbone's self-attention (jax.nn.dot_product_attention) at the
  shipped backbone's shapes, for --worlds x 3 views images (one chunk of benchmarks.run.evaluate's CPU
  rollout);
- `minirecon_taps`: the shipped backbone's taps of as many uint8 images (benchmarks.policy.make_tap_fn),
  as the code now runs them (per-sample attention), with the batched attention patched in beside it.
Writes benchmarks/results/cpu_attention_<device>.json (command, device, versions, date, rows).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from benchmarks import policy
from benchmarks.perf import write_record
from graft_jax.backbone import load_backbone, minirecon
from graft_jax.nnx_utils import per_sample_on_cpu


@dataclasses.dataclass(frozen=True)
class Args:
    backbone: str = "benchmarks/assets/minirecon_cpu"
    worlds: int = 10  # benchmarks.run.evaluate.MAX_WORLDS["cpu"]: the worlds of one CPU rollout batch
    views: int = 3  # the suite's cameras (overhead, left wrist, right wrist)
    reps: int = 7
    out: str | None = None  # default: benchmarks/results/cpu_attention_<platform>.json


def interleaved_ms(fns: dict, reps: int) -> dict[str, float]:
    """Median wall ms of each fn(), after one warmup call each; the fns alternate call by call."""
    for fn in fns.values():
        jax.block_until_ready(fn())
    times = {name: [] for name in fns}
    for _ in range(reps):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times[name].append((time.perf_counter() - t0) * 1e3)
    return {name: statistics.median(t) for name, t in times.items()}


def main(argv: list[str] | None = None) -> dict:
    args = tyro.cli(Args, args=argv, description=__doc__.splitlines()[0])
    bb = load_backbone(args.backbone)
    cfg = bb.cfg
    tokens, heads = cfg.grid_hw[0] * cfg.grid_hw[1], cfg.num_heads
    rng = np.random.default_rng(0)
    images = args.worlds * args.views
    q, k, v = (jnp.asarray(rng.standard_normal((images, tokens, heads, cfg.width // heads)), jnp.float32)
               for _ in range(3))
    batched = jax.jit(jax.nn.dot_product_attention)
    mapped = jax.jit(lambda q, k, v: per_sample_on_cpu(jax.nn.dot_product_attention, q, k, v))
    err = float(jnp.max(jnp.abs(batched(q, k, v) - mapped(q, k, v))))
    att = interleaved_ms({"batched": lambda: batched(q, k, v), "per_sample": lambda: mapped(q, k, v)},
                         args.reps)

    rgb = rng.integers(0, 256, (args.worlds, args.views, *cfg.image_hw, 3), dtype=np.uint8)
    taps_now = policy.make_tap_fn(bb)
    with mock.patch.object(minirecon, "per_sample_on_cpu", lambda fn, *xs: fn(*xs)):  # the batched form
        taps_batched = policy.make_tap_fn(bb)
        jax.block_until_ready(taps_batched(rgb))  # traced (and compiled) while the patch holds
    taps_err = max(float(np.max(np.abs(np.asarray(a, np.float32) - np.asarray(b, np.float32))))
                   for a, b in zip(taps_now(rgb), taps_batched(rgb), strict=True))
    tp = interleaved_ms({"batched": lambda: taps_batched(rgb), "per_sample": lambda: taps_now(rgb)},
                        args.reps)

    rows = [
        {"op": "minirecon_attention", "shape": [images, tokens, heads, cfg.width // heads],
         "batched_ms": att["batched"], "per_sample_ms": att["per_sample"],
         "speedup": att["batched"] / att["per_sample"], "max_abs_diff": err},
        {"op": "minirecon_taps", "images": images, "image_hw": list(cfg.image_hw),
         "batched_ms": tp["batched"], "per_sample_ms": tp["per_sample"],
         "speedup": tp["batched"] / tp["per_sample"], "max_abs_diff_float16": taps_err},
    ]
    print(f"{'op':22s} {'batched ms':>11s} {'per-sample ms':>14s} {'speedup':>8s}")
    for r in rows:
        print(f"{r['op']:22s} {r['batched_ms']:11.1f} {r['per_sample_ms']:14.1f} {r['speedup']:8.2f}")
    return write_record("cpu_attention", argv, args.out, backbone=args.backbone, reps=args.reps, rows=rows)


if __name__ == "__main__":
    main()
