"""The trainer's step against its FLOP floor (issue 12, "Training speed"): where the time goes.

    python -m benchmarks.perf.train_step                       # pi05_mini_base, batch 32, this machine
    python -m benchmarks.perf.train_step --host pi05_mini --batch 32
    python -m benchmarks.perf.train_step --host pi05_gpu --steps 20  # one GPU: bf16, batch 128
    python -m benchmarks.perf.train_step --microbatches 1            # the whole batch in one pass
    python -m benchmarks.perf.train_step --host pi05_mini --vs-base  # + its base's step, side by side

Floor = 3 x the forward FLOPs (forward + backward), counted analytically for pi05 hosts
(benchmarks.perf.host_latency.host_flops; XLA's own count is printed beside it; for a DiT host, which has
no analytic count yet, XLA's count x the gradient slices: "flops_source" in the JSON), divided by the
matmul rate measured here on a large float32 matmul on the CPU, and by the nominal peak (the MFU's) on a
GPU. Timed, side by side in one run: the jitted
step alone on a device-resident batch (compiled as the trainer does, and with XLA's default
options), and the trainer's whole iteration (benchmarks.run.train: sample indices, build the batch on the
host and copy it in, ahead of the step in threads, step; batch assembly alone timed beside it; XLA's
defaults only on the CPU, where the trainer's options differ). Throughput:
samples/s of the step alone, MFU = floor FLOPs / step time / peak (800 TFLOP/s bf16, an H100's
nominal, on a GPU; the measured matmul rate on the CPU), and the device's peak memory
(memory_stats()["peak_bytes_in_use"], None where the backend has none). Batch and dtype default to
the host's benchmarks.run.train preset (HOST_PRESETS), and so does `microbatches` (the CPU presets' 4:
the gradient over 4 sequential slices of the batch, so a slice's activations stay in cache).
JSON: benchmarks/results/train_step_<device>_<host>.json.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import os
import platform
import re
import statistics
import sys
import time
from types import SimpleNamespace
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro

import hosts
from benchmarks import policy
from benchmarks.data.fileio import write_json
from benchmarks.data.loader import BatchSampler, prefetch
from benchmarks.perf.host_latency import host_flops
from benchmarks.perf.peaks import H100_FLOPS, matmul_rate
from benchmarks.perf.scaling import synthetic_frames
from benchmarks.run import train as T
from benchmarks.sim import cpu_compiler_options
from graft_jax.train import init_train_state, make_optimizer, make_train_step
from graft_jax.train.normalize import fit_norm_stats

# host -> the benchmarks.run.train preset whose optimizer, batch and dtype its step uses (pi05_tiny: tests and
# the CPU dry run of benchmarks/perf/gpu_suite.sh)
HOST_PRESETS = {
    "pi05_mini_base": "pi05_mini_base",
    "pi05_mini": "pi05_mini_graft",
    "pi05_mini_conv_base": "pi05_mini_base",  # the conv stem (benchmarks.run.train.conv_stem_in_loop)
    "pi05_gpu_base": "pi05_gpu_base",
    "pi05_gpu": "pi05_gpu_graft",
    "pi05_tiny": "pi05_mini_graft",
    "pi05_tiny_base": "pi05_mini_base",  # pi05_tiny's --vs-base
    "dit_mini_base": "dit_mini_base",  # floor from XLA's FLOP count (no analytic DiT count yet)
    "dit_mini": "dit_mini_graft",  # the experiment's grafted host (--vs-base: beside dit_mini_base)
    "dit_tiny": "dit_mini_graft",  # tests (benchmarks.perf.graft_cost)
    "dit_tiny_base": "dit_mini_base",
}


def xla_flops_of(compiled) -> float:
    """XLA's FLOP count of a compiled executable (NaN where the backend reports none; older jax returns a
    list of one dict per device program)."""
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost.get("flops", float("nan"))) if cost else float("nan")


def provenance(module: str) -> dict:
    """command (this process's arguments after `python -m module`), date, device and versions: the head of
    every JSON the perf scripts here write."""
    dev = jax.devices()[0]
    return {
        "command": " ".join([f"python -m {module}", *sys.argv[1:]]),
        "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
        "device": {"platform": dev.platform, "kind": dev.device_kind, "cpus": os.cpu_count(),
                   "machine": platform.machine(), "load_avg_end": list(os.getloadavg())},
        "versions": {"python": platform.python_version(), "jax": jax.__version__},
    }


def _setup(host: str, batch: int | None, microbatches: int | None, n_frames: int,
           tap_pool: int | None = None, attention: str | None = None) -> SimpleNamespace:
    """The host's train step as benchmarks.run.train builds it, on n_frames synthetic frames (random taps for
    a grafted host), with its initial state, graphdef and the trainer's per-step batch assembly
    host_batch(i). tap_pool: the bank's (benchmarks.run.train's --graft.tap-pool; None: the preset's);
    attention: the host's kernel (--host-overrides.attention; None: the preset's)."""
    tcfg = T.get_preset(HOST_PRESETS[host])
    batch = batch or tcfg.batch_size
    microbatches = microbatches or tcfg.microbatches
    dtype = jnp.bfloat16 if tcfg.dtype == "bfloat16" else jnp.float32  # as benchmarks.run.train
    graft = None if tap_pool is None else hosts.GraftOverrides(tap_pool=tap_pool)
    cfg = policy.host_config(host, graft=graft)
    if attention is not None:
        cfg = hosts.HostOverrides(attention=attention).apply(cfg)
    probe = cfg if cfg.graft is not None else policy.host_config(host.removesuffix("_base"), graft=graft)
    frames = synthetic_frames(probe, n_frames, 0)
    norm = fit_norm_stats(frames["state"], frames["actions"])
    frame = policy.fit_frame_from(frames, probe.graft.bank.grid_hw)
    taps = None
    if cfg.graft is not None:
        rng = np.random.default_rng(1)
        taps = tuple(rng.standard_normal((n_frames, cfg.num_views, cfg.graft.bank.tap_tokens, ch))
                     .astype(np.float16) for ch in cfg.graft.bank.tap_channels)
    graphdef, params = policy.init_params(cfg, frame, 0, dtype)
    groups = ("graft", "host") if cfg.graft is not None else ("host",)
    opts = {g: make_optimizer(tcfg.optimizer) for g in groups}

    def loss(p, b, key):  # benchmarks.run.train's loss closure
        return hosts.loss_fn(policy.merge(graphdef, p), b, key, train=True)

    sampler = BatchSampler(n_frames, batch, 0)

    def host_batch(i):  # the trainer's per-step batch assembly (benchmarks.run.train.train)
        idx = sampler.indices(i)
        raw = {k: v[idx] for k, v in frames.items() if k != "instruction"}
        raw["instruction"] = [frames["instruction"][j] for j in idx]
        return policy.to_batch(raw, cfg, norm, None if taps is None else tuple(t[idx] for t in taps))

    return SimpleNamespace(cfg=cfg, batch=batch, microbatches=microbatches, dtype=dtype, graphdef=graphdef,
                           train_step=make_train_step(loss, opts, groups, 1.0, microbatches),
                           state=init_train_state(params, opts, 0), host_batch=host_batch)


def run(host: str, batch: int | None, steps: int, n_frames: int = 256,
        microbatches: int | None = None, vs_base: bool = False, tap_pool: int | None = None,
        attention: str | None = None) -> dict:
    s = _setup(host, batch, microbatches, n_frames, tap_pool, attention)
    cfg, batch, microbatches, dtype, train_step, state, host_batch = (
        s.cfg, s.batch, s.microbatches, s.dtype, s.train_step, s.state, s.host_batch)
    base = None
    if vs_base:  # the host's base at the same batch and slices, its step timed in the same loop
        if cfg.graft is None or f"{host}_base" not in HOST_PRESETS:
            raise ValueError(f"vs_base: expected a grafted host with a *_base preset, got {host!r}")
        base = _setup(f"{host}_base", batch, microbatches, n_frames, attention=attention)
        base.compiled = jax.jit(base.train_step, compiler_options=cpu_compiler_options()).lower(
            base.state, base.host_batch(0)).compile()
        base.flops_xla = xla_flops_of(base.compiled)
        base.resident = jax.device_put(base.host_batch(0))
        jax.block_until_ready(base.compiled(base.state, base.resident))
        base.step_s = []

    # The trainer compiles with benchmarks.sim.cpu_compiler_options (no YNNPACK fusions on the CPU);
    # XLA's defaults are timed beside it.
    on_cpu = jax.default_backend() == "cpu"
    variants = {"trainer": cpu_compiler_options(), **({"xla_default": None} if on_cpu else {})}
    compiled, compile_s = {}, {}
    for name, options in variants.items():
        t0 = time.perf_counter()
        compiled[name] = jax.jit(train_step, compiler_options=options).lower(state, host_batch(0)).compile()
        compile_s[name] = time.perf_counter() - t0
    xla_flops = xla_flops_of(compiled["trainer"])

    resident = jax.device_put(host_batch(0))
    for fn in compiled.values():
        jax.block_until_ready(fn(state, resident))
    step_s, loop_s, assemble_s = {n: [] for n in compiled}, [], []
    for i in range(steps):  # interleaved: every variant (and the base) sees the same machine load
        for name, fn in compiled.items():
            t0 = time.perf_counter()
            out = fn(state, resident)  # not donated: each variant steps from the same state
            jax.block_until_ready(out)
            step_s[name].append(time.perf_counter() - t0)
        if base is not None:
            t0 = time.perf_counter()
            jax.block_until_ready(base.compiled(base.state, base.resident))
            base.step_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        host_batch(i + 1)
        assemble_s.append(time.perf_counter() - t0)
    # The trainer's loop: its batches built ahead in threads (benchmarks.data.loader.prefetch, as
    # benchmarks.run.train), the loss read back every step (the trainer only when it logs: this is the slower
    # bound).
    batches = prefetch(lambda i: jax.device_put(host_batch(i)), range(1, steps + 1), T.PREFETCH_DEPTH)
    t0, losses = time.perf_counter(), []
    for b in batches:
        state, m = compiled["trainer"](state, b)
        losses.append(float(m["loss"]))
        loop_s.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
    if not all(math.isfinite(x) for x in losses):  # a fast kernel that trains to NaN is no result
        raise RuntimeError(f"{host}: the trainer's losses are not finite ({cfg.attention}): {losses}")
    rate = matmul_rate(jnp.float32, reps=20)
    peak = rate if on_cpu else H100_FLOPS[jnp.dtype(dtype).name]
    peak_source = "measured_cpu" if on_cpu else "h100_nominal"
    mem = jax.devices()[0].memory_stats() or {}
    counts = hosts.count_params(cfg)
    if hosts.family_name(cfg) == "pi05":  # counted analytically (host_latency.host_flops)
        f = host_flops(cfg, batch, counts)
        fwd = f["prefix"] + f["step_base"] + f["graft_step"] + f["bank_build"]
        train_flops, flops_source = 3.0 * fwd, "analytic"
    else:  # no analytic count for this family yet: XLA's own count of the compiled step, whose scan over
        # gradient slices it counts once (the loop body), hence x microbatches
        train_flops, flops_source = xla_flops * microbatches, "xla_cost_analysis_x_microbatches"
    floor_s = train_flops / peak  # on a GPU the nominal peak: a float32 1024^3 matmul there reads ~7 TFLOP/s
    med = {n: statistics.median(v) for n, v in step_s.items()}
    med_step, med_loop = med["trainer"], statistics.median(loop_s)
    xla_default = med.get("xla_default")
    return {
        **provenance("benchmarks.perf.train_step"),
        "host": host, "tap_pool": None if cfg.graft is None else cfg.graft.bank.tap_pool,
        "attention": cfg.attention,
        "train_preset": HOST_PRESETS[host], "batch": batch, "microbatches": microbatches,
        "dtype": jnp.dtype(dtype).name,
        "steps_timed": steps, "params": counts,
        "flops_floor": train_flops, "flops_source": flops_source, "flops_xla": xla_flops,
        "flops_analytic": train_flops if flops_source == "analytic" else None,
        "matmul_flops_per_s": rate, "floor_s": floor_s, "compile_s": compile_s["trainer"],
        "step_s_median": med_step, "trainer_iteration_s_median": med_loop,
        "batch_assembly_s_median": statistics.median(assemble_s),
        "step_over_floor": med_step / floor_s, "trainer_over_floor": med_loop / floor_s,
        "samples_per_s": batch / med_step, "trainer_samples_per_s": batch / med_loop,
        "mfu": train_flops / med_step / peak, "mfu_peak_flops_s": peak, "mfu_peak_source": peak_source,
        "peak_bytes_in_use": mem.get("peak_bytes_in_use"), "bytes_limit": mem.get("bytes_limit"),
        "xla_default_step_s_median": xla_default,
        "xla_default_over_trainer": None if xla_default is None else xla_default / med_step,
        "compile_s_by_variant": compile_s, "step_s": step_s, "trainer_iteration_s": loop_s,
        "trainer_losses": losses,
        **({} if base is None else {
            "base_host": f"{host}_base", "base_step_s_median": statistics.median(base.step_s),
            "graft_over_base": med_step / statistics.median(base.step_s), "base_step_s": base.step_s,
            # XLA's counts of the two compiled steps (a scan's body counted once in both: same slices)
            "base_flops_xla": base.flops_xla, "flops_xla_graft_over_base": xla_flops / base.flops_xla}),
    }


@dataclasses.dataclass(frozen=True)
class StepArgs:
    host: Literal[tuple(HOST_PRESETS)] = "pi05_mini_base"  # type: ignore[valid-type]
    batch: int | None = None
    """default: the host's benchmarks.run.train preset's batch_size"""
    microbatches: int | None = None
    """default: the preset's (benchmarks.run.train TrainConfig.microbatches)"""
    steps: int = 10
    out: str | None = None
    vs_base: bool = False
    """also time the grafted host's *_base step, interleaved in the same loop: graft_over_base in the JSON"""
    tap_pool: int | None = None
    """the bank's tap_pool (benchmarks.run.train's --graft.tap-pool 2 pools the 18x24 taps onto a 9x12 bank);
    default: the preset's"""
    attention: hosts.AttentionImpl | None = None
    """the host's attention kernel (hosts.core.layers.attend; cudnn: GPU only); default: the preset's"""


