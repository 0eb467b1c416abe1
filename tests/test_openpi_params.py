"""hosts/pi05 speaks openpi (issue 8): openpi's pi0.5 parameters load into the host and reproduce openpi.

Reference numbers: tests/data/openpi_pi05_dummy.npz, produced by openpi's own code
(dummy Gemma, f32). Tolerance 1e-5 as its README suggests for an f32 reimplementation (1e-4 for
the sincos embedding, whose argument reaches ~1300 rad).
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from graft_jax.graft import zero_banks
from hosts.pi05 import flow
from hosts.pi05.config import HostConfig, ImageEncoderConfig, graft_config_for
from hosts.pi05.gemma import GEMMA_VARIANTS, make_attn_mask
from hosts.pi05.model import Pi05, create_host
from hosts.pi05.openpi_params import load_openpi, openpi_shapes, to_openpi

REF = Path(__file__).resolve().parent / "data" / "openpi_pi05_dummy.npz"  # vendored: data/README.md
TOL = 1e-5
_G = GEMMA_VARIANTS["dummy"]
DUMMY = HostConfig(
    trunk=_G, expert=_G, image=ImageEncoderConfig(4, 16, 1, 32, 2), image_hw=(8, 8), action_dim=8, horizon=5
)
DUMMY_GRAFTED = DUMMY.replace(graft=graft_config_for(DUMMY, tap_channels=(8,), grid_hw=(2, 2), num_heads=4))


@pytest.fixture(scope="module")
def ref():
    with np.load(REF, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def test_reference_arrays_load_without_pickle(no_pickle):
    """The vendored reference is plain arrays: it loads with pickle forbidden, none of object dtype."""
    with no_pickle(), np.load(REF) as data:
        arrays = {k: data[k] for k in data.files}
    assert len(arrays) > 10 and all(a.dtype != object for a in arrays.values())
    assert arrays["x_t"].dtype == np.float32


@pytest.fixture(scope="module")
def tree(ref):
    return {k: v for k, v in ref.items() if "/" in k}


def _outputs(model: Pi05, ref, zero_graft: bool = False):
    """Joint pass, prefix cache, cached step and the 4-step sample in one jit (one compile)."""
    graphdef, state = nnx.split(model)
    args = [jnp.asarray(ref[k]) for k in ("prefix_embs", "prefix_mask", "x_t", "t", "noise")]

    @jax.jit
    def run(state, pe, pm, xt, t, noise):
        m = nnx.merge(graphdef, state)
        gkv = kappa = None
        if zero_graft:
            gkv, kappa = m.graft.bank_kv(zero_banks(m.cfg.graft, pe.shape[0])), jnp.ones((pe.shape[0],))
        v, p_out, s_out = flow.joint_velocity(m, pe, pm, xt, t, gkv, kappa)
        kv, _ = flow.prefix_cache(m, pe, pm)
        vc, sc = flow.cached_velocity(m, kv, pm, xt, t, gkv, kappa)
        x0 = flow.sample_from_prefix(m, pe, pm, noise, int(ref["num_steps"]), gkv, kappa)
        tokens, cond = flow.embed_suffix(m, xt, t)
        return dict(
            v_t_joint=v,
            prefix_out_joint=p_out,
            suffix_out_joint=s_out,
            kv_cache_k=kv[0],
            kv_cache_v=kv[1],
            v_t_cached=vc,
            suffix_out_cached=sc,
            x0_sampled=x0,
            suffix_tokens=tokens,
            adarms_cond=cond,
            time_sincos=flow.posemb_sincos(t, _G.width),
        )

    return jax.tree.map(np.asarray, run(state, *args))


@pytest.fixture(scope="module")
def host(tree):
    model = create_host(DUMMY, seed=0)
    load_openpi(model, tree)
    return model


@pytest.fixture(scope="module")
def out(host, ref):
    return _outputs(host, ref)


@pytest.mark.parametrize(
    "key",
    [
        "v_t_joint",
        "prefix_out_joint",
        "suffix_out_joint",
        "kv_cache_k",
        "kv_cache_v",
        "v_t_cached",
        "suffix_out_cached",
        "x0_sampled",
        "suffix_tokens",
        "adarms_cond",
    ],
)
def test_reproduces_openpi(out, ref, key):
    """Both samples, the padded one (batch 1, tokens 10-11) included, within 1e-5 of openpi's f32."""
    err = np.max(np.abs(out[key] - ref[key]))
    assert out[key].shape == ref[key].shape
    assert err < TOL, f"{key}: max abs error {err:.2e}"


def test_time_sincos(out, ref):
    assert np.max(np.abs(out["time_sincos"] - ref["time_sincos"])) < 1e-4


