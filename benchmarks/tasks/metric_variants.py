"""The metric task variants of issue 38, step 3: RankBySize(metric=True) and PlaceRelative(metric=True).

    PYTHONPATH=. python -m benchmarks.tasks.metric_variants                      # cue accuracies + experts
    PYTHONPATH=. python -m benchmarks.tasks.metric_variants --num-seeds 0        # cue accuracies only

Two measurements, written to benchmarks/results/metric_variants/results.json:
- cues (float64 NumPy, from the tasks' own samplers): how often ranking the cubes by their apparent size in
  the overhead image (pinhole camera at OVERHEAD_POS, fovy OVERHEAD_FOVY, 72x96, Randomized's camera jitter
  and table height, and the wide-camera probe's jitter) gives the size order, default vs metric; and how
  often a place_relative policy that applies the offset as a fixed image vector (right for the nominal
  camera) lands within the tolerance.
- expert: the scripted expert's success (benchmarks.tasks.success_table.evaluate) on the variants.
Imports benchmarks.sim and benchmarks.tasks only.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import tyro

from benchmarks.data.fileio import write_json
from benchmarks.sim import world as W
from benchmarks.sim.env import Env
from benchmarks.sim.task import CAMERA_JITTER
from benchmarks.tasks import pick_place, success_table
from benchmarks.tasks.seeds import VALIDATION_SEEDS, resolve_seeds

OUT_PATH = os.path.join(os.path.dirname(__file__), "..", "results", "metric_variants", "results.json")
IMAGE_HW = (72, 96)
# the overhead camera's jitter of the probe config randomized_wide_camera (benchmarks.tasks.PROBE_CONFIGS)
WIDE_JITTER = (0.10, 10.0)
JITTERS = {"clean": CAMERA_JITTER, "randomized": CAMERA_JITTER, "randomized_wide_camera": WIDE_JITTER}
VARIANTS = {"rank_by_size": pick_place.RankBySize, "place_relative": pick_place.PlaceRelative}


def variant_env(task: str, config: str, metric: bool = True) -> Env:
    """The env of a task variant, built as benchmarks.tasks.make_env builds the suite's (clean/randomized)."""
    if task not in VARIANTS:
        raise ValueError(f"task: expected one of {sorted(VARIANTS)}, got {task!r}")
    if config not in ("clean", "randomized"):
        raise ValueError(f"config: expected 'clean' or 'randomized', got {config!r}")
    t, randomized = VARIANTS[task](metric=metric), config == "randomized"
    return Env(task=t, randomized=randomized, world=W.build(t.world_spec(randomized)))


# ---- the camera model (float64) ----------------------------------------------------------------------------


def focal_px(height: int = IMAGE_HW[0], fovy_deg: float = W.OVERHEAD_FOVY) -> float:
    """Pinhole focal length in pixels of a camera with vertical field of view fovy over height pixels."""
    return 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2)


def camera_poses(rng: np.random.Generator, n: int, randomized: bool,
                 jitter: tuple[float, float] = CAMERA_JITTER) -> tuple[np.ndarray, np.ndarray]:
    """n overhead camera poses (position [n, 3], world-from-camera rotation [n, 3, 3]) as initial_world draws
    them: OVERHEAD_POS, moved by up to jitter (metres per axis, degrees per rotation-vector axis) when
    randomized."""
    shift, tilt = jitter if randomized else (0.0, 0.0)
    move = rng.uniform(-shift, shift, (n, 3))
    rotvec = rng.uniform(-1, 1, (n, 3)) * np.deg2rad(tilt)
    poses = [camera_pose(np.asarray(W.OVERHEAD_POS) + m, v) for m, v in zip(move, rotvec, strict=True)]
    return np.stack([p for p, _ in poses]), np.stack([r for _, r in poses])


def camera_pose(mount_pos, mount_rotvec) -> tuple[np.ndarray, np.ndarray]:
    """(position [3], world-from-camera rotation [3, 3]) of the overhead camera on its mount (the mocap body
    initial_world moves) at mount_pos, rotated by mount_rotvec (radians)."""
    rot = _rotvec_to_mat(np.asarray(mount_rotvec, np.float64)) @ _quat_to_mat(np.asarray(W.TOP_DOWN_QUAT))
    return np.asarray(mount_pos, np.float64), rot


