"""The host's joint attention against jax.nn.dot_product_attention, at a train step's shapes (issue 40).

    python -m benchmarks.perf.attention_impl [--preset pi05_gpu] [--batch 128] [--impls ours xla cudnn]
        [--quick] [--out PATH]

On one H100 the pi05_gpu train step at batch 128 ran at MFU 0.181 and peaked at 59.1 GiB; two runs of
three asked for a 52.3 GiB temporary (benchmarks/results/gpu_h100/README.md). `hosts.core.layers.attend`
materialises its logits in float32: [b, K, T*G, S] at b 128 and 616 tokens (600 prefix + 16 actions, 8
query heads on 1 KV head) is 1.55 GB a layer, and a train step keeps every layer's for the backward pass.
A fused (flash) kernel keeps none. This times one layer's attention, forward and forward + backward (the
gradient of <out, cotangent> with respect to q, k and v), for each implementation:
  ours   hosts.core.layers.attend, the hosts' default ("einsum")
  xla    hosts.core.layers.fused_attend(implementation="xla"): jax.nn.dot_product_attention's XLA
         kernel given the arguments the hosts' "cudnn" kernel passes (on the CPU, the check of them)
  cudnn  fused_attend(implementation="cudnn"), what attend(impl="cudnn") runs on a GPU (a host with
         `attention="cudnn"`, --host-overrides.attention cudnn): cuDNN's fused attention; the boolean
         mask reaches it as a bias
and records each one's largest difference from `ours` (output and gradients, relative to ours' largest
entry) and XLA's temporary bytes of the compiled backward (memory_analysis), which is where the
materialised logits show. The mask is openpi's prefix-LM rule for one prefix block and one action block
(what hosts.pi05's make_attn_mask gives them): the prefix attends within itself, the actions to
everything. An implementation that cannot run here
(cudnn off a GPU) is recorded with its error, not timed. JSON: the command, device, versions and date.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from benchmarks.data.fileio import write_json
from benchmarks.perf.peaks import median_ms
from benchmarks.perf.train_step import provenance
from hosts import attend, fused_attend
from hosts.pi05 import PRESETS

Impl = Literal["ours", "xla", "cudnn"]


@dataclasses.dataclass(frozen=True)
class AttentionArgs:
    preset: str = "pi05_gpu"
    """hosts.pi05 preset whose heads, head width and prefix + horizon give the shapes"""
    batch: int = 128
    dtype: Literal["bfloat16", "float32"] = "bfloat16"
    impls: tuple[Impl, ...] = ("ours", "xla", "cudnn")
    repeats: int = 10
    quick: bool = False
    """batch 2 and 3 repeats (the CPU test's sizes)"""
    out: str | None = None

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise ValueError(f"preset: expected one of {sorted(PRESETS)}, got {self.preset!r}")
        if self.batch < 1 or self.repeats < 1:
            raise ValueError(f"batch, repeats: expected >= 1, got {self.batch}, {self.repeats}")
        if not self.impls or "ours" not in self.impls:
            raise ValueError(f"impls: expected 'ours' among them (the reference), got {self.impls!r}")


def shapes(preset: str, batch: int) -> dict:
    """b, t (= s: one joint pass over prefix and actions), n query heads, k KV heads, h head width, and the
    prefix length of the preset."""
    cfg = PRESETS[preset]
    g = cfg.trunk
    return {"b": batch, "t": cfg.prefix_len + cfg.horizon, "n": g.num_heads, "k": g.num_kv_heads,
            "h": g.head_dim, "prefix": cfg.prefix_len}


def inputs(sh: dict, dtype, seed: int = 0):
    """q (pre-scaled, as the hosts pass it), k, v, the cotangent and the prefix-LM mask [b, t, t]."""
    kq, kk, kv, kc = jax.random.split(jax.random.key(seed), 4)
    b, t, n, k, h = sh["b"], sh["t"], sh["n"], sh["k"], sh["h"]
    q = (jax.random.normal(kq, (b, t, n, h)) * h**-0.5).astype(dtype)
    kk_, vv = (jax.random.normal(x, (b, t, k, h)).astype(dtype) for x in (kk, kv))
    cot = jax.random.normal(kc, (b, t, n, h)).astype(dtype)
    query, key = jnp.arange(t)[:, None], jnp.arange(t)[None, :]
    mask = jnp.broadcast_to((key < sh["prefix"]) | (query >= sh["prefix"]), (b, t, t))
    return q, kk_, vv, cot, mask


def attention_fn(impl: Impl):
    """(q, k, v, mask) -> out [b t n h] for impl."""
    if impl == "ours":
        return attend
    return lambda q, k, v, mask: fused_attend(q, k, v, mask, impl)


def forward_and_backward(impl: Impl):
    """jitted forward, and jitted (out, d<out, cot>/d(q, k, v)) for impl."""
    f = attention_fn(impl)

    def loss(q, k, v, mask, cot):
        return jnp.sum(f(q, k, v, mask).astype(jnp.float32) * cot.astype(jnp.float32))

    grad = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))
    return jax.jit(f), grad


