"""Demonstration shards as a LeRobot dataset, v2.1 (what openpi reads) or v3.0 (LeRobot 0.4+), and back,
exactly.

    python -m benchmarks.data.lerobot export --shards data/demo/touch_top/clean \
        --out data/lerobot/touch_top_clean [--format v2.1|v3.0]
    python -m benchmarks.data.lerobot import --dataset data/lerobot/touch_top_clean \
        --out data/demo/touch_top/again
    python -m benchmarks.run.train pi05_mini_base --exp-name x --data.root data/lerobot/touch_top_clean

`--format` is the codebase_version (default v2.1); v3.0 also takes `--data-files-size-in-mb` (100: a data
file holds consecutive episodes until the next would pass it) and `--chunks-size` (1000 files a chunk
folder; in v2.1, episodes a chunk folder). `import` and benchmarks.data.loader read either version, told
apart by meta/info.json's codebase_version. The layouts and their features: benchmarks/data/lerobot_format.py
(which also reads them). Both versions hold the same frames, features, statistics and sidecar; they differ in
where the frames go (a parquet per episode, or chunked files of many) and in the episode and task metadata
(jsonl, or parquet). Statistics follow LeRobot's compute_episode_stats over every frame: RGB per channel
[3, 1, 1] in [0, 1] (/255); depth per channel [1, 1, 1] in mm (not scaled); every other feature per element;
count [1]; stats.json aggregates them as LeRobot's aggregate_stats does (v2.1 keeps the per-episode ones in
episodes_stats.jsonl, v3.0 in the stats/<feature>/<stat> columns of meta/episodes). Each data parquet
carries the `huggingface` schema metadata (its `datasets` features), so `datasets` decodes the images as
LeRobot does. Both commands write to OUT.partial-PID and rename it to OUT once complete, so an interrupted
run leaves no half dataset. Imports numpy, opencv, pyarrow, tqdm, tyro (no jax); the shards are read and
written by benchmarks.data.shards.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
from collections.abc import Iterator, Mapping, Sequence

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import tyro
from tqdm import tqdm

from benchmarks.data.fileio import write_json
from benchmarks.data.lerobot_format import (
    CHUNKS_SIZE,
    CODEBASE_VERSIONS,
    DATA_FILE_MB,
    DATA_PATH,
    EPISODES_PATH,
    PER_FRAME,
    PER_VIEW,
    ROBOT_TYPE,
    SIDECAR,
    SIDECAR_FORMAT,
    STATS,
    TASKS_PATH,
    V21,
    V30,
    VIDEO_FILE_MB,
    features,
    read_shards,
    read_sidecar,
)
from benchmarks.data.shards import read_meta, read_shard, write_meta, write_shard


@dataclasses.dataclass(frozen=True)
class ExportArgs:
    shards: str = "data/demo/touch_top/clean"  # a benchmarks.data.collect dataset dir (meta.json + shards)
    out: str = "data/lerobot/touch_top_clean"
    format: str = V21  # LeRobot codebase_version: v2.1 (openpi's; a parquet per episode), or v3.0
    overwrite: bool = False  # replace an existing OUT
    data_files_size_in_mb: float = DATA_FILE_MB  # v3.0: a data file takes episodes until it would pass this
    chunks_size: int = CHUNKS_SIZE  # episodes (v2.1) or files (v3.0) per chunk-XXX folder


def export(shards: str, out: str, overwrite: bool = False, format: str = V21,
           data_files_size_in_mb: float = DATA_FILE_MB, chunks_size: int = CHUNKS_SIZE) -> dict:
    """The shards of one benchmarks.data.collect dataset dir as a LeRobot dataset of codebase_version
    `format` (v2.1 or v3.0) at `out`; returns info."""
    if format not in CODEBASE_VERSIONS:
        raise ValueError(f"format: expected one of {list(CODEBASE_VERSIONS)}, got {format!r}")
    if not (isinstance(chunks_size, int) and chunks_size >= 1):
        raise ValueError(f"chunks_size: expected a positive int, got {chunks_size!r}")
    if not data_files_size_in_mb > 0:
        raise ValueError(f"data_files_size_in_mb: expected > 0, got {data_files_size_in_mb!r}")
    meta = read_meta(shards)
    for key in ("camera_names", "control_hz"):
        if key not in meta:
            raise ValueError(f"meta.json {key}: missing in {shards} (benchmarks.data.collect writes it)")
    fps, views = round(meta["control_hz"]), list(meta["camera_names"])
    if abs(meta["control_hz"] - fps) > 1e-6:  # 1 / control_dt in floating point: 20 Hz may be 19.999...
        raise ValueError(f"meta.json control_hz: expected a whole number of frames per second (LeRobot's fps "
                         f"is an int), got {meta['control_hz']}")
    total = sum(int(s.get("episodes", 0)) for s in meta["shards"]) or None  # older entries lack counts
    with _staged(out, overwrite) as tmp:
        data = (_EpisodeFiles(tmp, chunks_size) if format == V21 else
                _ChunkedFiles(tmp, DATA_PATH[V30], chunks_size, data_files_size_in_mb))
        tasks: dict[str, int] = {}
        episodes, ep_stats, side_shards, feats, n_frames = [], [], [], None, 0
        bar = tqdm(total=total, desc=f"export {os.path.basename(os.path.normpath(shards))}", unit="ep")
        for entry in meta["shards"]:
            arr = read_shard(shards, entry)
            if arr["rgb"].shape[1] != len(views):
                raise ValueError(f"meta.json camera_names: {len(views)} names for {arr['rgb'].shape[1]} "
                                 f"views in {entry['file']}")
            feats = feats or features(views, arr["rgb"].shape[2:4])
            side_shards.append({"file": entry["file"], "episodes": int(arr["ep_seed"].size),
                                "expert_chunks": arr["ep_expert_chunks"].tolist()})
            for j in range(arr["ep_seed"].size):
                e, instruction = len(episodes), str(arr["instruction"][j])
                task_index = tasks.setdefault(instruction, len(tasks))
                cols = _episode_columns(arr, j, e, n_frames, task_index, fps, views)
                where = data.add(_table(cols, feats), e)
                ep_stats.append(_stats(cols, feats))
                n = int(arr["ep_length"][j])
                episodes.append({"episode_index": e, "tasks": [instruction], "length": n,
                                 "seed": int(arr["ep_seed"][j]), "success": bool(arr["ep_success"][j]),
                                 "task_name": str(arr["task"][j]), **where,
                                 "dataset_from_index": n_frames, "dataset_to_index": n_frames + n})
                n_frames += n
                bar.update(1)
        data.close()
        bar.close()
        if not episodes:
            raise ValueError(f"meta.json shards: {shards} holds no episodes to export")
        info = {"codebase_version": format, "robot_type": ROBOT_TYPE, "total_episodes": len(episodes),
                "total_frames": n_frames, "total_tasks": len(tasks)}
        if format == V21:
            info |= {"total_videos": 0, "total_chunks": -(-len(episodes) // chunks_size)}
        info |= {"chunks_size": chunks_size}
        if format == V30:
            info |= {"data_files_size_in_mb": data_files_size_in_mb, "video_files_size_in_mb": VIDEO_FILE_MB}
        info |= {"fps": fps, "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH[format],
                 "video_path": None, "features": feats}
        write_json(os.path.join(tmp, "meta", "info.json"), info, indent=4)
        write_json(os.path.join(tmp, "meta", "stats.json"), _jsonable(_aggregate(ep_stats)), indent=4)
        (_write_meta_v21 if format == V21 else _write_meta_v30)(tmp, episodes, tasks, ep_stats, chunks_size,
                                                                data_files_size_in_mb)
        write_json(os.path.join(tmp, SIDECAR), {"format": SIDECAR_FORMAT, "shards": side_shards,
                                                "meta": {k: v for k, v in meta.items() if k != "shards"}})
    print(f"exported {len(episodes)} episodes, {n_frames} frames -> {out} (LeRobot {format})")
    return info


class _EpisodeFiles:
    """v2.1's data files: a parquet per episode, chunks_size episodes per chunk folder."""

    def __init__(self, root: str, chunks_size: int):
        self.root, self.chunks_size = root, chunks_size

    def add(self, table: pa.Table, e: int) -> dict:
        path = os.path.join(self.root, DATA_PATH[V21].format(episode_chunk=e // self.chunks_size,
                                                             episode_index=e))
        os.makedirs(os.path.dirname(path), exist_ok=True)
        pq.write_table(table, path)
        return {}

    def close(self) -> None:
        pass


