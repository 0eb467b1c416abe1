"""benchmarks.run.evaluate on a tiny trained checkpoint: all three bank modes on two committed seeds,
the preflight contract, and the report files with the table's numbers; a truncated checkpoint's refusal
is the last line the CLI prints."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from benchmarks import policy
from benchmarks.analysis import report
from benchmarks.run import evaluate as E
from benchmarks.tasks import batched_env
from graft_jax.modes import MODES


@pytest.mark.slow
def test_all_modes_on_two_seeds_and_report(checkpoints):
    tmp, base, graft = checkpoints
    seeds = E.load_seeds("touch_top", "clean")
    assert len(seeds) == 20 and len(E.load_seeds("touch_top", "randomized")) == 20
    pol = policy.load_policy(graft["run_dir"])
    assert pol.grafted and pol.meta["data_position"] == 2
    raw = {}
    for mode in [m for m in MODES if m != "base"]:  # the grafted modes
        raw[mode] = E.evaluate(
            pol,
            mode,
            ["touch_top"],
            ["clean"],
            num_seeds=2,
            num_steps=2,
            record_to=str(tmp / "episode.rrd") if mode == "graft" else None,
        )
        r = raw[mode]["clean"]["per_task"]["touch_top"]
        assert r["n"] == 2 and r["seeds"] == seeds[:2] and r["successes"] == sum(r["success"])
    raw["base"] = E.evaluate(
        policy.load_policy(base["run_dir"]), "base", ["touch_top"], ["clean"], num_seeds=2, num_steps=2
    )
    starts = [raw[m]["clean"]["per_task"]["touch_top"]["start_goal_error_cm"] for m in raw]
    assert all(s == starts[0] for s in starts) and min(starts[0]) > 1.0  # same seeds, same reset scene
    assert (tmp / "episode.rrd").stat().st_size > 10_000
    for m in raw:  # the report needs both configs; reuse clean as randomized for the file check
        raw[m]["randomized"] = raw[m]["clean"]
    paths = report.write_report(str(tmp / "report"), raw, {"title": "tiny"})
    data = json.loads(open(paths["results"]).read())
    for m in raw:
        k = raw[m]["clean"]["per_task"]["touch_top"]["successes"]
        assert data["summary"]["modes"][m]["clean"]["avg"] == pytest.approx(100 * k / 2)
        assert data["summary"]["modes"][m]["clean"]["avg_se"] == pytest.approx(report.binomial_se(k, 2))
    assert "| base -> graft |" in open(paths["report"]).read()


def _first_observation(n: int = 2):
    """(raw observation batch, reset state) of touch_top/clean's first n committed seeds."""
    import jax
    import jax.numpy as jnp

    sim = batched_env("touch_top", "clean", (72, 96))
    state = sim.reset(jnp.stack([jax.random.PRNGKey(s) for s in E.load_seeds("touch_top", "clean")[:n]]))
    raw = {k: np.asarray(v) for k, v in sim.observe(state).items()}
    raw["instruction"] = [sim.env.instruction] * n
    return raw, state


def test_evaluate_cli_refusal_of_a_truncated_checkpoint_is_the_last_line(truncated_base_run, tmp_path):
    """python -m benchmarks.run.evaluate --checkpoint on a base run with truncated array files: load_policy's
    refusal (before any simulator is built) is the last line of stderr, no read of orbax's after it."""
    from tests.test_invariant import refused_last

    run = truncated_base_run
    out = str(tmp_path / "e.json")
    refused_last(["benchmarks.run.evaluate", "--checkpoint", run, "--mode", "base", "--tasks", "touch_top",
                  "--config", "clean", "--num-seeds", "1", "--num-steps", "2", "--out", out], run, 0)
    assert not (tmp_path / "e.json").exists() and not (tmp_path / "e.json.partial").exists()


