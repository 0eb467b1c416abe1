"""The metric task variants (issue 38, step 3): RankBySize(metric=True), PlaceRelative(metric=True).

The defaults stay bitwise (golden samples from the commit before the variants), the variants' samplers keep
their promises (float64 NumPy references: pixel size ranks the metric cubes by chance, the 1 cm tolerance),
and the scripted experts solve them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from benchmarks.sim import sim_jit
from benchmarks.sim import world as W
from benchmarks.sim.task import _quat_from_rotvec
from benchmarks.tasks import metric_variants as M
from benchmarks.tasks import pick_place as P
from benchmarks.tasks import success_table
from tests.test_tasks import _place  # objects set at rest, poses recomputed (one compile per env)

# sample(PRNGKey(11), table_z=0.031) of the default tasks, before the metric variants existed (b96105c)
GOLDEN = {
    "rank_by_size": (
        [[0.06455390900373459, 0.27338331937789917, 0.04413498193025589],
         [0.16929732263088226, 0.04361659660935402, 0.048701636493206024],
         [0.0667061060667038, 0.16563691198825836, 0.054657675325870514]],
        [0.013134983368217945, 0.017701636999845505, 0.023657677695155144],
    ),
    "place_relative": (
        [[0.20880085229873657, 0.3298903703689575, 0.04789163917303085],
         [-0.1468033343553543, -0.012794855050742626, 0.05855429172515869]],
        [0.016891637817025185, 0.027554292231798172],
    ),
}


@pytest.mark.parametrize("task", [P.RankBySize(), P.PlaceRelative()], ids=lambda t: t.name)
def test_defaults_sample_bitwise_as_before(task):
    lay = task.sample(jax.random.PRNGKey(11), jnp.float32(0.031))
    pos, half_z = GOLDEN[task.name]
    assert np.asarray(lay.obj_pos).tolist() == pos
    assert np.asarray(lay.obj_size)[:, 2].tolist() == half_z
    assert len(task.world_spec(True).objects) == len(pos)
    assert task.metric is False


def test_defaults_thresholds_and_carry_unchanged():
    assert P.PlaceRelative().tol == P.PLACE_TOL == 0.02
    assert P.PlaceRelative(metric=True).tol == P.PLACE_TOL_METRIC <= 0.01


@pytest.mark.parametrize("cls", [P.RankBySize, P.PlaceRelative])
def test_metric_must_be_a_bool(cls):
    with pytest.raises(ValueError, match="metric"):
        cls(metric=1)


def test_variant_env_refuses_unknown_names():
    with pytest.raises(ValueError, match="task"):
        M.variant_env("stack_on", "clean")
    with pytest.raises(ValueError, match="config"):
        M.variant_env("rank_by_size", "randomized_wide_camera")


def _metric_layouts(n=4000, randomized=True):
    lay, tz = M.sample_layouts(P.RankBySize(metric=True), n, randomized, seed=3)
    return lay, tz


def test_rank_metric_layout_is_buildable():
    """Cube i rests on pedestal i (objects 3 + i) at a top in METRIC_PEDESTAL_TOP, inside its footprint;
    pedestals are disjoint; sides are distinct by the sampled ratio steps; the carried cube clears them."""
    lay, tz = _metric_layouts()
    pos, size = lay["obj_pos"], lay["obj_size"]
    cube, ped = pos[:, :3], pos[:, 3:]
    h, foot, ped_h = size[:, :3, 2], size[:, 3:, 0], size[:, 3:, 2]
    top = ped[..., 2] + ped_h - tz[:, None]
    lo, hi = P.METRIC_PEDESTAL_TOP
    assert np.all(top >= lo - 1e-6) and np.all(top <= hi + 1e-6)
    np.testing.assert_allclose(ped[..., 2] - ped_h, np.repeat(tz[:, None], 3, 1), atol=1e-6)  # on the table
    np.testing.assert_allclose(cube[..., 2] - h, ped[..., 2] + ped_h, atol=1e-6)  # cubes on their pedestals
    np.testing.assert_array_equal(cube[..., :2], ped[..., :2])
    assert np.all(foot > h + 0.005)
    np.testing.assert_allclose(size[:, :3, 0], h)  # cubes
    for i, j in [(0, 1), (0, 2), (1, 2)]:  # axis-aligned footprints apart
        gap = np.abs(ped[:, i, :2] - ped[:, j, :2]) - (foot[:, i] + foot[:, j])[:, None]
        assert np.all(gap.max(-1) > 0.005)
    ratio = np.diff(np.log(np.sort(h, -1)), axis=-1)
    assert np.all(ratio >= np.log1p(P.METRIC_STEP[0]) - 1e-5)
    assert np.all(ratio <= np.log1p(P.METRIC_STEP[1]) + 1e-5)
    # a held cube (bottom at carry - its half side) passes 1 cm above every cube top
    assert P.METRIC_CARRY_Z - h.max() - (top + 2 * h).max() > 0.01


def test_rank_metric_apparent_sizes_follow_an_independent_order():
    """Float64 reference of the sampler's construction: under the nominal camera (table_z known to the
    sampler) the apparent sizes s / (D - top - s) are evenly spaced in log and their order is independent
    of the size order (every one of the 6 relative orders about equally often)."""
    lay, tz = _metric_layouts(randomized=True)
    h = lay["obj_size"][:, :3, 2]
    top = lay["obj_pos"][:, :3, 2] + h - tz[:, None]
    g = 2 * h / (W.OVERHEAD_POS[2] - tz[:, None] - top)
    spacing = np.diff(np.log(np.sort(g, -1)), axis=-1)
    np.testing.assert_allclose(spacing[:, 0], spacing[:, 1], rtol=1e-3)
    assert spacing.min() > 0.01  # apart in apparent size: no ties for jitter alone to break
    rel = np.argsort(np.argsort(g, -1), -1)[np.arange(len(h))[:, None], np.argsort(h, -1)]
    codes = rel @ np.array([9, 3, 1])
    counts = np.bincount(codes, minlength=27)[np.unique(codes)]
    assert len(counts) == 6 and counts.min() > 0.8 * len(h) / 6


@pytest.mark.parametrize("randomized", [False, True])
def test_pixel_size_ranks_default_cubes_always_and_metric_cubes_by_chance(randomized):
    """The pinhole model over the tasks' own samplers: apparent pixel size gives the default's size order in
    every episode (one table per episode scales all cubes alike) and the metric variant's in 1 of 6."""
    d = M.rank_cue_accuracy(False, randomized, n=6000)
    m = M.rank_cue_accuracy(True, randomized, n=6000)
    assert d["pixel_rank_full"] == 1.0 and d["pixel_rank_pairs"] == 1.0
    se = np.sqrt(1 / 6 * 5 / 6 / 6000)
    assert abs(m["pixel_rank_full"] - 1 / 6) < 4 * se, m
    assert abs(m["pixel_rank_pairs"] - 0.5) < 0.03, m
    # depth alone is no ruler either (within a few points of chance, either way round)
    assert max(m["nearer_larger_full"], m["farther_larger_full"]) < 0.3, m


