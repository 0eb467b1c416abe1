"""graft_jax.geometry against float64 NumPy references and closed forms (paper Eq. world-point)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from graft_jax import geometry

H, W, GRID = 72, 96, (18, 24)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def random_K(rng: np.random.Generator) -> np.ndarray:
    fx, fy = rng.uniform(60, 140, size=2)
    skew, cx, cy = rng.uniform(-2, 2), rng.uniform(40, 56), rng.uniform(30, 42)
    return np.array([[fx, skew, cx], [0, fy, cy], [0, 0, 1.0]])


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def reference_backproject(depth, K, T, pixels):
    """float64 NumPy of Eq. world-point."""
    homog = np.concatenate([pixels, np.ones((len(pixels), 1))], axis=-1)
    ray = homog @ np.linalg.inv(K).T
    r = ray / np.linalg.norm(ray, axis=-1, keepdims=True)
    R, t = T[:3, :3], T[:3, 3]
    return (depth / r[:, 2])[:, None] * r @ R.T + t, r @ R.T


def plane_camera(rng: np.random.Generator, h: float):
    """A camera above the plane z = h, tilted up to 25 deg from looking straight down, random yaw."""
    down = np.diag([1.0, -1.0, -1.0])  # camera z (forward) -> world -z
    tilt, yaw = rng.uniform(0, np.deg2rad(25)), rng.uniform(0, 2 * np.pi)
    rx = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    t = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), h + rng.uniform(0.4, 1.2)])
    return rigid(rz @ rx @ down, t)


def plane_depth(K, T, pixels, h):
    """Optical-axis depth at which each pixel's ray meets z = h (float64)."""
    _, q = reference_backproject(np.ones(len(pixels)), K, T, pixels)
    r_cam = q @ T[:3, :3]
    s = (h - T[2, 3]) / q[:, 2]
    return s * r_cam[:, 2]


@pytest.mark.parametrize("x64", [False, True])
def test_backproject_matches_float64_reference(x64):
    rng = np.random.default_rng(0)
    with jax.enable_x64(x64):
        dtype, tol = (jnp.float64, 1e-10) if x64 else (jnp.float32, 2e-5)
        for _ in range(5):
            K, T = random_K(rng), rigid(random_rotation(rng), rng.uniform(-1, 1, 3))
            pixels = rng.uniform(0, [W, H], size=(200, 2))
            depth = rng.uniform(0.1, 4.0, 200)
            ref_p, ref_q = reference_backproject(depth, K, T, pixels)
            p, q = geometry.backproject(*(jnp.asarray(a, dtype) for a in (depth, K, T, pixels)))
            assert p.dtype == dtype
            np.testing.assert_allclose(np.asarray(p), ref_p, atol=tol)
            np.testing.assert_allclose(np.asarray(q), ref_q, atol=tol)


def test_plane_points_lie_on_plane_and_dirs_are_R_r():
    rng = np.random.default_rng(1)
    pixels = np.asarray(geometry.grid_pixels(GRID, (H, W)), np.float64)
    fn = jax.jit(geometry.backproject)
    for _ in range(5):
        h = rng.uniform(-0.3, 0.8)
        K, T = random_K(rng), plane_camera(rng, h)
        depth = plane_depth(K, T, pixels, h)
        assert np.all(depth > 0)
        p, q = fn(*(jnp.asarray(a, jnp.float32) for a in (depth, K, T, pixels)))
        assert np.max(np.abs(np.asarray(p)[:, 2] - h)) <= 1e-5
        np.testing.assert_allclose(np.linalg.norm(np.asarray(q), axis=-1), 1.0, atol=1e-6)
        ray = np.concatenate([pixels, np.ones((len(pixels), 1))], -1) @ np.linalg.inv(K).T
        r = ray / np.linalg.norm(ray, axis=-1, keepdims=True)
        np.testing.assert_allclose(np.asarray(q), r @ T[:3, :3].T, atol=1e-6)


