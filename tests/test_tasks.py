"""benchmarks.tasks: success predicates at their metric thresholds, samplers, expert and random success."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.sim import env as E
from benchmarks.sim import sim_jit
from benchmarks.sim import world as W
from benchmarks.tasks import TASKS, make_env, pick_place, success_table, touch

_ENVS: dict = {}


def _env(task, config="clean"):
    """One env per (task, config) for the whole file, so each compiled reset / success is reused."""
    if (task, config) not in _ENVS:
        _ENVS[task, config] = make_env(task, config)
    return _ENVS[task, config]


def _env_state(task, config="clean", seed=0):
    env = _env(task, config)
    return env, _jitted(env, "reset", env.reset)(jax.random.PRNGKey(seed))


def _place(env, s, positions, held=None):
    """s with task objects at positions {obj: xyz} (at rest) and poses recomputed; held: {obj: arm}."""
    w = env.world
    qpos = s.data.qpos
    for i, p in positions.items():
        qpos = qpos.at[w.obj_qadr[i]:w.obj_qadr[i] + 3].set(jnp.asarray(p, jnp.float32))
    eq = s.data.eq_active
    for i, arm in (held or {}).items():
        eq = eq.at[w.weld[arm, list(w.graspable).index(i)]].set(True)
    d = s.data.replace(qpos=qpos, qvel=jnp.zeros_like(s.data.qvel), eq_active=eq)
    poses = _jitted(env, "poses", lambda d, p: E.poses(W.model_for(w.mjx_model, p), d))
    return s.replace(data=poses(d, s.params))


def _ok(env, s):
    return bool(_jitted(env, "success", lambda st: env.task.success(env.world, st))(s))


def _err(env, s):
    return float(_jitted(env, "goal_error", lambda st: env.task.goal_error(env.world, st))(s))


_JIT: dict = {}


def _jitted(env, name, fn):
    """One compiled function per (env, name): eager MJX kinematics would compile op by op."""
    return _JIT.setdefault((id(env), name), sim_jit(fn))


def test_touch_top_threshold_1cm():
    env, s = _env_state("touch_top", seed=4)
    top = np.asarray(env.task.top_centre(env.world, s))
    size = np.asarray(s.info["obj_size"][0])
    centre = np.asarray(s.data.xpos[env.world.obj_body[0]])
    np.testing.assert_allclose(top, centre + [0, 0, size[2]], atol=1e-6)
    assert top[2] == pytest.approx(2 * size[2], abs=1e-6)  # clean table top at z = 0
    for off, want in (((0.0095, 0, 0), True), ((0, 0.006, 0.007), True), ((0.0105, 0, 0), False),
                      ((0, 0, 0.0105), False)):
        pos = s.data.mocap_pos.at[env.world.palm_mocap[0]].set(jnp.asarray(top + off, jnp.float32))
        assert _ok(env, s.replace(data=s.data.replace(mocap_pos=pos))) is want, off
        assert _err(env, s.replace(data=s.data.replace(mocap_pos=pos))) == pytest.approx(np.linalg.norm(off),
                                                                                      abs=1e-6)
    assert touch.TOL == 0.01


def test_place_relative_threshold_2cm():
    env, s = _env_state("place_relative", seed=5)
    half = float(s.info["obj_size"][0, 2])
    tgt = np.asarray(s.data.xpos[env.world.obj_body[1], :2]) + pick_place.OFFSET
    on = lambda dx, dz=0.0: [tgt[0] + dx, tgt[1], half + dz]  # noqa: E731
    assert _ok(env, _place(env, s, {0: on(0.019)}))
    assert _err(env, _place(env, s, {0: on(0.019, 0.02)})) == pytest.approx(0.019, abs=1e-6)  # xy only
    assert not _ok(env, _place(env, s, {0: on(0.021)}))
    assert not _ok(env, _place(env, s, {0: on(0.0, 0.02)}))  # hovering, not on the table
    assert not _ok(env, _place(env, s, {0: on(0.0)}, held={0: 0}))  # still in the gripper


def test_stack_on_footprint_and_height():
    env, s = _env_state("stack_on", seed=6)
    size = np.asarray(s.info["obj_size"])
    assert 0.02 - 1e-6 <= 2 * size[1, 2] <= 0.06 + 1e-6  # base block height 2-6 cm
    b = np.asarray(s.data.xpos[env.world.obj_body[1]])
    top = b[2] + size[1, 2] + size[0, 2]
    assert _ok(env, _place(env, s, {0: [b[0], b[1], top]}))
    assert _ok(env, _place(env, s, {0: [b[0] + size[1, 0] - 1e-3, b[1], top + 0.009]}))
    off = _err(env, _place(env, s, {0: [b[0] + size[1, 0] - 1e-3, b[1], top + 0.009]}))
    assert off == pytest.approx(np.hypot(size[1, 0] - 1e-3, 0.009), abs=1e-6)
    assert not _ok(env, _place(env, s, {0: [b[0] + size[1, 0] + 1e-3, b[1], top]}))
    assert not _ok(env, _place(env, s, {0: [b[0], b[1] - size[1, 1] - 1e-3, top]}))
    assert not _ok(env, _place(env, s, {0: [b[0], b[1], top + 0.011]}))


def test_rank_by_size_order_line_gap():
    env, s = _env_state("rank_by_size", seed=7)
    half = np.asarray(s.info["obj_size"][:, 2])
    order = np.argsort(half)  # smallest first -> leftmost (largest y)
    ys = {int(order[k]): 0.15 - 0.07 * k for k in range(3)}
    line = {i: [-0.1, ys[i], half[i]] for i in range(3)}
    assert _ok(env, _place(env, s, line))
    slots = {int(order[k]): [pick_place.RANK_SLOTS_X, pick_place.RANK_SLOTS_Y[k], half[order[k]]]
             for k in range(3)}
    want = np.mean([np.linalg.norm(np.subtract(line[i], slots[i])) for i in range(3)])
    assert _err(env, _place(env, s, line)) == pytest.approx(want, abs=1e-6)
    assert _err(env, _place(env, s, slots)) == pytest.approx(0.0, abs=1e-6)  # the expert's line
    swapped = dict(line)
    swapped[int(order[0])], swapped[int(order[2])] = ([-0.1, ys[int(order[2])], half[order[0]]],
                                                      [-0.1, ys[int(order[0])], half[order[2]]])
    assert not _ok(env, _place(env, s, swapped))
    # middle cube 2.5 cm off the line: |x - mean x| = 1.67 cm > 1.5 cm
    bent = {**line, int(order[1]): [-0.1 + 0.025, ys[int(order[1])], half[order[1]]]}
    assert not _ok(env, _place(env, s, bent))
    # middle cube 5.5 cm from the smallest: below the 6 cm gap
    close = {**line, int(order[1]): [-0.1, ys[int(order[0])] - 0.055, half[order[1]]]}
    assert not _ok(env, _place(env, s, close))


def test_handover_target_square():
    env, s = _env_state("handover", seed=8)
    half = float(s.info["obj_size"][0, 2])
    tgt = np.asarray(s.data.mocap_pos[env.world.marker_mocap[0], :2])
    assert _ok(env, _place(env, s, {0: [tgt[0] + 0.024, tgt[1] - 0.024, half]}))
    assert _err(env, _place(env, s, {0: [tgt[0] + 0.024, tgt[1] - 0.024, half]})) == pytest.approx(
        0.024 * np.sqrt(2), abs=1e-6)
    assert not _ok(env, _place(env, s, {0: [tgt[0] + 0.026, tgt[1], half]}))
    assert not _ok(env, _place(env, s, {0: [tgt[0], tgt[1], half]}, held={0: 1}))


def _radius(shape, size):
    return {"box": np.hypot(size[0], size[1]), "sphere": size[0], "capsule": size[0] + size[1]}[shape]


FAST = ("touch_top", "rank_by_size")  # the rest run with -m slow (each config compiles a reset)


@pytest.mark.parametrize("task", [t if t in FAST else pytest.param(t, marks=pytest.mark.slow)
                                  for t in sorted(TASKS)])
def test_samplers_on_table_disjoint_and_not_yet_solved(task):
    """Committed seeds, both configs: objects rest on the table, footprints are disjoint, start != success."""
    for config in ("clean", "randomized"):
        seeds = success_table.load_seeds(task, config)
        assert len(seeds) == 20
        outs = [_env_state(task, config, x) for x in seeds]  # unbatched: compiles faster than vmap
        env, w = outs[0][0], outs[0][0].world
        assert not any(_ok(env, o[1]) for o in outs)
        states = jax.tree.map(lambda *x: np.stack(x), *[o[1] for o in outs])
        shapes = [o.shape for o in w.spec.objects]
        shapes += [W.DISTRACTOR_SHAPES[i % 3] for i in range(w.dis_body.size)]
        geoms = np.concatenate([w.obj_geom, w.dis_geom]).astype(int)
        bodies = np.concatenate([w.obj_body, w.dis_body]).astype(int)
        for b in range(len(seeds)):
            z0 = float(states.info["table_z"][b])
            size = np.asarray(states.params.geom_size[b])[geoms]
            pos = np.asarray(states.data.xpos[b])[bodies]
            live = pos[:, 2] > z0 - 0.5  # parked distractors wait 2 m below
            half_h = [s[2] if sh == "box" else s[0] for sh, s in zip(shapes, size, strict=True)]
            np.testing.assert_allclose(pos[live, 2] - z0, np.asarray(half_h)[live], atol=1e-5)
            r = np.array([_radius(sh, s) for sh, s in zip(shapes, size, strict=True)])
            idx = np.nonzero(live)[0]
            for i in idx:
                for j in idx[idx > i]:
                    assert np.linalg.norm(pos[i, :2] - pos[j, :2]) > r[i] + r[j], (b, i, j)


@pytest.mark.slow
@pytest.mark.long  # hundreds of simulated episodes: `make test-long`, by hand (not CI's 90 minutes)
def test_touch_top_expert_succeeds_and_random_fails_on_committed_seeds():
    for config in ("clean", "randomized"):
        seeds = success_table.load_seeds("touch_top", config)[:3]
        expert, rand = success_table.evaluate("touch_top", config, seeds)
        assert expert.tolist() == [True] * 3 and rand.tolist() == [False] * 3


@pytest.mark.slow
@pytest.mark.long  # the expert and a random policy over every committed seed: `make test-long`, by hand
@pytest.mark.parametrize("task", sorted(TASKS))
def test_success_table_expert_95_random_5(task):
    """The README table: expert >= 95 %, random <= 5 % on all 20 committed seeds of both configs."""
    for config in ("clean", "randomized"):
        expert, rand = success_table.evaluate(task, config, success_table.load_seeds(task, config))
        assert expert.mean() >= 0.95 and rand.mean() <= 0.05, (config, expert, rand)