def test_masks_and_positions(ref):
    """make_attn_mask and the position rules give openpi's masks/positions exactly."""
    im = jnp.asarray(ref["input_mask_joint"])
    assert np.array_equal(make_attn_mask(im, jnp.asarray(ref["ar_mask_joint"])), ref["attn_mask_joint"])
    assert np.array_equal(jnp.cumsum(im, axis=1) - 1, ref["positions_joint"])
    pm = jnp.asarray(ref["prefix_mask"])
    assert np.array_equal(make_attn_mask(pm, jnp.asarray(ref["prefix_ar_mask"])), ref["prefix_attn_mask"])
    sm = jnp.asarray(ref["suffix_mask"])
    full = jnp.concatenate(
        [jnp.broadcast_to(pm[:, None], (2, 5, 12)), make_attn_mask(sm, jnp.asarray(ref["suffix_ar_mask"]))],
        axis=2,
    )
    assert np.array_equal(full, ref["full_attn_mask_cached"])
    assert np.array_equal(jnp.sum(pm, -1)[:, None] + jnp.cumsum(sm, -1) - 1, ref["suffix_positions_cached"])


def test_round_trip_identity(host, tree):
    back = to_openpi(host)
    assert sorted(back) == sorted(tree)
    for k in tree:
        assert back[k].dtype == tree[k].dtype and np.array_equal(back[k], tree[k]), k


@pytest.mark.slow
def test_grafted_host_zero_banks_is_bitwise_the_host(tree, ref, out):
    """The graft attaches to the loaded host unchanged (last third = block 3 of 4); strict zero banks
    give Delta == 0, so every output equals the ungrafted host's bitwise (and openpi's to 1e-5)."""
    model = create_host(DUMMY_GRAFTED, seed=0)
    assert DUMMY_GRAFTED.grafted_blocks == (3,)
    load_openpi(model, tree)
    got = _outputs(model, ref, zero_graft=True)
    for k in ("v_t_joint", "suffix_out_joint", "v_t_cached", "suffix_out_cached", "x0_sampled"):
        assert np.array_equal(got[k], out[k]), k
        assert np.max(np.abs(got[k] - ref[k])) < TOL, k


def test_refuses_bad_tree(host, tree):
    """One removed, one added and one transposed parameter: refused, each named; nothing is written."""
    bad = dict(tree)
    removed = "PaliGemma/llm/layers/mlp_1/linear"
    transposed = "action_in_proj/kernel"
    del bad[removed]
    bad["PaliGemma/llm/layers/attn/extra_einsum/w"] = np.zeros((4, 2))
    bad[transposed] = tree[transposed].T
    before = np.asarray(host.action_in_proj.kernel[...]).copy()
    with pytest.raises(ValueError) as e:
        load_openpi(host, bad)
    msg = str(e.value)
    assert removed in msg and "extra_einsum" in msg and transposed in msg and "(8, 64)" in msg
    assert np.array_equal(np.asarray(host.action_in_proj.kernel[...]), before)


@pytest.mark.parametrize("trunk,expert", [("gemma_2b", "gemma_300m"), ("gemma_300m", "gemma_300m")])
def test_openpi_layouts_any_size(trunk, expert):
    """Shapes of the mapping for openpi's real sizes (eval_shape, no allocation) are openpi's layouts."""
    t, e = GEMMA_VARIANTS[trunk], GEMMA_VARIANTS[expert]
    cfg = DUMMY.replace(trunk=t, expert=e, action_dim=32, horizon=50)
    shapes = openpi_shapes(nnx.eval_shape(lambda: Pi05(cfg, rngs=nnx.Rngs(0))))
    llm = "PaliGemma/llm/layers/"
    for sfx, c in (("", t), ("_1", e)):
        assert shapes[llm + f"attn/q_einsum{sfx}/w"] == (c.depth, c.num_heads, c.width, c.head_dim)
        assert shapes[llm + f"attn/kv_einsum{sfx}/w"] == (c.depth, 2, c.num_kv_heads, c.width, c.head_dim)
        assert shapes[llm + f"attn/attn_vec_einsum{sfx}/w"] == (c.depth, c.num_heads, c.head_dim, c.width)
        assert shapes[llm + f"mlp{sfx}/gating_einsum"] == (c.depth, 2, c.width, c.mlp_dim)
        assert shapes[llm + f"mlp{sfx}/linear"] == (c.depth, c.mlp_dim, c.width)
    assert shapes[llm + "pre_attention_norm_1/Dense_0/kernel"] == (e.depth, e.width, 3 * e.width)
    assert shapes["PaliGemma/llm/final_norm/scale"] == (t.width,)
    assert shapes["action_in_proj/kernel"] == (32, e.width) and shapes["time_mlp_in/kernel"] == (
        e.width,
        e.width,
    )
