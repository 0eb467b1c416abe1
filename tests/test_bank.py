"""graft_jax.bank: Algorithm 1 top half, against closed forms, NumPy references and the paper's counts."""

import dataclasses
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from graft_jax import geometry
from graft_jax.bank import (
    BankBuilder,
    bank_geometry,
    check_bank_inputs,
    check_geometry,
    spatial_dim,
    spatial_vector,
    zero_geometry,
)
from graft_jax.config import BankConfig

CFG = BankConfig(width=32, tap_channels=(16, 24), geometry_hidden=24)
B, V = 2, 3
FRAME = geometry.FrameParams(centre=jnp.array([-0.0222, 0.0967, 0.7403]), scale=jnp.asarray(0.5198),
                             hand_centres=jnp.array([[0.0, 0.1, -0.5], [0.05, -0.1, -0.5]]),
                             hand_scales=jnp.array([0.6, 0.6]))


def rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def make_inputs(seed=0, cfg=CFG, b=B):
    rng = np.random.default_rng(seed)
    taps = tuple(jnp.asarray(rng.normal(size=(b, V, cfg.num_tokens, c)) * 10.0 ** i, jnp.float32)
                 for i, c in enumerate(cfg.tap_channels))  # taps differ in scale by orders of magnitude
    depth = jnp.asarray(rng.uniform(0.3, 2.0, size=(b, V, *cfg.grid_hw)), jnp.float32)
    K = np.tile(np.array([[80.0, 0, 47.5], [0, 80.0, 35.5], [0, 0, 1]]), (b, V, 1, 1))
    T = np.tile(np.eye(4), (b, V, 1, 1))
    T[..., :3, :3] = [[rotation(rng) for _ in range(V)] for _ in range(b)]
    T[..., :3, 3] = rng.uniform(-0.5, 0.5, size=(b, V, 3))
    return taps, depth, jnp.asarray(K, jnp.float32), jnp.asarray(T, jnp.float32)


def build(cfg=CFG, dtype=jnp.float32, seed=0):
    """Initialise under jit (eager init compiles every initializer separately)."""
    make = lambda: BankBuilder(cfg, rngs=nnx.Rngs(seed), dtype=dtype)
    return nnx.graphdef(nnx.eval_shape(make)), jax.jit(lambda: nnx.state(make()))()


def graphdef_for(cfg, dtype=jnp.float32):
    """Flags and compute dtype only change the forward pass: the variant merges with the default state."""
    return nnx.graphdef(nnx.eval_shape(lambda: BankBuilder(cfg, rngs=nnx.Rngs(0), dtype=dtype)))


def bank_fn(graphdef):
    return jax.jit(lambda state, taps, depth, K, T: nnx.merge(graphdef, state)(taps, depth, K, T, FRAME))


@pytest.fixture(scope="module")
def built():
    graphdef, state = build()
    return graphdef, state, bank_fn(graphdef)


def test_bank_shape_and_per_view_centering(built):
    graphdef, state, fn = built
    z = np.asarray(fn(state, *make_inputs()), np.float64)
    assert z.shape == (B, V, 432, 32) and np.all(np.isfinite(z))
    assert np.max(np.abs(z.mean(axis=2))) < 1e-6  # each sample and view: zero token mean (Alg. 1 line 8)
    assert np.max(np.abs(z.mean(axis=(1, 2)))) < 1e-6  # hence each sample
    assert 0.5 < z.std() < 2.0  # LN output (unit) plus 0.25 x embeddings


def test_centering_off_leaves_a_mean(built):
    cfg = dataclasses.replace(CFG, center_taps=False, center_fused=False, center_sample=False)
    z = np.asarray(bank_fn(graphdef_for(cfg))(built[1], *make_inputs()), np.float64)
    # view embeddings (std 1) x 0.25 survive as a token-constant offset per channel
    assert np.max(np.abs(z.mean(axis=2))) > 0.1