def test_grid_pixels_and_resample_share_one_pixel():
    pixels = np.asarray(geometry.grid_pixels(GRID, (H, W)))
    assert pixels.shape == (432, 2)
    i, j = np.divmod(np.arange(432), 24)  # row-major cells
    np.testing.assert_array_equal(pixels[:, 0], 4 * j + 2)  # floor((j + 1/2) * 96 / 24)
    np.testing.assert_array_equal(pixels[:, 1], 4 * i + 2)
    vv, uu = np.mgrid[0:H, 0:W]
    code = jnp.asarray(1.0 + uu + 1000.0 * vv, jnp.float32)  # each pixel's depth names the pixel
    sampled = np.asarray(geometry.resample_depth_nearest(jnp.stack([code, 2 * code]), GRID))
    assert sampled.shape == (2, 18, 24)
    np.testing.assert_array_equal(sampled[0].ravel(), 1.0 + pixels[:, 0] + 1000.0 * pixels[:, 1])
    np.testing.assert_array_equal(sampled[1], 2 * sampled[0])


def test_resampled_depth_backprojects_exactly():
    """The convention's point: the sampled depth paired with its own pixel lands on the surface.

    A half-pixel mismatch (the cell centre 4j + 1.5 instead of the sampled pixel) misses the tilted
    plane by millimetres, so this test can fail.
    """
    rng = np.random.default_rng(2)
    h = 0.1
    K, T = random_K(rng), plane_camera(rng, h)
    vv, uu = np.mgrid[0:H, 0:W]
    full = plane_depth(K, T, np.stack([uu.ravel(), vv.ravel()], -1).astype(np.float64), h).reshape(H, W)
    grid_depth = geometry.resample_depth_nearest(jnp.asarray(full, jnp.float32), GRID).reshape(-1)
    pixels = geometry.grid_pixels(GRID, (H, W))
    Kj, Tj = jnp.asarray(K, jnp.float32), jnp.asarray(T, jnp.float32)
    p, _ = geometry.backproject(grid_depth, Kj, Tj, pixels)
    assert np.max(np.abs(np.asarray(p)[:, 2] - h)) <= 1e-5
    p_off, _ = geometry.backproject(grid_depth, Kj, Tj, pixels - 0.5)
    assert np.max(np.abs(np.asarray(p_off)[:, 2] - h)) > 1e-3


@pytest.mark.parametrize("x64", [False, True])
def test_fourier_closed_form(x64):
    rng = np.random.default_rng(3)
    x = rng.uniform(-1, 1, size=(7, 3))
    with jax.enable_x64(x64):
        dtype, tol = (jnp.float64, 1e-12) if x64 else (jnp.float32, 5e-4)
        got = np.asarray(geometry.fourier(jnp.asarray(x, dtype), 10))
    freqs = 2.0 ** np.arange(10) * np.pi
    ang = x[..., None] * freqs
    want = np.concatenate([x[..., None], np.sin(ang), np.cos(ang)], -1).reshape(7, 63)
    assert got.shape == (7, 3 * 21)
    np.testing.assert_allclose(got, want, atol=tol)


def test_normalize_clips_and_scales():
    c, lam = jnp.array([-0.0222, 0.0967, 0.7403]), jnp.asarray(0.5198)  # paper's RoboTwin frame
    p = jnp.array([[0.2, 0.0, 0.5], [5.0, -5.0, 0.7403], [-0.0222, 0.0967 + 0.5198, 0.7403 - 0.6]])
    got = np.asarray(geometry.normalize(p, c, lam))
    want = np.clip((np.asarray(p, np.float64) - np.asarray(c, np.float64)) / 0.5198, -1, 1)
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert got[1, 0] == 1.0 and got[1, 1] == -1.0 and got[2, 2] == -1.0


def test_ten_cm_encodes_identically_along_every_axis():
    with jax.enable_x64(True):
        c, lam = jnp.array([-0.0222, 0.0967, 0.7403]), jnp.asarray(0.5198)
        p0 = c + 0.05  # a point symmetric in the three axes about c
        feats = []
        for axis in range(3):
            p = p0.at[axis].add(0.10)
            feats.append(np.asarray(geometry.fourier(geometry.normalize(p, c, lam), 10)).reshape(3, 21))
        base = np.asarray(geometry.fourier(geometry.normalize(p0, c, lam), 10)).reshape(3, 21)
    for axis in range(3):
        np.testing.assert_allclose(feats[axis][axis], feats[0][0], atol=1e-9)  # moved coordinate
        np.testing.assert_allclose(np.delete(feats[axis], axis, 0), base[1:], atol=1e-9)  # others unchanged
    np.testing.assert_allclose(feats[0][0, 0] - base[0, 0], 0.10 / 0.5198, atol=1e-12)


