"""Where a train step's device time goes: a jax.profiler trace of a few compiled steps, its GPU kernels
summed by name and by kind (matmul, attention, copy, the rest), per step (issue 40: "the trace says why").

    python -m benchmarks.perf.step_profile --host pi05_gpu --attention cudnn   # one GPU, ~1 min
    python -m benchmarks.perf.step_profile --host pi05_tiny --batch 2 --microbatches 1  # the CPU: plumbing

The step is benchmarks.perf.train_step's (benchmarks.run.train's step on its preset's optimizer, batch
and dtype). The trace is written with create_perfetto_trace, whose JSON this reads: the kernels are the
complete events of the device's stream threads ("Stream ..."; the "XLA Ops" / "XLA Modules" lines are the
same time again, so they are not summed). On the CPU there are no stream threads and the table is empty;
the wall time per step is still written. JSON under benchmarks/results/ with the command, device,
versions and date.
"""

from __future__ import annotations

import collections
import dataclasses
import glob
import gzip
import json
import os
import re
import tempfile
import time
from typing import Any

import jax
import jax.numpy as jnp
import tyro

import hosts
from benchmarks.data.fileio import write_json
from benchmarks.perf.train_step import HOST_PRESETS, _setup, provenance
from benchmarks.sim import cpu_compiler_options

# kernel name -> kind, first match wins (cuBLAS / CUTLASS GEMMs, cuDNN's fused attention, copies)
KINDS = (("attention", re.compile(r"fmha|flash|cudnn|sdpa|attention", re.I)),
         ("matmul", re.compile(r"gemm|cutlass|cublas|xmma|nvjet|wgmma|sm\d+_.*(tn|nt|nn|tt)", re.I)),
         ("copy", re.compile(r"memcpy|memset|copy", re.I)))


@dataclasses.dataclass(frozen=True)
class ProfileArgs:
    host: str = "pi05_gpu"  # a benchmarks.perf.train_step host (its benchmarks.run.train preset)
    batch: int | None = None  # None: the preset's
    microbatches: int | None = None  # None: the preset's (TrainConfig.microbatches)
    steps: int = 3  # traced steps, after two untraced
    attention: hosts.AttentionImpl | None = None  # the host's kernel (None: the preset's)
    top: int = 25  # kernels listed by name
    out: str | None = None  # JSON path (default benchmarks/results/step_profile_<device>_<host>.json)


def kind_of(name: str) -> str:
    return next((k for k, pattern in KINDS if pattern.search(name)), "other")


def summarise_trace(trace: dict[str, Any], steps: int, top: int) -> dict[str, Any]:
    """Kernel time per step (ms) of a perfetto JSON trace: by kind, and the top names, from the complete
    ("X") events of threads named "Stream ..." of processes named "/device:..."."""
    proc, thread = {}, {}
    for e in trace.get("traceEvents", []):
        if e.get("ph") == "M" and e.get("name") == "process_name":
            proc[e["pid"]] = e["args"]["name"]
        elif e.get("ph") == "M" and e.get("name") == "thread_name":
            thread[(e["pid"], e["tid"])] = e["args"]["name"]
    by_name: collections.Counter = collections.Counter()
    count: collections.Counter = collections.Counter()
    lines: collections.Counter = collections.Counter()  # every line's time: what the filter below kept
    for e in trace.get("traceEvents", []):
        if e.get("ph") != "X" or "dur" not in e:
            continue
        pname, tname = proc.get(e["pid"], str(e["pid"])), thread.get((e["pid"], e.get("tid")), "")
        ms = float(e["dur"]) / 1e3
        lines[f"{pname} | {tname or e.get('tid')}"] += ms  # us -> ms
        if pname.startswith("/device:") and tname.startswith("Stream"):
            by_name[e["name"]] += ms
            count[e["name"]] += 1
    by_kind: collections.Counter = collections.Counter()
    for name, ms in by_name.items():
        by_kind[kind_of(name)] += ms
    total = sum(by_name.values())
    return {
        "kernel_ms_per_step": total / steps,
        "by_kind_ms_per_step": {k: by_kind[k] / steps for k in ("matmul", "attention", "copy", "other")},
        "top": [{"name": n, "kind": kind_of(n), "ms_per_step": ms / steps, "calls_per_step": count[n] / steps,
                 "share": ms / total if total else 0.0} for n, ms in by_name.most_common(top)],
        "distinct_kernels": len(by_name),
        "launches_per_step": sum(count.values()) / steps,
        "lines_ms_per_step": {k: v / steps for k, v in lines.most_common(40)},
    }


def run(a: ProfileArgs) -> dict[str, Any]:
    if a.host not in HOST_PRESETS:
        raise ValueError(f"host: expected one of {', '.join(HOST_PRESETS)}, got {a.host!r}")
    if a.steps < 1:
        raise ValueError(f"steps: expected >= 1, got {a.steps}")
    s = _setup(a.host, a.batch, a.microbatches, 64, attention=a.attention)
    batch = jax.device_put(s.host_batch(0))
    step = jax.jit(s.train_step, donate_argnums=0, compiler_options=cpu_compiler_options())
    state = s.state
    for _ in range(2):  # compile, then one more so the trace holds no compilation
        state, m = step(state, batch)
    jax.block_until_ready(m)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            for _ in range(a.steps):
                state, m = step(state, batch)
            jax.block_until_ready(m)
        wall = (time.perf_counter() - t0) / a.steps
        paths = glob.glob(os.path.join(tmp, "**", "perfetto_trace.json.gz"), recursive=True)
        if not paths:
            raise RuntimeError(f"jax.profiler wrote no perfetto_trace.json.gz under {tmp}")
        with gzip.open(paths[0], "rt") as f:
            trace = json.load(f)
    return {**provenance("benchmarks.perf.step_profile"), "host": a.host, "batch": s.batch,
           "attention": s.cfg.attention, "dtype": jnp.dtype(s.dtype).name,
           "steps": a.steps, "traced_wall_s_per_step": wall, **summarise_trace(trace, a.steps, a.top)}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    a = tyro.cli(ProfileArgs, args=argv, description=__doc__.splitlines()[0])
    rec = run(a)
    kind = re.sub(r"[^a-z0-9]+", "_", rec["device"]["kind"].lower()).strip("_")
    path = a.out or os.path.join("benchmarks", "results", f"step_profile_{kind}_{a.host}.json")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_json(path, rec)
    ks = rec["by_kind_ms_per_step"]
    print(f"{a.host} batch {rec['batch']} ({rec['attention']} attention) on {rec['device']['kind']}: traced "
          f"{1e3 * rec['traced_wall_s_per_step']:.1f} ms a step, kernels {rec['kernel_ms_per_step']:.1f} ms "
          f"({rec['launches_per_step']:.0f} launches, {rec['distinct_kernels']} distinct)")
    print("  " + ", ".join(f"{k} {v:.1f} ms" for k, v in ks.items()))
    print(f"{'ms/step':>8} {'calls':>6} {'share':>6} {'kind':>9}  kernel")
    for t in rec["top"]:
        print(f"{t['ms_per_step']:>8.2f} {t['calls_per_step']:>6.0f} {t['share']:>6.1%} {t['kind']:>9}  "
              f"{t['name'][:110]}")
    print(f"wrote {path}")
    return rec


if __name__ == "__main__":
    main()
