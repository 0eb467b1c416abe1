"""Metric geometry of the spatial bank: grid pixels, back-projection, frames, Fourier features.

Pure functions of arrays (no state, no randomness), jit/vmap friendly, float32 and float64.
Paper: Sec. "Grounding the latent space", Eq. world-point, "Frame parameters".
Conventions: OpenCV camera frame (x right, y down, z forward); pixel (u, v) with u along columns and
integer coordinates at pixel centres; K the 3x3 pinhole matrix of that frame; T_cam_to_world maps
camera to world (metres); depth is optical-axis depth in metres.

Grid convention (one for RGB and depth): feature-grid cell (i, j) of a gh x gw grid over an h x w
image covers rows [i h/gh, (i+1) h/gh) and columns [j w/gw, (j+1) w/gw). Its geometry is that of ONE
image pixel, the pixel containing the cell centre: row floor((i + 1/2) h/gh), column
floor((j + 1/2) w/gw). `resample_depth_nearest` takes the depth of exactly that pixel and
`grid_pixels` returns exactly its integer (u, v), so back-projecting the sampled depth through K is
exact (no half-pixel offset between the depth and the ray it is paired with). Any other per-pixel
image resampled to the grid must use `grid_indices`, the same rule.

Must not import hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

import json

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from graft_jax.contract import expect_array


def grid_pixels(grid_hw: tuple[int, int], image_hw: tuple[int, int]) -> Float[Array, "p 2"]:
    """(u, v) pixel coordinates of the pixel each grid cell samples, cells in row-major order."""
    rows, cols = grid_indices(grid_hw, image_hw)
    vv, uu = np.meshgrid(rows, cols, indexing="ij")
    return jnp.asarray(np.stack([uu.ravel(), vv.ravel()], axis=-1), dtype=jnp.float32)


def resample_depth_nearest(
    depth: Float[Array, "... h w"], grid_hw: tuple[int, int]
) -> Float[Array, "... gh gw"]:
    """Nearest-neighbour depth on the grid: the depth of the pixel `grid_pixels` names for each cell.

    Nearest, not bilinear or pooled: depth edges must not blend foreground and background into a point
    that lies on neither (paper: depth kept at millimetre precision, nearest resampling to 18x24).
    """
    rows, cols = grid_indices(grid_hw, depth.shape[-2:])
    return depth[..., rows[:, None], cols[None, :]]


def grid_indices(grid_hw: tuple[int, int], image_hw: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Row and column index of the pixel containing each cell centre (static NumPy, shapes known)."""
    (gh, gw), (h, w) = grid_hw, image_hw
    if gh > h or gw > w or gh < 1 or gw < 1:
        raise ValueError(f"grid_hw: expected 1 <= grid <= image {tuple(image_hw)}, got {tuple(grid_hw)}")
    rows = np.floor((np.arange(gh) + 0.5) * h / gh).astype(np.int32)
    cols = np.floor((np.arange(gw) + 0.5) * w / gw).astype(np.int32)
    return rows, cols


def backproject(
    depth: Float[Array, " p"],
    K: Float[Array, "3 3"],
    T_cam_to_world: Float[Array, "4 4"],
    pixels: Float[Array, "p 2"],
) -> tuple[Float[Array, "p 3"], Float[Array, "p 3"]]:
    """World points and unit viewing rays of grid cells (paper Eq. world-point).

    r = K^-1 x~ / |K^-1 x~|, p = R (D / r_z) r + t, q = R r. depth is optical-axis depth, so a ray whose
    unit direction has z-component r_z reaches depth D at distance D / r_z. No masking here: invalid
    depth gives invalid points; `masked_geometry` is the safe entry point. Shapes are checked always
    (they are static: at trace time under jit), the rigidity of T only when it is concrete.
    """
    expect_array(K, "K", (3, 3), "the 3x3 pinhole matrix", array_like=True)
    expect_array(pixels, "pixels", (None, 2), "(u, v) per pixel", array_like=True)
    expect_array(depth, "depth", (np.shape(pixels)[0],), "one optical-axis depth per pixel", array_like=True)
    expect_array(T_cam_to_world, "T_cam_to_world", (4, 4), "camera to world", array_like=True)
    if is_concrete(T_cam_to_world):
        check_rigid(np.asarray(T_cam_to_world, np.float64))
    dtype = jnp.result_type(depth.dtype, K.dtype, T_cam_to_world.dtype, jnp.float32)
    homog = jnp.concatenate([pixels.astype(dtype), jnp.ones_like(pixels[:, :1], dtype=dtype)], axis=-1)
    # K is upper triangular (pinhole, checked at the boundary): a triangular solve, not an inverse.
    ray = jax.scipy.linalg.solve_triangular(K.astype(dtype), homog.T, lower=False).T
    r = ray / jnp.linalg.norm(ray, axis=-1, keepdims=True)
    R, t = T_cam_to_world[:3, :3].astype(dtype), T_cam_to_world[:3, 3].astype(dtype)
    points = ((depth.astype(dtype) / r[:, 2])[:, None] * r) @ R.T + t
    return points, r @ R.T


