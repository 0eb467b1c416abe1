"""The LeRobot v2.1 layout of our demonstrations (what openpi reads): names, features and the checked reader.

    for shard in read_shards("data/lerobot/touch_top_clean"): ...   # benchmarks.data.loader.read_dataset's

Written by `python -m benchmarks.data.lerobot export` (usage, statistics there). Layout (LeRobot
codebase_version "v2.1", as lerobot 0.3.3's LeRobotDataset writes and reads it):
  DIR/data/chunk-000/episode_000000.parquet  one row per frame, one column per feature (info.json "features")
  DIR/meta/info.json             codebase_version, robot_type, totals, chunks_size, fps, splits, data_path,
                                 video_path (null: no videos), features {name: {dtype, shape, names}}
  DIR/meta/episodes.jsonl        {episode_index, tasks: [instruction], length, seed, success, task_name}
  DIR/meta/tasks.jsonl           {task_index, task}: the instruction, which openpi uses as the prompt
  DIR/meta/episodes_stats.jsonl  {episode_index, stats: {feature: {min, max, mean, std, count}}}: what a
                                 v2.1 reader loads (it aggregates them; v2.1 dropped stats.json)
  DIR/meta/stats.json            the same statistics over every frame (v2.0's file, for older readers)
  DIR/meta/spatial_graft.json    the source meta.json, its shards (episodes each) and expert chunks: what
                                 the shards are rebuilt from exactly; LeRobot ignores it
Features (V = camera name: overhead, left_wrist, right_wrist):
  observation.images.V           image [H, W, 3]  RGB as PNG bytes in {bytes, path}: lossless, LeRobot's
                                                  `dtype: "image"` (LeRobotDataset.create(use_videos=False))
  observation.depth_mm.V         image [H, W, 1]  depth as a 16-bit PNG: uint16 mm, 0 = invalid, bit-exact
  observation.K.V                float32 [3, 3]   OpenCV pinhole of that camera, this frame
  observation.T_cam_to_world.V   float32 [4, 4]   camera -> world, metres, OpenCV camera axes, this frame
  observation.anchors            float32 [2, 3]   wrist-camera optical centres (world metres)
  observation.state, action      float32 [8]      the layouts of benchmarks/README.md
  timestamp (frame_index / fps), frame_index, episode_index, index, task_index: LeRobot's own columns
Imports numpy, opencv, pyarrow, tqdm; nothing of the project (benchmarks.data.loader imports it lazily).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Mapping, Sequence

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

CODEBASE_VERSION = "v2.1"
DATA_PATH = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
CHUNKS_SIZE = 1000  # LeRobot's DEFAULT_CHUNK_SIZE: episodes per data/chunk-XXX folder
SIDECAR = os.path.join("meta", "spatial_graft.json")
SIDECAR_FORMAT = "spatial-graft-lerobot/1"
ROBOT_TYPE = "spatial_graft_bimanual_tcp"
INFO_KEYS = ("codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks",
             "total_videos", "total_chunks", "chunks_size", "fps", "splits", "data_path", "video_path",
             "features")
ARM_NAMES = ["left_x", "left_y", "left_z", "left_grip", "right_x", "right_y", "right_z", "right_grip"]
IMAGE_NAMES = ["height", "width", "channels"]
# shard array -> feature prefix; per-view arrays hold a view axis after the frame axis
PER_VIEW = {"rgb": "observation.images", "depth_mm": "observation.depth_mm", "K": "observation.K",
            "T_cam_to_world": "observation.T_cam_to_world"}
PER_FRAME = {"anchors": "observation.anchors", "state": "observation.state", "action": "action"}
INDEX_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                  "task_index": "int64"}


def features(views: Sequence[str], hw: Sequence[int]) -> dict[str, dict]:
    """info.json's "features" for cameras `views` of H x W images."""
    h, w = (int(x) for x in hw)
    ft = {}
    per_view = {"rgb": ("image", [h, w, 3], IMAGE_NAMES), "depth_mm": ("image", [h, w, 1], IMAGE_NAMES),
                "K": ("float32", [3, 3], ["row", "col"]),
                "T_cam_to_world": ("float32", [4, 4], ["row", "col"])}
    for key, (dtype, shape, names) in per_view.items():
        for v in views:
            ft[f"{PER_VIEW[key]}.{v}"] = {"dtype": dtype, "shape": shape, "names": names}
    ft[PER_FRAME["anchors"]] = {"dtype": "float32", "shape": [2, 3], "names": ["wrist", "xyz"]}
    ft[PER_FRAME["state"]] = {"dtype": "float32", "shape": [8], "names": ARM_NAMES}
    ft[PER_FRAME["action"]] = {"dtype": "float32", "shape": [8], "names": ARM_NAMES}
    return ft | {k: {"dtype": t, "shape": [1], "names": None} for k, t in INDEX_FEATURES.items()}


