"""The attention layers of the rerun recording (issue 41, item 1): the maps come from the sampler's own
jitted path (hosts.sample_attention: the same noise, encode, bank K/V and Euler loop as sample_actions,
the attention graft.view_attention gives on the H the sampler's velocity captures), its chunk is
sample_actions' bitwise, every map sums to 1 over its view's cells, it equals the diagnostics' measured
view_attention on the same noise, and what record_episode logs is drawn from exactly those weights."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import hosts
from benchmarks import policy
from benchmarks.analysis import attention_pictures, diagnostics, record
from hosts.core.flow import draw_noise
from tests.test_dit import make_obs

NUM_STEPS = 2


@functools.cache
def _tiny(preset: str = "dit_tiny"):
    """(cfg, graphdef, params, obs) of a fresh grafted host, its graft's weights perturbed (a fresh W_O is
    zero, and a trained graft's attention is not uniform)."""
    cfg = hosts.get_preset(preset)
    graphdef, params = policy.init_params(cfg, None, 0)
    rng = np.random.default_rng(1)
    noisy = jax.tree.map(lambda x: x + 0.5 * rng.standard_normal(x.shape).astype(x.dtype), params["graft"])
    params = dict(params, graft=noisy)
    return cfg, graphdef, params, make_obs(cfg, b=2, seed=0)


def _run(fn, graphdef, params, obs, key):
    return jax.jit(lambda p, o, k: fn(policy.merge(graphdef, p), o, k, num_steps=NUM_STEPS))(params, obs, key)


def test_sampler_attention_is_the_samplers_own_and_sums_to_one_per_view():
    cfg, graphdef, params, obs = _tiny()
    key = jax.random.PRNGKey(7)
    chunk = np.asarray(_run(hosts.sample_actions, graphdef, params, obs, key))
    chunk_att, att = (np.asarray(x) for x in _run(hosts.sample_attention, graphdef, params, obs, key))
    np.testing.assert_array_equal(chunk_att, chunk)  # the same trajectory: recording changes no action
    m, v, p = len(cfg.grafted_blocks), cfg.graft.num_views, cfg.graft.bank.num_tokens
    assert att.shape == (2, m, v, p) and att.dtype == np.float32
    np.testing.assert_allclose(att.sum(-1), 1.0, atol=1e-5)  # softmax per view, means of rows
    assert np.all(att >= 0) and att.std() > 0  # not uniform
    # the diagnostics' measure (a lax.scan over the same velocity and view_attention) on the same noise
    noise = draw_noise(key, 2, cfg.horizon, cfg.action_dim)
    ref = diagnostics._measure_batch(graphdef, params, obs, noise, jnp.zeros(2, jnp.int32), NUM_STEPS)
    np.testing.assert_allclose(att, np.asarray(ref["view_attention"]), rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="attention needs a grafted host"):
        _run(functools.partial(hosts.sample_attention, mode="base"), graphdef, params, obs, key)


