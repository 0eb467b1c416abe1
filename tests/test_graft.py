"""graft_jax.graft: Proposition 1 (property test), a float64 NumPy reference of Eqs. crossattn and
primary/aux/merge, whole-graft dropout, the cached K/V path, jit + vmap + grad, and bad inputs."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import given, settings
from hypothesis import strategies as st

from graft_jax.bank import BankGeometry
from graft_jax.config import BankConfig, GraftConfig, config_from_dict, config_to_dict
from graft_jax.geometry import FrameParams
from graft_jax.graft import Graft, draw_kappa, geometric_bias, target_attention_loss, zero_banks
from graft_jax.invariant import check_invariant, random_graft


def small_cfg(n=3, e=2, d=16, heads=2, m=2, host=None, mode="strict") -> GraftConfig:
    bank = BankConfig(width=d, tap_channels=(8,), grid_hw=(2, 3), num_views=n, num_anchors=e)
    return GraftConfig(bank=bank, num_blocks=m, host_width=host or d, num_heads=heads, mode=mode)


def _inputs(cfg, seed, b=2, t=3, dtype=jnp.float32):
    """Random states and banks from NumPy (no PRNG kernels to compile)."""
    rng = np.random.default_rng(seed)
    H = rng.standard_normal((b, t, cfg.host_width), np.float32)
    banks = rng.standard_normal((b, cfg.num_views, cfg.bank.num_tokens, cfg.width), np.float32)
    return jnp.asarray(H.astype(np.dtype(dtype))), jnp.asarray(banks.astype(np.dtype(dtype)))


@functools.lru_cache
def graft_for(cfg: GraftConfig, seed: int = 0) -> Graft:
    """Every parameter random (invariant.random_graft); cached per config. Do not mutate."""
    return random_graft(cfg, seed)


@functools.partial(jax.jit, static_argnums=(0, 4))
def _deltas(graphdef, state, H, banks, cached=True):
    """Delta of every grafted block, through the cached K/V (default) or the uncached path."""
    g = nnx.merge(graphdef, state)
    if not cached:
        return jnp.stack([g.delta_from_banks(i, H, banks) for i in range(g.cfg.num_blocks)])
    kv = g.bank_kv(banks)
    return jnp.stack([g.delta(i, H, kv) for i in range(g.cfg.num_blocks)])


def deltas(g: Graft, H, banks, cached=True) -> np.ndarray:
    return np.asarray(_deltas(*nnx.split(g), H, banks, cached))


def _prop1_outputs(cfg, dtype, seed):
    """Random weights (every parameter); one compiled call: deltas for zero and random banks, VJP wrt H."""
    graphdef, state = nnx.split(random_graft(cfg, seed, dtype=dtype))
    H, banks = _inputs(cfg, seed + 1, dtype=dtype)
    cot = jnp.asarray(
        np.random.default_rng(seed + 2).standard_normal((cfg.num_blocks, *H.shape)).astype(dtype)
    )

    @jax.jit
    def run(state, H, banks, cot):
        g = nnx.merge(graphdef, state)

        def deltas(H, b):
            kv = g.bank_kv(b)
            return jnp.stack([g.delta(i, H, kv) for i in range(cfg.num_blocks)])

        dz, vjp = jax.vjp(lambda h: deltas(h, jnp.zeros_like(banks)), H)
        return dz, deltas(H, banks), vjp(cot)[0]

    return [np.asarray(x.astype(jnp.float32)) for x in run(state, H, banks, cot)]


@pytest.mark.slow
@settings(max_examples=10, deadline=None)
@given(
    n=st.sampled_from([1, 2, 3, 4]),
    e=st.sampled_from([1, 2]),
    d=st.sampled_from([8, 16]),
    heads=st.sampled_from([1, 2, 4]),
    m=st.sampled_from([1, 2]),
    dtype=st.sampled_from(["float32", "bfloat16"]),
    seed=st.integers(0, 1000),
)
def test_proposition1_strict_random_weights(n, e, d, heads, m, dtype, seed):
    """Prop. 1: zero banks -> Delta bitwise +0 and dDelta/dH == 0 exactly; nonzero banks -> Delta != 0."""
    cfg = small_cfg(n=n, e=e, d=d, heads=heads, m=m)
    dz, dn, grad_h = _prop1_outputs(cfg, jnp.dtype(dtype), seed)
    assert np.all(dz.view(np.uint32) == 0), "zero banks must give Delta == +0.0 bitwise"
    assert np.all(grad_h.view(np.uint32) == 0), "no bank-independent path from H to Delta"
    norms = np.sqrt((dn.astype(np.float64) ** 2).sum(axis=(2, 3)))  # [M, b]
    assert norms.min() > 0.0


def test_paper_mode_nonzero_biases_break_the_invariant():
    """Paper mode: trained (here random) biases emit a bank-independent constant: Delta != 0 at zero banks.

    (At initialisation those biases are zero and the invariant holds: tests/test_invariant.py.)"""
    cfg = small_cfg(mode="paper")
    H, _ = _inputs(cfg, 2)
    d = deltas(graft_for(cfg), H, zero_banks(cfg, 2))
    assert np.abs(d).max() > 1e-3


def test_kappa_one_draw_per_sample_shared_and_unscaled():
    kappa = np.asarray(draw_kappa(jax.random.key(0), 10_000, 0.1))
    assert set(np.unique(kappa)) <= {0.0, 1.0}  # no 1/(1-p) rescale
    se = np.sqrt(0.9 * 0.1 / 10_000)
    assert abs(kappa.mean() - 0.9) < 3 * se
    # one draw shared by every grafted block: a dropped sample is untouched by all M blocks, a kept one gets
    # exactly H + Delta_1 then + Delta_2 (the host update of docs/architecture.md)
    cfg = small_cfg(m=2)
    graphdef, state = nnx.split(graft_for(cfg))
    H, banks = _inputs(cfg, 3, b=8)
    kap = draw_kappa(jax.random.key(7), 8, 0.5)
    assert 0 < float(kap.sum()) < 8

    @jax.jit
    def host(state, H, banks, kap):
        g = nnx.merge(graphdef, state)
        kv = g.bank_kv(banks)
        h_drop, h_full = H, H
        for i in range(cfg.num_blocks):
            h_drop = h_drop + kap[:, None, None] * g.delta(i, h_drop, kv)
            h_full = h_full + g.delta(i, h_full, kv)
        return h_drop, h_full

    h_drop, h_full = map(np.asarray, host(state, H, banks, kap))
    keep = np.asarray(kap) == 1.0
    assert np.abs(h_full - np.asarray(H)).max() > 1e-4
    np.testing.assert_array_equal(h_drop[~keep], np.asarray(H)[~keep])
    np.testing.assert_array_equal(h_drop[keep], h_full[keep])


# ----------------------------------------------------------------------------- float64 NumPy reference
def _ref_ln(x, s, b, eps=1e-6):
    mu = x.mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(((x - mu) ** 2).mean(-1, keepdims=True) + eps) * s + b


def _ref_ca(p, j, q_in, bank, cfg, probs=None, weights=False, geo=None):
    """Eq. crossattn for view j of a stacked CrossAttention parameter dict p (float64); probs [b p]: fixed
    attention weights instead of the softmax (the oracle's); weights: the attention weights [b h t p];
    geo (points [b p e 3], valid [b p]): the geometric bias, invalid cells out of the softmax."""
    hd = cfg.width // cfg.num_heads
    g = lambda name: p[name][j] if name in p else 0.0  # noqa: E731 -- absent bias == 0

    def heads(x):
        return x.reshape(*x.shape[:-1], cfg.num_heads, hd)

    def rms(x, s):
        return x / np.sqrt((x**2).mean(-1, keepdims=True) + 1e-6) * s

    q = rms(heads(_ref_ln(q_in, g("q_ln_scale"), g("q_ln_bias")) @ g("w_q")), g("q_head_scale"))
    kb = _ref_ln(bank, g("kv_ln_scale"), g("kv_ln_bias"))
    kk = _ref_ln(bank - bank.mean(-2, keepdims=True), g("kv_ln_scale"), g("kv_ln_bias")) if cfg.center_keys \
        else kb  # keys of the bank centred over its cells
    k = rms(heads(kk @ g("w_k") + g("b_k")), g("k_head_scale"))
    v = heads(kb @ g("w_v") + g("b_v"))
    scale = 1.0 / hd if cfg.logit_scale == "cosine" else hd**-0.5  # cos(q, k), or sqrt(hd) x cos
    raw_gain = np.exp(g("logit_gain")) if cfg.logit_gain_param == "log" else g("logit_gain")
    gain = np.minimum(raw_gain, cfg.logit_gain_max)[None, :, None, None]
    logits = np.einsum("bthk,bphk->bhtp", q, k) * scale * gain
    if geo is not None:
        points, valid = geo
        qp = (_ref_ln(q_in, g("q_ln_scale"), g("q_ln_bias")) @ g("geo_query")).reshape(
            *q_in.shape[:-1], cfg.num_heads, 3)  # [b t h 3]
        ph = points[:, :, [h % cfg.bank.num_anchors for h in range(cfg.num_heads)]]  # [b p h 3]
        d2 = ((ph[:, None] - qp[:, :, None]) ** 2).sum(-1).transpose(0, 3, 1, 2)  # [b h t p]
        logits = logits - d2 / (2 * np.exp(2 * g("geo_log_sigma")))[None, :, None, None]
        none = ~valid.any(-1)  # a view without a valid cell: uniform (the graft's finite floor)
        logits = np.where(valid[:, None, None, :], logits, -np.inf)
        logits = np.where(none[:, None, None, None], 0.0, logits)
    w = np.exp(logits - logits.max(-1, keepdims=True))
    w /= w.sum(-1, keepdims=True)
    if probs is not None:
        w = np.broadcast_to(probs[:, None, None, :], w.shape)
    if weights:
        return w
    out = np.einsum("bhtp,bphk->bthk", w, v).reshape(*q_in.shape[:-1], cfg.width)
    return out @ g("w_o") + g("b_o")


def _ref_delta(p, H, B, cfg, primary_probs=None, geo=None):
    """Eqs. primary-injection, aux-attention, multi-view-injection; Delta = Htilde - H (float64); geo
    (points [b v p e 3], valid [b v p]): the geometric bias of every view."""
    view = (lambda v: None) if geo is None else (lambda v: (geo[0][:, v], geo[1][:, v]))  # noqa: E731
    x = H @ p["bridge_down"] if "bridge_down" in p else H
    hbar = x + cfg.residual_scale * _ref_ca(p["primary"], 0, x, B[:, 0], cfg, primary_probs, geo=view(0))
    htilde = hbar
    if cfg.num_views > 1:
        a = [_ref_ca(p["aux"], j, hbar @ p["proj"][j], B[:, 1 + j], cfg, geo=view(1 + j))
             for j in range(cfg.num_views - 1)]
        htilde = hbar + cfg.residual_scale * np.concatenate(a, -1) @ p["w_merge"]
    delta = htilde - x
    return delta @ p["bridge_up"] if "bridge_up" in p else delta


def _ref_view_attention(p, H, B, cfg, primary_probs=None, aux_query="hbar"):
    """[b v h t p] weights of every view (float64): the primary's on x, each auxiliary view's on P_v Hbar
    (aux_query "x": on P_v x instead, the query delta does not use)."""
    x = H @ p["bridge_down"] if "bridge_down" in p else H
    hbar = x + cfg.residual_scale * _ref_ca(p["primary"], 0, x, B[:, 0], cfg, primary_probs)
    q = hbar if aux_query == "hbar" else x
    w = [_ref_ca(p["primary"], 0, x, B[:, 0], cfg, primary_probs, weights=True)]
    w += [_ref_ca(p["aux"], j, q @ p["proj"][j], B[:, 1 + j], cfg, weights=True)
          for j in range(cfg.num_views - 1)]
    return np.stack(w, 1)


def _graft_with_oracle_probs(cfg, seed: int):
    """A random graft, its inputs, oracle primary weights (Dirichlet rows) and its split (graphdef, state)."""
    g = random_graft(cfg, seed, std=0.2)
    H, banks = _inputs(cfg, seed + 1)
    probs = np.random.default_rng(seed + 2).dirichlet(np.ones(cfg.bank.num_tokens), size=H.shape[0])
    return (g, H, banks, probs, *nnx.split(g))


@pytest.mark.parametrize("mode,host,oracle", [("strict", None, False), ("paper", 24, True)])
def test_view_attention_matches_float64_reference(mode, host, oracle):
    """Graft.view_attention: float32 [b v h t p], rows summing to 1; slice 0 is primary_attention, slices
    1.. the auxiliary views' softmax on their queries P_v Hbar, Hbar = x + rho CA_1 (with the oracle's
    primary weights when BankKV.primary_probs is set), as the float64 reference of delta computes them."""
    cfg = dataclasses.replace(small_cfg(n=3, d=16, heads=2, m=2, host=host, mode=mode), residual_scale=0.7)
    g, H, banks, probs, graphdef, state = _graft_with_oracle_probs(cfg, 8)

    @jax.jit
    def run(state, H, banks, probs):
        m = nnx.merge(graphdef, state)
        kv = m.bank_kv(banks)
        kv = kv.replace(primary_probs=probs) if oracle else kv
        return (jnp.stack([m.view_attention(i, H, kv) for i in range(2)]),
                jnp.stack([m.primary_attention(i, H, kv) for i in range(2)]))

    att, prim = run(state, H, banks, jnp.asarray(probs, jnp.float32))
    assert att.dtype == jnp.float32 and att.shape == (2, 2, 3, 2, 3, cfg.bank.num_tokens)  # [M b v h t p]
    att, prim = np.asarray(att), np.asarray(prim)
    np.testing.assert_allclose(att.sum(-1), 1.0, rtol=1e-6)
    np.testing.assert_array_equal(att[:, :, 0], prim)
    to64 = lambda t: jax.tree.map(lambda a: np.asarray(a, np.float64), t)  # noqa: E731
    H64, B64 = np.asarray(H, np.float64), np.asarray(banks, np.float64)
    for i in range(2):
        p = to64(nnx.state(g.blocks[i], nnx.Param).to_pure_dict())
        want = _ref_view_attention(p, H64, B64, cfg, probs if oracle else None)
        on_x = _ref_view_attention(p, H64, B64, cfg, probs if oracle else None, aux_query="x")
        assert np.abs(want - on_x)[:, 1:].max() > 1e-3  # the aux query P_v Hbar, not P_v x, is what is tested
        np.testing.assert_allclose(att[i], want, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize(
    "mode,host,logit_scale",
    [("strict", None, "cosine"), ("paper", 24, "cosine"), ("strict", None, "sqrt_head_dim")],
)
def test_block_matches_float64_reference(mode, host, logit_scale):
    cfg = dataclasses.replace(small_cfg(n=3, d=16, heads=2, m=1, host=host, mode=mode), residual_scale=0.7,
                              logit_scale=logit_scale)
    g = random_graft(cfg, 1, std=0.2)  # nonzero biases in paper mode
    g.blocks[0].primary.logit_gain[...] = (
        g.blocks[0].primary.logit_gain[...].at[0, 0].set(10.0)
    )  # clamped at 8
    H, banks = _inputs(cfg, 2)
    got = deltas(g, H, banks)[0]
    to64 = lambda t: jax.tree.map(lambda a: np.asarray(a, np.float64), t)  # noqa: E731
    p = to64(nnx.state(g.blocks[0], nnx.Param).to_pure_dict())
    want = _ref_delta(p, np.asarray(H, np.float64), np.asarray(banks, np.float64), cfg)
    assert np.abs(want).max() > 1e-2  # a real signal, not a trivially small one
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)


def test_log_gain_and_keys_only_centring_match_float64_reference_and_keep_the_invariant():
    """logit_gain_param "log" (g = exp(s), s0 = ln g0, clamped) and center_keys (keys read the tokens
    centred over the cells, values as given): Delta equals the float64 reference, the log gain starts at
    g0 exactly, and zero banks still give Delta == 0 bitwise."""
    cfg = dataclasses.replace(small_cfg(n=3, d=16, heads=2, m=1), logit_gain_param="log",
                              logit_gain_init=10.0, logit_gain_max=100.0, center_keys=True)
    fresh = Graft(cfg, rngs=nnx.Rngs(0))
    np.testing.assert_allclose(np.exp(np.asarray(fresh.blocks[0].primary.logit_gain[...])), 10.0, rtol=1e-6)
    g = random_graft(cfg, 6, std=0.2)
    g.blocks[0].primary.logit_gain[...] = g.blocks[0].primary.logit_gain[...].at[0, 1].set(5.0)  # e^5 > 100
    H, banks = _inputs(cfg, 7)
    banks = banks + 3.0  # a common offset over the cells: what centring the keys removes
    got = deltas(g, H, banks)[0]
    to64 = lambda t: jax.tree.map(lambda a: np.asarray(a, np.float64), t)  # noqa: E731
    p = to64(nnx.state(g.blocks[0], nnx.Param).to_pure_dict())
    want = _ref_delta(p, np.asarray(H, np.float64), np.asarray(banks, np.float64), cfg)
    plain = _ref_delta(p, np.asarray(H, np.float64), np.asarray(banks, np.float64),
                       dataclasses.replace(cfg, center_keys=False))
    assert np.abs(want - plain).max() > 1e-3  # the keys' centring changes Delta
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=1e-5)
    np.testing.assert_array_equal(deltas(g, H, jnp.zeros_like(banks)), 0.0)


def test_oracle_primary_probs_replace_the_softmax_as_a_float64_reference():
    """BankKV.primary_probs (the oracle_attention ablation): the primary view reads the values with the given
    weights, the auxiliary views keep their softmax; zero banks still give Delta == 0 bitwise, and
    primary_attention reports the weights delta used."""
    cfg = dataclasses.replace(small_cfg(n=3, d=16, heads=2, m=2), residual_scale=0.7)
    g, H, banks, probs, graphdef, state = _graft_with_oracle_probs(cfg, 3)

    @jax.jit
    def run(state, H, banks, probs):
        m = nnx.merge(graphdef, state)
        kv = m.bank_kv(banks).replace(primary_probs=probs)
        kv0 = m.bank_kv(jnp.zeros_like(banks)).replace(primary_probs=probs)
        return (jnp.stack([m.delta(i, H, kv) for i in range(2)]), jnp.stack([m.delta(i, H, kv0) for i in
                range(2)]), m.primary_attention(1, H, kv))

    got, off, att = (np.asarray(x) for x in run(state, H, banks, jnp.asarray(probs, jnp.float32)))
    to64 = lambda t: jax.tree.map(lambda a: np.asarray(a, np.float64), t)  # noqa: E731
    for i in range(2):
        p = to64(nnx.state(g.blocks[i], nnx.Param).to_pure_dict())
        want = _ref_delta(p, np.asarray(H, np.float64), np.asarray(banks, np.float64), cfg, probs)
        free = _ref_delta(p, np.asarray(H, np.float64), np.asarray(banks, np.float64), cfg)
        assert np.abs(want - free).max() > 1e-3  # the fixed weights change Delta
        np.testing.assert_allclose(got[i], want, atol=1e-5, rtol=1e-5)
    np.testing.assert_array_equal(off, np.zeros_like(off))
    np.testing.assert_allclose(att, np.broadcast_to(probs[:, None, None, :], att.shape), rtol=1e-6)


# ----------------------------------------------------------------------------- the geometric logit bias
def test_geometric_bias_is_minus_the_squared_distance_over_two_sigma_squared():
    """graft.geometric_bias against -||p - q||^2 / (2 sigma^2) in float64: a hand-computed case
    (p = (0.3, 0, 0), q = (0, 0.4, 0), sigma = 0.5: -0.25 / 0.5 = -0.5), then random metric points."""
    one = geometric_bias(jnp.asarray([0.3, 0.0, 0.0]).reshape(1, 1, 1, 1, 3),
                         jnp.asarray([0.0, 0.4, 0.0]).reshape(1, 1, 1, 1, 3), jnp.log(jnp.full((1, 1), 0.5)))
    np.testing.assert_allclose(np.asarray(one).ravel(), [-0.5], rtol=1e-6)
    rng = np.random.default_rng(0)
    p = rng.normal(0.0, 0.4, (2, 3, 7, 4, 3))  # [b n p h 3], metres
    q = rng.normal(0.0, 0.4, (2, 3, 5, 4, 3))  # [b n t h 3]
    log_sigma = np.log(rng.uniform(0.1, 0.6, (3, 4)))
    got = np.asarray(geometric_bias(*(jnp.asarray(a, jnp.float32) for a in (p, q, log_sigma))))
    d2 = ((p[:, :, None, :] - q[:, :, :, None]) ** 2).sum(-1).transpose(0, 1, 4, 2, 3)  # [b n h t p]
    want = -d2 / (2 * np.exp(log_sigma) ** 2)[None, :, :, None, None]
    assert got.dtype == np.float32 and got.shape == (2, 3, 4, 5, 7) and np.abs(want).max() > 10
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=2e-5)


def _geometry(cfg, seed, b=2, std=0.3):
    """Random cell points about the hands (metres) and a mask with invalid cells: a fifth of them, and
    every cell of sample 1's last view."""
    rng = np.random.default_rng(seed)
    points = rng.normal(0.0, std, (b, cfg.num_views, cfg.bank.num_tokens, cfg.bank.num_anchors, 3))
    valid = rng.random((b, cfg.num_views, cfg.bank.num_tokens)) > 0.2
    valid[1, -1] = False
    points = np.where(valid[..., None, None], points, 0.0)  # as bank_geometry leaves invalid cells
    return BankGeometry(points=jnp.asarray(points, jnp.float32), valid=jnp.asarray(valid)), points, valid


