"""The spatial bank builder (paper Algorithm 1, top half): frozen taps bound to metric geometry.

One bank per view, [b, v, P, d]: each grid cell's fused backbone feature phi is FiLM-modulated by, and
concatenated with, an encoding s of its metric, hand-relative geometry u, then projected, normalised,
tagged with grid and view embeddings and centred. The bank feeds the graft; the zero-bank invariant is
about zero banks given to the graft, not about this builder, so the builder keeps biases where useful.

Must not import hosts, benchmarks, mujoco or rerun (geometry and config only).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx, struct
from jaxtyping import Array, Bool, Float

from graft_jax import geometry
from graft_jax.config import BankConfig
from graft_jax.contract import WRIST_VIEW_IDS, expect_array
from graft_jax.geometry import FrameParams


class BankBuilder(nnx.Module):
    """Trainable parameters (d = cfg.width, L taps of widths c_l, h = geometry_hidden or d, P cells,
    V views, u = spatial_dim(cfg) inputs of the geometry MLP: 3 (2B+1)(1+E) + 4 with the default
    coordinates "world_hand", 3 (2B+1) + 4 with "world", "camera" and "none"):

      tap_proj[l]   P_l, c_l x d, no bias (a LayerNorm follows)        sum_l c_l d
      tap_gain      learned per-tap, per-channel gain, init 1          L d
      layer_embed   eta_l, init std 0.02                               L d
      fuse          W_fuse, L d x d, no bias                           L d^2
      geo_in/out    MLP(u): u -> h (GELU) -> d, with biases            u h + h + h d + d
      film_gamma    Gamma(s), d x d + bias, init std film_init_std     d^2 + d
      film_beta     beta(s),  d x d + bias, init std film_init_std     d^2 + d
      out_proj      W_out [s; f'], 2d x d, no bias, init out_init_std  2 d^2
      out_norm      LN with scale and bias                             2 d
      grid_embed    P x d, std 1 (added x embed_scale)                 P d
      view_embed    V x d, std 1 (added x embed_scale)                 V d

    Only tap_proj depends on the tap widths. With cfg.tap_pool = k > 1 the taps arrive on the k-times
    finer grid (cfg.tap_tokens per view) and F_l is each tap mean-pooled k x k onto the P cells first
    (pool_taps: in float32, then the builder's dtype); nothing else sees the finer grid.
    Order (Alg. 1 lines 3-8): h_l = LN(P_l F_l) * gain_l,
    centred over tokens (center_taps: removes each tap's DC component), + eta_l; phi = W_fuse concat_l h_l,
    centred over tokens (center_fused); s = MLP(u); f' = FiLM(phi, s); z = LN(W_out [s; f'])
    + embed_scale (grid + view embeddings); z centred over tokens (center_sample).
    Every centering is over the P tokens of one sample and one view: Alg. 1 line 8 sits inside the loop
    over views, and each view has its own cross-attention in the graft. Consequences, pinned by tests:
    with center_fused the token-constant W_fuse eta_l is removed, and with center_sample the view
    embedding is, so their gradients vanish; they act only with those flags off (ablations).
    Invalid depth cells carry u = 0 (m = 0, no geometry); their token is the appearance feature under
    the modulation MLP(0).
    """

    def __init__(self, cfg: BankConfig, *, rngs: nnx.Rngs, dtype=jnp.float32, param_dtype=jnp.float32):
        self.cfg = cfg
        self.dtype = dtype
        d, n_taps = cfg.width, len(cfg.tap_channels)
        hidden = cfg.geometry_hidden or d
        lin = dict(dtype=dtype, param_dtype=param_dtype, rngs=rngs)
        normal = jax.nn.initializers.normal
        self.tap_proj = nnx.List([nnx.Linear(c, d, use_bias=False, **lin) for c in cfg.tap_channels])
        self.tap_norm = nnx.LayerNorm(d, use_bias=False, use_scale=False, **lin)
        self.tap_gain = nnx.Param(jnp.ones((n_taps, d), param_dtype))
        self.layer_embed = nnx.Param(normal(0.02)(rngs.params(), (n_taps, d), param_dtype))
        self.fuse = nnx.Linear(n_taps * d, d, use_bias=False, **lin)
        self.geo_in = nnx.Linear(spatial_dim(cfg), hidden, **lin)
        self.geo_out = nnx.Linear(hidden, d, **lin)
        self.film_gamma = nnx.Linear(d, d, kernel_init=normal(cfg.film_init_std), **lin)
        self.film_beta = nnx.Linear(d, d, kernel_init=normal(cfg.film_init_std), **lin)
        self.out_proj = nnx.Linear(2 * d, d, use_bias=False, kernel_init=normal(cfg.out_init_std), **lin)
        self.out_norm = nnx.LayerNorm(d, **lin)
        self.grid_embed = nnx.Param(normal(1.0)(rngs.params(), (cfg.num_tokens, d), param_dtype))
        self.view_embed = nnx.Param(normal(1.0)(rngs.params(), (cfg.num_views, d), param_dtype))

    def __call__(
        self,
        taps: Sequence[Float[Array, "b v p c"]],
        depth: Float[Array, "b v gh gw"],
        K: Float[Array, "b v 3 3"],
        T_cam_to_world: Float[Array, "b v 4 4"],
        frame: FrameParams,
        wrist_view_ids: tuple[int, ...] = WRIST_VIEW_IDS,
    ) -> Float[Array, "b v p d"]:
        """Banks B_v of every view (Alg. 1 lines 3-8). Checks inputs first when they are concrete."""
        if geometry.is_concrete((taps, depth, K, T_cam_to_world, frame)):
            check_bank_inputs(taps, depth, K, T_cam_to_world, frame, self.cfg, wrist_view_ids)
        phi = self.appearance(taps)
        u = spatial_vector(depth, K, T_cam_to_world, frame, self.cfg, tuple(wrist_view_ids))
        s = self.geo_out(jax.nn.gelu(self.geo_in(u.astype(self.dtype))))
        f = self.film(phi, s)
        z = self.out_norm(self.out_proj(jnp.concatenate([s, f], axis=-1))).astype(jnp.float32)
        embed = self.grid_embed[...][None, None] + self.view_embed[...][None, :, None]
        z = z + self.cfg.embed_scale * embed.astype(jnp.float32)
        if self.cfg.center_sample:
            z = z - jnp.mean(z, axis=-2, keepdims=True)
        return z.astype(self.dtype)

    def appearance(self, taps: Sequence[Float[Array, "b v pk c"]]) -> Float[Array, "b v p d"]:
        """phi = W_fuse concat_l(LN(P_l F_l) * gain_l [- mean_tokens] + eta_l) [- mean_tokens], F_l the
        taps pooled onto the grid (pool_taps; the taps themselves when tap_pool is 1)."""
        cfg, dt = self.cfg, self.dtype
        # One matmul per tap (stacking the taps themselves would copy the widest tensor of the build), then
        # the L taps stacked [L b v p d] so that norm, gain, centring and eta run once for all of them (at
        # batch 1 on a GPU the build is launch-bound: issue 40). Elementwise, per tap, what a loop computes.
        pooled = pool_taps(taps, cfg, dt)
        h = jnp.stack([proj(tap) for proj, tap in zip(self.tap_proj, pooled, strict=True)])
        per_tap = (slice(None), *(None,) * (h.ndim - 2), slice(None))  # [L d] -> [L 1 .. 1 d]
        h = self.tap_norm(h) * self.tap_gain[...].astype(dt)[per_tap]
        if cfg.center_taps:
            h = _center_tokens(h)
        h = h + self.layer_embed[...].astype(dt)[per_tap]
        # concat_l h_l along channels == the tap axis moved last and merged with d (l-major, as concat)
        phi = self.fuse(jnp.moveaxis(h, 0, -2).reshape(*h.shape[1:-1], h.shape[0] * h.shape[-1]))
        return _center_tokens(phi) if cfg.center_fused else phi

    def film(self, phi: Float[Array, "... d"], s: Float[Array, "... d"]) -> Float[Array, "... d"]:
        """FiLM binding f' = (1 + Gamma(s)) * phi + beta(s) (Alg. 1 line 6)."""
        return (1 + self.film_gamma(s)) * phi + self.film_beta(s)


def pool_taps(
    taps: Sequence[Float[Array, "*lead pk c"]], cfg: BankConfig, dtype=jnp.float32
) -> tuple[Float[Array, "*lead p c"], ...]:
    """Each tap on cfg.tap_grid_hw (row-major, (gh k)(gw k) tokens) mean-pooled k x k onto cfg.grid_hw
    (k = cfg.tap_pool): [..., gh k gw k, c] -> [..., gh, k, gw, k, c], the mean over both k axes in
    float32, cast to dtype. k = 1: the taps cast to dtype (no mean taken)."""
    k, (gh, gw) = cfg.tap_pool, cfg.grid_hw
    if k == 1:
        return tuple(t.astype(dtype) for t in taps)
    out = []
    for t in taps:
        lead, c = t.shape[:-2], t.shape[-1]
        x = t.astype(jnp.float32).reshape(*lead, gh, k, gw, k, c)
        out.append(jnp.mean(x, axis=(-4, -2)).reshape(*lead, gh * gw, c).astype(dtype))
    return tuple(out)


def spatial_dim(cfg: BankConfig) -> int:
    """Width of u: gamma_B (3 (2B+1)) of p_hat and, with coordinates "world_hand", of the E relative
    points; q (3) and m (1). "none" keeps the width of "world" (its u is all zero, so only geo_in's
    parameter count depends on it)."""
    points = 1 + cfg.num_anchors if cfg.coordinates == "world_hand" else 1
    return 3 * (2 * cfg.fourier_bands + 1) * points + 4


def spatial_vector(
    depth: Float[Array, "b v gh gw"],
    K: Float[Array, "b v 3 3"],
    T_cam_to_world: Float[Array, "b v 4 4"],
    frame: FrameParams,
    cfg: BankConfig,
    wrist_view_ids: tuple[int, ...],
) -> Float[Array, "b v p u"]:
    """u = [gamma(p_hat); {gamma(rel_k_hat)}_k; q; m] per cell (Eq. spatial-vector); u = 0 where m = 0.

    Always float32 or wider: in bfloat16 a 1 m depth carries ~4 mm error, and the top band 2^9 pi turns
    that into noise. rel_k_hat = clip((p - e_k - hand_centre_k) / hand_scale_k, -1, 1).
    cfg.coordinates picks what u encodes (the geometry ablations):
      "world_hand"  the above (the paper's);
      "world"       [gamma(p_hat); q; m]: no end-effector-relative terms;
      "camera"      [gamma(pc_hat); q_c; m]: p_c = D K^-1 [u, v, 1] and its unit ray q_c in the cell's own
                    camera frame (no world quantity at all, as SpatialVLA); pc_hat = clip((p_c - c) / lambda,
                    -1, 1) with frame's c and lambda fitted on camera-frame points (benchmarks.run.train does:
                    policy.fit_frame_from(camera_frame=True)), so it resolves them as finely as p_hat does;
      "none"        all zeros, m too: the taps without geometry, s = MLP(0) is one constant.
    """
    ftype = jnp.result_type(depth.dtype, K.dtype, T_cam_to_world.dtype, jnp.float32)
    _expect(depth, "depth", (None, None, *cfg.grid_hw), "b v gh gw (metres, already on the grid)")  # jit too
    mode, bands = cfg.coordinates, cfg.fourier_bands
    if mode == "none":
        return jnp.zeros((*depth.shape[:2], cfg.num_tokens, spatial_dim(cfg)), ftype)
    depth, K, T_cam_to_world = (x.astype(ftype) for x in (depth, K, T_cam_to_world))
    if mode == "camera":
        points, dirs, m = geometry.camera_grid_geometry(depth, K, cfg.image_hw, cfg.max_depth)
    else:
        points, dirs, m = geometry.grid_geometry(depth, K, T_cam_to_world, cfg.image_hw, cfg.max_depth)
    p_hat = geometry.normalize(points, jnp.asarray(frame.centre, ftype), jnp.asarray(frame.scale, ftype))
    parts = [geometry.fourier(p_hat, bands)]
    if mode == "world_hand":
        rel = hand_relative(points, T_cam_to_world, wrist_view_ids)  # [b v p e 3]
        hand_c, hand_s = jnp.asarray(frame.hand_centres, ftype), jnp.asarray(frame.hand_scales, ftype)
        gamma_rel = geometry.fourier(geometry.normalize(rel, hand_c, hand_s), bands)  # [b v p e 3(2B+1)]
        e, w = gamma_rel.shape[3:]
        parts.append(gamma_rel.reshape(*gamma_rel.shape[:3], e * w))  # E may be 0 (reshape -1 cannot)
    u = jnp.concatenate([*parts, dirs], axis=-1)
    # Invalid cells carry no geometry at all (gamma(0) would not be zero: cos 0 = 1).
    u = jnp.where(m[..., None], u, 0.0)
    return jnp.concatenate([u, m[..., None].astype(ftype)], axis=-1)


def hand_relative(
    points: Float[Array, "b v p 3"], T_cam_to_world: Float[Array, "b v 4 4"], wrist_view_ids: tuple[int, ...]
) -> Float[Array, "b v p e 3"]:
    """p - e_k of every cell and end-effector anchor e_k (geometry.wrist_anchors), metres, world axes."""
    anchors = geometry.wrist_anchors(T_cam_to_world, wrist_view_ids)  # [b e 3]
    return points[:, :, :, None, :] - anchors[:, None, None]


@struct.dataclass
class BankGeometry:
    """Where each bank cell is, for the graft's geometric logit bias (GraftConfig.geometric_bias).

    points [b v p e 3]: the cell's metric point relative to each end-effector anchor, p - e_k (the quantity
    the bank Fourier-encodes with coordinates "world_hand", before its normalisation), 0 where invalid;
    valid [b v p]: the bank's depth mask m (invalid cells get no attention under the bias).
    """

    points: Float[Array, "b v p e 3"]
    valid: Bool[Array, "b v p"]


def bank_geometry(
    depth: Float[Array, "b v gh gw"],
    K: Float[Array, "b v 3 3"],
    T_cam_to_world: Float[Array, "b v 4 4"],
    cfg: BankConfig,
    wrist_view_ids: tuple[int, ...] = WRIST_VIEW_IDS,
) -> BankGeometry:
    """BankGeometry of grid depth (metres, on cfg.grid_hw), float32 or wider, from the same back-projection
    as spatial_vector's world points whatever cfg.coordinates encodes (the bias always measures in metres
    from the hands). Once per observation, like the banks."""
    ftype = jnp.result_type(depth.dtype, K.dtype, T_cam_to_world.dtype, jnp.float32)
    _expect(depth, "depth", (None, None, *cfg.grid_hw), "b v gh gw (metres, already on the grid)")
    depth, K, T_cam_to_world = (x.astype(ftype) for x in (depth, K, T_cam_to_world))
    points, _, m = geometry.grid_geometry(depth, K, T_cam_to_world, cfg.image_hw, cfg.max_depth)
    rel = hand_relative(points, T_cam_to_world, tuple(wrist_view_ids))
    return BankGeometry(points=jnp.where(m[..., None, None], rel, 0.0), valid=m)


def zero_geometry(cfg: BankConfig, batch: int) -> BankGeometry:
    """Every cell valid and at every end effector (bank-off: no bank, so no geometry to tell cells apart;
    the bias is then the same on every cell)."""
    cells = (batch, cfg.num_views, cfg.num_tokens)
    points = jnp.zeros((*cells, cfg.num_anchors, 3), jnp.float32)
    return BankGeometry(points=points, valid=jnp.ones(cells, bool))


def check_geometry(geo: BankGeometry | None, cfg: BankConfig, batch: int) -> None:
    """geo fits banks of this batch (ValueError naming the field); static, so it also runs under jit."""
    if not isinstance(geo, BankGeometry):
        raise ValueError(f"geometry: the graft's geometric_bias needs a BankGeometry of the banks' cells "
                         f"(bank.bank_geometry), got {type(geo).__name__}")
    want = (batch, cfg.num_views, cfg.num_tokens)
    if tuple(geo.points.shape) != (*want, cfg.num_anchors, 3) or not jnp.issubdtype(geo.points.dtype,
                                                                                   jnp.floating):
        raise ValueError(f"geometry.points: expected a float array [b, v, P, E, 3] = "
                         f"{[*want, cfg.num_anchors, 3]}, got {geo.points.dtype}{list(geo.points.shape)}")
    if tuple(geo.valid.shape) != want or geo.valid.dtype != jnp.bool_:
        raise ValueError(f"geometry.valid: expected a bool array [b, v, P] = {list(want)}, "
                         f"got {geo.valid.dtype}{list(geo.valid.shape)}")


def check_bank_inputs(
    taps: Sequence[Float[Array, "b v p c"]],
    depth: Float[Array, "b v gh gw"],
    K: Float[Array, "b v 3 3"],
    T_cam_to_world: Float[Array, "b v 4 4"],
    frame: FrameParams,
    cfg: BankConfig,
    wrist_view_ids: Sequence[int] = WRIST_VIEW_IDS,
) -> None:
    """Refuse malformed bank inputs with a ValueError naming the field (host side, before jit).

    NaN, inf, zero, negative or out-of-range depth is NOT an error: those cells are masked (m = 0).
    """
    v, (gh, gw) = cfg.num_views, cfg.grid_hw
    if not isinstance(taps, (tuple, list)) or len(taps) != len(cfg.tap_channels):
        n = len(taps) if isinstance(taps, (tuple, list)) else type(taps).__name__
        want = len(cfg.tap_channels)
        raise ValueError(f"taps: expected a tuple of {want} arrays (cfg.tap_channels), got {n}")
    first = expect_array(taps[0], "taps[0]", None)
    b = first[0] if first else None
    pooled = f", the {cfg.tap_grid_hw} grid of tap_pool {cfg.tap_pool}" if cfg.tap_pool > 1 else ""
    for i, (tap, c) in enumerate(zip(taps, cfg.tap_channels, strict=True)):
        _expect(tap, f"taps[{i}]", (b, v, cfg.tap_tokens, c), f"b v p c_l{pooled}")
    _expect(depth, "depth", (b, v, gh, gw), "b v gh gw (metres, already on the grid)")
    _expect(K, "K", (b, v, 3, 3), "b v 3 3")
    _expect(T_cam_to_world, "T_cam_to_world", (b, v, 4, 4), "b v 4 4")
    geometry.check_intrinsics(np.asarray(K, np.float64), cfg.image_hw)
    geometry.check_rigid(np.asarray(T_cam_to_world, np.float64))
    _check_frame(frame, cfg.num_anchors)
    ids = tuple(wrist_view_ids)
    if len(ids) != cfg.num_anchors:
        raise ValueError(f"wrist_view_ids: expected {cfg.num_anchors} ids (cfg.num_anchors), got {ids}")
    if not all(isinstance(i, (int, np.integer)) and not isinstance(i, bool) and 0 <= i < v for i in ids):
        raise ValueError(f"wrist_view_ids: expected distinct ints in [0, {v}), got {ids}")
    if len(set(ids)) != len(ids):
        raise ValueError(f"wrist_view_ids: expected distinct ids, got {ids}")


def _expect(x, name: str, shape: tuple, layout: str) -> None:
    hint = " (depth is metres: convert uint16 mm with contract.depth_mm_to_m)" if name == "depth" else ""
    expect_array(x, name, shape, layout, kind="floating", hint=hint)


def _check_frame(frame: FrameParams, num_anchors: int) -> None:
    if not isinstance(frame, FrameParams):
        got = type(frame).__name__
        raise ValueError(f"frame: expected FrameParams (fitted on the training split), got {got}")
    want = {"centre": (3,), "scale": (), "hand_centres": (num_anchors, 3), "hand_scales": (num_anchors,)}
    for name, shape in want.items():
        val = np.asarray(getattr(frame, name), np.float64)
        if val.shape != shape:
            raise ValueError(f"frame.{name}: expected shape {shape} (E = {num_anchors}), got {val.shape}")
        if not np.all(np.isfinite(val)) or ("scale" in name and np.any(val <= 0)):
            raise ValueError(f"frame.{name}: expected finite values (scales > 0), got {val.tolist()}")


def _center_tokens(x: Float[Array, "... p d"]) -> Float[Array, "... p d"]:
    # Mean in float32 so bfloat16 banks are centred as well as their precision allows.
    mean = jnp.mean(x.astype(jnp.float32), axis=-2, keepdims=True)
    return (x.astype(jnp.float32) - mean).astype(x.dtype)