def main(argv: list[str] | None = None) -> dict:
    a = tyro.cli(StepArgs, args=argv, description=__doc__.splitlines()[0])
    rec = run(a.host, a.batch, a.steps, microbatches=a.microbatches, vs_base=a.vs_base, tap_pool=a.tap_pool,
              attention=a.attention)
    kind = re.sub(r"[^a-z0-9]+", "_", rec["device"]["platform"]).strip("_")
    path = a.out or os.path.join("benchmarks", "results", f"train_step_{kind}_{a.host}.json")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_json(path, rec)
    print(f"{'host':16} {'batch':>5} {'GFLOP':>7} {'XLA GFLOP':>9} {'matmul GF/s':>11} {'floor s':>8} "
          f"{'step s':>7} {'x floor':>7} {'trainer s':>9} {'x floor':>7} {'compile s':>9}")
    print(f"{a.host:16} {rec['batch']:>5} {rec['flops_floor'] / 1e9:>7.1f} {rec['flops_xla'] / 1e9:>9.1f} "
          f"{rec['matmul_flops_per_s'] / 1e9:>11.1f} {rec['floor_s']:>8.3f} {rec['step_s_median']:>7.3f} "
          f"{rec['step_over_floor']:>7.2f} {rec['trainer_iteration_s_median']:>9.3f} "
          f"{rec['trainer_over_floor']:>7.2f} {rec['compile_s']:>9.1f}")
    mem = "n/a" if rec["peak_bytes_in_use"] is None else f"{rec['peak_bytes_in_use'] / 2**30:.2f} GiB"
    print(f"{rec['samples_per_s']:.1f} samples/s, MFU {rec['mfu']:.3f} of "
          f"{rec['mfu_peak_flops_s'] / 1e12:.1f} TFLOP/s ({rec['mfu_peak_source']}), peak memory {mem}")
    if rec["xla_default_step_s_median"] is not None:
        print(f"XLA default options (YNNPACK fusions on): step {rec['xla_default_step_s_median']:.3f} s, "
              f"{rec['xla_default_over_trainer']:.2f}x the trainer's step")
    if "graft_over_base" in rec:
        print(f"{rec['base_host']} step {rec['base_step_s_median']:.3f} s, timed beside it: "
              f"graft / base {rec['graft_over_base']:.2f}x "
              f"(XLA FLOPs {rec['flops_xla_graft_over_base']:.2f}x)")
    print(f"wrote {path}")
    return rec


if __name__ == "__main__":
    main()
