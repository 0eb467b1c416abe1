"""The frozen reconstruction backbone interface of the graft (paper Sec. bank, Sec. ablations).

A backbone turns images of the views into multi-level taps on the common feature grid and,
optionally, metric depth on that grid. The graft never trains it: hosts call it through
`frozen_taps` / `frozen_depth` (stop-gradient) and never hand its state to an optimizer.

Implementations: `MiniRecon` (a small reconstruction model trained in this project on MJX
RGB-D, two architectures for the backbone-swap ablation) and `PrecomputedTaps` (taps of an
external model such as DA3 or VGGT, read from disk, keyed by episode and step).

Must not import hosts, benchmarks, mujoco or rerun.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import jax
from jaxtyping import Array, Float

from graft_jax.backbone.minirecon import (
    PRESETS,
    MiniRecon,
    MiniReconConfig,
    check_images,
    load_backbone,
    save_backbone,
)
from graft_jax.backbone.precomputed import PrecomputedTaps, save_precomputed

__all__ = [
    "PRESETS",
    "Backbone",
    "MiniRecon",
    "MiniReconConfig",
    "PrecomputedTaps",
    "check_images",
    "frozen_depth",
    "frozen_taps",
    "load_backbone",
    "save_backbone",
    "save_precomputed",
]


@runtime_checkable
class Backbone(Protocol):
    """What the bank builder needs from a reconstruction model.

    images are float32 in [-1, 1] (openpi convention), layout [..., H, W, 3]; any leading
    dimensions (samples, views) are batch dimensions. Taps are returned on the common grid
    (P = gh * gw cells, row-major, the cells of `graft_jax.geometry.grid_pixels`): the bank's grid_hw,
    or grid_hw x BankConfig.tap_pool for a bank that pools them.
    """

    tap_layers: tuple[int, ...]  # layer ids of the taps, shallow to deep
    tap_channels: tuple[int, ...]  # c_l of each tap
    grid_hw: tuple[int, int]  # (gh, gw)

    def taps(self, images: Float[Array, "... h w 3"]) -> tuple[Float[Array, "... p c"], ...]: ...


def frozen_taps(backbone: Backbone, images: Float[Array, "... h w 3"]) -> tuple[Float[Array, "... p c"], ...]:
    """Taps with the gradient cut: the graft never back-propagates into the backbone."""
    return tuple(jax.lax.stop_gradient(t) for t in backbone.taps(images))


def frozen_depth(backbone: Backbone, images: Float[Array, "... h w 3"]) -> Float[Array, "... gh gw"]:
    """Predicted metric depth (metres, on the grid) with the gradient cut; needs `depth`."""
    if not hasattr(backbone, "depth"):
        raise ValueError(f"backbone {type(backbone).__name__} has no depth(images); use measured depth")
    return jax.lax.stop_gradient(backbone.depth(images))