class _ChunkedFiles:
    """v3.0's files (data and meta/episodes): consecutive tables in file-XXX.parquet until the next would
    take the file past `file_mb` (in-memory arrow size, as LeRobot measures an episode), chunks_size files
    per chunk-XXX folder (LeRobot's update_chunk_file_indices)."""

    def __init__(self, root: str, template: str, chunks_size: int, file_mb: float, prefix: str = "data"):
        self.root, self.template, self.chunks_size, self.limit = root, template, chunks_size, file_mb * 2**20
        self.prefix, self.chunk, self.file, self.tables, self.size = prefix, 0, 0, [], 0

    def add(self, table: pa.Table, e: int | None = None) -> dict:
        """Queue `table` for the current file, or the next one; returns where it goes."""
        where = self.place(table.nbytes)
        self.queue(table)
        return where

    def queue(self, table: pa.Table) -> None:
        self.tables.append(table)

    def place(self, nbytes: int) -> dict:
        """Where a table of nbytes goes ({prefix}/chunk_index, {prefix}/file_index), starting the next file
        if it would not fit this one; the caller then queues it."""
        if self.tables and self.size + nbytes > self.limit:
            self._flush()
            self.chunk, self.file = ((self.chunk + 1, 0) if self.file == self.chunks_size - 1 else
                                     (self.chunk, self.file + 1))
        self.size += nbytes
        return {f"{self.prefix}/chunk_index": self.chunk, f"{self.prefix}/file_index": self.file}

    def close(self) -> None:
        if self.tables:
            self._flush()

    def _flush(self) -> None:
        path = os.path.join(self.root, self.template.format(chunk_index=self.chunk, file_index=self.file))
        os.makedirs(os.path.dirname(path), exist_ok=True)
        pq.write_table(pa.concat_tables(self.tables), path)
        self.tables, self.size = [], 0


