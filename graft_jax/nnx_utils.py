"""The one nnx split -> jax.jit -> merge pattern of the project (DESIGN: split/merge + jax.jit is ~8x less
per-call overhead than nnx.jit).

`jit_init` builds a module inside one compiled call (eager init dispatches, and compiles, one op per
parameter); `jit_split` jits a function of a module over its nnx.State, the graphdef kept static;
`per_sample_on_cpu` is the one CPU batching rule of the project's attentions; `on_this_device` is the
one placement of an orbax restore (backbones and train checkpoints). Must not import hosts, benchmarks,
mujoco or rerun.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
from flax import nnx


def this_device() -> jax.sharding.Sharding:
    """This process's first device, where the project's single-device restores put arrays."""
    return jax.sharding.SingleDeviceSharding(jax.devices()[0])


def on_this_device(tree: Any) -> Any:
    """ShapeDtypeStructs of tree's leaves (arrays or orbax metadata: anything with shape and dtype) on
    this_device(): an orbax restore target. Without one orbax uses the saved sharding, which names the
    saver's device (cpu:0 for a CPU-trained backbone, cuda:0 for the GPU-trained base) and fails on a
    machine without it."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=this_device()), tree)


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


def per_sample_on_cpu(fn: Callable[..., Any], *xs: jax.Array) -> Any:
    """fn(*xs) over a leading batch axis; on the CPU mapped one sample at a time, rematerialised under
    autodiff, so that per-sample intermediates (an attention's f32 logits and softmax) stay in cache
    instead of making many passes over DRAM. Elsewhere, and at batch 1, fn runs on the whole batch.

    fn must act on each sample independently (outputs of a sample depend on that sample only): then the
    mapped form equals the batched one up to float rounding. Used by hosts.core.layers.attend (the hosts'
    joint attention) and the MiniRecon backbone's self-attention (benchmarks/README.md, "CPU attention").
    """
    if jax.default_backend() != "cpu" or xs[0].shape[0] == 1:
        return fn(*xs)
    one = jax.checkpoint(lambda args: jax.tree.map(lambda y: y[0], fn(*(x[None] for x in args))))
    return jax.lax.map(one, xs)