def test_appearance_centering(built):
    graphdef, state, _ = built
    taps = make_inputs()[0]
    phi = jax.jit(lambda st, t: nnx.merge(graphdef, st).appearance(t))(state, taps)
    assert np.max(np.abs(np.asarray(phi, np.float64).mean(axis=2))) < 1e-6  # fused centering
    gd2, st2 = graphdef_for(dataclasses.replace(CFG, center_fused=False)), state
    phi2 = np.asarray(jax.jit(lambda st, t: nnx.merge(gd2, st2).appearance(t))(st2, taps), np.float64)
    # with fused centering off, phi's token mean is W_fuse concat(eta_l) exactly (per-tap centering on)
    m2 = nnx.merge(gd2, st2)
    eta = np.asarray(m2.layer_embed[...], np.float64).reshape(-1)
    np.testing.assert_allclose(phi2.mean(axis=2), np.broadcast_to(eta @ np.asarray(m2.fuse.kernel[...]),
                                                                   (B, V, 32)), atol=2e-5)


def test_film_identity_and_closed_form(built):
    graphdef, state, _ = built
    rng = np.random.default_rng(1)
    phi = jnp.asarray(rng.normal(size=(5, 32)), jnp.float32)
    s = jnp.asarray(rng.normal(size=(5, 32)), jnp.float32)
    m = nnx.merge(graphdef, jax.tree.map(jnp.copy, state))  # a copy: the fixture's state stays intact
    g, bt = m.film_gamma, m.film_beta
    want = (1 + s @ g.kernel[...] + g.bias[...]) * phi + s @ bt.kernel[...] + bt.bias[...]
    np.testing.assert_allclose(np.asarray(m.film(phi, s)), np.asarray(want), atol=1e-6)
    assert 5e-3 < float(jnp.std(g.kernel[...])) < 2e-2  # FiLM init std 1e-2
    for lin in (g, bt):
        lin.kernel[...] = jnp.zeros_like(lin.kernel[...])
        lin.bias[...] = jnp.zeros_like(lin.bias[...])
    assert np.array_equal(np.asarray(m.film(phi, s)), np.asarray(phi))  # Gamma = beta = 0: f' == phi bitwise


def gamma(x, bands=10):
    ang = x[..., None] * (2.0 ** np.arange(bands) * np.pi)
    return np.concatenate([x[..., None], np.sin(ang), np.cos(ang)], -1).reshape(*x.shape[:-1], -1)


def reference_u(depth, K, T, cfg=CFG, wrist=(1, 2)):
    """float64 NumPy u of every cell for cfg.coordinates, written from Eq. spatial-vector and the
    coordinates' documented rules (BankConfig, bank.spatial_vector); invalid cells are 0."""
    depth, K, T = (np.asarray(a, np.float64) for a in (depth, K, T))
    b_n, v_n = depth.shape[:2]
    pixels = np.asarray(geometry.grid_pixels(cfg.grid_hw, cfg.image_hw), np.float64)
    homog = np.concatenate([pixels, np.ones((len(pixels), 1))], -1)
    centre, scale = np.asarray(FRAME.centre, np.float64), np.asarray(FRAME.scale, np.float64)
    out = []
    for b in range(b_n):
        for v in range(v_n):
            d = depth[b, v].reshape(-1)
            ok = np.isfinite(d) & (d > 0) & (d <= cfg.max_depth)
            ray = homog @ np.linalg.inv(K[b, v]).T
            pc = np.where(ok, d, 1.0)[:, None] * ray  # D K^-1 [u, v, 1]: the camera-frame point
            r = ray / np.linalg.norm(ray, axis=-1, keepdims=True)
            R, t = T[b, v, :3, :3], T[b, v, :3, 3]
            p = pc @ R.T + t
            point, q = (pc, r) if cfg.coordinates == "camera" else (p, r @ R.T)  # frame: the caller's
            parts = [gamma(np.clip((point - centre) / scale, -1, 1), cfg.fourier_bands)]
            if cfg.coordinates == "world_hand":
                for k, view in enumerate(wrist):
                    rel = p - T[b, view, :3, 3] - np.asarray(FRAME.hand_centres[k], np.float64)
                    hs = np.asarray(FRAME.hand_scales[k], np.float64)
                    parts.append(gamma(np.clip(rel / hs, -1, 1), cfg.fourier_bands))
            u = np.concatenate([*parts, q, np.ones((len(d), 1))], -1) * ok[:, None]
            out.append(np.zeros_like(u) if cfg.coordinates == "none" else u)
    return np.stack(out).reshape(b_n, v_n, *out[0].shape)


