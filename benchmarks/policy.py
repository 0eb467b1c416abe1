"""A host (any family of the hosts registry) as a trainable/evaluable policy of the MJX benchmark: build,
split, feed, load.

Shared by benchmarks.run.train, benchmarks.run.evaluate and benchmarks.run.serve (one way to do each thing): a
host preset of the one registry (hosts.PRESETS: pi05 and dit presets by name) with a run's switches, the nnx
split into the trainer's parameter groups (graft / lora / host / frozen), raw benchmark frames -> hosts
Observation/Actions (RGB to [-1, 1], depth mm -> m, quantile-normalised state/actions, instruction
tokens, precomputed frozen taps), fitting the frame on training frames, and loading a checkpoint back
as a policy that acts (LoadedPolicy, load_policy, make_actor: what evaluation and the server act with).
Imports no simulator (benchmarks.sim, benchmarks.tasks, mujoco): the server stands without one.
"""

from __future__ import annotations

import dataclasses
import fcntl
import hashlib
import json
import os
import tempfile
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx
from jaxtyping import Array, Float, Int
from tqdm.auto import tqdm

import hosts
from graft_jax import geometry
from graft_jax.backbone import load_backbone
from graft_jax.config import config_from_dict
from graft_jax.contract import MAX_DEPTH, WRIST_VIEW_IDS, depth_mm_to_m
from graft_jax.modes import MODES
from graft_jax.nnx_utils import jit_split
from graft_jax.train import CheckpointManager, fingerprint
from graft_jax.train.normalize import NormStats
from hosts import GRAFT, HOST, LORA, Actions, GraftOverrides, HostOverrides, Observation, make_banks, tokenize

GROUPS = ("graft", "lora", "host", "frozen")  # nnx.split order: first matching filter wins
# openpi's DeltaActions / AbsoluteActions: each arm's xyz target relative to its TCP in the state at the
# chunk's start (state and action layout: benchmarks/README.md); the two gripper commands stay absolute.
DELTA_MASK = np.array([True, True, True, False, True, True, True, False])


def host_config(
    name: str,
    *,
    overrides: HostOverrides | None = None,
    graft: GraftOverrides | None = None,
    lora_rank: int = 0,
    tap_channels: tuple[int, ...] | None = None,
) -> Any:
    """A host preset (hosts.PRESETS; ValueError naming `host` for another name) with a run's host fields
    (`overrides`) and graft switches (`graft`; None keeps the preset's graft) replaced, its LoRA rank and
    the widths of the taps it reads (None: the preset's). TrainConfig.host_config calls it with a run's."""
    cfg = hosts.get_preset(name, overrides).refit(tap_channels, lora_rank=lora_rank)
    if cfg.graft is not None and graft is not None:
        cfg = cfg.replace(graft=graft.apply(cfg.graft))
    return cfg


def init_params(cfg: Any, frame: geometry.FrameParams | None, seed: int, dtype=jnp.float32):
    """(graphdef, {group: nnx.State}) of a fresh host: hosts.init_split (create_host's weights for the
    same seed), split into GROUPS."""
    graphdef, *states = hosts.init_split(cfg, GRAFT, LORA, HOST, ..., seed=seed, frame=frame, dtype=dtype)
    return graphdef, dict(zip(GROUPS, states, strict=True))


def abstract_params(cfg: Any, dtype=jnp.float32):
    """(graphdef, {group: abstract nnx.State}) without allocating."""
    m = nnx.eval_shape(lambda: hosts.family(cfg).Model(cfg, rngs=nnx.Rngs(0), dtype=dtype))
    graphdef, *states = nnx.split(m, GRAFT, LORA, HOST, ...)
    return graphdef, dict(zip(GROUPS, states, strict=True))


def merge(graphdef, params: Mapping[str, Any]):
    return nnx.merge(graphdef, *(params[g] for g in GROUPS))


def host_config_from_meta(meta: Mapping[str, Any]) -> Any:
    """The resolved host config a run stored, read with its family's config class (the family of the
    run's preset name; runs from before the dit host are pi05's)."""
    return config_from_dict(hosts.family(meta["config"]["host"]).HostConfig, meta["host_config"])


