"""benchmarks.sim.render: calibration vs ray hits, OpenGL agreement, depth encoding.

The scene is a small MjSpec of our own (plane, table, random boxes/spheres/capsules/ellipsoids,
an overhead and two wrist cameras on mocap bodies, a material and a light), so the renderer is
tested independently of the world builder.
"""

from __future__ import annotations

import os

import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from benchmarks.sim import render, sim_jit
from graft_jax import geometry
from graft_jax.contract import VIEW_NAMES, depth_m_to_mm, depth_mm_to_m

H, W = render.HEIGHT, render.WIDTH
_SHAPES = (mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE,
           mujoco.mjtGeom.mjGEOM_ELLIPSOID)


def make_scene(seed: int, n_objects: int = 6) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """A random tabletop: objects on a 0.75 m high table, cameras overhead and on two 'wrists'."""
    rng = np.random.default_rng(seed)
    spec = mujoco.MjSpec()
    spec.stat.extent = 2.0  # sets the GL near/far planes: near 0.02 m, far 100 m
    mat = spec.add_material(name="matte")
    mat.rgba = [1, 1, 1, 1]
    world = spec.worldbody
    world.add_light(pos=[0.3, -0.2, 2.5], dir=[-0.1, 0.05, -1.0], diffuse=[0.6, 0.6, 0.6])
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[2, 2, 0.1],
                   rgba=[0.4, 0.4, 0.45, 1], material="matte")
    world.add_geom(name="table", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.5, 0.4, 0.375],
                   pos=[0, 0, 0.375], rgba=[0.6, 0.45, 0.3, 1], material="matte")
    for i in range(n_objects):
        kind = _SHAPES[i % len(_SHAPES)]
        size = rng.uniform(0.015, 0.05, 3)
        body = world.add_body(name=f"obj{i}", pos=[*rng.uniform(-0.35, 0.35, 2), 0.75 + 0.06],
                              quat=_random_quat(rng))
        body.add_geom(name=f"obj{i}_geom", type=kind, size=size, rgba=[*rng.uniform(0.1, 1, 3), 1],
                      material="matte")
    tilt = rng.uniform(-8, 8, 2)
    world.add_camera(name="overhead", pos=[*rng.uniform(-0.05, 0.05, 2), 1.7],
                     euler=[np.deg2rad(tilt[0]), np.deg2rad(tilt[1]), 0], fovy=58.0)
    for name, x in (("left_wrist", -0.2), ("right_wrist", 0.2)):
        hand = world.add_body(name=name.split("_")[0] + "_hand", mocap=True,
                              pos=[x + rng.uniform(-0.05, 0.05), rng.uniform(-0.1, 0.1), 1.1],
                              euler=[np.deg2rad(rng.uniform(-20, 20)), np.deg2rad(rng.uniform(-20, 20)), 0])
        hand.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.03, 0.01, 0.02], pos=[0, 0.05, 0.03],
                      rgba=[0.2, 0.2, 0.2, 1], material="matte")
        hand.add_camera(name=name, pos=[0, 0, 0], fovy=70.0)
    for geom in spec.geoms:  # rendering only: no contacts (MJX lacks ellipsoid-box collisions)
        geom.contype = geom.conaffinity = 0
    model = spec.compile()
    model.vis.quality.offsamples = 0  # no MSAA: GL samples each pixel centre, as the raycast does
    # GL tessellates spheres/capsules/ellipsoids (default 28 slices x 16 stacks: mm-level chord
    # error at grazing angles); the raycast is analytic, so the reference uses a fine mesh.
    model.vis.quality.numslices, model.vis.quality.numstacks = 256, 128
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def to_mjx(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[mjx.Model, mjx.Data]:
    """mjx (Model, Data) of a make_scene scene, sharing one static structure across seeds.

    make_scene's seeds differ only in array values (sizes, colours, poses), so reusing the first
    mjx.Model's static fields with this scene's sizes/colours keeps one compilation for all seeds;
    poses come from this scene's Data.
    """
    key = (model.ngeom, tuple(model.geom_type))
    if key not in _MJX_BASE:
        _MJX_BASE[key] = mjx.put_model(model)
    m = _MJX_BASE[key].replace(geom_size=jnp.asarray(model.geom_size), geom_rgba=jnp.asarray(model.geom_rgba))
    return m, mjx.put_data(model, data)


_MJX_BASE: dict = {}


def _random_quat(rng) -> list[float]:
    q = rng.normal(size=4)
    return (q / np.linalg.norm(q)).tolist()


@pytest.fixture(scope="module")
def jit_render():
    return sim_jit(render.render_views, static_argnames=("height", "width", "method"))


def test_backprojected_depth_reproduces_ray_hits(jit_render):
    """graft_jax.geometry.backproject of depth with (K, T) lands on the ray hit: < 1e-4 m, 3 cameras.

    Hit points are checked independently with MuJoCo's C mj_ray (float64) from the camera centre
    through each back-projected point: same geom, same distance.
    """
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    pixels = jnp.asarray(np.stack([u, v], -1).reshape(-1, 2), jnp.float32)
    for seed in range(3):
        model, data = make_scene(seed)
        views = jit_render(*to_mjx(model, data))
        K, T = render.camera_calibration(model, data)
        seg = np.asarray(views.seg)
        for c in range(3):
            hit = seg[c].reshape(-1) >= 0
            assert hit.mean() > 0.95  # the table/floor fill the view
            pts, _ = geometry.backproject(views.depth[c].reshape(-1), K[c], T[c], pixels)
            pts = np.asarray(pts, np.float64)[hit]
            origin = np.asarray(T[c][:3, 3], np.float64)
            errs = []
            for p, g in zip(pts[::23], seg[c].reshape(-1)[hit][::23], strict=True):
                vec = p - origin
                geomid = np.zeros(1, np.int32)
                dist = mujoco.mj_ray(model, data, origin, vec / np.linalg.norm(vec), None, 1, -1, geomid)
                assert geomid[0] == g
                errs.append(abs(dist - np.linalg.norm(vec)))
            assert max(errs) < 1e-4, (seed, c, max(errs))


def test_methods_agree(jit_render):
    """The analytic driver and mjx.ray per pixel give the same geom and depth (float32 rounding)."""
    model, data = make_scene(7)
    m, d = to_mjx(model, data)
    a = jit_render(m, d, height=24, width=32)
    b = jit_render(m, d, height=24, width=32, method="mjx_ray")
    # Slab vs face-by-face box tests can round differently on an exact edge: allow 0.1% of pixels.
    same = np.asarray(a.seg) == np.asarray(b.seg)
    assert same.mean() >= 0.999
    np.testing.assert_allclose(np.asarray(a.depth)[same], np.asarray(b.depth)[same], atol=1e-5)


def test_exclude_bodies_hides_their_geoms():
    """A camera's excluded bodies vanish from its view only; what was behind them shows instead."""
    model, data = make_scene(2)
    m, d = to_mjx(model, data)
    body = int(model.geom_bodyid[model.geom("obj0_geom").id])
    fn = sim_jit(render.render_views, static_argnames=("height", "width", "exclude_bodies"))
    a = fn(m, d, height=24, width=32)
    b = fn(m, d, height=24, width=32, exclude_bodies=((body,), (), ()))
    g = model.geom("obj0_geom").id
    seen = np.asarray(a.seg[0]) == g
    assert seen.sum() > 0 and not np.any(np.asarray(b.seg[0]) == g)
    assert np.all(np.asarray(b.seg[0])[seen] >= 0)  # the table below shows through
    np.testing.assert_array_equal(np.asarray(a.seg[1:]), np.asarray(b.seg[1:]))


def test_calibration_closed_form():
    """K from fovy: f = (H/2)/tan(fovy/2), centre ((W-1)/2, (H-1)/2); R of T is orthonormal."""
    model, data = make_scene(3)
    K, T = render.camera_calibration(model, data)
    f = (H / 2) / np.tan(np.deg2rad(58.0) / 2)
    np.testing.assert_allclose(np.asarray(K[0]), [[f, 0, 47.5], [0, f, 35.5], [0, 0, 1]], rtol=1e-6)
    R = np.asarray(T[:, :3, :3], np.float64)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), (3, 3, 3)), atol=1e-6)
    # Overhead camera looks down: its optical axis (z column) points to -z world within the tilt.
    assert float(T[0, 2, 2]) < -0.97


