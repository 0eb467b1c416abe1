"""What a policy sees of one env state: calibration, proprioception and (optionally) the rendered views.

The observation dict (unbatched, jit-able; vmap for a batch) every consumer reads (the gymnasium
adapter benchmarks.tasks.gym_env, benchmarks.data.collect, benchmarks.run.evaluate, the backbone trainer):
K float32 [3, 3, 3], T_cam_to_world float32 [3, 4, 4] (OpenCV camera axes, metres), state float32 [8], and
with images rgb uint8 [3, H, W, 3] and depth_mm uint16 [3, H, W] (millimetres, 0 = invalid); views in
graft_jax.contract.VIEW_NAMES order. Imports benchmarks.sim (env, render, world) only.
"""

from __future__ import annotations

from collections.abc import Callable

from benchmarks.sim import env as E
from benchmarks.sim import render as R
from benchmarks.sim import world as W


def make_observe(
    env: E.Env, images: bool = True, height: int = R.HEIGHT, width: int = R.WIDTH
) -> Callable[[E.State], dict]:
    """observe(state) -> dict of arrays (unbatched, jit-able; vmap for a batch): what a policy sees."""

    def observe(state: E.State) -> dict:
        m = W.model_for(env.world.mjx_model, state.params)
        K, T = R.camera_calibration(m, state.data, height=height, width=width)
        out = {"K": K, "T_cam_to_world": T, "state": state.obs["state"]}
        if images:
            v = R.render_views(m, state.data, height=height, width=width)
            out["rgb"], out["depth_mm"] = v.rgb, v.depth_mm
        return out

    return observe
