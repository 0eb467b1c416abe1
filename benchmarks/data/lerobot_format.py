"""The LeRobot v2.1 and v3.0 layouts of our demonstrations: names, features and the checked reader of either.

    for shard in read_shards("data/lerobot/touch_top_clean"): ...   # benchmarks.data.loader.read_dataset's

Written by `python -m benchmarks.data.lerobot export --format v2.1|v3.0` (usage, statistics there); read
back by `python -m benchmarks.data.lerobot import` and benchmarks.data.loader, whichever the version.
Both versions hold the same features, the same meta/info.json "features", meta/stats.json and sidecar:
  DIR/meta/info.json             codebase_version, robot_type, totals, chunks_size, fps, splits, data_path,
                                 video_path (null: no videos), features {name: {dtype, shape, names}}
  DIR/meta/stats.json            min, max, mean, std, count of every feature over every frame
  DIR/meta/spatial_graft.json    the source meta.json, its shards (episodes each) and expert chunks: what
                                 the shards are rebuilt from exactly; LeRobot ignores it
v2.1 (openpi's; as lerobot 0.3.3's LeRobotDataset writes and reads it): one parquet per episode,
  DIR/data/chunk-000/episode_000000.parquet  one row per frame, one column per feature; chunks_size
                                 episodes per chunk folder; info.json also has total_chunks, total_videos
  DIR/meta/episodes.jsonl        {episode_index, tasks: [instruction], length, seed, success, task_name}
  DIR/meta/tasks.jsonl           {task_index, task}: the instruction, which openpi uses as the prompt
  DIR/meta/episodes_stats.jsonl  {episode_index, stats: {feature: {min, max, mean, std, count}}}
v3.0 (LeRobot 0.4+; as src/lerobot/datasets/utils.py and lerobot_dataset.py define it): many episodes a file,
  DIR/data/chunk-000/file-000.parquet  the frames of consecutive episodes, rows in `index` order; a new file
                                 once one would pass info.json data_files_size_in_mb (in-memory arrow
                                 size), chunks_size files per chunk folder
  DIR/meta/episodes/chunk-000/file-000.parquet  a row per episode: episode_index, tasks, length,
                                 data/chunk_index, data/file_index, dataset_from_index, dataset_to_index
                                 (its `index` range, end excluded), meta/episodes/chunk_index and file_index,
                                 stats/<feature>/<min|max|mean|std|count>, and our seed, success, task_name
  DIR/meta/tasks.parquet         task_index and task (pandas' index, as LeRobot's write_tasks stores it)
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

import glob
import json
import os
from collections.abc import Callable, Iterator, Mapping, Sequence

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

V21, V30 = "v2.1", "v3.0"
CODEBASE_VERSIONS = (V21, V30)
DATA_PATH = {V21: "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
             V30: "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"}
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"  # v3.0
TASKS_PATH = os.path.join("meta", "tasks.parquet")  # v3.0
CHUNKS_SIZE = 1000  # LeRobot's DEFAULT_CHUNK_SIZE: episodes (v2.1) or files (v3.0) per chunk-XXX folder
DATA_FILE_MB = 100  # LeRobot's DEFAULT_DATA_FILE_SIZE_IN_MB (v3.0)
VIDEO_FILE_MB = 200  # LeRobot's DEFAULT_VIDEO_FILE_SIZE_IN_MB (v3.0; no videos here)
SIDECAR = os.path.join("meta", "spatial_graft.json")
SIDECAR_FORMAT = "spatial-graft-lerobot/1"
ROBOT_TYPE = "spatial_graft_bimanual_tcp"
_COMMON_INFO = ("codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks",
                "chunks_size", "fps", "splits", "data_path", "video_path", "features")
INFO_KEYS = {V21: (*_COMMON_INFO, "total_videos", "total_chunks"),
             V30: (*_COMMON_INFO, "data_files_size_in_mb", "video_files_size_in_mb")}
PATH_FIELDS = {V21: ("episode_chunk", "episode_index"), V30: ("chunk_index", "file_index")}
EPISODE_META = ("seed", "success", "task_name")  # ours, beside LeRobot's episode_index, tasks, length
EPISODE_COLUMNS = ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index",  # v3.0
                   "dataset_from_index", "dataset_to_index", "meta/episodes/chunk_index",
                   "meta/episodes/file_index", *EPISODE_META)
STATS = ("min", "max", "mean", "std", "count")
ARM_NAMES = ["left_x", "left_y", "left_z", "left_grip", "right_x", "right_y", "right_z", "right_grip"]
IMAGE_NAMES = ["height", "width", "channels"]
# shard array -> feature prefix; per-view arrays hold a view axis after the frame axis
PER_VIEW = {"rgb": "observation.images", "depth_mm": "observation.depth_mm", "K": "observation.K",
            "T_cam_to_world": "observation.T_cam_to_world"}
PER_FRAME = {"anchors": "observation.anchors", "state": "observation.state", "action": "action"}
INDEX_FEATURES = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                  "task_index": "int64"}


def features(views: Sequence[str], hw: Sequence[int]) -> dict[str, dict]:
    """info.json's "features" for cameras `views` of H x W images (both versions)."""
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
    """meta/info.json of a LeRobot v2.1 or v3.0 dataset, checked: version, its required keys, the data_path
    template's fields."""
    path = os.path.join(directory, "meta", "info.json")
    if not os.path.isfile(path):
        raise ValueError(f"{directory}: expected a LeRobot dataset (meta/info.json), found none")
    with open(path) as f:
        info = json.load(f)
    version = info.get("codebase_version")
    if version not in CODEBASE_VERSIONS:
        raise ValueError(f"meta/info.json codebase_version: expected one of {list(CODEBASE_VERSIONS)}, got "
                         f"{version!r} in {directory}")
    missing = [k for k in INFO_KEYS[version] if k not in info]
    if missing:
        raise ValueError(f"meta/info.json: missing keys {missing} (LeRobot {version}) in {directory}")
    for field in PATH_FIELDS[version]:
        if "{" + field not in info["data_path"]:
            raise ValueError(f"meta/info.json data_path: expected a {version} template with {{{field}...}}, "
                             f"got {info['data_path']!r}")
    if not isinstance(info["chunks_size"], int) or info["chunks_size"] < 1:
        raise ValueError(f"meta/info.json chunks_size: expected a positive int, got {info['chunks_size']!r}")
    return info