def _write_meta_v21(root: str, episodes: Sequence[Mapping], tasks: Mapping[str, int],
                    ep_stats: Sequence[Mapping], chunks_size: int, file_mb: float) -> None:
    """episodes.jsonl, tasks.jsonl and episodes_stats.jsonl."""
    keys = ("episode_index", "tasks", "length", "seed", "success", "task_name")
    _write_jsonl(os.path.join(root, "meta", "episodes.jsonl"), [{k: ep[k] for k in keys} for ep in episodes])
    _write_jsonl(os.path.join(root, "meta", "tasks.jsonl"), [{"task_index": i, "task": t}
                                                             for t, i in tasks.items()])
    _write_jsonl(os.path.join(root, "meta", "episodes_stats.jsonl"),
                 [{"episode_index": ep["episode_index"], "stats": _jsonable(s)}
                  for ep, s in zip(episodes, ep_stats, strict=True)])


def _write_meta_v30(root: str, episodes: Sequence[Mapping], tasks: Mapping[str, int],
                    ep_stats: Sequence[Mapping], chunks_size: int, file_mb: float) -> None:
    """meta/episodes/chunk-XXX/file-XXX.parquet (a row per episode, its stats flattened to
    stats/<feature>/<stat> columns as LeRobot's flatten_dict does) and meta/tasks.parquet."""
    files = _ChunkedFiles(root, EPISODES_PATH, chunks_size, file_mb, prefix="meta/episodes")
    for ep, stats in zip(episodes, ep_stats, strict=True):
        row = dict(ep) | {f"stats/{k}/{m}": s[m].tolist() for k, s in stats.items() for m in STATS}
        where = files.place(pa.Table.from_pylist([row]).nbytes)
        files.queue(pa.Table.from_pylist([row | where]))
    files.close()
    names = list(tasks)
    table = pa.table({"task_index": pa.array([tasks[t] for t in names], pa.int64()),
                      "task": pa.array(names, pa.string())})
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(_PANDAS_TASKS)}),
                   os.path.join(root, TASKS_PATH))