def measure(a: AttentionArgs) -> dict:
    b, reps = (2, 3) if a.quick else (a.batch, a.repeats)
    sh = shapes(a.preset, b)
    dtype = jnp.dtype(a.dtype)
    q, k, v, cot, mask = inputs(sh, dtype)
    flops_fwd = 4.0 * sh["b"] * sh["t"] * sh["t"] * sh["n"] * sh["h"]  # QK^T and PV, 2 per multiply-add
    rows, ref = {}, None
    for impl in a.impls:
        fwd, grad = forward_and_backward(impl)
        try:
            out = jax.block_until_ready(fwd(q, k, v, mask))
            grads = jax.block_until_ready(grad(q, k, v, mask, cot))
        except Exception as e:  # noqa: BLE001 - recorded: cudnn off a GPU, or a shape cuDNN refuses
            rows[impl] = {"error": f"{type(e).__name__}: {str(e).splitlines()[0][:300]}"}
            continue
        mem = grad.lower(q, k, v, mask, cot).compile().memory_analysis()
        row = {"forward_ms": median_ms(lambda f=fwd: f(q, k, v, mask), reps),
               "forward_backward_ms": median_ms(lambda g=grad: g(q, k, v, mask, cot), reps),
               "backward_temp_bytes": None if mem is None else int(mem.temp_size_in_bytes)}
        vals = [np.asarray(x, np.float32) for x in (out, *grads)]
        if ref is None:
            ref = vals
        row["max_rel_diff_vs_ours"] = {
            name: float(np.max(np.abs(x - r)) / max(float(np.max(np.abs(r))), 1e-30))
            for name, x, r in zip(("out", "dq", "dk", "dv"), vals, ref, strict=True)}
        row["forward_tflops_s"] = flops_fwd / (row["forward_ms"] / 1e3) / 1e12
        rows[impl] = row
    return {**provenance("benchmarks.perf.attention_impl"), "preset": a.preset, "dtype": a.dtype,
            "shapes": sh, "repeats": reps, "forward_flops": flops_fwd, "impls": rows}


def main(argv: list[str] | None = None) -> dict:
    a = tyro.cli(AttentionArgs, args=argv)
    rec = measure(a)
    sh = rec["shapes"]
    print(f"{a.preset} attention, b {sh['b']}, t {sh['t']}, heads {sh['n']}/{sh['k']} x {sh['h']}, "
          f"{a.dtype}, {rec['device']['kind']}")
    print(f"{'impl':6} {'fwd ms':>8} {'fwd+bwd ms':>10} {'bwd temp MB':>11} "
          f"{'max rel diff (out, dq, dk, dv)':>34}")
    for impl, r in rec["impls"].items():
        if "error" in r:
            print(f"{impl:6} {r['error']}")
            continue
        temp = "-" if r["backward_temp_bytes"] is None else f"{r['backward_temp_bytes'] / 1e6:.1f}"
        diffs = ", ".join(f"{x:.1e}" for x in r["max_rel_diff_vs_ours"].values())
        print(f"{impl:6} {r['forward_ms']:>8.3f} {r['forward_backward_ms']:>10.3f} {temp:>11} {diffs:>34}")
    if a.out:
        write_json(a.out, rec)
        print(f"wrote {a.out}")
    return rec


if __name__ == "__main__":
    main(sys.argv[1:])
