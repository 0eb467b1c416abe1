"""Simulator throughput: rendered frames/s (3 cameras, 72x96 RGB-D + seg) and env steps/s vs batch.

    python -m benchmarks.perf.sim_bench --quick          # 2-core CPU, < 3 min
    python -m benchmarks.perf.sim_bench                  # GPU: batches up to 4096

A "frame" is one camera image (RGB + depth + segmentation); an observation is 3 frames. Times are
medians over repeats of a jit-compiled, vmapped call with block_until_ready (compile excluded).
On a CPU shared with other processes, wall-clock time understates the machine, so CPU runs also
report frames per CPU-second x cores ("cpu_equiv"): what an unshared machine would give if the work
scales over its cores. Both renderer drivers are timed at one batch ("analytic", the default, vs
`mjx.ray` per pixel), and on CPU the analytic one also under plain `jax.jit` (what sim_jit's
CPU_COMPILER_OPTIONS change). Writes benchmarks/results/sim_bench_<device>.json (command, device, versions,
date), rewritten after every batch. Imports benchmarks.sim and jax (never hosts).
"""

from __future__ import annotations

import dataclasses
import datetime
import os
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import tyro

from benchmarks.data.fileio import write_json
from benchmarks.sim import CPU_COMPILER_OPTIONS, sim_jit
from benchmarks.sim import render as R
from benchmarks.sim import world as W
from benchmarks.tasks import make_env


@dataclasses.dataclass(frozen=True)
class BenchArgs:
    task: str = "touch_top"
    config: str = "randomized"  # distractors on: the most geoms a view has to test
    quick: bool = False  # CPU smoke run (< 3 min on 2 cores)
    batches: tuple[int, ...] | None = None  # default: CPU (1, 16, 64), GPU (1, 64, 256, 1024, 4096)
    step_batches: tuple[int, ...] | None = None  # env steps timed at these (default: = batches)
    repeats: int = 5
    out_dir: str = os.path.join(os.path.dirname(os.path.dirname(__file__)), "results")


def run(args: BenchArgs) -> dict:
    dev = jax.devices()[0]
    on_cpu = dev.platform == "cpu"
    batches = args.batches or ((1, 16, 64) if on_cpu else (1, 64, 256, 1024, 4096))
    step_batches = args.step_batches or batches
    repeats = 3 if args.quick else args.repeats
    env, reset, renderer = render_fns(args.task, args.config)
    m0 = env.world.mjx_model
    step = sim_jit(jax.vmap(lambda s: env.step(s, s.obs["state"])))  # hold still: a valid action
    render = renderer("analytic")
    rows, drivers = [], {}
    record = {"command": " ".join(["python -m benchmarks.perf.sim_bench", *sys.argv[1:]]),
              "device": f"{dev.platform}:{dev.device_kind}", "cpu_count": os.cpu_count(),
              "load_avg_1min": os.getloadavg()[0], "date": datetime.datetime.now(datetime.UTC).isoformat(
                  timespec="seconds"), "versions": {"jax": jax.__version__, "mujoco": mujoco.__version__,
                                                    "python": sys.version.split()[0]},
              "task": args.task, "config": args.config, "image_hw": [R.HEIGHT, R.WIDTH], "cameras": 3,
              "ngeom": int(m0.ngeom), "compiler_options": CPU_COMPILER_OPTIONS if on_cpu else {},
              "rows": rows, "drivers": drivers}
    os.makedirs(args.out_dir, exist_ok=True)
    name = "cpu" if on_cpu else dev.device_kind.lower().replace(" ", "_")
    path = os.path.join(args.out_dir, f"sim_bench_{name}.json")
    for b in batches:
        try:
            state = reset(jax.random.split(jax.random.PRNGKey(0), b))
            r = _time(render, state, repeats)
            s = _time(step, state, repeats) if b in step_batches else None
        except Exception as e:  # noqa: BLE001 -- e.g. out of device memory at the largest batch: record it
            rows.append({"batch": b, "error": f"{type(e).__name__}: {str(e)[:300]}"})
            print(f"batch {b:5d} | failed: {rows[-1]['error']}", flush=True)
            continue
        rows.append({"batch": b, "frames_per_s": 3 * b / r["wall"], "frames_per_s_cpu_equiv":
                     3 * b / r["cpu"] * os.cpu_count() if on_cpu else None, "render_compile_s": r["compile"],
                     "env_steps_per_s": None if s is None else b / s["wall"], "env_steps_per_s_cpu_equiv":
                     b / s["cpu"] * os.cpu_count() if on_cpu and s is not None else None,
                     "step_compile_s": None if s is None else s["compile"]})
        _print_row(rows[-1])
        write_json(path, record)  # after every batch: a run cut off at the largest keeps the others
    b = batches[min(1, len(batches) - 1)]
    state = reset(jax.random.split(jax.random.PRNGKey(0), b))
    variants = [("analytic", render), ("mjx_ray", renderer("mjx_ray"))]  # analytic: compiled already
    if on_cpu:  # what sim_jit's CPU_COMPILER_OPTIONS buy: the same renderer under plain jax.jit
        variants.append(("analytic_plain_jit", renderer("analytic", jax.jit)))
    for method, fn in variants:
        t = _time(fn, state, repeats)
        drivers[method] = {"batch": b, "frames_per_s": 3 * b / t["wall"],
                           "frames_per_s_cpu_equiv": 3 * b / t["cpu"] * os.cpu_count() if on_cpu else None}
        print(f"driver {method:8s} batch {b}: {drivers[method]['frames_per_s']:.0f} frames/s wall")

    write_json(path, record)
    print(f"wrote {path}")
    return record


def render_fns(task: str, config: str):
    """(env, reset, renderer): reset(keys) the batched initial states; renderer(method, jit=sim_jit) the
    jitted, vmapped render of a batch of states' 3 views (what this benchmark times)."""
    env = make_env(task, config)
    m0 = env.world.mjx_model

    def renderer(method, jit=sim_jit):
        return jit(jax.vmap(lambda s: R.render_views(W.model_for(m0, s.params), s.data, method=method)))

    return env, sim_jit(jax.vmap(env.reset)), renderer


def _time(fn, state, repeats: int) -> dict[str, float]:
    """Median wall and process-CPU seconds of fn(state) after one compiling call."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(state))
    compile_s = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(state))
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return {"wall": float(np.median(walls)), "cpu": float(np.median(cpus)), "compile": compile_s}


def _print_row(r: dict) -> None:
    fmt = lambda x: "        -" if x is None else f"{x:9.0f}"  # noqa: E731
    eq = "" if r["frames_per_s_cpu_equiv"] is None else (
        f" (cpu-equiv {fmt(r['frames_per_s_cpu_equiv'])}; steps {fmt(r['env_steps_per_s_cpu_equiv'])})")
    print(f"batch {r['batch']:5d} | frames/s {fmt(r['frames_per_s'])} | "
          f"env steps/s {fmt(r['env_steps_per_s'])}{eq}", flush=True)


def main() -> None:
    jnp.zeros(())  # initialise the backend before timing
    run(tyro.cli(BenchArgs))


if __name__ == "__main__":
    main()