def _episode_columns(arr: Mapping[str, np.ndarray], j: int, e: int, first: int, task_index: int, fps: int,
                     views: Sequence[str]) -> dict[str, np.ndarray]:
    """Episode j of a shard as {feature: [n, ...]}, LeRobot's index columns included."""
    lo = int(arr["ep_start"][j])
    n = int(arr["ep_length"][j])
    cols = {}
    for key, prefix in PER_VIEW.items():
        for v, name in enumerate(views):
            cols[f"{prefix}.{name}"] = arr[key][lo:lo + n, v]
    cols |= {prefix: arr[key][lo:lo + n] for key, prefix in PER_FRAME.items()}
    step = arr["step"][lo:lo + n].astype(np.int64)
    cols |= {"timestamp": (step / fps).astype(np.float32), "frame_index": step,
             "episode_index": np.full(n, e, np.int64), "index": np.arange(first, first + n, dtype=np.int64),
             "task_index": np.full(n, task_index, np.int64)}
    return cols


def _table(cols: Mapping[str, np.ndarray], feats: Mapping[str, dict]) -> pa.Table:
    """Columns typed as `datasets` stores LeRobot's features, with its `huggingface` schema metadata."""
    arrays = {k: _to_arrow(cols[k], ft, k) for k, ft in feats.items()}
    hf = {"info": {"features": {k: _hf_feature(ft) for k, ft in feats.items()}}}
    return pa.table(arrays).replace_schema_metadata({"huggingface": json.dumps(hf)})


def _hf_feature(ft: Mapping) -> dict:
    """As LeRobot's get_hf_features_from_features: image -> Image, [1] -> Value, [n] -> Sequence, else
    ArrayND."""
    if ft["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": ft["dtype"], "_type": "Value"}
    if ft["shape"] == [1]:
        return value
    if len(ft["shape"]) == 1:
        return {"feature": value, "length": ft["shape"][0], "_type": "Sequence"}
    return {"shape": list(ft["shape"]), "dtype": ft["dtype"], "_type": f"Array{len(ft['shape'])}D"}


def _to_arrow(x: np.ndarray, ft: Mapping, name: str) -> pa.Array:
    if ft["dtype"] == "image":
        blobs = [_png(img, name) for img in x]
        paths = [f"frame_{i:06d}.png" for i in range(len(x))]
        return pa.StructArray.from_arrays([pa.array(blobs, pa.binary()), pa.array(paths, pa.string())],
                                          names=["bytes", "path"])
    x = np.ascontiguousarray(x, dtype=ft["dtype"])
    if ft["shape"] == [1]:
        return pa.array(x.reshape(-1))
    out = pa.array(x.reshape(-1))
    if len(ft["shape"]) == 1:  # datasets' Sequence(length=n): a fixed-size list
        return pa.FixedSizeListArray.from_arrays(out, ft["shape"][0])
    for d in reversed(ft["shape"]):  # datasets' ArrayND storage: nested variable-size lists
        out = pa.ListArray.from_arrays(pa.array(np.arange(0, len(out) + 1, d, dtype=np.int32)), out)
    return out


def _png(img: np.ndarray, name: str) -> bytes:
    if img.ndim == 3:
        img = img[..., ::-1]  # OpenCV writes BGR; the PNG holds RGB
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise ValueError(f"{name}: PNG encoding failed for an image of {img.shape} {img.dtype}")
    return buf.tobytes()