def project(points: np.ndarray, cam_pos: np.ndarray, cam_rot: np.ndarray, f: float) -> np.ndarray:
    """Pixel offsets from the principal point [..., 2] of world points [n, ..., 3] (MuJoCo camera: looks
    along -z of its frame)."""
    rel = points - cam_pos.reshape(cam_pos.shape[0], *([1] * (points.ndim - 2)), 3)
    c = np.einsum("n...j,njk->n...k", rel, cam_rot)  # camera-frame coordinates
    return f * c[..., :2] / -c[..., 2:3]


def apparent_side(centre_top: np.ndarray, half: np.ndarray, cam_pos, cam_rot, f: float) -> np.ndarray:
    """Apparent side in pixels [n, k]: the square root of the projected area of each cube's top face
    (centre_top [n, k, 3], half side [n, k])."""
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], np.float64)
    pts = centre_top[:, :, None, :].repeat(4, 2)
    pts[..., :2] += corners * half[..., None, None]
    uv = project(pts, cam_pos, cam_rot, f)  # [n, k, 4, 2]
    x, y = uv[..., 0], uv[..., 1]
    area = 0.5 * np.abs(np.sum(x * np.roll(y, -1, -1) - np.roll(x, -1, -1) * y, -1))  # shoelace
    return np.sqrt(area)


# ---- cue accuracies ----------------------------------------------------------------------------------------


def sample_layouts(task, n: int, randomized: bool, seed: int = 0) -> tuple[dict, np.ndarray]:
    """n layouts of task.sample (numpy, float64) at table heights drawn as initial_world draws them:
    (layout, table_z)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    tz = (np.random.default_rng(seed).uniform(-0.05, 0.05, n) if randomized else np.zeros(n))
    lay = jax.jit(jax.vmap(task.sample))(keys, jnp.asarray(tz, jnp.float32))
    return jax.tree.map(lambda a: np.asarray(a, np.float64), dataclasses.asdict(lay)), tz


def rank_cue_accuracy(metric: bool, randomized: bool, n: int = 20000, seed: int = 0,
                      jitter: tuple[float, float] = CAMERA_JITTER) -> dict:
    """How often the order of the cubes' apparent sizes (overhead image) is their size order: the whole order
    (chance 1/6) and pairs (chance 1/2); also, for comparison, the orders of their tops' depths (nearer =
    larger, and farther = larger; chance 1/6 each)."""
    lay, _ = sample_layouts(pick_place.RankBySize(metric=metric), n, randomized, seed)
    half = lay["obj_size"][:, :3, 2]
    top = lay["obj_pos"][:, :3].copy()
    top[..., 2] += half
    cam_pos, cam_rot = camera_poses(np.random.default_rng(seed + 1), n, randomized, jitter)
    px = apparent_side(top, half, cam_pos, cam_rot, focal_px())
    depth = cam_pos[:, None, 2] - top[..., 2]
    truth = np.argsort(half, -1)
    pairs = [(0, 1), (0, 2), (1, 2)]

    def acc(cue):
        full = np.mean(np.all(np.argsort(cue, -1) == truth, -1))
        pair = np.mean([np.mean((cue[:, i] < cue[:, j]) == (half[:, i] < half[:, j])) for i, j in pairs])
        return float(full), float(pair)

    (full, pair), (near, _), (far, _) = acc(px), acc(-depth), acc(depth)
    step = np.diff(np.sort(2 * half, -1), axis=-1)
    return {"pixel_rank_full": full, "pixel_rank_pairs": pair, "nearer_larger_full": near,
            "farther_larger_full": far,
            "side_step_mm": [float(1e3 * step.min()), float(1e3 * step.mean())],
            "apparent_side_px": [float(px.min()), float(px.max())], "n": n}


def offset_cue_accuracy(metric: bool, randomized: bool, n: int = 20000, seed: int = 0,
                        jitter: tuple[float, float] = CAMERA_JITTER) -> dict:
    """How often a place_relative policy that finds the reference box exactly but applies the stated offset
    as the fixed image vector it has under the nominal camera (pixel offset, no metric geometry) puts the
    cube within the task's tolerance; and its mean xy error (m)."""
    task = pick_place.PlaceRelative(metric=metric)
    lay, tz = sample_layouts(task, n, randomized, seed)
    ref = lay["obj_pos"][:, 1, :2]
    cam_pos, cam_rot = camera_poses(np.random.default_rng(seed + 1), n, randomized, jitter)
    nom_pos, nom_rot = camera_poses(np.random.default_rng(0), n, False)
    f = focal_px()
    on_table = lambda xy: np.concatenate([xy, tz[:, None]], -1)[:, None]  # noqa: E731
    # the pixel offset the policy learned: target minus reference under the nominal camera, table at 0
    zero = np.zeros((n, 1))
    nominal = (project(np.concatenate([ref + pick_place.OFFSET, zero], -1)[:, None], nom_pos, nom_rot, f)
               - project(np.concatenate([ref, zero], -1)[:, None], nom_pos, nom_rot, f))[:, 0]
    # this episode: the reference's pixel plus that offset, back-projected onto the table plane
    uv = project(on_table(ref), cam_pos, cam_rot, f)[:, 0] + nominal
    ray = np.einsum("njk,nk->nj", cam_rot, np.concatenate([uv / f, -np.ones((n, 1))], -1))
    lam = (tz - cam_pos[:, 2]) / ray[:, 2]
    placed = cam_pos[:, :2] + lam[:, None] * ray[:, :2]
    err = np.linalg.norm(placed - (ref + pick_place.OFFSET), axis=-1)
    return {"within_tol": float(np.mean(err < task.tol)), "tol_m": task.tol, "mean_err_m": float(err.mean()),
            "max_err_m": float(err.max()), "n": n}