def spatial_u(depth, K, T, cfg=CFG, dtype=jnp.float32):
    args = [jnp.asarray(np.asarray(a), dtype) for a in (depth, K, T)]
    return np.asarray(jax.jit(lambda d, k, t: spatial_vector(d, k, t, FRAME, cfg, (1, 2)))(*args))


@pytest.mark.parametrize("x64", [False, True])
def test_spatial_vector_matches_numpy_reference(x64):
    taps, depth, K, T = make_inputs(seed=2)
    with jax.enable_x64(x64):
        u = spatial_u(depth, K, T, dtype=jnp.float64 if x64 else jnp.float32)
    # float32: a 1e-7 relative error in p is ~5e-4 rad in the top band 2^9 pi x_hat
    tol = 1e-9 if x64 else 2e-3
    assert CFG.coordinates == "world_hand"  # the default: the paper's u
    assert u.shape == (B, V, 432, spatial_dim(CFG)) and spatial_dim(CFG) == 193
    np.testing.assert_allclose(u, reference_u(depth, K, T), atol=tol)


# u widths with B = 10, E = 2: 3 x 21 x (1 + E) + 4 with the hand terms, 3 x 21 + 4 without
WIDTHS = {"world_hand": 193, "world": 67, "camera": 67, "none": 67}


@pytest.mark.parametrize("x64", [False, True])
@pytest.mark.parametrize("coordinates", sorted(WIDTHS))
def test_each_coordinates_mode_matches_numpy_reference(coordinates, x64):
    """Every BankConfig.coordinates against the float64 reference, with invalid cells (u = 0, never NaN)."""
    cfg = dataclasses.replace(CFG, coordinates=coordinates)
    _, depth, K, T = make_inputs(seed=7)
    depth = depth.at[0, 0, 0, 0].set(np.nan).at[1, 2, 5, 7].set(0.0).at[0, 1, 17, 23].set(12.0)
    with jax.enable_x64(x64):
        u = spatial_u(depth, K, T, cfg, jnp.float64 if x64 else jnp.float32)
    assert u.shape == (B, V, 432, WIDTHS[coordinates]) == (B, V, 432, spatial_dim(cfg))
    assert np.all(np.isfinite(u)) and np.all(u[0, 0, 0] == 0) and np.all(u[1, 2, 5 * 24 + 7] == 0)
    np.testing.assert_allclose(u, reference_u(depth, K, T, cfg), atol=1e-9 if x64 else 2e-3)
    if coordinates != "none":
        assert np.sum(u[..., -1] == 0) == 3  # m is the last entry: the three invalid cells


@pytest.mark.parametrize("coordinates", ["world_hand", "camera"])
def test_bank_geometry_is_the_metric_hand_relative_point_of_each_cell(coordinates):
    """bank_geometry (the geometric logit bias's input): each cell's world point minus each wrist camera's
    centre, in metres (no frame normalisation), float64 NumPy back-projection as reference_u's; whatever
    coordinates u encodes; invalid cells are 0 and masked, never NaN. zero_geometry: all cells at the
    hands, all valid; check_geometry names a misfit field."""
    cfg = dataclasses.replace(CFG, coordinates=coordinates)
    _, depth, K, T = make_inputs(seed=11)
    depth = depth.at[0, 0, 0, 0].set(np.nan).at[1, 2, 5, 7].set(0.0).at[0, 1, 17, 23].set(12.0)
    geo = jax.jit(lambda d, k, t: bank_geometry(d, k, t, cfg, (1, 2)))(depth, K, T)
    d64, K64, T64 = (np.asarray(a, np.float64) for a in (depth, K, T))
    pixels = np.asarray(geometry.grid_pixels(cfg.grid_hw, cfg.image_hw), np.float64)
    ray = np.concatenate([pixels, np.ones((len(pixels), 1))], -1)
    want = np.zeros((B, V, cfg.num_tokens, 2, 3))
    ok = np.isfinite(d64) & (d64 > 0) & (d64 <= cfg.max_depth)
    ok = ok.reshape(B, V, -1)
    for b in range(B):
        for v in range(V):
            p = (d64[b, v].reshape(-1, 1) * (ray @ np.linalg.inv(K64[b, v]).T)) @ T64[b, v, :3, :3].T
            p = p + T64[b, v, :3, 3]
            for k, view in enumerate((1, 2)):
                want[b, v, :, k] = np.where(ok[b, v, :, None], p - T64[b, view, :3, 3], 0.0)
    assert geo.points.shape == (B, V, 432, 2, 3) and geo.valid.dtype == jnp.bool_
    np.testing.assert_array_equal(np.asarray(geo.valid), ok)
    assert int((~ok).sum()) == 3 and np.all(np.isfinite(np.asarray(geo.points)))
    np.testing.assert_allclose(np.asarray(geo.points), want, atol=2e-6)  # metres, float32 (~1e-7 relative)
    zero = zero_geometry(cfg, 2)
    assert np.all(np.asarray(zero.points) == 0) and np.all(np.asarray(zero.valid))
    check_geometry(geo, cfg, B)
    with pytest.raises(ValueError, match="^geometry.points"):
        check_geometry(dataclasses.replace(geo, points=geo.points[..., :1, :]), cfg, B)
    with pytest.raises(ValueError, match="^geometry.valid"):
        check_geometry(dataclasses.replace(geo, valid=geo.valid.astype(jnp.float32)), cfg, B)
    with pytest.raises(ValueError, match="^geometry:"):
        check_geometry(None, cfg, B)


