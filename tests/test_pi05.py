"""hosts/pi05 (issue 3): cached = joint, strict bank-only graft, prefix isolation, adaRMS init, flow
matching learns a bimodal law, eval switches, shapes/dtypes and parameter counts.

Numbers: 1e-5 (f32 cached vs uncached), bitwise (strict invariant, prefix isolation), a float64 NumPy
closed form (velocity at init), openpi's sizes (427,932,672 expert parameters; ~3.35B pi0.5).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from flax import nnx

from graft_jax.config import BankConfig, GraftConfig
from hosts.core.encoders import ImageEncoder
from hosts.pi05 import (
    GRAFT,
    HOST,
    LORA,
    PRESETS,
    Actions,
    GemmaConfig,
    HostConfig,
    ImageEncoderConfig,
    Observation,
    Pi05,
    check_batch,
    create_host,
    embed_prefix,
    flow,
    graft_inputs,
    joint_velocity,
    loss_fn,
    make_banks,
    prefix_cache,
    sample_actions,
    sample_from_prefix,
    tokenize,
)
from hosts.pi05.__main__ import main as count_main
from hosts.pi05.model import count_params

_BASE = PRESETS["pi05_tiny_base"].replace(  # the registry's tiny host on 16 x 16 images (TinyTaps: 4 x 4)
    image=ImageEncoderConfig(8, 16, 1, 32, 2),
    image_hw=(16, 16),
    max_text_tokens=4,
    state_dim=2,
    action_dim=3,
    horizon=4,
)
TINY = _BASE.replace(
    graft=GraftConfig(
        bank=BankConfig(width=32, tap_channels=(8, 8), grid_hw=(4, 4)),
        num_blocks=1,
        host_width=32,
        num_heads=2,
    )
)


class TinyTaps(nnx.Module):
    """A frozen patch-embedding tap model (the Backbone protocol): 4x4 patches -> two taps on a 4x4 grid."""

    tap_layers, tap_channels, grid_hw = (0, 1), (8, 8), (4, 4)

    def __init__(self, seed: int = 0):
        r = np.random.default_rng(seed)
        self.w1 = nnx.Param(jnp.asarray(r.normal(size=(48, 8)) / 7, jnp.float32))
        self.w2 = nnx.Param(jnp.asarray(r.normal(size=(8, 8)) / 3, jnp.float32))

    def taps(self, images):
        *lead, h, w, c = images.shape
        x = images.reshape(*lead, 4, h // 4, 4, w // 4, c)
        x = jnp.moveaxis(x, -4, -3).reshape(*lead, 16, 48)
        t0 = x @ self.w1[...]
        return t0, jnp.tanh(t0) @ self.w2[...]


def _obs(cfg: HostConfig, b: int, seed: int) -> Observation:
    r = np.random.default_rng(seed)
    h, w = cfg.image_hw
    K = np.tile(np.array([[16.0, 0, 8], [0, 16.0, 8], [0, 0, 1]], np.float32), (b, 3, 1, 1))
    T = np.tile(np.eye(4, dtype=np.float32), (b, 3, 1, 1))
    T[..., :3, 3] = r.uniform(-0.3, 0.3, (b, 3, 3))
    tok, tm = tokenize(["place the red cube"] * b, cfg.max_text_tokens)
    return Observation(
        images=jnp.asarray(r.uniform(-1, 1, (b, 3, h, w, 3)), jnp.float32),
        image_masks=jnp.ones((b, 3), bool),
        state=jnp.asarray(r.uniform(-1, 1, (b, cfg.state_dim)), jnp.float32),
        tokens=jnp.asarray(tok),
        token_mask=jnp.asarray(tm),
        depth=jnp.asarray(r.uniform(0.3, 1.5, (b, 3, h, w)), jnp.float32),
        K=jnp.asarray(K),
        T_cam_to_world=jnp.asarray(T),
    )


def _perturb(model, std: float, seed: int):
    """Random weights everywhere (adaRMS and gates included), so no zero init hides a path."""
    r = np.random.default_rng(seed)
    state = nnx.state(model, nnx.Param)
    nnx.update(model, jax.tree.map(lambda x: x + jnp.asarray(std * r.normal(size=x.shape), x.dtype), state))


@pytest.fixture(scope="module")
def grafted():
    model = create_host(TINY, seed=0, backbone=TinyTaps())
    _perturb(model, 0.05, 1)
    return model


@pytest.fixture(scope="module")
def probe(grafted):
    """Everything the graft/caching tests compare, in one jit (one compile on the 2-core CI)."""
    obs = _obs(TINY, 2, 0)
    check_batch(TINY, obs, grafted)
    graphdef, state = nnx.split(grafted)
    r = np.random.default_rng(2)
    x_t = jnp.asarray(r.normal(size=(2, 4, 3)), jnp.float32)
    x_t2 = x_t.at[:, 1].add(1.0)
    t = jnp.asarray([0.3, 0.85], jnp.float32)
    noise = jnp.asarray(r.normal(size=(2, 4, 3)), jnp.float32)

    @jax.jit
    def run(state, obs):
        m = nnx.merge(graphdef, state)
        embs, mask = embed_prefix(m, obs)
        gkv, kappa = graft_inputs(m, obs, "graft", None)
        out = {}
        out["v_joint"], out["p_out"], _ = joint_velocity(m, embs, mask, x_t, t, gkv, kappa)
        _, out["p_out2"], _ = joint_velocity(m, embs, mask, x_t2, t, gkv, kappa)
        kv, _ = prefix_cache(m, embs, mask)
        out["v_cached"], _ = flow.cached_velocity(m, kv, mask, x_t, t, gkv, kappa)
        for mode in ("base", "bank_off", "bank_shuffle"):
            g, k = graft_inputs(m, obs, mode, None)
            out["v_" + mode], _, _ = joint_velocity(m, embs, mask, x_t, t, g, k)
        out["x0_cached"] = sample_from_prefix(m, embs, mask, noise, 5, gkv, kappa)

        def euler(i, x):  # the same Euler steps, every step a full joint pass (nothing cached)
            t_i = jnp.full((2,), 1.0 - i / 5, jnp.float32)
            return x + (-1.0 / 5) * joint_velocity(m, embs, mask, x, t_i, gkv, kappa)[0]

        out["x0_joint"] = jax.lax.fori_loop(0, 5, euler, noise)
        for mode in ("graft", "bank_off", "bank_shuffle"):
            out["banks_" + mode] = make_banks(m, obs, mode)
        return out

    return jax.tree.map(np.asarray, run(state, obs))


def test_cached_equals_joint(probe):
    """Prefix K/V once + bank K/V once (cached step, 5-step sample) = uncached joint passes, 1e-5 in f32."""
    assert np.max(np.abs(probe["v_cached"] - probe["v_joint"])) < 1e-5
    assert np.max(np.abs(probe["x0_cached"] - probe["x0_joint"])) < 1e-5


def test_strict_zero_banks_bitwise_base(probe):
    """Proposition 1 through the host: bank_off velocity == graft removed, bitwise; real banks differ."""
    assert np.array_equal(probe["v_bank_off"], probe["v_base"])
    assert np.max(np.abs(probe["v_joint"] - probe["v_base"])) > 1e-4
    assert np.max(np.abs(probe["v_bank_shuffle"] - probe["v_joint"])) > 1e-6


def test_prefix_never_sees_actions(probe):
    assert np.array_equal(probe["p_out"], probe["p_out2"])


def test_bank_switches(probe):
    """bank_off = zeros; bank_shuffle = banks rolled by one sample (sample i reads sample i-1's bank)."""
    b = probe["banks_graft"]
    assert np.all(probe["banks_bank_off"] == 0.0) and probe["banks_bank_off"].shape == b.shape
    assert np.array_equal(probe["banks_bank_shuffle"], np.roll(b, 1, axis=0))
    assert np.max(np.abs(b[0] - b[1])) > 1e-3  # a roll of identical banks would prove nothing


@pytest.mark.slow
def test_adarms_gates_zero_at_init():
    """Fresh host: every modulation Dense is 0, so gates are 0 and every expert residual branch is off;
    v = action_out_proj(RMSNorm(action_in_proj(x_t))) (float64 NumPy), whatever the observation."""
    model = create_host(_BASE, seed=3)
    ex = model.expert
    for name in ("pre_attention_norm", "pre_ffw_norm", "final_norm"):
        assert np.all(np.asarray(getattr(ex, name + "_kernel")[...]) == 0)
        assert np.all(np.asarray(getattr(ex, name + "_bias")[...]) == 0)
    x_t = np.random.default_rng(4).normal(size=(2, 4, 3))
    velocity = jax.jit(
        lambda o: joint_velocity(
            model, *embed_prefix(model, o), jnp.asarray(x_t, jnp.float32), jnp.asarray([0.2, 0.7])
        )[0]
    )
    vs = [np.asarray(velocity(_obs(_BASE, 2, s))) for s in (5, 6)]  # two observations, one compile
    f64 = lambda a: np.asarray(a[...], np.float64)  # noqa: E731
    h = x_t @ f64(model.action_in_proj.kernel) + f64(model.action_in_proj.bias)
    h = h / np.sqrt(np.mean(h**2, -1, keepdims=True) + 1e-6)
    want = h @ f64(model.action_out_proj.kernel) + f64(model.action_out_proj.bias)
    assert np.max(np.abs(vs[0] - want)) < 1e-5 and np.max(np.abs(vs[1] - want)) < 1e-5


@pytest.mark.slow
def test_learns_conditional_bimodal():
    """Flow matching on a tiny host: action = c +- 0.4 (p = 1/2 each) with c = +-0.3 read from the state
    token; after training, Euler samples put each mode within 0.05 and split mass within 10%."""
    g = GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16)
    cfg = HostConfig(
        trunk=g,
        expert=g,
        image=ImageEncoderConfig(8, 8, 1, 16, 1),
        image_hw=(8, 8),
        max_text_tokens=1,
        state_dim=1,
        action_dim=1,
        horizon=1,
        num_steps=10,
    )
    model = create_host(cfg, seed=0)
    b = 256

    def batch(key):
        kc, km = jax.random.split(key)
        c = jnp.where(jax.random.bernoulli(kc, 0.5, (b,)), 0.3, -0.3)
        a = c + jnp.where(jax.random.bernoulli(km, 0.5, (b,)), 0.4, -0.4)
        obs = Observation(
            images=jnp.zeros((b, 3, 8, 8, 3)),
            image_masks=jnp.ones((b, 3), bool),
            state=c[:, None],
            tokens=jnp.zeros((b, 1), jnp.int32),
            token_mask=jnp.ones((b, 1), bool),
        )
        return obs, Actions(actions=a[:, None, None]), c

    opt = optax.adam(optax.warmup_cosine_decay_schedule(0.0, 3e-3, 50, 600, 3e-4))
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)
    opt_state = opt.init(params)

    @jax.jit
    def train(params, opt_state, key):
        def step(carry, k):
            p, s = carry
            kb, kl = jax.random.split(k)
            obs, act, _ = batch(kb)
            grad = jax.grad(lambda p: loss_fn(nnx.merge(graphdef, p, rest), (obs, act), kl)[0])(p)
            upd, s = opt.update(grad, s, p)
            return (optax.apply_updates(p, upd), s), None

        return jax.lax.scan(step, (params, opt_state), jax.random.split(key, 600))[0]

    params, _ = train(params, opt_state, jax.random.key(0))
    obs, _, c = batch(jax.random.key(1))
    a = np.asarray(
        jax.jit(lambda p, o, k: sample_actions(nnx.merge(graphdef, p, rest), o, k))(
            params, obs, jax.random.key(2)
        )
    )[:, 0, 0]
    c = np.asarray(c)
    for cc in (0.3, -0.3):
        x = a[c == cc]
        hi, lo = x[x > cc], x[x <= cc]
        assert abs(hi.mean() - (cc + 0.4)) < 0.05 and abs(lo.mean() - (cc - 0.4)) < 0.05, (
            cc,
            hi.mean(),
            lo.mean(),
        )
        print(cc, hi.mean(), lo.mean(), len(hi) / len(x))
        assert abs(len(hi) / len(x) - 0.5) < 0.1, (cc, len(hi) / len(x))