def test_depth_mm_round_trip_and_misses(jit_render):
    """uint16 mm: |m - round(m)| <= 0.5 mm; NaN, inf, <= 0, > max_depth all encode as 0."""
    x = jnp.array([0.0016, 0.7504, 1.2345, 9.999, np.nan, np.inf, -1.0, 0.0, 12.0])
    mm = np.asarray(depth_m_to_mm(x))
    assert mm.dtype == np.uint16
    np.testing.assert_array_equal(mm, [2, 750, 1234, 9999, 0, 0, 0, 0, 0])
    back = np.asarray(depth_mm_to_m(mm))
    assert np.all(np.abs(back[:4] - np.asarray(x[:4])) <= 5e-4 + 1e-7)
    # Sky pixels (no hit) are 0: look up from under the table edge.
    model, data = make_scene(0)
    data.cam_xmat[1] = np.diag([1.0, -1.0, -1.0]).reshape(-1)  # wrist cam looks up (+z)
    views = jit_render(*to_mjx(model, data))
    miss = np.asarray(views.seg[1]) < 0
    assert miss.mean() > 0.9
    assert np.all(np.asarray(views.depth_mm[1])[miss] == 0) and np.all(np.asarray(views.rgb[1])[miss] == 0)


def test_bad_input_raises():
    model, data = make_scene(0)
    m, d = mjx.put_model(model), mjx.put_data(model, data)
    with pytest.raises(ValueError, match="cameras"):
        render.render_views(m, d, cameras=("nope",))
    with pytest.raises(ValueError, match="geom_rgba"):
        render.render_views(m, d, geom_rgba=jnp.zeros((3, 4)))


