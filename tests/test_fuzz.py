"""Property-based fuzzing of the public boundaries: geometry, the bank and the configs.

    pytest -q tests/test_fuzz.py

Each drawn case either raises a ValueError/TypeError whose message starts with the name of the field it
refuses, or returns finite outputs. Shapes, dtypes and values are drawn together, so a wrong shape meets
a NaN depth or a bfloat16 K. Examples are derandomized (conftest's "ci" profile): a failure reproduces.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from hypothesis import given, settings
from hypothesis import strategies as st

from graft_jax import geometry
from graft_jax.bank import BankBuilder
from graft_jax.config import BankConfig, GraftConfig

# 1e30 depth cast to float16 is inf (NumPy warns): the property is that it is masked like any inf.
pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered in cast")
DTYPES = ("float32", "bfloat16", "float16")
# Depth values a sensor or a bad pipeline produces: misses (0, inf), NaN, negative, beyond max_depth.
DEPTH = st.one_of(st.floats(0.05, 5.0), st.sampled_from([0.0, -1.0, np.nan, np.inf, -np.inf, 1e30, 11.0]))


def _refused_by_name(err: Exception, fields: tuple[str, ...]) -> bool:
    return isinstance(err, (ValueError, TypeError)) and str(err).split(":")[0].split(".")[0] in fields


def _pinhole(fx: float, fy: float, cx: float, cy: float, skew: float = 0.0) -> np.ndarray:
    return np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def _rigid(seed: int) -> np.ndarray:
    q, r = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    q[:, 0] *= np.linalg.det(q)  # det +1
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q, np.random.default_rng(seed + 1).uniform(-2, 2, 3)
    return T


@st.composite
def backproject_case(draw):
    p = draw(st.integers(1, 6))
    k_shape = draw(st.sampled_from([(3, 3), (3, 3), (4, 4), (3, 4), (9,)]))
    pix_last = draw(st.sampled_from([2, 2, 3]))
    depth_len = draw(st.sampled_from([p, p, p + 1, max(p - 1, 0)]))
    rigid = draw(st.booleans())
    dtype = draw(st.sampled_from(DTYPES))
    seed = draw(st.integers(0, 10_000))
    # Focal lengths over 9 decades: a tiny fx must not overflow the ray's norm.
    fx, fy = (draw(st.floats(1e-3, 1e6)) for _ in range(2))
    K = _pinhole(fx, fy, draw(st.floats(0, 96)), draw(st.floats(0, 72)), draw(st.floats(-5, 5)))
    if k_shape != (3, 3):
        K = np.resize(K, k_shape)
    T = _rigid(seed) if rigid else np.random.default_rng(seed).normal(size=(4, 4))
    rng = np.random.default_rng(seed + 2)
    pixels = rng.uniform(0, 96, (p, pix_last))
    depth = np.array([draw(DEPTH) for _ in range(depth_len)])
    return depth, K, T, pixels, dtype


@settings(max_examples=60, deadline=None)
@given(case=backproject_case(), max_depth=st.floats(0.5, 10.0))
def test_masked_geometry_refuses_by_name_or_returns_finite(case, max_depth):
    depth, K, T, pixels, dtype = case
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    try:
        points, dirs, m = geometry.masked_geometry(cast(depth), cast(K), cast(T), cast(pixels), max_depth)
    except Exception as err:  # noqa: BLE001 - the property is about which exceptions escape
        assert _refused_by_name(err, ("K", "pixels", "depth", "T_cam_to_world")), repr(err)
        return
    points, dirs, m = (np.asarray(x, np.float64) for x in (points, dirs, m))
    assert np.all(np.isfinite(points)) and np.all(np.isfinite(dirs)), (points, dirs)
    # A cell is valid exactly when its depth is finite, > 0 and within max_depth (in the input dtype).
    d, limit = np.asarray(cast(depth), np.float64), float(cast(max_depth))
    want = np.isfinite(d) & (d > 0) & (d <= limit)
    np.testing.assert_array_equal(m.astype(bool), want)


@st.composite
def frame_case(draw):
    n, m, e = draw(st.integers(1, 4)), draw(st.integers(1, 6)), draw(st.integers(0, 3))
    shape = lambda *s: draw(st.sampled_from([s, s, s, (*s[:-1], s[-1] + 1)]))  # noqa: E731
    rng = np.random.default_rng(draw(st.integers(0, 10_000)))
    points = rng.uniform(-1, 1, shape(n, m, 3))
    if draw(st.booleans()):
        points[rng.random(points.shape[:-1]) < 0.3] = np.nan  # NaN points are never fitted on
    valid = rng.random(shape(n, m)) < draw(st.sampled_from([0.0, 0.5, 1.0]))
    anchors = rng.uniform(-1, 1, (n if draw(st.booleans()) else n + 1, e, 3))
    return points, valid, anchors, draw(st.sampled_from([0.0, 1.0, 5.0, 49.0, 50.0, -1.0]))


@settings(max_examples=40, deadline=None)
@given(case=frame_case())
def test_fit_frame_refuses_by_name_or_returns_a_finite_frame(case):
    points, valid, anchors, percentile = case
    try:
        frame = geometry.fit_frame(jnp.asarray(points, jnp.float32), jnp.asarray(valid), jnp.asarray(anchors,
                                   jnp.float32), percentile)
    except Exception as err:  # noqa: BLE001
        assert _refused_by_name(err, ("points", "valid", "anchors", "percentile")), repr(err)
        return
    for name in ("centre", "scale", "hand_centres", "hand_scales"):
        val = np.asarray(getattr(frame, name))
        assert np.all(np.isfinite(val)), (name, val)
    assert float(frame.scale) >= 0 and np.all(np.asarray(frame.hand_scales) >= 0)


_BANK = BankConfig(width=16, tap_channels=(8, 4), grid_hw=(3, 4), image_hw=(12, 16), fourier_bands=2)


@st.composite
def bank_case(draw):
    b, v, (gh, gw) = draw(st.integers(1, 2)), _BANK.num_views, _BANK.grid_hw
    rng = np.random.default_rng(draw(st.integers(0, 10_000)))
    n_taps = draw(st.sampled_from([2, 2, 2, 1]))
    tap_widths = draw(st.sampled_from([_BANK.tap_channels, _BANK.tap_channels, (8, 5)]))
    taps = tuple(rng.normal(size=(b, v, gh * gw, c)) for c in tap_widths[:n_taps])
    depth = np.array([draw(DEPTH) for _ in range(b * v * gh * gw)]).reshape(b, v, gh, gw)
    if draw(st.integers(0, 5)) == 0:
        depth = depth[..., :-1]
    fx = draw(st.sampled_from([20.0, 20.0, 0.0, -3.0, np.nan]))
    K = np.broadcast_to(_pinhole(fx, 20.0, draw(st.sampled_from([8.0, 8.0, 40.0])), 6.0), (b, v, 3, 3))
    T = np.stack([np.stack([_rigid(7 * i + j) for j in range(v)]) for i in range(b)])
    if draw(st.integers(0, 4)) == 0:
        T = T * 1.5  # not rigid
    e = draw(st.sampled_from([_BANK.num_anchors, _BANK.num_anchors, 1]))
    frame = geometry.FrameParams(
        centre=jnp.zeros(3), scale=jnp.asarray(draw(st.sampled_from([1.0, 1.0, 0.0, np.nan]))),
        hand_centres=jnp.zeros((e, 3)), hand_scales=jnp.ones(e))
    wrist = draw(st.sampled_from([(1, 2), (1, 2), (1, 1), (0, 3), (1,)]))
    return taps, depth, K, T, frame, wrist, draw(st.sampled_from(DTYPES))


@settings(max_examples=40, deadline=None)
@given(case=bank_case())
def test_bank_refuses_by_name_or_returns_finite_tokens(case):
    taps, depth, K, T, frame, wrist, dtype = case
    bank = BankBuilder(_BANK, rngs=nnx.Rngs(0))
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    try:
        z = bank(tuple(cast(t) for t in taps), cast(depth), cast(K), cast(T), frame, wrist)
    except Exception as err:  # noqa: BLE001
        fields = ("taps", "taps[0]", "taps[1]", "depth", "K", "T_cam_to_world", "frame", "wrist_view_ids")
        assert _refused_by_name(err, fields), repr(err)
        return
    z = np.asarray(z, np.float64)
    assert z.shape == (depth.shape[0], _BANK.num_views, _BANK.num_tokens, _BANK.width)
    assert np.all(np.isfinite(z))


_INTS = st.one_of(st.integers(-3, 40), st.sampled_from([0, 1, 2, 1024]))
_FLOATS = st.one_of(st.floats(-2.0, 12.0), st.sampled_from([0.0, -0.0, np.nan, np.inf, 1e-12]))


@settings(max_examples=80, deadline=None)
@given(
    width=_INTS, heads=_INTS, blocks=_INTS, host_width=_INTS, bands=_INTS, grid=st.tuples(_INTS, _INTS),
    max_depth=_FLOATS, p_drop=_FLOATS, gain=_FLOATS, gain_max=_FLOATS,
    taps=st.sampled_from([(), (8,), (8, 0), (8, -1), (4, 4)]),
)
def test_configs_refuse_by_field_or_are_consistent(width, heads, blocks, host_width, bands, grid, max_depth,
                                                   p_drop, gain, gain_max, taps):
    try:
        bank = BankConfig(width=width, tap_channels=taps, grid_hw=grid, image_hw=(18, 24),
                          fourier_bands=bands, max_depth=max_depth)
        cfg = GraftConfig(bank=bank, num_heads=heads, num_blocks=blocks, host_width=host_width,
                          p_drop=p_drop, logit_gain_init=gain, logit_gain_max=gain_max)
    except Exception as err:  # noqa: BLE001
        fields = tuple(f.name for f in dataclasses.fields(BankConfig) + dataclasses.fields(GraftConfig))
        assert _refused_by_name(err, fields), repr(err)
        return
    # What construction promises downstream code (the divisions and shapes it relies on):
    assert cfg.bank.width % cfg.num_heads == 0 and cfg.host_width >= cfg.bank.width
    assert 0 <= cfg.p_drop <= 1 and 0 < cfg.logit_gain_init <= cfg.logit_gain_max
    assert cfg.bank.max_depth > 0 and min(cfg.bank.grid_hw) >= 1 and cfg.bank.fourier_bands >= 0
    assert len(cfg.bank.tap_channels) >= 1 and min(cfg.bank.tap_channels) >= 1


def test_the_fuzz_strategies_reach_both_outcomes():
    """The properties above are only as good as their draws: a fixed finite case passes, and a broken one
    is refused by name (so neither branch of each property is dead)."""
    K, T = _pinhole(20.0, 20.0, 8.0, 6.0), _rigid(0)
    pts, _, m = geometry.masked_geometry(jnp.array([1.0, np.nan]), jnp.asarray(K), jnp.asarray(T),
                                         jnp.array([[1.0, 2.0], [3.0, 4.0]]), 10.0)
    assert np.all(np.isfinite(np.asarray(pts))) and np.asarray(m).tolist() == [True, False]
    with pytest.raises(ValueError, match="^K:"):
        geometry.backproject(jnp.ones(2), jnp.eye(4), jnp.asarray(T), jnp.ones((2, 2)))
    with pytest.raises(ValueError, match="^valid:"):
        geometry.fit_frame(jnp.ones((1, 2, 3)), jnp.zeros((1, 2), bool), jnp.ones((1, 2, 3)))
    empty = geometry.fit_frame(jnp.ones((1, 2, 3)), jnp.ones((1, 2), bool), jnp.ones((1, 0, 3)))
    assert empty.hand_centres.shape == (0, 3) and empty.hand_scales.shape == (0,)  # E = 0 is allowed
    with pytest.raises(ValueError, match="^num_heads:"):
        GraftConfig(bank=BankConfig(width=16, tap_channels=(8,)), num_heads=3, host_width=16)
    jax.block_until_ready(pts)
