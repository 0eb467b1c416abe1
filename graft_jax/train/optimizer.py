"""The optimizer of openpi (AdamW, warmup + cosine, global-norm clipping), per parameter group.

Groups ("host", "graft", ...) get one optax state each so a trainer can hold one group fixed
(the paper's graft-only warmup) without touching its moments, step count or schedule; the
global-norm clip still runs over every group trained in that step, as openpi clips the whole tree.
Imports nothing of hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import optax
from jaxtyping import Array, Float

from graft_jax.config import is_int, is_real, require, require_ints


@dataclasses.dataclass(frozen=True)
class OptimizerConfig:
    """openpi's `CosineDecaySchedule` + `AdamW` defaults (src/openpi/training/optimizer.py)."""

    peak_lr: float = 2.5e-5
    warmup_steps: int = 1_000
    decay_steps: int = 30_000  # counts the warmup, as optax.warmup_cosine_decay_schedule does
    decay_lr: float = 2.5e-6
    b1: float = 0.9
    b2: float = 0.95
    eps: float = 1e-8
    weight_decay: float = 1e-10  # openpi: a negligible value, not zero
    clip_gradient_norm: float = 1.0

    def __post_init__(self):
        require_ints(self, "warmup_steps", low=0)
        require(is_int(self.decay_steps) and self.decay_steps > self.warmup_steps, "decay_steps",
                self.decay_steps, f"an int > warmup_steps {self.warmup_steps} (it counts the warmup)")
        require(is_real(self.peak_lr) and self.peak_lr > 0, "peak_lr", self.peak_lr, "a learning rate > 0")
        require(is_real(self.decay_lr) and self.decay_lr >= 0, "decay_lr", self.decay_lr,
                "a learning rate >= 0")
        for name in ("b1", "b2"):
            v = getattr(self, name)
            require(is_real(v) and 0 <= v < 1, name, v, "an Adam decay rate in [0, 1)")
        for name in ("eps", "weight_decay"):
            v = getattr(self, name)
            require(is_real(v) and v >= 0, name, v, "a finite float >= 0")
        require(is_real(self.clip_gradient_norm) and self.clip_gradient_norm > 0, "clip_gradient_norm",
                self.clip_gradient_norm, "a finite norm > 0")


def lr_schedule(cfg: OptimizerConfig) -> optax.Schedule:
    """Linear warmup from peak/(warmup+1) to peak, then cosine to decay_lr at decay_steps (openpi)."""
    return optax.warmup_cosine_decay_schedule(
        init_value=cfg.peak_lr / (cfg.warmup_steps + 1),
        peak_value=cfg.peak_lr,
        warmup_steps=cfg.warmup_steps,
        decay_steps=cfg.decay_steps,
        end_value=cfg.decay_lr,
    )


def make_optimizer(cfg: OptimizerConfig) -> optax.GradientTransformation:
    """AdamW with the schedule; clipping is separate (`clip_global_norm`) because it spans groups."""
    return optax.adamw(lr_schedule(cfg), b1=cfg.b1, b2=cfg.b2, eps=cfg.eps, weight_decay=cfg.weight_decay)


def global_norm(tree) -> Float[Array, ""]:
    """sqrt of the sum of squares of every leaf, in float32 (bf16 grads would lose the sum)."""
    leaves = jax.tree.leaves(tree)
    if not leaves:
        return jnp.zeros((), jnp.float32)
    return jnp.sqrt(sum(jnp.sum(jnp.square(x.astype(jnp.float32))) for x in leaves))


def clip_global_norm(tree, max_norm: float):
    """Scale the whole tree by min(1, max_norm / ||tree||), optax.clip_by_global_norm's rule."""
    norm = global_norm(tree)
    scale = jnp.where(norm < max_norm, 1.0, max_norm / jnp.maximum(norm, 1e-30))
    return jax.tree.map(lambda g: (g * scale).astype(g.dtype), tree), norm