def valid_depth(depth: Float[Array, "*s"], max_depth: float) -> Bool[Array, "*s"]:
    """m: finite, strictly positive and at most max_depth metres (NaN, inf, 0 = miss, < 0 are invalid)."""
    return jnp.isfinite(depth) & (depth > 0) & (depth <= max_depth)


def masked_geometry(
    depth: Float[Array, " p"],
    K: Float[Array, "3 3"],
    T_cam_to_world: Float[Array, "4 4"],
    pixels: Float[Array, "p 2"],
    max_depth: float,
) -> tuple[Float[Array, "p 3"], Float[Array, "p 3"], Bool[Array, " p"]]:
    """backproject with invalid cells zeroed: (points, dirs, m), finite for any depth values."""
    m = valid_depth(depth, max_depth)
    # Substitute a harmless depth before the arithmetic so no NaN/inf exists even in unused lanes
    # (a NaN in a where's dead branch would still poison gradients).
    points, dirs = backproject(jnp.where(m, depth, 1.0), K, T_cam_to_world, pixels)
    return jnp.where(m[:, None], points, 0.0), jnp.where(m[:, None], dirs, 0.0), m


def grid_geometry(
    depth: Float[Array, "*b v gh gw"],
    K: Float[Array, "*b v 3 3"],
    T_cam_to_world: Float[Array, "*b v 4 4"],
    image_hw: tuple[int, int],
    max_depth: float,
) -> tuple[Float[Array, "*b v p 3"], Float[Array, "*b v p 3"], Bool[Array, "*b v p"]]:
    """masked_geometry of every view of grid depth: (points, dirs, m), cells in row-major order.

    depth is already on the grid (`resample_depth_nearest`); image_hw is the image it was sampled from,
    which fixes the pixel each cell stands for (`grid_pixels`). One vmap per leading axis.
    """
    pixels = grid_pixels(tuple(depth.shape[-2:]), image_hw)
    fn = lambda d, k, t: masked_geometry(d.reshape(-1), k, t, pixels, max_depth)
    for _ in range(depth.ndim - 2):
        fn = jax.vmap(fn)
    return fn(depth, K, T_cam_to_world)


def camera_grid_geometry(
    depth: Float[Array, "*b v gh gw"],
    K: Float[Array, "*b v 3 3"],
    image_hw: tuple[int, int],
    max_depth: float,
) -> tuple[Float[Array, "*b v p 3"], Float[Array, "*b v p 3"], Bool[Array, "*b v p"]]:
    """grid_geometry in each camera's own frame: (p_c = D K^-1 [u, v, 1], the point before T_cam_to_world;
    its unit ray K^-1 x~ / |K^-1 x~|; m). The same back-projection with T = identity."""
    eye = jnp.broadcast_to(jnp.eye(4, dtype=K.dtype), (*K.shape[:-2], 4, 4))
    return grid_geometry(depth, K, eye, image_hw, max_depth)


def normalize(
    p: Float[Array, "... 3"], centre: Float[Array, "... 3"], scale: Float[Array, "..."]
) -> Float[Array, "... 3"]:
    """p_hat = clip((p - c) / lambda, -1, 1): one isotropic scale, so 10 cm is 10 cm along every axis."""
    return jnp.clip((p - centre) / jnp.asarray(scale)[..., None], -1.0, 1.0)


