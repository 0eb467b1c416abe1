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
# # Where the graft looks, and what it changes
#
# The shipped base (`benchmarks/assets/dit_mini_base`) and the shipped GPU-trained graft
# (`benchmarks/assets/experiment_gpu_taught_graft`: dit_mini continued from that base for 3000 steps on a
# GPU with the taught selection recipe, attention loss 0.1; nothing is trained here). One MJX observation of
# `touch_top` (a validation seed, rendered as `benchmarks.analysis.diagnostics.probe_frames` does, with the
# privileged target) goes through the graft run's own jitted sampler; we show the bank's geometry channels,
# each grafted block's attention over the overhead view, ||Delta|| / ||H|| per grafted block, the zero-bank
# invariant on the trained graft, and one action chunk under `graft`, `bank_off` and `bank_shuffle`.
# Attention and Delta are measured by `diagnostics.measure`, the diagnostics' own path, not re-implemented.
# Runs in about a minute on a CPU once compiled.

# %%
import os

import jax
import jax.numpy as jnp
import matplotlib
import matplotlib.pyplot as plt
import numpy as np

from benchmarks import policy
from benchmarks.analysis import attention_pictures, diagnostics
from graft_jax import geometry
from graft_jax.contract import MAX_DEPTH, VIEW_NAMES, WRIST_VIEW_IDS, depth_mm_to_m
from graft_jax.invariant import check_invariant

ASSETS = os.path.join(os.path.dirname(policy.__file__), "assets")  # repo-relative, any cwd
pol = policy.load_policy(os.path.join(ASSETS, "experiment_gpu_taught_graft"))
base = policy.load_policy(os.path.join(ASSETS, "dit_mini_base"))
cfg = pol.host_cfg
blocks = list(cfg.grafted_blocks)
print("graft run: trained", pol.meta["config"]["steps"], "steps | grafted blocks", blocks,
      "| bank grid", cfg.graft.bank.grid_hw, "| mode", cfg.graft.mode)

# %% [markdown]
# ## One observation
#
# Two validation seeds are rendered: frame 0 is the one we study, frame 1 only lends its banks to
# `bank_shuffle` (which rolls banks by one sample across the batch). The cross marks the privileged target.

# %%
frames = diagnostics.probe_frames(["touch_top"], ["randomized"], "3000000:2", tuple(cfg.image_hw))
cells = policy.target_cells(frames["target"], frames["K"][:, 0], frames["T_cam_to_world"][:, 0],
                            cfg.graft.bank.grid_hw, cfg.image_hw)
print("instruction:", frames["instruction"][0], "| target (m)", frames["target"][0].round(3),
      "| overhead cell", int(cells["cell"][0]))
fig, axes = plt.subplots(1, 3, figsize=(9, 2.4))
for v, name in enumerate(VIEW_NAMES):
    axes[v].imshow(frames["rgb"][0, v])
    axes[v].set_title(name, fontsize=8)
    axes[v].axis("off")
axes[0].plot(*cells["uv"][0], "w+", ms=10, mew=2)
plt.tight_layout()

# %% [markdown]
# ## The bank's geometry channels
#
# Each grid cell of a view is back-projected with its measured depth to a metric world point; the bank
# encodes it relative to the end-effector anchors (coordinates `world_hand`). Below: for the overhead view,
# the point minus the acting (left) arm's anchor, per axis and as a distance, on the 18x24 grid.
# **What to look for:** smooth metric ramps over the table and a local minimum of the distance where the
# gripper is; blank cells have no valid depth and are masked out of the bank.

# %%
grid = cfg.graft.bank.grid_hw
depth = geometry.resample_depth_nearest(depth_mm_to_m(jnp.asarray(frames["depth_mm"][:1])), grid)
K, T = jnp.asarray(frames["K"][:1]), jnp.asarray(frames["T_cam_to_world"][:1])
points, _, valid = geometry.grid_geometry(depth, K, T, tuple(cfg.image_hw), MAX_DEPTH)
anchor = np.asarray(geometry.wrist_anchors(T[0], WRIST_VIEW_IDS))[0]  # the left wrist camera
rel = np.asarray(points[0, 0]) - anchor  # [P 3], overhead view
ok = np.asarray(valid[0, 0])
chans = [rel[:, 0], rel[:, 1], rel[:, 2], np.linalg.norm(rel, axis=-1)]
fig, axes = plt.subplots(1, 4, figsize=(12, 2.4))
for ax, c, name in zip(axes, chans, ["x - anchor", "y - anchor", "z - anchor", "|p - anchor|"], strict=True):
    im = ax.imshow(np.where(ok, c, np.nan).reshape(grid), cmap="coolwarm" if name[0] != "|" else "viridis")
    ax.set_title(f"overhead: {name} (m)", fontsize=8)
    ax.axis("off")
    fig.colorbar(im, ax=ax, fraction=0.035)
plt.tight_layout()
print(f"valid cells {ok.sum()}/{ok.size}; anchor (m) {anchor.round(3)}; target - anchor (m) "
      f"{(frames['target'][0] - anchor).round(3)}")

# %% [markdown]
# ## Attention of each grafted block over the overhead view
#
# `diagnostics.measure` runs the host's Euler sampler (10 steps, fixed noise, kappa = 1) and re-runs each
# grafted block's bank attention on the captured action states. The map is the mean over heads, action
# tokens and Euler steps, drawn over the RGB as the diagnostics' attention pictures are (colour =
# attention / uniform); the white box is the target's 3x3 cells.
# **What to look for:** the attention piles up inside the white box (uniform would put 9/432 = 2% there;
# benchmarks/results/experiment_gpu_taught/README.md reports 0.894 and 0.895 in blocks 4 and 5 over its
# validation frames).

