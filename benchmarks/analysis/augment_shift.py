"""How far openpi's image augmentation moves a scene point in the overhead view, in pixels and in cm.

    python -m benchmarks.analysis.augment_shift [--draws 400] [--seed 0]

Bright 3x3 dots on a black overhead image (72x96, the hosts' image_hw) go through openpi's training-time
chain (hosts.augment_images: 95 % crop resized back, rotation within ±5°, colour jitter) `--draws` times;
each dot's intensity-weighted centroid is compared with where it was. cm at the table top = px x (camera
height / focal length in px), from benchmarks.sim.world's overhead camera (0.95 m, fovy 45°: 1.09 cm a
pixel). The policy has to place the end effector within 1 cm, so a shift of that size is label noise on
where the target is. JSON: benchmarks/results/augment_shift.json.
"""

from __future__ import annotations

import dataclasses
import datetime
import math
import os
import platform
import sys

import jax
import jax.numpy as jnp
import numpy as np
import tyro
from jaxtyping import Float

import hosts
from benchmarks.data.fileio import write_json
from benchmarks.sim import world as W

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
IMAGE_HW = tuple(hosts.get_preset("dit_mini_base").image_hw)  # what the CPU bases see (72x96)
DOTS = ((36, 48), (18, 24), (18, 72), (54, 24), (54, 72))  # (row, col): the centre and four off-centre points


@dataclasses.dataclass(frozen=True)
class ShiftArgs:
    draws: int = 400
    seed: int = 0
    wrist: bool = False  # augment as a wrist view (colour only): every shift must be 0
    out: str | None = None


def cm_per_pixel() -> float:
    """Table-top cm of one overhead pixel: height / f, f = (H / 2) / tan(fovy / 2) (benchmarks.sim.render)."""
    f = (IMAGE_HW[0] / 2) / math.tan(math.radians(W.OVERHEAD_FOVY) / 2)
    return 100.0 * W.OVERHEAD_POS[2] / f


def dot_shifts(draws: int, seed: int, wrist: bool) -> Float[np.ndarray, "draws dots"]:
    """Pixel distance of each dot's centroid from its place, per augmentation draw."""
    h, w = IMAGE_HW
    img = -np.ones((draws, 1, h, w, 3), np.float32)
    for r, c in DOTS:
        img[:, 0, r - 1:r + 2, c - 1:c + 2] = 1.0
    out = np.asarray(hosts.augment_images(jax.random.PRNGKey(seed), jnp.asarray(img), (0,) if wrist else ()))
    grey = out[:, 0].mean(-1)
    # The jitter moves the background's level: keep what stands above half of each draw's dot contrast.
    lo, hi = grey.min(axis=(1, 2), keepdims=True), grey.max(axis=(1, 2), keepdims=True)
    mass = np.where(grey - lo > 0.5 * (hi - lo), grey - lo, 0.0)
    rows, cols = np.mgrid[0:h, 0:w]
    shifts = np.zeros((draws, len(DOTS)))
    for j, (r, c) in enumerate(DOTS):
        near = (np.abs(rows - r) < 10) & (np.abs(cols - c) < 10)  # dots are 24+ px apart
        m = mass * near
        total = m.sum(axis=(1, 2))
        if (total <= 0).any():
            raise RuntimeError(f"dot {(r, c)} left the image in a draw: widen the margin of DOTS")
        cy, cx = (m * rows).sum(axis=(1, 2)) / total, (m * cols).sum(axis=(1, 2)) / total
        shifts[:, j] = np.hypot(cy - r, cx - c)
    return shifts


def run(a: ShiftArgs) -> dict:
    if a.draws < 1:
        raise ValueError(f"draws: expected >= 1, got {a.draws}")
    px = dot_shifts(a.draws, a.seed, a.wrist)
    cm = cm_per_pixel()
    rows = []
    for j, d in enumerate(DOTS):
        p90 = float(np.percentile(px[:, j], 90))
        mean = float(px[:, j].mean())
        rows.append({"dot_row_col": list(d), "mean_px": mean, "p90_px": p90, "max_px": float(px[:, j].max()),
                     "mean_cm": mean * cm, "p90_cm": p90 * cm})
    rec = {"command": "python -m benchmarks.analysis.augment_shift " + " ".join(sys.argv[1:]),
           "args": dataclasses.asdict(a),
           "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
           "device": str(jax.devices()[0]),
           "versions": {"python": platform.python_version(), "jax": jax.__version__},
           "image_hw": list(IMAGE_HW), "cm_per_pixel": cm, "dots": rows,
           "mean_px_all": float(px.mean()), "mean_cm_all": float(px.mean() * cm)}
    print(f"{'dot (row, col)':>15} {'mean px':>8} {'p90 px':>7} {'max px':>7} {'mean cm':>8} {'p90 cm':>7}")
    for r in rows:
        print(f"{str(tuple(r['dot_row_col'])):>15} {r['mean_px']:8.2f} {r['p90_px']:7.2f} {r['max_px']:7.2f} "
              f"{r['mean_cm']:8.2f} {r['p90_cm']:7.2f}")
    path = a.out or os.path.join(ROOT, "benchmarks", "results", "augment_shift.json")
    write_json(path, rec)
    print(f"{cm:.3f} cm a pixel at the table top; wrote {path}")
    return rec


def main() -> None:
    run(tyro.cli(ShiftArgs))


if __name__ == "__main__":
    main()
