"""MJX tabletop world, raycast RGB-D cameras and the functional env (its gymnasium wrappers, which need the
task registry, are benchmarks.tasks.gym_env).

Compile simulator code with `sim_jit` (not bare `jax.jit`): on XLA:CPU it turns off the YNNPACK
fusions of jaxlib 0.10.2+, which deadlock `jit(vmap(env.step))` at batch 64 on a 2-core machine
(compiles, then every XLA thread sleeps at 0 % CPU; jax-ml/jax#39257 reports a hang in the same
fusion) and slow the renderer (benchmarks/perf/sim_bench.py times it both ways). The trainer's step
compiles with the same options (`cpu_compiler_options`): the whole pi05_mini train step ran faster
without them (benchmarks/perf/train_step.py times it both ways). Other backends compile exactly as
with `jax.jit`.
"""

from __future__ import annotations

from typing import Any

import jax

# An empty type list = no YNN fusion kinds (a DebugOptions field; accepted per compilation).
CPU_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


def cpu_compiler_options(extra: dict | None = None) -> dict | None:
    """CPU_COMPILER_OPTIONS (plus extra) when JAX's default backend is the CPU, else extra."""
    if jax.default_backend() != "cpu":
        return extra
    return {**CPU_COMPILER_OPTIONS, **(extra or {})}


def sim_jit(fun, **kwargs: Any):
    """jax.jit(fun, **kwargs) compiled with cpu_compiler_options."""
    kwargs["compiler_options"] = cpu_compiler_options(kwargs.get("compiler_options"))
    return jax.jit(fun, **kwargs)