def read_info(directory: str) -> dict:
    """meta/info.json of a LeRobot v2.1 dataset, checked: version, required keys, fps, data_path template."""
    path = os.path.join(directory, "meta", "info.json")
    if not os.path.isfile(path):
        raise ValueError(f"{directory}: expected a LeRobot dataset (meta/info.json), found none")
    with open(path) as f:
        info = json.load(f)
    if info.get("codebase_version") != CODEBASE_VERSION:
        raise ValueError(f"meta/info.json codebase_version: expected {CODEBASE_VERSION!r}, got "
                         f"{info.get('codebase_version')!r} in {directory}")
    missing = [k for k in INFO_KEYS if k not in info]
    if missing:
        raise ValueError(f"meta/info.json: missing keys {missing} in {directory}")
    for field in ("{episode_chunk", "{episode_index"):
        if field not in info["data_path"]:
            raise ValueError(f"meta/info.json data_path: expected a template with {field}...}}, got "
                             f"{info['data_path']!r}")
    return info


def read_shards(directory: str, progress: bool = True) -> Iterator[dict[str, np.ndarray]]:
    """The shards (benchmarks.data.collect's arrays, PER_FRAME + PER_EPISODE of benchmarks.data.shards) of a
    dataset that `export` wrote, one at a time, each checked: every parquet must hold exactly the features of
    info.json, as many rows as episodes.jsonl says, its episode's index, frame_index 0..n-1."""
    info, side = read_info(directory), read_sidecar(directory)
    views = side["meta"]["camera_names"]
    expected = features(views, info["features"][f"{PER_VIEW['rgb']}.{views[0]}"]["shape"][:2])
    if info["features"] != expected:
        raise ValueError(f"meta/info.json features: expected {sorted(expected)} with their dtypes and shapes "
                         f"(benchmarks.data.lerobot.features), got {sorted(info['features'])}")
    episodes = _read_jsonl(os.path.join(directory, "meta", "episodes.jsonl"))
    tasks = {t["task_index"]: t["task"] for t in _read_jsonl(os.path.join(directory, "meta", "tasks.jsonl"))}
    if [ep["episode_index"] for ep in episodes] != list(range(info["total_episodes"])):
        raise ValueError(f"meta/episodes.jsonl: expected episodes 0..{info['total_episodes'] - 1} in order")
    if sum(s["episodes"] for s in side["shards"]) != len(episodes):
        raise ValueError(f"{SIDECAR} shards: {sum(s['episodes'] for s in side['shards'])} episodes, "
                         f"episodes.jsonl {len(episodes)}")
    bar = tqdm(total=len(episodes), desc=f"read {os.path.basename(os.path.normpath(directory))}", unit="ep",
               disable=not progress)
    e = 0
    for shard in side["shards"]:
        eps = []
        for ep in episodes[e:e + shard["episodes"]]:
            eps.append(_read_episode(directory, info, ep, tasks, views))
            bar.update(1)
        e += shard["episodes"]
        yield _shard_arrays(eps, episodes[e - len(eps):e], shard)
    bar.close()


def read_sidecar(directory: str) -> dict:
    """meta/spatial_graft.json: the source meta.json, the shards' files, episode counts and expert chunks."""
    path = os.path.join(directory, SIDECAR)
    if not os.path.isfile(path):
        raise ValueError(f"{path}: missing; shards are read back from the LeRobot datasets that "
                         "`python -m benchmarks.data.lerobot export` wrote")
    with open(path) as f:
        side = json.load(f)
    if side.get("format") != SIDECAR_FORMAT:
        raise ValueError(f"{path} format: expected {SIDECAR_FORMAT!r}, got {side.get('format')!r}")
    return side