def _abstract_obs(cfg: HostConfig, b: int, dtype) -> Observation:
    h, w = cfg.image_hw
    g = cfg.graft.bank
    S = jax.ShapeDtypeStruct
    return Observation(
        images=S((b, 3, h, w, 3), dtype),
        image_masks=S((b, 3), jnp.bool_),
        state=S((b, cfg.state_dim), jnp.float32),
        tokens=S((b, cfg.max_text_tokens), jnp.int32),
        token_mask=S((b, cfg.max_text_tokens), jnp.bool_),
        depth=S((b, 3, h, w), jnp.float32),
        K=S((b, 3, 3, 3), jnp.float32),
        T_cam_to_world=S((b, 3, 4, 4), jnp.float32),
        taps=tuple(S((b, 3, g.num_tokens, c), dtype) for c in g.tap_channels),
    )


@pytest.mark.parametrize(
    "name,dtype",
    [
        ("pi05_mini", jnp.float32),
        ("pi05_mini", jnp.bfloat16),
        ("pi05_full", jnp.bfloat16),
        ("pi05_full", jnp.float32),
    ],
)
def test_shapes_and_dtypes(name, dtype):
    """eval_shape (nothing allocated): parameters in param_dtype, actions [b, horizon, action_dim] f32,
    scalar f32 loss, the prefix of the preset's length (pi05_full: openpi's 968 tokens)."""
    cfg = PRESETS[name]
    model = nnx.eval_shape(lambda: Pi05(cfg, rngs=nnx.Rngs(0), dtype=dtype, param_dtype=dtype))
    graphdef, state = nnx.split(model)
    dts = {x.dtype for x in jax.tree.leaves(nnx.state(model, nnx.Param))}
    assert dts == {jnp.dtype(dtype)}
    obs = _abstract_obs(cfg, 2, dtype)
    acts = Actions(actions=jax.ShapeDtypeStruct((2, cfg.horizon, cfg.action_dim), jnp.float32))
    key = jax.ShapeDtypeStruct((), jax.random.key(0).dtype)
    emb = jax.eval_shape(lambda s, o: embed_prefix(nnx.merge(graphdef, s), o), state, obs)
    assert emb[0].shape == (2, cfg.prefix_len, cfg.trunk.width) and emb[0].dtype == dtype
    a = jax.eval_shape(lambda s, o, k: sample_actions(nnx.merge(graphdef, s), o, k), state, obs, key)
    assert a.shape == (2, cfg.horizon, cfg.action_dim) and a.dtype == jnp.float32
    if dtype == jnp.bfloat16:
        loss, _ = jax.eval_shape(
            lambda s, b, k: loss_fn(nnx.merge(graphdef, s), b, k), state, (obs, acts), key
        )
        assert loss.shape == () and loss.dtype == jnp.float32
    if name == "pi05_full":
        assert cfg.prefix_len == 968 and cfg.grafted_blocks == (12, 13, 14, 15, 16, 17)