def test_camera_coordinates_ignore_the_extrinsics_and_none_ignores_all_geometry(built):
    """"camera": u is bitwise the same under any T_cam_to_world; "none": the banks are bitwise the same for
    any depth, K and T (appearance only), and the default's banks do move with the geometry."""
    _, state, _ = built
    taps, depth, K, T = make_inputs(seed=8)
    _, depth2, _, T2 = make_inputs(seed=9)
    cam = dataclasses.replace(CFG, coordinates="camera")
    assert np.array_equal(spatial_u(depth, K, T, cam), spatial_u(depth, K, T2, cam))
    assert not np.array_equal(spatial_u(depth, K, T), spatial_u(depth, K, T2))
    none = dataclasses.replace(CFG, coordinates="none")
    graphdef, none_state = build(none)
    fn = bank_fn(graphdef)
    z = np.asarray(fn(none_state, taps, depth, K, T))
    other = fn(none_state, taps, depth2, K.at[..., 0, 0].multiply(1.1), T2)  # another depth, fx and pose
    assert np.all(np.isfinite(z)) and np.array_equal(z, np.asarray(other))
    default = bank_fn(built[0])
    assert not np.array_equal(np.asarray(default(state, taps, depth, K, T)),
                              np.asarray(default(state, taps, depth2, K, T2)))


def test_invalid_depth_is_masked_and_finite(built):
    graphdef, state, fn = built
    taps, depth, K, T = make_inputs(seed=3)
    bad = [np.nan, np.inf, -np.inf, 0.0, -0.7, 10.5]  # max_depth = 10 m
    cells = [(0, 0, 0, 0), (0, 1, 3, 5), (1, 2, 17, 23), (1, 0, 9, 9), (0, 2, 4, 11), (1, 1, 0, 23)]
    depth_bad = depth
    for val, c in zip(bad, cells, strict=True):
        depth_bad = depth_bad.at[c].set(val)
    u = np.asarray(jax.jit(lambda d, k, t: spatial_vector(d, k, t, FRAME, CFG, (1, 2)))(depth_bad, K, T))
    flat = [(b, v, i * 24 + j) for b, v, i, j in cells]
    for b, v, p in flat:
        assert np.all(u[b, v, p] == 0.0)  # m = 0 and zeroed geometry
    assert np.sum(u[..., -1] == 0) == len(cells)
    z_bad = np.asarray(fn(state, taps, depth_bad, K, T))
    assert np.all(np.isfinite(z_bad))
    # every invalid value is the same miss: NaN/inf/negative give the bank a depth of 0 m gives
    z_zero = np.asarray(fn(state, taps, jnp.where(jnp.asarray(depth_bad > 0) & jnp.isfinite(depth_bad)
                                                  & (depth_bad <= 10), depth_bad, 0.0), K, T))
    np.testing.assert_array_equal(z_bad, z_zero)