def to_batch(
    raw: Mapping[str, np.ndarray],
    cfg: Any,
    norm: NormStats,
    taps: tuple[np.ndarray, ...] | None = None,
    predicted_depth: np.ndarray | None = None,
) -> tuple[Observation, Actions | None]:
    """Benchmark frames (NumPy, leading batch axis) -> (Observation, Actions) of the host.

    raw: rgb uint8 [b v h w 3], depth_mm uint16 [b v h w], K [b v 3 3], T_cam_to_world [b v 4 4],
    state [b 8], tokens/token_mask (or instruction: list[str]), optional actions [b horizon 8].
    taps, predicted_depth: the frozen backbone's outputs of these frames (precompute_taps).
    """
    rgb = np.asarray(raw["rgb"])
    if rgb.dtype != np.uint8 or rgb.ndim != 5 or rgb.shape[1] != cfg.num_views or rgb.shape[-1] != 3:
        raise ValueError(f"rgb: expected uint8 [b, {cfg.num_views}, h, w, 3], got {rgb.dtype} {rgb.shape}")
    if tuple(rgb.shape[2:4]) != tuple(cfg.image_hw):
        raise ValueError(f"rgb: expected images of {cfg.image_hw} (H, W), got {rgb.shape[2:4]}")
    depth = np.asarray(raw["depth_mm"])
    if depth.dtype != np.uint16 or depth.shape != rgb.shape[:4]:
        raise ValueError(
            f"depth_mm: expected uint16 {rgb.shape[:4]} (millimetres, 0 = invalid), got "
            f"{depth.dtype} {depth.shape}"
        )
    b = rgb.shape[0]
    if "tokens" in raw:
        tokens, tmask = np.asarray(raw["tokens"]), np.asarray(raw["token_mask"])
    else:
        tokens, tmask = tokenize(list(raw["instruction"]), cfg.max_text_tokens)
    obs = Observation(
        images=rgb.astype(np.float32) / 127.5 - 1.0,  # openpi: uint8 -> [-1, 1]
        image_masks=np.ones((b, cfg.num_views), bool),
        state=norm.state.normalize(np.asarray(raw["state"], np.float32)).astype(np.float32),
        tokens=tokens,
        token_mask=tmask,
        depth=depth_mm_to_m(depth),  # 0 stays 0 = invalid (masked in the bank)
        K=np.asarray(raw["K"], np.float32),
        T_cam_to_world=np.asarray(raw["T_cam_to_world"], np.float32),
        # as stored (float16 from precompute_taps): the bank casts them on the device, where it is cheap.
        # The actor's taps are device arrays and stay there: a copy to the host would wait for the backbone
        # and send them back up for the sampler (a GPU serve's chunk is launch-bound, issue 40)
        taps=None if taps is None else tuple(_kept_on_device(t) for t in taps),
        predicted_depth=None if predicted_depth is None else _kept_on_device(predicted_depth, np.float32),
        **oracle_inputs(raw, cfg),
    )
    acts = None
    if "actions" in raw:
        a = np.asarray(raw["actions"], np.float32)
        if a.ndim != 3 or a.shape[1] < cfg.horizon or a.shape[2] != cfg.action_dim:
            raise ValueError(f"actions: expected [b, >= {cfg.horizon}, {cfg.action_dim}], got {a.shape}")
        acts = Actions(actions=norm.actions.normalize(a[:, : cfg.horizon]).astype(np.float32))
    return obs, acts