def test_preflight_fails_loudly(checkpoints):
    tmp, base, graft = checkpoints
    pol = policy.load_policy(graft["run_dir"])
    raw, state = _first_observation()
    table_z = np.asarray(state.info["table_z"])
    E.preflight(pol, "graft", raw, 4, table_z)  # the real contract passes
    swapped = dict(raw, T_cam_to_world=raw["T_cam_to_world"][:, [0, 2, 1]])
    with pytest.raises(RuntimeError, match="view order"):
        E.preflight(pol, "graft", swapped, 4, table_z)
    metres = dict(raw, depth_mm=(raw["depth_mm"] // 1000).astype(np.uint16))  # depth given in metres
    with pytest.raises(RuntimeError, match="depth preprocessing"):
        E.preflight(pol, "graft", metres, 4, table_z)
    with pytest.raises(RuntimeError, match="chunk sizes"):
        E.preflight(pol, "graft", raw, 99, table_z)
    with pytest.raises(ValueError, match="needs a grafted checkpoint"):
        E.evaluate(policy.load_policy(base["run_dir"]), "bank_off", ["touch_top"], ["clean"], num_seeds=2)


@pytest.mark.slow
def test_bank_off_actor_skips_the_backbone_and_acts_as_with_taps(checkpoints, monkeypatch):
    """bank_off banks are zero whatever the taps, so its actor never runs the backbone; its chunk equals,
    bitwise, the chunk that the same actor computes from the real taps."""
    import jax

    import hosts

    _, _, graft = checkpoints
    pol = policy.load_policy(graft["run_dir"])
    raw, _ = _first_observation()
    real_taps, _ = pol.frozen(raw["rgb"])
    calls = []
    monkeypatch.setattr(pol, "frozen", lambda rgb: calls.append(rgb.shape) or (real_taps, None))
    key = jax.random.PRNGKey(3)
    chunk, _ = policy.make_actor(pol, "bank_off", 2)(raw, key)
    assert calls == []  # no backbone
    policy.make_actor(pol, "graft", 2)(raw, key)
    assert calls == [raw["rgb"].shape]  # the graft mode does run it

    @jax.jit
    def with_taps(params, obs, key):  # make_actor's sampler, fed the real taps
        model = policy.merge(pol.graphdef, params)
        return hosts.sample_actions(model, obs, key, num_steps=2, mode="bank_off")

    obs, _ = policy.to_batch(raw, pol.host_cfg, pol.norm, real_taps)
    ref = pol.norm.actions.unnormalize(np.asarray(with_taps(pol.params, obs, key), np.float32))
    np.testing.assert_array_equal(chunk, ref)


def test_rollout_splits_seeds_into_equal_capped_batches(monkeypatch):
    calls = []

    def fake_batch(pol, mode, task, config, seeds, **kw):
        calls.append((list(seeds), kw["record_to"]))
        return np.asarray([s % 3 == 0 for s in seeds]), np.asarray(seeds, float), -np.asarray(seeds, float)

    monkeypatch.setattr(E, "_rollout_batch", fake_batch)
    seeds = list(range(100, 123))  # 23 seeds, cap 10: 3 batches of 8, the last padded with seed 122
    got = E.rollout(None, "base", "touch_top", "clean", seeds, record_to="x.rrd")
    assert [len(s) for s, _ in calls] == [8, 8, 8] and calls[2][0] == [*range(116, 123), 122]
    assert [r for _, r in calls] == ["x.rrd", None, None]  # only the first batch records
    np.testing.assert_array_equal(got[0], [s % 3 == 0 for s in seeds])
    np.testing.assert_array_equal(got[1], seeds)  # the goal errors stay with their seeds
    np.testing.assert_array_equal(got[2], -np.asarray(seeds))


def _no_precompile(*args, **kwargs):
    thread = threading.Thread(target=lambda: None)
    thread.start()
    return thread


@pytest.mark.slow
def test_one_batched_env_per_task_config_and_image_size_steps_frozen_once_done():
    """Collection, every evaluation and the diagnostics of a task/config share one BatchedEnv (its compiles
    are paid once); execute runs n_exec compiled steps of each world's chunk and leaves a done world as it
    was, as benchmarks.sim.env.execute_chunk does."""
    import jax.numpy as jnp

    sim = batched_env("touch_top", "clean", (72, 96))
    assert batched_env("touch_top", "clean", (72, 96)) is sim
    assert batched_env("touch_top", "randomized", (72, 96)) is not sim
    _, state = _first_observation()
    state = state.replace(done=jnp.asarray([True, False]))
    chunk = np.broadcast_to(np.asarray(state.obs["state"])[:, None] + [0.05, 0, 0, 1, 0, 0, 0, 0], (2, 4, 8))
    after = sim.execute(state, jnp.asarray(chunk, jnp.float32), 3)
    np.testing.assert_array_equal(np.asarray(after.obs["state"][0]), np.asarray(state.obs["state"][0]))
    assert int(after.t[0]) == int(state.t[0]) and int(after.t[1]) == int(state.t[1]) + 3
    # 3 steps of at most MAX_SPEED * control_dt = 2.5 cm towards a target 5 cm away along x
    moved = np.asarray(after.obs["state"][1, 0] - state.obs["state"][1, 0])
    assert moved == pytest.approx(0.05, abs=1e-5) and float(after.grip[1, 0]) == 1.0  # closed in 2 steps
    # goal_error: the palm's distance to the box's top centre (touch_top), a float64 NumPy reference
    w, d = sim.env.world, after.data
    b, g = w.obj_body[0], w.obj_geom[0]
    top = np.asarray(d.xpos[:, b], np.float64) + np.einsum(
        "bij,bj->bi", np.asarray(d.xmat[:, b], np.float64),
        np.stack([np.zeros(2), np.zeros(2), np.asarray(after.params.geom_size[:, g, 2], np.float64)], 1))
    ref = np.linalg.norm(np.asarray(d.mocap_pos[:, w.palm_mocap[0]], np.float64) - top, axis=1)
    np.testing.assert_allclose(np.asarray(sim.goal_error(after)), ref, rtol=1e-6, atol=1e-7)
    assert np.all(ref > 0.01)  # neither world starts on its goal: the check compares real distances
    with pytest.raises(ValueError, match="n_exec"):
        sim.execute(state, jnp.asarray(chunk), 5)
    with pytest.raises(ValueError, match="chunk"):
        sim.execute(state, jnp.asarray(chunk[0]), 1)


def test_a_killed_evaluation_resumes_with_the_pairs_it_had_left(checkpoints, monkeypatch, tmp_path):
    """evaluate(partial=...) keeps each finished (config, task); a rerun evaluates only the rest and
    returns what an uninterrupted run does; other weights or settings start from scratch."""
    _, base, graft = checkpoints
    pol = policy.load_policy(base["run_dir"])
    calls, kill_at = [], [None]

    def fake_rollout(pol, mode, task, config, seeds, **kw):
        calls.append((config, task))
        if len(calls) == kill_at[0]:
            raise KeyboardInterrupt  # the process dies mid-pair
        s = np.asarray(seeds)
        return s % 2 == 0, (s % 7) / 100.0, (s % 5) / 10.0

    monkeypatch.setattr(E, "rollout", fake_rollout)
    monkeypatch.setattr(E, "precompile_env_fns", _no_precompile)
    args = (pol, "base", ["touch_top", "stack_on"], ["clean", "randomized"])
    full = E.evaluate(*args, num_seeds=3)
    assert len(calls) == 4
    partial = str(tmp_path / "eval_base.json.partial")
    calls.clear()
    kill_at[0] = 3
    with pytest.raises(KeyboardInterrupt):
        E.evaluate(*args, num_seeds=3, partial=partial)
    saved = json.loads(open(partial).read())["done"]
    assert {c: sorted(d) for c, d in saved.items()} == {"clean": ["stack_on", "touch_top"]}
    calls.clear()
    kill_at[0] = None
    assert E.evaluate(*args, num_seeds=3, partial=partial) == full
    assert calls == [("randomized", "touch_top"), ("randomized", "stack_on")]  # only the pairs left
    calls.clear()
    E.evaluate(*args, num_seeds=3, num_steps=2, partial=partial)  # other settings: from the start
    assert len(calls) == 4
    other = policy.load_policy(graft["run_dir"])
    assert other.fingerprint != pol.fingerprint
    assert pol.fingerprint == policy.load_policy(base["run_dir"]).fingerprint  # a function of the weights


@pytest.mark.slow
def test_evaluate_cli_killed_mid_run_finishes_the_remaining_seeds(checkpoints, tmp_path):
    """SIGKILL `python -m benchmarks.run.evaluate` after its first task: no result file, the finished task
    kept; the rerun writes the result an uninterrupted in-process evaluation gives, and no partial."""
    _, base, _ = checkpoints
    out, root = tmp_path / "e.json", os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    cmd = [sys.executable, "-m", "benchmarks.run.evaluate", "--checkpoint", base["run_dir"], "--mode", "base",
           "--tasks", "touch_top", "stack_on", "--config", "clean", "--num-seeds", "2", "--num-steps", "2",
           "--out", str(out)]
    env = dict(os.environ, PYTHONPATH=root, JAX_PLATFORMS="cpu")
    proc = subprocess.Popen(cmd, env=env, cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    partial = tmp_path / "e.json.partial"
    while not partial.exists() and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not out.exists()
    assert list(json.loads(partial.read_text())["done"]["clean"]) == ["touch_top"]
    subprocess.run(cmd, env=env, cwd=root, check=True, capture_output=True)
    assert not partial.exists()
    want = E.evaluate(policy.load_policy(base["run_dir"]), "base", ["touch_top", "stack_on"], ["clean"],
                      num_seeds=2, num_steps=2)
    assert json.loads(out.read_text())["raw"] == want
