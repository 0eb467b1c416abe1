"""graft_jax.train: openpi's schedule and clipping, grouped steps, strict and checksummed checkpoints
(corrupt files and swapped metadata refused by entry, no pickle), sharding."""

import gc
import hashlib
import json
import os
import re
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from graft_jax.config import config_from_dict, config_to_dict
from graft_jax.train import (
    CheckpointManager,
    OptimizerConfig,
    clip_global_norm,
    fingerprint,
    fsdp_sharding,
    init_train_state,
    lr_schedule,
    make_mesh,
    make_optimizer,
    make_train_step,
    shard_batch,
)

META = {
    "config": {"x": 1},
    "frame": {"centre": [0.0, 0.0, 0.7], "scale": 0.5},
    "norm_stats": {},
    "data_position": 3,
}


def _params():
    k = jax.random.split(jax.random.PRNGKey(0), 3)
    return {
        "host": {"w": jax.random.normal(k[0], (4, 3)), "layers": [{"a": jnp.ones(3)}]},
        "graft": {"b": jax.random.normal(k[1], (3,))},
        "backbone": {"c": jax.random.normal(k[2], (2,))},
    }


def _loss(p, batch, key):
    pred = jnp.tanh(batch["x"] @ p["host"]["w"]) * p["host"]["layers"][0]["a"] + p["graft"]["b"]
    pred = pred + 0.0 * p["backbone"]["c"].sum()
    noise = 0.01 * jax.random.normal(key, pred.shape)
    return jnp.mean((pred + noise - batch["y"]) ** 2), {"pred_mean": pred.mean()}


def _batch(n=8):
    r = np.random.default_rng(1)
    return {"x": r.normal(size=(n, 4)).astype(np.float32), "y": r.normal(size=(n, 3)).astype(np.float32)}


def test_schedule_matches_openpi_closed_form():
    """Linear warmup from peak/(w+1) to peak, then half-cosine to decay_lr at decay_steps."""
    cfg = OptimizerConfig(peak_lr=1e-3, warmup_steps=10, decay_steps=110, decay_lr=1e-4)
    s = lr_schedule(cfg)
    init = 1e-3 / 11
    assert float(s(0)) == pytest.approx(init, rel=1e-6)
    assert float(s(5)) == pytest.approx(init + 0.5 * (1e-3 - init), rel=1e-6)
    assert float(s(10)) == pytest.approx(1e-3, rel=1e-6)
    assert float(s(60)) == pytest.approx(1e-4 + 0.5 * (1e-3 - 1e-4), rel=1e-5)  # cos(pi/2) = 0
    assert float(s(110)) == pytest.approx(1e-4, rel=1e-6)
    with pytest.raises(ValueError, match="warmup_steps"):
        OptimizerConfig(warmup_steps=10, decay_steps=10)


def test_clip_global_norm_against_numpy():
    tree = {"a": jnp.array([3.0, 0.0]), "b": [jnp.array([[4.0]])]}
    clipped, norm = clip_global_norm(tree, 1.0)
    assert float(norm) == pytest.approx(5.0)
    np.testing.assert_allclose(np.asarray(clipped["a"]), [0.6, 0.0], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(clipped["b"][0]), [[0.8]], rtol=1e-6)
    same, _ = clip_global_norm(tree, 10.0)
    np.testing.assert_array_equal(np.asarray(same["a"]), [3.0, 0.0])


def test_first_adamw_step_is_lr_times_sign():
    """Adam's first bias-corrected step is lr * g / (|g| + eps) = lr * sign(g) (weight decay ~ 0)."""
    cfg = OptimizerConfig(
        peak_lr=1e-2, warmup_steps=0, decay_steps=100, weight_decay=0.0, clip_gradient_norm=1e9
    )
    p = {"host": {"w": jnp.zeros(3)}}
    opts = {"host": make_optimizer(cfg)}
    st = init_train_state(p, opts, 0)

    def loss(params, batch, key):
        return jnp.sum(params["host"]["w"] * jnp.array([2.0, -3.0, 0.5])), {}

    st2, _ = jax.jit(make_train_step(loss, opts, ("host",), cfg.clip_gradient_norm))(st, {})
    np.testing.assert_allclose(np.asarray(st2.params["host"]["w"]), [-1e-2, 1e-2, -1e-2], rtol=1e-5)


