"""openpi's training-time image augmentation (``openpi.models.model.preprocess_observation``, train=True).

Per sample and view, with augmax: a random 95 % crop resized back, and a rotation in ±5°, on every view
but the wrists (whose view of the gripper is fixed), then a colour jitter (brightness 0.3, contrast 0.4,
saturation 0.5) on every view. Only the images the host's encoder reads are augmented: the graft's banks
come from the backbone's taps and the measured depth, whose geometry a crop would no longer match.

    python -m pytest tests/test_augment.py
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from hosts.core.model import Observation

if TYPE_CHECKING:
    import augmax

CROP_FRACTION = 0.95
ROTATION_DEG = 5.0


def view_augmentation(h: int, w: int, wrist: bool) -> augmax.Chain:
    """The augmax chain of one view [h w 3] in [0, 1] (openpi's: geometry off for wrist views)."""
    import augmax  # the [bench] extra: the core install (graft_jax, hosts) runs without it

    geometric = [] if wrist else [
        augmax.RandomCrop(int(w * CROP_FRACTION), int(h * CROP_FRACTION)),
        augmax.Resize(w, h),
        augmax.Rotate((-ROTATION_DEG, ROTATION_DEG)),
    ]
    return augmax.Chain(*geometric, augmax.ColorJitter(brightness=0.3, contrast=0.4, saturation=0.5))


def augment_images(key: Array, images: Float[Array, "b v h w 3"],
                   wrist_view_ids: tuple[int, ...]) -> Float[Array, "b v h w 3"]:
    """images in [-1, 1] (the host's input), each sample and view with its own draw; same shape and range."""
    b, v, h, w, _ = images.shape
    keys = jax.random.split(key, (v, b))
    x = images.astype(jnp.float32) / 2.0 + 0.5  # augmax works in [0, 1]
    views = [jax.vmap(view_augmentation(h, w, i in wrist_view_ids))(keys[i], x[:, i]) for i in range(v)]
    return (jnp.clip(jnp.stack(views, axis=1), 0.0, 1.0) * 2.0 - 1.0).astype(images.dtype)


def augment_observation(key: Array, obs: Observation) -> Observation:
    """obs with its host images augmented (augment_images); depth, taps and calibration untouched."""
    return obs.replace(images=augment_images(key, obs.images, obs.wrist_view_ids))