def test_geometric_bias_block_matches_float64_reference_masks_invalid_cells_and_keeps_the_invariant():
    """GraftConfig.geometric_bias on random weights (the query map W_geo and log sigma too): every view's
    weights and Delta equal the float64 reference (logits - ||p_j - q_h||^2 / 2 sigma_h^2, head h on anchor
    h mod E), invalid cells get exactly 0 mass, a view with no valid cell is uniform and finite; zero banks
    give Delta == 0 bitwise for any geometry, and the strict invariant check passes."""
    cfg = dataclasses.replace(small_cfg(n=3, e=2, d=16, heads=4, m=2), geometric_bias=True,
                              residual_scale=0.7)
    g = random_graft(cfg, 4, std=0.3)
    H, banks = _inputs(cfg, 5)
    geo, points, valid = _geometry(cfg, 6)
    graphdef, state = nnx.split(g)

    @jax.jit
    def run(state, H, banks, geo):
        m = nnx.merge(graphdef, state)
        kv, kv0 = m.bank_kv(banks, geo), m.bank_kv(jnp.zeros_like(banks), geo)
        return (jnp.stack([m.delta(i, H, kv) for i in range(2)]), jnp.stack([m.delta(i, H, kv0) for i in
                range(2)]), jnp.stack([m.view_attention(i, H, kv) for i in range(2)]))

    got, zero, att = (np.asarray(x) for x in run(state, H, banks, geo))
    to64 = lambda t: jax.tree.map(lambda a: np.asarray(a, np.float64), t)  # noqa: E731
    H64, B64 = np.asarray(H, np.float64), np.asarray(banks, np.float64)
    for i in range(2):
        p = to64(nnx.state(g.blocks[i], nnx.Param).to_pure_dict())
        want = _ref_delta(p, H64, B64, cfg, geo=(points, valid))
        plain = _ref_delta(p, H64, B64, dataclasses.replace(cfg, geometric_bias=False))
        assert np.abs(want - plain).max() > 1e-2  # the bias changes Delta
        np.testing.assert_allclose(got[i], want, atol=1e-5, rtol=1e-5)
        x = H64  # no bridges
        w0 = _ref_ca(p["primary"], 0, x, B64[:, 0], cfg, weights=True, geo=(points[:, 0], valid[:, 0]))
        np.testing.assert_allclose(att[i, :, 0], w0, atol=1e-6, rtol=1e-5)
    some = valid.copy()
    some[1, -1] = True  # the view with no valid cell is checked below
    mask = np.broadcast_to(~some[None, :, :, None, None, :], att.shape)  # [M b v h t p]
    assert mask.sum() > 0 and np.all(att[mask] == 0.0) and np.all(np.isfinite(att))
    np.testing.assert_allclose(att[:, 1, -1], 1.0 / cfg.bank.num_tokens, rtol=1e-6)  # no valid cell: uniform
    np.testing.assert_allclose(att.sum(-1), 1.0, rtol=1e-6)
    assert np.all(zero.view(np.uint32) == 0)

    def loss(state):  # masked cells and the all-invalid view leave no NaN in any gradient
        m = nnx.merge(graphdef, state)
        kv = m.bank_kv(banks, geo)
        return sum(jnp.sum(jnp.square(m.delta(i, H, kv))) for i in range(2))

    grads = jax.jit(jax.grad(loss))(state)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(grads))
    w_geo = np.asarray(grads["blocks"][0]["primary"]["geo_query"][...])
    assert np.abs(w_geo).max() > 0  # the query point learns
    report = check_invariant(g, cfg, 0)
    assert report.passed and report.drift == 0.0 and all(b.bitwise_zero for b in report.blocks)