def test_valid_depth_and_masked_geometry():
    depth = jnp.array([np.nan, np.inf, -np.inf, 0.0, -0.5, 10.5, 10.0, 0.001, 1.5], jnp.float32)
    want = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1], bool)
    np.testing.assert_array_equal(np.asarray(geometry.valid_depth(depth, 10.0)), want)
    rng = np.random.default_rng(4)
    K, T = random_K(rng), rigid(random_rotation(rng), rng.uniform(-1, 1, 3))
    pixels = rng.uniform(0, [W, H], size=(9, 2))
    p, q, m = geometry.masked_geometry(depth, jnp.asarray(K, jnp.float32), jnp.asarray(T, jnp.float32),
                                       jnp.asarray(pixels, jnp.float32), 10.0)
    np.testing.assert_array_equal(np.asarray(m), want)
    assert np.all(np.asarray(p)[~want] == 0) and np.all(np.asarray(q)[~want] == 0)
    ref_p, ref_q = reference_backproject(np.asarray(depth, np.float64)[want], K, T, pixels[want])
    np.testing.assert_allclose(np.asarray(p)[want], ref_p, atol=2e-5)
    np.testing.assert_allclose(np.asarray(q)[want], ref_q, atol=1e-6)


def test_grid_geometry_is_the_float64_reference_at_grid_pixels():
    """Every view of a [2 b, 3 v] batch of grid depth: Eq. world-point at grid_pixels, invalid cells 0."""
    rng = np.random.default_rng(6)
    K = np.stack([[random_K(rng) for _ in range(3)] for _ in range(2)])
    T = np.stack([[rigid(random_rotation(rng), rng.uniform(-1, 1, 3)) for _ in range(3)] for _ in range(2)])
    depth = rng.uniform(0.2, 3.0, size=(2, 3, *GRID))
    depth[0, 1, 2, 3], depth[1, 2, 0, 0] = 0.0, 10.5  # a miss and a too-far cell (max_depth 10 m)
    p, q, m = geometry.grid_geometry(jnp.asarray(depth, jnp.float32), jnp.asarray(K, jnp.float32),
                                     jnp.asarray(T, jnp.float32), (H, W), 10.0)
    assert p.shape == q.shape == (2, 3, GRID[0] * GRID[1], 3) and m.shape == (2, 3, GRID[0] * GRID[1])
    pixels = np.asarray(geometry.grid_pixels(GRID, (H, W)), np.float64)
    for b in range(2):
        for v in range(3):
            d = depth[b, v].reshape(-1)
            ok = (d > 0) & (d <= 10.0)
            np.testing.assert_array_equal(np.asarray(m[b, v]), ok)
            ref_p, ref_q = reference_backproject(d, K[b, v], T[b, v], pixels)
            np.testing.assert_allclose(np.asarray(p[b, v])[ok], ref_p[ok], atol=5e-5)
            np.testing.assert_allclose(np.asarray(q[b, v])[ok], ref_q[ok], atol=1e-6)
            assert np.all(np.asarray(p[b, v])[~ok] == 0)
    assert (~np.asarray(m)).sum() == 2