def _expert_closed_form(c: GemmaConfig) -> int:
    D, N, K, H, F = c.width, c.num_heads, c.num_kv_heads, c.head_dim, c.mlp_dim
    per_layer = 2 * N * D * H + 2 * K * D * H + 3 * D * F + 2 * (3 * D * D + 3 * D)
    return c.depth * per_layer + 3 * D * D + 3 * D


def test_parameter_counts():
    """pi05_full: the expert is openpi's 427,932,672 (= the quoted 427.9M); host within 2% of 3.35B."""
    full = count_params(PRESETS["pi05_full"])
    assert full["expert"] == _expert_closed_form(PRESETS["pi05_full"].expert) == 427_932_672
    assert abs(full["host"] / 3.35e9 - 1) < 0.02
    assert full["embedding"] == 257_152 * 2048
    mini = count_params(PRESETS["pi05_mini"])
    assert mini["expert"] == _expert_closed_form(PRESETS["pi05_mini"].expert)
    assert mini["total"] == mini["host"] + mini["graft"] and mini["graft"] > 0
    report = count_main(["--preset", "pi05_mini", "--count", "--json"])
    assert report["expert"] == mini["expert"] and report["total"] == mini["total"]


def test_lora_and_partitions():
    """LoRA: adapters = L * r * (in + out) per einsum. Partitions: HOST, GRAFT, LORA, BACKBONE are disjoint
    and cover every Param (eval_shape: nothing allocated)."""
    cfg = TINY.replace(lora_rank=2)
    m = nnx.eval_shape(lambda: Pi05(cfg, rngs=nnx.Rngs(0), backbone=TinyTaps()))
    D, F, N, H, L = 32, 64, 2, 16, 3
    want = L * 2 * ((D + N * H) + (D + 2 * H) + (N * H + D) + (D + 2 * F) + (F + D))
    assert count_params(cfg)["lora"] == want
    n = lambda f: sum(x.size for x in jax.tree.leaves(nnx.state(m, f)))  # noqa: E731
    assert n(LORA) == want and n(nnx.Param) == n(HOST) + n(GRAFT) + n(LORA) + n(nnx.PathContains("backbone"))