def test_camera_model_matches_mujoco():
    """camera_pose (mount position, rotation vector) gives MuJoCo's cam_xpos / cam_xmat of the overhead
    camera for the mount pose initial_world writes, and project() is the fovy pinhole."""
    m = W.build_spec(P.RankBySize().world_spec(False)).compile()
    d = mujoco.MjData(m)
    mount = m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "overhead_mount")]
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "overhead")
    for pos, rv in [((0.0, 0.0, 0.95), (0.0, 0.0, 0.0)), ((0.02, -0.03, 0.97), (0.03, -0.04, 0.02)),
                    ((-0.1, 0.05, 0.9), (-0.17, 0.1, 0.15))]:
        d.mocap_pos[mount] = pos
        d.mocap_quat[mount] = np.asarray(_quat_from_rotvec(jnp.asarray(rv, jnp.float32)))
        mujoco.mj_forward(m, d)
        p, r = M.camera_pose(pos, rv)
        np.testing.assert_allclose(p, d.cam_xpos[cam], atol=1e-6)
        np.testing.assert_allclose(r, d.cam_xmat[cam].reshape(3, 3), atol=1e-6)
    # a point on the edge of the vertical field of view lands half an image height from the centre
    p, r = M.camera_pose((0.0, 0.0, 0.95), (0.0, 0.0, 0.0))
    z = 0.95
    edge = p + r @ np.array([0.0, z * np.tan(np.deg2rad(m.cam_fovy[cam]) / 2), -z])
    uv = M.project(edge[None, None], p[None], r[None], M.focal_px())
    np.testing.assert_allclose(uv[0, 0], [0.0, M.IMAGE_HW[0] / 2], atol=1e-9)