def test_jit_vmap_grad_and_stop_gradient(built):
    graphdef, state, fn = built
    taps, depth, K, T = make_inputs(seed=4)
    w = jnp.asarray(np.random.default_rng(5).normal(size=(B, V, 432, 32)), jnp.float32)

    def loss(st, taps, stop):
        taps = jax.lax.stop_gradient(taps) if stop else taps
        return jnp.sum(w * nnx.merge(graphdef, st)(taps, depth, K, T, FRAME))

    g_params, g_taps = jax.jit(jax.grad(loss, argnums=(0, 1)), static_argnums=2)(state, taps, True)
    assert all(np.all(np.asarray(g) == 0.0) for g in g_taps)  # frozen taps: exactly zero
    # the witness that stop_gradient is what zeroes them: through the appearance path they flow
    appearance = lambda t: jnp.sum(nnx.merge(graphdef, state).appearance(t) * w)
    g_free = jax.jit(jax.grad(appearance))(taps)
    assert all(np.max(np.abs(np.asarray(g))) > 0 for g in g_free)
    norms = {"/".join(map(str, k)): float(jnp.max(jnp.abs(v))) for k, v in nnx.to_flat_state(g_params)}
    # Token-constant parameters are cancelled by the centering (documented in BankBuilder).
    dead = {"layer_embed", "view_embed"}
    live = {k: n for k, n in norms.items() if k.split("/")[0] not in dead}
    assert len(live) == len(norms) - 2 and min(live.values()) > 1e-6
    assert max(n for k, n in norms.items() if k.split("/")[0] in dead) < 1e-4 * max(live.values())

    z = fn(state, taps, depth, K, T)
    one = lambda t, d, k, tt: nnx.merge(graphdef, state)(tuple(x[None] for x in t), d[None], k[None],
                                                          tt[None], FRAME)[0]
    z_vmap = jax.jit(jax.vmap(one))(taps, depth, K, T)
    # float32 reorderings differ between the vmapped and batched programs; through a token's layer norm
    # they reach ~7e-5 on some CPUs (AMD EPYC here), far below any batch mix-up (O(1) values).
    np.testing.assert_allclose(np.asarray(z_vmap), np.asarray(z), atol=2e-4)


def test_bfloat16_close_to_float32(built):
    _, state32, fn32 = built
    inputs = make_inputs(seed=6)
    z16 = bank_fn(graphdef_for(CFG, jnp.bfloat16))(state32, *inputs)  # same float32 params
    z32 = fn32(state32, *inputs)
    assert z16.dtype == jnp.bfloat16 and bool(jnp.all(jnp.isfinite(z16)))
    err = float(jnp.linalg.norm(z16.astype(jnp.float32) - z32) / jnp.linalg.norm(z32))
    assert err < 0.05


def count_params(cfg: BankConfig) -> int:
    abstract = nnx.eval_shape(lambda: BankBuilder(cfg, rngs=nnx.Rngs(0)))
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(abstract, nnx.Param)))


def test_parameter_count_formula_and_paper_tap_difference():
    cfg = BankConfig()  # d = 1024, taps 4 x 1536 (DA3-Giant), B = 10, E = 2, P = 432, V = 3
    d, h, n_taps, u = 1024, 1024, 4, 3 * 21 * 3 + 4
    want = (4 * 1536 * d + 2 * n_taps * d + n_taps * d * d + u * h + h + h * d + d
            + 2 * (d * d + d) + 2 * d * d + 2 * d + 432 * d + 3 * d)
    assert count_params(cfg) == want == 16_386_048
    vggt = dataclasses.replace(cfg, tap_channels=(2048,) * 4)
    assert count_params(vggt) - count_params(cfg) == 4 * 512 * 1024  # paper: 48.1M - 46.0M = 2.1M
    # without the E = 2 hand terms u loses 2 x 3 x 21 inputs, and only geo_in's kernel shrinks
    for coordinates in ("world", "camera", "none"):
        assert count_params(cfg) - count_params(dataclasses.replace(cfg, coordinates=coordinates)) == 126 * h