@pytest.mark.slow  # an eager init of the host (~15 s on 2 cores)
def test_lora_effective_weights_are_the_base_plus_a_b():
    """The expert's effective weight is the base's plus the adapters' A B, exactly (float64)."""
    cfg = TINY.replace(lora_rank=2)
    real = create_host(cfg.replace(graft=None), seed=0)
    _perturb(real, 0.05, 7)  # B != 0 now: the adapters change the weight by (A B) exactly
    ex = real.expert
    for name, eq in (("q_einsum", "dr,rnh->ndh"), ("linear", "fr,rd->fd")):
        a = np.asarray(getattr(ex, name + "_lora_a")[1], np.float64)
        b = np.asarray(getattr(ex, name + "_lora_b")[1], np.float64)
        want_w = np.asarray(getattr(ex, name)[1], np.float64) + np.einsum(eq, a, b)
        assert np.max(np.abs(np.asarray(ex.weight(name, 1)) - want_w)) < 1e-6


def test_bad_input_refused(grafted):
    obs = _obs(TINY, 2, 0)
    with pytest.raises(ValueError, match="images: expected shape"):
        check_batch(TINY, obs.replace(images=obs.images[:, :2]))
    with pytest.raises(ValueError, match=r"images: expected floats in \[-1, 1\]"):
        check_batch(TINY, obs.replace(images=obs.images * 255))
    with pytest.raises(ValueError, match="tokens: expected a integer dtype"):
        check_batch(TINY, obs.replace(tokens=obs.tokens.astype(jnp.float32)))
    with pytest.raises(ValueError, match="K: expected pinhole"):
        check_batch(TINY, obs.replace(K=obs.K.at[:, :, 2, 0].set(1.0)), grafted)
    with pytest.raises(ValueError, match="actions: expected shape"):
        check_batch(TINY, (obs, Actions(actions=jnp.zeros((2, 5, 3)))))
    with pytest.raises(ValueError, match="mode must be one of"):
        loss_fn(grafted, (obs, Actions(actions=jnp.zeros((2, 4, 3)))), jax.random.key(0), mode="off")