def _stats(cols: Mapping[str, np.ndarray], feats: Mapping[str, dict]) -> dict[str, dict[str, np.ndarray]]:
    """LeRobot's compute_episode_stats over every frame (it samples images; here all are used)."""
    out = {}
    for k, ft in feats.items():
        x = np.asarray(cols[k], np.float64)
        if ft["dtype"] == "image":
            c = ft["shape"][2]
            x = x.reshape(len(x), -1, c) / (255.0 if k.startswith(PER_VIEW["rgb"]) else 1.0)  # depth: mm
            s = {"min": x.min((0, 1)), "max": x.max((0, 1)), "mean": x.mean((0, 1)), "std": x.std((0, 1))}
            s = {m: v.reshape(c, 1, 1) for m, v in s.items()}
        else:
            x = x.reshape(len(x), *ft["shape"])
            s = {"min": x.min(0), "max": x.max(0), "mean": x.mean(0), "std": x.std(0)}
        out[k] = s | {"count": np.array([len(x)])}
    return out


def _aggregate(stats: Sequence[Mapping[str, Mapping[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """LeRobot's aggregate_stats: count-weighted means, pooled variance (parallel algorithm), min of mins."""
    out = {}
    for k in stats[0]:
        ss = [s[k] for s in stats]
        n = np.stack([s["count"] for s in ss]).astype(np.float64)  # [E, 1]
        means, var = np.stack([s["mean"] for s in ss]), np.stack([s["std"] ** 2 for s in ss])
        w = n.reshape(-1, *([1] * (means.ndim - 1)))
        mean = (means * w).sum(0) / n.sum()
        out[k] = {"min": np.min([s["min"] for s in ss], 0), "max": np.max([s["max"] for s in ss], 0),
                  "mean": mean, "std": np.sqrt(((var + (means - mean) ** 2) * w).sum(0) / n.sum()),
                  "count": n.sum(0).astype(np.int64)}
    return out


def _jsonable(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict:
    return {k: {m: np.asarray(v).tolist() for m, v in s.items()} for k, s in stats.items()}


@dataclasses.dataclass(frozen=True)
class ImportArgs:
    dataset: str = "data/lerobot/touch_top_clean"  # a LeRobot v2.1 or v3.0 dir that `export` wrote
    out: str = "data/demo/touch_top/clean_imported"
    overwrite: bool = False  # replace an existing OUT


def import_shards(dataset: str, out: str, overwrite: bool = False) -> dict:
    """The shards and meta.json that `export` read, written back from its LeRobot dataset; returns meta."""
    side = read_sidecar(dataset)
    with _staged(out, overwrite) as tmp:
        entries = []
        for arrays, shard in zip(read_shards(dataset), side["shards"], strict=True):
            entries.append(write_shard(os.path.join(tmp, shard["file"]), arrays))
        meta = dict(side["meta"], shards=entries)
        write_meta(tmp, meta)
    print(f"imported {sum(e['episodes'] for e in entries)} episodes in {len(entries)} shards -> {out}")
    return meta


@contextlib.contextmanager
def _staged(out: str, overwrite: bool) -> Iterator[str]:
    """A fresh directory that becomes `out` once the block completes (a reader never sees half a dataset)."""
    if os.path.exists(out) and not overwrite:
        raise ValueError(f"out: {out} exists; pass --overwrite to replace it")
    tmp = f"{os.path.normpath(out)}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(os.path.join(tmp, "meta"))
    try:
        yield tmp
        if os.path.exists(out):
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# pandas' schema metadata for meta/tasks.parquet: pd.read_parquet gives LeRobot's DataFrame, indexed by task
_PANDAS_TASKS = {"index_columns": ["task"], "column_indexes": [{
    "name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
    "metadata": {"encoding": "UTF-8"}}], "columns": [
    {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
     "metadata": None},
    {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
     "metadata": None}],
    "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}


def _write_jsonl(path: str, rows: Sequence[Mapping]) -> None:
    with open(path, "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in rows)


def main() -> None:
    args = tyro.extras.subcommand_cli_from_dict({"export": ExportArgs, "import": ImportArgs})
    if isinstance(args, ExportArgs):
        export(args.shards, args.out, args.overwrite, args.format, args.data_files_size_in_mb,
               args.chunks_size)
    else:
        import_shards(args.dataset, args.out, args.overwrite)


if __name__ == "__main__":
    main()
