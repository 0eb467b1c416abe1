"""The one nnx split -> jax.jit -> merge pattern of the project (DESIGN: split/merge + jax.jit is ~8x less
per-call overhead than nnx.jit).

`jit_init` builds a module inside one compiled call (eager init dispatches, and compiles, one op per
parameter); `jit_split` jits a function of a module over its nnx.State, the graphdef kept static. Must not
import hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
from flax import nnx


def jit_init(make: Callable[[], nnx.Module], *filters: Any) -> tuple[Any, ...]:
    """(graphdef, *states) of make() initialised inside one jax.jit; states split by filters (none: one).

    nnx.merge(graphdef, *states) gives the module; the graphdef comes from nnx.eval_shape (no allocation).
    """
    graphdef = nnx.graphdef(nnx.eval_shape(make))
    states = jax.jit(lambda: nnx.split(make(), *filters)[1:])()
    return (graphdef, *states)


def jit_split(
    fn: Callable[..., Any], module: nnx.Module, **jit_kwargs: Any
) -> tuple[Callable[..., Any], nnx.State]:
    """(jitted, state): jitted(state, *args) = fn(nnx.merge(graphdef, state), *args) under jax.jit.

    The state is an argument, not a closed-over constant, so one compile serves any weights of the same
    structure; jit_kwargs go to jax.jit (e.g. compiler_options).
    """
    graphdef, state = nnx.split(module)
    return jax.jit(lambda s, *args: fn(nnx.merge(graphdef, s), *args), **jit_kwargs), state
