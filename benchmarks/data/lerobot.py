"""Demonstration shards as a LeRobot v2.1 dataset (what openpi reads), and back, exactly.

    python -m benchmarks.data.lerobot export --shards data/demo/touch_top/clean \
        --out data/lerobot/touch_top_clean
    python -m benchmarks.data.lerobot import --dataset data/lerobot/touch_top_clean \
        --out data/demo/touch_top/again
    python -m benchmarks.run.train pi05_mini_base --exp-name x --data.root data/lerobot/touch_top_clean

The layout and its features: benchmarks/data/lerobot_format.py (which also reads it; benchmarks.data.loader
reads either kind of dataset directory). Statistics follow LeRobot's compute_episode_stats over every frame:
RGB per channel [3, 1, 1] in [0, 1] (/255); depth per channel [1, 1, 1] in mm (not scaled); every other
feature per element; count [1]; stats.json aggregates them as LeRobot's aggregate_stats does. Each
parquet carries the `huggingface` schema metadata (its `datasets` features), so
`datasets.load_dataset("parquet")` decodes the images as LeRobot does. Both commands write to
OUT.partial-PID and rename it to OUT once complete, so an interrupted run leaves no half dataset. Imports
numpy, opencv, pyarrow, tqdm, tyro (no jax); the shards are read and written by benchmarks.data.shards.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import shutil
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import tyro
from tqdm import tqdm

from benchmarks.data.fileio import write_json
from benchmarks.data.lerobot_format import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_PATH,
    PER_FRAME,
    PER_VIEW,
    ROBOT_TYPE,
    SIDECAR,
    SIDECAR_FORMAT,
    features,
    read_shards,
    read_sidecar,
)
from benchmarks.data.shards import read_meta, read_shard, write_meta, write_shard


@dataclasses.dataclass(frozen=True)
class ExportArgs:
    shards: str = "data/demo/touch_top/clean"  # a benchmarks.data.collect dataset dir (meta.json + shards)
    out: str = "data/lerobot/touch_top_clean"
    overwrite: bool = False  # replace an existing OUT


def export(shards: str, out: str, overwrite: bool = False) -> dict:
    """The shards of one benchmarks.data.collect dataset dir as a LeRobot v2.1 dataset at `out`; returns
    info."""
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
                path = os.path.join(tmp, DATA_PATH.format(episode_chunk=e // CHUNKS_SIZE, episode_index=e))
                os.makedirs(os.path.dirname(path), exist_ok=True)
                pq.write_table(_table(cols, feats), path)
                ep_stats.append({"episode_index": e, "stats": _jsonable(_stats(cols, feats))})
                episodes.append({"episode_index": e, "tasks": [instruction],
                                 "length": int(arr["ep_length"][j]), "seed": int(arr["ep_seed"][j]),
                                 "success": bool(arr["ep_success"][j]), "task_name": str(arr["task"][j])})
                n_frames += episodes[-1]["length"]
                bar.update(1)
        bar.close()
        if not episodes:
            raise ValueError(f"meta.json shards: {shards} holds no episodes to export")
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE,
                "total_episodes": len(episodes), "total_frames": n_frames, "total_tasks": len(tasks),
                "total_videos": 0,
                "total_chunks": -(-len(episodes) // CHUNKS_SIZE), "chunks_size": CHUNKS_SIZE, "fps": fps,
                "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH, "video_path": None,
                "features": feats}
        write_json(os.path.join(tmp, "meta", "info.json"), info, indent=4)
        _write_jsonl(os.path.join(tmp, "meta", "episodes.jsonl"), episodes)
        _write_jsonl(os.path.join(tmp, "meta", "tasks.jsonl"),
                     [{"task_index": i, "task": t} for t, i in tasks.items()])
        _write_jsonl(os.path.join(tmp, "meta", "episodes_stats.jsonl"), ep_stats)
        write_json(os.path.join(tmp, "meta", "stats.json"),
                   _jsonable(_aggregate([_array_stats(s["stats"]) for s in ep_stats])), indent=4)
        write_json(os.path.join(tmp, SIDECAR), {"format": SIDECAR_FORMAT, "shards": side_shards,
                                                "meta": {k: v for k, v in meta.items() if k != "shards"}})
    print(f"exported {len(episodes)} episodes, {n_frames} frames -> {out} (LeRobot {CODEBASE_VERSION})")
    return info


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


def _array_stats(stats: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, np.ndarray]]:
    return {k: {m: np.asarray(v) for m, v in s.items()} for k, s in stats.items()}


@dataclasses.dataclass(frozen=True)
class ImportArgs:
    dataset: str = "data/lerobot/touch_top_clean"  # a LeRobot v2.1 dir that `export` wrote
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


def _write_jsonl(path: str, rows: Sequence[Mapping]) -> None:
    with open(path, "w") as f:
        f.writelines(json.dumps(r) + "\n" for r in rows)


def main() -> None:
    args = tyro.extras.subcommand_cli_from_dict({"export": ExportArgs, "import": ImportArgs})
    if isinstance(args, ExportArgs):
        export(args.shards, args.out, args.overwrite)
    else:
        import_shards(args.dataset, args.out, args.overwrite)


if __name__ == "__main__":
    main()
