# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     name: python3
# ---

# %% [markdown]
# # Anatomy of a spatial bank
#
# One MJX observation of `touch_top` (three calibrated RGB-D views), the frozen backbone's taps on the
# 18x24 grid, and the bank builder of Algorithm 1: each grid cell is back-projected to a metric world
# point, Fourier-encoded in the fitted workspace frame and relative to both end-effector anchors, and
# bound to its features by FiLM. We plot the back-projected points coloured by a PCA of the bank tokens,
# check the bank-only invariant (Proposition 1) and time bank construction. Runs in well under a minute
# once compiled; uses the trained backbone at `benchmarks/assets/minirecon_cpu` if it exists, else a
# random one.

# %%
import os
import time

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np
from flax import nnx

from benchmarks import policy
from benchmarks.analysis.record import pca_colors
from benchmarks.sim.observe import make_observe
from benchmarks.tasks import make_env
from graft_jax import geometry
from graft_jax.backbone import MiniRecon, MiniReconConfig, load_backbone
from graft_jax.bank import BankBuilder
from graft_jax.config import BankConfig, GraftConfig
from graft_jax.contract import MAX_DEPTH, VIEW_NAMES, WRIST_VIEW_IDS, depth_mm_to_m
from graft_jax.graft import Graft
from graft_jax.invariant import check_invariant
from graft_jax.nnx_utils import jit_split

# %% [markdown]
# ## One observation: three views in openpi order (overhead, left wrist, right wrist)

# %%
env = make_env("touch_top", "randomized")
state = jax.jit(env.reset)(jax.random.PRNGKey(0))
obs = {k: np.asarray(v)[None] for k, v in jax.jit(make_observe(env))(state).items()}
fig, axes = plt.subplots(2, 3, figsize=(9, 4))
for v, name in enumerate(VIEW_NAMES):
    axes[0, v].imshow(obs["rgb"][0, v])
    axes[0, v].set_title(name, fontsize=8)
    metres = depth_mm_to_m(obs["depth_mm"][0, v])
    axes[1, v].imshow(np.where(metres > 0, metres, np.nan), cmap="viridis")
for a in axes.ravel():
    a.axis("off")
plt.tight_layout()
print("K[overhead] =\n", obs["K"][0, 0].round(2))

# %% [markdown]
# ## Taps of the frozen backbone and the bank

# %%
ASSET = os.path.join(os.path.dirname(policy.__file__), "assets", "minirecon_cpu")  # repo-relative, any cwd
backbone = load_backbone(ASSET) if os.path.isdir(ASSET) else MiniRecon(MiniReconConfig(), rngs=nnx.Rngs(0))
print("backbone:", ASSET if os.path.isdir(ASSET) else "random MiniRecon (no trained checkpoint found)")
taps = policy.make_tap_fn(backbone)(obs["rgb"])
taps = tuple(jnp.asarray(t, jnp.float32) for t in taps)
grid = backbone.grid_hw
raw = {"depth_mm": obs["depth_mm"], "K": obs["K"], "T_cam_to_world": obs["T_cam_to_world"]}
frame = policy.fit_frame_from(raw, grid)
print("frame: centre", np.asarray(frame.centre).round(3), "scale", float(frame.scale))

cfg = BankConfig(width=64, tap_channels=tuple(backbone.tap_channels), grid_hw=grid)
bank = BankBuilder(cfg, rngs=nnx.Rngs(1))
depth = geometry.resample_depth_nearest(depth_mm_to_m(jnp.asarray(obs["depth_mm"])), grid)
K, T = jnp.asarray(obs["K"]), jnp.asarray(obs["T_cam_to_world"])
build, bstate = jit_split(lambda b, taps, d, K, T: b(taps, d, K, T, frame, WRIST_VIEW_IDS), bank)
banks = build(bstate, taps, depth, K, T)
print("banks", banks.shape, "finite", bool(jnp.all(jnp.isfinite(banks))))

# %% [markdown]
# ## Back-projected grid points coloured by a PCA of their bank tokens

# %%
points, _, valid = geometry.grid_geometry(depth, K, T, obs["depth_mm"].shape[-2:], MAX_DEPTH)
fig = plt.figure(figsize=(6, 5))
ax = fig.add_subplot(projection="3d")
for v, marker in enumerate("o^s"):
    pts, m = np.asarray(points[0, v]), np.asarray(valid[0, v])
    col = pca_colors(np.asarray(banks[0, v]), m)
    ax.scatter(*pts[m].T, c=col[m] / 255.0, s=4, marker=marker, label=("overhead", "left", "right")[v])
anchors = np.asarray(geometry.wrist_anchors(T[0], WRIST_VIEW_IDS))
ax.scatter(*anchors.T, c="k", s=40, marker="x", label="anchors")
ax.set_xlabel("x (m)")
ax.set_ylabel("y (m)")
ax.set_zlabel("z (m)")
ax.legend(fontsize=7)

# %% [markdown]
# ## The bank-only invariant on a graft at this bank width

# %%
gcfg = GraftConfig(bank=cfg, num_blocks=2, host_width=64, num_heads=4)
rep = check_invariant(Graft(gcfg, rngs=nnx.Rngs(2)), gcfg, jax.random.PRNGKey(3))
print(rep.table())
assert rep.passed

# %% [markdown]
# ## Bank construction time (jitted, one observation of three views)

# %%
jax.block_until_ready(build(bstate, taps, depth, K, T))
t0 = time.perf_counter()
for _ in range(10):
    jax.block_until_ready(build(bstate, taps, depth, K, T))
print(
    f"bank construction: {(time.perf_counter() - t0) / 10 * 1e3:.2f} ms per observation on {jax.devices()[0]}"
)
