"""hosts.core.augment: openpi's train-time augmentation moves the overhead view, only recolours the wrists,
and leaves everything the graft's banks read untouched."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hosts.core.augment import augment_images, augment_observation
from hosts.core.model import Observation

WRISTS = (1, 2)


def two_colour_views(b: int = 4, h: int = 72, w: int = 96) -> np.ndarray:
    """[b 3 h w 3] in [-1, 1]: every view a grey field with one red 12 x 16 block (the same in every
    sample), so any output pixel is one of two colours exactly when only colour was changed."""
    x = np.full((b, 3, h, w, 3), -0.2, np.float32)
    x[:, :, 30:42, 40:56] = np.array([0.8, -0.7, -0.7], np.float32)
    return x


@pytest.mark.slow
def test_overhead_view_moves_and_wrist_views_are_only_recoloured():
    x = two_colour_views()
    out = np.asarray(jax.jit(augment_images, static_argnums=2)(jax.random.key(0), jnp.asarray(x), WRISTS))
    assert out.shape == x.shape and out.dtype == np.float32
    assert out.min() >= -1.0 and out.max() <= 1.0
    block = np.zeros(x.shape[2:4], bool)
    block[30:42, 40:56] = True
    for i in range(x.shape[0]):
        for v in WRISTS:  # colour jitter is one map per image: the block stays one colour, the field another
            for part in (out[i, v][block], out[i, v][~block]):
                np.testing.assert_allclose(part, np.broadcast_to(part[0], part.shape), atol=1e-6)
        # The overhead view was cropped, resized and rotated: resampling blends the block's edge into the
        # field, so it holds more than the two colours of its input.
        colours = np.unique(np.round(out[i, 0].reshape(-1, 3), 3), axis=0)
        assert len(colours) > 2
    # Each sample has its own draw (the inputs are identical), and one key gives one output.
    assert not np.allclose(out[0, 0], out[1, 0])
    again = np.asarray(augment_images(jax.random.key(0), jnp.asarray(x), WRISTS))
    np.testing.assert_allclose(again, out, atol=1e-6)


def test_augment_observation_touches_only_the_host_images():
    r = np.random.default_rng(0)
    b = 2
    obs = Observation(
        images=jnp.asarray(two_colour_views(b)),
        image_masks=jnp.ones((b, 3), bool),
        state=jnp.asarray(r.normal(size=(b, 8)), jnp.float32),
        tokens=jnp.zeros((b, 16), jnp.int32),
        token_mask=jnp.ones((b, 16), bool),
        depth=jnp.asarray(r.uniform(0.5, 0.9, (b, 3, 72, 96)), jnp.float32),
        K=jnp.asarray(np.tile(np.eye(3, dtype=np.float32), (b, 3, 1, 1))),
        T_cam_to_world=jnp.asarray(np.tile(np.eye(4, dtype=np.float32), (b, 3, 1, 1))),
        taps=(jnp.asarray(r.normal(size=(b, 3, 432, 16)), jnp.float32),),
    )
    out = augment_observation(jax.random.key(1), obs)
    assert not np.allclose(out.images, obs.images)
    for name in ("image_masks", "state", "tokens", "token_mask", "depth", "K", "T_cam_to_world"):
        np.testing.assert_array_equal(getattr(out, name), getattr(obs, name))
    np.testing.assert_array_equal(out.taps[0], obs.taps[0])


@pytest.mark.slow
def test_augment_shift_stays_within_the_crop_and_rotation_bound_and_wrists_do_not_move(tmp_path):
    """benchmarks.analysis.augment_shift: a dot moves by more than half a pixel on average but never further
    than a 95 % crop resized back plus a 5° rotation can take it (closed form, +1 px for resampling); a wrist
    view (colour only) does not move it at all; cm a pixel is the overhead camera's height / focal length."""
    import math

    from benchmarks.analysis import augment_shift as S

    def crop_bound(p, n):  # offset o in [0, n - int(0.95 n)], scale n / int(0.95 n), pixel centres
        m = int(n * 0.95)
        return max(abs((p + 0.5 - o) * n / m - 0.5 - p) for o in range(n - m + 1))

    h, w = S.IMAGE_HW
    assert (h, w) == (72, 96)
    px = S.dot_shifts(64, 0, wrist=False)
    for j, (r, c) in enumerate(S.DOTS):
        crop = math.hypot(crop_bound(r, h), crop_bound(c, w))
        radius = math.hypot(r - (h - 1) / 2, c - (w - 1) / 2) + crop
        bound = crop + 2 * math.sin(math.radians(5.0) / 2) * radius + 1.0
        assert px[:, j].max() <= bound, (r, c, px[:, j].max(), bound)
        assert px[:, j].mean() > 0.5
    assert np.abs(S.dot_shifts(16, 0, wrist=True)).max() < 1e-4
    assert S.cm_per_pixel() == pytest.approx(100 * 0.95 * math.tan(math.radians(22.5)) / 36, rel=1e-12)
    rec = S.run(S.ShiftArgs(draws=8, out=str(tmp_path / "s.json")))
    assert len(rec["dots"]) == len(S.DOTS) and rec["mean_cm_all"] == pytest.approx(
        rec["mean_px_all"] * rec["cm_per_pixel"])