def target_cells(
    points: Float[np.ndarray, "n 3"],
    K: Float[np.ndarray, "n 3 3"],
    T_cam_to_world: Float[np.ndarray, "n 4 4"],
    grid_hw: tuple[int, int],
    image_hw: tuple[int, int],
) -> dict[str, np.ndarray]:
    """Grid cell (row-major index, -1 if outside the image or behind the camera) of world points.

    float64 pinhole projection in the OpenCV frame; the pixel is the nearest one (integer coordinates at
    pixel centres) and its cell the one whose rows/columns contain it (graft_jax.geometry's grid rule).
    """
    p, K, T = (np.asarray(a, np.float64) for a in (points, K, T_cam_to_world))
    if p.ndim != 2 or p.shape[1] != 3 or K.shape != (len(p), 3, 3) or T.shape != (len(p), 4, 4):
        raise ValueError(f"points/K/T_cam_to_world: expected [n 3], [n 3 3], [n 4 4], got {p.shape}, "
                         f"{K.shape}, {T.shape}")
    (gh, gw), (h, w) = grid_hw, image_hw
    cam = np.einsum("nji,nj->ni", T[:, :3, :3], p - T[:, :3, 3])  # R^T (p - t)
    z = cam[:, 2]
    uv = np.einsum("nij,nj->ni", K, cam)[:, :2] / np.where(z > 0, z, 1.0)[:, None]
    col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
    ok = (z > 0) & (row >= 0) & (row < h) & (col >= 0) & (col < w)
    i, j = (np.where(ok, row, 0) * gh // h).astype(int), (np.where(ok, col, 0) * gw // w).astype(int)
    return {"cell": np.where(ok, i * gw + j, -1), "row": i, "col": j, "uv": uv, "in_view": ok}


def cell_masks(cell: Int[Array, " b"], grid_hw: tuple[int, int]) -> tuple[Array, Array]:
    """[b P] indicator of the cell and of its 3x3 neighbourhood; a cell of -1 (not in view) gives zeros."""
    gh, gw = grid_hw
    rr, cc = jnp.divmod(jnp.arange(gh * gw), gw)
    ci, cj = jnp.divmod(cell, gw)
    valid = (cell >= 0)[:, None]
    onehot = valid & (jnp.arange(gh * gw)[None] == cell[:, None])
    nbr = valid & (jnp.abs(rr[None] - ci[:, None]) <= 1) & (jnp.abs(cc[None] - cj[:, None]) <= 1)
    return onehot.astype(jnp.float32), nbr.astype(jnp.float32)


def oracle_inputs(raw: Mapping[str, Any], cfg: Any) -> dict[str, np.ndarray]:
    """The Observation fields of the host's oracle (cfg.oracle; none: {}) from the frames' privileged
    target xyz raw["target"] [b 3] (a shard's, or the env's at evaluation: Task.oracle_target).

    "attention": uniform weights over the 3x3 primary-view cells around the target's projection (the
    diagnostics' target neighbourhood), over every cell where the target is out of view (mean pooling);
    with cfg.oracle_mass m < 1, m times those weights plus (1 - m) / P on every cell.
    "token": oracle_offset, the target minus each end effector [b 2 3] (state xyz of the left, right TCP).
    A graft with an attention_loss gets the same weights as its loss's target wherever raw has a target
    (training frames); evaluation passes none to it.
    """
    oracle = getattr(cfg, "oracle", "none")
    supervised = cfg.graft is not None and cfg.graft.attention_loss > 0 and "target" in raw
    if oracle == "none" and not supervised:
        return {}
    if "target" not in raw:
        raise ValueError(f"target: the host's oracle {oracle!r} needs each frame's privileged target xyz "
                         "[b, 3] (shards collected before it lack it: collect them again)")
    target = np.asarray(raw["target"], np.float64)
    b = len(np.asarray(raw["state"]))
    if target.shape != (b, 3) or not np.all(np.isfinite(target)):
        raise ValueError(f"target: expected finite [{b}, 3] metres, got {target.shape}")
    if oracle == "token":
        state = np.asarray(raw["state"], np.float64)
        ee = np.stack([state[:, 0:3], state[:, 4:7]], 1)
        return {"oracle_offset": (target[:, None] - ee).astype(np.float32)}
    if cfg.graft is None:
        raise ValueError("oracle: 'attention' replaces a graft's attention; this host has no graft")
    grid = cfg.graft.bank.grid_hw
    cell = target_cells(target, np.asarray(raw["K"])[:, 0], np.asarray(raw["T_cam_to_world"])[:, 0], grid,
                        cfg.image_hw)["cell"]
    w = np.asarray(cell_masks(jnp.asarray(cell), grid)[1], np.float64)
    w[cell < 0] = 1.0
    w /= w.sum(1, keepdims=True)
    if oracle == "attention":  # an attention_loss's target stays the sharp mask
        m = float(getattr(cfg, "oracle_mass", 1.0))
        w = m * w + (1.0 - m) / w.shape[1]
    return {"oracle_attention": w.astype(np.float32)}


def delta_actions(
    actions: Float[np.ndarray, "*b h 8"], state: Float[np.ndarray, "*b 8"]
) -> Float[np.ndarray, "*b h 8"]:
    """World-frame action chunks -> chunks relative to the state they start from (DELTA_MASK dims)."""
    return np.asarray(actions, np.float32) - np.where(DELTA_MASK, state, 0.0)[..., None, :].astype(np.float32)


def _kept_on_device(x, dtype=None):
    """A jax array as it is (on its device; cast there), anything else as a NumPy array."""
    if isinstance(x, jax.Array):
        return x if dtype is None else x.astype(dtype)
    return np.asarray(x, dtype)


def absolute_actions(
    actions: Float[np.ndarray, "*b h 8"], state: Float[np.ndarray, "*b 8"]
) -> Float[np.ndarray, "*b h 8"]:
    """The inverse of delta_actions."""
    return np.asarray(actions, np.float32) + np.where(DELTA_MASK, state, 0.0)[..., None, :].astype(np.float32)


def make_tap_fn(backbone, with_depth: bool = False):
    """Jitted images uint8 [b v h w 3] -> taps on the grid, cast to float16 for storage; with_depth:
    (taps, the backbone's metric depth [b v gh gw] float32) from one encoder pass (BankConfig.depth_source
    "predicted")."""

    def frozen(bb, rgb):
        x = rgb.astype(jnp.float32) / 127.5 - 1.0
        taps, depth = bb.taps_and_depth(x) if with_depth else (bb.taps(x), None)
        taps = tuple(t.astype(jnp.float16) for t in taps)
        return (taps, depth) if with_depth else taps

    run, state = jit_split(frozen, backbone)
    return lambda rgb: run(state, rgb)


def precompute_taps(backbone, rgb: np.ndarray, chunk: int = 16, desc: str = "taps", with_depth: bool = False,
                    cache: str | None = None):
    """Frozen taps of every frame (float16): the backbone never trains, so it runs once per frame.
    with_depth: (taps, predicted depth [n v gh gw] float32), as make_tap_fn.

    cache: a directory to write them to as .npy files and return them memory-mapped: they then live in the
    page cache, not the process (12.7 GB for the CPU experiment's 19,200 frames), and a rerun on the same
    frames and backbone reads them back instead of recomputing (15 min on one core). A cache of other
    frames, another backbone or an unfinished write is recomputed.
    """
    if cache is None:
        return _compute_taps(backbone, rgb, chunk, desc, with_depth, None)
    os.makedirs(cache, exist_ok=True)
    with open(os.path.join(cache, ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # processes sharing a cache take turns: the first computes
        return _cached_taps(backbone, rgb, chunk, desc, with_depth, cache)


def _cached_taps(backbone, rgb, chunk, desc, with_depth, cache):
    key = _taps_key(backbone, rgb, with_depth)
    done = os.path.join(cache, "done.json")
    if os.path.exists(done):
        with open(done) as f:
            meta = json.load(f)
        if meta["key"] == key:
            leaves = [np.load(os.path.join(cache, f"{i}.npy"), mmap_mode="r") for i in range(meta["leaves"])]
            return (tuple(leaves[:-1]), leaves[-1]) if with_depth else tuple(leaves)  # make_tap_fn's tree
        os.remove(done)
    out = _compute_taps(backbone, rgb, chunk, desc, with_depth, cache)
    for leaf in jax.tree.leaves(out):
        leaf.flush()
    with open(done, "w") as f:
        json.dump({"key": key, "leaves": len(jax.tree.leaves(out)), "frames": len(rgb)}, f)
    return out


def _compute_taps(backbone, rgb, chunk, desc, with_depth, cache):
    """The taps chunk by chunk into one array per leaf: in memory, or .npy memmaps 0.npy.. under cache."""
    fn = make_tap_fn(backbone, with_depth)
    n = len(rgb)
    out = None
    for i in tqdm(range(0, n, chunk), desc=desc, leave=False):
        part = rgb[i : i + chunk]
        real = len(part)
        if real < chunk:  # one compiled shape
            part = np.concatenate([part, np.repeat(part[-1:], chunk - real, 0)])
        got = fn(part)
        # filled in place: a list of chunks joined at the end held the taps twice (0.66 MB a frame for
        # minirecon_cpu, 12.7 GB for the experiment's 19,200 frames: it ran a 23 GB machine out of memory)
        if out is None:
            out = jax.tree.map(lambda x: _empty(cache, n, x), got)
            if cache:  # the files in tree order
                for j, leaf in enumerate(jax.tree.leaves(out)):
                    os.replace(leaf.filename, os.path.join(cache, f"{j}.npy"))
        for o, x in zip(jax.tree.leaves(out), jax.tree.leaves(got), strict=True):
            o[i : i + real] = np.asarray(x)[:real]
    return out


def _empty(cache: str | None, n: int, like) -> np.ndarray:
    """[n, *like.shape[1:]] of like's dtype: in memory, or a fresh .npy memmap under cache."""
    shape, dtype = (n, *like.shape[1:]), np.dtype(like.dtype)
    if cache is None:
        return np.empty(shape, dtype)
    path = tempfile.NamedTemporaryFile(dir=cache, suffix=".npy", delete=False).name
    return np.lib.format.open_memmap(path, mode="w+", dtype=dtype, shape=shape)


def _taps_key(backbone, rgb: np.ndarray, with_depth: bool) -> str:
    """sha256 of the backbone's weights, the frames' pixels and with_depth: what the taps depend on."""
    h = hashlib.sha256(f"{with_depth}{rgb.shape}".encode())
    for leaf in jax.tree.leaves(nnx.state(backbone)):
        h.update(np.asarray(leaf).tobytes())
    for i in range(0, len(rgb), 1024):  # in slices: no copy of the whole frame array
        h.update(np.ascontiguousarray(rgb[i : i + 1024]).tobytes())
    return h.hexdigest()


def fit_frame_from(
    raw: Mapping[str, np.ndarray],
    grid_hw: tuple[int, int],
    max_depth: float = MAX_DEPTH,
    wrist_view_ids: tuple[int, ...] = WRIST_VIEW_IDS,
    max_frames: int = 512,
    seed: int = 0,
    camera_frame: bool = False,
) -> geometry.FrameParams:
    """Workspace and hand frames from back-projected grid depth of (a subsample of) training frames.
    camera_frame: the points in each camera's own frame (T = identity), the frame of BankConfig.coordinates
    "camera" (its hand terms are then meaningless and unused)."""
    n = len(raw["depth_mm"])
    idx = np.sort(np.random.default_rng(seed).permutation(n)[: min(n, max_frames)])
    depth = geometry.resample_depth_nearest(depth_mm_to_m(jnp.asarray(raw["depth_mm"][idx])), grid_hw)
    K = jnp.asarray(raw["K"][idx], jnp.float32)
    T = jnp.asarray(raw["T_cam_to_world"][idx], jnp.float32)
    if camera_frame:
        T = jnp.broadcast_to(jnp.eye(4, dtype=T.dtype), T.shape)
    image_hw = raw["depth_mm"].shape[-2:]
    points, _, valid = geometry.grid_geometry(depth, K, T, image_hw, max_depth)  # [n v p 3], [n v p]
    anchors = geometry.wrist_anchors(T, tuple(wrist_view_ids))  # [n e 3]
    m = points.shape[1] * points.shape[2]
    return geometry.fit_frame(points.reshape(len(idx), m, 3), valid.reshape(len(idx), m), anchors)


def frame_from_meta(meta: Mapping[str, Any], where: str) -> geometry.FrameParams:
    f = meta.get("frame")
    if not f:
        raise ValueError(f"{where}: frame params missing from the checkpoint metadata")
    return geometry.FrameParams.from_json(json.dumps(f) if isinstance(f, dict) else f)


@dataclasses.dataclass
class LoadedPolicy:
    """A checkpoint ready to act: model graph + params, host config, norm stats, optional backbone."""

    graphdef: Any
    params: dict[str, Any]
    host_cfg: Any
    norm: NormStats
    meta: dict[str, Any]
    backbone: Any = None

    _cache: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def grafted(self) -> bool:
        return self.host_cfg.graft is not None

    @property
    def delta_actions(self) -> bool:
        """Whether the policy's chunks are relative to the state (benchmarks.run.train DataConfig)."""
        return bool(self.meta["config"].get("data", {}).get("delta_actions", False))  # older runs: absolute

    @property
    def fingerprint(self) -> str:
        """Which weights a saved partial result is of: the checkpoint's (graft_jax.train.fingerprint)."""
        return fingerprint(self.meta)

    def frozen(self, rgb: np.ndarray):
        """(taps, predicted depth or None) of uint8 views: to_batch's backbone inputs. The depth
        [b v gh gw] only where the bank reads the backbone's (depth_source "predicted"), from the same
        encoder pass (one jitted function per policy)."""
        predicted = self.grafted and self.host_cfg.graft.bank.depth_source == "predicted"
        if "frozen" not in self._cache:
            self._cache["frozen"] = make_tap_fn(self.backbone, with_depth=predicted)
        out = self._cache["frozen"](rgb)
        return out if predicted else (out, None)

    def sampler(self, mode: str, num_steps: int, attention: bool = False):
        """(params, obs, key) -> normalised action chunk, jitted once per mode and step count: a rollout
        batch makes a new actor, and a new jitted closure would trace and compile the sampler again
        (~7 s a batch on the CPU, ~1.2 s even from the persistent compile cache). attention: the sampler
        that also returns where the graft looked, (chunk, attention [b M V P]) (hosts.sample_attention:
        the same noise, encode, bank K/V and Euler loop, so the same chunk)."""
        key = ("sampler", mode, num_steps, attention)
        if key not in self._cache:
            def run(params, obs, rng):
                model = merge(self.graphdef, params)
                fn = hosts.sample_attention if attention else hosts.sample_actions
                return fn(model, obs, rng, num_steps=num_steps, mode=mode)

            self._cache[key] = jax.jit(run)
        return self._cache[key]

    def banks(self, obs, mode: str) -> np.ndarray:
        """The banks the host builds for obs in mode (jitted once per mode)."""
        key = ("banks", mode)
        if key not in self._cache:
            self._cache[key] = jax.jit(lambda p, o: make_banks(merge(self.graphdef, p), o, mode))
        return np.asarray(self._cache[key](self.params, obs))


def load_policy(run_dir: str, step: int | None = None, backbone=None) -> LoadedPolicy:
    """Strictly restore a benchmarks.run.train run (every group of the host it was trained as)."""
    with CheckpointManager(os.path.join(run_dir, "checkpoints")) as ckpt:
        meta = ckpt.read_meta(step)
        host_cfg = host_config_from_meta(meta)
        dtype = jnp.bfloat16 if meta["config"].get("dtype") == "bfloat16" else jnp.float32
        graphdef, abstract = abstract_params(host_cfg, dtype)
        params, _ = ckpt.restore_groups(list(GROUPS), abstract, step)
    params = jax.tree.map(jnp.asarray, params)
    norm = NormStats.from_json(meta["norm_stats"])
    if host_cfg.graft is not None and backbone is None:
        if not meta.get("backbone"):
            raise ValueError(f"checkpoint {run_dir}: grafted, but no backbone path in its metadata")
        backbone = load_backbone(meta["backbone"])
    return LoadedPolicy(graphdef, params, host_cfg, norm, meta, backbone)


def make_actor(pol: LoadedPolicy, mode: str, num_steps: int | None):
    """raw observation batch -> (action chunk [b h 8] in world units, banks or None); one jit per mode.
    A mode the checkpoint cannot run is a ValueError here, before anything compiles.

    with_attention (the rerun recording): (chunk, banks, attention [b M V P] float32 or None), the
    attention from the sampler's attention variant (LoadedPolicy.sampler) on the same observation and
    key: each grafted block's over each view's bank cells, mean over heads, action tokens and Euler
    steps; None for a base host or mode. The chunk is still the plain sampler's (what is executed)."""
    check_mode(pol, mode)
    steps = num_steps or pol.host_cfg.num_steps
    host_mode = "base" if not pol.grafted else mode
    run = pol.sampler(host_mode, steps)

    # bank_off's banks are zero whatever the taps (make_banks; evaluate.preflight checks it per batch), so
    # its actor never runs the backbone: the largest cost of a grafted rollout on the CPU
    needs_taps = pol.grafted and host_mode != "bank_off"

    def act(raw, key, with_banks: bool = False, with_attention: bool = False):
        frozen = pol.frozen(raw["rgb"]) if needs_taps else ()
        obs, _ = to_batch(raw, pol.host_cfg, pol.norm, *frozen)
        a = run(pol.params, obs, key)
        banks = pol.banks(obs, host_mode) if with_banks and pol.grafted else None
        a = pol.norm.actions.unnormalize(np.asarray(a, np.float32))
        chunk = absolute_actions(a, raw["state"]) if pol.delta_actions else a
        if not with_attention:
            return chunk, banks
        att = None
        if pol.grafted and host_mode != "base":
            _, att = pol.sampler(host_mode, steps, attention=True)(pol.params, obs, key)
            att = np.asarray(att, np.float32)
        return chunk, banks, att

    return act


def check_mode(pol: LoadedPolicy, mode: str) -> None:
    if mode not in MODES:
        raise ValueError(f"mode: expected one of {', '.join(MODES)}, got {mode!r}")
    if not pol.grafted and mode not in ("graft", "base"):
        raise ValueError(f"mode {mode!r} needs a grafted checkpoint; this one is an ungrafted base")