def _read_episode(directory: str, info: Mapping, ep: Mapping, tasks: Mapping[int, str],
                  views: Sequence[str]) -> dict[str, np.ndarray]:
    e, n = ep["episode_index"], ep["length"]
    path = os.path.join(directory, info["data_path"].format(episode_chunk=e // info["chunks_size"],
                                                            episode_index=e))
    if not os.path.isfile(path):
        raise ValueError(f"episode {e} {path}: listed in meta/episodes.jsonl but missing")
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as err:
        raise ValueError(f"episode {e} {path}: unreadable or truncated parquet ({err})") from err
    feats = info["features"]
    if set(table.column_names) != set(feats) or table.num_rows != n:
        raise ValueError(f"episode {e} {path}: columns {sorted(table.column_names)}, {table.num_rows} rows; "
                         f"expected the features of meta/info.json and {n} rows (meta/episodes.jsonl)")
    cols = {k: _from_arrow(table.column(k), ft, n, f"{path} {k}") for k, ft in feats.items()}
    if not (np.all(cols["episode_index"] == e) and np.array_equal(cols["frame_index"], np.arange(n))):
        raise ValueError(f"episode {e} {path}: expected episode_index {e} and frame_index 0..{n - 1}")
    task = np.unique(cols["task_index"])
    if len(task) != 1 or int(task[0]) not in tasks:
        raise ValueError(f"episode {e} {path}: task_index {task.tolist()}, expected one of "
                         "meta/tasks.jsonl's")
    out = {key: np.stack([cols[f"{prefix}.{v}"] for v in views], 1) for key, prefix in PER_VIEW.items()}
    out |= {key: cols[prefix] for key, prefix in PER_FRAME.items()}
    return out | {"step": cols["frame_index"].astype(np.int32), "instruction": tasks[int(task[0])]}


def _from_arrow(col: pa.ChunkedArray, ft: Mapping, n: int, where: str) -> np.ndarray:
    arr = col.combine_chunks()
    if ft["dtype"] == "image":
        if not pa.types.is_struct(arr.type) or arr.type.get_field_index("bytes") < 0:
            raise ValueError(f"{where}: expected an image struct {{bytes, path}}, got {arr.type}")
        h, w, c = ft["shape"]
        want, dtype = ((h, w, 3), np.uint8) if c == 3 else ((h, w), np.uint16)  # RGB, or depth in mm
        imgs = [_unpng(b, where) for b in arr.field("bytes").to_pylist()]
        for i, im in enumerate(imgs):
            if im.shape != want or im.dtype != dtype:
                raise ValueError(f"{where} row {i}: expected a {np.dtype(dtype).name} PNG of {want}, got "
                                 f"{im.dtype} {im.shape}")
        return np.stack(imgs) if imgs else np.zeros((0, *want), dtype)
    for d in ([] if ft["shape"] == [1] else ft["shape"]):  # peel one list level per dimension
        sizes = np.diff(np.asarray(arr.offsets)) if pa.types.is_list(arr.type) else None
        if not (pa.types.is_fixed_size_list(arr.type) and arr.type.list_size == d) and not (
                sizes is not None and np.all(sizes == d)):
            raise ValueError(f"{where}: expected lists of {d} for shape {ft['shape']}, got {arr.type}")
        arr = arr.flatten()
    x = arr.to_numpy(zero_copy_only=False)
    if x.dtype != np.dtype(ft["dtype"]) or x.size != n * int(np.prod(ft["shape"])):
        raise ValueError(f"{where}: expected {ft['dtype']} {ft['shape']} per row, got {x.dtype} "
                         f"({x.size} values for {n} rows)")
    return x.reshape(n, *ft["shape"]) if ft["shape"] != [1] else x


def _unpng(blob: bytes | None, where: str) -> np.ndarray:
    img = None if blob is None else cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{where}: an image that is not a readable PNG")
    return img[..., ::-1] if img.ndim == 3 else img


def _shard_arrays(eps: Sequence[Mapping], meta_eps: Sequence[Mapping],
                  shard: Mapping) -> dict[str, np.ndarray]:
    """Episodes' frames and episodes.jsonl entries -> one shard's arrays, as benchmarks.data.collect wrote
    them."""
    lengths = np.array([len(ep["step"]) for ep in eps], np.int32)
    out = {k: np.concatenate([ep[k] for ep in eps]) for k in (*PER_VIEW, *PER_FRAME, "step")}
    out["episode"] = np.repeat(np.arange(len(eps), dtype=np.int32), lengths)
    out |= {"ep_seed": np.array([m["seed"] for m in meta_eps], np.int64),
            "ep_start": np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64), "ep_length": lengths,
            "ep_success": np.array([m["success"] for m in meta_eps], bool),
            "ep_expert_chunks": np.asarray(shard["expert_chunks"], np.float32),
            "instruction": np.array([ep["instruction"] for ep in eps]),
            "task": np.array([m["task_name"] for m in meta_eps])}
    return out


def _read_jsonl(path: str) -> list[dict]:
    if not os.path.isfile(path):
        raise ValueError(f"{path}: missing (a LeRobot v2.1 dataset has meta/episodes.jsonl and "
                         "meta/tasks.jsonl)")
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]
