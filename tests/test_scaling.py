"""benchmarks.perf.scaling on two forced host devices: 1- and 2-device training agree, the JSON is complete.

One subprocess (XLA_FLAGS must be set before jax starts) trains pi05_tiny on a fixed global batch of 2
for 2 steps on 1 device, on 2 devices data parallel and on 2 devices FSDP (every array sharded). The
global batch, parameters and keys are identical, so the losses may differ only by reduction order:
the brief's tolerance is 1e-5 relative.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.slow  # a subprocess compiling three training runs: `make test-all`
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# Two CPU devices; LLVM at -O0 roughly halves the three compiles (the numbers are not timed here).
XLA_FLAGS = (
    "--xla_force_host_platform_device_count=2 --xla_backend_optimization_level=0 "
    "--xla_llvm_disable_expensive_passes=true"
)


@pytest.fixture(scope="module")
def record(tmp_path_factory):
    out = tmp_path_factory.mktemp("scaling") / "scaling.json"
    env = {**os.environ, "XLA_FLAGS": XLA_FLAGS, "PYTHONPATH": ROOT, "JAX_PLATFORMS": "cpu"}
    env.pop("NCCL_NVLS_ENABLE", None)  # the script must set it itself
    cmd = [
        sys.executable,
        "-m",
        "benchmarks.perf.scaling",
        "--preset",
        "pi05_tiny",
        "--devices",
        "1,2",
        "--global-batch",
        "2",
        "--steps",
        "1",
        "--warmup",
        "1",
        "--check-steps",
        "2",
        "--fsdp-min-mbytes",
        "0",
        "--out",
        str(out),
    ]
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    with open(out) as f:
        return json.load(f)


def _run(record, strategy, n):
    (run,) = [r for r in record["runs"] if r["strategy"] == strategy and r["n"] == n]
    return run


def test_metadata_fields(record):
    assert record["command"].startswith("python -m benchmarks.perf.scaling --preset pi05_tiny")
    assert record["device"] == {"kind": "cpu", "platform": "cpu", "count": 2}
    assert set(record["versions"]) == {"jax", "jaxlib", "flax", "python"}
    assert all(isinstance(v, str) and v for v in record["versions"].values())
    assert record["date"].endswith("+00:00")
    assert record["env"]["NCCL_NVLS_ENABLE"] == "0"
    assert record["env"]["TORCH_SYMM_MEM_DISABLE_MULTICAST"] == "1"
    assert record["env"]["NVSHMEM_DISABLE_NVLS"] == "1"
    assert record["trainable"] == ["graft", "host"]
    assert [(r["strategy"], r["n"]) for r in record["runs"]] == [("dp", 1), ("dp", 2), ("fsdp", 2)]


@pytest.mark.parametrize("strategy", ["dp", "fsdp"])
def test_two_devices_match_one(record, strategy):
    one, two = _run(record, "dp", 1), _run(record, strategy, 2)
    l1, l2 = np.asarray(one["losses"]), np.asarray(two["losses"])
    assert l1.shape == l2.shape == (2,) and np.all(np.isfinite(l1))
    np.testing.assert_allclose(l2, l1, rtol=1e-5, atol=0)
    check = two["loss_check"]
    assert check["ref_global_batch"] == 2 and check["steps"] == 2
    assert check["max_abs_diff"] == pytest.approx(float(np.max(np.abs(l1 - l2))), abs=1e-12)
    assert check["max_rel_diff"] <= 1e-5
    assert l1[1] != l1[0]  # the first update changed the parameters (a live train step)


def test_sharding_and_throughput_fields(record):
    dp1, dp2, fsdp2 = _run(record, "dp", 1), _run(record, "dp", 2), _run(record, "fsdp", 2)
    assert dp1["fsdp_sharded_fraction"] == 0.0 and dp2["fsdp_sharded_fraction"] == 0.0
    assert fsdp2["fsdp_sharded_fraction"] > 0.9  # min size 0: every array with an even axis is split
    for r in (dp1, dp2, fsdp2):
        timed = r["step_s"][r["warmup"] :]
        assert r["samples_per_s"] == pytest.approx(r["global_batch"] * len(timed) / sum(timed), rel=1e-9)
        assert r["median_step_s"] == pytest.approx(float(np.median(timed)), rel=1e-9)
        assert r["efficiency"] == pytest.approx(r["samples_per_s"] / r["n"] / dp1["samples_per_s"], rel=1e-9)
        assert r["memory"] == [None] * r["n"]  # CPU devices report no memory stats
        assert r["compiled_memory"] is None or r["compiled_memory"]["argument_size_in_bytes"] > 0
    assert dp1["efficiency"] == 1.0