def fourier(x: Float[Array, "... n"], bands: int) -> Float[Array, "... n*(2*bands+1)"]:
    """gamma_B(x): per coordinate [x, sin(2^k pi x)_{k<B}, cos(2^k pi x)_{k<B}], coordinate-major.

    x itself IS included: at k = 0 the pair (sin pi x, cos pi x) maps x = -1 and x = +1 (the two clip
    bounds) to the same angle, and the raw coordinate removes that ambiguity.
    """
    freqs = (2.0 ** jnp.arange(bands, dtype=x.dtype)) * jnp.pi
    ang = x[..., None] * freqs
    feats = jnp.concatenate([x[..., None], jnp.sin(ang), jnp.cos(ang)], axis=-1)
    return feats.reshape(*x.shape[:-1], x.shape[-1] * (2 * bands + 1))


def wrist_anchors(
    T_cam_to_world: Float[Array, "... v 4 4"], wrist_view_ids: tuple[int, ...]
) -> Float[Array, "... e 3"]:
    """End-effector anchors e_k = t_k, the optical centres of the wrist cameras (a fixed rigid offset
    from the gripper, absorbed by the geometry encoder, so no kinematic model is needed)."""
    centres = T_cam_to_world[..., :3, 3]  # [..., v, 3]; index in two steps: mixed advanced indices transpose
    return jnp.take(centres, jnp.asarray(wrist_view_ids, jnp.int32), axis=-2)


@flax.struct.dataclass
class FrameParams:
    """The frame the graft reasons in, fitted once on the training split and stored with checkpoints.

    centre, scale: workspace centre c [3] and isotropic scale lambda [] for p_hat (fitted on camera-frame
    points for BankConfig.coordinates "camera").
    hand_centres, hand_scales: per anchor k, centre [e 3] and scale [e] for the relative p - e_k.
    """

    centre: Float[Array, "3"]
    scale: Float[Array, ""]
    hand_centres: Float[Array, "e 3"]
    hand_scales: Float[Array, " e"]

    def to_json(self) -> str:
        return json.dumps({k: np.asarray(getattr(self, k), np.float64).tolist() for k in _FRAME_FIELDS})

    @classmethod
    def from_json(cls, text: str) -> FrameParams:
        data = json.loads(text)
        missing = [k for k in _FRAME_FIELDS if k not in data]
        if missing:
            raise ValueError(f"FrameParams JSON: missing fields {missing}")
        return cls(**{k: jnp.asarray(data[k], jnp.float32) for k in _FRAME_FIELDS})


_FRAME_FIELDS = ("centre", "scale", "hand_centres", "hand_scales")


def fit_frame(
    points: Float[Array, "n m 3"],
    valid: Bool[Array, "n m"],
    anchors: Float[Array, "n e 3"],
    percentile: float = 1.0,
) -> FrameParams:
    """Fit c, lambda and the hand-relative frames on a training split (n observations, m cells each).

    Rule (robust bounding box): over the valid points, per axis take the `percentile` and
    100 - `percentile` percentiles lo, hi; the centre is the midpoint (lo + hi) / 2 and the one isotropic
    scale is the largest half-extent max_axis (hi - lo) / 2, so all but ~percentile % of points per side
    and axis land inside [-1, 1]^3. The hand frame k applies the same rule to p - e_k (e_k of the same
    observation), which is why its centre differs from the workspace centre.
    Shapes are checked always; a split with no valid point (the frame would be NaN) when concrete.
    """
    expect_array(points, "points", (None, None, 3), "n observations x m cells x xyz", array_like=True)
    n, m = np.shape(points)[:2]
    expect_array(valid, "valid", (n, m), "one flag per point", array_like=True)
    expect_array(anchors, "anchors", (n, None, 3), "n observations x e anchors x xyz", array_like=True)
    if is_concrete(percentile):
        p = float(percentile)
        if not 0.0 <= p < 50.0:
            raise ValueError(f"percentile: expected a percentile in [0, 50) (lo < hi), got {percentile}")
    valid = valid & jnp.all(jnp.isfinite(points), axis=-1)
    if is_concrete(valid) and not bool(np.any(np.asarray(valid))):
        raise ValueError(f"valid: expected at least one valid point with finite coordinates in the training "
                         f"split, got none of {n} x {m}")
    centre, scale = _robust_box(points.reshape(-1, 3), valid.reshape(-1), percentile)
    e = anchors.shape[1]
    if e == 0:  # no hand frames (BankConfig.num_anchors = 0): reshape(0, -1) is undefined
        hand_centres, hand_scales = jnp.zeros((0, 3), centre.dtype), jnp.zeros((0,), scale.dtype)
    else:
        rel = points[:, :, None, :] - anchors[:, None, :, :]  # [n m e 3]
        rel = jnp.moveaxis(rel, 2, 0).reshape(e, -1, 3)
        hand_centres, hand_scales = jax.vmap(lambda r: _robust_box(r, valid.reshape(-1), percentile))(rel)
    return FrameParams(centre=centre, scale=scale, hand_centres=hand_centres, hand_scales=hand_scales)


