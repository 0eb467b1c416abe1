"""benchmarks.data.lerobot: shards -> LeRobot v2.1 -> shards exactly, the layout against LeRobot's v2.1
schema, and benchmarks.run.train reading the same frames from either.

    PYTHONPATH=. python -m pytest tests/test_lerobot.py -q

The shards are synthetic step records through benchmarks.data.collect's own writer: random RGB, depth over
the whole uint16 range (0 = invalid and 65535 included), K/T/state/actions that are not round floats.
The schema test encodes what lerobot 0.3.3 (the last v2.1 release; src/lerobot/datasets/utils.py and
lerobot_dataset.py) writes and checks on load, independently of benchmarks.data.lerobot's code: the
lerobot-dataset package cannot be the reader here (0.4.4 and 0.5.0 import torch and read v3.0 only).
"""

from __future__ import annotations

import json
import os
import re

import numpy as np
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


def test_round_trip_is_exact(exported, tmp_path):
    """Every array of every shard comes back with its dtype and values (depth bit-exact), and meta.json."""
    tmp, meta, info = exported
    back = lerobot.import_shards(str(tmp / "lr"), str(tmp_path / "back"))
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
    d = S.read_shard(str(tmp_path / "back"), back["shards"][0])["depth_mm"]
    assert d.dtype == np.uint16 and d.min() == 0 and d.max() == 65535
    assert list(S.read_shard(str(tmp_path / "back"), back["shards"][1])["instruction"]) == [
        "touch the top — again"]
    assert info["total_episodes"] == 4 and info["total_frames"] == 18 and info["total_tasks"] == 2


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


def test_train_reads_the_same_frames_from_shards_and_lerobot(exported, no_pickle):
    tmp, _, _ = exported
    cfg = lambda root, **kw: T.DataConfig(root=str(root), **kw)  # noqa: E731
    for kw in ({}, {"frame_stride": 2}):
        a = T.load_frames(cfg(tmp / "shards", **kw), HORIZON)
        with no_pickle():
            b = T.load_frames(cfg(tmp / "lr", **kw), HORIZON)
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
    info_path.write_text(json.dumps(dict(info, codebase_version="v3.0")))
    with pytest.raises(ValueError, match=r"meta/info.json codebase_version: expected 'v2.1', got 'v3.0'"):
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
