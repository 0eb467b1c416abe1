"""The demonstration shard format, one definition that its writer (benchmarks.data.collect,
benchmarks.data.lerobot's import) and its reader (benchmarks.data.loader) share: the format string, the arrays
and their dtypes, and write_shard / write_meta / read_meta / read_shard.

On-disk format (NumPy only: np.load(path) without pickle, json):
  OUT/meta.json    format "spatial-graft-demos/1"; task, config, instruction, image_hw, camera_names,
                   control_hz, depth_units, shards: [{file, episodes, frames, sha256}], n_attempted,
                   n_kept, command, date, versions (sha256: of the shard file; read_shard checks it).
  OUT/shard_XXXXX.npz, frames of its kept episodes concatenated along axis 0 (N frames, E episodes):
    rgb            uint8   [N, 3, H, W, 3]   views overhead, left_wrist, right_wrist
    depth_mm       uint16  [N, 3, H, W]      optical-axis depth, millimetres, 0 = invalid / miss
    K              float32 [N, 3, 3, 3]      OpenCV pinhole per view (benchmarks.sim.render)
    T_cam_to_world float32 [N, 3, 4, 4]      camera -> world, metres
    anchors        float32 [N, 2, 3]         wrist-camera optical centres (graft_jax.geometry.wrist_anchors)
    state          float32 [N, 8]            [left_xyz, left_grip, right_xyz, right_grip] before the action
    target         float32 [N, 3]            privileged: what the instruction is about (Task.oracle_target),
                                             read only by the oracle ablations (absent from older shards)
    action         float32 [N, 8]            executed action at that step (target xyz + grasp flag)
    step           int32   [N]               control step within the episode
    episode        int32   [N]               episode index within the shard
    ep_seed int64 [E], ep_start int64 [E], ep_length int32 [E], ep_success bool [E],
    ep_expert_chunks float32 [E, C, h, 8]    every expert chunk predicted (C chunks of h actions)
    instruction <U [E], task <U [E]
Shards and meta.json are written atomically (benchmarks.data.fileio: a temporary name, then os.replace), so an
interrupted run leaves no partial file; a shard is written before the meta that lists it.

A shard is read whole and checked before any of it is used (read_shard): it must open as a complete
.npz without pickle, hold every array the reader needs with one frame count, match the frames and
sha256 that meta.json lists for it (when listed: older datasets have no sha256), else it is refused by
name. A truncated or half-written shard is never trained on. NumPy and the standard library only.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Mapping

import numpy as np

from benchmarks.data.fileio import atomic_open, file_sha256, write_json

FORMAT = "spatial-graft-demos/1"
FRAME_KEYS = ("rgb", "depth_mm", "K", "T_cam_to_world", "anchors", "state")  # a frame's observation
OPTIONAL_FRAME_KEYS = ("target",)  # privileged, for the oracle ablations; absent from older shards
PER_FRAME = (*FRAME_KEYS, "action", "step", "episode")  # [N, ...]: one row per frame
PER_EPISODE = ("ep_seed", "ep_start", "ep_length", "instruction", "task")  # [E]: one row per episode
# The dtype of every numeric array, as written (the table above); instruction and task are unicode.
FRAME_DTYPES = {"rgb": np.uint8, "depth_mm": np.uint16, "K": np.float32, "T_cam_to_world": np.float32,
                "anchors": np.float32, "state": np.float32, "target": np.float32, "action": np.float32,
                "step": np.int32, "episode": np.int32}
EPISODE_DTYPES = {"ep_seed": np.int64, "ep_start": np.int64, "ep_length": np.int32, "ep_success": bool,
                  "ep_expert_chunks": np.float32}


def write_shard(path: str, arrays: Mapping[str, np.ndarray]) -> dict:
    """np.savez, atomically (a reader never sees a partial shard); returns its meta.json entry
    {file, episodes, frames, sha256}."""
    with atomic_open(path, "wb") as f:
        np.savez(f, **arrays)
    return {"file": os.path.basename(path), "episodes": int(np.asarray(arrays["ep_seed"]).size),
            "frames": int(np.asarray(arrays["step"]).size), "sha256": file_sha256(path)}


def write_meta(out: str, meta: Mapping) -> None:
    write_json(os.path.join(out, "meta.json"), meta)


def read_meta(directory: str) -> dict:
    with open(os.path.join(directory, "meta.json")) as f:
        meta = json.load(f)
    if meta.get("format") != FORMAT:
        raise ValueError(f"meta.json format: expected {FORMAT!r}, got {meta.get('format')!r} in {directory}")
    return meta


def read_shard(directory: str, entry: Mapping) -> dict[str, np.ndarray]:
    """Every array of the shard that meta.json's `entry` ({file, frames?, sha256?}) lists, checked whole.

    A missing, truncated, half-written or altered shard is a ValueError naming it: the bytes must hash
    to entry["sha256"] (when given), open as a complete .npz (zip CRCs checked, no pickle), hold
    PER_FRAME and PER_EPISODE arrays, and have entry["frames"] frames (when given).
    """
    path = os.path.join(directory, entry["file"])
    if not os.path.isfile(path):
        raise ValueError(f"shard {path}: listed in meta.json but missing")
    if "sha256" in entry and file_sha256(path) != entry["sha256"]:
        raise ValueError(f"shard {path}: sha256 differs from meta.json's (truncated, half-written or changed "
                         "after it was listed)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}  # every member read: a bad CRC or a short member raises
    except (OSError, EOFError, ValueError, zipfile.BadZipFile) as err:
        raise ValueError(f"shard {path}: unreadable, truncated or half-written ({err})") from err
    missing = [k for k in (*PER_FRAME, *PER_EPISODE) if k not in arrays]
    if missing:
        raise ValueError(f"shard {path}: missing arrays {missing}")
    frames = {k: len(arrays[k]) for k in PER_FRAME}
    if len(set(frames.values())) != 1 or frames["step"] != entry.get("frames", frames["step"]):
        raise ValueError(f"shard {path}: frame counts {frames}, expected one count "
                         f"(meta.json: {entry.get('frames')})")
    return arrays
