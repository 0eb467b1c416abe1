"""benchmarks.data.collect (writer), benchmarks.data.shards (the format, atomic shards) and
benchmarks.data.loader (samples, chunks, shuffling).

Fast tests build shards from step records of our own rendered test scene (tests/test_render.py)
with known states/actions, so every read-back value has a closed form. The end-to-end expert
collection through the world's env is marked slow (its jit of env.step + render dominates).
"""

from __future__ import annotations

import hashlib
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from test_render import make_scene, to_mjx

from benchmarks.data import collect
from benchmarks.data import loader as data
from benchmarks.data import shards as S
from benchmarks.sim import render, sim_jit

H, W, HORIZON = 24, 32, 4


@pytest.fixture(scope="module")
def views():
    model, d = make_scene(1)
    fn = sim_jit(render.render_views, static_argnames=("height", "width"))
    v = fn(*to_mjx(model, d), height=H, width=W)
    K, T = render.camera_calibration(model, d, height=H, width=W)
    return np.asarray(v.rgb), np.asarray(v.depth_mm), np.asarray(K), np.asarray(T)


def _records(views, lengths, steps=7):
    """Fake rollout records [b, steps, ...]: world b is done after lengths[b] steps."""
    rgb, depth, K, T = views
    b = len(lengths)
    rng = np.random.default_rng(0)
    rep = lambda x: np.broadcast_to(x, (b, steps, *x.shape)).copy()  # noqa: E731
    return {"rgb": rep(rgb), "depth_mm": rep(depth), "K": rep(K), "T_cam_to_world": rep(T),
            "anchors": rep(T[1:, :3, 3]), "state": rng.normal(size=(b, steps, 8)).astype(np.float32),
            "action": np.arange(b * steps * 8, dtype=np.float32).reshape(b, steps, 8),
            "done": np.arange(steps)[None] >= np.asarray(lengths)[:, None]}


def _write(out, views, lengths, success):
    rec = _records(views, lengths)
    arrays = collect.episodes_to_shard(rec, np.zeros((len(lengths), 2, 3, 8)), np.asarray(success),
                                       [10 + i for i in range(len(lengths))], "touch it", "touch_top")
    os.makedirs(out, exist_ok=True)
    entry = S.write_shard(os.path.join(out, "shard_00000.npz"), arrays)
    S.write_meta(out, {"format": S.FORMAT, "shards": [entry]})
    return rec


def test_shard_round_trip_dtypes_and_chunks(tmp_path, views):
    """Only successful episodes are kept; chunks are actions t..t+H-1, padded with the last action."""
    rec = _write(str(tmp_path), views, lengths=[5, 3, 6], success=[True, False, True])
    f = data.load_frames(str(tmp_path), horizon=HORIZON)
    assert len(f["state"]) == 5 + 6  # episode 1 failed: dropped
    assert f["rgb"].dtype == np.uint8 and f["rgb"].shape == (11, 3, H, W, 3)
    assert f["depth_mm"].dtype == np.uint16 and f["depth_mm"].shape == (11, 3, H, W)
    assert f["K"].shape == (11, 3, 3, 3) and f["T_cam_to_world"].shape == (11, 3, 4, 4)
    assert f["actions"].shape == (11, HORIZON, 8) and f["actions"].dtype == np.float32
    np.testing.assert_array_equal(f["rgb"][0], views[0])
    np.testing.assert_array_equal(f["depth_mm"][3], views[1])
    assert 300 < np.median(f["depth_mm"][f["depth_mm"] > 0]) < 2000  # mm of a ~1 m tabletop scene
    np.testing.assert_array_equal(f["state"][:5], rec["state"][0, :5])
    # world 2, step 4 (frame 5 + 4): actions 4, 5, then the last (5) twice, flagged as padding
    a = rec["action"][2]
    np.testing.assert_array_equal(f["actions"][9], np.stack([a[4], a[5], a[5], a[5]]))
    np.testing.assert_array_equal(f["action_is_pad"][9], [False, False, True, True])
    np.testing.assert_array_equal(f["episode_seed"], [10] * 5 + [12] * 6)
    assert list(f["instruction"][:1]) == ["touch it"]


def test_written_shard_holds_the_format_arrays_and_dtypes(tmp_path, views):
    """What the writer writes is what benchmarks.data.shards declares: the arrays, and their dtypes."""
    _write(str(tmp_path), views, lengths=[5, 3, 6], success=[True, False, True])
    arrays = S.read_shard(str(tmp_path), S.read_meta(str(tmp_path))["shards"][0])
    dtypes = {**S.FRAME_DTYPES, **S.EPISODE_DTYPES}
    assert set(arrays) == (set(dtypes) - set(S.OPTIONAL_FRAME_KEYS)) | {"instruction", "task"}
    assert {k: a.dtype for k, a in arrays.items() if k in dtypes} == {
        k: np.dtype(d) for k, d in dtypes.items() if k in arrays}
    assert arrays["instruction"].dtype.kind == arrays["task"].dtype.kind == "U"