def test_geometric_bias_at_init_pulls_each_head_toward_its_hand():
    """A fresh graft with the bias (W_geo = 0, sigma = geometric_sigma_init): the same parameters as the
    graft without it plus the bias's own (W_geo zero, log sigma = ln 0.1), and its weights are the plain
    graft's reweighted toward the frame origin, w_on ∝ w_off exp(-||p_j||^2 / (2 0.1^2)), p_j relative
    to head h's anchor h mod E."""
    cfg_off = small_cfg(n=2, e=2, d=16, heads=2, m=1)
    cfg = dataclasses.replace(cfg_off, geometric_bias=True)
    on, off = Graft(cfg, rngs=nnx.Rngs(3)), Graft(cfg_off, rngs=nnx.Rngs(3))
    s_on, s_off = (nnx.state(x, nnx.Param).flat_state() for x in (on, off))
    keys_on, keys_off = {k for k, _ in s_on}, {k for k, _ in s_off}
    extra = keys_on - keys_off  # primary and aux CrossAttention of the one block: 2 each
    assert keys_off <= keys_on and len(extra) == 4
    assert {k[-1] for k in extra} == {"geo_query", "geo_log_sigma"}
    off_state = dict(s_off)
    for k, v in s_on:
        if k in off_state:
            np.testing.assert_array_equal(np.asarray(v[...]), np.asarray(off_state[k][...]))
        elif k[-1] == "geo_query":
            assert np.all(np.asarray(v[...]) == 0.0)
        else:
            np.testing.assert_allclose(np.asarray(v[...]), np.log(0.1), rtol=1e-7)
    H, banks = _inputs(cfg, 4)
    geo, points, valid = _geometry(cfg, 5, std=0.1)
    geo = BankGeometry(points=geo.points, valid=jnp.ones_like(geo.valid))  # every cell valid
    w_on = np.asarray(on.primary_attention(0, H, on.bank_kv(banks, geo)), np.float64)  # [b h t p]
    w_off = np.asarray(off.primary_attention(0, H, off.bank_kv(banks)), np.float64)
    pts = np.asarray(geo.points, np.float64)[:, 0]  # [b p e 3], the primary view
    d2 = (pts[:, :, [0, 1]] ** 2).sum(-1).transpose(0, 2, 1)[:, :, None, :]  # [b h 1 p]: head h, anchor h
    want = w_off * np.exp(-d2 / (2 * 0.1**2))
    want /= want.sum(-1, keepdims=True)
    assert np.abs(want - w_off).max() > 1e-2  # the bias moves the weights at init
    np.testing.assert_allclose(w_on, want, rtol=2e-4, atol=1e-7)