def _bad_cases():
    taps, depth, K, T = make_inputs(b=1)
    frame = FRAME
    Kn, Tn = np.asarray(K), np.asarray(T)
    k_sing, k_skew, k_nan = Kn.copy(), Kn.copy(), Kn.copy()
    k_sing[0, 1, 0, 0] = 0.0
    k_skew[0, 0, 2, 0] = 0.3
    k_nan[0, 2, 1, 2] = np.nan
    t_scale, t_flip, t_row = Tn.copy(), Tn.copy(), Tn.copy()
    t_scale[0, 1, :3, :3] *= 1.1
    t_flip[0, 2, :3, 0] *= -1
    t_row[0, 0, 3, 0] = 0.2
    ok = dict(taps=taps, depth=depth, K=K, T_cam_to_world=T, frame=frame, wrist_view_ids=(1, 2))
    cases = [
        ("taps", dict(taps=taps + taps[:1])),
        ("taps[1]", dict(taps=(taps[0], taps[1][..., :20]))),
        ("taps[0]", dict(taps=(taps[0].astype(jnp.int32), taps[1]))),
        ("taps[0]", dict(taps=(taps[0][:, :, :400], taps[1]))),
        ("depth", dict(depth=jnp.zeros((1, V, 72, 96)))),
        ("depth", dict(depth=(depth * 1000).astype(jnp.uint16))),
        ("depth", dict(depth=depth[:, :2])),
        ("K", dict(K=jnp.zeros((1, V, 4, 4)))),
        ("K", dict(K=jnp.asarray(k_sing))),
        ("K", dict(K=jnp.asarray(k_skew))),
        ("K", dict(K=jnp.asarray(k_nan))),
        ("K", dict(K=jnp.concatenate([K, K]))),  # batch 2 against taps' batch 1
        ("K", dict(K=K.at[..., :2, 2].set(112.0))),  # K of a 224 x 224 image, cfg.image_hw = 72 x 96
        ("T_cam_to_world", dict(T_cam_to_world=jnp.asarray(t_scale))),
        ("T_cam_to_world", dict(T_cam_to_world=jnp.asarray(t_flip))),
        ("T_cam_to_world", dict(T_cam_to_world=jnp.asarray(t_row))),
        ("wrist_view_ids", dict(wrist_view_ids=(1,))),
        ("wrist_view_ids", dict(wrist_view_ids=(1, 3))),
        ("frame.hand_centres", dict(frame=frame.replace(hand_centres=jnp.zeros((3, 3))))),
        ("frame.scale", dict(frame=frame.replace(scale=jnp.asarray(0.0)))),
        ("frame", dict(frame={"centre": [0, 0, 0]})),
    ]
    return ok, cases


OK_INPUTS, BAD_CASES = _bad_cases()


BAD_IDS = [f"{field}-{i}" for i, (field, _) in enumerate(BAD_CASES)]


@pytest.mark.parametrize(("field", "override"), BAD_CASES, ids=BAD_IDS)
def test_bad_inputs_raise_naming_the_field(field, override):
    args = {**OK_INPUTS, **override}
    with pytest.raises(ValueError, match="^" + re.escape(field + ":")):
        check_bank_inputs(cfg=CFG, **args)


def test_good_inputs_pass_and_bad_depth_values_are_not_errors():
    check_bank_inputs(cfg=CFG, **OK_INPUTS)
    depth = OK_INPUTS["depth"].at[0, 0, :3, 0].set(jnp.array([np.nan, -np.inf, -1.0]))
    check_bank_inputs(cfg=CFG, **{**OK_INPUTS, "depth": depth})


def test_builder_checks_concrete_inputs_before_computing(built):
    graphdef, state, _ = built
    args = {**OK_INPUTS, **BAD_CASES[8][1]}
    assert BAD_CASES[8][0] == "K"
    with pytest.raises(ValueError, match="^K: singular"):
        nnx.merge(graphdef, state)(args["taps"], args["depth"], args["K"], args["T_cam_to_world"], FRAME)


# ----------------------------------------------------------------------------- the pooled bank (tap_pool)
POOLED = dataclasses.replace(CFG, grid_hw=(9, 12), tap_pool=2)  # 18 x 24 taps onto 9 x 12 = 108 cells


