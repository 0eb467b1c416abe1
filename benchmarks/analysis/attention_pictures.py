"""Attention over a view's bank grid as a picture: the one drawing that the diagnostics' PNGs, the rerun
recording's attention layers and notebook 02 share. NumPy only (the colour map is passed in), so the
recording imports it without the diagnostics (which import the evaluation, which imports the recording).
"""

from __future__ import annotations

import numpy as np

# colour map and opacity of the map over the RGB, pixels per image pixel of the diagnostics' PNGs
PICTURE_CMAP, PICTURE_ALPHA, PICTURE_SCALE = "turbo", 0.5, 2


def attention_overlay(rgb: np.ndarray, amap: np.ndarray, vmax: float, cell: int, cmap,
                      scale: int = PICTURE_SCALE) -> np.ndarray:
    """One panel [h*s w*s 3] in [0, 1] (s = scale): rgb blended with cmap(amap x P / vmax), nearest
    upsampling by the geometry's grid rule (image row r lies in grid row r * gh // h); the 3x3 cells around
    cell outlined (cell -1: none). The rerun recording draws its attention layers with it at scale 1."""
    (h, w), (gh, gw), s = rgb.shape[:2], amap.shape, scale
    r = np.arange(h * s) // s * gh // h  # grid row of every panel row
    c = np.arange(w * s) // s * gw // w
    colour = cmap(np.clip(amap[r[:, None], c[None, :]] * gh * gw / vmax, 0.0, 1.0))[..., :3]
    img = np.repeat(np.repeat(rgb.astype(np.float64) / 255.0, s, 0), s, 1)
    out = (1.0 - PICTURE_ALPHA) * img + PICTURE_ALPHA * colour
    if cell >= 0:
        ci, cj = divmod(cell, gw)
        ys = np.nonzero(np.abs(r - ci) <= 1)[0]
        xs = np.nonzero(np.abs(c - cj) <= 1)[0]
        y0, y1, x0, x1 = ys[0], ys[-1] + 1, xs[0], xs[-1] + 1
        for sl in ((slice(y0, y0 + s), slice(x0, x1)), (slice(y1 - s, y1), slice(x0, x1)),
                   (slice(y0, y1), slice(x0, x0 + s)), (slice(y0, y1), slice(x1 - s, x1))):
            out[sl] = 1.0
    return out
