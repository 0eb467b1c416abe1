"""benchmarks.sim.world / env: model structure, camera poses, randomisation, weld grasp, chunk execution."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from benchmarks.sim import env as E
from benchmarks.sim import sim_jit
from benchmarks.sim import world as W
from benchmarks.tasks import TASKS, make_env
from graft_jax.contract import VIEW_NAMES


@pytest.fixture(scope="module")
def place_env():
    """place_relative, clean, with its compiled batched reset and 5-step chunk executor (shared: compiles
    dominate this file's time)."""
    env = make_env("place_relative", "clean")
    resets = sim_jit(jax.vmap(env.reset))
    run = sim_jit(lambda s, c: E.execute_chunk(env, s, c, 5))
    return env, resets, run


def _first(batch):
    return jax.tree.map(lambda x: x[0], batch)


@pytest.mark.parametrize("task", sorted(TASKS))
def test_world_structure(task):
    """Cameras named in openpi order, one material on every geom, only ray-able, MJX-collidable shapes."""
    for randomized in (False, True):
        w = W.build(TASKS[task].world_spec(randomized))
        m = w.mj_model
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_CAMERA, i) for i in range(m.ncam)]
        assert names == list(VIEW_NAMES)
        assert m.nmat == 1 and np.all(m.geom_matid == 0)
        allowed = {mujoco.mjtGeom.mjGEOM_BOX, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_CAPSULE}
        assert set(m.geom_type.tolist()) <= {int(g) for g in allowed}
        assert np.all(m.geom_contype[w.robot_geom] == 0) and np.all(m.geom_conaffinity[w.robot_geom] == 0)
        assert w.weld.shape == (2, w.graspable.size)
        assert w.dis_body.size == (3 if randomized else 0)
        assert w.control_dt == pytest.approx(0.05)  # 20 Hz


