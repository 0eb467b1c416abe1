"""benchmarks/perf/attention_impl.py: jax.nn.dot_product_attention given the hosts' arguments computes the
hosts' attention (so the cuDNN row a GPU times is the same function), and bad arguments are refused."""

import pytest

from benchmarks.perf import attention_impl as A


def test_fused_attention_with_our_arguments_is_our_attention_in_float32():
    """The XLA implementation of jax.nn.dot_product_attention, called as the benchmark calls cuDNN's (mask
    as [b 1 t s], scale 1 on pre-scaled q, one KV head for several query heads), agrees with
    hosts.core.layers.attend to float32 rounding, output and all three gradients; off a GPU the cuDNN row
    is an error, not a time."""
    rec = A.measure(A.AttentionArgs(preset="pi05_tiny", dtype="float32", quick=True))
    sh = rec["shapes"]
    assert (sh["t"], sh["n"], sh["k"]) == (A.PRESETS["pi05_tiny"].prefix_len + 8, 2, 1)
    ours, xla = rec["impls"]["ours"], rec["impls"]["xla"]
    assert max(xla["max_rel_diff_vs_ours"].values()) < 1e-5, xla["max_rel_diff_vs_ours"]
    assert ours["forward_ms"] > 0 and xla["forward_backward_ms"] > 0
    assert rec["forward_flops"] == 4.0 * 2 * sh["t"] ** 2 * 2 * 16
    assert "error" in rec["impls"]["cudnn"]


def test_the_prefix_attends_within_itself_and_the_actions_to_everything():
    sh = A.shapes("pi05_tiny", 1)
    *_, mask = A.inputs(sh, "float32")
    p = sh["prefix"]
    assert bool(mask[0, :p, :p].all()) and not bool(mask[0, :p, p:].any()) and bool(mask[0, p:].all())


@pytest.mark.parametrize("kw,field", [({"preset": "nope"}, "preset"), ({"batch": 0}, "batch"),
                                      ({"impls": ("xla",)}, "impls")])
def test_bad_arguments_are_refused_by_name(kw, field):
    with pytest.raises(ValueError, match=field):
        A.AttentionArgs(**kw)


@pytest.mark.parametrize("preset", ["pi05_tiny", "dit_tiny"])
def test_a_hosts_attention_kernel_is_a_checked_config_field_that_old_configs_lack(preset):
    """Both families carry `attention` ("einsum" by default: every preset but pi05's GPU ones, and every
    checkpoint written before the field, keep today's kernel), --host-overrides.attention sets it (the
    graft follows), and a value outside the two is refused by name before anything is built."""
    import dataclasses

    import hosts
    from graft_jax.config import config_from_dict

    cfg = hosts.get_preset(preset)
    assert cfg.attention == "einsum"
    cudnn = hosts.HostOverrides(attention="cudnn").apply(cfg)
    assert cudnn.attention == "cudnn" and cudnn.graft == cfg.graft
    old = {k: v for k, v in dataclasses.asdict(cfg).items() if k != "attention"}
    assert config_from_dict(type(cfg), old).attention == "einsum"
    with pytest.raises(ValueError, match="attention"):
        dataclasses.replace(cfg, attention="flash")


def test_only_the_pi05_gpu_presets_default_to_cudnn():
    """Measured on an H100 (benchmarks/results/gpu_h100_b/): the GPU presets train with cuDNN's kernel;
    every other preset, both families, keeps the openpi-exact einsums."""
    import hosts
    from hosts.dit.config import PRESETS as DIT
    from hosts.pi05.config import PRESETS as PI05

    kernels = {name: hosts.get_preset(name).attention for name in (*PI05, *DIT)}
    assert {n for n, k in kernels.items() if k == "cudnn"} == {"pi05_gpu", "pi05_gpu_base"}
    assert set(kernels.values()) == {"einsum", "cudnn"}


def test_cudnn_is_taken_only_when_asked_on_a_gpu_in_a_half_dtype():
    import jax.numpy as jnp

    from hosts.core.layers import uses_cudnn

    cases = {("cudnn", "gpu", jnp.bfloat16): True, ("cudnn", "gpu", jnp.float16): True,
             ("cudnn", "gpu", jnp.float32): False, ("cudnn", "cpu", jnp.bfloat16): False,
             ("einsum", "gpu", jnp.bfloat16): False}
    assert {c: uses_cudnn(*c) for c in cases} == cases


def test_the_cudnn_kernel_off_a_gpu_is_the_einsum_kernel_bitwise():
    """A checkpoint trained with attention="cudnn" evaluates on a CPU: there attend runs the einsums."""
    import numpy as np

    from hosts.core.layers import attend

    q, k, v, _, mask = A.inputs(A.shapes("pi05_tiny", 2), "float32")
    np.testing.assert_array_equal(np.asarray(attend(q, k, v, mask, "cudnn")),
                                  np.asarray(attend(q, k, v, mask, "einsum")))