def test_matches_opengl(jit_render):
    """vs mujoco.Renderer (shadows, MSAA off): seg agrees on >= 99.9% of pixels, depth within 1 mm
    on >= 99.9%."""
    gl = _gl_renderer_or_skip()
    for seed in range(3):
        model, data = make_scene(seed)
        views = jit_render(*to_mjx(model, data))
        with gl(model, H, W) as r:
            r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
            for c, name in enumerate(VIEW_NAMES):
                r.update_scene(data, camera=name)
                r.enable_segmentation_rendering()
                seg_gl = r.render()
                seg_gl = np.where(seg_gl[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), seg_gl[..., 0], -1)
                r.enable_depth_rendering()
                depth_gl = r.render().astype(np.float64)
                r.disable_depth_rendering()
                far = model.vis.map.zfar * model.stat.extent
                depth_gl = np.where(depth_gl < 0.999 * far, depth_gl, 0.0)
                seg = np.asarray(views.seg[c])
                assert np.mean(seg == seg_gl) >= 0.999, (seed, name, np.mean(seg == seg_gl))
                err = np.abs(np.asarray(views.depth[c], np.float64) - depth_gl)
                assert np.mean(err <= 1e-3) >= 0.999, (seed, name, np.mean(err <= 1e-3))


def _gl_renderer_or_skip():
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 8, 8).close()
    except Exception as e:  # noqa: BLE001 -- any GL failure means no usable GL library here
        pytest.skip(f"no OpenGL (MUJOCO_GL={os.environ['MUJOCO_GL']}): {type(e).__name__}: {e}; "
                    "install Debian libegl1 libegl-mesa0 (egl) or libosmesa6 (osmesa)")
    return mujoco.Renderer


def _shade_reference(model, data, cam, seg, depth) -> np.ndarray:
    """float64 NumPy colour of every pixel of one camera: geom rgb x (headlight + model lights).

    The renderer's shading model (module docstring): ambient 0.1 + diffuse 0.4 |cos| along the view
    ray, plus each light's diffuse (channel mean) x max(n . to_light, 0) and its ambient, with n the
    analytic outward normal of the hit geom turned to face the camera.
    """
    K, T = (np.asarray(x, np.float64) for x in render.camera_calibration(model, data))
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    ray_cam = np.stack([(u - K[cam, 0, 2]) / K[cam, 0, 0], (v - K[cam, 1, 2]) / K[cam, 1, 1],
                        np.ones_like(u)], -1)
    ray = ray_cam @ T[cam, :3, :3].T  # world, camera-frame z = 1
    hit = T[cam, :3, 3] + depth[..., None] * ray
    out = np.zeros((H, W, 3))
    for (r, c), g in np.ndenumerate(seg):
        if g < 0:
            continue
        R, x = data.geom_xmat[g].reshape(3, 3), data.geom_xpos[g]
        size, local = model.geom_size[g], R.T @ (hit[r, c] - x)
        kind = model.geom_type[g]
        if kind == mujoco.mjtGeom.mjGEOM_PLANE:
            n = np.array([0.0, 0.0, 1.0])
        elif kind == mujoco.mjtGeom.mjGEOM_BOX:
            q = np.abs(local) / size
            n = np.where(q >= q.max(), np.sign(local), 0.0)
        elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
            n = local - np.array([0, 0, np.clip(local[2], -size[1], size[1])])
        elif kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
            n = local / size**2
        else:  # sphere
            n = local
        n = R @ n
        n /= np.linalg.norm(n)
        d = ray[r, c] / np.linalg.norm(ray[r, c])
        if n @ d > 0:
            n = -n
        light = 0.1 + 0.4 * abs(n @ d)
        for k in range(model.nlight):
            to = -model.light_dir[k] if model.light_type[k] == mujoco.mjtLightType.mjLIGHT_DIRECTIONAL \
                else model.light_pos[k] - hit[r, c]
            light += model.light_diffuse[k].mean() * max(n @ to / np.linalg.norm(to), 0.0)
            light += model.light_ambient[k].mean()
        out[r, c] = np.clip(model.geom_rgba[g, :3] * light, 0, 1) * 255
    return out


def test_rgb_matches_float64_shading_reference(jit_render):
    """Colour of every hit pixel within 1 level (uint8 rounding) of the float64 reference on >= 99.5% of
    pixels (box edges may pick a neighbouring face), misses black; for all three cameras."""
    model, data = make_scene(11)
    views = jit_render(*to_mjx(model, data))
    for cam in range(3):
        seg, depth = np.asarray(views.seg[cam]), np.asarray(views.depth[cam], np.float64)
        ref = _shade_reference(model, data, cam, seg, depth)
        diff = np.abs(np.asarray(views.rgb[cam], np.float64) - ref).max(-1)
        assert (diff <= 1.0).mean() >= 0.995, (cam, np.sort(diff.ravel())[-10:])
        assert np.all(np.asarray(views.rgb[cam])[seg < 0] == 0)