def test_camera_poses_closed_form():
    """Overhead looks straight down (image right = -y, up = +x); wrists pitch 25 deg forward (+x)."""
    w = W.build(TASKS["touch_top"].world_spec(False))
    d = mujoco.MjData(w.mj_model)
    mujoco.mj_forward(w.mj_model, d)
    R = d.cam_xmat[0].reshape(3, 3)
    np.testing.assert_allclose(R, [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-9)
    np.testing.assert_allclose(d.cam_xpos[0], W.OVERHEAD_POS, atol=1e-12)
    a = np.deg2rad(W.WRIST_PITCH_DEG)
    for c in (1, 2):
        look = -d.cam_xmat[c].reshape(3, 3)[:, 2]  # MuJoCo cameras look along -z
        np.testing.assert_allclose(look, [np.sin(a), 0, -np.cos(a)], atol=1e-9)
        palm = d.xpos[w.mj_model.cam_bodyid[c]]
        np.testing.assert_allclose(d.cam_xpos[c] - palm, W.WRIST_CAM_POS, atol=1e-12)


@pytest.mark.slow
def test_randomized_changes_table_camera_colours_and_clean_does_not(place_env):
    keys = jax.random.split(jax.random.PRNGKey(3), 6)
    for config in ("clean", "randomized"):
        if config == "clean":
            env, resets, _ = place_env
        else:
            env = make_env("place_relative", config)
            resets = sim_jit(jax.vmap(env.reset))
        s = resets(keys)
        w = env.world
        table_top = np.asarray(s.data.mocap_pos[:, w.table_mocap, 2]) + W.TABLE_HALF[2]
        np.testing.assert_allclose(table_top, np.asarray(s.info["table_z"]), atol=1e-6)
        cam = np.asarray(s.data.cam_xpos[:, 0])
        cam_mat = np.asarray(s.data.cam_xmat[:, 0])
        rgba = np.asarray(s.params.geom_rgba)
        light = np.asarray(s.params.light_dir)
        if config == "clean":
            assert np.all(table_top == 0.0)
            np.testing.assert_allclose(cam, np.broadcast_to(W.OVERHEAD_POS, cam.shape), atol=1e-6)
            assert np.all(rgba == rgba[0]) and np.all(light == light[0])
            assert not np.any(np.asarray(s.data.eq_active))  # no grasp, no parked distractor
        else:
            assert np.all(np.abs(table_top) <= 0.05) and np.ptp(table_top) > 0.01
            off = cam - np.array(W.OVERHEAD_POS)
            assert np.all(np.abs(off) <= 0.03 + 1e-6) and np.ptp(off[:, 0]) > 0.005
            # rotation jitter: angle between optical axes of two worlds, <= 2 x 2.5 deg x sqrt(3)
            z = cam_mat.reshape(-1, 3, 3)[:, :, 2]
            ang = np.degrees(np.arccos(np.clip(z @ z[0], -1, 1)))
            assert np.max(ang) > 0.3 and np.max(ang) < 2 * 2.5 * np.sqrt(3) + 1e-3
            assert np.ptp(rgba[:, w.obj_geom, :3], axis=0).min() > 0.01
            assert np.ptp(rgba[:, w.table_geom, 0]) > 0.01 and np.ptp(light[:, 0, 0]) > 0.01
            active = ~np.asarray(s.data.eq_active[:, w.dis_eq])  # parked distractors keep their weld on
            assert np.all((active.sum(1) >= 1) & (active.sum(1) <= 3))
            dz = np.asarray(s.data.xpos[:, w.dis_body, 2]) - table_top[:, None]
            assert np.all(np.where(active, (dz > 0.005) & (dz < 0.03), dz < -1.0))


@pytest.mark.slow
def test_weld_grasp_holds_while_closed_and_releases_on_open(place_env):
    """Close on the cube, lift 10 cm: it follows within 5 mm; open: it drops back to the table."""
    env, resets, run = place_env
    w = env.world
    s = _first(resets(jax.random.split(jax.random.PRNGKey(11), 6)))
    cube = np.asarray(s.data.xpos[w.obj_body[0]])
    half = float(s.info["obj_size"][0, 2])
    right = np.asarray(s.obs["state"][4:7])

    def act(p, g, chunks):  # chunks x 5 control steps towards p with grip g
        nonlocal s
        chunk = jnp.tile(jnp.asarray(np.concatenate([p, [g], right, [0.0]]), jnp.float32), (6, 1))
        for _ in range(chunks):
            s, _ = run(s, chunk)

    act(cube, 0.0, 5)  # reach the cube centre, open (<= 0.5 m at 2.5 cm per step)
    np.testing.assert_allclose(np.asarray(s.obs["state"][:3]), cube, atol=1e-5)
    assert not bool(s.data.eq_active[w.weld[0, 0]])
    act(cube, 1.0, 1)
    assert bool(s.data.eq_active[w.weld[0, 0]]) and float(s.grip[0]) == 1.0
    lift = cube + np.array([0.0, 0.0, 0.1])
    act(lift, 1.0, 2)
    held = np.asarray(s.data.xpos[w.obj_body[0]])
    assert np.linalg.norm(held - lift) < 0.005
    act(lift, 0.0, 2)
    assert not bool(s.data.eq_active[w.weld[0, 0]])
    fallen = np.asarray(s.data.xpos[w.obj_body[0]])
    assert abs(fallen[2] - half) < 0.003 and np.linalg.norm(fallen[:2] - cube[:2]) < 0.01


@pytest.mark.slow  # compiles MJX's reset and a 5-step chunk (test_gym_env's check_env steps MJX in make test)
def test_speed_limit_and_workspace_clip(place_env):
    env, resets, run = place_env
    s = _first(resets(jax.random.split(jax.random.PRNGKey(0), 6)))
    start = np.asarray(s.obs["state"])
    far = np.array([0.3, -0.4, 0.0, 0.0, 0.3, 0.4, 1.0, 0.0], np.float32)  # both arms across the middle
    chunk = jnp.tile(jnp.asarray(far), (6, 1))
    s2, rec = run(s, chunk)
    path = np.concatenate([start[None], np.asarray(rec["state"][1:]), np.asarray(s2.obs["state"])[None]])
    moved = np.linalg.norm(np.diff(path, axis=0)[:, :3], axis=1)
    np.testing.assert_allclose(moved, E.MAX_SPEED * env.world.control_dt, rtol=1e-4)  # 2.5 cm per step
    assert np.asarray(rec["state"]).shape == (5, 8) and int(s2.t) == 5
    for _ in range(7):
        s2, _ = run(s2, chunk)
    st = np.asarray(s2.obs["state"])
    np.testing.assert_allclose(st[:3], [0.3, -0.05, 0.005], atol=1e-5)  # left arm stops at y = -0.05
    np.testing.assert_allclose(st[4:7], [0.3, 0.05, 0.4], atol=1e-5)
    with pytest.raises(ValueError, match="n_exec"):
        E.execute_chunk(env, s2, jnp.zeros((4, 8)), 5)
    with pytest.raises(ValueError, match="chunk"):
        E.execute_chunk(env, s2, jnp.zeros((4, 7)), 2)
    with pytest.raises(ValueError, match="task"):
        make_env("no_such_task")
    with pytest.raises(ValueError, match="config"):
        make_env("touch_top", "dirty")
    # the registry's default config (each task's default_config) is the clean one for every task
    assert {t.default_config for t in TASKS.values()} == {"clean"}
    assert make_env("touch_top").randomized is False


_BATCH64_STEP = """
import jax, numpy as np
from benchmarks.sim import env as E, sim_jit
from benchmarks.tasks import make_env
env = make_env("touch_top", "randomized")
s = jax.block_until_ready(sim_jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), 64)))
print("reset", flush=True)
step = sim_jit(jax.vmap(lambda s: env.step(s, s.obs["state"] + 0.01)))
for i in range(2):
    s = jax.block_until_ready(step(s))
    print("step", i, flush=True)
print("ok", int(s.t.min()), bool(np.isfinite(np.asarray(s.data.qpos)).all()))
"""


@pytest.mark.slow
def test_batch64_step_returns_under_sim_jit():
    """jit(vmap(env.step)) over 64 worlds runs: plain jax.jit compiled it, then slept forever on this
    2-core CPU (XLA:CPU YNNPACK fusions; benchmarks.sim.sim_jit turns them off). A subprocess, so a
    regression fails on the timeout (saying the last stage reached) instead of hanging the suite. It returns
    in about 30 s on a quiet machine; the generous limit only tells a hang from a loaded machine (240 s was
    too short beside a second test process and a training job)."""
    import os
    import subprocess
    import sys

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": root}
    try:
        out = subprocess.run([sys.executable, "-c", _BATCH64_STEP], env=env, capture_output=True, text=True,
                             timeout=900)
    except subprocess.TimeoutExpired as e:
        reached = (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        pytest.fail(f"batch-64 reset/step did not return in 900 s; output so far: {reached[-500:]!r}")
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-3:] == ["ok", "2", "True"]


def test_wide_camera_probe_config_moves_only_the_overhead_camera_further():
    """randomized_wide_camera (issue 38, step 3's probe) is Randomized with the overhead camera jittered up to
    PROBE_CONFIGS' bounds: the same scene draws (table, layout, distractors, colours) as Randomized for the
    same key, the camera offset within +-0.10 m per axis and beyond Randomized's 0.03 somewhere, its tilt
    within 2 x 10 deg x sqrt(3) between two worlds."""
    from benchmarks.tasks import PROBE_CONFIGS

    shift, tilt = PROBE_CONFIGS["randomized_wide_camera"]["camera_jitter"]
    keys = jax.random.split(jax.random.PRNGKey(5), 16)
    wide_env, base_env = make_env("touch_top", "randomized_wide_camera"), make_env("touch_top", "randomized")
    assert wide_env.randomized and wide_env.camera_jitter == (shift, tilt) == (0.10, 10.0)
    assert wide_env.fovy_jitter == 0.0
    wide, base = (sim_jit(jax.vmap(e.reset))(keys) for e in (wide_env, base_env))
    np.testing.assert_array_equal(np.asarray(wide.data.qpos), np.asarray(base.data.qpos))
    np.testing.assert_array_equal(np.asarray(wide.params.geom_rgba), np.asarray(base.params.geom_rgba))
    assert np.all(np.asarray(wide.params.cam_fovy)[:, 0] == W.OVERHEAD_FOVY)
    off = np.asarray(wide.data.cam_xpos[:, 0]) - np.array(W.OVERHEAD_POS)
    assert np.all(np.abs(off) <= shift + 1e-6) and np.abs(off).max() > 0.03 + 0.02
    z = np.asarray(wide.data.cam_xmat[:, 0]).reshape(-1, 3, 3)[:, :, 2]
    ang = np.degrees(np.arccos(np.clip(z @ z[0], -1, 1)))
    assert np.max(ang) > 2 * 2.5 * np.sqrt(3) and np.max(ang) < 2 * tilt * np.sqrt(3) + 1e-3
    with pytest.raises(ValueError, match="config: expected one of"):
        make_env("touch_top", "wide")


def test_geometry_probe_config_varies_the_overhead_field_of_view_and_the_pixels_follow_it():
    """randomized_geometry (issue 38, step 3): Randomized's scenes with the overhead camera moved up to
    0.12 m / 12 deg and its fovy drawn within 45 +- 8 deg per episode; the wrist cameras keep theirs. The
    rendered depth and camera_calibration's K agree with the drawn fovy: every table pixel of the overhead
    view back-projects (X = T [d K^-1 [u, v, 1]; 1], float64) onto the table top, z = table_z, to 1 mm,
    which a K from the nominal 45 deg misses on the worlds whose fovy moved by more than a few degrees."""
    from benchmarks.sim import render as R
    from benchmarks.tasks import PROBE_CONFIGS

    cfg = PROBE_CONFIGS["randomized_geometry"]
    env, base_env = make_env("touch_top", "randomized_geometry"), make_env("touch_top", "randomized")
    assert (env.camera_jitter, env.fovy_jitter) == (cfg["camera_jitter"], cfg["fovy_jitter"])
    assert (env.camera_jitter, env.fovy_jitter) == ((0.12, 12.0), 8.0)
    keys = jax.random.split(jax.random.PRNGKey(7), 8)
    geo, base = (sim_jit(jax.vmap(e.reset))(keys) for e in (env, base_env))
    np.testing.assert_array_equal(np.asarray(geo.data.qpos), np.asarray(base.data.qpos))
    np.testing.assert_array_equal(np.asarray(geo.params.geom_rgba), np.asarray(base.params.geom_rgba))
    fovy = np.asarray(geo.params.cam_fovy)
    np.testing.assert_array_equal(fovy[:, 1:], np.asarray(base.params.cam_fovy)[:, 1:])
    assert np.all(np.abs(fovy[:, 0] - W.OVERHEAD_FOVY) <= 8.0 + 1e-4) and np.ptp(fovy[:, 0]) > 4.0

    def overhead(state):
        m = W.model_for(env.world.mjx_model, state.params)
        v = R.render_views(m, state.data, cameras=("overhead",))
        K, T = R.camera_calibration(m, state.data, cameras=("overhead",))
        return v.depth[0], v.seg[0], K[0], T[0]

    depth, seg, K, T = (np.asarray(x, np.float64) for x in sim_jit(jax.vmap(overhead))(geo))
    table_z = np.asarray(geo.info["table_z"], np.float64)
    h, w = depth.shape[1:]
    uv1 = np.stack([*np.meshgrid(np.arange(w), np.arange(h)), np.ones((h, w))], -1).reshape(-1, 3)
    f45 = (h / 2) / np.tan(np.deg2rad(W.OVERHEAD_FOVY) / 2)

    def table_points(i, table, focal):  # world points of world i's table pixels through a K of this focal
        Kinv = np.linalg.inv(np.array([[focal, 0, K[i, 0, 2]], [0, focal, K[i, 1, 2]], [0, 0, 1]]))
        cam = (uv1[table] @ Kinv.T) * depth[i].reshape(-1)[table, None]
        return cam @ T[i, :3, :3].T + T[i, :3, 3]

    for i in range(len(keys)):
        f = (h / 2) / np.tan(np.deg2rad(fovy[i, 0]) / 2)
        np.testing.assert_allclose(K[i, 0, 0], f, rtol=1e-5)
        table = (seg[i].reshape(-1) == env.world.table_geom) & (depth[i].reshape(-1) > 0)
        assert table.sum() > 0.5 * h * w
        np.testing.assert_allclose(table_points(i, table, f)[:, 2], table_z[i], atol=1e-3)
        if abs(fovy[i, 0] - W.OVERHEAD_FOVY) > 3.0:
            assert np.abs(table_points(i, table, f45)[:, 2] - table_z[i]).max() > 5e-3
