"""benchmarks.analysis.localization_probe at smoke size: synthetic demonstrations, the tiny host's encoder.

What is checked: episodes are taken by seed, every 5th held out, the target is each episode's last action,
and the held-out error of the training-mean predictor equals its float64 NumPy closed form.
"""

import json
import os

import numpy as np

from benchmarks.analysis import localization_probe as P
from benchmarks.data import collect
from benchmarks.data import shards as S
from tests.test_train import synth_frames

LENGTHS = (3, 4, 2, 5, 3, 4)  # six episodes, seeds 100..105


def _demos(root: str) -> tuple[np.ndarray, np.ndarray]:
    f = synth_frames(max(LENGTHS), horizon=1)
    b, t = len(LENGTHS), max(LENGTHS)
    rep = lambda x: np.broadcast_to(x, (b, *x.shape)).copy()  # noqa: E731
    action = np.random.default_rng(1).normal(size=(b, t, 8)).astype(np.float32)
    rec = {k: rep(f[k]) for k in ("rgb", "depth_mm", "K", "T_cam_to_world", "state")}
    rec |= {"anchors": rep(f["T_cam_to_world"][:, 1:, :3, 3]), "action": action,
            "done": np.arange(t)[None] >= np.asarray(LENGTHS)[:, None]}
    arrays = collect.episodes_to_shard(rec, np.zeros((b, 1, 4, 8), np.float32), np.ones(b, bool),
                                       [100 + i for i in range(b)], f["instruction"][0], "touch_top")
    out = os.path.join(root, "touch_top", "clean")
    os.makedirs(out)
    S.write_shard(os.path.join(out, "shard_00000.npz"), arrays)
    S.write_meta(out, {"format": S.FORMAT, "shards": [{"file": "shard_00000.npz"}]})
    targets = np.stack([action[i, n - 1, :3] for i, n in enumerate(LENGTHS)]).astype(np.float64)
    return targets, np.asarray(LENGTHS)


def test_probe_targets_split_and_mean_predictor(tmp_path):
    targets, lengths = _demos(str(tmp_path / "data"))
    rgb, target, seed = P.load(str(tmp_path / "data"), "touch_top", "clean", 5)
    np.testing.assert_array_equal(np.unique(seed), np.arange(100, 105))  # the first 5 by seed
    np.testing.assert_array_equal(target, np.repeat(targets[:5], lengths[:5], 0).astype(np.float32))
    out = str(tmp_path / "probe.json")
    rec = P.main(P.ProbeArgs(root=str(tmp_path / "data"), episodes=(5,), steps=2, batch=2,
                             host="pi05_tiny_base", out=out))
    with open(out) as f:
        assert json.load(f)["runs"] == json.loads(json.dumps(rec["runs"]))
    run = rec["runs"][0]
    held = np.array([0])  # np.unique(seeds)[::5] of 5 episodes: the first (seed 100)
    train = np.array([1, 2, 3, 4])
    per_frame = np.repeat(targets[:5], lengths[:5], 0)
    frame_ep = np.repeat(np.arange(5), lengths[:5])
    mu = per_frame[np.isin(frame_ep, train)].mean(0)
    want = np.linalg.norm(mu - per_frame[np.isin(frame_ep, held)], axis=-1).mean() * 100
    assert run["frames_heldout"] == lengths[0] and run["frames_train"] == lengths[1:5].sum()
    assert abs(run["mean_predictor_heldout_cm"] - want) <= 0.005 + 1e-4  # stored rounded to 0.01 cm
    assert np.isfinite(run["heldout_cm"]) and len(run["curve"]) == 1
