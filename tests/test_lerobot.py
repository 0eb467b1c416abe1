"""benchmarks.data.lerobot: shards -> LeRobot v2.1 or v3.0 -> shards exactly, each layout against LeRobot's
schema for it, and benchmarks.run.train reading the same frames from shards and from either.

    PYTHONPATH=. python -m pytest tests/test_lerobot.py -q

The shards are synthetic step records through benchmarks.data.collect's own writer: random RGB, depth over
the whole uint16 range (0 = invalid and 65535 included), K/T/state/actions that are not round floats.
The schema tests encode what LeRobot writes and checks on load, independently of benchmarks.data.lerobot's
code, with pyarrow alone: v2.1 as lerobot 0.3.3 (its last v2.1 release; src/lerobot/datasets/utils.py and
lerobot_dataset.py) has it, v3.0 as LeRobot 0.4+ does (utils.py's DEFAULT_DATA_PATH, DEFAULT_EPISODES_PATH,
DEFAULT_TASKS_PATH, create_empty_dataset_info, flatten_dict; the episode columns that
LeRobotDatasetMetadata.save_episode writes). The lerobot-dataset package cannot be the reader here (0.4.4
and 0.5.0 import torch).
"""

from __future__ import annotations

import glob
import json
import os
import re

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from benchmarks.data import collect, lerobot, lerobot_format
from benchmarks.data import loader as data
from benchmarks.data import shards as S
from benchmarks.run import train as T

H, W, HORIZON = 6, 8, 4
VIEWS = ["overhead", "left_wrist", "right_wrist"]


def _records(rng, lengths, steps=7):
    b = len(lengths)
    f32 = lambda *s: rng.normal(size=(b, steps, *s)).astype(np.float32)  # noqa: E731
    depth = rng.integers(0, 65536, size=(b, steps, 3, H, W), dtype=np.uint16)
    depth[..., 0, 0], depth[..., 0, 1] = 0, 65535
    return {"rgb": rng.integers(0, 256, size=(b, steps, 3, H, W, 3), dtype=np.uint8), "depth_mm": depth,
            "K": f32(3, 3, 3), "T_cam_to_world": f32(3, 4, 4), "anchors": f32(2, 3), "state": f32(8),
            "action": f32(8), "done": np.arange(steps)[None] >= np.asarray(lengths)[:, None]}


def _write_shards(out, shards=((5, 3, 6), (4, 7)), control_hz=20.0):
    """Two shards (episode lengths as given; the second's last episode failed and is dropped)."""
    rng = np.random.default_rng(0)
    os.makedirs(out, exist_ok=True)
    entries, first = [], 0
    for i, lengths in enumerate(shards):
        success = [True] * len(lengths) if i == 0 else [True] * (len(lengths) - 1) + [False]
        instruction = "touch the top of the box" if i == 0 else "touch the top — again"
        seeds = [100 + first + j for j in range(len(lengths))]
        arrays = collect.episodes_to_shard(_records(rng, lengths), rng.normal(size=(len(lengths), 2, 3, 8)),
                                           np.asarray(success), seeds, instruction, "touch_top")
        entries.append(S.write_shard(os.path.join(out, f"shard_{first:05d}.npz"), arrays))
        first += len(lengths)
    meta = {"format": S.FORMAT, "task": "touch_top", "config": "clean", "camera_names": VIEWS,
            "image_hw": [H, W], "control_hz": control_hz, "n_kept": 4, "shards": entries}
    S.write_meta(out, meta)
    return meta


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lerobot")
    meta = _write_shards(str(tmp / "shards"))
    info = lerobot.export(str(tmp / "shards"), str(tmp / "lr"))
    return tmp, meta, info


# v3.0 at sizes that split it: data files of 16 KB in memory hold episodes 0-1, 2 and 3 (about 1.9 KB a
# frame), two files a chunk folder, so the third is chunk-001; meta/episodes rows take ~5 KB: 3 + 1 a file
V30_FILE_MB, V30_CHUNKS = 0.016, 2