def numpy_pool(tap: np.ndarray, grid_hw: tuple[int, int], k: int) -> np.ndarray:
    """float64 reference: cell (i, j) of the grid is the mean of the fine cells (k i + a, k j + b), a, b < k,
    of the row-major (gh k) x (gw k) taps' grid."""
    gh, gw = grid_hw
    t = np.asarray(tap, np.float64)
    out = np.zeros((*t.shape[:-2], gh * gw, t.shape[-1]))
    for i in range(gh):
        for j in range(gw):
            fine = [(k * i + a) * (gw * k) + (k * j + b) for a in range(k) for b in range(k)]
            out[..., i * gw + j, :] = t[..., fine, :].mean(-2)
    return out


def pooled_inputs(seed=0, cfg=POOLED, b=B):
    """make_inputs of the pooled grid, taps on its k-times finer grid (tap_tokens per view)."""
    rng = np.random.default_rng(seed + 100)
    _, depth, K, T = make_inputs(seed, cfg, b)
    taps = tuple(jnp.asarray(rng.normal(size=(b, V, cfg.tap_tokens, c)) * 10.0 ** i, jnp.float32)
                 for i, c in enumerate(cfg.tap_channels))
    return taps, depth, K, T


def test_pooled_bank_is_the_unpooled_bank_of_numpy_pooled_taps():
    """tap_pool = 2 on 18 x 24 taps equals the same builder (tap_pool 1, grid 9 x 12, the same parameters) on
    the taps mean-pooled 2 x 2 in float64 NumPy and cast to float32: the pooling is all that differs."""
    from graft_jax.bank import pool_taps

    assert (POOLED.num_tokens, POOLED.tap_tokens, POOLED.tap_grid_hw) == (108, 432, (18, 24))
    graphdef, state = build(POOLED)
    taps, depth, K, T = pooled_inputs(seed=7)
    pooled_np = tuple(numpy_pool(t, POOLED.grid_hw, 2) for t in taps)
    for got, want in zip(pool_taps(taps, POOLED), pooled_np, strict=True):
        assert got.dtype == jnp.float32 and got.shape == want.shape
        np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=1e-6,
                                   atol=1e-6 * np.abs(want).max())
    unpooled = dataclasses.replace(POOLED, tap_pool=1)
    z = bank_fn(graphdef)(state, taps, depth, K, T)
    pre_pooled = tuple(jnp.asarray(t.astype(np.float32)) for t in pooled_np)
    z_ref = bank_fn(graphdef_for(unpooled))(state, pre_pooled, depth, K, T)
    assert z.shape == (B, V, 108, CFG.width)
    np.testing.assert_allclose(np.asarray(z), np.asarray(z_ref), atol=1e-5)
    # every fine token reaches its cell: moving one changes the bank token of the cell it pools into
    bumped = (taps[0].at[:, :, 1].add(5.0), taps[1])
    dz = np.abs(np.asarray(bank_fn(graphdef)(state, bumped, depth, K, T) - z)).max(-1)  # [b v p]
    assert dz[:, :, 0].min() > 1e-3 and np.all(dz.argmax(-1) == 0)  # fine token 1 (row 0, column 1): cell 0


def test_pooled_bank_refuses_taps_of_the_bank_grid_by_name():
    """With tap_pool 2 the taps must come on the 18 x 24 grid: taps of the bank's 108 cells (or any other
    count) are a ValueError naming the tap, before anything is computed; the taps' grid is in the message."""
    taps, depth, K, T = pooled_inputs()
    args = dict(depth=depth, K=K, T_cam_to_world=T, frame=FRAME)
    check_bank_inputs(taps, cfg=POOLED, **args)
    coarse = tuple(jnp.asarray(numpy_pool(t, POOLED.grid_hw, 2), jnp.float32) for t in taps)
    with pytest.raises(ValueError, match=r"^taps\[0\]: expected shape \(2, 3, 432, 16\) "
                                         r".*\(18, 24\).*tap_pool 2.*got \(2, 3, 108, 16\)"):
        check_bank_inputs(coarse, cfg=POOLED, **args)
    graphdef, state = build(POOLED)
    with pytest.raises(ValueError, match=r"^taps\[1\]: expected shape"):
        nnx.merge(graphdef, state)((taps[0], taps[1][:, :, :431]), depth, K, T, FRAME)
    with pytest.raises(ValueError, match=r"^taps\[0\]: expected shape \(2, 3, 108, 16\)"):  # unpooled: P
        check_bank_inputs(taps, cfg=dataclasses.replace(POOLED, tap_pool=1), **args)