def _quat_to_mat(q):
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _rotvec_to_mat(v):
    angle = np.linalg.norm(v)
    axis = v / max(angle, 1e-12)
    return _quat_to_mat(np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis]))


# ---- the CLI -----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Args:
    num_seeds: int = 32
    """expert seeds per task and config, from VALIDATION_SEEDS (0: cue accuracies only)"""
    batch: int = 8
    """worlds per compiled expert call (at 40, rank_by_size randomized stalled on the 2-core CPU)"""
    tasks: tuple[str, ...] = tuple(VARIANTS)
    configs: tuple[str, ...] = ("clean", "randomized")
    out: str = OUT_PATH
    merge: bool = False
    """keep the expert rows of an existing --out file for the tasks and configs not run now"""


def main(argv=None) -> dict:
    a = tyro.cli(Args, args=argv, description=__doc__.splitlines()[0])
    if a.num_seeds < 0:
        raise ValueError(f"num_seeds: expected >= 0, got {a.num_seeds}")
    res = {"command": "python -m benchmarks.tasks.metric_variants " + " ".join(sys.argv[1:] if argv is None
                                                                             else argv),
           "date": datetime.datetime.now(datetime.UTC).isoformat(), "device": str(jax.devices()[0]),
           "cues": {}, "expert": []}
    if a.merge and os.path.exists(a.out):  # keep the other rows of an earlier run
        with open(a.out) as f:
            old = json.load(f)
        res["expert"] = [r for r in old["expert"] if r["task"] not in a.tasks or r["config"] not in a.configs]
        res["command"] = "; ".join([old["command"], res["command"]])
    for config, jitter in JITTERS.items():
        randomized, variants = config != "clean", ("default", "metric")
        kw = {"randomized": randomized, "jitter": jitter}
        res["cues"][config] = {
            "rank_by_size": {v: rank_cue_accuracy(v == "metric", **kw) for v in variants},
            "place_relative": {v: offset_cue_accuracy(v == "metric", **kw) for v in variants},
        }
        print(config, res["cues"][config], flush=True)
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    write_json(a.out, res)
    start = int(VALIDATION_SEEDS.split(":")[0])
    for task in a.tasks if a.num_seeds else ():
        for config in a.configs:
            seeds, t0 = resolve_seeds(task, config, f"{start}:{a.num_seeds}"), time.time()
            expert, rand = success_table.evaluate(task, config, seeds, env=variant_env(task, config),
                                                  batch=a.batch)
            row = {"task": task, "variant": "metric", "config": config, "n": len(seeds),
                   "first_seed": seeds[0], "expert": float(expert.mean()), "random": float(rand.mean()),
                   "expert_failed_seeds": [s for s, ok in zip(seeds, expert, strict=True) if not ok]}
            row["seconds"] = round(time.time() - t0, 1)
            res["expert"].append(row)
            write_json(a.out, res)  # after every row: a run that is cut off keeps what it measured
            print(row, flush=True)
    return res


if __name__ == "__main__":
    main()