class TinyTapsDepth(TinyTaps):
    """TinyTaps plus predicted metric depth on its 4x4 grid (positive, image-dependent)."""

    def depth(self, images):
        return 0.5 + jax.nn.sigmoid(self.taps(images)[0][..., 0]).reshape(*images.shape[:-3], 4, 4)


def test_predicted_depth_mode_reads_the_backbone_depth():
    """depth_source='predicted': banks equal those built from backbone.depth and ignore measured depth."""
    import dataclasses

    bank = dataclasses.replace(TINY.graft.bank, depth_source="predicted")
    cfg = TINY.replace(graft=dataclasses.replace(TINY.graft, bank=bank))
    bb = TinyTapsDepth()
    model = create_host(cfg, seed=0, backbone=bb)
    obs = _obs(cfg, 2, 3)
    banks = np.asarray(make_banks(model, obs, "graft"))
    want = model.graft.bank(bb.taps(obs.images), bb.depth(obs.images), obs.K, obs.T_cam_to_world,
                            model.frame(), obs.wrist_view_ids)
    np.testing.assert_allclose(banks, np.asarray(want), atol=1e-6)
    moved = obs.replace(depth=obs.depth * 2.0)
    assert np.array_equal(np.asarray(make_banks(model, moved, "graft")), banks)
    # precomputed, as benchmarks.run.train and evaluate give it: a host without a backbone reads
    # obs.predicted_depth (and the measured depth still not), and check_batch asks for one of the two
    bare = create_host(cfg, seed=0)
    pre = obs.replace(taps=tuple(bb.taps(obs.images)), predicted_depth=bb.depth(obs.images))
    np.testing.assert_allclose(np.asarray(make_banks(bare, pre.replace(depth=moved.depth), "graft")), banks,
                               atol=1e-6)
    check_batch(cfg, pre, bare)
    with pytest.raises(ValueError, match="^predicted_depth: .+got neither"):
        check_batch(cfg, pre.replace(predicted_depth=None), bare)
    with pytest.raises(ValueError, match="^predicted_depth: expected shape"):
        check_batch(cfg, pre.replace(predicted_depth=pre.predicted_depth[:, :, :2]), bare)
    measured = create_host(TINY, seed=0, backbone=bb)
    assert np.max(np.abs(np.asarray(make_banks(measured, moved, "graft"))
                         - np.asarray(make_banks(measured, obs, "graft")))) > 1e-4


