"""benchmarks.perf.step_profile's trace summary on a synthetic perfetto trace: only the device's stream
threads are summed (the "XLA Ops" line repeats the same time), kernels are sorted into kinds by name, and
every figure is per step."""

import pytest

from benchmarks.perf import step_profile


def _trace():
    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 7, "args": {"name": "Stream #13(Compute)"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 8, "args": {"name": "Stream #14(MemcpyD2D)"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 9, "args": {"name": "XLA Ops"}},
            {"ph": "M", "name": "thread_name", "pid": 2, "tid": 1, "args": {"name": "python"}}]

    def x(pid, tid, name, dur_us):
        return {"ph": "X", "pid": pid, "tid": tid, "name": name, "ts": 0, "dur": dur_us}

    kernels = [x(1, 7, "sm90_xmma_gemm_bf16bf16_bf16f32_f32_tn_n_tilesize128x128x64", 3000),
               x(1, 7, "sm90_xmma_gemm_bf16bf16_bf16f32_f32_tn_n_tilesize128x128x64", 1000),
               x(1, 7, "cudnn_generated_fort_native_sdpa_sm90_knob_7_64x128x64_4x1x1_kernel0_0", 1500),
               x(1, 7, "loop_multiply_fusion_3", 500), x(1, 8, "memcpy32_post", 200)]
    repeats = [x(1, 9, "fusion.12", 6200), x(2, 1, "PjitFunction(step)", 9000)]
    return {"traceEvents": meta + kernels + repeats}


def test_summary_sums_the_stream_kernels_by_name_and_kind_per_step():
    s = step_profile.summarise_trace(_trace(), steps=2, top=10)
    assert s["kernel_ms_per_step"] == pytest.approx(6.2 / 2)
    assert s["by_kind_ms_per_step"] == pytest.approx({"matmul": 2.0, "attention": 0.75, "copy": 0.1,
                                                      "other": 0.25})
    top = s["top"][0]
    assert top["kind"] == "matmul" and top["ms_per_step"] == pytest.approx(2.0)
    assert top["calls_per_step"] == 1.0 and top["share"] == pytest.approx(4.0 / 6.2)
    assert s["distinct_kernels"] == 4 and s["launches_per_step"] == 2.5
    assert s["lines_ms_per_step"]["/host:CPU | python"] == pytest.approx(4.5)  # recorded, not summed


def test_a_trace_without_device_streams_has_no_kernels():
    t = _trace()
    t["traceEvents"] = [e for e in t["traceEvents"] if e.get("pid") != 1]
    s = step_profile.summarise_trace(t, steps=1, top=5)
    assert s["kernel_ms_per_step"] == 0.0 and s["top"] == [] and s["launches_per_step"] == 0.0


def test_bad_arguments_are_refused_by_name():
    with pytest.raises(ValueError, match="host"):
        step_profile.run(step_profile.ProfileArgs(host="nope"))
    with pytest.raises(ValueError, match="steps"):
        step_profile.run(step_profile.ProfileArgs(host="pi05_tiny", steps=0))