def test_place_offset_cue_reference():
    """Under the nominal camera a fixed image offset is exact; under Randomized its error stays below 1 cm
    (table +-5 cm and camera +-3 cm move the scale by at most ~9 %), under the wide-camera jitter it passes
    1 cm far less often: the 1 cm tolerance rewards metric geometry once the camera moves."""
    clean = M.offset_cue_accuracy(True, False, n=2000)
    assert clean["within_tol"] == 1.0 and clean["max_err_m"] < 1e-9
    rnd = M.offset_cue_accuracy(True, True, n=4000)
    assert 0.001 < rnd["mean_err_m"] < 0.01
    wide = M.offset_cue_accuracy(True, True, n=4000, jitter=M.WIDE_JITTER)
    assert wide["mean_err_m"] > 2 * rnd["mean_err_m"] and wide["within_tol"] < rnd["within_tol"]


# ---- success predicates and the expert (env compiles) ----------------------------------------------------

_ENVS: dict = {}


def _env_state(task, config="clean", seed=0):
    if (task, config) not in _ENVS:
        env = M.variant_env(task, config)
        _ENVS[task, config] = (env, sim_jit(env.reset), sim_jit(lambda s: env.task.success(env.world, s)))
    env, reset, ok = _ENVS[task, config]
    return env, reset(jax.random.PRNGKey(seed)), ok


def test_place_relative_metric_threshold_1cm():
    env, s, ok = _env_state("place_relative", seed=5)
    half = float(s.info["obj_size"][0, 2])
    tgt = np.asarray(s.data.xpos[env.world.obj_body[1], :2]) + P.OFFSET
    on = lambda dx, dy=0.0: [tgt[0] + dx, tgt[1] + dy, half]  # noqa: E731
    assert bool(ok(_place(env, s, {0: on(0.0095)})))
    assert bool(ok(_place(env, s, {0: on(0.006, -0.007)})))
    assert not bool(ok(_place(env, s, {0: on(0.0105)})))  # inside the default's 2 cm, outside 1 cm
    assert not bool(ok(_place(env, s, {0: on(0.0, 0.0)}, held={0: 0})))


def test_rank_metric_success_needs_the_cubes_on_the_table():
    env, s, ok = _env_state("rank_by_size", seed=7)
    assert not bool(ok(s))
    half = np.asarray(s.info["obj_size"][:3, 2])
    order = np.argsort(half)
    line = {int(order[k]): [-0.12, 0.28 - 0.12 * k, half[order[k]]] for k in range(3)}
    assert bool(ok(_place(env, s, line)))
    swapped = dict(line)
    swapped[int(order[0])], swapped[int(order[2])] = ([-0.12, 0.04, half[order[0]]],
                                                      [-0.12, 0.28, half[order[2]]])
    assert not bool(ok(_place(env, s, swapped)))
    # the middle cube's slot is right, but it is lifted 2 cm (as if still on a pedestal)
    lifted = {**line, int(order[1]): [-0.12, 0.16, half[order[1]] + 0.02]}
    assert not bool(ok(_place(env, s, lifted)))


@pytest.mark.slow  # a vmapped expert rollout per config: minutes on 2 cores (batches of 4: larger ones
# stalled at 0 % CPU here, the XLA stall benchmarks.run.evaluate describes)
@pytest.mark.parametrize("task", ["rank_by_size", "place_relative"])
def test_metric_experts_succeed_random_fails(task):
    for config in ("clean", "randomized"):
        seeds = list(range(3_000_100, 3_000_104))
        expert, rand = success_table.evaluate(task, config, seeds, env=M.variant_env(task, config), batch=4)
        assert expert.tolist() == [True] * 4 and rand.tolist() == [False] * 4, (config, expert, rand)
