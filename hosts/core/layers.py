"""Layers both hosts use: masked multi-/grouped-query attention and openpi's sincos time embedding.

Imports graft_jax.nnx_utils only (its CPU batching rule); nothing of benchmarks.
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from graft_jax.nnx_utils import per_sample_on_cpu

BIG_NEG = -2.3819763e38  # openpi's mask value (tests/data/README.md "Joint attention")
# a host's attention kernel (its config's `attention`): "einsum", the openpi-exact einsums below; "cudnn",
# cuDNN's fused attention (GPU, bfloat16 / float16), which keeps no [T, N, S] logits in memory
AttentionImpl = Literal["einsum", "cudnn"]


def posemb_sincos(t: Float[Array, " b"], dim: int, min_period: float = 4e-3, max_period: float = 4.0):
    """openpi's sincos embedding; arg = t * ((1/period) * 2pi) in this order (tests/data/README.md)."""
    fraction = jnp.linspace(0.0, 1.0, dim // 2)
    period = min_period * (max_period / min_period) ** fraction
    arg = jnp.einsum("i,j->ij", t, 1.0 / period * 2 * jnp.pi, precision=jax.lax.Precision.HIGHEST)
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


def attend(
    q: Float[Array, "b t n h"],
    k: Float[Array, "b s kh h"],
    v: Float[Array, "b s kh h"],
    mask: Bool[Array, "b t s"],
    impl: AttentionImpl = "einsum",
) -> Float[Array, "b t n h"]:
    """MQA with logits in f32; query head n uses KV head n // (N / K) (README "Joint attention").
    q comes scaled. impl "cudnn": the same attention through fused_attend (below) on a GPU in bf16 / f16
    (uses_cudnn); otherwise the einsums, so that a checkpoint trained with it evaluates and serves on a CPU.

    The G = N / K query heads of a KV head are folded into the query axis, so each (batch, KV head)
    is one [T*G, H] x [H, S] matmul: on the CPU this is a third faster than a G-batched product.
    On the CPU the batch is mapped one sample at a time, rematerialised under autodiff, so the f32
    [T, N, S] logits and their softmax stay in cache instead of making ~15 passes over DRAM
    (benchmarks/perf/train_step.py: 2.4x faster forward, 1.5x forward + backward at the mini
    host's shapes; outputs agree with the batched form to float32 rounding, 5e-7).
    """
    if uses_cudnn(impl, jax.default_backend(), q.dtype):
        return fused_attend(q, k, v, mask, "cudnn")
    return per_sample_on_cpu(_attend, q, k, v, mask)


def uses_cudnn(impl: AttentionImpl, backend: str, dtype) -> bool:
    """Whether attend takes cuDNN's kernel: asked for, on a GPU, in a half dtype (its flash attention has no
    float32; a float32 run of a cuDNN preset, e.g. host_latency's f32 rows, keeps the einsums)."""
    return impl == "cudnn" and backend == "gpu" and jnp.dtype(dtype) in (jnp.bfloat16, jnp.float16)


def fused_attend(q, k, v, mask, implementation: Literal["xla", "cudnn"]):
    """attend's attention as jax.nn.dot_product_attention computes it (the mask as [b 1 t s], which cuDNN
    takes as a bias; scale 1 on the scaled q). implementation "xla" is the CPU's check that these arguments
    give attend's numbers (tests/test_attention_impl.py: float32 rounding, output and gradients)."""
    return jax.nn.dot_product_attention(q, k, v, mask=mask[:, None], scale=1.0, implementation=implementation)


def _attend(q, k, v, mask):
    b, t, n, h = q.shape
    s, kh = k.shape[1], k.shape[2]
    g = n // kh
    qf = q.reshape(b, t, kh, g, h).transpose(0, 2, 1, 3, 4).reshape(b, kh, t * g, h)
    logits = jnp.einsum("BKQH,BSKH->BKQS", qf, k, preferred_element_type=jnp.float32)
    logits = logits.reshape(b, kh, t, g, s)
    logits = jnp.where(mask[:, None, :, None, :], logits, BIG_NEG)
    probs = jax.nn.softmax(logits, axis=-1).astype(k.dtype).reshape(b, kh, t * g, s)
    enc = jnp.einsum("BKQS,BSKH->BKQH", probs, v).reshape(b, kh, t, g, h)
    return enc.transpose(0, 2, 1, 3, 4).reshape(b, t, n, h)
