"""graft_jax.train: openpi's schedule and clipping, grouped steps, strict checkpoints, sharding."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from graft_jax.config import config_from_dict, config_to_dict
from graft_jax.train import (
    CheckpointManager,
    OptimizerConfig,
    clip_global_norm,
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