@pytest.fixture(scope="module")
def exported_v30(exported):
    tmp, meta, _ = exported
    info = lerobot.export(str(tmp / "shards"), str(tmp / "lr3"), format="v3.0",
                          data_files_size_in_mb=V30_FILE_MB, chunks_size=V30_CHUNKS)
    return tmp, meta, info


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_round_trip_is_exact(version, exported, exported_v30, tmp_path):
    """Every array of every shard comes back with its dtype and values (depth bit-exact, K and T per frame,
    actions, states, episode boundaries), and meta.json, from either version."""
    tmp, meta, info = exported if version == "v2.1" else exported_v30
    back = lerobot.import_shards(str(tmp / ("lr" if version == "v2.1" else "lr3")), str(tmp_path / "back"))
    assert [(e["file"], e["episodes"], e["frames"]) for e in back["shards"]] == [
        ("shard_00000.npz", 3, 14), ("shard_00003.npz", 1, 4)]
    rest = lambda m: {k: v for k, v in m.items() if k != "shards"}  # noqa: E731
    assert rest(back) == rest(meta)
    assert S.read_meta(str(tmp_path / "back")) == back
    for entry, new in zip(meta["shards"], back["shards"], strict=True):
        a, b = S.read_shard(str(tmp / "shards"), entry), S.read_shard(str(tmp_path / "back"), new)
        assert sorted(a) == sorted(b) and len(a) == 16
        for k in a:
            assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        for k in ("depth_mm", "K", "T_cam_to_world", "action", "state", "ep_start", "ep_length", "episode"):
            assert np.array_equal(a[k], b[k]), k
        assert not np.array_equal(a["K"][0], a["K"][1])  # calibration differs frame to frame
    d = S.read_shard(str(tmp_path / "back"), back["shards"][0])["depth_mm"]
    assert d.dtype == np.uint16 and d.min() == 0 and d.max() == 65535
    assert list(S.read_shard(str(tmp_path / "back"), back["shards"][1])["instruction"]) == [
        "touch the top — again"]
    assert info["total_episodes"] == 4 and info["total_frames"] == 18 and info["total_tasks"] == 2
    assert info["codebase_version"] == version