def test_camera_grid_geometry_is_depth_times_inverse_K_before_the_extrinsics():
    """p_c = D K^-1 [u, v, 1] (float64, written directly), its unit ray, invalid cells 0; and R p_c + t is
    grid_geometry's world point: the camera frame is the world point before T_cam_to_world."""
    rng = np.random.default_rng(7)
    K = np.stack([random_K(rng) for _ in range(3)])
    T = np.stack([rigid(random_rotation(rng), rng.uniform(-1, 1, 3)) for _ in range(3)])
    depth = rng.uniform(0.2, 3.0, size=(3, *GRID))
    depth[1, 4, 5], depth[2, 17, 0] = np.nan, -0.3
    args = jnp.asarray(depth, jnp.float32), jnp.asarray(K, jnp.float32)
    pc, qc, m = geometry.camera_grid_geometry(*args, (H, W), 10.0)
    pw, _, mw = geometry.grid_geometry(*args, jnp.asarray(T, jnp.float32), (H, W), 10.0)
    pixels = np.asarray(geometry.grid_pixels(GRID, (H, W)), np.float64)
    homog = np.concatenate([pixels, np.ones((len(pixels), 1))], axis=-1)
    for v in range(3):
        d = depth[v].reshape(-1)
        ok = np.isfinite(d) & (d > 0) & (d <= 10.0)
        ray = homog @ np.linalg.inv(K[v]).T
        np.testing.assert_array_equal(np.asarray(m[v]), ok)
        np.testing.assert_array_equal(np.asarray(mw[v]), ok)
        np.testing.assert_allclose(np.asarray(pc[v])[ok], (d[:, None] * ray)[ok], atol=2e-6)
        unit = ray / np.linalg.norm(ray, axis=-1, keepdims=True)
        np.testing.assert_allclose(np.asarray(qc[v])[ok], unit[ok], atol=1e-6)
        world = np.asarray(pc[v], np.float64) @ T[v, :3, :3].T + T[v, :3, 3]
        np.testing.assert_allclose(np.asarray(pw[v])[ok], world[ok], atol=5e-6)
        assert np.all(np.asarray(pc[v])[~ok] == 0) and np.all(np.asarray(qc[v])[~ok] == 0)
    assert (~np.asarray(m)).sum() == 2


def test_wrist_anchors_are_optical_centres():
    rng = np.random.default_rng(5)
    T = np.stack([[rigid(random_rotation(rng), rng.uniform(-1, 1, 3)) for _ in range(3)] for _ in range(4)])
    e = np.asarray(geometry.wrist_anchors(jnp.asarray(T), (2, 1)))
    assert e.shape == (4, 2, 3)  # [batch, anchor, xyz]
    for b in range(4):
        for k, view in enumerate((2, 1)):
            np.testing.assert_allclose(e[b, k], T[b, view, :3, 3], atol=1e-7)


def test_frame_params_json_round_trip():
    frame = geometry.FrameParams(centre=jnp.array([-0.0222, 0.0967, 0.7403]), scale=jnp.asarray(0.5198),
                                 hand_centres=jnp.array([[0.1, -0.2, 0.3], [0.0, 0.05, -0.4]]),
                                 hand_scales=jnp.array([0.31, 0.29]))
    back = geometry.FrameParams.from_json(frame.to_json())
    for name in ("centre", "scale", "hand_centres", "hand_scales"):
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(frame, name)))
    with pytest.raises(ValueError, match="FrameParams JSON: missing"):
        geometry.FrameParams.from_json('{"centre": [0, 0, 0]}')


