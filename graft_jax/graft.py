"""The bank-only injection of Algorithm 1 (bottom half): per-view cross-attention into the last M blocks.

For grafted block l (paper Eqs. crossattn, primary-injection, aux-attention, multi-view-injection):

    CA_v(Q, B) = W_O Attn(nu(W_Q LN(Q)), nu(W_K N(B)), W_V N(B))
    Hbar   = H + rho * CA_1(H, B_1)                      # primary view writes first
    A_v    = CA_v(P_v Hbar, B_v),  v = 2..N               # P_v builds queries only
    Htilde = Hbar + rho * W_merge concat(A_2..A_N)        # merges attention OUTPUTS, bias-free
    Delta  = Htilde - H = rho * CA_1 + rho * W_merge concat(A_v)

Delta is computed as the sum of the two residual terms, not as Htilde - H: in bfloat16 the difference of
two nearly equal states would round a small graft update to zero.

Design decisions (documented because the paper leaves them open):
- N (key/value norm) is a LayerNorm whose additive bias exists only in `paper` mode; in `strict` it is
  scale-only, so N(0) = 0 * rsqrt(eps) * gamma = 0 exactly.
- nu is a per-head RMS norm with a learned scale (shared over heads). The logits are
  min(g, g_max) * mean_k(nu(q)_k nu(k)_k): for unit scales the mean is the cosine similarity, so the clamped
  gain alone sets the logit range (+-g), independent of head dim; 1/sqrt(hd) would give +-g*sqrt(hd).
  Without qk_norm the logits are min(g, g_max) * <q, k> / sqrt(hd). One gain per head, initialised at 3;
  stored as g, or as s = ln g (logit_gain_param "log", Swin-v2's), so that Adam moves it multiplicatively.
- center_keys: the keys read the bank tokens centred over the cells, the values the tokens as built.
- geometric_bias (not the paper's; issue 38): logits + b, b_htj = -||p_j - q_ht||^2 / (2 sigma_h^2), p_j cell
  j's point relative to end effector h mod E (BankKV.geometry, once per observation), q_ht = W_geo LN(Q)
  per head (W_geo zero at init: the end effector), sigma_h = exp(s_h). It reads no bank token, so zero
  banks still give Delta == 0; invalid-depth cells are masked out of the softmax (they have no position).
- Softmax over the bank tokens runs in float32 whatever the compute dtype.
- Modes. `strict`: W_K, W_V, W_O of every view and W_merge bias-free, N scale-only -> Proposition 1 holds
  for any weights. `paper` (the paper's JAX pi0.5 code, "Implementation status"): zero-initialised biases on
  the primary W_O and on W_K, W_V and the K/V LayerNorm of every view; auxiliary W_O and W_merge stay
  bias-free. W_Q and P_v are bias-free in both modes (a query bias cannot break the invariant anyway).
- Views are vectorised: the N-1 auxiliary views are one stacked module (leading view axis), no Python loop.
- Bridges (host_width > width): bias-free down (host -> d) and up (d -> host) per grafted block; the block
  runs in the injection width on down(H) and returns up(Delta).

Host use (docs/architecture.md): kv = graft.bank_kv(banks) once per observation; at grafted block i,
before the block, H = H + kappa[:, None, None] * graft.delta(i, H, kv).
Diagnostics: graft.primary_attention(i, H, kv) re-runs block i's primary queries
and logits on a captured H and returns the softmax weights delta used; graft.view_attention(i, H, kv) adds
the auxiliary views' weights on their queries P_v Hbar, through the same code as delta.
Must not import hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct
from jaxtyping import Array, Float

from graft_jax.bank import BankBuilder, BankGeometry, check_geometry
from graft_jax.config import GraftConfig
from graft_jax.nnx_utils import jit_init

_LN_EPS = 1e-6
_RMS_EPS = 1e-6


@struct.dataclass
class BankKV:
    """Projected bank keys/values of every grafted block: k[i], v[i] are [b, views, heads, head_dim, p],
    the layout the per-step dots read (batch axes, then each head's [head_dim, p] matrix): laid out so once
    per observation, not transposed again at every Euler step (XLA does not hoist such copies out of the
    sampler's loop; issue 40).

    Keys are after N, W_K (+ bias in paper mode) and the key head norm; values after N and W_V.
    primary_probs [b, p] (None: the softmax): weights over the primary view's P tokens that replace every
    block's primary attention, rows summing to 1 (the oracle_attention ablation: perfect selection). They
    multiply values, so zero banks still give Delta == 0.
    geometry: the cells' end-effector-relative points and depth mask (GraftConfig.geometric_bias; else None).
    """

    k: tuple[Array, ...]
    v: tuple[Array, ...]
    primary_probs: Array | None = None
    geometry: BankGeometry | None = None


class Graft(nnx.Module):
    """Bank builder plus M injection blocks. Pure: calls read parameters and never mutate them."""

    def __init__(self, cfg: GraftConfig, *, rngs: nnx.Rngs, dtype=jnp.float32, param_dtype=jnp.float32):
        check_config(cfg)
        self.cfg = cfg
        self.dtype = dtype
        self.bank = BankBuilder(cfg.bank, rngs=rngs, dtype=dtype, param_dtype=param_dtype)
        self.blocks = nnx.List(
            [
                InjectionBlock(cfg, rngs=rngs, dtype=dtype, param_dtype=param_dtype)
                for _ in range(cfg.num_blocks)
            ]
        )

    def bank_kv(self, banks: Float[Array, "b v p d"], geometry: BankGeometry | None = None,
                one_matmul: bool | None = None) -> BankKV:
        """K/V of every grafted block and view, once per observation (reused by every denoising step).

        Fused: the LayerNorm and the key norm run as one pass each for all blocks, and on a GPU every
        block's and view's W_K and W_V as ONE batched matmul over the weights concatenated inside the
        call (the parameter tree, so every checkpoint, is unchanged): at batch 1 a GPU's bank build is
        launch-bound (issue 40: 19.5x its floor on an H200), and this was 4M matmuls, each with its
        norms. On the CPU, which launches nothing, the matmuls stay per block on the stored weights: XLA's
        CPU runs a batched matmul ~1.6x slower than the same matmuls apart. The uncached path
        (InjectionBlock.bank_kv) runs the same function on one block. one_matmul: None, by the backend
        (True off the CPU); tests and benchmarks set it to run either path anywhere. geometry
        (bank.bank_geometry of the same cells): required with cfg.geometric_bias, else ignored.
        """
        check_banks(banks, self.cfg)
        geometry = self._geometry(geometry, banks.shape[0])
        cas = [[blk.primary] + ([blk.aux] if blk.aux is not None else []) for blk in self.blocks]
        one = _launch_bound() if one_matmul is None else one_matmul
        k, v = _fused_bank_kv(cas, banks.astype(self.dtype), self.cfg, one_matmul=one)
        m = self.cfg.num_blocks
        return BankKV(k=tuple(k[:, i] for i in range(m)), v=tuple(v[:, i] for i in range(m)),
                      geometry=geometry)

    def delta(self, i: int, H: Float[Array, "b t host"], kv: BankKV) -> Float[Array, "b t host"]:
        """Delta of grafted block i (0..M-1) from cached bank K/V."""
        check_block_index(i, self.cfg)
        check_states(H, self.cfg, batch=kv.k[i].shape[0])
        return self.blocks[i](H, kv.k[i], kv.v[i], kv.primary_probs, kv.geometry)

    def delta_from_banks(
        self, i: int, H: Float[Array, "b t host"], banks: Float[Array, "b v p d"],
        geometry: BankGeometry | None = None,
    ) -> Float[Array, "b t host"]:
        """Uncached path (benchmarks, tests): block i projects the banks itself, then the same code."""
        check_block_index(i, self.cfg)
        check_banks(banks, self.cfg)
        check_states(H, self.cfg, batch=banks.shape[0])
        geometry = self._geometry(geometry, banks.shape[0])
        return self.blocks[i](H, *self.blocks[i].bank_kv(banks), None, geometry)

    def _geometry(self, geometry: BankGeometry | None, batch: int) -> BankGeometry | None:
        if not self.cfg.geometric_bias:
            return None  # a graft without the bias reads no geometry: its K/V are what they always were
        check_geometry(geometry, self.cfg.bank, batch)
        return geometry

    def primary_attention(self, i: int, H: Float[Array, "b t host"], kv: BankKV) -> Float[Array, "b h t p"]:
        """Softmax weights of block i's primary-view (overhead) heads over its P bank tokens, float32.

        The same queries and logits as delta (diagnostics: where the graft looks); rows sum to 1. With
        kv.primary_probs, those weights (what delta then uses), broadcast over heads and queries.
        """
        check_block_index(i, self.cfg)
        check_states(H, self.cfg, batch=kv.k[i].shape[0])
        if kv.primary_probs is None:
            return self.blocks[i].primary_attention(H, kv.k[i], kv.geometry)
        shape = (H.shape[0], self.cfg.num_heads, H.shape[1], kv.k[i].shape[-1])  # [b h t p]
        return jnp.broadcast_to(kv.primary_probs.astype(jnp.float32)[:, None, None, :], shape)

    def view_attention(self, i: int, H: Float[Array, "b t host"], kv: BankKV) -> Float[Array, "b v h t p"]:
        """Softmax weights of block i's heads over each view's P bank tokens, float32; view 0 the primary.

        Slice 0 is primary_attention; slices 1.. the auxiliary views' heads, queried with P_v Hbar as in
        delta (Hbar = H + rho * CA_1 reads the values, so it follows kv.primary_probs when those are set).
        Rows sum to 1. Diagnostics: where each view's cross-attention looks.
        """
        primary = self.primary_attention(i, H, kv)[:, None]  # checks i and H
        if self.cfg.num_views == 1:
            return primary
        aux = self.blocks[i].aux_attention(H, kv.k[i], kv.v[i], kv.primary_probs, kv.geometry)
        return jnp.concatenate([primary, aux], axis=1)


def init_graft(cfg: GraftConfig, seed: int = 0, dtype=jnp.float32, param_dtype=jnp.float32) -> Graft:
    """Graft(cfg) built in one compiled call (eager init dispatches, and compiles, one op per parameter)."""
    make = lambda: Graft(cfg, rngs=nnx.Rngs(seed), dtype=dtype, param_dtype=param_dtype)  # noqa: E731
    return nnx.merge(*jit_init(make))


def zero_banks(cfg: GraftConfig, batch: int, dtype=jnp.float32) -> Float[Array, "b v p d"]:
    """All-zero banks (bank-off): by Proposition 1 they give Delta == 0 in strict mode."""
    _check_batch(batch)
    return jnp.zeros((batch, cfg.num_views, cfg.bank.num_tokens, cfg.width), dtype)


def draw_kappa(key: Array, batch: int, p_drop: float) -> Float[Array, " b"]:
    """Whole-graft dropout: one kappa ~ Bernoulli(1 - p_drop) per sample, shared by all grafted blocks.

    Kept samples are not rescaled (kappa is exactly 0 or 1).
    """
    _check_batch(batch)
    if not 0.0 <= float(p_drop) < 1.0:
        raise ValueError(f"p_drop: expected a probability in [0, 1), got {p_drop}")
    return jax.random.bernoulli(key, 1.0 - p_drop, (batch,)).astype(jnp.float32)


# ----------------------------------------------------------------------------- validation (before jit)
def target_attention_loss(
    attention: Float[Array, "b h t p"], target: Float[Array, "b p"]
) -> Float[Array, ""]:
    """-log of the attention mass on the target's cells (those where target > 0), averaged over samples,
    heads and queries, float32: 0 when all the mass is there, log(P / n) when uniform over P cells with n
    target cells. A target spread over every cell (out of view) gives 0 for that sample."""
    on_target = (target > 0).astype(jnp.float32)[:, None, None, :]
    mass = jnp.sum(attention.astype(jnp.float32) * on_target, axis=-1)
    return -jnp.mean(jnp.log(jnp.maximum(mass, 1e-12)))  # a floor only against log(0) in float32


def check_config(cfg: GraftConfig) -> None:
    # Field values are checked once, where they are written: GraftConfig.__post_init__ (and replace).
    if not isinstance(cfg, GraftConfig):
        raise ValueError(f"cfg: expected a GraftConfig, got {type(cfg).__name__}")


def check_block_index(i, cfg: GraftConfig) -> None:
    if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < cfg.num_blocks:
        raise ValueError(f"i: expected a Python int block index in [0, {cfg.num_blocks}), got {i!r}")


def check_states(H, cfg: GraftConfig, batch: int | None = None) -> None:
    """Shape/dtype checks are static, so they also run (once, at trace time) under jit."""
    if H.ndim != 3 or H.shape[-1] != cfg.host_width:
        raise ValueError(f"H: expected shape [b, t, host_width={cfg.host_width}], got {tuple(H.shape)}")
    if not jnp.issubdtype(H.dtype, jnp.floating):
        raise ValueError(f"H: expected a floating dtype, got {H.dtype}")
    if batch is not None and H.shape[0] != batch:
        raise ValueError(f"H: batch {H.shape[0]} does not match the bank K/V batch {batch}")


def check_banks(banks, cfg: GraftConfig) -> None:
    want = (cfg.num_views, cfg.bank.num_tokens, cfg.width)
    if banks.ndim != 4 or tuple(banks.shape[1:]) != want:
        raise ValueError(
            f"banks: expected shape [b, views, P, d] = [b, {want[0]}, {want[1]}, {want[2]}], "
            f"got {tuple(banks.shape)}"
        )
    if not jnp.issubdtype(banks.dtype, jnp.floating):
        raise ValueError(f"banks: expected a floating dtype, got {banks.dtype}")


def _check_batch(batch) -> None:
    if isinstance(batch, bool) or not isinstance(batch, int) or batch < 1:
        raise ValueError(f"batch: expected a positive int, got {batch!r}")


# ----------------------------------------------------------------------------- modules
class InjectionBlock(nnx.Module):
    """One grafted block: primary CA, N-1 query projections P_v, N-1 auxiliary CAs, one merge (6N-2)d^2."""

    def __init__(self, cfg: GraftConfig, *, rngs: nnx.Rngs, dtype, param_dtype):
        d, n_aux, paper = cfg.width, cfg.num_views - 1, cfg.mode == "paper"
        self.rho, self.dtype, self.n_aux, self.cfg = cfg.residual_scale, dtype, n_aux, cfg
        self.primary = CrossAttention(
            1, cfg, kv_bias=paper, out_bias=paper, rngs=rngs, param_dtype=param_dtype
        )
        self.aux = (
            CrossAttention(n_aux, cfg, kv_bias=paper, out_bias=False, rngs=rngs, param_dtype=param_dtype)
            if n_aux
            else None
        )
        lecun = nnx.initializers.lecun_normal()
        out_init = nnx.initializers.normal(cfg.out_init_std)
        self.proj = nnx.Param(lecun(rngs.params(), (n_aux, d, d), param_dtype)) if n_aux else None
        self.w_merge = nnx.Param(out_init(rngs.params(), (n_aux * d, d), param_dtype)) if n_aux else None
        if cfg.has_bridges:
            self.bridge_down = nnx.Param(lecun(rngs.params(), (cfg.host_width, d), param_dtype))
            self.bridge_up = nnx.Param(lecun(rngs.params(), (d, cfg.host_width), param_dtype))
        else:
            self.bridge_down = self.bridge_up = None

    def bank_kv(self, banks: Float[Array, "b v p d"]) -> tuple[Array, Array]:
        """This block's K/V [b v h k p]: Graft.bank_kv's fused code on one block (one implementation)."""
        cas = [[self.primary] + ([self.aux] if self.aux is not None else [])]
        k, v = _fused_bank_kv(cas, banks.astype(self.dtype), self.cfg, one_matmul=_launch_bound())
        return k[:, 0], v[:, 0]

    def __call__(
        self, H: Float[Array, "b t host"], k: Array, v: Array, primary_probs: Array | None = None,
        geo: BankGeometry | None = None,
    ) -> Float[Array, "b t host"]:
        x = self._down(H)
        delta, q_in = self._primary_term(x, k, v, primary_probs, geo)
        if self.aux is not None:
            a = self.aux(q_in, k[:, 1:], v[:, 1:], geo=_views(geo, 1, None))  # [b, n_aux, t, d]: outputs
            w = self.w_merge[...].astype(self.dtype).reshape(self.n_aux, x.shape[-1], x.shape[-1])
            delta = delta + self.rho * jnp.einsum("bnte,nef->btf", a, w)
        if self.bridge_up is not None:
            delta = delta @ self.bridge_up[...].astype(self.dtype)
        return delta

    def primary_attention(
        self, H: Float[Array, "b t host"], k: Array, geo: BankGeometry | None = None
    ) -> Float[Array, "b h t p"]:
        return self.primary.attention(self._down(H)[:, None], k[:, :1], _views(geo, 0, 1))[:, 0]

    def aux_attention(
        self, H: Float[Array, "b t host"], k: Array, v: Array, primary_probs: Array | None = None,
        geo: BankGeometry | None = None,
    ) -> Float[Array, "b n h t p"]:
        """The auxiliary views' softmax weights on their own queries P_v Hbar (the ones __call__ uses)."""
        _, q_in = self._primary_term(self._down(H), k, v, primary_probs, geo)
        return self.aux.attention(q_in, k[:, 1:], _views(geo, 1, None))

    def _primary_term(
        self, x: Array, k: Array, v: Array, primary_probs: Array | None, geo: BankGeometry | None = None
    ) -> tuple[Array, Array]:
        """(rho * CA_1(x), the auxiliary queries P_v Hbar [b n t d] or None): one path for Delta and the
        diagnostics, so the aux attention they report is the one Delta used."""
        fixed = None if primary_probs is None else primary_probs[:, None, None, None, :]  # [b 1 1 1 p]
        delta = self.rho * self.primary(x[:, None], k[:, :1], v[:, :1], fixed, _views(geo, 0, 1))[:, 0]
        if self.aux is None:
            return delta, None
        hbar = x + delta
        return delta, jnp.einsum("btd,nde->bnte", hbar, self.proj[...].astype(self.dtype))

    def _down(self, H: Array) -> Array:
        x = H.astype(self.dtype)
        if self.bridge_down is not None:
            x = x @ self.bridge_down[...].astype(self.dtype)
        return x


class CrossAttention(nnx.Module):
    """n independent cross-attentions (one per view, stacked on a leading axis) of Eq. crossattn."""

    def __init__(
        self, n: int, cfg: GraftConfig, *, kv_bias: bool, out_bias: bool, rngs: nnx.Rngs, param_dtype
    ):
        d, h = cfg.width, cfg.num_heads
        self.heads, self.gain_max, self.qk_norm = h, cfg.logit_gain_max, cfg.qk_norm
        self.logit_scale = cfg.logit_scale
        self.log_gain = cfg.logit_gain_param == "log"
        lecun = nnx.initializers.lecun_normal()
        ones = lambda *s: nnx.Param(jnp.ones(s, param_dtype))  # noqa: E731
        zeros = lambda *s: nnx.Param(jnp.zeros(s, param_dtype))  # noqa: E731
        self.q_ln_scale, self.q_ln_bias = ones(n, d), zeros(n, d)
        self.kv_ln_scale = ones(n, d)
        self.kv_ln_bias = zeros(n, d) if kv_bias else None
        self.w_q = nnx.Param(lecun(rngs.params(), (n, d, d), param_dtype))
        self.w_k = nnx.Param(lecun(rngs.params(), (n, d, d), param_dtype))
        self.w_v = nnx.Param(lecun(rngs.params(), (n, d, d), param_dtype))
        self.w_o = nnx.Param(nnx.initializers.normal(cfg.out_init_std)(rngs.params(), (n, d, d), param_dtype))
        self.b_k, self.b_v = (zeros(n, d), zeros(n, d)) if kv_bias else (None, None)
        self.b_o = zeros(n, d) if out_bias else None
        self.q_head_scale = ones(n, d // h) if cfg.qk_norm else None
        self.k_head_scale = ones(n, d // h) if cfg.qk_norm else None
        g0 = math.log(cfg.logit_gain_init) if self.log_gain else cfg.logit_gain_init  # "log": s = ln g
        self.logit_gain = nnx.Param(jnp.full((n, h), g0, param_dtype))
        if cfg.geometric_bias:  # absent otherwise: the parameter tree (and checkpoints) of today's graft
            self.geo_query = zeros(n, d, 3 * h)  # W_geo: q_h = W_geo LN(Q) starts at the end effector
            self.geo_log_sigma = nnx.Param(jnp.full((n, h), math.log(cfg.geometric_sigma_init), param_dtype))
            # head h measures from anchor h mod E (both hands get heads when E = 2)
            self.geo_anchor = tuple(i % cfg.bank.num_anchors for i in range(h))
        else:
            self.geo_query = self.geo_log_sigma = self.geo_anchor = None

    def __call__(
        self, q: Float[Array, "b n t d"], k: Array, v: Array, probs: Array | None = None,
        geo: BankGeometry | None = None,
    ) -> Float[Array, "b n t d"]:
        """probs: weights [b, n, h, t, p] (broadcastable) used instead of the softmax (an oracle's);
        geo: these n views' cell geometry (the geometric bias; None without it)."""
        dt = q.dtype
        if probs is None:
            probs = self.attention(q, k, geo)
        shape = (*q.shape[:2], self.heads, q.shape[2], v.shape[-1])  # [b n h t p]
        probs = jnp.broadcast_to(probs, shape).astype(dt)
        out = jnp.einsum("bnhtp,bnhkp->bnthk", probs, v)  # convex combination of values
        out = out.reshape(*out.shape[:3], -1)
        return _linear(out, self.w_o[...], _opt(self.b_o), dt)

    def attention(
        self, q: Float[Array, "b n t d"], k: Array, geo: BankGeometry | None = None
    ) -> Float[Array, "b n h t p"]:
        """Softmax weights over the bank tokens, in float32 whatever the compute dtype."""
        dt = q.dtype
        x = _layer_norm(q, self.q_ln_scale[...], self.q_ln_bias[...], dt)
        qh = _split_heads(_linear(x, self.w_q[...], None, dt), self.heads)  # [b n t h k]
        hd = qh.shape[-1]
        if self.qk_norm:  # unit-RMS q, k: q.k / hd is their cosine
            qh = _rms_heads(qh, self.q_head_scale[...])
            scale = 1.0 / hd if self.logit_scale == "cosine" else hd**-0.5
        else:
            scale = hd**-0.5
        gain = self.logit_gain[...].astype(jnp.float32)
        gain = jnp.minimum(jnp.exp(gain) if self.log_gain else gain, self.gain_max)  # [n h], clamped
        logits = jnp.einsum("bnthk,bnhkp->bnhtp", qh, k, preferred_element_type=jnp.float32)
        logits = logits * (scale * gain)[None, :, :, None, None]
        if self.geo_query is not None:
            if geo is None:
                raise ValueError("geometry: the graft's geometric_bias needs BankKV.geometry, got None")
            qp = _linear(x, self.geo_query[...], None, dt)  # [b n t 3h]
            qp = qp.reshape(*qp.shape[:-1], self.heads, 3)
            points = geo.points[:, :, :, jnp.asarray(self.geo_anchor)]  # [b n p h 3]: head h's anchor
            logits = logits + geometric_bias(points, qp, self.geo_log_sigma[...])
            # a cell without depth has no position: no mass; a finite floor, so a view with no valid cell
            # is uniform (not NaN, which would break Delta == 0 at zero banks)
            logits = jnp.where(geo.valid[:, :, None, None, :], logits, _MASKED_LOGIT)
        return jax.nn.softmax(logits, axis=-1)


def geometric_bias(
    points: Float[Array, "b n p h 3"], query: Float[Array, "b n t h 3"], log_sigma: Float[Array, "n h"]
) -> Float[Array, "b n h t p"]:
    """-||p_j - q_ht||^2 / (2 sigma_h^2), sigma = exp(log_sigma), float32 [b n h t p].

    Expanded as ||p||^2 - 2 p.q + ||q||^2 (no [b n h t p 3] difference tensor; the rounding is ~1e-7 m^2,
    clamped at 0) so the bias costs an einsum the size of the logits'."""
    p, q = points.astype(jnp.float32), query.astype(jnp.float32)
    pp = jnp.einsum("bnphc,bnphc->bnhp", p, p)[:, :, :, None, :]
    qq = jnp.einsum("bnthc,bnthc->bnht", q, q)[..., None]
    pq = jnp.einsum("bnphc,bnthc->bnhtp", p, q)
    d2 = jnp.maximum(pp + qq - 2.0 * pq, 0.0)
    inv = 0.5 * jnp.exp(-2.0 * log_sigma.astype(jnp.float32))  # 1 / (2 sigma^2)
    return -d2 * inv[None, :, :, None, None]


# ----------------------------------------------------------------------------- helpers
def _launch_bound() -> bool:
    """Whether the backend pays per kernel launched (GPU, TPU): then Graft.bank_kv runs one matmul."""
    return jax.default_backend() != "cpu"


def _fused_bank_kv(
    cas: list[list[CrossAttention]], x: Float[Array, "b v p d"], cfg: GraftConfig, one_matmul: bool
) -> tuple[Float[Array, "b m v h k p"], Float[Array, "b m v h k p"]]:
    """(K, V) of M blocks at once; cas[i] = block i's cross-attentions whose views, concatenated, are the
    bank's v views (primary, then the auxiliary stack). Per block and view: N(B) (LayerNorm, float32
    statistics; of the token-centred bank for the keys with center_keys), W_K, W_V (+ biases in paper
    mode), the key head norm nu. The statistics are per token, so shared by the blocks and computed once;
    N's scale and bias, W_K, W_V and nu's scale are block i's. N(0) = 0, so zero banks give K = V = 0
    in strict mode. one_matmul: W_K and W_V of every block and view in one batched matmul over their
    weights concatenated (one copy of them); else one matmul per cross-attention module and K or V, on
    the stored weights."""

    def stacked(*names: str) -> Array | None:
        """[(len(names)) m v ...] of every block's and view's parameters named, ONE concatenate of the
        whole arrays (one copy of the weights; a stack of stacks, or slices, copy them again); None for
        an absent (bias-free) one."""
        if getattr(cas[0][0], names[0]) is None:
            return None
        y = jnp.concatenate([getattr(ca, n)[...] for n in names for row in cas for ca in row], axis=0)
        return y.reshape(*((len(names),) if len(names) > 1 else ()), len(cas), -1, *y.shape[1:])

    dt, heads = x.dtype, cfg.num_heads
    scale, bias = stacked("kv_ln_scale"), stacked("kv_ln_bias")
    x_vals = _layer_norm_blocks(x, scale, bias, dt)  # [b m v p d]
    x_keys = _layer_norm_blocks(_center_tokens(x), scale, bias, dt) if cfg.center_keys else x_vals
    if not one_matmul:
        def per_module(x_in: Array, name: str) -> Array:  # [b m v p d]: module by module, view ranges
            rows = []
            for i, row in enumerate(cas):
                starts = np.cumsum([0] + [ca.w_k.shape[0] for ca in row])
                rows.append(jnp.concatenate([
                    jnp.einsum("bnpd,nde->bnpe", x_in[:, i, s0:s1], getattr(ca, name)[...].astype(dt))
                    for ca, s0, s1 in zip(row, starts[:-1], starts[1:], strict=True)], axis=1))
            return jnp.stack(rows, axis=1)

        k, v = per_module(x_keys, "w_k"), per_module(x_vals, "w_v")
    else:
        w = stacked("w_k", "w_v").astype(dt)  # [2 m v d d]: W_K, W_V
        if cfg.center_keys:  # keys and values read different inputs: batched over (k|v, block, view)
            y = jnp.einsum("sbmvpd,smvde->sbmvpe", jnp.stack([x_keys, x_vals]), w)
        else:  # one input for both: batched over (block, view), W_K and W_V its two outputs
            y = jnp.einsum("bmvpd,smvde->sbmvpe", x_vals, w)
        k, v = y[0], y[1]
    b_kv = stacked("b_k", "b_v")  # [2 m v d]
    if b_kv is not None:
        b_kv = b_kv.astype(dt)[:, None, :, :, None, :]
        k, v = k + b_kv[0], v + b_kv[1]
    k, v = _split_heads(k, heads), _split_heads(v, heads)
    if cfg.qk_norm:  # _rms_heads with a per-(block, view) scale [m v k]
        k = _rms(k).astype(dt) * stacked("k_head_scale").astype(dt)[None, :, :, None, None, :]
    return k.transpose(0, 1, 2, 4, 5, 3), v.transpose(0, 1, 2, 4, 5, 3)  # [b m v h k p] (BankKV)


def _layer_norm_blocks(x: Array, scale: Array, bias: Array | None, dt) -> Array:
    """_layer_norm of x [b v p d] under every block's scale (and bias) [m v d] at once: [b m v p d]."""
    y = _normalized(x, dt)[:, None] * scale.astype(dt)[None, :, :, None, :]
    if bias is not None:
        y = y + bias.astype(dt)[None, :, :, None, :]
    return y


_MASKED_LOGIT = -1e30  # exp(-1e30 - max) is exactly 0 in float32


def _views(geo: BankGeometry | None, lo: int, hi: int | None) -> BankGeometry | None:
    """geo of views lo:hi (the primary view, or the auxiliary ones), or None."""
    return None if geo is None else BankGeometry(points=geo.points[:, lo:hi], valid=geo.valid[:, lo:hi])


def _center_tokens(x: Array) -> Array:
    """x [b n p d] minus its mean over the p tokens (float32 mean); 0 stays 0."""
    return x - jnp.mean(x.astype(jnp.float32), axis=-2, keepdims=True).astype(x.dtype)


def _opt(p):
    return None if p is None else p[...]


def _linear(x: Array, w: Array, b: Array | None, dt) -> Array:
    y = jnp.einsum("bn...d,nde->bn...e", x, w.astype(dt))
    if b is not None:
        y = y + b.astype(dt)[None, :, None, :]
    return y


def _layer_norm(x: Array, scale: Array, bias: Array | None, dt) -> Array:
    """LayerNorm over the last axis, per-view scale [n, d], float32 statistics; LN(0) = 0 without bias."""
    y = _normalized(x, dt) * scale.astype(dt)[None, :, None, :]
    if bias is not None:
        y = y + bias.astype(dt)[None, :, None, :]
    return y


def _normalized(x: Array, dt) -> Array:
    """(x - mean) / std over the last axis, float32 statistics, in dt: LayerNorm before its scale."""
    x32 = x.astype(jnp.float32)
    mu = jnp.mean(x32, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x32 - mu), axis=-1, keepdims=True)
    return ((x32 - mu) * jax.lax.rsqrt(var + _LN_EPS)).astype(dt)


def _rms(x: Array) -> Array:
    """x / rms(x) over the last axis, float32 (nu before its scale); 0 stays 0."""
    x32 = x.astype(jnp.float32)
    return x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + _RMS_EPS)


def _rms_heads(x: Array, scale: Array) -> Array:
    """Per-head RMS norm (nu) of [b, n, s, h, k] with a per-view scale [n, k] shared over heads; nu(0) = 0."""
    return _rms(x).astype(x.dtype) * scale.astype(x.dtype)[None, :, None, None, :]


def _split_heads(x: Array, heads: int) -> Array:
    return x.reshape(*x.shape[:-1], heads, x.shape[-1] // heads)
