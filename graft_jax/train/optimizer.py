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
        if self.warmup_steps < 0 or self.decay_steps <= self.warmup_steps:
            raise ValueError(
                f"OptimizerConfig: expected 0 <= warmup_steps < decay_steps, got "
                f"warmup_steps={self.warmup_steps}, decay_steps={self.decay_steps}"
            )
        if not self.peak_lr > 0 or self.decay_lr < 0:
            raise ValueError(
                f"OptimizerConfig: expected peak_lr > 0 and decay_lr >= 0, got {self.peak_lr}, "
                f"{self.decay_lr}"
            )
        if not self.clip_gradient_norm > 0:
            raise ValueError(
                f"OptimizerConfig.clip_gradient_norm: expected > 0, got {self.clip_gradient_norm}"
            )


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