def test_recorded_attention_layers_are_drawn_from_the_samplers_weights(tmp_path, monkeypatch):
    """record_episode logs, per frame, block and view, the image attention_overlay draws from exactly the
    sampler's weights (captured by patching the stream's log), and the bank points coloured by them."""
    rr = pytest.importorskip("rerun")
    import matplotlib

    cfg, graphdef, params, obs = _tiny()
    _, att = _run(hosts.sample_attention, graphdef, params, obs, jax.random.PRNGKey(7))
    att = np.asarray(att)
    gh, gw = cfg.graft.bank.grid_hw
    h, w = cfg.image_hw
    rgb = np.random.default_rng(0).integers(0, 256, (2, 3, h, w, 3), dtype=np.uint8)
    K = np.tile(np.array([[80, 0, w / 2], [0, 80, h / 2], [0, 0, 1]], np.float32), (3, 1, 1))
    blocks = list(cfg.grafted_blocks)
    frames = [{"rgb": rgb[i], "K": K, "T_cam_to_world": np.tile(np.eye(4), (3, 1, 1)),
               "bank_points": np.random.default_rng(i).normal(size=(3, gh * gw, 3)),
               "bank_tokens": np.random.default_rng(i).normal(size=(3, gh * gw, 4)),
               "attention": att[i], "attention_blocks": blocks, "grid_hw": (gh, gw)} for i in range(2)]
    vmax = record.attention_vmax(frames)
    assert vmax == pytest.approx(att.max() * gh * gw)
    logged = []
    real = rr.RecordingStream.log

    def log(self, path, ent, **kw):
        logged.append((path, ent))
        return real(self, path, ent, **kw)

    monkeypatch.setattr(rr.RecordingStream, "log", log)
    record.record_episode(str(tmp_path / "e.rrd"), frames)
    assert (tmp_path / "e.rrd").stat().st_size > 1000
    cmap = matplotlib.colormaps[attention_pictures.PICTURE_CMAP]
    for i, fr in enumerate(frames):
        layers = record.attention_layers(fr, vmax)
        assert len(layers) == len(blocks) * 3
        for m, blk in enumerate(blocks):
            for v, view in enumerate(("overhead", "left_wrist", "right_wrist")):
                amap, image = layers[f"world/{view}/image/attention/block_{blk}"]
                np.testing.assert_array_equal(amap.ravel(), att[i, m, v])  # the drawn map is the weights
                assert amap.sum() == pytest.approx(1.0, abs=1e-5)
                grid = att[i, m, v].reshape(gh, gw)
                want = attention_pictures.attention_overlay(rgb[i, v], grid, vmax, -1, cmap, scale=1)
                np.testing.assert_array_equal(image, np.floor(want * 255 + 0.5).astype(np.uint8))
    paths = [p for p, _ in logged]
    n_att = sum(p.startswith("world/") and "/image/attention/block_" in p for p in paths)
    assert n_att == 2 * len(blocks) * 3
    assert sum(p.startswith("world/bank/") and p.endswith("/attention") for p in paths) == 2 * 3
    # the logged image is the layer's pixels: the first frame's first layer, as rerun holds it
    first = next(e for p, e in logged if p == f"world/overhead/image/attention/block_{blocks[0]}")
    buf = np.asarray(first.buffer.as_arrow_array().to_pylist()[0], np.uint8)
    np.testing.assert_array_equal(buf, record.attention_layers(frames[0], vmax)[
        f"world/overhead/image/attention/block_{blocks[0]}"][1].ravel())


@pytest.mark.slow  # trains the tiny checkpoints (session fixture) and rolls out a touch_top episode thrice
def test_recording_changes_no_action_and_records_the_samplers_attention(checkpoints, monkeypatch, capsys):
    """A recorded rollout ends where the unrecorded one does (same success and goal error), its frames hold
    the attention of the sampler's attention variant, whose chunk is the executed chunk bitwise; prints the
    seconds the recording adds to a (compiled) rollout."""
    import time

    from benchmarks.run import evaluate as E
    from tests.test_evaluate import _first_observation

    _, _, graft = checkpoints
    pol = policy.load_policy(graft["run_dir"])
    seeds = E.load_seeds("touch_top", "clean")[:1]
    kw = dict(num_steps=NUM_STEPS, n_exec=8, seed=0)
    got = []
    monkeypatch.setattr(E, "record_episode", lambda path, frames: got.append(frames) or path)
    E.rollout(pol, "graft", "touch_top", "clean", seeds, record_to="x.rrd", **kw)  # compiles both samplers
    t0 = time.perf_counter()
    plain = E.rollout(pol, "graft", "touch_top", "clean", seeds, **kw)
    t1 = time.perf_counter()
    recorded = E.rollout(pol, "graft", "touch_top", "clean", seeds, record_to="x.rrd", **kw)
    t2 = time.perf_counter()
    for a, b in zip(plain, recorded, strict=True):
        np.testing.assert_array_equal(a, b)
    frames = got[-1]
    blocks, p = list(pol.host_cfg.grafted_blocks), pol.host_cfg.graft.bank.num_tokens
    for fr in frames:
        assert fr["attention"].shape == (len(blocks), 3, p) and fr["attention_blocks"] == blocks
        np.testing.assert_allclose(fr["attention"].sum(-1), 1.0, atol=1e-5)
    raw, _ = _first_observation(1)
    key = jax.random.fold_in(jax.random.PRNGKey(0), 0)
    chunk, _, att = policy.make_actor(pol, "graft", NUM_STEPS)(raw, key, with_attention=True)
    obs, _ = policy.to_batch(raw, pol.host_cfg, pol.norm, *pol.frozen(raw["rgb"]))
    a_plain = pol.sampler("graft", NUM_STEPS)(pol.params, obs, key)
    a_att, att2 = pol.sampler("graft", NUM_STEPS, attention=True)(pol.params, obs, key)
    np.testing.assert_array_equal(np.asarray(a_att), np.asarray(a_plain))
    np.testing.assert_array_equal(att, np.asarray(att2))
    np.testing.assert_array_equal(frames[0]["attention"], att[0])  # the first control step's, as recorded
    with capsys.disabled():
        print(f"\nrollout of {len(frames)} chunks: {t1 - t0:.2f} s plain, {t2 - t1:.2f} s recorded "
              f"(frames only, record_episode patched)")