def test_privileged_target_rides_with_its_frames_and_is_optional(tmp_path, views):
    """The per-frame target (Task.oracle_target, for the oracle ablations) is kept with the kept episodes'
    frames; shards collected before it load without it."""
    rec = _records(views, [5, 3])
    rec["target"] = np.arange(2 * 7 * 3, dtype=np.float32).reshape(2, 7, 3)
    arrays = collect.episodes_to_shard(rec, np.zeros((2, 2, 3, 8)), np.array([False, True]), [1, 2], "x", "t")
    out = str(tmp_path / "new")
    os.makedirs(out)
    S.write_meta(out, {"format": S.FORMAT,
                             "shards": [S.write_shard(os.path.join(out, "shard_00000.npz"), arrays)]})
    f = data.load_frames(out, horizon=HORIZON)
    np.testing.assert_array_equal(f["target"], rec["target"][1, :3])
    _write(str(tmp_path / "old"), views, lengths=[5], success=[True])
    assert "target" not in data.load_frames(str(tmp_path / "old"), horizon=HORIZON)


def test_interrupted_write_leaves_no_shard(tmp_path, views, monkeypatch):
    rec = _records(views, [2])
    arrays = collect.episodes_to_shard(rec, np.zeros((1, 1, 3, 8)), np.array([True]), [0], "x", "t")

    def broken_savez(f, **kw):
        f.write(b"PK\x03\x04 half a zip")
        raise KeyboardInterrupt  # e.g. Ctrl-C mid-write

    monkeypatch.setattr(np, "savez", broken_savez)
    with pytest.raises(KeyboardInterrupt):
        S.write_shard(str(tmp_path / "shard_00000.npz"), arrays)
    assert os.listdir(tmp_path) == []