def test_geometric_bias_off_is_todays_graft_and_bad_settings_are_named():
    """Switch off (the default, and a config dict written before the switch existed): no extra parameter,
    BankKV without geometry, and Delta bitwise the same with geometry handed to bank_kv or not. On: a graft
    without anchors, a sigma <= 0 and K/V without geometry are ValueErrors naming the field."""
    cfg = small_cfg(n=3, m=2)
    old = config_to_dict(cfg)
    for name in ("geometric_bias", "geometric_sigma_init"):
        del old[name]
    assert config_from_dict(GraftConfig, old) == cfg and not cfg.geometric_bias
    g = graft_for(cfg)
    names = {k[-1] for k, _ in nnx.state(g, nnx.Param).flat_state()}
    assert not names & {"geo_query", "geo_log_sigma"}
    H, banks = _inputs(cfg, 2)
    geo = _geometry(cfg, 3)[0]
    kv = g.bank_kv(banks, geo)
    assert kv.geometry is None
    np.testing.assert_array_equal(np.asarray(g.delta(1, H, kv)), np.asarray(g.delta(1, H, g.bank_kv(banks))))
    with pytest.raises(ValueError, match="^geometric_bias"):
        dataclasses.replace(small_cfg(e=0), geometric_bias=True)
    with pytest.raises(ValueError, match="^geometric_sigma_init"):
        dataclasses.replace(cfg, geometric_bias=True, geometric_sigma_init=0.0)
    with pytest.raises(ValueError, match="^geometric_bias"):
        dataclasses.replace(cfg, geometric_bias=1)
    on = random_graft(dataclasses.replace(cfg, geometric_bias=True), 1)
    with pytest.raises(ValueError, match="^geometry:"):
        on.bank_kv(banks)
    with pytest.raises(ValueError, match="^geometry.points"):
        on.bank_kv(banks, BankGeometry(points=geo.points[:1], valid=geo.valid[:1]))