# %%
(per,) = diagnostics.measure([pol], frames, batch_size=2, states=True)
maps = per["view_attention"][0, :, 0].reshape(len(blocks), *grid)  # [M gh gw], overhead view of frame 0
vmax = float(maps.max()) * grid[0] * grid[1]
fig, axes = plt.subplots(1, len(blocks), figsize=(4.2 * len(blocks), 3))
for m, ax in enumerate(np.atleast_1d(axes)):
    ax.imshow(attention_pictures.attention_overlay(frames["rgb"][0, 0], maps[m], vmax, int(cells["cell"][0]),
                                                   matplotlib.colormaps[attention_pictures.PICTURE_CMAP]))
    ax.set_title(f"block {blocks[m]}: 3x3 mass {per['mass_3x3'][0, m].mean():.2f}", fontsize=9)
    ax.axis("off")
plt.tight_layout()
nbr = np.asarray(policy.cell_masks(jnp.asarray(cells["cell"][:1]), grid)[1])
uniform = float(nbr.sum() / (grid[0] * grid[1]))
for m, blk in enumerate(blocks):
    print(f"block {blk}: attention mass on the target's 3x3 cells {per['mass_3x3'][0, m].mean():.3f} "
          f"(per head {per['mass_3x3'][0, m].round(3).tolist()}), "
          f"on its cell {per['mass_cell'][0, m].mean():.3f}; "
          f"uniform 3x3 {uniform:.3f}")

# %% [markdown]
# ## ||Delta|| / ||H|| at each grafted block
#
# The size of the graft's update relative to the action states entering the block, per Euler step (mean
# over action tokens). **What to look for:** a nonzero, bounded update (not ~0, which would mean the graft
# is ignored, nor >> 1, which would mean it overwrites the host).

# %%
ratio = np.linalg.norm(per["delta"][:, :, 0], axis=-1) / np.linalg.norm(per["H"][:, :, 0], axis=-1)  # [S M t]
fig, ax = plt.subplots(figsize=(5, 2.8))
for m, blk in enumerate(blocks):
    ax.plot(np.arange(1, ratio.shape[0] + 1), ratio[:, m].mean(-1), "o-", label=f"block {blk}")
ax.set_xlabel("Euler step (t = 1 -> 0)")
ax.set_ylabel("||Δ|| / ||H||")
ax.legend(frameon=False, fontsize=8)
ax.spines[["top", "right"]].set_visible(False)
plt.tight_layout()
for m, blk in enumerate(blocks):
    print(f"block {blk}: ||Delta||/||H|| = {per['ratio'][0, m]:.4f} (mean over steps and tokens)")

# %% [markdown]
# ## The zero-bank invariant on the trained graft
#
# Proposition 1: with all-zero banks every grafted block's Delta is exactly 0 (strict mode: bitwise), and
# nonzero banks give a nonzero Delta. **What to look for:** `bitwise 0 True` on every block and a strict PASS.

# %%
rep = check_invariant(policy.merge(pol.graphdef, pol.params).graft, cfg.graft, jax.random.PRNGKey(0),
                      criterion="strict")
print(rep.table())
assert rep.passed

# %% [markdown]
# ## One action chunk under each mode
#
# The same observation and the same sampler noise under the base host, `graft`, `bank_off` (zero banks:
# the graft's update vanishes, so the fine-tuned host acts alone) and `bank_shuffle` (frame 1's banks).
# **What to look for:** `bank_off` and `bank_shuffle` move the chunk away from `graft` (the graft's
# spatial input changes the actions), most visibly in the end-effector position channels.

# %%
key = jax.random.PRNGKey(0)
raw = {k: frames[k] for k in ("rgb", "depth_mm", "K", "T_cam_to_world", "state", "instruction")}
chunks = {"base (dit_mini_base)": policy.make_actor(base, "base", None)(raw, key)[0][0]}
for mode in ("graft", "bank_off", "bank_shuffle"):
    chunks[mode] = policy.make_actor(pol, mode, None)(raw, key)[0][0]  # [horizon 8], world units
names = ["left x", "left y", "left z", "left grip", "right x", "right y", "right z", "right grip"]
fig, axes = plt.subplots(2, 4, figsize=(12, 4.4), sharex=True)
for d, ax in enumerate(axes.ravel()):
    for (mode, a), style in zip(chunks.items(), [":", "-", "--", "-."], strict=True):
        ax.plot(a[:, d], style, label=mode)
    ax.set_title(names[d], fontsize=8)
    ax.spines[["top", "right"]].set_visible(False)
axes[0, 0].legend(frameon=False, fontsize=7)
for ax in axes[1]:
    ax.set_xlabel("chunk step")
plt.tight_layout()
g = chunks["graft"]
for mode, a in chunks.items():
    if mode != "graft":
        pos = np.abs(a - g)[:, [0, 1, 2, 4, 5, 6]]
        last = np.linalg.norm(a[-1, :3] - g[-1, :3])
        print(f"{mode:>20} vs graft: RMS {np.sqrt(np.mean((a - g) ** 2)):.4f}, max |diff| of EE xyz "
              f"{pos.max() * 1e3:.1f} mm, final left EE offset {last * 1e3:.1f} mm")