def read_shards(directory: str, progress: bool = True) -> Iterator[dict[str, np.ndarray]]:
    """The shards (benchmarks.data.collect's arrays, PER_FRAME + PER_EPISODE of benchmarks.data.shards) of a
    dataset that `export` wrote, v2.1 or v3.0, one at a time, each checked: every episode's rows must hold
    exactly the features of info.json, as many rows as its episode metadata says, its episode's index,
    frame_index 0..n-1 and `index` the running frame count."""
    info, side = read_info(directory), read_sidecar(directory)
    views = side["meta"]["camera_names"]
    expected = features(views, info["features"][f"{PER_VIEW['rgb']}.{views[0]}"]["shape"][:2])
    if info["features"] != expected:
        raise ValueError(f"meta/info.json features: expected {sorted(expected)} with their dtypes and shapes "
                         f"(benchmarks.data.lerobot.features), got {sorted(info['features'])}")
    read_meta = _read_meta_v21 if info["codebase_version"] == V21 else _read_meta_v30
    episodes, tasks, episode_rows = read_meta(directory, info)
    if [ep["episode_index"] for ep in episodes] != list(range(info["total_episodes"])):
        raise ValueError(f"episode metadata episode_index: expected episodes 0..{info['total_episodes'] - 1} "
                         f"in order (meta/info.json total_episodes), got {len(episodes)} episodes")
    if sum(s["episodes"] for s in side["shards"]) != len(episodes):
        raise ValueError(f"{SIDECAR} shards: {sum(s['episodes'] for s in side['shards'])} episodes, "
                         f"the episode metadata {len(episodes)}")
    bar = tqdm(total=len(episodes), desc=f"read {os.path.basename(os.path.normpath(directory))}", unit="ep",
               disable=not progress)
    e, first = 0, 0
    for shard in side["shards"]:
        eps = []
        for ep in episodes[e:e + shard["episodes"]]:
            table, where = episode_rows(ep, first)
            eps.append(_read_episode(table, where, info, ep, first, tasks, views))
            first += ep["length"]
            bar.update(1)
        e += shard["episodes"]
        yield _shard_arrays(eps, episodes[e - len(eps):e], shard)
    bar.close()
    if first != info["total_frames"]:
        raise ValueError(f"meta/info.json total_frames: {info['total_frames']}, the episodes hold {first}")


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


RowsOf = Callable[[Mapping, int], tuple[pa.Table, str]]  # (episode, its first index) -> its rows, where


def _read_meta_v21(directory: str, info: Mapping) -> tuple[list[dict], dict[int, str], RowsOf]:
    """v2.1: episodes.jsonl, tasks.jsonl, and a parquet per episode."""
    episodes = _read_jsonl(os.path.join(directory, "meta", "episodes.jsonl"))
    tasks = {t["task_index"]: t["task"] for t in _read_jsonl(os.path.join(directory, "meta", "tasks.jsonl"))}

    def rows(ep: Mapping, first: int) -> tuple[pa.Table, str]:
        e = ep["episode_index"]
        path = os.path.join(directory, info["data_path"].format(episode_chunk=e // info["chunks_size"],
                                                                episode_index=e))
        return read_parquet(path, f"episode {e} {path}", "meta/episodes.jsonl"), f"episode {e} {path}"
    return episodes, tasks, rows