def _robust_box(points: Float[Array, "n 3"], valid: Bool[Array, " n"], percentile: float):
    masked = jnp.where(valid[:, None], points, jnp.nan)  # nanpercentile: masking stays jit-friendly
    lo = jnp.nanpercentile(masked, percentile, axis=0)
    hi = jnp.nanpercentile(masked, 100.0 - percentile, axis=0)
    return (lo + hi) / 2, jnp.max(hi - lo) / 2


# ----------------------------------------------------------------------------- input checks
# Shape checks are static and run under jit too (at trace time); value checks need concrete arrays and
# are skipped on tracers, so the jitted hot path has no host callback.


def is_concrete(tree) -> bool:
    """No leaf of tree is a JAX tracer (inside jit / vmap / grad the values are unknown)."""
    return not any(isinstance(x, _Tracer) for x in jax.tree.leaves(tree))


def check_rigid(T: np.ndarray, tol: float = 1e-4, name: str = "T_cam_to_world") -> None:
    """T [..., 4, 4] (concrete): finite, last row [0, 0, 0, 1], R orthonormal with det +1 within tol."""
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: expected finite transforms, got NaN/inf")
    rows = T[..., 3, :].reshape(-1, 4)
    off = np.max(np.abs(rows - np.array([0.0, 0.0, 0.0, 1.0])), axis=-1)
    if np.max(off) > 1e-6:
        worst = np.round(rows[np.argmax(off)], 4).tolist()
        raise ValueError(f"{name}: expected last row [0, 0, 0, 1], got {worst}")
    R = T[..., :3, :3]
    err = np.max(np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)))
    det = np.linalg.det(R)
    if err > tol or np.max(np.abs(det - 1)) > tol:
        raise ValueError(f"{name}: expected a rigid transform (R orthonormal, det +1 within {tol}), "
                         f"got |R^T R - I| = {err:.2e}, det in [{det.min():.4f}, {det.max():.4f}]")


def check_intrinsics(K: np.ndarray, image_hw: tuple[int, int], name: str = "K") -> None:
    """K [..., 3, 3] (concrete): finite pinhole [[fx, s, cx], [0, fy, cy], [0, 0, 1]], fx, fy > 0, and its
    principal point inside the image_hw (H, W) image."""
    if not np.all(np.isfinite(K)):
        raise ValueError(f"{name}: expected finite intrinsics, got NaN/inf")
    flat = K.reshape(-1, 3, 3)
    off = np.abs(flat[:, [1, 2, 2], [0, 0, 1]]).max(-1) + np.abs(flat[:, 2, 2] - 1)
    if np.max(off) > 1e-6:
        bad = np.round(flat[np.argmax(off)], 4).tolist()
        raise ValueError(f"{name}: expected pinhole [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {bad}")
    if np.min(K[..., 0, 0]) <= 0 or np.min(K[..., 1, 1]) <= 0:
        raise ValueError(f"{name}: singular or flipped, expected fx, fy > 0, got min fx "
                         f"{K[..., 0, 0].min()}, min fy {K[..., 1, 1].min()}")
    # K must be of the image the grid cells sample; a K of another resolution would silently pair each
    # cell's depth with the wrong ray. Its principal point is a cheap witness.
    h, w = image_hw
    cx, cy = K[..., 0, 2], K[..., 1, 2]
    if cx.min() < 0 or cx.max() > w or cy.min() < 0 or cy.max() > h:
        raise ValueError(f"{name}: principal point outside the {tuple(image_hw)} (H, W) image, got cx in "
                         f"[{cx.min():.1f}, {cx.max():.1f}], cy in [{cy.min():.1f}, {cy.max():.1f}]")


try:  # public name in jax 0.10; guarded because jax.core keeps shrinking across releases
    from jax.core import Tracer as _Tracer
except ImportError:  # pragma: no cover
    from jax._src.core import Tracer as _Tracer
