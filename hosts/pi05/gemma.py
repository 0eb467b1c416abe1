"""Gemma experts of openpi's pi0.5, parameter for parameter (``openpi/models/gemma.py``).

Two experts share one attention per layer: expert 0 (the prefix trunk, plain RMSNorm) and expert 1
(the action expert, adaptive RMSNorm conditioned on the flow time). Parameters are stored stacked over
depth with openpi's einsum layouts (q [L,N,D,Hd], kv [L,2,K,D,Hd], attn_vec [L,N,Hd,D], gating
[L,2,D,F], linear [L,F,D]), so loading an openpi tree is a rename (hosts/pi05/openpi_params.py).
The math follows tests/data/README.md line by line; comments cite it.

``forward`` takes a ``hook(layer, xs) -> xs`` called BEFORE every block: the host uses it to add the
graft residual to the action states of grafted blocks. Imports nothing of graft_jax or benchmarks
(hosts.core.layers holds the attention both hosts use).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Bool, Float, Int

from hosts.core.layers import AttentionImpl, attend


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    """One Gemma expert's sizes (openpi ``gemma.get_config``)."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int

    def __post_init__(self):
        # graft_jax.config.require's "field: expected ..., got ..." rule, written out: this module imports
        # nothing of graft_jax. width need not be num_heads * head_dim (Gemma 2B: 2048 vs 8 x 256).
        for name in ("width", "depth", "mlp_dim", "num_heads", "num_kv_heads", "head_dim"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise ValueError(f"{name}: expected a positive int, got {v!r}")
        if self.num_heads % self.num_kv_heads:  # grouped-query attention: num_heads / num_kv_heads per K/V
            raise ValueError(f"num_kv_heads: expected a positive divisor of num_heads {self.num_heads}, "
                             f"got {self.num_kv_heads}")


GEMMA_VARIANTS = {
    "dummy": GemmaConfig(64, 4, 128, 8, 1, 16),
    "gemma_300m": GemmaConfig(1024, 18, 4096, 8, 1, 256),
    "gemma_2b": GemmaConfig(2048, 18, 16384, 8, 1, 256),
}

KVCache = tuple[Float[Array, "l b s k h"], Float[Array, "l b s k h"]]
Hook = Callable[[int, list], list]


def _init(key, shape, fan_in_axes, dtype):
    """Truncated-normal fan-in init over the given axes (openpi's variance_scaling(1, fan_in))."""
    fan_in = math.prod(shape[a] for a in fan_in_axes)
    std = 1.0 / math.sqrt(fan_in) / 0.87962566103423978  # truncated-normal correction, as jax's
    return (std * jax.random.truncated_normal(key, -2.0, 2.0, shape, jnp.float32)).astype(dtype)


class Expert(nnx.Module):
    """One Gemma stack, stacked over depth. ``adaptive``: adaRMS norms (expert 1) instead of scales.

    ``lora_rank`` > 0 adds rank-r adapters (``nnx.LoRAParam``, B zero-initialised) to every einsum,
    so the effective weight is ``w + (alpha / r) A B`` and equals ``w`` at init.
    """

    def __init__(
        self,
        cfg: GemmaConfig,
        *,
        adaptive: bool,
        rngs: nnx.Rngs,
        lora_rank: int = 0,
        lora_alpha: float | None = None,
        dtype=jnp.float32,
        param_dtype=jnp.float32,
    ):
        c, L = cfg, cfg.depth
        D, N, K, H, F = c.width, c.num_heads, c.num_kv_heads, c.head_dim, c.mlp_dim
        self.cfg, self.adaptive, self.dtype = cfg, adaptive, dtype
        self.lora_rank, self.lora_scale = lora_rank, (lora_alpha or lora_rank) / max(lora_rank, 1)
        p = param_dtype
        self.q_einsum = nnx.Param(_init(rngs.params(), (L, N, D, H), (2,), p))
        self.kv_einsum = nnx.Param(_init(rngs.params(), (L, 2, K, D, H), (3,), p))
        self.attn_vec_einsum = nnx.Param(_init(rngs.params(), (L, N, H, D), (1, 2), p))
        self.gating_einsum = nnx.Param(_init(rngs.params(), (L, 2, D, F), (2,), p))
        self.linear = nnx.Param(_init(rngs.params(), (L, F, D), (1,), p))
        if adaptive:  # zero-initialised modulation Dense: scale = shift = gate = 0 at init
            self.pre_attention_norm_kernel = nnx.Param(jnp.zeros((L, D, 3 * D), p))
            self.pre_attention_norm_bias = nnx.Param(jnp.zeros((L, 3 * D), p))
            self.pre_ffw_norm_kernel = nnx.Param(jnp.zeros((L, D, 3 * D), p))
            self.pre_ffw_norm_bias = nnx.Param(jnp.zeros((L, 3 * D), p))
            self.final_norm_kernel = nnx.Param(jnp.zeros((D, 3 * D), p))
            self.final_norm_bias = nnx.Param(jnp.zeros((3 * D,), p))
        else:
            self.pre_attention_norm = nnx.Param(jnp.zeros((L, D), p))
            self.pre_ffw_norm = nnx.Param(jnp.zeros((L, D), p))
            self.final_norm = nnx.Param(jnp.zeros((D,), p))
        if lora_rank:
            r = lora_rank
            shapes = {  # name: (A shape, B shape) per layer; A in-dims, B out-dims
                "q_einsum": ((D, r), (r, N, H)),
                "kv_einsum": ((D, r), (r, 2, K, H)),
                "attn_vec_einsum": ((N, H, r), (r, D)),
                "gating_einsum": ((D, r), (r, 2, F)),
                "linear": ((F, r), (r, D)),
            }
            for name, (sa, sb) in shapes.items():
                setattr(
                    self,
                    name + "_lora_a",
                    nnx.LoRAParam(_init(rngs.params(), (L, *sa), tuple(range(1, len(sa))), p)),
                )
                setattr(self, name + "_lora_b", nnx.LoRAParam(jnp.zeros((L, *sb), p)))

    def weight(self, name: str, layer: int) -> Array:
        """Effective einsum weight of one layer in openpi's layout (base + LoRA), in compute dtype."""
        w = getattr(self, name)[layer]
        if self.lora_rank:
            a, b = getattr(self, name + "_lora_a")[layer], getattr(self, name + "_lora_b")[layer]
            eq = {
                "q_einsum": "dr,rnh->ndh",
                "kv_einsum": "dr,rckh->ckdh",
                "attn_vec_einsum": "nhr,rd->nhd",
                "gating_einsum": "dr,rcf->cdf",
                "linear": "fr,rd->fd",
            }[name]
            w = w + self.lora_scale * jnp.einsum(eq, a, b).astype(w.dtype)
        return w.astype(self.dtype)

    def norm(self, x: Array, which: str, layer: int | None, cond: Array | None):
        """RMSNorm (eps inside the root); adaRMS returns (n(1+scale)+shift, gate), else (n(1+scale), None)."""
        var = jnp.mean(jnp.square(x.astype(jnp.float32)), axis=-1, keepdims=True)
        n = x * jnp.reciprocal(jnp.sqrt(var + 1e-6))
        if not self.adaptive:
            scale = getattr(self, which)[...] if layer is None else getattr(self, which)[layer]
            return (n * (1 + scale)).astype(x.dtype), None
        k = (
            getattr(self, which + "_kernel")[...]
            if layer is None
            else getattr(self, which + "_kernel")[layer]
        )
        b = getattr(self, which + "_bias")[...] if layer is None else getattr(self, which + "_bias")[layer]
        m = (cond.astype(self.dtype) @ k.astype(self.dtype) + b.astype(self.dtype))[:, None, :]
        scale, shift, gate = jnp.split(m, 3, axis=-1)  # README: order scale, shift, gate
        return (n * (1 + scale) + shift).astype(x.dtype), gate


def apply_rope(x: Float[Array, "b t n h"], positions: Int[Array, "b t"], max_wavelength: float = 10_000.0):
    """Half-split RoPE (README "RoPE"), computed in f32 and cast back."""
    hd = x.shape[-1]
    ts = max_wavelength ** ((2.0 / hd) * jnp.arange(hd // 2, dtype=jnp.float32))
    rad = (positions[..., None].astype(jnp.float32) / ts[None, None, :])[..., None, :]
    sin, cos = jnp.sin(rad), jnp.cos(rad)
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([x1 * cos - x2 * sin, x2 * cos + x1 * sin], axis=-1).astype(x.dtype)


def make_attn_mask(input_mask: Bool[Array, "b s"], ar_mask: Bool[Array, "*b s"]) -> Bool[Array, "b s s"]:
    """openpi's rule: allowed[b,q,k] = cumsum(ar)[k] <= cumsum(ar)[q] and both tokens valid."""
    ar = jnp.broadcast_to(ar_mask, input_mask.shape)
    c = jnp.cumsum(ar.astype(jnp.int32), axis=1)
    allowed = c[:, None, :] <= c[:, :, None]
    return allowed & (input_mask[:, None, :] & input_mask[:, :, None])


def forward(
    experts: Sequence[Expert | None],
    xs: Sequence[Float[Array, "b _t _d"] | None],
    mask: Bool[Array, "b t s"],
    positions: Int[Array, "b t"],
    conds: Sequence[Float[Array, "b _d"] | None],
    kv_cache: KVCache | None = None,
    hook: Hook | None = None,
    attention: AttentionImpl = "einsum",
) -> tuple[list, KVCache]:
    """Run the experts jointly (README "Block"); returns (final-normed outputs, this pass's K/V).

    ``xs[e]`` None skips expert e (a prefix-only pass, or a cached suffix step with ``kv_cache``).
    The returned K/V (after RoPE, [L, b, t, K, Hd]) are of the tokens of this pass only.
    """
    xs = list(xs)
    live = [e for e, x in enumerate(xs) if x is not None]
    ref = experts[live[0]].cfg
    ks_all, vs_all = [], []
    for layer in range(ref.depth):
        if hook is not None:
            xs = hook(layer, xs)
        hs, gates, qs, ks, vs = {}, {}, [], [], []
        for e in live:
            ex = experts[e]
            hs[e], gates[e] = ex.norm(xs[e], "pre_attention_norm", layer, conds[e])
            qs.append(jnp.einsum("BTD,NDH->BTNH", hs[e], ex.weight("q_einsum", layer)))
            k, v = jnp.einsum("BSD,CKDH->CBSKH", hs[e], ex.weight("kv_einsum", layer))
            ks.append(k)
            vs.append(v)
        q, k, v = (jnp.concatenate(a, axis=1) for a in (qs, ks, vs))
        q = apply_rope(q, positions) * ref.head_dim**-0.5  # scale after RoPE; k unscaled
        k = apply_rope(k, positions)
        ks_all.append(k)
        vs_all.append(v)
        if kv_cache is not None:
            k = jnp.concatenate([kv_cache[0][layer].astype(k.dtype), k], axis=1)
            v = jnp.concatenate([kv_cache[1][layer].astype(v.dtype), v], axis=1)
        enc = attend(q, k, v, mask, attention)
        start = 0
        for e in live:
            ex, t = experts[e], xs[e].shape[1]
            a = jnp.einsum("BTNH,NHD->BTD", enc[:, start : start + t], ex.weight("attn_vec_einsum", layer))
            start += t
            x = xs[e] + (a if gates[e] is None else a * gates[e])
            h, g = ex.norm(x, "pre_ffw_norm", layer, conds[e])
            w = ex.weight("gating_einsum", layer)
            f = jax.nn.gelu(h @ w[0], approximate=True) * (h @ w[1])
            f = f @ ex.weight("linear", layer)
            xs[e] = x + (f if g is None else f * g)
    outs = [
        None if xs[e] is None else experts[e].norm(xs[e], "final_norm", None, conds[e])[0]
        for e in range(len(xs))
    ]
    return outs, (jnp.stack(ks_all), jnp.stack(vs_all))