def _read_meta_v30(directory: str, info: Mapping) -> tuple[list[dict], dict[int, str], RowsOf]:
    """v3.0: meta/episodes/*/*.parquet (each episode's file and `index` range), meta/tasks.parquet, and
    data files of consecutive episodes."""
    paths = sorted(glob.glob(os.path.join(directory, "meta", "episodes", "chunk-*", "file-*.parquet")))
    if not paths:
        raise ValueError(f"{directory}: a LeRobot v3.0 dataset has meta/episodes/chunk-XXX/file-XXX.parquet; "
                         "found none")
    episodes = []
    for path in paths:
        table = read_parquet(path, path, "meta/episodes")
        missing = [c for c in EPISODE_COLUMNS if c not in table.column_names]
        if missing:
            raise ValueError(f"{path}: missing episode columns {missing}")
        episodes += table.select(list(EPISODE_COLUMNS)).to_pylist()
    for ep in episodes:
        if ep["dataset_to_index"] - ep["dataset_from_index"] != ep["length"]:
            raise ValueError(f"meta/episodes episode {ep['episode_index']}: dataset_from_index "
                             f"{ep['dataset_from_index']} .. dataset_to_index {ep['dataset_to_index']} is "
                             f"not its length {ep['length']}")
    tasks_path = os.path.join(directory, TASKS_PATH)
    table = read_parquet(tasks_path, tasks_path, "a LeRobot v3.0 dataset")
    if not {"task_index", "task"} <= set(table.column_names):
        raise ValueError(f"{tasks_path}: expected columns task_index and task, got {table.column_names}")
    tasks = dict(zip(table.column("task_index").to_pylist(), table.column("task").to_pylist(), strict=True))
    data_path = lambda ep: os.path.join(directory, info["data_path"].format(  # noqa: E731
        chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"]))
    frames: dict[str, int] = {}  # data file -> the frames meta/episodes puts in it
    for ep in episodes:
        frames[data_path(ep)] = frames.get(data_path(ep), 0) + ep["length"]
    on_disk = set(glob.glob(os.path.join(directory, "data", "chunk-*", "file-*.parquet")))
    if on_disk - set(frames):
        raise ValueError(f"{directory} data: files {sorted(on_disk - set(frames))} hold no episode of "
                         "meta/episodes")
    cache: dict[str, pa.Table] = {}

    def rows(ep: Mapping, first: int) -> tuple[pa.Table, str]:
        e, path = ep["episode_index"], data_path(ep)
        where = f"episode {e} {path}"
        if ep["dataset_from_index"] != first:
            raise ValueError(f"{where}: dataset_from_index {ep['dataset_from_index']}, expected {first} (the "
                             "frames of the episodes before it)")
        if path not in cache:  # episodes come in order: each data file is read once
            cache.clear()
            cache[path] = read_parquet(path, where, "meta/episodes")
            if cache[path].num_rows != frames[path]:
                raise ValueError(f"{path}: {cache[path].num_rows} rows, meta/episodes puts {frames[path]} "
                                 "frames in it")
        table = cache[path]
        if "index" not in table.column_names or table.num_rows == 0:
            raise ValueError(f"{where}: no `index` column or no rows")
        lo = first - table.column("index")[0].as_py()
        if not 0 <= lo < table.num_rows:
            raise ValueError(f"{where}: rows {ep['dataset_from_index']}..{ep['dataset_to_index'] - 1} of "
                             f"meta/episodes are not in this file")
        return table.slice(lo, ep["length"]), where
    return episodes, tasks, rows


def read_parquet(path: str, where: str, listed_in: str) -> pa.Table:
    """A parquet file whole, or a ValueError naming it: missing, unreadable or truncated."""
    if not os.path.isfile(path):
        raise ValueError(f"{where}: listed in {listed_in} but missing")
    try:
        return pq.read_table(path)
    except (OSError, pa.ArrowException) as err:
        raise ValueError(f"{where}: unreadable or truncated parquet ({err})") from err


def _read_episode(table: pa.Table, where: str, info: Mapping, ep: Mapping, first: int,
                  tasks: Mapping[int, str], views: Sequence[str]) -> dict[str, np.ndarray]:
    e, n = ep["episode_index"], ep["length"]
    feats = info["features"]
    if set(table.column_names) != set(feats) or table.num_rows != n:
        raise ValueError(f"{where}: columns {sorted(table.column_names)}, {table.num_rows} rows; "
                         f"expected the features of meta/info.json and {n} rows (its episode metadata)")
    cols = {k: _from_arrow(table.column(k), ft, n, f"{where} {k}") for k, ft in feats.items()}
    if not (np.all(cols["episode_index"] == e) and np.array_equal(cols["frame_index"], np.arange(n))
            and np.array_equal(cols["index"], np.arange(first, first + n))):
        raise ValueError(f"{where}: expected episode_index {e}, frame_index 0..{n - 1} and index "
                         f"{first}..{first + n - 1}")
    task = np.unique(cols["task_index"])
    if len(task) != 1 or int(task[0]) not in tasks:
        raise ValueError(f"{where}: task_index {task.tolist()}, expected one of the dataset's tasks")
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
    """Episodes' frames and metadata (episodes.jsonl or meta/episodes rows) -> one shard's arrays, as
    benchmarks.data.collect wrote them."""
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
