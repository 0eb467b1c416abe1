"""The train state and the generic train step: grouped params, per-group AdamW, joint clipping.

A host supplies `loss_fn(params, batch, key) -> (loss, metrics)` over a dict of named parameter
groups (e.g. {"host": ..., "graft": ..., "backbone": ...}); the step differentiates only the
groups named trainable, so the paper's graft-only warmup is the same step with
trainable=("graft",) and full fine-tuning is trainable=("host", "graft"). Frozen groups (the
backbone) never get an optimizer state. Imports nothing of hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct
from jaxtyping import Array, Int, UInt32

from graft_jax.train.optimizer import clip_global_norm

LossFn = Callable[[dict[str, Any], Any, jax.Array], tuple[jax.Array, dict[str, jax.Array]]]


@struct.dataclass
class TrainState:
    """step: updates applied so far; rng: base key, step k uses fold_in(rng, k) (resumable)."""

    step: Int[Array, ""]
    params: dict[str, Any]
    opt_state: dict[str, Any]
    rng: UInt32[Array, "2"]

    def to_dict(self) -> dict[str, Any]:
        return {"step": self.step, "params": self.params, "opt_state": self.opt_state, "rng": self.rng}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TrainState:
        return cls(step=d["step"], params=dict(d["params"]), opt_state=dict(d["opt_state"]), rng=d["rng"])


def init_train_state(
    params: Mapping[str, Any],
    optimizers: Mapping[str, optax.GradientTransformation],
    seed: int,
) -> TrainState:
    """One optax state per optimised group; groups without an optimizer stay frozen forever."""
    unknown = set(optimizers) - set(params)
    if unknown:
        raise ValueError(f"optimizers: groups {sorted(unknown)} are not in params (groups {sorted(params)})")
    opt_state = {name: opt.init(params[name]) for name, opt in optimizers.items()}
    return TrainState(
        step=jnp.zeros((), jnp.int32), params=dict(params), opt_state=opt_state, rng=jax.random.PRNGKey(seed)
    )


def make_train_step(
    loss_fn: LossFn,
    optimizers: Mapping[str, optax.GradientTransformation],
    trainable: Sequence[str],
    clip_norm: float,
    microbatches: int = 1,
) -> Callable[[TrainState, Any], tuple[TrainState, dict[str, jax.Array]]]:
    """A pure (state, batch) -> (state, metrics) step; jit it (the caller picks the shardings).

    Only `trainable` groups are differentiated and updated; the others, and their optimizer
    states, pass through unchanged (bitwise), which is what the graft-only warmup needs.
    microbatches > 1: the gradient (and the metrics) are the mean over that many equal, sequential
    slices of the batch, each with its own key, for one optimizer update. On the CPU a slice's
    activations stay in cache (benchmarks/perf/train_step.py); the update is the whole batch's, up to
    the slices' own noise draws.
    """
    if not (isinstance(microbatches, int) and microbatches >= 1):
        raise ValueError(f"microbatches: expected an int >= 1, got {microbatches!r}")
    trainable = tuple(trainable)
    missing = [g for g in trainable if g not in optimizers]
    if missing:
        raise ValueError(f"trainable: groups {missing} have no optimizer (optimizers: {sorted(optimizers)})")

    def step(state: TrainState, batch) -> tuple[TrainState, dict[str, jax.Array]]:
        key = jax.random.fold_in(state.rng, state.step)
        fixed = {k: v for k, v in state.params.items() if k not in trainable}

        def loss_of(train_params, batch, key):
            return loss_fn({**fixed, **train_params}, batch, key)

        train_params = {k: state.params[k] for k in trainable}
        grad_fn = jax.value_and_grad(loss_of, has_aux=True)
        if microbatches == 1:
            (loss, metrics), grads = grad_fn(train_params, batch, key)
        else:
            (loss, metrics), grads = _mean_over_slices(grad_fn, train_params, batch, key, microbatches)
        grads, grad_norm = clip_global_norm(grads, clip_norm)  # one norm over every trained group
        new_params, new_opt = dict(state.params), dict(state.opt_state)
        for name in trainable:
            updates, new_opt[name] = optimizers[name].update(
                grads[name], state.opt_state[name], train_params[name]
            )
            new_params[name] = optax.apply_updates(train_params[name], updates)
        out = {"loss": loss, "grad_norm": grad_norm, **metrics}
        return state.replace(step=state.step + 1, params=new_params, opt_state=new_opt), out

    return step


def _mean_over_slices(grad_fn, train_params, batch, key, n: int):
    """((loss, metrics), grads) of grad_fn averaged over n equal leading-axis slices of batch, in a scan."""
    sizes = {x.shape[0] for x in jax.tree.leaves(batch)}
    if len(sizes) != 1 or next(iter(sizes)) % n:
        raise ValueError(f"microbatches: {n} must divide the batch size, got leading sizes {sorted(sizes)}")
    slices = jax.tree.map(lambda x: x.reshape(n, x.shape[0] // n, *x.shape[1:]), batch)

    def body(total, xs):
        i, part = xs
        out = grad_fn(train_params, part, jax.random.fold_in(key, i))
        return jax.tree.map(jnp.add, total, out), None

    zeros = jax.eval_shape(grad_fn, train_params, jax.tree.map(lambda x: x[0], slices), key)
    zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), zeros)
    total, _ = jax.lax.scan(body, zeros, (jnp.arange(n), slices))
    return jax.tree.map(lambda x: x / n, total)
