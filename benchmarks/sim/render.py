"""Batched RGB-D + segmentation raycast camera for MJX worlds, and its calibration.

Pure JAX over MJX geometry: one ray per pixel centre, vmapped over pixels, cameras (and, by the
caller or `make_batch_renderer`, worlds), jit-compiled. The ray/geom intersections are MJX's own
(`mujoco.mjx._src.ray`, the functions `mjx.ray` uses), so a hit is exactly what `mjx.ray` returns;
two drivers compute the same hits:
  - "analytic" (default): every visible geom against every pixel ray (vmap over geoms and pixels),
    then a min-reduce over geoms. Measured faster (benchmarks/perf/sim_bench.py).
  - "mjx_ray": `mjx.ray` vmapped over pixels (the reference; tests check both agree).
Cost: every visible geom is tested against every ray (H*W*3 rays per world, ~11 geoms in the
benchmark world), so time is linear in geoms x pixels: on the 2-core CPU about half is the box slab
tests (3 divides per geom and ray), the rest the per-pixel shading and image packing. The layout is
chosen for XLA's loop fusion (each step below says why); benchmarks/perf/sim_bench.py measures it.

Camera convention (graft_jax.geometry): OpenCV camera frame, x right, y down,
z forward along the optical axis. MuJoCo cameras look along their -z with y up, so
R_opencv = cam_xmat @ diag(1, -1, -1). Pixel (u, v): u = column, v = row, integer coordinates at
pixel centres; K = [[f, 0, (W-1)/2], [0, f, (H-1)/2], [0, 0, 1]] with f = (H/2) / tan(fovy/2)
(MuJoCo's fovy is vertical). Each ray is r = R_opencv @ K^-1 [u, v, 1] (its camera-frame z is 1),
so the ray parameter at the hit *is* the optical-axis depth in metres.

Outputs (`Views`): rgb uint8 [V, H, W, 3]; depth_mm uint16 [V, H, W] (millimetres, 0 = miss or
invalid: no hit, depth <= 0, beyond `max_depth`, or beyond 65.535 m); depth float32 metres
[V, H, W] with the same 0 for invalid; seg int32 [V, H, W] geom id, -1 = miss.
Colour: geom rgba (the model's `geom_rgba`, or a per-world `geom_rgba` override, e.g. from the env
State) times Lambertian shading from the model's lights plus MuJoCo's default headlight
(ambient 0.1, diffuse 0.4, along the view ray). Lights are taken as fixed in the world frame
(light_pos / light_dir as compiled); a light whose alpha-0 colour hides it is excluded like mjx.ray.
Visible geoms: groups in `geomgroup` (default 0, 1, 2 = MuJoCo's OpenGL default), rgba alpha > 0,
types plane/sphere/capsule/ellipsoid/box (cylinder, mesh, hfield are refused: mjx.ray has no
cylinder and this world uses none of the others).

Imports mujoco/mjx, jax and graft_jax.contract only; never imports hosts or the env (the env imports this).
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from jaxtyping import Array, Float, Int, UInt8, UInt16
from mujoco import mjx
from mujoco.mjx._src.types import GeomType

from graft_jax.contract import MAX_DEPTH, VIEW_NAMES, depth_m_to_mm

HEIGHT, WIDTH = 72, 96
_HEADLIGHT_AMBIENT, _HEADLIGHT_DIFFUSE = 0.1, 0.4  # MuJoCo's default vis.headlight
_SUPPORTED = (GeomType.PLANE, GeomType.SPHERE, GeomType.CAPSULE, GeomType.ELLIPSOID, GeomType.BOX)


@struct.dataclass
class Views:
    """Rendered images of V cameras (see module docstring for units and invalid values)."""

    rgb: UInt8[Array, "v h w 3"]
    depth_mm: UInt16[Array, "v h w"]
    depth: Float[Array, "v h w"]
    seg: Int[Array, "v h w"]


def render_views(
    m: mjx.Model,
    d: mjx.Data,
    *,
    cameras: Sequence[str] = VIEW_NAMES,
    height: int = HEIGHT,
    width: int = WIDTH,
    geom_rgba: Float[Array, "g 4"] | None = None,
    geomgroup: Sequence[int] = (0, 1, 2),
    exclude_bodies: Sequence[Sequence[int]] | None = None,
    max_depth: float = MAX_DEPTH,
    method: str = "analytic",
) -> Views:
    """Renders one world from each named camera; jit-able (static: everything but m's arrays, d, rgba).

    exclude_bodies: per camera, body ids whose geoms that camera does not see (e.g. a wrist
    camera's own housing); None sees everything.
    """
    cam_ids = camera_ids(m, cameras)
    _check_render_args(m, height, width, geom_rgba, exclude_bodies, len(cam_ids), method)
    vis = _visible_geoms(m, geomgroup)
    rgba = m.geom_rgba if geom_rgba is None else geom_rgba
    dirs_cam = _pixel_rays(height, width)  # [p, 3], camera frame, z = 1
    fovy = jnp.asarray(m.cam_fovy)[np.asarray(cam_ids)]
    focal_scale = jnp.tan(jnp.deg2rad(fovy) / 2) / (height / 2)  # 1/f per camera
    origin = d.cam_xpos[np.asarray(cam_ids)]
    rot = d.cam_xmat[np.asarray(cam_ids)] * jnp.array([1.0, -1.0, -1.0])  # MuJoCo -> OpenCV axes
    # K^-1 [u, v, 1] = [(u - cx)/f, (v - cy)/f, 1]: scale the first two coordinates by 1/f.
    # Structure of arrays ([v, 3, p], pixels innermost) throughout: XLA:CPU vectorises over the
    # pixel axis, while [p, 3] layouts ran ~2x slower.
    scale = jnp.stack([focal_scale, focal_scale, jnp.ones_like(focal_scale)], -1)  # [v, 3]
    scaled = dirs_cam.T[None] * scale[..., None]
    dirs = jnp.sum(rot[..., None] * scaled[:, None], 2)  # [v, 3, p]: R_opencv @ K^-1 [u, v, 1]
    keep = np.ones((len(cam_ids), m.ngeom), bool)
    for v, bodies in enumerate(exclude_bodies or ()):
        keep[v] &= ~np.isin(np.asarray(m.geom_bodyid), np.asarray(bodies, int))
    alpha_ok = rgba[:, 3] != 0
    if method == "analytic":
        pix = jnp.asarray(dirs_cam.T[:2])  # [2, p] (u - cx, v - cy), shared by every camera
        # A scan over cameras, not a vmap: its loop boundary makes XLA store the hits once, where
        # otherwise it re-fuses the whole cast into each of the shading loops that read t and gid.
        def cast(_, cam):
            return None, _cast_analytic(m, d, vis, cam[0], cam[1], pix, cam[2], alpha_ok)

        _, (t, gid) = jax.lax.scan(cast, None, (origin, rot * scale[:, None, :], jnp.asarray(keep)))
    else:
        t, gid = _cast_mjx(m, d, origin, dirs, geomgroup, exclude_bodies, rgba)
    valid = (gid >= 0) & jnp.isfinite(t) & (t > 0) & (t <= max_depth)
    t = jnp.where(valid, t, 0.0)
    gid = jnp.where(valid, gid, -1)
    colour = jax.vmap(lambda o, r, tt, g: _shade(m, d, vis, rgba, o, r, tt, g))(origin, dirs, t, gid)
    rgb = _pack_rgb(jnp.where(valid[:, None], jnp.round(jnp.clip(colour, 0, 1) * 255), 0))  # [v, p, 3]
    depth_mm = depth_m_to_mm(t, max_depth)  # t is 0 where invalid, which encodes as 0
    shape = (len(cam_ids), height, width)
    return Views(rgb=rgb.reshape(*shape, 3), depth_mm=depth_mm.reshape(shape),
                 depth=t.reshape(shape).astype(jnp.float32), seg=gid.reshape(shape).astype(jnp.int32))


def camera_calibration(
    m: mjx.Model | mujoco.MjModel,
    d: mjx.Data | mujoco.MjData,
    *,
    cameras: Sequence[str] = VIEW_NAMES,
    height: int = HEIGHT,
    width: int = WIDTH,
) -> tuple[Float[Array, "v 3 3"], Float[Array, "v 4 4"]]:
    """K [V, 3, 3] and T_cam_to_world [V, 4, 4] (OpenCV axes, metres) of the named cameras.

    Exactly the model `render_views` rays through: pixel (u, v) -> K^-1 [u, v, 1] in the camera
    frame, T maps that frame to the world. Works on MjModel/MjData and on mjx Model/Data (jit-able).
    """
    ids = np.asarray(camera_ids(m, cameras))
    fovy = jnp.asarray(m.cam_fovy)[ids]
    f = (height / 2) / jnp.tan(jnp.deg2rad(fovy) / 2)
    zeros, ones = jnp.zeros_like(f), jnp.ones_like(f)
    K = jnp.stack([jnp.stack([f, zeros, zeros + (width - 1) / 2], -1),
                   jnp.stack([zeros, f, zeros + (height - 1) / 2], -1),
                   jnp.stack([zeros, zeros, ones], -1)], -2)
    rot = jnp.asarray(d.cam_xmat).reshape(-1, 3, 3)[ids] * jnp.array([1.0, -1.0, -1.0])
    pos = jnp.asarray(d.cam_xpos).reshape(-1, 3)[ids]
    top = jnp.concatenate([rot, pos[:, :, None]], -1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0]), (len(ids), 1, 4))
    return K.astype(jnp.float32), jnp.concatenate([top, bottom], -2).astype(jnp.float32)


def make_batch_renderer(m: mjx.Model, model_axes=None, **kwargs):
    """jit(vmap(render_views)) over worlds: fn(d_batch, geom_rgba_batch=None) -> Views [B, V, ...].

    model_axes: vmap in_axes for m (e.g. a Model pytree of 0/None when geom sizes differ per world);
    None broadcasts one model to every world.
    """

    def one(mm, dd, rgba):
        return render_views(mm, dd, geom_rgba=rgba, **kwargs)

    @jax.jit
    def fn(mm, dd, rgba):
        return jax.vmap(one, in_axes=(model_axes, 0, None if rgba is None else 0))(mm, dd, rgba)

    return lambda d, geom_rgba=None: fn(m, d, geom_rgba)


def camera_ids(m: mjx.Model | mujoco.MjModel, names: Sequence[str]) -> tuple[int, ...]:
    """Camera ids of `names` (read from the model's name table, so it works on mjx.Model too)."""
    raw = bytes(np.asarray(m.names))
    table = {raw[a:raw.index(b"\0", a)].decode(): i for i, a in enumerate(np.asarray(m.name_camadr))}
    missing = [n for n in names if n not in table]
    if missing:
        raise ValueError(f"cameras: {missing} not in the model (has {sorted(table)})")
    return tuple(table[n] for n in names)


# ----------------------------------------------------------------------------- helpers


def _check_render_args(m, height, width, geom_rgba, exclude_bodies, n_cam, method) -> None:
    if not (isinstance(height, int) and isinstance(width, int) and height > 0 and width > 0):
        raise ValueError(f"height, width: expected positive ints, got {height!r}, {width!r}")
    if geom_rgba is not None and tuple(geom_rgba.shape) != (m.ngeom, 4):
        raise ValueError(f"geom_rgba: expected shape ({m.ngeom}, 4), got {tuple(geom_rgba.shape)}")
    if exclude_bodies is not None and len(exclude_bodies) != n_cam:
        raise ValueError(f"exclude_bodies: expected one sequence per camera ({n_cam}), "
                         f"got {len(exclude_bodies)}")
    if method not in ("analytic", "mjx_ray"):
        raise ValueError(f"method: expected 'analytic' or 'mjx_ray', got {method!r}")
    if np.any(np.asarray(m.cam_sensorsize) > 0):
        raise ValueError("cam_sensorsize: only fovy-based pinhole cameras are supported")


def _visible_geoms(m, geomgroup) -> dict[int, np.ndarray]:
    """Geom ids per supported type, among groups `geomgroup` (static, from the model's arrays)."""
    types = np.asarray(m.geom_type)
    in_group = np.isin(np.asarray(m.geom_group), np.asarray(geomgroup, int))
    bad = np.nonzero(in_group & ~np.isin(types, [int(t) for t in _SUPPORTED]))[0]
    if bad.size:
        raise ValueError(f"geom_type: geoms {bad.tolist()} have types {types[bad].tolist()}; "
                         "the renderer supports plane, sphere, capsule, ellipsoid, box")
    return {int(t): np.nonzero(in_group & (types == int(t)))[0] for t in _SUPPORTED
            if np.any(in_group & (types == int(t)))}


def _pixel_rays(height: int, width: int) -> jax.Array:
    """[H*W, 3] (u - cx, v - cy, 1), row-major (v outer): rays before the 1/f scale."""
    v, u = np.meshgrid(np.arange(height), np.arange(width), indexing="ij")
    pix = np.stack([u - (width - 1) / 2, v - (height - 1) / 2, np.ones_like(u, float)], -1)
    return jnp.asarray(pix.reshape(-1, 3), jnp.float32)


def _cast_analytic(m, d, vis, origin, cam, pix, keep, alpha_ok):
    """Nearest hit of P rays from one origin: every visible geom vs every ray, min over geoms.

    Same closed forms as mjx.ray's per-type functions, written on [g, p] arrays, one per vector
    component (tuples, never stacked: a stacked [3, g, p] array or a reduce over its axis makes
    XLA:CPU materialise it between loops), so each geom type's intersection and its (min, argmin)
    reduce over geoms compile to one fused loop. vmapping mjx's per-ray functions materialises
    [g, p, 6] face arrays and ran ~2x slower (sim_bench.py).
    cam [3, 3] = R_opencv diag(1/f, 1/f, 1), so the world ray of pixel offset (u', v') is cam @ [u', v', 1].
    """
    best = (jnp.full(pix.shape[1:], jnp.inf), jnp.full(pix.shape[1:], -1, jnp.int32))
    for gtype, gids in vis.items():
        rot = d.geom_xmat[gids]  # [g, 3, 3]
        o_local = jnp.einsum("gji,gj->ig", rot, origin - d.geom_xpos[gids])  # [3, g]
        # Local ray R_g^T cam [u', v', 1] = A [u', v', 1] with A = R_g^T cam per geom: two
        # multiply-adds per component and pixel, as broadcasts (a K=3 dot_general is far slower on
        # XLA:CPU and does not fuse into the intersection).
        A = jnp.einsum("gji,jk->gik", rot, cam)
        v = tuple(pix[0][None] * A[:, i, 0:1] + pix[1][None] * A[:, i, 1:2] + A[:, i, 2:3] for i in range(3))
        o = tuple(o_local[i][:, None] for i in range(3))  # each [g, 1]
        size = tuple(m.geom_size[gids][:, i][:, None] for i in range(3))
        dist = _INTERSECT[gtype](size, o, v)
        dist = jnp.where((keep[gids] & alpha_ok[gids])[:, None], dist, jnp.inf)
        gid = jnp.broadcast_to(jnp.asarray(gids, jnp.int32)[:, None], dist.shape)
        # One variadic (min, argmin) reduce per geom type; the types then merge elementwise
        # (concatenating every type's [g, p] distances first made XLA materialise them).
        best = _min_pair(best, jax.lax.reduce((dist, gid), (jnp.inf, jnp.int32(-1)), _min_pair, (0,)))
    t, g = best
    return t, jnp.where(jnp.isinf(t), -1, g)


def _min_pair(a, b):
    take_a = (a[0] < b[0]) | ((a[0] == b[0]) & (a[1] < b[1]))  # ties: lower geom id, as argmin
    return jnp.where(take_a, a[0], b[0]), jnp.where(take_a, a[1], b[1])


def _first_root(a, b, c):
    """Smallest non-negative root of a x^2 + 2 b x + c = 0 (inf if none), as mjx's _ray_quad."""
    det = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(det, 0.0))
    inv_a = 1.0 / jnp.where(jnp.abs(a) < mujoco.mjMINVAL, mujoco.mjMINVAL, a)  # one divide, not two
    x0, x1 = (-b - sq) * inv_a, (-b + sq) * inv_a
    ok = det >= mujoco.mjMINVAL
    x0 = jnp.where(ok & (x0 >= 0), x0, jnp.inf)
    x1 = jnp.where(ok & (x1 >= 0), x1, jnp.inf)
    return x0, x1


# Intersections: size, o, v are tuples of three arrays (x, y, z components, geom-local frame).


def _hit_plane(size, o, v):
    x = -o[2] / jnp.where(v[2] == 0, -mujoco.mjMINVAL, v[2])
    ok = (v[2] <= -mujoco.mjMINVAL) & (x >= 0)
    for i in (0, 1):  # finite planes: only the rendered rectangle (size 0 = infinite)
        ok &= (size[i] <= 0) | (jnp.abs(o[i] + x * v[i]) <= size[i])
    return jnp.where(ok, x, jnp.inf)


def _hit_sphere(size, o, v):
    x0, x1 = _first_root(_dot(v, v), _dot(v, o), _dot(o, o) - size[0] ** 2)
    return jnp.minimum(x0, x1)


def _hit_ellipsoid(size, o, v):
    sv = tuple(v[i] / size[i] ** 2 for i in range(3))
    so = tuple(o[i] / size[i] ** 2 for i in range(3))
    x0, x1 = _first_root(_dot(sv, v), _dot(sv, o), _dot(so, o) - 1.0)
    return jnp.minimum(x0, x1)


def _hit_capsule(size, o, v):
    r, h = size[0], size[1]
    x0, x1 = _first_root(v[0] ** 2 + v[1] ** 2, v[0] * o[0] + v[1] * o[1], o[0] ** 2 + o[1] ** 2 - r**2)
    x = jnp.where(jnp.isinf(x0), x1, x0)
    x = jnp.where(jnp.abs(o[2] + x * v[2]) <= h, x, jnp.inf)  # round side between the flat ends
    vv = _dot(v, v)
    for sign in (1.0, -1.0):  # hemispherical caps at z = +-h, each accepting its own half only
        oz = o[2] - sign * h
        c0, c1 = _first_root(vv, v[0] * o[0] + v[1] * o[1] + v[2] * oz, o[0] ** 2 + o[1] ** 2 + oz**2 - r**2)
        for c in (c0, c1):
            x = jnp.where((sign * (o[2] + c * v[2]) >= h) & (c < x), c, x)
    return x


def _hit_box(size, o, v):
    """Slab test: entry distance (exit if the origin is inside), as mjx's face-by-face test."""
    near, far = -jnp.inf, jnp.inf
    for i in range(3):
        inv = 1.0 / jnp.where(jnp.abs(v[i]) < 1e-12, 1e-12, v[i])  # one divide per axis, not two
        a, b = (-size[i] - o[i]) * inv, (size[i] - o[i]) * inv
        near, far = jnp.maximum(near, jnp.minimum(a, b)), jnp.minimum(far, jnp.maximum(a, b))
    x = jnp.where(near >= 0, near, far)
    return jnp.where((near <= far) & (far >= 0), x, jnp.inf)


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


_INTERSECT = {int(GeomType.PLANE): _hit_plane, int(GeomType.SPHERE): _hit_sphere,
              int(GeomType.CAPSULE): _hit_capsule, int(GeomType.ELLIPSOID): _hit_ellipsoid,
              int(GeomType.BOX): _hit_box}


def _cast_mjx(m, d, origin, dirs, geomgroup, exclude_bodies, rgba):
    """Reference driver: mjx.ray per pixel (its rgba filter reads the model, so pass rgba in)."""
    mask = tuple(int(g in tuple(geomgroup)) for g in range(mujoco.mjNGROUP))
    m = m.replace(geom_rgba=rgba)
    out_t, out_g = [], []
    for v in range(origin.shape[0]):
        excl = tuple(exclude_bodies[v]) if exclude_bodies else -1
        t, g = jax.vmap(lambda r, o=origin[v], e=excl: mjx.ray(m, d, o, r, mask, True, e), in_axes=1)(dirs[v])
        out_t.append(jnp.where(g < 0, jnp.inf, t))
        out_g.append(g)
    return jnp.stack(out_t), jnp.stack(out_g)


def _shade(m, d, vis, rgba, origin, dirs, t, gid):
    """Colour [3, p]: the hit geom's rgb times Lambertian shading from its surface normal (0 at a miss).

    Structure of arrays: dirs [3, p]; each vector below is a tuple of three [p] arrays. The hit
    geom's pose, size, type and colour come from one one-hot matrix product ([k, g] @ [g, p], exact
    at HIGHEST precision): XLA:CPU runs a gather from a small table as one scalar pass per row.
    Only the normal formulas of the geom types present (`vis`) are compiled in.
    """
    table = jnp.concatenate([d.geom_xpos, d.geom_xmat.reshape(-1, 9), 1.0 / jnp.maximum(m.geom_size, 1e-9),
                             m.geom_size[:, 1:2], jnp.asarray(m.geom_type, jnp.float32)[:, None],
                             rgba[:, :3]], -1).T  # [20, g]
    one_hot = (gid[None] == jnp.arange(m.ngeom)[:, None]).astype(table.dtype)  # [g, p]; a miss: zeros
    row = jnp.dot(table, one_hot, precision=jax.lax.Precision.HIGHEST)
    pos, rot, inv_s, size_z, gtype, albedo = row[0:3], row[3:12], row[12:15], row[15], row[16], row[17:20]
    hit = [origin[i] + t * dirs[i] for i in range(3)]
    rel = [hit[i] - pos[i] for i in range(3)]
    local = [sum(rot[3 * j + i] * rel[j] for j in range(3)) for i in range(3)]  # R^T (h - x)
    normals = {}  # local-frame normal per present geom type (sphere: local itself)
    if int(GeomType.BOX) in vis:
        q = [jnp.abs(local[i]) * inv_s[i] for i in range(3)]
        qmax = jnp.maximum(jnp.maximum(q[0], q[1]), q[2])
        normals[int(GeomType.BOX)] = [jnp.where(q[i] >= qmax, jnp.sign(local[i]), 0.0) for i in range(3)]
    if int(GeomType.CAPSULE) in vis:
        normals[int(GeomType.CAPSULE)] = [local[0], local[1], local[2] - jnp.clip(local[2], -size_z, size_z)]
    if int(GeomType.ELLIPSOID) in vis:
        normals[int(GeomType.ELLIPSOID)] = [local[i] * inv_s[i] ** 2 for i in range(3)]
    if int(GeomType.PLANE) in vis:
        normals[int(GeomType.PLANE)] = [0.0 * t, 0.0 * t, 1.0 + 0.0 * t]
    conds = [gtype == k for k in normals]
    n_local = [jnp.select(conds, [nl[i] for nl in normals.values()], local[i]) if conds else local[i]
               for i in range(3)]
    n = [sum(rot[3 * i + j] * n_local[j] for j in range(3)) for i in range(3)]  # R n_local
    inv_n = jax.lax.rsqrt(jnp.maximum(sum(c * c for c in n), 1e-18))
    inv_r = jax.lax.rsqrt(sum(c * c for c in dirs))
    cos_view = sum(n[i] * dirs[i] for i in range(3)) * inv_n * inv_r
    flip = jnp.where(cos_view > 0, -1.0, 1.0) * inv_n  # face the camera, and normalise
    n = [c * flip for c in n]
    light = _HEADLIGHT_AMBIENT + _HEADLIGHT_DIFFUSE * jnp.abs(cos_view)
    if m.nlight:
        active = jnp.asarray(m.light_active, jnp.float32)
        directional = jnp.asarray(m.light_type) == int(mujoco.mjtLightType.mjLIGHT_DIRECTIONAL)
        diffuse = active * jnp.mean(m.light_diffuse, -1)
        for k in range(m.nlight):
            to = [jnp.where(directional[k], -m.light_dir[k, i], m.light_pos[k, i] - hit[i]) for i in range(3)]
            inv = jax.lax.rsqrt(jnp.maximum(sum(c * c for c in to), 1e-18))
            light = light + diffuse[k] * jnp.maximum(sum(n[i] * to[i] for i in range(3)) * inv, 0.0)
        light = light + jnp.sum(active * jnp.mean(m.light_ambient, -1))
    return albedo * jnp.where(gid >= 0, light, 0.0)


def _pack_rgb(channels: Float[Array, "v 3 p"]) -> UInt8[Array, "v p 3"]:
    """0..255 floats [v, 3, p] -> uint8 [v, p, 3], through one uint32 per pixel.

    XLA fuses the shading into the loop that writes the image; writing three uint8 channels made
    that loop compute the whole shading once per channel, one uint32 per pixel computes it once.
    """
    c = channels.astype(jnp.uint32)
    word = c[:, 0] | (c[:, 1] << 8) | (c[:, 2] << 16)  # little-endian: bytes r, g, b, 0
    return jax.lax.bitcast_convert_type(word, jnp.uint8)[..., :3]