def test_fit_frame_closed_form():
    """Per-axis linspaces of 101 values: the 1st/99th percentiles are the 2nd and 100th values."""
    rng = np.random.default_rng(6)
    lo, hi = np.array([-0.3, 0.0, 0.5]), np.array([0.7, 0.4, 1.3])
    pts = np.stack([rng.permutation(np.linspace(lo[a], hi[a], 101)) for a in range(3)], -1)
    junk = np.full((20, 3), 1e3)  # masked out
    nan = np.full((3, 3), np.nan)  # marked valid but non-finite: ignored too
    points = np.concatenate([pts, junk, nan])[None]
    valid = np.concatenate([np.ones(101, bool), np.zeros(20, bool), np.ones(3, bool)])[None]
    anchors = np.array([[[0.1, -0.2, 0.3], [-0.25, 0.05, 0.9]]])
    frame = jax.jit(geometry.fit_frame)(jnp.asarray(points, jnp.float32), jnp.asarray(valid),
                                        jnp.asarray(anchors, jnp.float32))
    p1, p99 = lo + 0.01 * (hi - lo), hi - 0.01 * (hi - lo)
    centre, scale = (p1 + p99) / 2, np.max(p99 - p1) / 2  # (0.2, 0.2, 0.9), 0.49
    np.testing.assert_allclose(np.asarray(frame.centre), centre, atol=1e-6)
    np.testing.assert_allclose(float(frame.scale), 0.49, atol=1e-6)
    assert abs(scale - 0.49) < 1e-12
    np.testing.assert_allclose(np.asarray(frame.hand_centres), centre - anchors[0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(frame.hand_scales), [0.49, 0.49], atol=1e-6)


def test_fit_frame_matches_numpy_percentiles_over_observations():
    rng = np.random.default_rng(7)
    points = rng.normal([0.0, 0.1, 0.7], [0.3, 0.2, 0.1], size=(4, 50, 3))
    valid = rng.uniform(size=(4, 50)) > 0.2
    anchors = rng.normal(size=(4, 2, 3)) * 0.2
    frame = geometry.fit_frame(jnp.asarray(points), jnp.asarray(valid), jnp.asarray(anchors))
    sel = points[valid]
    lo, hi = np.percentile(sel, 1, axis=0), np.percentile(sel, 99, axis=0)
    np.testing.assert_allclose(np.asarray(frame.centre), (lo + hi) / 2, atol=1e-5)
    np.testing.assert_allclose(float(frame.scale), np.max(hi - lo) / 2, atol=1e-5)
    for k in range(2):
        rel = (points - anchors[:, None, k])[valid]
        lo, hi = np.percentile(rel, 1, axis=0), np.percentile(rel, 99, axis=0)
        np.testing.assert_allclose(np.asarray(frame.hand_centres[k]), (lo + hi) / 2, atol=1e-5)
        np.testing.assert_allclose(float(frame.hand_scales[k]), np.max(hi - lo) / 2, atol=1e-5)


# ----------------------------------------------------------------------------- input checks (issue 14)
def _good_backproject_args(p: int = 6):
    rng = np.random.default_rng(8)
    K, T = random_K(rng), rigid(random_rotation(rng), rng.uniform(-1, 1, 3))
    pixels = rng.uniform(0, [W, H], size=(p, 2))
    depth = rng.uniform(0.1, 4.0, p)
    args = dict(depth=depth, K=K, T_cam_to_world=T, pixels=pixels)
    return {k: jnp.asarray(v, jnp.float32) for k, v in args.items()}


def _bad_backproject_cases():
    ok = _good_backproject_args()
    T = ok["T_cam_to_world"]
    return [
        ("K", dict(K=jnp.eye(4))),  # a 4x4 K
        ("K", dict(K=jnp.stack([ok["K"]] * 2))),  # batched: one camera per call
        ("pixels", dict(pixels=jnp.zeros((6, 3)))),  # [p, 3] pixels
        ("pixels", dict(pixels=jnp.zeros(12))),
        ("depth", dict(depth=ok["depth"][:5])),  # 5 depths for 6 pixels
        ("depth", dict(depth=ok["depth"][:, None])),
        ("T_cam_to_world", dict(T_cam_to_world=T[:3])),  # 3 x 4
        ("T_cam_to_world", dict(T_cam_to_world=T.at[:3, :3].multiply(1.01))),  # scaled: not orthonormal
        ("T_cam_to_world", dict(T_cam_to_world=T.at[:3, 0].multiply(-1.0))),  # a reflection (det -1)
        ("T_cam_to_world", dict(T_cam_to_world=T.at[3, 0].set(0.5))),  # last row not [0, 0, 0, 1]
        ("T_cam_to_world", dict(T_cam_to_world=T.at[0, 3].set(np.nan))),
    ]


BACKPROJECT_CASES = _bad_backproject_cases()


@pytest.mark.parametrize(("arg", "override"), BACKPROJECT_CASES,
                         ids=[f"{a}-{i}" for i, (a, _) in enumerate(BACKPROJECT_CASES)])
def test_backproject_bad_inputs_raise_naming_the_argument(arg, override):
    args = {**_good_backproject_args(), **override}
    with pytest.raises(ValueError, match=f"^{arg}: expected"):
        geometry.backproject(**args)
    with pytest.raises(ValueError, match=f"^{arg}: expected"):  # the safe entry point forwards them
        geometry.masked_geometry(args["depth"], args["K"], args["T_cam_to_world"], args["pixels"], 10.0)


def _good_fit_frame_args(n: int = 3, m: int = 20, e: int = 2):
    rng = np.random.default_rng(9)
    return dict(points=jnp.asarray(rng.normal(size=(n, m, 3)), jnp.float32), valid=jnp.ones((n, m), bool),
                anchors=jnp.asarray(rng.normal(size=(n, e, 3)), jnp.float32))


FIT_FRAME_CASES = [
    ("points", dict(points=jnp.zeros((3, 20, 2)))),
    ("points", dict(points=jnp.zeros((60, 3)))),
    ("valid", dict(valid=jnp.ones((3, 21), bool))),
    ("valid", dict(valid=jnp.ones((60,), bool))),
    ("anchors", dict(anchors=jnp.zeros((4, 2, 3)))),  # 4 observations of anchors, 3 of points
    ("anchors", dict(anchors=jnp.zeros((3, 2, 2)))),
    ("valid", dict(valid=jnp.zeros((3, 20), bool))),  # no valid point: the frame would be 12 NaNs
    ("valid", dict(points=jnp.full((3, 20, 3), np.nan))),  # valid but none finite
    ("percentile", dict(percentile=50.0)),
]


@pytest.mark.parametrize(("arg", "override"), FIT_FRAME_CASES,
                         ids=[f"{a}-{i}" for i, (a, _) in enumerate(FIT_FRAME_CASES)])
def test_fit_frame_bad_inputs_raise_naming_the_argument(arg, override):
    with pytest.raises(ValueError, match=f"^{arg}: expected"):
        geometry.fit_frame(**{**_good_fit_frame_args(), **override})


def test_checks_keep_jit_working_without_host_callbacks():
    args = _good_backproject_args()
    eager = geometry.backproject(**args)
    jitted = jax.jit(geometry.backproject)(**args)
    for a, b in zip(eager, jitted, strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    fit = _good_fit_frame_args()
    frame = jax.jit(geometry.fit_frame)(**fit)
    assert np.all(np.isfinite(np.asarray(frame.hand_scales)))
    for fn, kw in ((geometry.backproject, args), (geometry.fit_frame, fit)):
        prims = {str(eqn.primitive) for eqn in jax.make_jaxpr(fn)(**kw).jaxpr.eqns}
        assert not any("callback" in p for p in prims), prims
    # Under jit the values are unknown: a non-rigid T is not refused there (the bank refuses it before jit),
    # but shapes are static and still refused, naming the argument.
    bad_T = args["T_cam_to_world"].at[:3, :3].multiply(1.01)
    jax.jit(geometry.backproject)(**{**args, "T_cam_to_world": bad_T})
    with pytest.raises(ValueError, match="^depth: expected"):
        jax.jit(geometry.backproject)(**{**args, "depth": args["depth"][:5]})
    with pytest.raises(ValueError, match="^anchors: expected"):
        jax.jit(geometry.fit_frame)(**{**fit, "anchors": fit["anchors"][:2]})


def test_expect_array_names_the_argument_and_what_was_expected():
    from graft_jax.contract import expect_array

    assert expect_array(np.zeros((2, 3)), "x", (None, 3)) == (2, 3)
    assert expect_array([1.0, 2.0], "x", (2,), array_like=True) == (2,)
    with pytest.raises(ValueError, match=r"^x: expected shape \(\*, 4\) \(rows x 4\), got \(2, 3\)$"):
        expect_array(np.zeros((2, 3)), "x", (None, 4), "rows x 4")
    with pytest.raises(ValueError, match=r"^x: expected shape \(2, 3, 1\), got \(2, 3\)$"):
        expect_array(np.zeros((2, 3)), "x", (2, 3, 1))
    with pytest.raises(ValueError, match=r"^x: expected an array, got list$"):
        expect_array([1.0, 2.0], "x", (2,))
    with pytest.raises(ValueError, match=r"^t: expected a floating dtype \(mm\?\), got int32$"):
        expect_array(np.zeros(2, np.int32), "t", (2,), kind="floating", hint=" (mm?)")
    with pytest.raises(ValueError, match=r"^t: expected a bool dtype, got int64$"):
        expect_array([1, 2], "t", (2,), kind="bool", array_like=True)