def test_shard_entry_and_broken_shards_are_refused_by_name(tmp_path, views):
    """meta.json lists each shard's frames and sha256; a truncated, missing, altered or miscounted shard
    is a ValueError naming it, whether or not its entry has a sha256 (older datasets have none)."""
    _write(str(tmp_path), views, lengths=[5, 3, 6], success=[True, False, True])
    meta = S.read_meta(str(tmp_path))
    path = tmp_path / "shard_00000.npz"
    raw = path.read_bytes()
    assert meta["shards"] == [{"file": "shard_00000.npz", "episodes": 2, "frames": 11,
                               "sha256": hashlib.sha256(raw).hexdigest()}]
    name = re.escape(str(path))
    old = [{"file": "shard_00000.npz"}]  # an entry of a dataset collected before sha256 and frames

    def refused(shards, match, content=None):
        if content is not None:
            path.write_bytes(content)
        S.write_meta(str(tmp_path), dict(meta, shards=shards))
        with pytest.raises(ValueError, match=f"shard {name}: {match}"):
            data.load_frames(str(tmp_path), horizon=HORIZON)

    half = raw[: len(raw) // 2]  # a shard cut off mid-write
    refused(meta["shards"], "sha256 differs from meta.json's", half)
    refused(old, r"unreadable, truncated or half-written", half)
    i = raw.index(b"depth_mm.npy") + 4096  # a byte inside the depth member: its zip CRC fails
    flipped = raw[:i] + bytes([raw[i] ^ 1]) + raw[i + 1:]
    refused(old, r"unreadable, truncated or half-written \(Bad CRC-32", flipped)
    refused([dict(meta["shards"][0], frames=12)], r"frame counts \{.*'step': 11.*\}, expected one count", raw)
    path.unlink()
    refused(meta["shards"], "listed in meta.json but missing")


def test_shards_load_without_pickle(tmp_path, views, no_pickle):
    _write(str(tmp_path), views, lengths=[5, 3], success=[True, True])
    with no_pickle():
        f = data.load_frames(str(tmp_path), horizon=HORIZON)
        assert len(f["state"]) == 8 and f["instruction"].dtype.kind == "U"  # strings without pickle
        np.savez(tmp_path / "obj.npz", x=np.array([{"a": 1}], dtype=object))
        with pytest.raises(AssertionError, match="pickle"):  # the guard itself: an object array is refused
            np.load(tmp_path / "obj.npz", allow_pickle=True)


def test_batches_deterministic_per_seed_and_cover_epoch(tmp_path, views):
    _write(str(tmp_path), views, lengths=[5, 3, 6], success=[True, True, True])
    key = lambda b: (b["episode_seed"] * 100 + b["step"]).tolist()  # noqa: E731
    run = lambda seed: [key(b) for b in data.iterate_batches(str(tmp_path), 4, horizon=HORIZON, seed=seed,  # noqa: E731
                                                             epochs=2)]
    a, b, c = run(3), run(3), run(4)
    assert a == b and a != c
    assert len(a) == 2 * (14 // 4)  # drop_last: 3 full batches per epoch of 14 samples
    epoch0 = sorted(sum(a[:3], []))
    assert len(set(epoch0)) == 12  # no sample twice within an epoch


@pytest.mark.parametrize("depth", [0, 1, 3])
def test_prefetch_yields_make_of_each_step_in_order_and_stops_cleanly(depth):
    import threading

    calls = []

    def make(i):  # later steps finish first: the order must come from the steps, not from completion
        calls.append(i)
        time.sleep(0.002 * (5 - i % 5))
        return np.full(3, i)

    got = list(data.prefetch(make, range(7, 19), depth))
    assert [int(g[0]) for g in got] == list(range(7, 19)) and sorted(calls) == list(range(7, 19))

    calls.clear()
    it = data.prefetch(make, range(100), depth)
    assert [int(next(it)[0]) for _ in range(2)] == [0, 1]
    it.close()  # a loop stopped by its time budget
    assert len(calls) <= 2 + depth  # never more than depth steps built ahead
    assert not [t for t in threading.enumerate() if t.name.startswith("prefetch")]


def test_prefetch_refuses_a_negative_depth_and_raises_what_make_raises():
    with pytest.raises(ValueError, match="prefetch depth: expected >= 0, got -1"):
        list(data.prefetch(lambda i: i, range(3), -1))

    def make(i):
        if i == 2:
            raise KeyError("frame 2")
        return i

    it = data.prefetch(make, range(5), 2)
    assert [next(it), next(it)] == [0, 1]
    with pytest.raises(KeyError, match="frame 2"):
        next(it)


def test_norm_stats_match_numpy(tmp_path, views):
    rec = _write(str(tmp_path), views, lengths=[5, 7], success=[True, True])
    stats = data.norm_stats(str(tmp_path), horizon=HORIZON)
    states = np.concatenate([rec["state"][0, :5], rec["state"][1, :7]])
    js = stats.to_json()
    assert np.allclose(np.asarray(js["state"]["q01"]), np.quantile(states, 0.01, axis=0), atol=1e-5)


def test_frame_stride_keeps_every_kth_step_from_the_seed_offset(tmp_path, views):
    """Frames with (step + episode seed) % stride == 0, each with the same chunk as unstrided."""
    _write(str(tmp_path), views, lengths=[5, 3, 6], success=[True, True, True])  # seeds 10, 11, 12
    full = data.load_frames(str(tmp_path), horizon=HORIZON)
    f = data.load_frames(str(tmp_path), horizon=HORIZON, frame_stride=2)
    np.testing.assert_array_equal(f["episode_seed"], [10, 10, 10, 11, 12, 12, 12])
    np.testing.assert_array_equal(f["step"], [0, 2, 4, 1, 0, 2, 4])
    rows = [0, 2, 4, 6, 8, 10, 12]  # the same samples in the unstrided frames (5 + 3 + 6)
    for k in ("actions", "action_is_pad", "state", "rgb"):
        np.testing.assert_array_equal(f[k], full[k][rows])
    with pytest.raises(ValueError, match="frame_stride"):
        data.load_frames(str(tmp_path), horizon=HORIZON, frame_stride=0)


def test_collection_resumes_only_the_same_collection(tmp_path):
    args = collect.CollectArgs(task="touch_top", config="clean", episodes=8, out=str(tmp_path))
    fresh = {"format": S.FORMAT, "task": "touch_top", "config": "clean", "image_hw": [72, 96],
             "expert_horizon": 32, "expert_exec": 24, "n_attempted": 0, "shards": [], "command": "b"}
    assert collect._resumed_meta(args, fresh) is fresh  # nothing there yet
    earlier = dict(fresh, n_attempted=4, shards=[{"file": "shard_00000.npz"}], command="a")
    S.write_meta(str(tmp_path), earlier)
    got = collect._resumed_meta(args, fresh)
    assert got["n_attempted"] == 4 and got["shards"] == earlier["shards"] and got["command"] == "a ; b"
    for change in ({"config": "randomized"}, {"image_hw": [36, 48]}, {"seed_start": 5}):
        S.write_meta(str(tmp_path), dict(earlier, **change))
        assert collect._resumed_meta(args, fresh) is fresh
    S.write_meta(str(tmp_path), dict(earlier, n_attempted=12))  # more than asked: start over
    assert collect._resumed_meta(args, fresh) is fresh


def test_reader_errors(tmp_path):
    with pytest.raises(ValueError, match="root"):
        data.load_frames(str(tmp_path))
    with pytest.raises(ValueError, match="horizon"):
        data.load_frames(str(tmp_path), horizon=0)


@pytest.mark.slow
def test_collect_end_to_end(tmp_path):
    """Two touch_top expert episodes: kept ones are successful, shapes/dtypes/ranges as documented."""
    out = str(tmp_path / "d")
    meta = collect.collect(collect.CollectArgs(task="touch_top", config="clean", episodes=2, batch=2,
                                               out=out, height=H, width=W))
    assert meta["n_attempted"] == 2 and meta["n_kept"] >= 1  # the expert succeeds >= 95% (tasks tests)
    f = data.load_frames(out, horizon=8)
    assert f["rgb"].shape[1:] == (3, H, W, 3) and f["depth_mm"].dtype == np.uint16
    valid = f["depth_mm"] > 0
    assert valid.mean() > 0.5 and f["depth_mm"][valid].max() < 3000
    np.testing.assert_allclose(f["anchors"], f["T_cam_to_world"][:, 1:, :3, 3], atol=1e-6)
    assert np.all(f["step"][f["episode_seed"] == f["episode_seed"][0]] == np.arange(
        np.sum(f["episode_seed"] == f["episode_seed"][0])))


@pytest.mark.slow
def test_collect_killed_mid_run_resumes_without_losing_or_repeating_an_episode(tmp_path):
    """SIGKILL `python -m benchmarks.data.collect` after its first shard; the rerun of the same command keeps
    that shard, collects the rest, and holds exactly the episodes of an uninterrupted collection."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=root, JAX_PLATFORMS="cpu")

    def cmd(out):
        return [sys.executable, "-m", "benchmarks.data.collect", "--task", "touch_top", "--config", "clean",
                "--episodes", "6", "--batch", "2", "--height", str(H), "--width", str(W), "--out", str(out)]

    killed, whole = tmp_path / "killed", tmp_path / "whole"
    proc = subprocess.Popen(cmd(killed), env=env, cwd=root, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    while not list(killed.glob("shard_*.npz")) and proc.poll() is None:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    first = sorted(p.name for p in killed.glob("shard_*.npz"))
    assert len(first) == 1 and not list(killed.glob("*.tmp"))  # nothing half-written is left
    subprocess.run(cmd(killed), env=env, cwd=root, check=True, capture_output=True)
    subprocess.run(cmd(whole), env=env, cwd=root, check=True, capture_output=True)
    a, b = (data.load_frames(str(d), horizon=HORIZON) for d in (killed, whole))
    assert first[0] in {p.name for p in killed.glob("shard_*.npz")}  # the shard from before the kill
    np.testing.assert_array_equal(a["episode_seed"], b["episode_seed"])  # none lost, none twice
    np.testing.assert_array_equal(a["state"], b["state"])
    np.testing.assert_array_equal(a["rgb"], b["rgb"])


@pytest.mark.slow
def test_expert_rollout_records_what_one_jitted_scan_of_the_chunk_does(tmp_path):
    """Collection steps the process's shared BatchedEnv (observe, step, observe, ...) instead of one jitted
    scan per expert chunk; its records equal that scan's (the collection the shipped base was trained on)."""
    import jax
    import jax.numpy as jnp

    from benchmarks.sim import sim_jit
    from benchmarks.sim.env import step_frozen
    from benchmarks.sim.observe import make_observe
    from benchmarks.tasks import batched_env

    sim = batched_env("touch_top", "clean", (H, W))
    env, observe = sim.env, make_observe(sim.env, height=H, width=W)

    def chunk(state):  # the scan collect ran before BatchedEnv
        plan = env.expert(state, 8)

        def body(s, a):
            o = observe(s)
            return step_frozen(env, s, a), o | {"action": a, "done": s.done}

        return jax.lax.scan(body, state, plan[:6])[1]

    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(2, dtype=jnp.uint32))
    state = sim.reset(keys)
    want = jax.device_get(sim_jit(jax.vmap(chunk))(state))
    got, plans = collect.expert_rollout(sim, state, 1, 8, 6)
    assert plans.shape == (2, 1, 8, 8) and got["success"].shape == (2,)
    for k, v in want.items():
        assert got[k].shape == v.shape, k
        if v.dtype.kind == "f":
            np.testing.assert_allclose(got[k], v, atol=1e-5, err_msg=k)
        else:  # rgb, depth_mm: a ray may flip a pixel where float sums differ in the last bit
            assert np.mean(got[k] != v) < 1e-3, k
    np.testing.assert_allclose(got["anchors"], want["T_cam_to_world"][:, :, 1:, :3, 3], atol=1e-6)