def test_layout_matches_lerobot_v21_schema(exported):
    """What LeRobotDatasetMetadata / LeRobotDataset (v2.1) read: info.json keys and path template, one
    parquet per episode with exactly the info.json features and episodes.jsonl's length, index columns,
    timestamps in sync with fps, `datasets` features in the parquet schema, per-episode stats."""
    tmp, _, _ = exported
    root = tmp / "lr"
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v2.1" and info["fps"] == 20 and info["chunks_size"] == 1000
    assert set(info) >= {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks",
                         "total_videos", "total_chunks", "chunks_size", "fps", "splits", "data_path",
                         "video_path", "features"}
    assert info["data_path"] == "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    assert info["video_path"] is None and info["total_videos"] == 0 and info["splits"] == {"train": "0:4"}
    assert info["total_chunks"] == 1
    ft = info["features"]
    for k, dtype in {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64",
                     "index": "int64", "task_index": "int64"}.items():
        assert ft[k] == {"dtype": dtype, "shape": [1], "names": None}
    for v in VIEWS:
        assert ft[f"observation.images.{v}"] == {"dtype": "image", "shape": [H, W, 3],
                                                 "names": ["height", "width", "channels"]}
        assert ft[f"observation.depth_mm.{v}"]["shape"] == [H, W, 1]
        assert ft[f"observation.K.{v}"]["shape"] == [3, 3]
        assert ft[f"observation.T_cam_to_world.{v}"]["shape"] == [4, 4]
    assert ft["observation.state"]["shape"] == [8] and ft["action"]["names"][3] == "left_grip"
    assert not [k for k in ft if "/" in k]  # LeRobot refuses feature names with '/'
    assert len(ft) == 3 * 4 + 3 + 5
    read = lambda name: [json.loads(x) for x in (root / "meta" / name).read_text().splitlines()]  # noqa: E731
    episodes, tasks, ep_stats = read("episodes.jsonl"), read("tasks.jsonl"), read("episodes_stats.jsonl")
    assert [(e["episode_index"], e["length"], e["seed"]) for e in episodes] == [
        (0, 5, 100), (1, 3, 101), (2, 6, 102), (3, 4, 103)]
    assert tasks == [{"task_index": 0, "task": "touch the top of the box"},
                     {"task_index": 1, "task": "touch the top — again"}]
    assert episodes[3]["tasks"] == ["touch the top — again"] and episodes[3]["task_name"] == "touch_top"
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*.parquet"))
    assert files == [info["data_path"].format(episode_chunk=0, episode_index=e) for e in range(4)]
    index = 0
    for e, ep in enumerate(episodes):
        table = pq.read_table(root / files[e])
        assert set(table.column_names) == set(ft) and table.num_rows == ep["length"]
        cols = table.to_pydict()
        n = ep["length"]
        assert cols["frame_index"] == list(range(n)) and cols["episode_index"] == [e] * n
        assert cols["index"] == list(range(index, index + n)) and cols["task_index"] == [e // 3] * n
        np.testing.assert_allclose(np.diff(cols["timestamp"]), 1 / 20, atol=1e-4)  # check_timestamps_sync
        assert cols["timestamp"][0] == 0.0
        index += n
        hf = json.loads(table.schema.metadata[b"huggingface"])["info"]["features"]
        for k, f in ft.items():  # get_hf_features_from_features, and the arrow type `datasets` stores it as
            typ = re.sub(r"(item|element): ", "", str(table.schema.field(k).type))  # parquet: 'element'

            if f["dtype"] == "image":
                assert hf[k] == {"_type": "Image"} and typ == "struct<bytes: binary, path: string>"
                assert cols[k][0]["bytes"][:8] == b"\x89PNG\r\n\x1a\n"
            elif f["shape"] == [1]:
                assert hf[k] == {"dtype": f["dtype"], "_type": "Value"} and typ == {"float32": "float"}.get(
                    f["dtype"], f["dtype"])
            elif len(f["shape"]) == 1:
                assert hf[k] == {"feature": {"dtype": "float32", "_type": "Value"}, "length": 8,
                                 "_type": "Sequence"} and typ == "fixed_size_list<float>[8]"
            else:
                assert hf[k] == {"shape": f["shape"], "dtype": "float32", "_type": "Array2D"}
                assert typ == "list<list<float>>"
    assert index == info["total_frames"]
    s = ep_stats[1]["stats"]
    assert ep_stats[1]["episode_index"] == 1 and set(s) == set(ft)
    for k, st in s.items():
        assert set(st) == {"min", "max", "mean", "std", "count"} and st["count"] == [3], k
        if "image" in k:  # LeRobot's _assert_type_and_shape: image stats are [3, 1, 1], in [0, 1]
            assert np.shape(st["mean"]) == (3, 1, 1) and 0 <= np.min(st["min"]) <= np.max(st["max"]) <= 1
    assert np.shape(s["observation.depth_mm.overhead"]["mean"]) == (1, 1, 1)
    assert s["observation.depth_mm.overhead"]["max"] == [[[65535.0]]]
    assert np.shape(s["observation.K.left_wrist"]["std"]) == (3, 3)
    assert np.shape(s["timestamp"]["min"]) == (1,)
    assert s["frame_index"] == {"min": [0.0], "max": [2.0], "mean": [1.0], "std": [np.std([0, 1, 2])],
                                "count": [3]}
    stats = json.loads((root / "meta" / "stats.json").read_text())
    assert stats["index"]["count"] == [18] and stats["index"]["max"] == [17.0]
    np.testing.assert_allclose(stats["index"]["mean"], [8.5]) and np.testing.assert_allclose(
        stats["index"]["std"], [np.std(np.arange(18))])


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_train_reads_the_same_frames_from_shards_and_lerobot(version, exported, exported_v30, no_pickle):
    tmp, _, _ = exported if version == "v2.1" else exported_v30
    cfg = lambda root, **kw: T.DataConfig(root=str(root), **kw)  # noqa: E731
    for kw in ({}, {"frame_stride": 2}):
        a = T.load_frames(cfg(tmp / "shards", **kw), HORIZON)
        with no_pickle():
            b = T.load_frames(cfg(tmp / ("lr" if version == "v2.1" else "lr3"), **kw), HORIZON)
        assert sorted(a) == sorted(b)
        for k in a:
            assert a[k].dtype == b[k].dtype, k
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    assert len(a["state"]) == 9 and a["actions"].shape == (9, HORIZON, 8)


def test_bad_input_is_refused_by_name(exported, tmp_path):
    tmp, _, _ = exported
    with pytest.raises(ValueError, match=r"expected a LeRobot dataset \(meta/info.json\)"):
        lerobot_format.read_info(str(tmp_path))
    with pytest.raises(ValueError, match=r"root: no dataset \(meta.json or meta/info.json\)"):
        data.load_frames(str(tmp_path))
    with pytest.raises(ValueError, match="out: .* exists; pass --overwrite"):
        lerobot.export(str(tmp / "shards"), str(tmp / "lr"))
    bad = tmp_path / "bad"
    lerobot.export(str(tmp / "shards"), str(bad))
    info_path = bad / "meta" / "info.json"
    info = json.loads(info_path.read_text())
    info_path.write_text(json.dumps(dict(info, codebase_version="v2.0")))
    with pytest.raises(ValueError, match=r"meta/info.json codebase_version: expected one of \['v2.1', "
                                         r"'v3.0'\], got 'v2.0'"):
        data.load_frames(str(bad))
    info_path.write_text(json.dumps(dict(info, codebase_version="v3.0")))  # v2.1 files, v3.0's name
    with pytest.raises(ValueError, match=r"meta/info.json: missing keys \['data_files_size_in_mb', "
                                         r"'video_files_size_in_mb'\] \(LeRobot v3.0\)"):
        data.load_frames(str(bad))
    info_path.write_text(json.dumps({k: v for k, v in info.items() if k != "fps"}))
    with pytest.raises(ValueError, match=r"meta/info.json: missing keys \['fps'\]"):
        lerobot_format.read_info(str(bad))
    info_path.write_text(json.dumps(info))
    ep2 = bad / info["data_path"].format(episode_chunk=0, episode_index=2)
    pq.write_table(pq.read_table(ep2).slice(0, 5), ep2)  # an episode that lost its last frame
    with pytest.raises(ValueError, match=r"episode 2 .*episode_000002.parquet: .*5 rows; expected .*6 rows"):
        data.load_frames(str(bad))
    ep2.write_bytes(ep2.read_bytes()[:100])
    with pytest.raises(ValueError, match=r"episode 2 .*: unreadable or truncated parquet"):
        data.load_frames(str(bad))
    os.remove(bad / "meta" / "spatial_graft.json")
    with pytest.raises(ValueError, match=r"spatial_graft.json: missing"):
        lerobot.import_shards(str(bad), str(tmp_path / "x"))
    assert not os.path.exists(tmp_path / "x") and not list(tmp_path.glob("*.partial-*"))
    _write_shards(str(tmp_path / "hz"), control_hz=12.5)
    with pytest.raises(ValueError, match="meta.json control_hz: expected a whole number"):
        lerobot.export(str(tmp_path / "hz"), str(tmp_path / "hz_lr"))


# LeRobot v3.0, as its utils.py defines it: create_empty_dataset_info's keys, the path templates, and the
# columns of a meta/episodes row (LeRobotDatasetMetadata.save_episode: the episode, where its frames are,
# where its own row is, and its stats flattened with '/')
V30_INFO_KEYS = {"codebase_version", "robot_type", "total_episodes", "total_frames", "total_tasks",
                 "chunks_size", "data_files_size_in_mb", "video_files_size_in_mb", "fps", "splits",
                 "data_path", "video_path", "features"}
V30_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
V30_EPISODE_COLUMNS = {"episode_index", "tasks", "length", "data/chunk_index", "data/file_index",
                       "dataset_from_index", "dataset_to_index", "meta/episodes/chunk_index",
                       "meta/episodes/file_index"}


def _parquets(root, under):
    return sorted(os.path.relpath(p, root) for p in glob.glob(os.path.join(root, under, "*", "*.parquet")))


def test_layout_matches_lerobot_v30_schema(exported, exported_v30):
    """What LeRobotDatasetMetadata / LeRobotDataset (v3.0) read, with pyarrow alone: info.json's keys and
    templates, chunked data files of consecutive episodes, meta/episodes rows pointing at them (file, index
    range) and at themselves, stats columns, tasks.parquet as pandas stores LeRobot's task-indexed frame;
    the frames, features and stats.json are those of the v2.1 export."""
    tmp, _, _ = exported
    root, v21 = str(tmp / "lr3"), str(tmp / "lr")
    info = json.loads(open(os.path.join(root, "meta", "info.json")).read())
    info21 = json.loads(open(os.path.join(v21, "meta", "info.json")).read())
    assert set(info) == V30_INFO_KEYS  # no total_chunks, total_videos (v3.0 dropped them)
    assert info["codebase_version"] == "v3.0" and info["data_path"] == V30_DATA_PATH
    assert info["video_path"] is None and info["fps"] == 20 and info["splits"] == {"train": "0:4"}
    assert info["chunks_size"] == V30_CHUNKS and info["data_files_size_in_mb"] == V30_FILE_MB
    assert info["video_files_size_in_mb"] == 200
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (4, 18, 2)
    assert info["features"] == info21["features"]
    ft = info["features"]
    data_files = _parquets(root, "data")
    assert data_files == [V30_DATA_PATH.format(chunk_index=c, file_index=f)
                          for c, f in ((0, 0), (0, 1), (1, 0))]
    ep_files = _parquets(root, "meta/episodes")
    assert ep_files == [V30_EPISODES_PATH.format(chunk_index=0, file_index=f) for f in (0, 1)]
    assert not glob.glob(os.path.join(root, "data", "*", "episode_*")) and not os.path.exists(
        os.path.join(root, "meta", "episodes.jsonl"))

    rows = []
    for i, path in enumerate(ep_files):
        t = pq.read_table(os.path.join(root, path))
        assert V30_EPISODE_COLUMNS <= set(t.column_names)
        assert pa.types.is_list(t.schema.field("tasks").type)
        for r in t.to_pylist():
            assert (r["meta/episodes/chunk_index"], r["meta/episodes/file_index"]) == (0, i)  # its own file
            rows.append(r)
    assert [len([r for r in rows if r["meta/episodes/file_index"] == i]) for i in (0, 1)] == [3, 1]
    assert [(r["episode_index"], r["length"], r["seed"]) for r in rows] == [
        (0, 5, 100), (1, 3, 101), (2, 6, 102), (3, 4, 103)]
    assert [(r["data/chunk_index"], r["data/file_index"]) for r in rows] == [(0, 0), (0, 0), (0, 1), (1, 0)]

    tasks = pq.read_table(os.path.join(root, "meta", "tasks.parquet"))
    assert tasks.to_pylist() == [{"task_index": 0, "task": "touch the top of the box"},
                                 {"task_index": 1, "task": "touch the top — again"}]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # read_parquet's index
    task_of = {t["task"]: t["task_index"] for t in tasks.to_pylist()}

    tables = {p: pq.read_table(os.path.join(root, p)) for p in data_files}
    covered = {p: 0 for p in data_files}
    index = 0
    for r in rows:
        e, n = r["episode_index"], r["length"]
        assert (r["dataset_from_index"], r["dataset_to_index"]) == (index, index + n)
        path = V30_DATA_PATH.format(chunk_index=r["data/chunk_index"], file_index=r["data/file_index"])
        t = tables[path]
        assert set(t.column_names) == set(ft)
        ep = np.asarray(t.column("episode_index"))
        at = np.flatnonzero(ep == e)
        assert at.size == n and np.array_equal(at, np.arange(at[0], at[0] + n))  # contiguous rows
        cols = t.slice(int(at[0]), n).to_pydict()
        assert cols["index"] == list(range(index, index + n)) and cols["frame_index"] == list(range(n))
        assert cols["task_index"] == [task_of[r["tasks"][0]]] * n and len(r["tasks"]) == 1
        np.testing.assert_allclose(np.diff(cols["timestamp"]), 1 / 20, atol=1e-4)
        covered[path] += n
        index += n
        for k, f in ft.items():  # flatten_dict({"stats": {feature: {stat: ...}}}, sep="/")
            st = {m: r[f"stats/{k}/{m}"] for m in ("min", "max", "mean", "std", "count")}
            assert st["count"] == [n], k
            if f["dtype"] == "image":
                c = f["shape"][2]
                assert np.shape(st["mean"]) == (c, 1, 1) and np.shape(st["std"]) == (c, 1, 1), k
            else:
                assert np.shape(st["min"]) == tuple(f["shape"]), k
    assert index == info["total_frames"]
    assert covered == {p: t.num_rows for p, t in tables.items()}  # every row of every file is an episode's
    assert rows[1]["stats/frame_index/max"] == [2.0] and rows[1]["stats/frame_index/mean"] == [1.0]
    for t in tables.values():
        hf = json.loads(t.schema.metadata[b"huggingface"])["info"]["features"]
        assert set(hf) == set(ft) and hf["observation.images.overhead"] == {"_type": "Image"}
        image = t.schema.field("observation.images.overhead").type
        assert str(image) == "struct<bytes: binary, path: string>"
    # the same frames as the v2.1 export's per-episode files, row for row, and the same statistics
    frames3 = pa.concat_tables([tables[p] for p in data_files])
    frames2 = pa.concat_tables([pq.read_table(os.path.join(v21, p)) for p in _parquets(v21, "data")])
    assert frames3.equals(frames2.select(frames3.column_names))
    stats = lambda d: json.loads(open(os.path.join(d, "meta", "stats.json")).read())  # noqa: E731
    assert stats(root) == stats(v21)


def test_bad_v30_input_is_refused_by_name(exported, exported_v30, tmp_path):
    tmp, _, _ = exported
    with pytest.raises(ValueError, match=r"format: expected one of \['v2.1', 'v3.0'\], got 'v4.0'"):
        lerobot.export(str(tmp / "shards"), str(tmp_path / "v4"), format="v4.0")
    with pytest.raises(ValueError, match=r"data_files_size_in_mb: expected > 0, got 0"):
        lerobot.export(str(tmp / "shards"), str(tmp_path / "v4"), format="v3.0", data_files_size_in_mb=0)
    assert not os.path.exists(tmp_path / "v4")
    bad = tmp_path / "bad"
    lerobot.export(str(tmp / "shards"), str(bad), format="v3.0", data_files_size_in_mb=V30_FILE_MB,
                   chunks_size=V30_CHUNKS)
    info = json.loads((bad / "meta" / "info.json").read_text())
    (bad / "meta" / "info.json").write_text(json.dumps(dict(info, data_path="data/{chunk_index}.parquet")))
    with pytest.raises(ValueError, match=r"meta/info.json data_path: expected a v3.0 template with "
                                         r"\{file_index...\}"):
        data.load_frames(str(bad))
    (bad / "meta" / "info.json").write_text(json.dumps(info))
    eps = bad / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    good = pq.read_table(eps)
    shifted = good.set_column(good.column_names.index("dataset_from_index"), "dataset_from_index",
                              pa.array([0, 6, 8], pa.int64()))
    pq.write_table(shifted, eps)
    with pytest.raises(ValueError, match=r"meta/episodes episode 1: dataset_from_index 6 .. dataset_to_index "
                                         r"8 is not its length 3"):
        data.load_frames(str(bad))
    pq.write_table(good.drop_columns(["data/file_index"]), eps)
    with pytest.raises(ValueError, match=r"file-000.parquet: missing episode columns \['data/file_index'\]"):
        data.load_frames(str(bad))
    pq.write_table(good, eps)
    f1 = bad / "data" / "chunk-000" / "file-001.parquet"
    pq.write_table(pq.read_table(f1).slice(0, 5), f1)  # episode 2 lost its last frame
    with pytest.raises(ValueError, match=r"file-001.parquet: 5 rows, meta/episodes puts 6 frames in it"):
        data.load_frames(str(bad))
    f1.write_bytes(f1.read_bytes()[:100])
    with pytest.raises(ValueError, match=r"episode 2 .*file-001.parquet: unreadable or truncated parquet"):
        data.load_frames(str(bad))
    os.remove(f1)
    with pytest.raises(ValueError, match=r"episode 2 .*file-001.parquet: listed in meta/episodes but "
                                         "missing"):
        data.load_frames(str(bad))
    os.makedirs(bad / "data" / "chunk-009")
    (bad / "data" / "chunk-009" / "file-000.parquet").write_bytes(b"")
    with pytest.raises(ValueError, match=r"data: files .*chunk-009/file-000.parquet'\] hold no episode"):
        data.load_frames(str(bad))
    os.remove(bad / "meta" / "tasks.parquet")
    with pytest.raises(ValueError, match=r"tasks.parquet: listed in a LeRobot v3.0 dataset but missing"):
        data.load_frames(str(bad))
    for p in glob.glob(str(bad / "meta" / "episodes" / "*" / "*")):
        os.remove(p)
    with pytest.raises(ValueError, match=r"a LeRobot v3.0 dataset has "
                                         r"meta/episodes/chunk-XXX/file-XXX.parquet; found none"):
        lerobot.import_shards(str(bad), str(tmp_path / "x"))
    assert not os.path.exists(tmp_path / "x") and not list(tmp_path.glob("*.partial-*"))


def test_v30_loads_with_datasets_and_pandas(exported, exported_v30):
    """LeRobot v3.0's own load path where `datasets` and pandas are installed (not project dependencies;
    skipped without them): load_nested_dataset's Dataset.from_parquet over data/*/*.parquet decodes the
    images (RGB, 16-bit depth) to the shards' values, row i being frame `index` i; load_episodes' rows;
    load_tasks' pd.read_parquet gives the frame indexed by task that get_task_index looks up."""
    datasets, pd = pytest.importorskip("datasets"), pytest.importorskip("pandas")
    tmp, meta, _ = exported
    root = str(tmp / "lr3")
    files = [os.path.join(root, p) for p in _parquets(root, "data")]
    cache = str(tmp / "hf_cache")  # not ~/.cache/huggingface
    ds = datasets.Dataset.from_parquet(files, cache_dir=cache)
    assert isinstance(ds.features["observation.images.overhead"], datasets.Image)
    assert isinstance(ds.features["observation.depth_mm.left_wrist"], datasets.Image)
    shards = [S.read_shard(str(tmp / "shards"), e) for e in meta["shards"]]
    kept = {k: np.concatenate([a[k] for a in shards]) for k in ("rgb", "depth_mm", "K", "state")}
    assert ds.num_rows == len(kept["rgb"]) == 18 and ds["index"][:] == list(range(18))
    for i in (0, 7, 17):
        row = ds[i]
        assert np.array_equal(np.asarray(row["observation.images.right_wrist"]), kept["rgb"][i, 2])
        depth = row["observation.depth_mm.overhead"]
        assert depth.mode == "I;16" and np.array_equal(np.asarray(depth), kept["depth_mm"][i, 0])
        assert np.array_equal(np.asarray(row["observation.K.left_wrist"], np.float32), kept["K"][i, 1])
        assert np.array_equal(np.asarray(row["observation.state"], np.float32), kept["state"][i])
    eps = datasets.Dataset.from_parquet([os.path.join(root, p) for p in _parquets(root, "meta/episodes")],
                                        cache_dir=cache)
    assert eps["dataset_from_index"][:] == [0, 5, 8, 14] and eps["dataset_to_index"][:] == [5, 8, 14, 18]
    tasks = pd.read_parquet(os.path.join(root, "meta", "tasks.parquet"))
    assert tasks.index.name == "task" and list(tasks.columns) == ["task_index"]
    assert int(tasks.loc["touch the top — again"].task_index) == 1