def _np_gelu_tanh(x):
    return 0.5 * x * (1.0 + np.tanh(np.sqrt(2.0 / np.pi) * (x + 0.044715 * x**3)))


def _np_conv_same(x, k, stride):
    """float64 NHWC x HWIO convolution with XLA's SAME padding (low side gets the smaller half)."""
    n, h, w, _ = x.shape
    kh, kw, _, cout = k.shape
    oh, ow = -(-h // stride), -(-w // stride)
    ph, pw = max((oh - 1) * stride + kh - h, 0), max((ow - 1) * stride + kw - w, 0)
    xp = np.pad(x, ((0, 0), (ph // 2, ph - ph // 2), (pw // 2, pw - pw // 2), (0, 0)))
    out = np.zeros((n, oh, ow, cout))
    for i in range(kh):
        for j in range(kw):
            patch = xp[:, i : i + stride * oh : stride, j : j + stride * ow : stride]
            out += patch @ k[i, j]
    return out


@pytest.mark.parametrize("strides", [(), (2, 3)])
def test_image_stem_matches_numpy(strides):
    """The patch embeddings of both stems against a float64 NumPy forward (random weights and biases)."""
    cfg = ImageEncoderConfig(patch=6, width=16, depth=1, mlp_dim=32, num_heads=2, stem_strides=strides)
    enc = ImageEncoder(cfg, (12, 18), 16, rngs=nnx.Rngs(0))
    r = np.random.default_rng(1)
    for _, v in nnx.state(enc, nnx.Param).flat_state():  # nonzero biases too
        v.value = jnp.asarray(r.normal(size=v.value.shape) * 0.3, jnp.float32)
    x = r.uniform(-1, 1, size=(2, 12, 18, 3))
    got = np.asarray(enc.embed_patches(jnp.asarray(x, jnp.float32)), np.float64)
    h = x
    if strides:
        for i, s in enumerate(strides):
            k = np.asarray(getattr(enc, f"stem{i}_kernel")[...], np.float64)
            bias = np.asarray(getattr(enc, f"stem{i}_bias")[...], np.float64)
            h = _np_gelu_tanh(_np_conv_same(h, k, s) + bias)
        h = h.reshape(2, -1, h.shape[-1])  # row-major over the 2 x 3 token grid
    else:
        h = h.reshape(2, 2, 6, 3, 6, 3).transpose(0, 1, 3, 2, 4, 5).reshape(2, 6, 108)
    want = h @ np.asarray(enc.patch_kernel[...], np.float64) + np.asarray(enc.patch_bias[...], np.float64)
    assert got.shape == (2, 6, 16)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)


def test_attention_matches_a_float64_reference_batched_and_mapped():
    """hosts.core.layers.attend (per-sample and rematerialised on the CPU) against float64 NumPy MQA with a
    mask, and its gradient against the batched form's (the layout both hosts' layers use)."""
    from hosts.core.layers import _attend, attend

    b, t, s, n, kh, h = 3, 7, 9, 4, 2, 8
    r = np.random.default_rng(0)
    q, k, v = (r.standard_normal(shape).astype(np.float32)
               for shape in ((b, t, n, h), (b, s, kh, h), (b, s, kh, h)))
    mask = r.random((b, t, s)) < 0.7
    mask[:, :, 0] = True  # every query sees at least one key
    logits = np.einsum("btnh,bsnh->bnts", q.astype(np.float64), np.repeat(k, n // kh, 2).astype(np.float64))
    logits = np.where(mask[:, None], logits, -np.inf)
    p = np.exp(logits - logits.max(-1, keepdims=True))
    p /= p.sum(-1, keepdims=True)
    want = np.einsum("bnts,bsnh->btnh", p, np.repeat(v, n // kh, 2).astype(np.float64))
    got = np.asarray(jax.jit(attend)(q, k, v, mask), np.float64)
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)

    def grads(fn):
        return jax.jit(jax.grad(lambda *x: jnp.sum(jnp.sin(fn(*x, mask))), argnums=(0, 1, 2)))(q, k, v)

    for a, bt in zip(grads(attend), grads(_attend), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(bt), rtol=1e-5, atol=1e-6)
