"""Scaling as work grows (issue 40, item 4): four curves in one JSON, one 4-panel log-log plot.

    python -m benchmarks.perf.scaling_curves --quick     # 2-core CPU, small sizes, ~2 min
    python -m benchmarks.perf.scaling_curves             # CPU sizes (~10 min on 2 cores); a GPU: --gpu-sizes

Curves, each point the median wall time of `reps` calls after a compiling call and one warm-up call:
* chunk: the grafted host's whole 10-step action chunk (benchmarks.perf.host_latency's chunk_graft:
  prefix + bank build + Euler steps, one jit) against batch and views. Views vary through the host's config
  (HostConfig.refit(num_views=v): a host with v image views and a v-view bank; below 3 views the two hand
  anchors of the bank's geometry are read from the last view's pose, host_latency._random_obs), so each
  view count is its own (randomly initialised) model.
  FLOPs: host_latency.host_flops (analytic; XLA counts a loop's body once, so its count of a chunk is not
  the chunk's).
* train_step: benchmarks.perf.train_step's _setup and compiled step (the trainer's compiler options and
  the preset's gradient slices) against batch. FLOPs: 3 x the analytic forward, as train_step's floor.
* sim: benchmarks.perf.sim_bench's analytic renderer (3 cameras at 72x96) against batch; frames/s =
  3 x batch / time. FLOPs: XLA's count of the compiled render (not matmul work: a loose floor).
* bank_build: the graft's bank builder from frozen taps (benchmarks.perf.graft_cost.piece_fns' "bank":
  hosts.make_banks) against the grid, BankConfig.tap_pool 3 / 2 / 1 on the 18x24 taps (6x8, 9x12, 18x24).
  FLOPs: XLA's count of the compiled build (benchmarks.perf.train_step.xla_flops_of).
Floor = FLOPs / the matmul rate measured at start (benchmarks.perf.peaks.matmul_rate, a 1024^3 float32
matmul). JSON benchmarks/results/scaling_curves_<platform>.json (train_step.provenance: command, date,
device, versions), PNG beside it; prints a table.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from flax import nnx

import hosts
from benchmarks.analysis.report import save_figure
from benchmarks.data.fileio import write_json
from benchmarks.perf import host_latency as HL
from benchmarks.perf import sim_bench
from benchmarks.perf.graft_cost import piece_fns
from benchmarks.perf.peaks import matmul_rate
from benchmarks.perf.train_step import HOST_PRESETS, _setup, provenance, xla_flops_of
from benchmarks.run import train as T
from benchmarks.sim import cpu_compiler_options
from graft_jax.nnx_utils import jit_split
from hosts.pi05 import PRESETS, create_host, sample_actions

GRIDS = {3: "6x8", 2: "9x12", 1: "18x24"}  # tap_pool on the 18x24 taps -> the bank's grid


def median_s(fn, reps: int, *args) -> float:
    """Median wall seconds of fn(*args) over reps calls, after a compiling call and one warm-up call."""
    return HL._time(fn, reps, *args) / 1e3  # host_latency's timer, in ms


def _point(seconds: float, flops: float | None, rate: float, **fields) -> dict:
    floor = None if flops is None or not np.isfinite(flops) else flops / rate
    return {**fields, "s": seconds, "flops": flops, "floor_s": floor,
            "over_floor": None if floor is None else seconds / floor}


def chunk_curve(preset: str, batches: tuple[int, ...], views: tuple[int, ...], reps: int, rate: float,
                num_steps: int = 10) -> list[dict]:
    """The grafted chunk (host_latency's chunk_graft) at each (views, batch); f32, random weights."""
    rows = []
    for v in views:
        cfg = PRESETS[preset].refit(num_views=v)
        model = create_host(cfg, seed=0, dtype=jnp.float32, param_dtype=jnp.float32)
        counts = hosts.count_params(cfg)
        chunk = jit_split(lambda m, o, k: sample_actions(m, o, k, num_steps, "graft"), model)[0]
        state = nnx.state(model)
        for b in batches:
            obs = HL._random_obs(cfg, b, jnp.float32)
            f = HL.host_flops(cfg, b, counts)
            flops = f["prefix"] + f["bank_build"] + num_steps * (f["step_base"] + f["graft_step"])
            s = median_s(chunk, reps, state, obs, jax.random.key(0))
            rows.append(_point(s, flops, rate, views=v, batch=b, flops_source="analytic_host_flops"))
            _progress("chunk", rows[-1])
    return rows


def train_curve(host: str, batches: tuple[int, ...], reps: int, rate: float) -> list[dict]:
    """train_step's compiled step (the trainer's options and gradient slices, gcd(batch, the preset's)) on a
    device-resident batch."""
    rows, slices = [], T.get_preset(HOST_PRESETS[host]).microbatches
    for b in batches:
        s = _setup(host, b, math.gcd(b, slices), max(b, 16))  # the preset's slices where they divide b
        compiled = jax.jit(s.train_step, compiler_options=cpu_compiler_options()).lower(
            s.state, s.host_batch(0)).compile()
        batch = jax.device_put(s.host_batch(0))
        f = HL.host_flops(s.cfg, b, hosts.count_params(s.cfg))
        flops = 3.0 * (f["prefix"] + f["step_base"] + f["graft_step"] + f["bank_build"])
        t = median_s(compiled, reps, s.state, batch)
        rows.append(_point(t, flops, rate, batch=b, microbatches=s.microbatches,
                           flops_xla=xla_flops_of(compiled), flops_source="analytic_3x_forward",
                           samples_per_s=b / t))
        _progress("train_step", rows[-1])
    return rows


def sim_curve(batches: tuple[int, ...], reps: int, rate: float, task: str = "touch_top",
              config: str = "randomized") -> list[dict]:
    """sim_bench's analytic renderer of 3 views; frames/s = 3 x batch / time."""
    _, reset, renderer = sim_bench.render_fns(task, config)
    render = renderer("analytic")
    rows = []
    for b in batches:
        state = reset(jax.random.split(jax.random.PRNGKey(0), b))
        flops = xla_flops_of(render.lower(state).compile())
        t = median_s(render, reps, state)
        rows.append(_point(t, flops, rate, batch=b, frames_per_s=3 * b / t, flops_source="xla_cost_analysis"))
        _progress("sim", rows[-1])
    return rows


def bank_curve(host: str, batch: int, tap_pools: tuple[int, ...], reps: int, rate: float) -> list[dict]:
    """The bank build (graft_cost.piece_fns' "bank": hosts.make_banks from frozen taps) at each grid."""
    rows = []
    for k in tap_pools:
        s = _setup(host, batch, 1, max(batch, 2), k)
        fns, _ = piece_fns(s)
        fn, _, (obs,) = fns["bank"]
        gp = s.state.params["graft"]
        compiled = jax.jit(fn, compiler_options=cpu_compiler_options()).lower(gp, obs).compile()
        bcfg = s.cfg.graft.bank
        t = median_s(compiled, reps, gp, obs)
        rows.append(_point(t, xla_flops_of(compiled), rate, tap_pool=k, grid_hw=list(bcfg.grid_hw),
                           cells=bcfg.num_tokens, batch=batch, flops_source="xla_cost_analysis"))
        _progress("bank_build", rows[-1])
    return rows


def _progress(name: str, r: dict) -> None:
    keys = {k: r[k] for k in ("views", "batch", "grid_hw") if k in r}
    floor = "-" if r["floor_s"] is None else f"{r['floor_s'] * 1e3:.3f} ms"
    print(f"{name:10s} {keys} {r['s'] * 1e3:10.2f} ms (floor {floor})", flush=True)


def format_table(rec: dict) -> str:
    gf = rec["matmul_flops_per_s"] / 1e9
    lines = [f"scaling curves on {rec['device']['kind']} (matmul {gf:.1f} GFLOP/s)",
             f"{'curve':10} {'point':22} {'ms':>10} {'floor ms':>10} {'x floor':>8} {'rate':>14}"]
    for name, rows in rec["curves"].items():
        for r in rows:
            if name == "chunk":
                pt = f"views {r['views']} batch {r['batch']}"
            elif name == "bank_build":
                pt = "grid {}x{} batch {}".format(*r["grid_hw"], r["batch"])
            else:
                pt = f"batch {r['batch']}"
            rate = (f"{r['frames_per_s']:.0f} frames/s" if "frames_per_s" in r else
                    f"{r['samples_per_s']:.1f} samples/s" if "samples_per_s" in r else "")
            fl = "-" if r["floor_s"] is None else f"{r['floor_s'] * 1e3:10.3f}"
            ov = "-" if r["over_floor"] is None else f"{r['over_floor']:8.1f}"
            lines.append(f"{name:10} {pt:22} {r['s'] * 1e3:10.2f} {fl:>10} {ov:>8} {rate:>14}")
    return "\n".join(lines)


def plot(rec: dict, path: str) -> None:
    """4 log-log panels: measured points and the floor line of each curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, 4, figsize=(17, 4))
    c = rec["curves"]

    def draw(ax, rows, x, label, color):
        xs = [x(r) for r in rows]
        ax.plot(xs, [r["s"] for r in rows], "o-", color=color, label=f"{label} measured")
        if all(r["floor_s"] is not None for r in rows):
            ax.plot(xs, [r["floor_s"] for r in rows], "--", color=color, alpha=0.7, label=f"{label} floor")

    for v, color in zip(sorted({r["views"] for r in c["chunk"]}), ("C0", "C1", "C2"), strict=False):
        draw(axes[0], [r for r in c["chunk"] if r["views"] == v], lambda r: r["batch"], f"{v} view", color)
    axes[0].set(title=f"grafted chunk ({rec['chunk_preset']}, 10 steps)", xlabel="batch")
    draw(axes[1], c["train_step"], lambda r: r["batch"], "step", "C3")
    axes[1].set(title=f"train step ({rec['train_host']})", xlabel="batch")
    draw(axes[2], c["sim"], lambda r: r["batch"], "render", "C4")
    axes[2].set(title="sim render (3 x 72x96 views)", xlabel="batch")
    draw(axes[3], c["bank_build"], lambda r: r["cells"], "bank", "C5")
    axes[3].set(title=f"bank build ({rec['bank_host']}, batch {c['bank_build'][0]['batch']})",
                xlabel="grid cells per view (6x8, 9x12, 18x24)")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())  # no crowded minor labels
        ax.set_ylabel("seconds")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{rec['device']['kind']}, {rec['device']['cpus']} CPUs: floor = FLOPs / "
                 f"{rec['matmul_flops_per_s'] / 1e9:.0f} GFLOP/s (measured matmul); {rec['command']}",
                 fontsize=9)
    save_figure(fig, path, dpi=110)


@dataclasses.dataclass(frozen=True)
class CurveArgs:
    quick: bool = False
    """small sizes: chunk batch (1, 4) x views (1, 3), train batch (2, 4), sim (1, 16, 64), 2 reps"""
    gpu_sizes: bool = False
    """the issue's full sizes (chunk batch up to 64, sim up to 4096): for a GPU"""
    chunk_preset: Literal["pi05_mini", "pi05_tiny"] = "pi05_mini"
    train_host: Literal["pi05_mini", "pi05_tiny"] = "pi05_mini"
    bank_host: Literal["pi05_mini", "pi05_tiny"] = "pi05_mini"
    bank_batch: int = 4
    reps: int = 3
    out: str | None = None
    """JSON path (default benchmarks/results/scaling_curves_<platform>.json; the PNG beside it)"""


def sizes(a: CurveArgs) -> dict:
    if a.quick:
        return {"chunk_batch": (1, 4), "views": (1, 3), "train_batch": (2, 4), "sim_batch": (1, 16, 64),
                "tap_pools": (3, 2, 1), "reps": 2}
    if a.gpu_sizes:
        return {"chunk_batch": (1, 4, 16, 64), "views": (1, 2, 3), "train_batch": (8, 16, 32),
                "sim_batch": (1, 16, 256, 1024, 4096), "tap_pools": (3, 2, 1), "reps": a.reps}
    # the CPU: chunk batch and sim batch capped so that a run stays ~10 min on 2 shared cores
    return {"chunk_batch": (1, 4, 16), "views": (1, 2, 3), "train_batch": (8, 16, 32),
            "sim_batch": (1, 16, 256, 1024), "tap_pools": (3, 2, 1), "reps": a.reps}


def main(argv: list[str] | None = None) -> dict:
    a = tyro.cli(CurveArgs, args=argv, description=__doc__.splitlines()[0])
    z = sizes(a)
    rate = matmul_rate(jnp.float32, reps=10)
    rec = {**provenance("benchmarks.perf.scaling_curves"), "sizes": z, "reps": z["reps"],
           "timing": "median wall seconds after a compiling call and one warm-up call",
           "matmul_flops_per_s": rate, "floor": "flops / matmul_flops_per_s",
           "chunk_preset": a.chunk_preset, "train_host": a.train_host, "bank_host": a.bank_host,
           "views_note": "views vary through HostConfig.refit(num_views=v): one randomly initialised "
                         "host per view count; below 3 views the bank's two hand anchors are read from the "
                         "last view's camera pose (same shapes and FLOPs as real wrist views)", "curves": {}}
    platform = jax.devices()[0].platform
    path = a.out or os.path.join("benchmarks", "results", f"scaling_curves_{platform}.json")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    steps = (("chunk", lambda: chunk_curve(a.chunk_preset, z["chunk_batch"], z["views"], z["reps"], rate)),
             ("train_step", lambda: train_curve(a.train_host, z["train_batch"], z["reps"], rate)),
             ("sim", lambda: sim_curve(z["sim_batch"], z["reps"], rate)),
             ("bank_build", lambda: bank_curve(a.bank_host, a.bank_batch, z["tap_pools"], z["reps"], rate)))
    for name, fn in steps:
        rec["curves"][name] = fn()
        rec["load_avg_end"] = list(os.getloadavg())
        write_json(path, rec, indent=2)  # after every curve: a run cut off keeps what it measured
    png = os.path.splitext(path)[0] + ".png"
    plot(rec, png)
    print(format_table(rec))
    print(f"wrote {path} and {png}")
    return rec


if __name__ == "__main__":
    main()