def test_graft_only_step_leaves_host_and_its_optimizer_bitwise_unchanged():
    cfg = OptimizerConfig(peak_lr=1e-2, warmup_steps=1, decay_steps=10)
    opts = {"host": make_optimizer(cfg), "graft": make_optimizer(cfg)}
    st = init_train_state(_params(), opts, 0)
    warm = jax.jit(make_train_step(_loss, opts, ("graft",), 1.0))
    st2, m = warm(st, _batch())
    for g in ("host", "backbone"):
        for a, b in zip(jax.tree.leaves(st.params[g]), jax.tree.leaves(st2.params[g]), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    for a, b in zip(
        jax.tree.leaves(st.opt_state["host"]), jax.tree.leaves(st2.opt_state["host"]), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert float(jnp.abs(st2.params["graft"]["b"] - st.params["graft"]["b"]).max()) > 0
    assert int(st2.step) == 1 and np.isfinite(float(m["loss"]))
    with pytest.raises(ValueError, match="no optimizer"):
        make_train_step(_loss, opts, ("backbone",), 1.0)


def test_microbatched_step_is_the_whole_batch_step():
    """The mean of 4 equal slices' mean losses is the batch's mean loss, so with a loss that draws no noise
    the accumulated gradient, the update and the metrics are the whole batch's (float32 rounding)."""
    cfg = OptimizerConfig(peak_lr=1e-2, warmup_steps=1, decay_steps=10)
    opts = {"host": make_optimizer(cfg), "graft": make_optimizer(cfg)}
    st = init_train_state(_params(), opts, 0)

    def loss(p, batch, key):
        pred = jnp.tanh(batch["x"] @ p["host"]["w"]) * p["host"]["layers"][0]["a"] + p["graft"]["b"]
        return jnp.mean((pred - batch["y"]) ** 2), {"pred_mean": pred.mean()}

    whole, m1 = jax.jit(make_train_step(loss, opts, ("host", "graft"), 1.0))(st, _batch())
    sliced, m4 = jax.jit(make_train_step(loss, opts, ("host", "graft"), 1.0, microbatches=4))(st, _batch())
    assert float(jnp.abs(whole.params["host"]["w"] - st.params["host"]["w"]).max()) > 1e-3  # it moved
    for a, b in zip(jax.tree.leaves(whole.to_dict()), jax.tree.leaves(sliced.to_dict()), strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-7)
    for k in ("loss", "grad_norm", "pred_mean"):
        np.testing.assert_allclose(float(m4[k]), float(m1[k]), rtol=1e-5)
    with pytest.raises(ValueError, match="microbatches: 3 must divide"):
        jax.jit(make_train_step(loss, opts, ("host",), 1.0, microbatches=3))(st, _batch())
    with pytest.raises(ValueError, match="microbatches: expected an int >= 1"):
        make_train_step(loss, opts, ("host",), 1.0, microbatches=0)


def test_checkpoint_roundtrip_and_strict_errors(tmp_path):
    cfg = OptimizerConfig(peak_lr=1e-2, warmup_steps=1, decay_steps=10)
    opts = {"host": make_optimizer(cfg), "graft": make_optimizer(cfg)}
    st = init_train_state(_params(), opts, 7)
    step = jax.jit(make_train_step(_loss, opts, ("host", "graft"), 1.0))
    st, _ = step(st, _batch())
    ck = CheckpointManager(tmp_path / "ck")
    assert ck.save(st, META) == 1
    fresh = init_train_state(_params(), opts, 0)
    back, meta = ck.restore(fresh)
    assert meta["data_position"] == 3 and meta["frame"]["scale"] == 0.5
    for a, b in zip(jax.tree.leaves(st.to_dict()), jax.tree.leaves(back.to_dict()), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # The next step from the restored state equals the next step from the original one.
    _, m1 = step(st, _batch())
    _, m2 = step(back, _batch())
    assert float(m1["loss"]) == float(m2["loss"])

    extra = dict(fresh.params, graft={"b": fresh.params["graft"]["b"], "new_proj": jnp.ones(2)})
    with pytest.raises(ValueError, match="missing parameters \\(1\\): graft/new_proj"):
        ck.restore(fresh.replace(params=extra))
    fewer = dict(fresh.params, graft={})
    with pytest.raises(ValueError, match="extra parameters \\(1\\): graft/b"):
        ck.restore(fresh.replace(params=fewer))
    wrong = dict(fresh.params, graft={"b": jnp.ones(5)})
    with pytest.raises(ValueError, match="graft/b: saved \\(3,\\), expected \\(5,\\)"):
        ck.restore(fresh.replace(params=wrong))
    with pytest.raises(ValueError, match="frame params missing"):
        ck.save(st, dict(META, frame=None))
    with pytest.raises(ValueError, match="missing \\['norm_stats'\\]"):
        ck.save(st, {k: v for k, v in META.items() if k != "norm_stats"})
    host, _ = CheckpointManager(tmp_path / "ck").restore_groups(["host"], fresh.params)
    np.testing.assert_array_equal(host["host"]["w"], np.asarray(st.params["host"]["w"]))
    with pytest.raises(FileNotFoundError):
        CheckpointManager(tmp_path / "empty").restore(fresh)


def test_config_dict_roundtrip():
    import dataclasses

    @dataclasses.dataclass(frozen=True)
    class Inner:
        hw: tuple[int, int] = (18, 24)

    @dataclasses.dataclass(frozen=True)
    class Outer:
        opt: OptimizerConfig = OptimizerConfig()
        inner: Inner = Inner()
        tasks: tuple[str, ...] = ("a", "b")
        init: str | None = None

    c = Outer(opt=OptimizerConfig(peak_lr=3e-4), tasks=("x",), init="dir")
    assert config_from_dict(Outer, config_to_dict(c)) == c
    with pytest.raises(ValueError, match="unknown config fields \\['zzz'\\]"):
        config_from_dict(Outer, {"zzz": 1})
    partial = {k: v for k, v in config_to_dict(c).items() if k != "init"}
    with pytest.raises(ValueError, match="missing config fields \\['init'\\]"):  # no silent defaults
        config_from_dict(Outer, partial)


def test_mesh_and_fsdp_sharding():
    mesh = make_mesh()
    assert mesh.axis_names == ("data", "fsdp") and mesh.devices.size == len(jax.devices())
    b = shard_batch(_batch(8), mesh)
    assert b["x"].shape == (8, 4)
    with pytest.raises(ValueError, match="fsdp_devices"):
        make_mesh(fsdp_devices=len(jax.devices()) + 1)
    sh = fsdp_sharding({"big": jax.ShapeDtypeStruct((1024, 2048), jnp.float32)}, mesh, min_size_mbytes=1)
    if len(jax.devices()) == 1:  # fsdp size 1: everything replicated (the split is checked on 2 devices)
        assert sh["big"].spec == jax.sharding.PartitionSpec()


def _saved(tmp_path, name: str, seed: int = 0):
    """A step-0 checkpoint whose one large array, params/host/w (64 x 64 random f32), fills the largest
    orbax data file (arrays under 1 KiB are inlined in its index)."""
    r = np.random.default_rng(seed)
    params = {"host": {"w": jnp.asarray(r.standard_normal((64, 64)), jnp.float32), "b": jnp.ones(3)}}
    opts = {"host": make_optimizer(OptimizerConfig(peak_lr=1e-2, warmup_steps=1, decay_steps=10))}
    st = init_train_state(params, opts, 0)
    CheckpointManager(tmp_path / name).save(st, META)
    return st


def _largest_array_file(ckpt_dir):
    return max((ckpt_dir / "0" / "state").rglob("ocdbt.process_0/d/*"), key=lambda f: f.stat().st_size)


def test_checksums_are_the_sha256_of_every_saved_array(tmp_path):
    st = _saved(tmp_path, "ck")
    sums = CheckpointManager(tmp_path / "ck").read_meta()["checksums"]
    leaves = jax.tree_util.tree_leaves_with_path(st.to_dict())
    assert len(sums) == len(leaves) == 10  # step, rng, 2 params, their Adam mu and nu, 2 step counts
    w = np.asarray(st.params["host"]["w"])
    assert sums["params/host/w"] == hashlib.sha256(w.tobytes()).hexdigest()
    assert sums["step"] == hashlib.sha256(np.int32(0).tobytes()).hexdigest()


def test_the_one_fingerprint_keeps_the_values_kept_results_store(tmp_path):
    """graft_jax.train.fingerprint (evaluation's partial files, kept evaluations, diagnostics) gives what
    CheckpointManager.fingerprint gave before it became this function, the value that the kept evaluations
    in benchmarks/results store (pinned: a retrained tiny checkpoint, another seed, the shipped base)."""
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks", "assets")
    pinned = {tmp_path / "ck0": "354f085dfd15b3e22908f7fa707f66bf0554040d71042ae7e2c0f415a58f8c8d",
              tmp_path / "ck1": "47e69935186edd7a06a25e72bc18a5fc9f896ab2bdb2f538063b6c226d750dc4",
              os.path.join(root, "dit_mini_base", "checkpoints"):
                  "cd943dfb7725c11e0abfced7cd2142a46a66fa51112483e7c2845b31a2814a14"}
    _saved(tmp_path, "ck0", seed=0)
    _saved(tmp_path, "ck1", seed=1)
    for directory, value in pinned.items():
        with CheckpointManager(directory) as ck:
            meta = ck.read_meta()
        assert fingerprint(meta) == value == hashlib.sha256(
            json.dumps(meta["checksums"], sort_keys=True).encode()).hexdigest()


# orbax reads the arrays concurrently: the reads left when the first one fails are finished before the
# refusal is raised, so none ends unawaited (a PytestUnraisableExceptionWarning is an error here).
@pytest.mark.filterwarnings("error::pytest.PytestUnraisableExceptionWarning")
def test_corrupt_checkpoints_are_refused_by_entry(tmp_path):
    """A flipped byte, a truncated or a missing array file, or another checkpoint's meta: a ValueError
    naming the checkpoint and the entry, from restore and restore_groups alike (the same manager reads
    again after a refusal)."""
    st = _saved(tmp_path, "ref")
    _saved(tmp_path, "other", seed=1)  # same structure and step, other weights

    def flip(f):
        b = bytearray(f.read_bytes())
        b[len(b) // 2] ^= 0xFF  # inside w's zstd block: it decodes, to other numbers
        f.write_bytes(bytes(b))

    def swap_meta(_):
        shutil.copy(tmp_path / "other" / "0" / "meta" / "metadata", tmp_path / "swap_meta" / "0" / "meta")

    cases = {
        "flip": (flip, r"integrity check failed: checksum mismatch \(1\): params/host/w \(the array files"),
        "truncate": (lambda f: f.write_bytes(f.read_bytes()[: f.stat().st_size // 2]),
                     r"cannot read its arrays \(entry params/host/w\): a file is missing, truncated"),
        "missing": (lambda f: f.unlink(), r"cannot read its arrays \(entry params/host/w\)"),
        "swap_meta": (swap_meta, r"checksum mismatch \(1\): params/host/w"),
    }
    for name, (corrupt, match) in cases.items():
        d = tmp_path / name
        shutil.copytree(tmp_path / "ref", d)
        corrupt(_largest_array_file(d))
        ck = CheckpointManager(d)
        where = re.escape(f"checkpoint {d} step 0: ")
        with pytest.raises(ValueError, match=where + ".*" + match):
            ck.restore(st)
        with pytest.raises(ValueError, match=where + ".*" + match):
            ck.restore_groups(["host"], st.params)
        gc.collect()  # an abandoned read would be collected here, and warn


def test_checkpoint_without_checksums_loads_unverified(tmp_path):
    """A checkpoint written before checksums (the shipped base's format until they were added) loads."""
    st = _saved(tmp_path, "old")
    path = tmp_path / "old" / "0" / "meta" / "metadata"
    meta = json.loads(path.read_text())
    path.write_text(json.dumps({k: v for k, v in meta.items() if k != "checksums"}))
    back, meta = CheckpointManager(tmp_path / "old").restore(st)
    assert "checksums" not in meta
    np.testing.assert_array_equal(np.asarray(back.params["host"]["w"]), np.asarray(st.params["host"]["w"]))


def test_restore_casts_after_verifying_in_the_saved_dtype(tmp_path):
    st = _saved(tmp_path, "ck")
    target = st.replace(params={"host": jax.tree.map(lambda x: x.astype(jnp.bfloat16), st.params["host"])})
    back, _ = CheckpointManager(tmp_path / "ck").restore(target)  # checksums of the f32 bytes still match
    w = back.params["host"]["w"]
    assert w.dtype == jnp.bfloat16
    np.testing.assert_array_equal(np.asarray(w), np.asarray(st.params["host"]["w"].astype(jnp.bfloat16)))


def test_checkpoint_loads_without_pickle(tmp_path, no_pickle):
    st = _saved(tmp_path, "ck")
    ck = CheckpointManager(tmp_path / "ck")
    with no_pickle():
        back, meta = ck.restore(st)
        host, _ = ck.restore_groups(["host"], st.params)
    assert meta["data_position"] == 3
    np.testing.assert_array_equal(host["host"]["w"], np.asarray(st.params["host"]["w"]))
    np.testing.assert_array_equal(np.asarray(back.params["host"]["w"]), np.asarray(st.params["host"]["w"]))


def test_shipped_base_checkpoint_carries_and_passes_its_checksums():
    """benchmarks/assets/pi05_mini_base: saved before checksums existed, given them later (base.json's
    note); every one of its arrays verifies on restore."""
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks", "assets")
    ck = CheckpointManager(os.path.join(root, "pi05_mini_base", "checkpoints"))
    saved = ck.saved_tree()["params"]
    target = jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype), saved)
    params, meta = ck.restore_groups(["host"], target)  # verifies all arrays, not only the host's
    assert ck.latest_step() == 4000 and len(meta["checksums"]) == 49
    w = params["host"]["action_out_proj"]["kernel"]["value"]
    assert w.dtype == jnp.bfloat16 and meta["checksums"]["params/host/action_out_proj/kernel/value"] == (
        hashlib.sha256(np.asarray(w).tobytes()).hexdigest())


def test_gpu_trained_base_restores_on_this_device():
    """benchmarks/assets/dit_mini_base was saved on a GPU: orbax's saved sharding names cuda:0, which a
    CPU process has not. Both restore paths place its arrays here, and every array verifies."""
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "benchmarks", "assets")
    ck = CheckpointManager(os.path.join(root, "dit_mini_base", "checkpoints"))
    assert "cuda" in open(os.path.join(root, "dit_mini_base/checkpoints/12000/state/_sharding")).read()
    saved = ck.saved_tree()["params"]
    target = jax.tree.map(lambda m: jax.ShapeDtypeStruct(m.shape, m.dtype), saved)
    params, meta = ck.restore_groups(["host"], target)
    assert ck.latest_step() == 12000 and meta["config"]["host"] == "dit_mini_base"
    flat = dict(jax.tree_util.tree_flatten_with_path(params["host"])[0])
    assert len(flat) == sum(k.startswith("params/host/") for k in meta["checksums"]) > 100
    for path, w in flat.items():
        name = "params/host/" + "/".join(str(k.key) for k in path)
        assert hashlib.sha256(np.asarray(w).tobytes()).hexdigest() == meta["checksums"][name]