def test_cached_kv_equals_uncached():
    cfg = small_cfg(n=3, m=2)
    g = graft_for(cfg)
    H, banks = _inputs(cfg, 2)
    kv = jax.jit(lambda s, b: nnx.merge(nnx.graphdef(g), s).bank_kv(b))(nnx.state(g), banks)
    assert kv.k[1].shape == (2, 3, 2, 8, 6) and kv.v[1].shape == (2, 3, 2, 8, 6)  # [b v h k p]
    cached, uncached = deltas(g, H, banks), deltas(g, H, banks, cached=False)
    assert np.abs(cached).max() > 1e-3
    # Not bitwise: Graft.bank_kv runs every block's K/V as one matmul batched over the M blocks, the
    # uncached path one block's; XLA's CPU dot sums those in another order (~1 ulp; eager vs jit differ
    # as much). Both go through one function, _fused_bank_kv.
    np.testing.assert_allclose(cached, uncached, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("one_matmul", [True, False])
@pytest.mark.parametrize("mode,center_keys,qk_norm", [("strict", False, True), ("paper", True, True),
                                                      ("paper", False, False)])
def test_fused_bank_kv_matches_float64_reference_per_block_in_one_matmul(mode, center_keys, qk_norm,
                                                                         one_matmul):
    """Graft.bank_kv (every block's K/V at once): each block's and view's K = nu(W_K N(B) [+ b_K]) and
    V = W_V N(B) [+ b_V] of the float64 reference, its own parameters (M = 3: the stacking order is
    tested), on both paths: one_matmul (the GPU's: weights concatenated inside jit) in ONE dot op of the
    compiled HLO, else (the CPU's) 4 per block; strict zero banks: K = V = 0 bitwise."""
    from benchmarks.perf.graft_ops import count_ops

    cfg = dataclasses.replace(small_cfg(n=3, d=16, heads=2, m=3, mode=mode), center_keys=center_keys,
                              qk_norm=qk_norm)
    g = random_graft(cfg, 4, std=0.2)  # nonzero biases in paper mode
    _, banks = _inputs(cfg, 5)
    fn = jax.jit(lambda s, b: nnx.merge(nnx.graphdef(g), s).bank_kv(b, one_matmul=one_matmul))
    kv = fn(nnx.state(g), banks)
    hd = cfg.width // cfg.num_heads
    B = np.asarray(banks, np.float64)
    to64 = lambda t: jax.tree.map(lambda a: np.asarray(a, np.float64), t)  # noqa: E731
    for i in range(cfg.num_blocks):
        p = to64(nnx.state(g.blocks[i], nnx.Param).to_pure_dict())
        for view in range(cfg.num_views):
            ca, j = (p["primary"], 0) if view == 0 else (p["aux"], view - 1)
            par = lambda name: ca[name][j] if name in ca else 0.0  # noqa: B023, E731 -- absent bias == 0
            bank = B[:, view]
            kin = bank - bank.mean(-2, keepdims=True) if center_keys else bank
            ln_scale, ln_bias = par("kv_ln_scale"), par("kv_ln_bias")
            k = (_ref_ln(kin, ln_scale, ln_bias) @ par("w_k") + par("b_k")).reshape(2, -1, 2, hd)
            if qk_norm:
                k = k / np.sqrt((k**2).mean(-1, keepdims=True) + 1e-6) * par("k_head_scale")
            v = (_ref_ln(bank, ln_scale, ln_bias) @ par("w_v") + par("b_v")).reshape(2, -1, 2, hd)
            # BankKV's [b h k p]: each head's [head_dim, p] matrix
            np.testing.assert_allclose(np.asarray(kv.k[i][:, view]), k.transpose(0, 2, 3, 1), rtol=1e-5,
                                       atol=1e-5)
            np.testing.assert_allclose(np.asarray(kv.v[i][:, view]), v.transpose(0, 2, 3, 1), rtol=1e-5,
                                       atol=1e-5)
    hlo = fn.lower(nnx.state(g), banks).compile().as_text()
    assert count_ops(hlo)["dots"] == (1 if one_matmul else 4 * cfg.num_blocks)
    if mode == "strict":
        zero = fn(nnx.state(g), jnp.zeros_like(banks))
        assert all(np.all(np.asarray(x).view(np.uint32) == 0) for x in zero.k + zero.v)


def test_jit_vmap_grad_through_bank_and_graft():
    """End to end (taps + geometry -> banks -> K/V -> Delta): graft and bank parameters get gradients; the
    frozen taps, behind stop_gradient as the host calls them, get exactly zero."""
    cfg = small_cfg(n=3, m=2)
    graphdef, params = nnx.split(graft_for(cfg), nnx.Param)
    rng = np.random.default_rng(5)
    o, b, n, p = 2, 2, cfg.num_views, cfg.bank.num_tokens  # o observations vmapped, batch b each
    taps = (jnp.asarray(rng.standard_normal((o, b, n, p, 8), np.float32)),)
    depth = jnp.asarray(rng.uniform(0.5, 1.5, (o, b, n, *cfg.bank.grid_hw)).astype(np.float32))
    K = jnp.asarray(
        np.broadcast_to(np.array([[80, 0, 47.5], [0, 80, 35.5], [0, 0, 1]], np.float32), (o, b, n, 3, 3))
    )
    T = np.broadcast_to(np.eye(4, dtype=np.float32), (o, b, n, 4, 4)).copy()
    T[..., :3, 3] = rng.uniform(-0.3, 0.3, (o, b, n, 3))
    H = jnp.asarray(rng.standard_normal((o, b, 3, cfg.host_width), np.float32))
    frame = FrameParams(
        centre=jnp.zeros(3),
        scale=jnp.array(0.5),
        hand_centres=jnp.zeros((2, 3)),
        hand_scales=jnp.full((2,), 0.3),
    )

    def loss(params, taps, depth, K, T, H):
        g = nnx.merge(graphdef, params)
        banks = g.bank(tuple(jax.lax.stop_gradient(t) for t in taps), depth, K, T, frame)
        kv = g.bank_kv(banks)
        return sum(jnp.sum(jnp.sin(g.delta(i, H, kv))) for i in range(cfg.num_blocks))

    total = lambda params, *a: jnp.sum(jax.vmap(loss, (None, 0, 0, 0, 0, 0))(params, *a))  # noqa: E731
    g_params, g_taps = jax.jit(jax.grad(total, argnums=(0, 1)))(params, taps, depth, K, jnp.asarray(T), H)
    assert np.all(np.asarray(g_taps[0]) == 0.0)
    mags = {
        jax.tree_util.keystr(k): float(jnp.abs(v).max())
        for k, v in jax.tree_util.tree_leaves_with_path(g_params)
    }
    live = [
        k for k in mags if "blocks" in k or any(n in k for n in ("tap_proj", "fuse", "geo_", "film_", "out_"))
    ]
    assert len(live) >= 50
    dead = [k for k in live if not mags[k] > 0.0]
    assert not dead, f"zero gradient for {dead}"


@pytest.mark.parametrize(
    "case,field",
    [
        ("H wrong width", "H"),
        ("H 2-D", "H"),
        ("H int dtype", "H"),
        ("batch mismatch", "H"),
        ("banks wrong views", "banks"),
        ("banks wrong tokens", "banks"),
        ("banks wrong width", "banks"),
        ("banks int dtype", "banks"),
        ("block index too big", "i"),
        ("block index negative", "i"),
        ("block index float", "i"),
        ("p_drop 1", "p_drop"),
        ("batch 0", "batch"),
        ("heads", "num_heads"),
        ("host narrower", "host_width"),
    ],
)
def test_bad_inputs_raise_value_error_naming_the_field(case, field):
    cfg = small_cfg(n=3, m=2)
    g = graft_for(cfg)
    H, banks = _inputs(cfg, 0)
    kv = jax.jit(lambda s, b: nnx.merge(nnx.graphdef(g), s).bank_kv(b))(nnx.state(g), banks)
    calls = {
        "H wrong width": lambda: g.delta(0, H[..., :-1], kv),
        "H 2-D": lambda: g.delta(0, H[0], kv),
        "H int dtype": lambda: g.delta(0, H.astype(jnp.int32), kv),
        "batch mismatch": lambda: g.delta(0, H[:1], kv),
        "banks wrong views": lambda: g.bank_kv(banks[:, :2]),
        "banks wrong tokens": lambda: g.bank_kv(banks[:, :, :5]),
        "banks wrong width": lambda: g.delta_from_banks(0, H, banks[..., :8]),
        "banks int dtype": lambda: g.bank_kv(banks.astype(jnp.int32)),
        "block index too big": lambda: g.delta(2, H, kv),
        "block index negative": lambda: g.delta(-1, H, kv),
        "block index float": lambda: g.delta(1.0, H, kv),
        "p_drop 1": lambda: draw_kappa(jax.random.key(0), 4, 1.0),
        "batch 0": lambda: zero_banks(cfg, 0),
        "heads": lambda: Graft(dataclasses.replace(cfg, num_heads=3), rngs=nnx.Rngs(0)),
        "host narrower": lambda: Graft(dataclasses.replace(cfg, host_width=8), rngs=nnx.Rngs(0)),
    }
    with pytest.raises(ValueError, match=rf"^{field}\b"):
        calls[case]()


def test_target_attention_loss_closed_forms():
    """-log(mass on the target cells), mean over samples, heads and queries: log(P / n) for uniform
    attention over P cells with n target cells, 0 for all the mass on them or a target spread over every
    cell, and the float64 mean of -log(mass) for random attention."""
    p, n = 432, 9
    target = np.zeros((3, p))
    target[:, 100:100 + n] = 1 / n
    target[2] = 1 / p  # out of view
    uniform = np.full((3, 2, 4, p), 1 / p)
    want = (2 * np.log(p / n) + 0.0) / 3
    np.testing.assert_allclose(float(target_attention_loss(jnp.asarray(uniform), jnp.asarray(target))), want,
                               rtol=1e-6)
    on = np.zeros((3, 2, 4, p))
    on[..., 100] = 1.0
    assert float(target_attention_loss(jnp.asarray(on), jnp.asarray(target))) == 0.0
    a = np.random.default_rng(0).dirichlet(np.ones(p), size=(3, 2, 4))
    ref = -np.log((a * (target > 0)[:, None, None, :]).sum(-1)).mean()
    np.testing.assert_allclose(float(target_attention_loss(jnp.asarray(a, jnp.float32),
                                                           jnp.asarray(target))), ref, rtol=1e-5)
